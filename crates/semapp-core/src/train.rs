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

use crate::crops::{extract, CropSampler, CropWindow, Symmetry};
use crate::dataset::{Scene, Target};
use crate::grid::{Grid, Layers};
use crate::models::vit::mask_rng;
use crate::models::{batch_tensor, unbatch, ModelKind, ModelSpec, ModelsError, Network, PatchMask};

#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    #[error(transparent)]
    Models(#[from] ModelsError),
    #[error(transparent)]
    Crops(#[from] crate::crops::CropsError),
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: {message}")]
    Run { path: PathBuf, message: String },
    #[error("invalid training setup: {0}")]
    Setup(String),
}

mod adamw;
pub use adamw::FusedAdamW;

type Result<T> = std::result::Result<T, TrainError>;

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> TrainError + '_ {
    move |source| TrainError::Io {
        path: path.to_owned(),
        source,
    }
}

/// Speeds are divided by this before training (and multiplied back after
/// prediction), so that targets lie in [0, 1] like the sigmoid output.
pub const SPEED_SCALE_MPS: f32 = 3.0;

/// How ground-truth distributions are scaled into training targets.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TargetScale {
    /// Each map divided by its maximum (values in [0, 1]; the authors' CNN
    /// recipe, and our default for every model).
    Max,
    /// Each map normalised to sum 1, as the paper trained its ViT: values
    /// of about 1e-4, which a sigmoid output reaches only with tiny gradients.
    Sum,
    /// The square root of each map divided by its maximum; predictions are
    /// squared back. MSE on square roots is the Hellinger distance, which
    /// weighs the many small densities (where KL is lost) far more than MSE
    /// on the densities themselves.
    SqrtMax,
}

impl TargetScale {
    /// Maps a network output back to the scale of [`TargetScale::Max`]
    /// (distributions only; normalising to sum 1 happens after assembly).
    fn unscale(self, v: f32) -> f32 {
        match self {
            TargetScale::SqrtMax => v * v,
            _ => v,
        }
    }
}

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
}

/// One row of `metrics.csv`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpochRecord {
    pub epoch: usize,
    pub train_loss: f64,
    pub val_loss: f64,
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

/// Scales one scene's target grid into training values (see [`TargetScale`]).
pub fn scale_target(grid: &Grid, target: Target, scale: TargetScale) -> Grid {
    let mut g = grid.clone();
    if target == Target::Speed {
        g.data_mut()
            .iter_mut()
            .for_each(|v| *v = (*v / SPEED_SCALE_MPS).clamp(0.0, 1.0));
        return g;
    }
    match scale {
        TargetScale::Max => {
            let m = g.max();
            if m > 0.0 {
                g.data_mut().iter_mut().for_each(|v| *v /= m);
            }
        }
        TargetScale::Sum => {
            g.normalize_sum();
        }
        TargetScale::SqrtMax => {
            let m = g.max();
            if m > 0.0 {
                g.data_mut().iter_mut().for_each(|v| *v = (*v / m).sqrt());
            }
        }
    }
    g
}

/// A scene prepared for training: its targets already scaled.
struct PreparedScene {
    scene: Scene,
}

fn prepare(scene: &Scene, targets: &[Target], scale: TargetScale) -> Result<PreparedScene> {
    let mut s = scene.clone();
    for &t in targets {
        let g = scene.target(t).ok_or_else(|| {
            TrainError::Setup(format!("scene {} has no {t} ground truth", scene.meta.name))
        })?;
        let scaled = scale_target(g, t, scale);
        match t {
            Target::Occupancy => s.occupancy = Some(scaled),
            Target::Dwell => s.dwell = Some(scaled),
            Target::Stops => s.stops = Some(scaled),
            Target::Speed => s.speed = Some(scaled),
        }
    }
    Ok(PreparedScene { scene: s })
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

fn make_batch(
    scenes: &[PreparedScene],
    refs: &[SampleRef],
    targets: &[Target],
    device: &Device,
) -> Result<(Tensor<4>, Tensor<4>)> {
    let mut inputs = Vec::with_capacity(refs.len());
    let mut outs = Vec::with_capacity(refs.len());
    for r in refs {
        let c = extract(&scenes[r.scene].scene, r.window, targets, r.symmetry)?;
        inputs.push(c.input);
        outs.push(c.target);
    }
    let ir: Vec<&Layers> = inputs.iter().collect();
    let or: Vec<&Layers> = outs.iter().collect();
    Ok((batch_tensor(&ir, device), batch_tensor(&or, device)))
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

/// The loss of a batch: MSE for the ViTs (the mean over patches of the
/// per-patch mean squared error, equal to the plain mean for equal patches),
/// binary cross entropy for the CNN.
pub fn loss(kind: ModelKind, pred: Tensor<4>, target: Tensor<4>) -> Tensor<1> {
    match kind {
        ModelKind::Semapp => {
            let eps = 1e-7;
            let p = pred.clamp(eps, 1.0 - eps);
            let l = target.clone() * p.clone().log() + (target.neg() + 1.0) * (p.neg() + 1.0).log();
            l.mean().neg()
        }
        _ => (pred - target).powi_scalar(2).mean(),
    }
}

/// A training run in a directory.
pub struct Trainer {
    pub config: TrainConfig,
    pub dir: PathBuf,
    device: Device,
}

pub(crate) fn write_json<T: Serialize>(path: &Path, value: &T) -> Result<()> {
    let text = serde_json::to_string_pretty(value).map_err(|e| TrainError::Run {
        path: path.to_owned(),
        message: e.to_string(),
    })?;
    atomic_write(path, text.as_bytes())
}

fn atomic_write(path: &Path, bytes: &[u8]) -> Result<()> {
    let dir = path.parent().unwrap_or(Path::new("."));
    let tmp = tempfile::NamedTempFile::new_in(dir).map_err(io(path))?;
    std::fs::write(tmp.path(), bytes).map_err(io(path))?;
    tmp.persist(path).map_err(|e| TrainError::Io {
        path: path.to_owned(),
        source: e.error,
    })?;
    Ok(())
}

pub(crate) fn read_json<T: for<'de> Deserialize<'de>>(path: &Path) -> Result<T> {
    let text = std::fs::read_to_string(path).map_err(io(path))?;
    serde_json::from_str(&text).map_err(|e| TrainError::Run {
        path: path.to_owned(),
        message: e.to_string(),
    })
}

/// Saves weights atomically: burnpack writes to a temporary name first.
fn save_net(net: &Network, path: &Path) -> Result<()> {
    let tmp = path.with_extension("tmp.bpk");
    net.save(&tmp)?;
    std::fs::rename(&tmp, path).map_err(io(path))
}

impl Trainer {
    /// Starts a new run in `dir` (which must not hold a run yet).
    pub fn create(config: TrainConfig, dir: &Path, device: Device) -> Result<Self> {
        if dir.join("config.json").exists() {
            return Err(TrainError::Setup(format!(
                "{} already holds a run; use --resume to continue it or choose another --out",
                dir.display()
            )));
        }
        std::fs::create_dir_all(dir).map_err(io(dir))?;
        write_json(&dir.join("config.json"), &config)?;
        Ok(Self {
            config,
            dir: dir.to_owned(),
            device,
        })
    }

    /// Reopens a run to continue it.
    pub fn open(dir: &Path, device: Device) -> Result<Self> {
        let config: TrainConfig = read_json(&dir.join("config.json"))?;
        Ok(Self {
            config,
            dir: dir.to_owned(),
            device,
        })
    }

    pub fn state(&self) -> Result<Option<RunState>> {
        let p = self.dir.join("state.json");
        if p.exists() {
            Ok(Some(read_json(&p)?))
        } else {
            Ok(None)
        }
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
        let train: Vec<PreparedScene> = cfg
            .train_scenes
            .iter()
            .map(|n| prepare(find(n)?, &spec.targets, cfg.target_scale))
            .collect::<Result<_>>()?;
        let val: Vec<PreparedScene> = cfg
            .val_scenes
            .iter()
            .map(|n| prepare(find(n)?, &spec.targets, cfg.target_scale))
            .collect::<Result<_>>()?;
        if train.is_empty() {
            return Err(TrainError::Setup("no training scene".into()));
        }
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
        } else {
            device.seed(cfg.seed);
            let net = spec.init(&device)?;
            let optim = optimizer(&net, spec, &cfg.recipe);
            (net, optim)
        };
        let bs = cfg.recipe.batch_size.max(1);
        let steps = train_refs.len().div_ceil(bs);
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
                let (x, y) = make_batch(&train, &refs, &spec.targets, &device)?;
                let t = epoch as f64 + step as f64 / steps as f64;
                lr = learning_rate(&cfg.recipe, spec.kind, t, epoch * steps + step);
                let mask = (spec.mask_ratio > 0.0).then(|| {
                    let patches = match &net {
                        Network::Vit(v) => v.num_patches(),
                        Network::DenseNet(_) => 0,
                    };
                    PatchMask::random(refs.len(), patches, spec.mask_ratio, &mut mrng)
                });
                let pred = net.forward(x, mask.as_ref());
                let l = loss(spec.kind, pred, y);
                let lv = l.clone().into_scalar::<f32>() as f64;
                let grads = GradientsParams::from_grads(l.backward(), &net);
                net = optim.step(lr, net, grads);
                total += lv * refs.len() as f64;
                observer.on_step(step, lv, lr);
            }
            let train_loss = total / train_refs.len().max(1) as f64;
            let val_loss = if val_refs.is_empty() {
                train_loss
            } else {
                evaluate(&net.valid(), spec, &val, &val_refs, bs, &self.device)?
            };
            let record = EpochRecord {
                epoch: epoch + 1,
                train_loss,
                val_loss,
                lr,
                seconds: start.elapsed().as_secs_f64(),
            };
            let improved = val_loss < state.best_val;
            if improved {
                state.best_val = val_loss;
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
            std::fs::rename(&tmp, &optim_path).map_err(io(&optim_path))?;
            write_metrics(&self.dir, &state.history)?;
            write_json(&self.dir.join("state.json"), &state)?;
            observer.on_epoch_end(&record, improved);
        }
        Ok(state)
    }
}

/// Mean validation loss over fixed crops (no masking, no dropout).
fn evaluate(
    net: &Network,
    spec: &ModelSpec,
    scenes: &[PreparedScene],
    refs: &[SampleRef],
    bs: usize,
    device: &Device,
) -> Result<f64> {
    let mut total = 0.0;
    for chunk in refs.chunks(bs) {
        let (x, y) = make_batch(scenes, chunk, &spec.targets, device)?;
        let l = loss(spec.kind, net.forward(x, None), y).into_scalar::<f32>() as f64;
        total += l * chunk.len() as f64;
    }
    Ok(total / refs.len().max(1) as f64)
}

fn write_metrics(dir: &Path, history: &[EpochRecord]) -> Result<()> {
    let mut csv = String::from("epoch,train_loss,val_loss,lr,seconds\n");
    for r in history {
        csv.push_str(&format!(
            "{},{:.8},{:.8},{:.6e},{:.2}\n",
            r.epoch, r.train_loss, r.val_loss, r.lr, r.seconds
        ));
    }
    atomic_write(&dir.join("metrics.csv"), csv.as_bytes())?;
    let png = crate::export::render_loss_curve(history, 640, 360);
    let path = dir.join("loss.png");
    let tmp = dir.join("loss.tmp.png");
    png.save(&tmp).map_err(|e| TrainError::Run {
        path: path.clone(),
        message: e.to_string(),
    })?;
    std::fs::rename(&tmp, &path).map_err(io(&path))
}

/// A trained model ready to predict.
pub struct Predictor {
    pub spec: ModelSpec,
    pub net: Network,
    /// Crop side the model was trained on.
    pub crop_size: usize,
    /// How the training targets were scaled (predictions are mapped back).
    pub target_scale: TargetScale,
    device: Device,
}

impl Predictor {
    /// A predictor for a network already in memory (e.g. freshly built, for
    /// benchmarks); `net` should be on `device` and in validation mode, its
    /// outputs on the default (max) target scale.
    pub fn new(spec: ModelSpec, net: Network, crop_size: usize, device: Device) -> Self {
        Self {
            spec,
            net,
            crop_size,
            target_scale: TargetScale::Max,
            device,
        }
    }

    /// Loads the best (or, with `last`, the latest) weights of a run.
    pub fn load(run_dir: &Path, last: bool, device: Device) -> Result<Self> {
        let config: TrainConfig = read_json(&run_dir.join("config.json"))?;
        let file = if last { "last.bpk" } else { "best.bpk" };
        let path = run_dir.join(file);
        if !path.exists() {
            return Err(TrainError::Run {
                path,
                message: "no weights yet (has an epoch finished?)".into(),
            });
        }
        let net = Network::load(&config.model, &path, &device)?.valid();
        Ok(Self {
            spec: config.model,
            net,
            crop_size: config.crops.size,
            target_scale: config.target_scale,
            device,
        })
    }

    /// Predicts `[targets, S, S]` for each crop.
    pub fn predict_crops(&self, crops: &[&Layers], mask_ratio: f64, seed: u64) -> Vec<Layers> {
        if crops.is_empty() {
            return Vec::new();
        }
        let x = batch_tensor(crops, &self.device);
        let mask = match (&self.net, mask_ratio > 0.0) {
            (Network::Vit(v), true) => Some(PatchMask::random(
                crops.len(),
                v.num_patches(),
                mask_ratio,
                &mut mask_rng(seed),
            )),
            _ => None,
        };
        unbatch(self.net.forward(x, mask.as_ref()))
    }

    /// Whole-map prediction: every window's prediction, averaged over
    /// overlaps, then mapped back to physical units (distributions normalised
    /// to sum 1, speed in m/s). Returns one grid per target.
    pub fn predict_map(
        &self,
        semantics: &Layers,
        windows: &[CropWindow],
        batch: usize,
    ) -> Result<(Vec<Grid>, f64)> {
        let size = windows.first().map_or(0, |w| w.size);
        let padded = crate::crops::pad_to(semantics, size);
        let mut asm = crate::crops::MapAssembler::new(
            self.spec.targets.len(),
            padded.width(),
            padded.height(),
        );
        // As few batches as `batch` allows, all but the last of one size
        // (40 windows at batch 32 run as 20 + 20, not 32 + 8): a small last
        // batch runs its products at a fraction of the others' rate.
        let batches = windows.len().div_ceil(batch.max(1)).max(1);
        for chunk in windows.chunks(windows.len().div_ceil(batches).max(1)) {
            let crops: Vec<Layers> = chunk
                .iter()
                .map(|w| padded.window(w.col, w.row, w.size, w.size))
                .collect();
            let refs: Vec<&Layers> = crops.iter().collect();
            for (w, mut p) in chunk.iter().zip(self.predict_crops(&refs, 0.0, 0)) {
                for (i, &t) in self.spec.targets.iter().enumerate() {
                    if t != Target::Speed {
                        let scale = self.target_scale;
                        p.channel_mut(i)
                            .iter_mut()
                            .for_each(|v| *v = scale.unscale(*v));
                    }
                }
                asm.add(*w, &p)?;
            }
        }
        let coverage = asm.coverage();
        let full = asm.finish();
        let full = full.window(0, 0, semantics.width(), semantics.height());
        let grids = self
            .spec
            .targets
            .iter()
            .enumerate()
            .map(|(i, &t)| {
                let mut g = full.channel_grid(i);
                if t == Target::Speed {
                    g.data_mut().iter_mut().for_each(|v| *v *= SPEED_SCALE_MPS);
                } else {
                    g.normalize_sum();
                }
                g
            })
            .collect();
        Ok((grids, coverage))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn target_scales_by_hand_and_sqrt_round_trips() {
        let g = Grid::from_vec(2, 2, vec![0.0, 0.1, 0.4, 0.5]).unwrap();
        let max = scale_target(&g, Target::Occupancy, TargetScale::Max);
        assert_eq!(max.data(), &[0.0, 0.2, 0.8, 1.0]);
        let sum = scale_target(&g, Target::Occupancy, TargetScale::Sum);
        assert!((sum.sum() - 1.0).abs() < 1e-6);
        let sqrt = scale_target(&g, Target::Occupancy, TargetScale::SqrtMax);
        assert!((sqrt.data()[1] - 0.2f32.sqrt()).abs() < 1e-6);
        for (a, b) in sqrt.data().iter().zip(max.data()) {
            assert!((TargetScale::SqrtMax.unscale(*a) - b).abs() < 1e-6);
        }
        // Speed keeps its own scale whatever the distribution scale.
        let speed = Grid::from_vec(1, 1, vec![1.5]).unwrap();
        let s = scale_target(&speed, Target::Speed, TargetScale::SqrtMax);
        assert_eq!(s.data(), &[0.5]);
    }
}
