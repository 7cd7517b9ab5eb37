//! `semapp eval crossval`.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{bail, Result};
use clap::{Args, Subcommand};
use indicatif::ProgressBar;

use semapp_core::crops::{CropSampler, Symmetry};
use semapp_core::dataset::{list_scenes, Scene, Target};
use semapp_core::eval::crossval::{
    run_crossval, CrossvalConfig, CrossvalObserver, GroundDistanceName, Method,
};
use semapp_core::eval::report::MapResult;
use semapp_core::models::device_by_name;
use semapp_core::train::{EpochRecord, Recipe, TargetScale, TrainObserver};

#[derive(Subcommand)]
pub enum EvalCommand {
    /// Leave-one-map-out cross-validation of networks and baselines.
    Crossval(CrossvalArgs),
}

#[derive(Args)]
#[command(
    after_help = "Methods: semapp2[:preset], mae-semapp2[:preset], semapp[:preset], uniform, class-prior.\n\
    CPU-sized defaults as `semapp train` (12 epochs, 24 windows per map); --paper for the paper's sizes.\n\
    A killed run resumes from its finished (fold, method) pairs when started again with the same arguments.\n\n\
    Example:\n  semapp eval crossval --data data/sdd13 --models semapp2,mae-semapp2,semapp,uniform,class-prior \\\n    \
    --target occupancy --out results/sdd13-occupancy"
)]
pub struct CrossvalArgs {
    #[arg(long)]
    pub data: PathBuf,
    /// Comma-separated methods.
    #[arg(long, default_value = "semapp2,mae-semapp2,semapp,uniform,class-prior")]
    pub models: String,
    #[arg(long, default_value = "occupancy")]
    pub target: Target,
    #[arg(long)]
    pub out: PathBuf,
    /// Test maps (default: every map with ground truth that fits a crop).
    #[arg(long)]
    pub folds: Option<String>,
    /// Leave these maps out as test maps (the paper never tested on gates0: --exclude-folds stanford_gates0).
    #[arg(long)]
    pub exclude_folds: Option<String>,
    #[arg(long, default_value_t = 3)]
    pub val: usize,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    #[arg(long)]
    pub paper: bool,
    #[arg(long)]
    pub epochs: Option<usize>,
    #[arg(long)]
    pub crops_per_scene: Option<usize>,
    #[arg(long, default_value_t = 16)]
    pub val_crops: usize,
    #[arg(long, default_value_t = 64)]
    pub crop_size: usize,
    #[arg(long, default_value_t = 8)]
    pub patch: usize,
    #[arg(long, default_value_t = 0.75)]
    pub mask_ratio: f64,
    #[arg(long, default_value = "paper")]
    pub symmetries: String,
    /// Sliding-window stride for whole-map prediction (default: crop / 4).
    #[arg(long)]
    pub stride: Option<usize>,
    /// Spatial EMD with Euclidean ground distance (default Manhattan, exact).
    #[arg(long)]
    pub euclidean: bool,
    #[arg(long, default_value = "flex")]
    pub device: String,
}

struct Progress {
    bar: std::cell::RefCell<Option<ProgressBar>>,
}

impl TrainObserver for Progress {
    fn on_epoch_start(&self, epoch: usize, epochs: usize, steps: usize) {
        *self.bar.borrow_mut() = Some(crate::progress_bar(
            steps as u64,
            &format!("epoch {}/{}", epoch + 1, epochs),
        ));
    }
    fn on_step(&self, _step: usize, loss: f64, _lr: f64) {
        if let Some(b) = self.bar.borrow().as_ref() {
            b.set_message(format!("loss {loss:.5}"));
            b.inc(1);
        }
    }
    fn on_epoch_end(&self, _r: &EpochRecord, _improved: bool) {
        if let Some(b) = self.bar.borrow_mut().take() {
            b.finish_and_clear();
        }
    }
}

impl CrossvalObserver for Progress {
    fn on_task(&self, fold: usize, folds: usize, test: &str, method: &str, resumed: bool) {
        if !resumed {
            println!("fold {}/{folds} test {test}: {method}", fold + 1);
        }
    }
    fn on_result(&self, r: &MapResult) {
        println!(
            "    KL {:.4}  rKL {:.4}  paper EMD {:.3}  spatial EMD {:.3} m  ({:.0} s)",
            r.metrics.kl,
            r.metrics.reverse_kl,
            r.metrics.paper_emd,
            r.metrics.spatial_emd_m,
            r.seconds
        );
    }
}

fn list(s: &str) -> Vec<String> {
    s.split(',')
        .map(|x| x.trim().to_owned())
        .filter(|x| !x.is_empty())
        .collect()
}

pub fn run(cmd: EvalCommand) -> Result<()> {
    let EvalCommand::Crossval(a) = cmd;
    let device = device_by_name(&a.device)?;
    let names = list_scenes(&a.data)?;
    let scenes: Vec<Scene> = names
        .iter()
        .map(|n| Scene::read(&a.data.join(n)))
        .collect::<std::result::Result<_, _>>()?;
    let methods: Vec<Method> = list(&a.models)
        .iter()
        .map(|m| Method::parse(m, a.mask_ratio))
        .collect::<std::result::Result<_, _>>()?;
    if methods.is_empty() {
        bail!("--models lists no method");
    }
    let exclude = a.exclude_folds.as_deref().map(list).unwrap_or_default();
    let folds = match &a.folds {
        Some(f) => list(f),
        None => scenes
            .iter()
            .filter(|s| s.target(a.target).is_some())
            .filter(|s| s.meta.width >= a.crop_size && s.meta.height >= a.crop_size)
            .map(|s| s.meta.name.clone())
            .filter(|n| !exclude.contains(n))
            .collect(),
    };
    let mut vit = Recipe::paper_vit();
    let mut cnn = Recipe::paper_cnn();
    if !a.paper {
        for r in [&mut vit, &mut cnn] {
            r.epochs = 12;
            r.patience = 5;
        }
        vit.warmup_epochs = 2.0;
        vit.base_lr = 1e-3;
    }
    if let Some(e) = a.epochs {
        vit.epochs = e;
        cnn.epochs = e;
    }
    let cfg = CrossvalConfig {
        methods,
        target: a.target,
        folds,
        val_count: a.val,
        seed: a.seed,
        crop_size: a.crop_size,
        patch: a.patch,
        vit_recipe: vit,
        cnn_recipe: cnn,
        crops: CropSampler {
            size: a.crop_size,
            per_scene: a.crops_per_scene.unwrap_or(if a.paper { 300 } else { 24 }),
            min_mass: 0.0,
            seed: a.seed,
        },
        symmetries: Symmetry::parse_list(&a.symmetries)?,
        val_crops_per_scene: a.val_crops,
        target_scale: TargetScale::Max,
        stride: a.stride.unwrap_or((a.crop_size / 4).max(1)),
        ground: if a.euclidean {
            GroundDistanceName::Euclidean
        } else {
            GroundDistanceName::Manhattan
        },
        dataset: std::fs::canonicalize(&a.data)
            .unwrap_or_else(|_| a.data.clone())
            .display()
            .to_string(),
    };
    let start = Instant::now();
    let progress = Progress {
        bar: std::cell::RefCell::new(None),
    };
    let report = run_crossval(&cfg, &scenes, &a.out, device, &progress)?;
    println!(
        "\n{}",
        report
            .to_markdown()
            .lines()
            .take(4 + report.summary.len() + 3)
            .collect::<Vec<_>>()
            .join("\n")
    );
    println!(
        "done in {:.1} min; report in {}",
        start.elapsed().as_secs_f64() / 60.0,
        a.out.join("report.md").display()
    );
    Ok(())
}
