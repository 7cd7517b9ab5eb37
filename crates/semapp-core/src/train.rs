//! Training: crops from training scenes, the paper's recipe (AdamW, warm-up
//! then half-cycle cosine, early stopping, best checkpoint) for the ViTs and the
//! authors' recipe for the CNN (Adam with exponential decay, binary cross
//! entropy), atomic checkpoints and exact resumption.
//!
//! A run directory holds `config.json` (everything needed to repeat the run),
//! `metrics.csv` (one row per epoch), `loss.png`, `best.bpk` (the best
//! weights by validation loss), and `last.bpk` + `last-optim.bpk` +
//! `state.json` (where `--resume` continues from).

use std::path::{Path, PathBuf};
use std::time::Instant;

use burn::module::{ModuleVisitor, Param, ParamGroup, ParamId};
use burn::optim::decay::WeightDecayConfig;
use burn::optim::{AdamConfig, GradientsParams, ModuleOptimizer};
use burn::prelude::*;
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::baselines::{BaselineError, LogLinearConfig, NetworkPrior};
use crate::crops::{extract, CropSampler, CropWindow, Symmetry};
use crate::dataset::{GroupBy, Scene, Target};
use crate::grid::{Grid, Layers};
use crate::io::{self as fsio, IoError};
use crate::models::vit::mask_rng;
use crate::models::{batch_tensor, ModelKind, ModelSpec, ModelsError, Network, PatchMask};
use crate::objective::{objective_loss, output, scale_target, Objective, TargetScale};
use crate::predict::{prior_offsets, MapPredictor, PredictError, Stitching, PRIOR_FILE};

#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    #[error(transparent)]
    Models(#[from] ModelsError),
    #[error(transparent)]
    Crops(#[from] crate::crops::CropsError),
    #[error(transparent)]
    Io(#[from] IoError),
    #[error("{path}: {message}")]
    Run { path: PathBuf, message: String },
    #[error("invalid training setup: {0}")]
    Setup(String),
    #[error("fitting the prior: {0}")]
    Prior(#[from] BaselineError),
    #[error(transparent)]
    Metrics(#[from] crate::metrics::MetricsError),
    #[error(transparent)]
    Predict(#[from] PredictError),
}

pub use crate::kernels::adamw::FusedAdamW;

type Result<T> = std::result::Result<T, TrainError>;

/// The optimiser recipe.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Recipe {
    pub epochs: usize,
    pub batch_size: usize,
    /// Base learning rate; the absolute rate is `base_lr * batch / 256` (MAE's rule).
    pub base_lr: f64,
    pub min_lr: f64,
    pub warmup_epochs: f64,
    pub weight_decay: f64,
    pub beta1: f64,
    pub beta2: f64,
    /// Stop when the validation loss has not improved for this many epochs (0: never).
    pub patience: usize,
    /// CNN only: multiply the learning rate by this every `decay_every` steps.
    pub decay_rate: f64,
    pub decay_every: usize,
    /// After every epoch, recompute the batch norms' statistics on this many
    /// batches of training windows with dropout off, as the network will
    /// predict (the CNN; 0: keep the running averages of training).
    #[serde(default)]
    pub bn_recalibration_batches: usize,
}

impl Recipe {
    /// The paper's ViT recipe.
    pub fn paper_vit() -> Self {
        Self {
            epochs: 100,
            batch_size: 32,
            base_lr: 1e-4,
            min_lr: 0.0,
            warmup_epochs: 20.0,
            weight_decay: 0.3,
            beta1: 0.9,
            beta2: 0.95,
            patience: 15,
            decay_rate: 1.0,
            decay_every: 1,
            bn_recalibration_batches: 0,
        }
    }

    /// The authors' CNN recipe: Adam, lr 1.51e-4 decaying x0.9985 every 10
    /// steps, L2 weight decay 4.58e-5 (their hyper-parameter search's values).
    pub fn paper_cnn() -> Self {
        Self {
            epochs: 100,
            batch_size: 32,
            base_lr: 1.51e-4,
            min_lr: 0.0,
            warmup_epochs: 0.0,
            weight_decay: 4.58e-5,
            beta1: 0.9,
            beta2: 0.999,
            patience: 15,
            decay_rate: 0.9985,
            decay_every: 10,
            bn_recalibration_batches: 0,
        }
    }

    /// The paper's recipe for `kind`.
    pub fn for_kind(kind: ModelKind) -> Self {
        match kind {
            ModelKind::Semapp => Self::paper_cnn(),
            _ => Self::paper_vit(),
        }
    }

    /// CPU-sized: 12 epochs, patience 5, and for the ViTs 2 warm-up epochs
    /// and base lr 1e-3 (absolute 1.25e-4 at batch 32). A few hundred steps
    /// instead of the paper's ~10^4; at the paper's 1e-4 the model barely
    /// moves in that many (see docs/models.md).
    pub fn cpu_sized(kind: ModelKind) -> Self {
        let mut r = Self::for_kind(kind);
        r.epochs = 12;
        r.patience = 5;
        if kind != ModelKind::Semapp {
            r.warmup_epochs = 2.0;
            r.base_lr = 1e-3;
        }
        r
    }
}

/// What early stopping and the best checkpoint are chosen by.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Selection {
    /// The training loss on fixed validation windows.
    #[default]
    ValLoss,
    /// KL(P‖Q) of whole-map predictions of the validation maps (their
    /// mean over maps and targets; distributions only): the score itself.
    ValKl,
    /// The same for the first target alone: a network trained on several
    /// targets keeps the epoch best at the first, the others auxiliary.
    ValKlFirst,
}

impl Selection {
    /// Whether it scores whole-map predictions of the validation maps.
    pub fn by_kl(self) -> bool {
        matches!(self, Selection::ValKl | Selection::ValKlFirst)
    }
}

impl std::fmt::Display for Selection {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Selection::ValLoss => "validation loss",
            Selection::ValKl => "validation KL",
            Selection::ValKlFirst => "validation KL of the first target",
        })
    }
}

/// The file of a run's cross-fitted training priors
/// ([`TrainConfig::cross_fit_prior`]).
pub const CROSS_FIT_PRIOR_FILE: &str = "prior-cross-fit.json";

/// Everything a training run depends on (saved as `config.json`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainConfig {
    pub model: ModelSpec,
    pub recipe: Recipe,
    pub crops: CropSampler,
    pub symmetries: Vec<Symmetry>,
    /// Windows per validation scene (no augmentation).
    pub val_crops_per_scene: usize,
    pub target_scale: TargetScale,
    pub train_scenes: Vec<String>,
    pub val_scenes: Vec<String>,
    pub seed: u64,
    /// Dataset directory the scenes were read from (for the record).
    pub dataset: String,
    #[serde(default)]
    pub objective: Objective,
    #[serde(default)]
    pub selection: Selection,
    /// Sliding-window stride of whole-map validation ([`Selection::ValKl`]).
    #[serde(default = "default_val_stride")]
    pub val_stride: usize,
    /// The log-linear prior's features and penalty (with `Poisson { prior: LogLinear }`).
    #[serde(default)]
    pub loglinear: LogLinearConfig,
    /// Weights to start from instead of a random initialisation (e.g. a run
    /// pretrained on simulated cities: its `best.bpk`); the same model spec.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub init: Option<PathBuf>,
    /// Train each map against the prior refitted without it (or without its
    /// place), as the test map's prior is fitted without the test map,
    /// instead of the prior fitted on every training map (validation and
    /// test maps use that one either way); see [`NetworkPrior::cross_fitted`].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub cross_fit_prior: Option<GroupBy>,
}

fn default_val_stride() -> usize {
    16
}

impl TrainConfig {
    /// Refuses combinations that cannot train as configured.
    pub fn validate(&self) -> Result<()> {
        if self.recipe.batch_size == 0 {
            return Err(TrainError::Setup("batch size must be at least 1".into()));
        }
        if self.recipe.epochs == 0 {
            return Err(TrainError::Setup("epochs must be at least 1".into()));
        }
        if let Some(init) = &self.init {
            if !init.is_file() {
                return Err(TrainError::Setup(format!(
                    "initial weights {} not found (a run's best.bpk)",
                    init.display()
                )));
            }
        }
        if self.cross_fit_prior.is_some() && self.objective.prior().is_none() {
            return Err(TrainError::Setup(
                "a cross-fitted prior needs an objective with a prior (poisson+class-prior, poisson+log-linear, mae+class-prior or mae+log-linear)"
                    .into(),
            ));
        }
        if let Some(by) = self.cross_fit_prior {
            for n in &self.train_scenes {
                if self.train_scenes.iter().all(|m| by.same_group(m, n)) {
                    return Err(TrainError::Prior(BaselineError::NothingLeftToFit(
                        n.clone(),
                    )));
                }
            }
        }
        if self.val_stride == 0 {
            return Err(TrainError::Setup(
                "validation stride must be at least 1".into(),
            ));
        }
        let all_distributions = self.model.targets.iter().all(|t| t.is_distribution());
        if let Some(t) = self
            .model
            .targets
            .iter()
            .find(|&&t| !self.objective.fits(t))
        {
            return Err(TrainError::Setup(match self.objective {
                Objective::Mae { .. } => format!(
                    "the MAE objective models speed, not {t} (use a Poisson objective for distributions)"
                ),
                _ => format!(
                    "the Poisson objective models distributions (occupancy, dwell, stops), not {t} \
                     (use an MAE objective for speed)"
                ),
            }));
        }
        if let Objective::Poisson { .. } = self.objective {
            if self.target_scale != TargetScale::Mean {
                return Err(TrainError::Setup(
                    "the Poisson objective needs targets scaled to mean 1 per map (target scale \"mean\")"
                        .into(),
                ));
            }
        } else if self.target_scale == TargetScale::Mean {
            return Err(TrainError::Setup(
                "target scale \"mean\" is the Poisson objective's; the paper's outputs lie in [0, 1]"
                    .into(),
            ));
        }
        if self.selection == Selection::ValKl && !all_distributions {
            return Err(TrainError::Setup(
                "selection by validation KL needs distribution targets only".into(),
            ));
        }
        if self.selection == Selection::ValKlFirst
            && !self
                .model
                .targets
                .first()
                .is_some_and(|t| t.is_distribution())
        {
            return Err(TrainError::Setup(
                "selection by the first target's validation KL needs a distribution first".into(),
            ));
        }
        Ok(())
    }
}

/// One row of `metrics.csv`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpochRecord {
    pub epoch: usize,
    pub train_loss: f64,
    pub val_loss: f64,
    /// Mean KL(P‖Q) of whole-map predictions of the validation maps, when
    /// selection is by it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub val_kl: Option<f64>,
    pub lr: f64,
    pub seconds: f64,
}

/// Where a run stands (saved as `state.json` after every epoch).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunState {
    /// Epochs finished.
    pub epochs_done: usize,
    pub best_val: f64,
    pub best_epoch: usize,
    pub history: Vec<EpochRecord>,
    pub stopped_early: bool,
    /// With a prior and selection by validation KL: the untrained
    /// network's (the prior's) validation KL. Training must beat it to be
    /// kept; `best_epoch` 0 means no epoch did, and `best.bpk` is the prior.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub prior_val_kl: Option<f64>,
    /// The same under the MAE objective (speed), by validation loss.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub prior_val_loss: Option<f64>,
}

/// Progress callbacks, so that the library stays free of terminal output.
pub trait TrainObserver {
    fn on_epoch_start(&self, _epoch: usize, _epochs: usize, _steps: usize) {}
    fn on_step(&self, _step: usize, _loss: f64, _lr: f64) {}
    fn on_epoch_end(&self, _record: &EpochRecord, _improved: bool) {}
}

/// An observer that ignores everything.
pub struct Silent;
impl TrainObserver for Silent {}

/// A scene prepared for training: its targets already scaled, and with a
/// prior, the prior's log-intensity per target (`[targets, H, W]`).
struct PreparedScene {
    scene: Scene,
    offset: Option<Layers>,
}

fn prepare(scene: &Scene, cfg: &TrainConfig, priors: &[NetworkPrior]) -> Result<PreparedScene> {
    let mut s = scene.clone();
    for &t in &cfg.model.targets {
        let g = scene.target(t).ok_or_else(|| {
            TrainError::Setup(format!("scene {} has no {t} ground truth", scene.meta.name))
        })?;
        let scaled = scale_target(g, t, cfg.target_scale, cfg.objective);
        match t {
            Target::Occupancy => s.occupancy = Some(scaled),
            Target::Dwell => s.dwell = Some(scaled),
            Target::Stops => s.stops = Some(scaled),
            Target::Speed => s.speed = Some(scaled),
        }
    }
    let offset = if priors.is_empty() {
        None
    } else {
        Some(prior_offsets(priors, scene)?)
    };
    Ok(PreparedScene { scene: s, offset })
}

/// One sample: which scene, window and symmetry.
#[derive(Debug, Clone, Copy)]
struct SampleRef {
    scene: usize,
    window: CropWindow,
    symmetry: Symmetry,
}

fn sample_refs(
    scenes: &[PreparedScene],
    sampler: &CropSampler,
    primary: Target,
    symmetries: &[Symmetry],
) -> Result<Vec<SampleRef>> {
    let mut out = Vec::new();
    for (i, s) in scenes.iter().enumerate() {
        for w in sampler.sample(&s.scene, primary)? {
            for &sym in symmetries {
                out.push(SampleRef {
                    scene: i,
                    window: w,
                    symmetry: sym,
                });
            }
        }
    }
    Ok(out)
}

/// A training batch: inputs, targets and (with a prior) the prior's log-intensities.
struct Batch {
    x: Tensor<4>,
    y: Tensor<4>,
    offset: Option<Tensor<4>>,
}

fn make_batch(
    scenes: &[PreparedScene],
    refs: &[SampleRef],
    targets: &[Target],
    device: &Device,
) -> Result<Batch> {
    let mut inputs = Vec::with_capacity(refs.len());
    let mut outs = Vec::with_capacity(refs.len());
    let mut offsets = Vec::new();
    for r in refs {
        let s = &scenes[r.scene];
        let c = extract(&s.scene, r.window, targets, r.symmetry)?;
        inputs.push(c.input);
        outs.push(c.target);
        if let Some(o) = &s.offset {
            let w = r.window;
            offsets.push(r.symmetry.apply(&o.window(w.col, w.row, w.size, w.size)));
        }
    }
    let ir: Vec<&Layers> = inputs.iter().collect();
    let or: Vec<&Layers> = outs.iter().collect();
    let offset = (!offsets.is_empty()).then(|| {
        let refs: Vec<&Layers> = offsets.iter().collect();
        batch_tensor(&refs, device)
    });
    Ok(Batch {
        x: batch_tensor(&ir, device),
        y: batch_tensor(&or, device),
        offset,
    })
}

/// Collects the parameters that get no weight decay: biases and norm
/// weights (rank 1) and the class/mask tokens (as MAE).
struct NoDecay(Vec<ParamId>);
impl ModuleVisitor for NoDecay {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let dims = param.val().dims();
        let token = D == 3 && dims[0] == 1 && dims[1] == 1;
        if D <= 1 || token {
            self.0.push(param.id);
        }
    }
}

/// The optimiser of a run: Adam with L2 for the CNN, AdamW with MAE's
/// no-decay group for the ViTs (burn's formula, one pass per tensor on
/// flex: [`FusedAdamW`]; public for benchmarks).
pub fn optimizer(net: &Network, spec: &ModelSpec, recipe: &Recipe) -> ModuleOptimizer {
    match spec.kind {
        ModelKind::Semapp => AdamConfig::new()
            .with_beta_1(recipe.beta1 as f32)
            .with_beta_2(recipe.beta2 as f32)
            .with_weight_decay(Some(WeightDecayConfig {
                penalty: recipe.weight_decay as f32,
            }))
            .init(),
        _ => {
            let mut nd = NoDecay(Vec::new());
            net.visit(&mut nd);
            let adamw = |decay| FusedAdamW::new(recipe.beta1 as f32, recipe.beta2 as f32, decay);
            ModuleOptimizer::from(adamw(recipe.weight_decay as f32)).with_group(
                ParamGroup::from_ids(nd.0),
                adamw(0.0),
                None,
            )
        }
    }
}

/// Learning rate at fractional epoch `t` (updated every iteration):
/// ViT: linear warm-up to `base_lr * batch / 256`, then half-cycle cosine to
/// `min_lr`; CNN: exponential decay every `decay_every` steps.
pub fn learning_rate(recipe: &Recipe, kind: ModelKind, t: f64, global_step: usize) -> f64 {
    let lr = recipe.base_lr * recipe.batch_size as f64 / 256.0;
    if kind == ModelKind::Semapp {
        let lr = recipe.base_lr;
        return lr
            * recipe
                .decay_rate
                .powi((global_step / recipe.decay_every.max(1)) as i32);
    }
    if t < recipe.warmup_epochs {
        return lr * t / recipe.warmup_epochs;
    }
    let span = (recipe.epochs as f64 - recipe.warmup_epochs).max(1e-9);
    let progress = ((t - recipe.warmup_epochs) / span).clamp(0.0, 1.0);
    recipe.min_lr + (lr - recipe.min_lr) * 0.5 * (1.0 + (std::f64::consts::PI * progress).cos())
}

/// The weights file behind `--init`: a run directory's `best.bpk`, or the
/// file itself.
pub fn initial_weights(path: &Path) -> PathBuf {
    if path.is_dir() {
        path.join("best.bpk")
    } else {
        path.to_owned()
    }
}

/// A training run in a directory.
pub struct Trainer {
    pub config: TrainConfig,
    pub dir: PathBuf,
    device: Device,
}

/// Saves weights atomically: burnpack writes to a temporary name first.
fn save_net(net: &Network, path: &Path) -> Result<()> {
    let tmp = path.with_extension("tmp.bpk");
    net.save(&tmp)?;
    Ok(fsio::rename(&tmp, path)?)
}

impl Trainer {
    /// Starts a new run in `dir` (which must not hold a run yet).
    pub fn create(config: TrainConfig, dir: &Path, device: Device) -> Result<Self> {
        config.validate()?;
        if dir.join("config.json").exists() {
            return Err(TrainError::Setup(format!(
                "{} already holds a run; use --resume to continue it or choose another --out",
                dir.display()
            )));
        }
        fsio::create_dir_all(dir)?;
        fsio::write_json(&dir.join("config.json"), &config)?;
        Ok(Self {
            config,
            dir: dir.to_owned(),
            device,
        })
    }

    /// Reopens a run to continue it.
    pub fn open(dir: &Path, device: Device) -> Result<Self> {
        let config: TrainConfig = fsio::read_json(&dir.join("config.json"))?;
        Ok(Self {
            config,
            dir: dir.to_owned(),
            device,
        })
    }

    pub fn state(&self) -> Result<Option<RunState>> {
        let p = self.dir.join("state.json");
        if p.exists() {
            Ok(Some(fsio::read_json(&p)?))
        } else {
            Ok(None)
        }
    }

    /// The run's training scenes, found in `scenes`.
    fn training_scenes<'s>(&self, scenes: &'s [Scene]) -> Result<Vec<&'s Scene>> {
        self.config
            .train_scenes
            .iter()
            .map(|n| {
                scenes
                    .iter()
                    .find(|s| &s.meta.name == n)
                    .ok_or_else(|| TrainError::Setup(format!("scene {n} not given")))
            })
            .collect()
    }

    /// The run's priors, one per target (none without one): fitted on the
    /// run's training maps only, saved as `prior.json` the first time and
    /// read back from there afterwards.
    fn priors(&self, scenes: &[Scene]) -> Result<Vec<NetworkPrior>> {
        let Some(kind) = self.config.objective.prior() else {
            return Ok(Vec::new());
        };
        let path = self.dir.join(PRIOR_FILE);
        if path.exists() {
            return Ok(fsio::read_json(&path)?);
        }
        let train = self.training_scenes(scenes)?;
        let priors = self
            .config
            .model
            .targets
            .iter()
            .map(|&t| NetworkPrior::fit(kind, &train, t, &self.config.loglinear))
            .collect::<std::result::Result<Vec<_>, _>>()?;
        fsio::write_json(&path, &priors)?;
        Ok(priors)
    }

    /// The priors each training map is trained against, in the order of
    /// `train_scenes`: the run's own, or with [`TrainConfig::cross_fit_prior`]
    /// one refitted per map without it (saved as `prior-cross-fit.json`
    /// the first time and read back from there afterwards).
    fn training_priors(
        &self,
        scenes: &[Scene],
        priors: &[NetworkPrior],
    ) -> Result<Vec<Vec<NetworkPrior>>> {
        let cfg = &self.config;
        let (Some(by), Some(kind)) = (cfg.cross_fit_prior, cfg.objective.prior()) else {
            return Ok(vec![priors.to_vec(); cfg.train_scenes.len()]);
        };
        let path = self.dir.join(CROSS_FIT_PRIOR_FILE);
        if path.exists() {
            return Ok(fsio::read_json(&path)?);
        }
        let train = self.training_scenes(scenes)?;
        let per_target = cfg
            .model
            .targets
            .iter()
            .map(|&t| NetworkPrior::cross_fitted(kind, &train, t, &cfg.loglinear, by))
            .collect::<std::result::Result<Vec<_>, _>>()?;
        // [target][map] -> [map][target]
        let per_map: Vec<Vec<NetworkPrior>> = (0..train.len())
            .map(|m| per_target.iter().map(|ps| ps[m].clone()).collect())
            .collect();
        fsio::write_json(&path, &per_map)?;
        Ok(per_map)
    }

    /// Trains until `recipe.epochs` or early stopping, continuing from the
    /// last finished epoch if the run has one. `scenes` must contain the
    /// configured training and validation scenes.
    pub fn run(&self, scenes: &[Scene], observer: &dyn TrainObserver) -> Result<RunState> {
        self.run_until(scenes, observer, usize::MAX)
    }

    /// Like [`Trainer::run`], but stops (as if killed) once `epochs_done`
    /// reaches `stop_after`; a later run continues from there.
    pub fn run_until(
        &self,
        scenes: &[Scene],
        observer: &dyn TrainObserver,
        stop_after: usize,
    ) -> Result<RunState> {
        let cfg = &self.config;
        let spec = &cfg.model;
        let find = |name: &str| {
            scenes
                .iter()
                .find(|s| s.meta.name == name)
                .ok_or_else(|| TrainError::Setup(format!("scene {name} not given")))
        };
        cfg.validate()?;
        if cfg.train_scenes.is_empty() {
            return Err(TrainError::Setup("no training scene".into()));
        }
        let priors = self.priors(scenes)?;
        let train_priors = self.training_priors(scenes, &priors)?;
        let train: Vec<PreparedScene> = cfg
            .train_scenes
            .iter()
            .zip(&train_priors)
            .map(|(n, p)| prepare(find(n)?, cfg, p))
            .collect::<Result<_>>()?;
        let val: Vec<PreparedScene> = cfg
            .val_scenes
            .iter()
            .map(|n| prepare(find(n)?, cfg, &priors))
            .collect::<Result<_>>()?;
        let val_truth: Vec<Vec<&Grid>> = cfg
            .val_scenes
            .iter()
            .map(|n| {
                let s = find(n)?;
                spec.targets
                    .iter()
                    .map(|&t| {
                        s.target(t).ok_or_else(|| {
                            TrainError::Setup(format!("scene {n} has no {t} ground truth"))
                        })
                    })
                    .collect::<Result<Vec<_>>>()
            })
            .collect::<Result<_>>()?;
        for s in train.iter().chain(&val) {
            if s.scene.semantics.channels() != spec.in_channels() {
                return Err(TrainError::Setup(format!(
                    "scene {} has {} channels, the model expects {}",
                    s.scene.meta.name,
                    s.scene.semantics.channels(),
                    spec.in_channels()
                )));
            }
        }
        let primary = spec.targets[0];
        let train_refs = sample_refs(&train, &cfg.crops, primary, &cfg.symmetries)?;
        let val_sampler = CropSampler {
            per_scene: cfg.val_crops_per_scene,
            seed: cfg.crops.seed.wrapping_add(1),
            ..cfg.crops.clone()
        };
        let val_refs = sample_refs(&val, &val_sampler, primary, &[Symmetry::Identity])?;

        let device = self.device.clone().autodiff();
        let mut state = self.state()?.unwrap_or(RunState {
            epochs_done: 0,
            best_val: f64::INFINITY,
            best_epoch: 0,
            history: Vec::new(),
            stopped_early: false,
            prior_val_kl: None,
            prior_val_loss: None,
        });
        let (mut net, mut optim) = if state.epochs_done > 0 {
            let net = Network::load(spec, &self.dir.join("last.bpk"), &device)?;
            let optim = optimizer(&net, spec, &cfg.recipe)
                .load(self.dir.join("last-optim.bpk"))
                .map_err(|e| TrainError::Run {
                    path: self.dir.join("last-optim.bpk"),
                    message: e.to_string(),
                })?;
            (net, optim)
        } else if let Some(init) = &cfg.init {
            device.seed(cfg.seed);
            let net = Network::load(spec, init, &device)?;
            let optim = optimizer(&net, spec, &cfg.recipe);
            (net, optim)
        } else {
            device.seed(cfg.seed);
            let net = spec.init(&device)?;
            // A correction to a prior starts at zero: the untrained network
            // predicts the prior exactly.
            let net = if priors.is_empty() {
                net
            } else {
                net.zero_head()
            };
            let optim = optimizer(&net, spec, &cfg.recipe);
            (net, optim)
        };
        let bs = cfg.recipe.batch_size.max(1);
        let steps = train_refs.len().div_ceil(bs);
        if state.epochs_done == 0 && !priors.is_empty() && cfg.selection.by_kl() && !val.is_empty()
        {
            let kl = validation_kl(&net.valid(), cfg, &val, &val_truth, bs, &self.device)?;
            state.prior_val_kl = Some(kl);
            state.best_val = kl;
            save_net(&net, &self.dir.join("best.bpk"))?;
        } else if state.epochs_done == 0
            && !priors.is_empty()
            && matches!(cfg.objective, Objective::Mae { .. })
            && !val_refs.is_empty()
        {
            // The speed prior is a candidate too: training must beat its
            // validation error to be kept.
            let loss = evaluate(&net.valid(), cfg, &val, &val_refs, bs, &self.device)?;
            state.prior_val_loss = Some(loss);
            state.best_val = loss;
            save_net(&net, &self.dir.join("best.bpk"))?;
        }
        if state.epochs_done == 0 && !priors.is_empty() {
            // Untrained, a correction to a prior is the prior itself: a run
            // stopped before its first epoch (a refit of epoch 0) predicts it.
            save_net(&net, &self.dir.join("last.bpk"))?;
        }
        while state.epochs_done < cfg.recipe.epochs.min(stop_after) && !state.stopped_early {
            let epoch = state.epochs_done;
            let start = Instant::now();
            // Everything random in an epoch derives from (seed, epoch), so a
            // resumed run repeats exactly what an uninterrupted one does.
            device.seed(cfg.seed.wrapping_mul(1000).wrapping_add(epoch as u64 + 1));
            let mut order: Vec<usize> = (0..train_refs.len()).collect();
            let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed ^ ((epoch as u64 + 1) << 20));
            order.shuffle(&mut rng);
            let mut mrng = mask_rng(cfg.seed.wrapping_add(epoch as u64));
            observer.on_epoch_start(epoch, cfg.recipe.epochs, steps);
            let mut total = 0.0;
            let mut lr = 0.0;
            for (step, chunk) in order.chunks(bs).enumerate() {
                let refs: Vec<SampleRef> = chunk.iter().map(|&i| train_refs[i]).collect();
                let batch = make_batch(&train, &refs, &spec.targets, &device)?;
                let t = epoch as f64 + step as f64 / steps as f64;
                lr = learning_rate(&cfg.recipe, spec.kind, t, epoch * steps + step);
                let mask = (spec.mask_ratio > 0.0).then(|| {
                    let patches = match &net {
                        Network::Vit(v) => v.num_patches(),
                        Network::DenseNet(_) => 0,
                    };
                    PatchMask::random(refs.len(), patches, spec.mask_ratio, &mut mrng)
                });
                let pred = output(&net, cfg.objective, batch.x, mask.as_ref(), batch.offset);
                let l = objective_loss(cfg.objective, spec.kind, pred, batch.y);
                let lv = l.clone().into_scalar::<f32>() as f64;
                let grads = GradientsParams::from_grads(l.backward(), &net);
                net = optim.step(lr, net, grads);
                total += lv * refs.len() as f64;
                observer.on_step(step, lv, lr);
            }
            let recal = cfg.recipe.bn_recalibration_batches;
            if recal > 0 {
                let xs = order
                    .chunks(bs)
                    .take(recal)
                    .map(|chunk| {
                        let refs: Vec<SampleRef> = chunk.iter().map(|&i| train_refs[i]).collect();
                        make_batch(&train, &refs, &spec.targets, &device).map(|b| b.x)
                    })
                    .collect::<Result<Vec<_>>>()?;
                net = net.recalibrate_batch_norms(&xs);
            }
            let train_loss = total / train_refs.len().max(1) as f64;
            let val_loss = if val_refs.is_empty() {
                train_loss
            } else {
                evaluate(&net.valid(), cfg, &val, &val_refs, bs, &self.device)?
            };
            let val_kl = if cfg.selection.by_kl() && !val.is_empty() {
                Some(validation_kl(
                    &net.valid(),
                    cfg,
                    &val,
                    &val_truth,
                    bs,
                    &self.device,
                )?)
            } else {
                None
            };
            let record = EpochRecord {
                epoch: epoch + 1,
                train_loss,
                val_loss,
                val_kl,
                lr,
                seconds: start.elapsed().as_secs_f64(),
            };
            let selected = val_kl.unwrap_or(val_loss);
            let improved = selected < state.best_val;
            if improved {
                state.best_val = selected;
                state.best_epoch = epoch + 1;
                save_net(&net, &self.dir.join("best.bpk"))?;
            }
            state.epochs_done = epoch + 1;
            state.history.push(record.clone());
            if cfg.recipe.patience > 0
                && state.epochs_done - state.best_epoch >= cfg.recipe.patience
            {
                state.stopped_early = true;
            }
            save_net(&net, &self.dir.join("last.bpk"))?;
            let optim_path = self.dir.join("last-optim.bpk");
            let tmp = self.dir.join("last-optim.tmp.bpk");
            optim.save(&tmp).map_err(|e| TrainError::Run {
                path: optim_path.clone(),
                message: e.to_string(),
            })?;
            fsio::rename(&tmp, &optim_path)?;
            write_metrics(&self.dir, &state.history)?;
            fsio::write_json(&self.dir.join("state.json"), &state)?;
            observer.on_epoch_end(&record, improved);
        }
        Ok(state)
    }
}

/// Mean validation loss over fixed crops (no masking, no dropout).
fn evaluate(
    net: &Network,
    cfg: &TrainConfig,
    scenes: &[PreparedScene],
    refs: &[SampleRef],
    bs: usize,
    device: &Device,
) -> Result<f64> {
    let spec = &cfg.model;
    let mut total = 0.0;
    for chunk in refs.chunks(bs) {
        let b = make_batch(scenes, chunk, &spec.targets, device)?;
        let pred = output(net, cfg.objective, b.x, None, b.offset);
        let l = objective_loss(cfg.objective, spec.kind, pred, b.y).into_scalar::<f32>() as f64;
        total += l * chunk.len() as f64;
    }
    Ok(total / refs.len().max(1) as f64)
}

/// Mean over validation maps and targets (the first alone under
/// [`Selection::ValKlFirst`]) of KL(P‖Q) of whole-map predictions (sliding
/// windows at `val_stride`), as the test maps are scored.
fn validation_kl(
    net: &Network,
    cfg: &TrainConfig,
    scenes: &[PreparedScene],
    truth: &[Vec<&Grid>],
    bs: usize,
    device: &Device,
) -> Result<f64> {
    let map = MapPredictor {
        net,
        spec: &cfg.model,
        objective: cfg.objective,
        target_scale: cfg.target_scale,
        device,
        stitching: &Stitching::default(),
        correction_weight: 1.0,
        prior_mix: 0.0,
    };
    let (mut total, mut n) = (0.0, 0usize);
    let heads = match cfg.selection {
        Selection::ValKlFirst => 1,
        _ => cfg.model.targets.len(),
    };
    for (s, truth) in scenes.iter().zip(truth) {
        let truth: Vec<(usize, &Grid)> = truth.iter().copied().enumerate().take(heads).collect();
        let windows = crate::predict::scene_windows(&s.scene, cfg.crops.size, cfg.val_stride)?;
        let kl = map.candidate_kls(
            &s.scene,
            &windows,
            bs,
            s.offset.as_ref(),
            &truth,
            &[(1.0, 0.0)],
        )?;
        total += kl.iter().sum::<f64>();
        n += truth.len();
    }
    Ok(total / n.max(1) as f64)
}

fn write_metrics(dir: &Path, history: &[EpochRecord]) -> Result<()> {
    let mut csv = String::from("epoch,train_loss,val_loss,val_kl,lr,seconds\n");
    for r in history {
        let kl = r.val_kl.map_or(String::new(), |v| format!("{v:.6}"));
        csv.push_str(&format!(
            "{},{:.8},{:.8},{kl},{:.6e},{:.2}\n",
            r.epoch, r.train_loss, r.val_loss, r.lr, r.seconds
        ));
    }
    fsio::atomic_write(&dir.join("metrics.csv"), csv.as_bytes())?;
    let train: Vec<f64> = history.iter().map(|h| h.train_loss).collect();
    let val: Vec<f64> = history.iter().map(|h| h.val_loss).collect();
    let png = crate::rendering::render_loss_curve(&train, &val, 640, 360);
    let path = dir.join("loss.png");
    let tmp = dir.join("loss.tmp.png");
    png.save(&tmp).map_err(|e| TrainError::Run {
        path: path.clone(),
        message: e.to_string(),
    })?;
    Ok(fsio::rename(&tmp, &path)?)
}
