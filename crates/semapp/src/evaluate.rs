//! `semapp eval`: cross-validation, ablations and merged reports.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{bail, Result};
use clap::{Args, Subcommand};

use crate::train::{list, BarObserver};
use semapp_core::baselines::{LogLinearConfig, RouteConfig};
use semapp_core::dataset::{list_scenes, Scene, Target};
use semapp_core::eval::crossval::{
    merge_report, run_crossval, run_fold, split_methods, CrossvalConfig, CrossvalObserver,
    GroundDistanceName, GroupBy, Method,
};
use semapp_core::eval::report::{summary_table_header, MapResult};
use semapp_core::models::ModelKind;

#[derive(Subcommand)]
pub enum EvalCommand {
    /// Leave-one-map-out cross-validation of networks and baselines.
    Crossval(CrossvalArgs),
    /// The same cross-validation for several values of one setting, one table.
    #[command(
        after_help = "Settings: patch (8,16,32), crop-size (32,64,100 — must suit the model), \
        mask-ratio (0,0.25,0.5,0.75), preset (tiny,small,...), data (datasets, e.g. the 9- and \
        13-class imports: the class-set ablation).\n\nExample:\n  semapp eval ablation --data data/sdd13 \
        --models mae-semapp2 --vary mask-ratio --values 0,0.25,0.5,0.75 --out results/ablation-mask"
    )]
    Ablation(AblationArgs),
    /// Merge the finished (fold, method) results of a cross-validation directory into its
    /// report (after `crossval --fold-index` tasks, e.g. a Slurm array).
    #[command(after_help = "Example:\n  semapp eval report results/sdd13-occupancy")]
    Report {
        /// The cross-validation's output directory (its --out).
        dir: PathBuf,
        /// Report what is finished even while results are missing.
        #[arg(long)]
        partial: bool,
    },
}

#[derive(Args, Clone)]
pub struct AblationArgs {
    #[command(flatten)]
    pub base: CrossvalArgs,
    /// The setting to vary: patch, crop-size, mask-ratio, preset or data.
    #[arg(long)]
    pub vary: String,
    /// Its values, comma-separated.
    #[arg(long)]
    pub values: String,
}

#[derive(Args, Clone)]
#[command(
    after_help = "Methods: semapp2[:preset][/objective], mae-semapp2[:preset][/objective],\n\
    semapp[:preset][/objective], uniform, class-prior, log-linear (multi-scale class context, fitted by\n\
    maximum likelihood on the fold's training maps).\n\
    Objectives: paper (a network named without one), poisson, poisson+class-prior, poisson+log-linear, and for\n\
    --target speed mae, mae+class-prior, mae+log-linear (see `semapp train --help`), e.g. semapp2/poisson+log-linear. Options after a network: @tta (predict each window under the 8\n\
    symmetries of the square, averaged), @taper (weight overlapping windows towards their centres), @ensN\n\
    (N networks from consecutive seeds, their distributions averaged), @seedK (seeds start at seed + K),\n\
    @init=RUN (every fold's training starts from that run's weights), @shrink (each network's correction to its\n\
    prior scaled by the weight, of 0-1.5, with the lowest KL on the fold's validation maps), @mix (each\n\
    network's distribution mixed with its prior's, the prior's share, of 0-0.5, chosen the same way), @xfit (each\n\
    training map against its prior refitted without it, or without its place under --group-by scene),\n\
    @also=TARGET[+TARGET] (one network that also learns those targets, a head each, e.g. @also=stops; only\n\
    the --target head is scored; --select-by kl-first chooses its epoch on that head alone), @refit (trained\n\
    again on the training and validation maps together for the epochs chosen on the validation maps, its prior\n\
    refitted on them too; compare it with baselines fitted on the same maps: a run with --val 0), e.g.\n\
    semapp2/poisson+log-linear@ens3@tta. Variants share training runs: adding @tta to a finished run only predicts.\n\
    'blend(A,B,...)' (quoted for the shell) is the equal-weight mixture of the methods inside, their\n\
    distributions averaged, e.g. 'blend(semapp2/poisson+log-linear,semapp/poisson+log-linear)': an ensemble\n\
    across families that trains nothing of its own (its parts run first, and are reported beside it).\n\
    Every report has an information-gain column: KL(class prior) - KL(method).\n\
    CPU-sized defaults as `semapp train` (12 epochs, 24 windows per map); --paper for the paper's sizes.\n\
    A killed run resumes from its finished (fold, method) pairs when started again with the same arguments.\n\n\
    Examples:\n  semapp eval crossval --data data/sdd13 --loglinear-routes --out results/sdd13   \
    # the default methods\n  \
    semapp eval crossval --data data/sdd13 --models semapp2,mae-semapp2,semapp,uniform,class-prior \\\n    \
    --epochs 5 --cnn-epochs 2 --crops-per-scene 16 --out results/sdd13-occupancy   # the paper's objectives"
)]
pub struct CrossvalArgs {
    /// Dataset directory.
    #[arg(long)]
    pub data: PathBuf,
    /// Comma-separated methods. Default: semapp2 tiny correcting the log-linear model
    /// (semapp2/poisson+log-linear; semapp2/mae+log-linear for speed) beside the three
    /// baselines it must beat: uniform, class-prior, log-linear.
    #[arg(long)]
    pub models: Option<String>,
    /// Ground truth to predict and score: occupancy, dwell, stops (distributions: KL, EMD) or
    /// speed (m/s errors on the cells where someone passed).
    #[arg(long, default_value = "occupancy")]
    pub target: Target,
    /// Output directory (reports, figures, per-fold runs); rerun with the same arguments to resume.
    #[arg(long)]
    pub out: PathBuf,
    /// Run only this fold (0-based, in --folds order) and write no report: one task of many
    /// sharing --out (a Slurm array sets SLURM_ARRAY_TASK_ID); `semapp eval report` merges.
    #[arg(long, env = "SLURM_ARRAY_TASK_ID")]
    pub fold_index: Option<usize>,
    /// Test maps (default: every map with ground truth; maps smaller than a crop are
    /// predicted zero-padded, and never used for training).
    #[arg(long)]
    pub folds: Option<String>,
    /// Leave these maps out as test maps (the paper never tested on gates0: --exclude-folds stanford_gates0).
    #[arg(long)]
    pub exclude_folds: Option<String>,
    /// Validation maps per fold, drawn by seed from the non-test maps (the paper: 3).
    #[arg(long, default_value_t = 3)]
    pub val: usize,
    #[command(flatten)]
    pub flags: crate::train::TrainingFlags,
    /// Sliding-window stride for whole-map prediction (default: crop / 4).
    #[arg(long)]
    pub stride: Option<usize>,
    /// Spatial EMD with Euclidean ground distance (default Manhattan, exact).
    #[arg(long)]
    pub euclidean: bool,
    /// What a fold leaves out besides its test map: "map" (leave-one-map-out, the paper) or
    /// "scene" (also every other view of the same place: coupa0-3, gates0-6, hyang2-4 are
    /// videos of one place each, so "map" lets a model memorise a sibling of its test map).
    #[arg(long, default_value = "map")]
    pub group_by: GroupBy,
    /// What the validation maps are drawn as: "map" (any --val maps), or "scene" (whole places
    /// of at most --val maps together, so that the best epoch, @shrink and @mix are chosen on
    /// places no training map shows; the rest of a place that does not fit trains).
    #[arg(long, default_value = "map")]
    pub val_by: GroupBy,
    /// L2 penalty of the log-linear baseline (on standardised features).
    #[arg(long, default_value_t = LogLinearConfig::default().l2)]
    pub loglinear_l2: f64,
    /// Radii (m) of the log-linear baseline's context features, comma-separated.
    #[arg(long, default_value = "1,2,4,8,16")]
    pub loglinear_radii: String,
    /// The log-linear baseline corrects the class prior (its log-density as a fixed offset)
    /// instead of starting from a uniform map.
    #[arg(long)]
    pub loglinear_on_class_prior: bool,
    /// The log-linear baseline (and the networks' log-linear prior) also knows where the
    /// cheapest routes between each map's border and its entrances run, along the class
    /// prior's density (the flow averaged over 1.6 m; a few seconds per fold).
    #[arg(long)]
    pub loglinear_routes: bool,
    /// With --loglinear-routes: radii (m) over which the route flow is averaged, one feature
    /// each, comma-separated (default 1.6).
    #[arg(long, requires = "loglinear_routes")]
    pub loglinear_route_radii: Option<String>,
}

impl CrossvalArgs {
    /// `--models`, or the default for `--target`.
    pub fn models(&self) -> String {
        self.models.clone().unwrap_or_else(|| {
            let objective = if self.target.is_distribution() {
                "poisson"
            } else {
                "mae"
            };
            format!("semapp2/{objective}+log-linear,uniform,class-prior,log-linear")
        })
    }
}

/// Every network of a `--models` list with its preset replaced by `preset`
/// (`semapp2:tiny/poisson+log-linear@tta` -> `semapp2:small/poisson+log-linear@tta`).
fn with_preset(models: &str, preset: &str) -> String {
    split_methods(models)
        .iter()
        .map(|m| match m.as_str() {
            "uniform" | "class-prior" | "log-linear" => m.clone(),
            blend if blend.starts_with("blend(") => {
                let inner = blend.trim_start_matches("blend(").trim_end_matches(')');
                format!("blend({})", with_preset(inner, preset))
            }
            net => {
                let (head, tail) = net.split_at(net.find(['/', '@']).unwrap_or(net.len()));
                let kind = head.split(':').next().unwrap_or(head);
                format!("{kind}:{preset}{tail}")
            }
        })
        .collect::<Vec<_>>()
        .join(",")
}

impl CrossvalObserver for BarObserver {
    fn on_task(&self, fold: usize, folds: usize, test: &str, method: &str, resumed: bool) {
        if !resumed {
            println!("fold {}/{folds} test {test}: {method}", fold + 1);
        }
    }
    fn on_result(&self, r: &MapResult) {
        println!("    {}  ({:.0} s)", r.metrics.describe(), r.seconds);
    }
}

pub fn run(cmd: EvalCommand) -> Result<()> {
    match cmd {
        EvalCommand::Crossval(a) if a.fold_index.is_some() => {
            let start = Instant::now();
            let results = crossval_fold(&a)?;
            println!(
                "fold done in {:.1} min: {} results in {}; `semapp eval report {}` merges them",
                start.elapsed().as_secs_f64() / 60.0,
                results.len(),
                a.out.display(),
                a.out.display()
            );
            Ok(())
        }
        EvalCommand::Report { dir, partial } => {
            let report = merge_report(&dir, partial)?;
            println!(
                "{} results; report in {}",
                report.per_map.len(),
                dir.join("report.md").display()
            );
            Ok(())
        }
        EvalCommand::Crossval(a) => {
            let start = Instant::now();
            let report = crossval(&a)?;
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
        EvalCommand::Ablation(a) => ablation(&a),
    }
}

fn ablation(a: &AblationArgs) -> Result<()> {
    if let Some(i) = a.base.fold_index {
        bail!(
            "--fold-index {i} (or SLURM_ARRAY_TASK_ID) runs one fold of one cross-validation: \
             run each value of the ablation as its own `semapp eval crossval` array"
        );
    }
    let values = list(&a.values);
    if values.is_empty() {
        bail!("--values lists nothing");
    }
    let mut table = format!(
        "# Ablation: {} ({})\n\nEach row is a full leave-one-map-out cross-validation; mean ± \
         population std over its test maps (metrics as in each run's report.md).\n\n{}",
        a.vary,
        a.base.target,
        summary_table_header(a.base.target, &[a.vary.as_str()])
    );
    let start = Instant::now();
    for v in &values {
        let mut c = a.base.clone();
        let bad = |e: String| anyhow::anyhow!("--values: {e}");
        match a.vary.as_str() {
            "patch" => c.flags.patch = crate::train::patch_side(v).map_err(bad)?,
            "crop-size" => c.flags.crop_size = crate::train::crop_side(v).map_err(bad)?,
            "mask-ratio" => c.flags.mask_ratio = crate::train::mask_ratio(v).map_err(bad)?,
            "preset" => {
                c.models = Some(with_preset(&c.models(), v));
            }
            "data" => c.data = PathBuf::from(v),
            other => bail!("--vary {other}: use patch, crop-size, mask-ratio, preset or data"),
        }
        let tag: String = v
            .chars()
            .map(|ch| {
                if ch.is_ascii_alphanumeric() || ch == '.' {
                    ch
                } else {
                    '_'
                }
            })
            .collect();
        c.out = a.base.out.join(format!("{}-{tag}", a.vary));
        println!("== {} = {v}", a.vary);
        let report = crossval(&c)?;
        for s in &report.summary {
            table.push_str(&format!("| {v} | {} |\n", s.table_cells(a.base.target)));
        }
    }
    std::fs::create_dir_all(&a.base.out)?;
    let path = a.base.out.join("ablation.md");
    std::fs::write(&path, &table)?;
    println!("{table}");
    println!(
        "done in {:.1} min; table in {}",
        start.elapsed().as_secs_f64() / 60.0,
        path.display()
    );
    Ok(())
}

/// `methods` with every part of a blend that is not listed before it
/// inserted just before it: the blend mixes their predictions, and the
/// report shows each part beside the blend.
fn with_blend_parts(methods: Vec<Method>) -> Vec<Method> {
    let mut out: Vec<Method> = Vec::new();
    for m in &methods {
        if let Method::Blend { parts } = m {
            for p in parts {
                if !out.contains(p) {
                    out.push(p.clone());
                }
            }
        }
        if !out.contains(m) {
            out.push(m.clone());
        }
    }
    out
}

/// Comma-separated positive radii in metres (flag `flag`).
fn radii(spec: &str, flag: &str) -> Result<Vec<f64>> {
    list(spec)
        .iter()
        .map(|r| match r.parse::<f64>() {
            Ok(v) if v > 0.0 && v.is_finite() => Ok(v),
            _ => bail!("{flag} {r}: each radius must be a positive number of metres"),
        })
        .collect()
}

fn loglinear_config(a: &CrossvalArgs) -> Result<LogLinearConfig> {
    let radii_m = radii(&a.loglinear_radii, "--loglinear-radii")?;
    if !(a.loglinear_l2 > 0.0 && a.loglinear_l2.is_finite()) {
        bail!(
            "--loglinear-l2 {}: must be positive (the features are collinear without it)",
            a.loglinear_l2
        );
    }
    let routes = match (&a.loglinear_routes, &a.loglinear_route_radii) {
        (false, _) => None,
        (true, None) => Some(RouteConfig::default()),
        (true, Some(spec)) => {
            let radii_m = radii(spec, "--loglinear-route-radii")?;
            if radii_m.is_empty() {
                bail!("--loglinear-route-radii: give at least one radius (m)");
            }
            Some(RouteConfig {
                radii_m,
                ..RouteConfig::default()
            })
        }
    };
    Ok(LogLinearConfig {
        radii_m,
        l2: a.loglinear_l2,
        on_class_prior: a.loglinear_on_class_prior,
        routes,
        ..LogLinearConfig::default()
    })
}

pub(crate) fn crossval(a: &CrossvalArgs) -> Result<semapp_core::eval::report::CrossvalReport> {
    let (cfg, scenes, device) = crossval_setup(a)?;
    let progress = BarObserver::new();
    Ok(run_crossval(&cfg, &scenes, &a.out, device, &progress)?)
}

/// The configuration, scenes and device a cross-validation's flags describe.
fn crossval_setup(
    a: &CrossvalArgs,
) -> Result<(CrossvalConfig, Vec<Scene>, semapp_core::models::Device)> {
    let device = crate::device()?;
    let names = list_scenes(&a.data)?;
    let scenes: Vec<Scene> = names
        .iter()
        .map(|n| Scene::read(&a.data.join(n)))
        .collect::<std::result::Result<_, _>>()?;
    let listed: Vec<Method> = split_methods(&a.models())
        .iter()
        .map(|m| Method::parse(m, a.flags.mask_ratio))
        .collect::<std::result::Result<_, _>>()?;
    let methods = with_blend_parts(listed);
    if methods.is_empty() {
        bail!("--models lists no method");
    }
    let exclude = a.exclude_folds.as_deref().map(list).unwrap_or_default();
    let folds = match &a.folds {
        Some(f) => list(f),
        None => scenes
            .iter()
            .filter(|s| s.target(a.target).is_some())
            .map(|s| s.meta.name.clone())
            .filter(|n| !exclude.contains(n))
            .collect(),
    };
    let f = &a.flags;
    let cfg = CrossvalConfig {
        methods,
        target: a.target,
        folds,
        val_count: a.val,
        seed: f.seed,
        crop_size: f.crop_size,
        patch: f.patch,
        vit_recipe: f.recipe(ModelKind::Semapp2),
        cnn_recipe: f.recipe(ModelKind::Semapp),
        crops: f.sampler(),
        symmetries: f.symmetries()?,
        val_crops_per_scene: f.val_crops,
        target_scale: f.target_scale(),
        stride: a.stride.unwrap_or((f.crop_size / 4).max(1)),
        ground: if a.euclidean {
            GroundDistanceName::Euclidean
        } else {
            GroundDistanceName::Manhattan
        },
        dataset: std::fs::canonicalize(&a.data)
            .unwrap_or_else(|_| a.data.clone())
            .display()
            .to_string(),
        group_by: a.group_by,
        val_group_by: a.val_by,
        // Only the Poisson-objective networks choose (`CrossvalConfig::selection`).
        selection: f.selection(semapp_core::objective::Objective::Poisson { prior: None }),
        cnn_dropout: f.cnn_dropout,
        vit_dropout: f.vit_dropout,
        loglinear: loglinear_config(a)?,
    };
    Ok((cfg, scenes, device))
}

fn crossval_fold(a: &CrossvalArgs) -> Result<Vec<MapResult>> {
    let (cfg, scenes, device) = crossval_setup(a)?;
    let index = a.fold_index.unwrap_or_default();
    Ok(run_fold(
        &cfg,
        &scenes,
        &a.out,
        index,
        device,
        &BarObserver::new(),
    )?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[derive(Parser)]
    struct Line {
        #[command(flatten)]
        args: CrossvalArgs,
    }

    fn args(extra: &[&str]) -> CrossvalArgs {
        let base = ["x", "--data", "d", "--out", "o"];
        Line::try_parse_from(base.iter().chain(extra).copied())
            .unwrap()
            .args
    }

    #[test]
    fn the_default_methods_are_the_measured_recipe_and_its_baselines() {
        let baselines = ",uniform,class-prior,log-linear";
        assert_eq!(
            args(&[]).models(),
            format!("semapp2/poisson+log-linear{baselines}")
        );
        assert_eq!(
            args(&["--target", "speed"]).models(),
            format!("semapp2/mae+log-linear{baselines}")
        );
        assert_eq!(args(&["--models", "uniform"]).models(), "uniform");
        // Every default method parses.
        for target in ["occupancy", "stops", "speed"] {
            for m in split_methods(&args(&["--target", target]).models()) {
                Method::parse(&m, 0.75).unwrap();
            }
        }
    }

    #[test]
    fn a_preset_ablation_keeps_each_networks_objective_and_options() {
        assert_eq!(
            with_preset(
                "semapp2/poisson+log-linear@tta, mae-semapp2:tiny,semapp:cnn31@ens2,log-linear",
                "small"
            ),
            "semapp2:small/poisson+log-linear@tta,mae-semapp2:small,semapp:small@ens2,log-linear"
        );
        assert_eq!(
            with_preset("blend(semapp2/poisson+log-linear,semapp),uniform", "small"),
            "blend(semapp2:small/poisson+log-linear,semapp:small),uniform"
        );
    }

    #[test]
    fn a_blend_brings_the_parts_it_mixes_before_it() {
        let parse = |list: &str| -> Vec<String> {
            let methods = split_methods(list)
                .iter()
                .map(|m| Method::parse(m, 0.75).unwrap())
                .collect();
            with_blend_parts(methods)
                .iter()
                .map(Method::label)
                .collect()
        };
        assert_eq!(
            parse("uniform,blend(class-prior,log-linear)"),
            [
                "uniform",
                "class-prior",
                "log-linear",
                "blend-class-prior-and-log-linear"
            ]
        );
        // A part listed already, before or after the blend, is not listed twice.
        assert_eq!(
            parse("log-linear,blend(class-prior,log-linear),class-prior"),
            [
                "log-linear",
                "class-prior",
                "blend-class-prior-and-log-linear"
            ]
        );
    }
}
