//! `semapp demo`: the whole pipeline on built-in synthetic cities, from a
//! fresh clone: simulate, import, cross-validate networks and baselines,
//! write the report with figures.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result};
use clap::{Args, Parser};

use semapp_core::import::ImportOptions;
use semapp_core::sim::SimConfig;

use crate::evaluate::CrossvalArgs;

#[derive(Args)]
#[command(
    after_help = "Full demo: 6 scenes of 64 m, 3 folds, about 5 minutes on 2 cores (ViT 20 epochs, \
    CNN 3). --quick: 4 scenes of 40 m, 2 folds, about 1 minute (ViT 10 epochs, CNN 2). Both \
    train on 32x32-cell crops, each network correcting the log-linear model with the Poisson \
    loss (best epoch by validation KL): enough to show the pipeline, not to reach \
    the networks' best (docs/results/sim-occupancy/ has a longer run)."
)]
pub struct DemoArgs {
    /// Output folder (simulation, dataset, cross-validation report).
    #[arg(long, default_value = "semapp-demo")]
    pub out: PathBuf,
    /// The short version (about 1 minute; what CI runs).
    #[arg(long)]
    pub quick: bool,
}

/// Parses cross-validation flags exactly as `semapp eval crossval` would.
#[derive(Parser)]
struct CrossvalLine {
    #[command(flatten)]
    args: CrossvalArgs,
}

struct Plan {
    scenes: usize,
    size_m: f64,
    duration_s: f64,
    folds: &'static str,
    epochs: &'static str,
    cnn_epochs: &'static str,
    crops: &'static str,
}

pub fn run(args: DemoArgs) -> Result<()> {
    let start = Instant::now();
    let plan = if args.quick {
        Plan {
            scenes: 4,
            size_m: 40.0,
            duration_s: 300.0,
            folds: "city-000,city-001",
            epochs: "10",
            cnn_epochs: "2",
            crops: "12",
        }
    } else {
        Plan {
            scenes: 6,
            size_m: 64.0,
            duration_s: 400.0,
            folds: "city-000,city-001,city-002",
            epochs: "20",
            cnn_epochs: "3",
            crops: "20",
        }
    };
    let mut cfg = SimConfig {
        scenes: plan.scenes,
        width_m: plan.size_m,
        height_m: plan.size_m,
        ..SimConfig::default()
    };
    cfg.behaviour.duration_s = plan.duration_s;
    cfg.behaviour.arrival_rate = 0.6;
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let sim_dir = args.out.join("sim");
    println!(
        "1/3 simulate {} cities of {} x {} m ({} s of pedestrians each) -> {}",
        plan.scenes,
        plan.size_m,
        plan.size_m,
        plan.duration_s,
        sim_dir.display()
    );
    let manifest = crate::simulate::simulate(&cfg, &sim_dir)?;
    let tracks: usize = manifest.scenes.iter().map(|s| s.tracks).sum();
    let dataset = args.out.join("dataset");
    // The demo's dataset is its own output, regenerated identically on a rerun.
    crate::simulate::import(&sim_dir, &dataset, &ImportOptions::default(), true)?;
    println!(
        "    {tracks} tracks; imported at 0.4 m per cell -> {}",
        dataset.display()
    );
    let report_dir = args.out.join("crossval");
    println!(
        "2/3 cross-validate semapp2 (tiny ViT), semapp (CNN-31), their blend, uniform, class prior and log-linear on {} test maps",
        plan.folds.split(',').count()
    );
    let data = dataset.display().to_string();
    let out = report_dir.display().to_string();
    let line = CrossvalLine::try_parse_from([
        "demo",
        "--data",
        &data,
        "--out",
        &out,
        "--models",
        "semapp2/poisson+log-linear,semapp/poisson+log-linear,\
         blend(semapp2/poisson+log-linear,semapp/poisson+log-linear),uniform,class-prior,log-linear",
        "--folds",
        plan.folds,
        "--val",
        "1",
        "--epochs",
        plan.epochs,
        "--cnn-epochs",
        plan.cnn_epochs,
        "--warmup",
        "1",
        "--crops-per-scene",
        plan.crops,
        "--val-crops",
        "8",
        "--crop-size",
        "32",
    ])
    .context("internal: demo cross-validation flags")?;
    let report = crate::evaluate::crossval(&line.args)?;
    println!("3/3 report");
    for l in report
        .to_markdown()
        .lines()
        .take(4 + report.summary.len() + 3)
    {
        println!("    {l}");
    }
    println!(
        "done in {:.1} min. Report: {} (figures beside it); simulated maps and tracks: {}",
        start.elapsed().as_secs_f64() / 60.0,
        report_dir.join("report.md").display(),
        sim_dir.display()
    );
    Ok(())
}
