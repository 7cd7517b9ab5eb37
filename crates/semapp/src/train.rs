//! `semapp train`, and the training flags and value lists the other subcommands share.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use clap::Args;
use indicatif::ProgressBar;
use rand::seq::SliceRandom;
use rand::SeedableRng;

use semapp_core::baselines::{LogLinearConfig, PriorKind, RouteConfig};
use semapp_core::crops::{CropSampler, Symmetry};
use semapp_core::dataset::{list_scenes, GroupBy, Scene, Target};
use semapp_core::models::{device_by_name, ModelKind, ModelSpec};
use semapp_core::objective::{Objective, TargetScale};
use semapp_core::predict::Predictor;
use semapp_core::train::{EpochRecord, Recipe, Selection, TrainConfig, TrainObserver, Trainer};

#[derive(Args)]
#[command(
    after_help = "CPU-sized defaults (this is what `semapp train` does without --paper):\n  \
    the network corrects the log-linear model fitted on the training maps (Poisson loss; MAE\n  \
    for speed) and keeps the epoch with the lowest validation KL (validation loss for speed),\n  \
    24 windows per scene x 6 symmetries, 12 epochs (2 of warm-up), patience 5, batch 32,\n  \
    ViT base learning rate 1e-3 (the paper: 1e-4 over ~50x more steps).\n  \
    A tiny semapp2 on the 13 training maps of SDD takes about 20 minutes on 2 cores.\n\
    --paper: the paper's objective and sizes (300 windows per scene, 100 epochs, 20 of warm-up,\n  \
    patience 15), meant for a GPU (--device wgpu or cuda, see the README).\n\n\
    Example:\n  semapp train --data data/sdd13 --model semapp2 --preset tiny --test stanford_coupa3 --out runs/coupa3"
)]
pub struct TrainArgs {
    /// Dataset directory.
    #[arg(long, required_unless_present = "resume")]
    pub data: Option<PathBuf>,
    /// The network.
    #[arg(long, value_enum, default_value_t = ModelArg::Semapp2)]
    pub model: ModelArg,
    /// Its size: a ViT preset for semapp2 / mae-semapp2, a CNN one for
    /// semapp. Default: tiny / cnn31.
    #[arg(long, value_enum)]
    pub preset: Option<PresetArg>,
    /// Targets, comma-separated (one output channel each): occupancy, dwell, stops, speed.
    #[arg(long, value_delimiter = ',', default_value = "occupancy")]
    pub target: Vec<Target>,
    /// Held-out test scene (never used for training or validation).
    #[arg(long)]
    pub test: Option<String>,
    /// Validation scenes drawn by seed from the rest (the paper: 3).
    #[arg(long, default_value_t = 3)]
    pub val: usize,
    /// Explicit validation scenes (comma-separated), instead of drawing them.
    #[arg(long)]
    pub val_scenes: Option<String>,
    /// Explicit training scenes (comma-separated; default: all others with ground truth).
    #[arg(long)]
    pub train_scenes: Option<String>,
    /// Run directory to create.
    #[arg(long, required_unless_present = "resume")]
    pub out: Option<PathBuf>,
    /// Continue a stopped run from its last finished epoch.
    #[arg(long, conflicts_with_all = ["data", "out"])]
    pub resume: Option<PathBuf>,
    /// Start from these weights instead of a random initialisation: a run directory (its
    /// best.bpk) or a .bpk file of the same model, e.g. one pretrained on simulated cities
    /// (`semapp sim ... --import`, then `semapp train` there) to fine-tune on real maps.
    #[arg(long, conflicts_with = "resume")]
    pub init: Option<PathBuf>,
    /// What the network learns: "paper" (MSE / BCE on [0, 1] outputs, the paper's), "poisson"
    /// (a log-intensity head and a loss whose optimum is the KL optimum; targets scaled to mean 1
    /// per map), or "poisson+class-prior" / "poisson+log-linear" (the network corrects that
    /// baseline's log-intensity, fitted on the training maps; untrained, it is the baseline).
    /// For speed: "mae" (a linear head and the mean absolute error over the cells someone
    /// passed, as speed is scored; no 3 m/s cap) or "mae+class-prior" / "mae+log-linear" (a
    /// correction to that baseline's speed). Default: poisson+log-linear for occupancy, dwell and
    /// stops, mae+log-linear for speed (the recipes that beat the class prior,
    /// docs/results/sdd13-context); with --paper, paper.
    #[arg(long)]
    pub objective: Option<Objective>,
    /// With --objective poisson+log-linear (or mae+log-linear): the log-linear prior also knows where the cheapest
    /// routes between the map's border and its entrances run (route-flow features; whole-map
    /// prediction only, not --tiled).
    #[arg(long)]
    pub routes: bool,
    /// With a prior objective: train each map against the prior refitted without it (`map`)
    /// or without every map of its place (`scene`: coupa0-3 are one place), as a test map's
    /// prior never saw the test map, instead of the prior fitted on all training maps.
    #[arg(long, value_name = "map|scene")]
    pub cross_fit_prior: Option<GroupBy>,
    #[command(flatten)]
    pub flags: TrainingFlags,
}

/// Training settings shared by `train` and `eval crossval`.
#[derive(Args, Clone)]
pub struct TrainingFlags {
    /// The paper's full-size settings (for GPUs); in `semapp train` also its objective, unless
    /// --objective names another (in `eval crossval` a network's name says its objective).
    #[arg(long)]
    pub paper: bool,
    /// Maximum epochs (CPU default 12, --paper 100).
    #[arg(long, value_parser = at_least_one)]
    pub epochs: Option<usize>,
    /// Maximum epochs of the CNN (semapp), if different: on a CPU one CNN-31
    /// step costs about ten tiny-ViT steps.
    #[arg(long, value_parser = at_least_one)]
    pub cnn_epochs: Option<usize>,
    /// Dropout probability of the CNN (semapp) instead of its preset's (cnn31: 0.349, the
    /// authors'; the Tiramisu sizes: 0.2). Its dropout sits before batch norms and max-pools,
    /// which see other statistics when it is switched off to predict; 0 removes that gap.
    #[arg(long, value_parser = probability)]
    pub cnn_dropout: Option<f64>,
    /// Dropout probability of the ViTs (semapp2, mae-semapp2) while training, on the attention
    /// heads before their projection and on the MLP's hidden units in every block (default 0:
    /// none, as the paper and MAE). Switched off to validate and predict.
    #[arg(long, value_parser = probability)]
    pub vit_dropout: Option<f64>,
    /// After every epoch of the CNN, recompute its batch norms' statistics on this many
    /// batches of training windows with dropout off, as it predicts, instead of keeping the
    /// running averages of training, which saw dropout (e.g. 16; 0, the default: off).
    #[arg(long, value_name = "BATCHES")]
    pub cnn_recalibrate_bn: Option<usize>,
    /// Crops per optimiser step (default 32).
    #[arg(long, value_parser = at_least_one)]
    pub batch: Option<usize>,
    /// Windows per training scene (each gives one sample per symmetry).
    #[arg(long, value_parser = at_least_one)]
    pub crops_per_scene: Option<usize>,
    /// Windows per validation scene.
    #[arg(long, default_value_t = 16)]
    pub val_crops: usize,
    /// Crop side in cells (a multiple of the patch side, at least 8).
    #[arg(long, default_value_t = 64, value_parser = crop_side)]
    pub crop_size: usize,
    /// ViT patch side in cells.
    #[arg(long, default_value_t = 8, value_parser = patch_side)]
    pub patch: usize,
    /// Fraction of patches masked while training mae-semapp2 (0 <= r < 1).
    #[arg(long, default_value_t = 0.75, value_parser = mask_ratio)]
    pub mask_ratio: f64,
    /// "paper" (identity, 3 rotations, 2 flips), "all", "none", or a list
    /// of id, rot90, rot180, rot270, fliph, flipv, transpose, antitranspose.
    #[arg(long, default_value = "paper", value_parser = symmetry_list)]
    pub symmetries: SymmetryList,
    /// Base learning rate (absolute = base x batch / 256 for the ViTs).
    #[arg(long, value_parser = positive)]
    pub lr: Option<f64>,
    /// Warm-up epochs of the ViTs' learning rate (CPU default 2, --paper 20).
    #[arg(long, value_parser = non_negative)]
    pub warmup: Option<f64>,
    /// Stop after this many epochs without a better validation loss (CPU 5, --paper 15; 0: never).
    #[arg(long)]
    pub patience: Option<usize>,
    /// Training targets of the paper's objective. The Poisson objective always scales each
    /// map to mean 1.
    #[arg(long, value_enum, default_value_t = ScaleArg::Max)]
    pub target_scale: ScaleArg,
    /// Best epoch and early stopping by. Default: "kl" for the Poisson objective, "loss"
    /// otherwise. In `eval crossval` it applies to the Poisson-objective networks; the paper's
    /// and the MAE objective (speed) keep "loss".
    #[arg(long, value_enum)]
    pub select_by: Option<SelectBy>,
    /// Seed of the split, crops, initialisation, shuffling and masks.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
}

/// `--target-scale`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum ScaleArg {
    /// Each map divided by its maximum.
    Max,
    /// Each map summing to 1 (the paper's ViT).
    Sum,
    /// Square root of the max-scaled map, predictions squared back (a Hellinger loss).
    Sqrt,
}

/// `--select-by`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum SelectBy {
    /// Validation loss on fixed windows.
    Loss,
    /// KL of whole-map predictions of the validation maps, the score (distributions only; its
    /// mean over the targets).
    Kl,
    /// The same KL of the first target alone, the other targets auxiliary (in `eval crossval`:
    /// of the scored target, for networks that learn more with @also).
    KlFirst,
}

/// `--model`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum ModelArg {
    /// The ViT autoencoder of Falqueto et al. 2024.
    #[value(alias = "vit")]
    Semapp2,
    /// semapp2 trained on masked patches (MAE).
    #[value(name = "mae-semapp2", alias = "mae")]
    MaeSemapp2,
    /// The FC-DenseNet CNN of Rudenko et al. 2021.
    #[value(alias = "cnn")]
    Semapp,
}

impl ModelArg {
    pub fn kind(self) -> ModelKind {
        match self {
            ModelArg::Semapp2 => ModelKind::Semapp2,
            ModelArg::MaeSemapp2 => ModelKind::MaeSemapp2,
            ModelArg::Semapp => ModelKind::Semapp,
        }
    }
}

/// `--preset`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum PresetArg {
    /// ViT, embedding 192, depth 6 (the CPU default).
    Tiny,
    /// ViT, embedding 384, depth 12.
    Small,
    /// ViT, embedding 768, depth 12.
    Base,
    /// ViT, embedding 1024, depth 24, decoder depth 8.
    Large,
    /// ViT large with the paper's decoder of depth 1.
    LargePaper,
    /// ViT, embedding 1280, depth 32.
    Huge,
    /// FC-DenseNet with 31 layers (the CPU default).
    Cnn31,
    Fcdensenet56,
    Fcdensenet67,
    Fcdensenet103,
}

impl PresetArg {
    fn is_cnn(self) -> bool {
        matches!(
            self,
            PresetArg::Cnn31
                | PresetArg::Fcdensenet56
                | PresetArg::Fcdensenet67
                | PresetArg::Fcdensenet103
        )
    }

    /// The preset's name for `kind`, or its default; a CNN preset for a ViT
    /// (or the reverse) is refused before any work.
    pub fn for_model(preset: Option<Self>, kind: ModelKind) -> Result<String> {
        let Some(p) = preset else {
            return Ok(kind.default_preset().to_owned());
        };
        let name = clap::ValueEnum::to_possible_value(&p)
            .map(|v| v.get_name().to_owned())
            .unwrap_or_default();
        if p.is_cnn() != (kind == ModelKind::Semapp) {
            bail!(
                "--preset {name} is a {} preset; {kind} takes {}",
                if p.is_cnn() { "CNN" } else { "ViT" },
                if kind == ModelKind::Semapp {
                    "cnn31, fcdensenet56, fcdensenet67 or fcdensenet103"
                } else {
                    "tiny, small, base, large, large-paper or huge"
                }
            );
        }
        Ok(name)
    }
}

/// `--device`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum DeviceArg {
    /// burn's CPU backend.
    Flex,
    /// Vulkan / Metal / DX12 (a build with --features wgpu).
    Wgpu,
    /// NVIDIA CUDA (a build with --features cuda).
    Cuda,
    /// The best backend this build has.
    Auto,
}

impl DeviceArg {
    pub fn device(self) -> Result<semapp_core::models::Device> {
        let name = match self {
            DeviceArg::Flex => "flex",
            DeviceArg::Wgpu => "wgpu",
            DeviceArg::Cuda => "cuda",
            DeviceArg::Auto => "auto",
        };
        Ok(device_by_name(name)?)
    }
}

/// A list of symmetries of the square, checked when the command line is parsed.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct SymmetryList(pub Vec<Symmetry>);

pub(crate) fn symmetry_list(s: &str) -> std::result::Result<SymmetryList, String> {
    Symmetry::parse_list(s)
        .map(SymmetryList)
        .map_err(|e| e.to_string())
}

pub(crate) fn at_least_one(s: &str) -> std::result::Result<usize, String> {
    match s.parse::<usize>() {
        Ok(n) if n >= 1 => Ok(n),
        _ => Err(format!("\"{s}\" is not a whole number of at least 1")),
    }
}

pub(crate) fn crop_side(s: &str) -> std::result::Result<usize, String> {
    match s.parse::<usize>() {
        Ok(n) if n >= 8 => Ok(n),
        _ => Err(format!("\"{s}\" is not a crop side of at least 8 cells")),
    }
}

pub(crate) fn patch_side(s: &str) -> std::result::Result<usize, String> {
    match s.parse::<usize>() {
        Ok(n @ (4 | 8 | 16 | 32)) => Ok(n),
        _ => Err(format!("\"{s}\" is not a patch side: use 4, 8, 16 or 32")),
    }
}

pub(crate) fn mask_ratio(s: &str) -> std::result::Result<f64, String> {
    match s.parse::<f64>() {
        Ok(r) if (0.0..1.0).contains(&r) => Ok(r),
        _ => Err(format!("\"{s}\" is not a mask ratio in [0, 1)")),
    }
}

pub(crate) fn positive(s: &str) -> std::result::Result<f64, String> {
    match s.parse::<f64>() {
        Ok(v) if v > 0.0 && v.is_finite() => Ok(v),
        _ => Err(format!("\"{s}\" is not a positive number")),
    }
}

pub(crate) fn probability(s: &str) -> std::result::Result<f64, String> {
    match s.parse::<f64>() {
        Ok(p) if (0.0..1.0).contains(&p) => Ok(p),
        _ => Err(format!("\"{s}\" is not a probability in [0, 1)")),
    }
}

fn non_negative(s: &str) -> std::result::Result<f64, String> {
    match s.parse::<f64>() {
        Ok(v) if v >= 0.0 && v.is_finite() => Ok(v),
        _ => Err(format!("\"{s}\" is not a non-negative number")),
    }
}

impl TrainingFlags {
    /// The recipe: CPU-sized unless `--paper`, then the explicit overrides.
    pub fn recipe(&self, kind: ModelKind) -> Recipe {
        let mut r = if self.paper {
            Recipe::for_kind(kind)
        } else {
            Recipe::cpu_sized(kind)
        };
        if let Some(e) = self.epochs {
            r.epochs = e;
        }
        if let (ModelKind::Semapp, Some(e)) = (kind, self.cnn_epochs) {
            r.epochs = e;
        }
        if let (ModelKind::Semapp, Some(n)) = (kind, self.cnn_recalibrate_bn) {
            r.bn_recalibration_batches = n;
        }
        if let Some(b) = self.batch {
            r.batch_size = b;
        }
        if let Some(lr) = self.lr {
            r.base_lr = lr;
        }
        if let Some(w) = self.warmup {
            r.warmup_epochs = w;
        }
        if let Some(p) = self.patience {
            r.patience = p;
        }
        r
    }

    pub fn sampler(&self) -> CropSampler {
        CropSampler {
            size: self.crop_size,
            per_scene: self
                .crops_per_scene
                .unwrap_or(if self.paper { 300 } else { 24 }),
            min_mass: 0.0,
            seed: self.seed,
        }
    }

    pub fn symmetries(&self) -> Result<Vec<Symmetry>> {
        Ok(self.symmetries.0.clone())
    }

    /// How networks trained with `objective` pick their best epoch: as asked,
    /// else by validation KL (the score) under the Poisson objective, by
    /// validation loss under the others, as the paper.
    pub fn selection(&self, objective: Objective) -> Selection {
        match self.select_by {
            Some(SelectBy::Loss) => Selection::ValLoss,
            Some(SelectBy::Kl) => Selection::ValKl,
            Some(SelectBy::KlFirst) => Selection::ValKlFirst,
            None if matches!(objective, Objective::Poisson { .. }) => Selection::ValKl,
            None => Selection::ValLoss,
        }
    }

    pub fn target_scale(&self) -> TargetScale {
        match self.target_scale {
            ScaleArg::Max => TargetScale::Max,
            ScaleArg::Sum => TargetScale::Sum,
            ScaleArg::Sqrt => TargetScale::SqrtMax,
        }
    }
}

/// A comma-separated list, trimmed, without empty items.
pub(crate) fn list(spec: &str) -> Vec<String> {
    spec.split(',')
        .map(|s| s.trim().to_owned())
        .filter(|s| !s.is_empty())
        .collect()
}

fn read_scenes(data: &Path) -> Result<Vec<Scene>> {
    let names = list_scenes(data)?;
    names
        .iter()
        .map(|n| Scene::read(&data.join(n)).with_context(|| format!("reading scene {n}")))
        .collect()
}

/// Prints one progress bar per epoch and a line per finished epoch.
pub(crate) struct BarObserver {
    bar: std::cell::RefCell<Option<ProgressBar>>,
}

impl BarObserver {
    pub(crate) fn new() -> Self {
        Self {
            bar: std::cell::RefCell::new(None),
        }
    }
}

impl TrainObserver for BarObserver {
    fn on_epoch_start(&self, epoch: usize, epochs: usize, steps: usize) {
        let bar = crate::progress_bar(steps as u64, &format!("epoch {}/{}", epoch + 1, epochs));
        *self.bar.borrow_mut() = Some(bar);
    }
    fn on_step(&self, _step: usize, loss: f64, lr: f64) {
        if let Some(b) = self.bar.borrow().as_ref() {
            b.set_message(format!("loss {loss:.5} lr {lr:.2e}"));
            b.inc(1);
        }
    }
    fn on_epoch_end(&self, r: &EpochRecord, improved: bool) {
        if let Some(b) = self.bar.borrow_mut().take() {
            b.finish_and_clear();
        }
        println!(
            "epoch {:>3}  train {:.6}  val {:.6}{}{}  lr {:.2e}  {:.0} s",
            r.epoch,
            r.train_loss,
            r.val_loss,
            r.val_kl
                .map_or(String::new(), |kl| format!("  val KL {kl:.4}")),
            if improved { " *" } else { "  " },
            r.lr,
            r.seconds
        );
    }
}

pub fn train(args: TrainArgs) -> Result<()> {
    let device = crate::device()?;
    let observer = BarObserver::new();
    if let Some(dir) = &args.resume {
        let trainer = Trainer::open(dir, device)?;
        let scenes = read_scenes(Path::new(&trainer.config.dataset))?;
        let done = trainer.state()?.map_or(0, |s| s.epochs_done);
        println!("resuming {} after epoch {done}", dir.display());
        let state = trainer.run(&scenes, &observer)?;
        println!(
            "best val loss {:.6} at epoch {}; weights in {}",
            state.best_val,
            state.best_epoch,
            dir.join("best.bpk").display()
        );
        return choose_correction(&trainer, &scenes);
    }
    let (Some(data), Some(out)) = (&args.data, &args.out) else {
        bail!("--data and --out are required (or --resume)");
    };
    let kind = args.model.kind();
    let preset = PresetArg::for_model(args.preset, kind)?;
    let objective = objective_for(args.objective, args.flags.paper, &args.target)?;
    if args.routes && objective.prior() != Some(PriorKind::LogLinear) {
        bail!(
            "--routes adds route features to the log-linear prior: use it with \
             --objective poisson+log-linear (mae+log-linear for speed)"
        );
    }
    let targets = args.target.clone();
    let scenes = read_scenes(data)?;
    let with_gt: Vec<&Scene> = scenes
        .iter()
        .filter(|s| targets.iter().all(|&t| s.target(t).is_some()))
        .collect();
    let fits =
        |s: &&Scene| s.meta.width >= args.flags.crop_size && s.meta.height >= args.flags.crop_size;
    if let Some(t) = &args.test {
        if !scenes.iter().any(|s| &s.meta.name == t) {
            bail!("test scene {t} is not in {}", data.display());
        }
    }
    let mut pool: Vec<String> = with_gt
        .iter()
        .filter(|s| Some(&s.meta.name) != args.test.as_ref())
        .filter(|s| {
            let ok = fits(s);
            if !ok {
                println!(
                    "skipping {}: {}x{} cells is smaller than a {} crop",
                    s.meta.name, s.meta.width, s.meta.height, args.flags.crop_size
                );
            }
            ok
        })
        .map(|s| s.meta.name.clone())
        .collect();
    let val_scenes = match &args.val_scenes {
        Some(v) => list(v),
        None => {
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(args.flags.seed);
            pool.shuffle(&mut rng);
            pool.iter().take(args.val).cloned().collect()
        }
    };
    let train_scenes = match &args.train_scenes {
        Some(t) => list(t),
        None => {
            let mut t: Vec<String> = pool
                .iter()
                .filter(|n| !val_scenes.contains(n))
                .cloned()
                .collect();
            t.sort();
            t
        }
    };
    if train_scenes.is_empty() {
        bail!(
            "no training scene left (scenes with {} ground truth that fit a {} crop)",
            targets
                .iter()
                .map(|t| t.name())
                .collect::<Vec<_>>()
                .join(" and "),
            args.flags.crop_size
        );
    }
    let in_channels = scenes[0].semantics.channels();
    let spec = ModelSpec::new(
        kind,
        &preset,
        in_channels,
        targets,
        args.flags.crop_size,
        args.flags.patch,
        args.flags.mask_ratio,
    )?;
    let spec = match (args.flags.cnn_dropout, args.flags.vit_dropout) {
        (Some(p), _) if kind == ModelKind::Semapp => spec.with_dropout(p)?,
        (Some(_), _) => bail!("--cnn-dropout sets the CNN's dropout; use --vit-dropout for {kind}"),
        (_, Some(_)) if kind == ModelKind::Semapp => {
            bail!("--vit-dropout sets the ViTs' dropout; use --cnn-dropout for semapp")
        }
        (_, Some(p)) => spec.with_dropout(p)?,
        (None, None) => spec,
    };
    let recipe = args.flags.recipe(kind);
    let poisson = matches!(objective, Objective::Poisson { .. });
    let target_scale = if poisson {
        TargetScale::Mean
    } else {
        args.flags.target_scale()
    };
    let mut crops = args.flags.sampler();
    if poisson {
        // Windows nobody crossed teach "nobody walks here".
        crops.min_mass = -1.0;
    }
    let config = TrainConfig {
        model: spec,
        recipe,
        crops,
        symmetries: args.flags.symmetries()?,
        val_crops_per_scene: args.flags.val_crops,
        target_scale,
        train_scenes,
        val_scenes,
        seed: args.flags.seed,
        dataset: std::fs::canonicalize(data)
            .unwrap_or_else(|_| data.clone())
            .display()
            .to_string(),
        objective,
        selection: args.flags.selection(objective),
        val_stride: (args.flags.crop_size / 4).max(1),
        loglinear: LogLinearConfig {
            routes: args.routes.then(RouteConfig::default),
            ..LogLinearConfig::default()
        },
        init: args
            .init
            .as_deref()
            .map(semapp_core::train::initial_weights),
        cross_fit_prior: args.cross_fit_prior,
    };
    println!(
        "{} ({}) on {}: train {:?}, validate {:?}{}",
        config.model.kind,
        config.model.preset,
        config
            .model
            .targets
            .iter()
            .map(|t| t.name())
            .collect::<Vec<_>>()
            .join("+"),
        config.train_scenes,
        config.val_scenes,
        args.test
            .as_ref()
            .map_or(String::new(), |t| format!(", test {t} held out"))
    );
    let trainer = Trainer::create(config, out, device)?;
    let start = Instant::now();
    let state = trainer.run(&scenes, &observer)?;
    println!(
        "done in {:.1} min: best val loss {:.6} at epoch {}{}; run in {}",
        start.elapsed().as_secs_f64() / 60.0,
        state.best_val,
        state.best_epoch,
        if state.stopped_early {
            " (stopped early)"
        } else {
            ""
        },
        out.display()
    );
    choose_correction(&trainer, &scenes)
}

/// The objective `semapp train` trains `targets` with: the one asked for, the
/// paper's under `--paper`, else the recipe measured best for the kind of
/// target (a Poisson correction to the log-linear model for distributions,
/// an MAE correction to it for speed).
pub(crate) fn objective_for(
    asked: Option<Objective>,
    paper: bool,
    targets: &[Target],
) -> Result<Objective> {
    if let Some(o) = asked {
        return Ok(o);
    }
    if paper {
        return Ok(Objective::Paper);
    }
    let prior = Some(PriorKind::LogLinear);
    let distributions: Vec<&str> = targets
        .iter()
        .filter(|t| t.is_distribution())
        .map(|t| t.name())
        .collect();
    if distributions.len() == targets.len() {
        Ok(Objective::Poisson { prior })
    } else if distributions.is_empty() {
        Ok(Objective::Mae { prior })
    } else {
        bail!(
            "{} and speed are trained with different objectives (poisson+log-linear and \
             mae+log-linear): train them in separate runs, or together with --objective paper",
            distributions.join(", ")
        )
    }
}

/// For a run that corrects a prior and has validation maps: the weight on
/// its correction with the lowest validation KL, saved in the run for
/// `semapp predict --correction-weight auto`.
fn choose_correction(trainer: &Trainer, scenes: &[Scene]) -> Result<()> {
    let cfg = &trainer.config;
    if cfg.objective.prior().is_none() || cfg.val_scenes.is_empty() {
        return Ok(());
    }
    if !cfg.model.targets.iter().any(|t| t.is_distribution()) {
        return Ok(());
    }
    let predictor = Predictor::load(&trainer.dir, false, crate::device()?)?;
    let choice = predictor
        .choose_for_run(&trainer.dir, scenes)
        .context("choosing the correction weight on the validation maps")?;
    let kl = |w: f64| {
        choice
            .tried
            .iter()
            .find(|t| t.0 == w)
            .map_or(f64::NAN, |t| t.1)
    };
    println!(
        "correction weight {} has the lowest validation KL ({:.4}; as trained {:.4}, the prior {:.4}); \
         `semapp predict --correction-weight auto` uses it",
        choice.weight,
        kl(choice.weight),
        kl(1.0),
        kl(0.0)
    );
    Ok(())
}

pub(crate) fn save_png(img: &image::RgbImage, path: &Path) -> Result<()> {
    img.save(path)
        .with_context(|| format!("writing {}", path.display()))
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[derive(Parser)]
    struct Line {
        #[command(flatten)]
        flags: TrainingFlags,
    }

    #[test]
    fn the_default_objective_is_the_measured_recipe_for_each_kind_of_target() {
        let ll = Some(PriorKind::LogLinear);
        let default = |paper, targets: &[Target]| objective_for(None, paper, targets).unwrap();
        assert_eq!(
            default(false, &[Target::Occupancy, Target::Stops]),
            Objective::Poisson { prior: ll }
        );
        assert_eq!(
            default(false, &[Target::Speed]),
            Objective::Mae { prior: ll }
        );
        assert_eq!(
            default(true, &[Target::Occupancy, Target::Speed]),
            Objective::Paper
        );
        let asked = Objective::Poisson { prior: None };
        assert_eq!(
            objective_for(Some(asked), true, &[Target::Occupancy]).unwrap(),
            asked
        );
        let e = objective_for(None, false, &[Target::Dwell, Target::Stops, Target::Speed])
            .unwrap_err()
            .to_string();
        assert!(e.starts_with("dwell, stops and speed"), "{e}");
    }

    #[test]
    fn epochs_are_chosen_by_the_score_under_the_poisson_objective_unless_asked() {
        let flags = |args: &[&str]| {
            Line::try_parse_from(std::iter::once("x").chain(args.iter().copied()))
                .unwrap()
                .flags
        };
        let poisson = Objective::Poisson { prior: None };
        let mae = Objective::Mae { prior: None };
        assert_eq!(flags(&[]).selection(poisson), Selection::ValKl);
        assert_eq!(flags(&[]).selection(Objective::Paper), Selection::ValLoss);
        assert_eq!(flags(&[]).selection(mae), Selection::ValLoss);
        let loss = flags(&["--select-by", "loss"]);
        assert_eq!(loss.selection(poisson), Selection::ValLoss);
        let kl = flags(&["--select-by", "kl"]);
        assert_eq!(kl.selection(Objective::Paper), Selection::ValKl);
    }
}
