//! Whole-map prediction with a trained network: windows over the map,
//! their outputs stitched into one grid per target (log-intensities on one
//! scale under the Poisson objective, plus the run's prior), then mapped
//! back to physical units.

use std::path::{Path, PathBuf};

use burn::prelude::*;
use serde::{Deserialize, Serialize};

use crate::baselines::{BaselineError, NetworkPrior};
use crate::crops::{taper_weights, CropWindow, CropsError, Symmetry};
use crate::dataset::{Scene, Target};
use crate::grid::{Grid, Layers};
use crate::io::IoError;
use crate::models::vit::mask_rng;
use crate::models::{batch_tensor, unbatch, ModelSpec, ModelsError, Network, PatchMask};
use crate::objective::{output, Objective, TargetScale, SPEED_SCALE_MPS};

mod tiled;

pub use tiled::{TiledOptions, TiledSummary};

#[derive(Debug, thiserror::Error)]
pub enum PredictError {
    #[error(transparent)]
    Models(#[from] ModelsError),
    #[error(transparent)]
    Crops(#[from] CropsError),
    #[error(transparent)]
    Io(#[from] IoError),
    #[error("{path}: {message}")]
    Run { path: PathBuf, message: String },
    #[error("{0}")]
    Setup(String),
    #[error("the run's prior: {0}")]
    Prior(#[from] BaselineError),
    #[error(transparent)]
    Dataset(#[from] crate::dataset::DatasetError),
    #[error("{scene}: {source}")]
    Metrics {
        scene: String,
        source: crate::metrics::MetricsError,
    },
}

type Result<T> = std::result::Result<T, PredictError>;

/// The file of a run's fitted priors.
pub const PRIOR_FILE: &str = "prior.json";

/// The file of a run's correction weight chosen on its validation maps
/// ([`Predictor::choose_for_run`]).
pub const CORRECTION_FILE: &str = "correction.json";

/// What prediction needs of a run's `config.json` (written by
/// [`crate::train::TrainConfig`]; the rest of it is ignored here).
#[derive(Deserialize)]
struct RunConfig {
    model: ModelSpec,
    crops: RunCrops,
    target_scale: TargetScale,
    #[serde(default)]
    objective: Objective,
}

#[derive(Deserialize)]
struct RunCrops {
    size: usize,
}

/// What the network's correction is added to, for each target of `scene`
/// (`[targets, H, W]`): the prior's log-intensity for a distribution, its
/// speed over [`SPEED_SCALE_MPS`] for speed.
pub(crate) fn prior_offsets(priors: &[NetworkPrior], scene: &Scene) -> Result<Layers> {
    let grids = priors
        .iter()
        .map(|p| {
            if p.target().is_distribution() {
                p.log_intensity(scene)
            } else {
                p.distribution(scene).map(|mut g| {
                    g.data_mut().iter_mut().for_each(|v| *v /= SPEED_SCALE_MPS);
                    g
                })
            }
        })
        .collect::<std::result::Result<Vec<_>, _>>()?;
    Layers::stack(&grids).ok_or_else(|| PredictError::Setup("a prior for no target".into()))
}

/// Sliding windows of `crop` cells at `stride` over `scene` (a map smaller
/// than a crop is padded to one).
pub(crate) fn scene_windows(scene: &Scene, crop: usize, stride: usize) -> Result<Vec<CropWindow>> {
    let sem = &scene.semantics;
    let (w, h) = (sem.width().max(crop), sem.height().max(crop));
    Ok(crate::crops::sliding_windows(w, h, crop, stride)?)
}

/// How window predictions become one map.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Stitching {
    /// Test-time augmentation: every window is also predicted under each of
    /// these symmetries, mapped back and averaged with the others (empty:
    /// the window as it is). The networks are trained under symmetries, so
    /// each view is an equally good, partly independent estimate.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub symmetries: Vec<Symmetry>,
    /// Weight each window's cells by [`taper_weights`] in the overlaps
    /// (instead of equally): a cell counts most in the windows that see it
    /// in their middle, with context on every side.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub taper: bool,
}

impl Stitching {
    /// The views each window is predicted under.
    fn views(&self) -> Vec<Symmetry> {
        if self.symmetries.is_empty() {
            vec![Symmetry::Identity]
        } else {
            self.symmetries.clone()
        }
    }
}

/// Whole-map prediction with a network in memory (trained or training).
pub(crate) struct MapPredictor<'a> {
    pub(crate) net: &'a Network,
    pub(crate) spec: &'a ModelSpec,
    pub(crate) objective: Objective,
    pub(crate) target_scale: TargetScale,
    pub(crate) device: &'a Device,
    pub(crate) stitching: &'a Stitching,
    /// The factor on the network's log-intensity correction (1: as trained,
    /// 0: the prior alone); see [`Predictor::with_correction_weight`].
    pub(crate) correction_weight: f32,
    /// The prior's share in the predicted distribution (0: the network
    /// alone); see [`Predictor::with_prior_mix`].
    pub(crate) prior_mix: f32,
}

impl MapPredictor<'_> {
    /// Every window's output, averaged over overlaps, `[targets, H, W]` on
    /// the map's own extent: the paper's activations mapped back to the
    /// max scale, or log-intensities (averaged in log space, so windows
    /// agree on one scale: the Poisson loss fixes each cell's absolute
    /// intensity, not only its share of a window). Also the coverage.
    pub(crate) fn assemble(
        &self,
        semantics: &Layers,
        windows: &[CropWindow],
        batch: usize,
    ) -> Result<(Layers, f64)> {
        let size = windows.first().map_or(0, |w| w.size);
        let padded = crate::crops::pad_to(semantics, size);
        let mut asm = crate::crops::MapAssembler::new(
            self.spec.targets.len(),
            padded.width(),
            padded.height(),
        );
        let weights = self.stitching.taper.then(|| taper_weights(size));
        let jobs = self.jobs(windows);
        self.window_outputs(&padded, 0, &jobs, batch, |w, p| {
            asm.add_weighted(w, &p, weights.as_deref())
        })?;
        let coverage = asm.coverage();
        let full = asm.finish();
        Ok((
            full.window(0, 0, semantics.width(), semantics.height()),
            coverage,
        ))
    }

    /// Every window under every view of the stitching, window by window.
    pub(crate) fn jobs(&self, windows: &[CropWindow]) -> Vec<(CropWindow, Symmetry)> {
        let views = self.stitching.views();
        windows
            .iter()
            .flat_map(|&w| views.iter().map(move |&v| (w, v)))
            .collect()
    }

    /// Runs the network on `jobs` (windows in map coordinates, cut from
    /// `region`, which holds the map's rows from `region_row0`) and hands
    /// each window's output, mapped back from its view and to the max
    /// scale, to `sink`, in the order of `jobs`.
    pub(crate) fn window_outputs(
        &self,
        region: &Layers,
        region_row0: usize,
        jobs: &[(CropWindow, Symmetry)],
        batch: usize,
        mut sink: impl FnMut(CropWindow, Layers) -> std::result::Result<(), CropsError>,
    ) -> Result<()> {
        // As few batches as `batch` allows, all but the last of one size
        // (40 windows at batch 32 run as 20 + 20, not 32 + 8): a small last
        // batch runs its products at a fraction of the others' rate.
        let batches = jobs.len().div_ceil(batch.max(1)).max(1);
        for chunk in jobs.chunks(jobs.len().div_ceil(batches).max(1)) {
            let crops: Vec<Layers> = chunk
                .iter()
                .map(|(w, v)| v.apply(&region.window(w.col, w.row - region_row0, w.size, w.size)))
                .collect();
            let refs: Vec<&Layers> = crops.iter().collect();
            let x = batch_tensor(&refs, self.device);
            let out = unbatch(output(self.net, self.objective, x, None, None));
            for ((w, v), p) in chunk.iter().zip(out) {
                let mut p = v.inverse().apply(&p);
                if self.objective == Objective::Paper {
                    for (i, &t) in self.spec.targets.iter().enumerate() {
                        if t != Target::Speed {
                            let scale = self.target_scale;
                            p.channel_mut(i)
                                .iter_mut()
                                .for_each(|v| *v = scale.unscale(*v));
                        }
                    }
                }
                sink(*w, p)?;
            }
        }
        Ok(())
    }

    /// KL(P‖Q), summed over `truth` (each a target's index and ground truth),
    /// of the whole-map prediction of `scene` from `windows` under
    /// each `(correction weight, prior mix)` in `candidates`, the prior's
    /// log-intensity being `offset`: the network runs once, each candidate
    /// only re-weights its output.
    pub(crate) fn candidate_kls(
        &self,
        scene: &Scene,
        windows: &[CropWindow],
        batch: usize,
        offset: Option<&Layers>,
        truth: &[(usize, &Grid)],
        candidates: &[(f64, f64)],
    ) -> Result<Vec<f64>> {
        let (raw, _) = self.assemble(&scene.semantics, windows, batch)?;
        candidates
            .iter()
            .map(|&(weight, mix)| {
                let grids = self.finish_with(&raw, offset, weight as f32, mix as f32);
                truth.iter().try_fold(0.0, |total, &(i, t)| {
                    let g = &grids[i];
                    crate::metrics::kl_divergence(
                        t.data(),
                        g.data(),
                        g.width(),
                        g.height(),
                        crate::metrics::PAPER_EPS,
                    )
                    .map(|kl| total + kl)
                    .map_err(|source| PredictError::Metrics {
                        scene: scene.meta.name.clone(),
                        source,
                    })
                })
            })
            .collect()
    }

    /// Physical units from [`MapPredictor::assemble`]'s output: distributions
    /// summing to 1 (a softmax of the log-intensities plus the prior's
    /// `offset`, under the Poisson objective), speed in m/s.
    pub(crate) fn finish(&self, raw: &Layers, offset: Option<&Layers>) -> Vec<Grid> {
        self.finish_with(raw, offset, self.correction_weight, self.prior_mix)
    }

    /// [`MapPredictor::finish`] with the correction scaled by `weight`
    /// (before the prior's offset is added) and the prior's share `mix`
    /// instead of the predictor's own.
    fn finish_with(
        &self,
        raw: &Layers,
        offset: Option<&Layers>,
        weight: f32,
        mix: f32,
    ) -> Vec<Grid> {
        let weight = if offset.is_some() { weight as f64 } else { 1.0 };
        let mix = if offset.is_some() { mix as f64 } else { 0.0 };
        self.spec
            .targets
            .iter()
            .enumerate()
            .map(|(i, &t)| {
                let mut g = raw.channel_grid(i);
                if t == Target::Speed {
                    // The prior's speed plus the weighted correction (or
                    // mixed with the prior, which for one value per cell is
                    // the same as a smaller weight), never below 0.
                    let w = weight * (1.0 - mix);
                    for (k, v) in g.data_mut().iter_mut().enumerate() {
                        let o = offset.map_or(0.0, |o| o.channel(i)[k] as f64);
                        *v = ((w * *v as f64 + o).max(0.0) * SPEED_SCALE_MPS as f64) as f32;
                    }
                    return g;
                }
                if let Objective::Poisson { .. } = self.objective {
                    let mut z: Vec<f64> = g.data().iter().map(|&v| weight * v as f64).collect();
                    if let Some(o) = offset {
                        for (z, &o) in z.iter_mut().zip(o.channel(i)) {
                            *z += o as f64;
                        }
                    }
                    let mut q = crate::baselines::loglinear::softmax(&z);
                    if let (Some(o), true) = (offset, mix > 0.0) {
                        let o: Vec<f64> = o.channel(i).iter().map(|&v| v as f64).collect();
                        let prior = crate::baselines::loglinear::softmax(&o);
                        for (q, p) in q.iter_mut().zip(prior) {
                            *q = (1.0 - mix) * *q + mix * p;
                        }
                    }
                    for (v, q) in g.data_mut().iter_mut().zip(q) {
                        *v = q as f32;
                    }
                }
                g.normalize_sum();
                g
            })
            .collect()
    }
}

/// A trained model ready to predict.
pub struct Predictor {
    pub spec: ModelSpec,
    pub net: Network,
    /// Crop side the model was trained on.
    pub crop_size: usize,
    /// How the training targets were scaled (predictions are mapped back).
    pub target_scale: TargetScale,
    pub objective: Objective,
    /// The fitted priors the network corrects, one per target (or none).
    pub priors: Vec<NetworkPrior>,
    /// How windows are combined into a map (see [`Predictor::with_stitching`]).
    pub stitching: Stitching,
    /// The factor on the correction to the prior (see
    /// [`Predictor::with_correction_weight`]).
    pub correction_weight: f64,
    /// The prior's share in the predicted distribution (see
    /// [`Predictor::with_prior_mix`]).
    pub prior_mix: f64,
    device: Device,
}

/// The correction weights [`Predictor::choose_correction_weight`] tries by
/// default: the trained network first (ties keep it), the prior alone, and
/// shrunk or amplified corrections between and beyond.
pub const CORRECTION_WEIGHTS: [f64; 7] = [1.0, 0.0, 0.25, 0.5, 0.75, 1.25, 1.5];

/// What [`Predictor::choose_correction_weight`] measured.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CorrectionChoice {
    /// The weight with the lowest mean KL.
    pub weight: f64,
    /// Every weight tried, with its mean KL(P‖Q) over the scenes and targets.
    pub tried: Vec<(f64, f64)>,
}

/// The prior's shares [`Predictor::choose_prior_mix`] tries by default: the
/// network alone first (ties keep it), then more and more of its prior.
pub const PRIOR_MIXES: [f64; 6] = [0.0, 0.05, 0.1, 0.2, 0.3, 0.5];

/// What [`Predictor::choose_prior_mix`] measured.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PriorMixChoice {
    /// The share with the lowest mean KL.
    pub mix: f64,
    /// Every share tried, with its mean KL(P‖Q) over the scenes and targets.
    pub tried: Vec<(f64, f64)>,
}

/// Refuses a prior's share outside 0..1 (NaN included).
fn check_prior_mix(mix: f64) -> Result<()> {
    if (0.0..=1.0).contains(&mix) {
        Ok(())
    } else {
        Err(PredictError::Setup(format!(
            "prior mix {mix}: give a share between 0 (the network alone) and 1 (its prior)"
        )))
    }
}

/// The candidate with the lowest KL in `tried` (the first of equals).
fn lowest_kl(tried: &[(f64, f64)]) -> Option<f64> {
    tried
        .iter()
        .fold(None::<(f64, f64)>, |best, &(v, kl)| match best {
            Some((_, b)) if b <= kl => best,
            _ => Some((v, kl)),
        })
        .map(|(v, _)| v)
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
            objective: Objective::Paper,
            priors: Vec::new(),
            stitching: Stitching::default(),
            correction_weight: 1.0,
            prior_mix: 0.0,
            device,
        }
    }

    /// Predicts maps with `stitching` (test-time symmetries, tapered overlaps).
    pub fn with_stitching(mut self, stitching: Stitching) -> Self {
        self.stitching = stitching;
        self
    }

    /// Predicts with the network's log-intensity correction scaled by
    /// `weight` before the prior's is added: 1 is the network as trained, 0
    /// the prior alone, between them a correction shrunk towards the prior
    /// (a network that learnt its few training maps too well). Only for a
    /// run that corrects a prior.
    pub fn with_correction_weight(mut self, weight: f64) -> Result<Self> {
        if !weight.is_finite() {
            return Err(PredictError::Setup(format!(
                "correction weight {weight}: give a finite number (1: the network as trained, 0: its prior)"
            )));
        }
        if self.priors.is_empty() && weight != 1.0 {
            return Err(PredictError::Setup(
                "a correction weight needs a run that corrects a prior (objective poisson+class-prior, poisson+log-linear, mae+class-prior or mae+log-linear)"
                    .into(),
            ));
        }
        self.correction_weight = weight;
        Ok(self)
    }

    /// Predicts `(1 - mix) q_network + mix q_prior`: the distribution the
    /// network predicts, hedged with its prior's. Where the network is
    /// sure nobody walks and people do, the prior keeps some mass there;
    /// KL(P‖Q) is convex, so the mixture's is at most `(1 - mix)` the
    /// network's plus `mix` the prior's. 0 is the network alone, 1 its
    /// prior; a speed is mixed with the prior's speed the same way. Only
    /// for a run that corrects a prior.
    pub fn with_prior_mix(mut self, mix: f64) -> Result<Self> {
        check_prior_mix(mix)?;
        if self.priors.is_empty() && mix != 0.0 {
            return Err(PredictError::Setup(
                "a prior mix needs a run that corrects a prior (objective poisson+class-prior, poisson+log-linear, mae+class-prior or mae+log-linear)"
                    .into(),
            ));
        }
        self.prior_mix = mix;
        Ok(self)
    }

    /// The correction weight among `weights` with the lowest mean KL(P‖Q)
    /// of whole-map predictions (windows at `stride`) on `scenes`, which
    /// must have ground truth for every distribution target: meant for the
    /// run's validation maps, never a test map. The network runs once per
    /// scene; each weight only re-weights its output. The prior mix stays
    /// the predictor's own.
    pub fn choose_correction_weight(
        &self,
        scenes: &[&Scene],
        stride: usize,
        batch: usize,
        weights: &[f64],
    ) -> Result<CorrectionChoice> {
        let candidates: Vec<(f64, f64)> = weights.iter().map(|&w| (w, self.prior_mix)).collect();
        let kls = self.mean_kls(scenes, stride, batch, &candidates, "a correction weight")?;
        let tried: Vec<(f64, f64)> = weights.iter().copied().zip(kls).collect();
        let weight = lowest_kl(&tried).unwrap_or(1.0);
        Ok(CorrectionChoice { weight, tried })
    }

    /// The prior's share among `mixes` with the lowest mean KL(P‖Q) on
    /// `scenes`, as [`Predictor::choose_correction_weight`] chooses a weight
    /// (the correction weight stays the predictor's own).
    pub fn choose_prior_mix(
        &self,
        scenes: &[&Scene],
        stride: usize,
        batch: usize,
        mixes: &[f64],
    ) -> Result<PriorMixChoice> {
        for &m in mixes {
            check_prior_mix(m)?;
        }
        let candidates: Vec<(f64, f64)> =
            mixes.iter().map(|&m| (self.correction_weight, m)).collect();
        let kls = self.mean_kls(scenes, stride, batch, &candidates, "a prior mix")?;
        let tried: Vec<(f64, f64)> = mixes.iter().copied().zip(kls).collect();
        let mix = lowest_kl(&tried).unwrap_or(0.0);
        Ok(PriorMixChoice { mix, tried })
    }

    /// The mean KL(P‖Q) over `scenes` and their distribution targets of the
    /// whole-map prediction with each `(correction weight, prior mix)` in
    /// `candidates`; the network runs once per scene. `what` names the
    /// choice in errors.
    fn mean_kls(
        &self,
        scenes: &[&Scene],
        stride: usize,
        batch: usize,
        candidates: &[(f64, f64)],
        what: &str,
    ) -> Result<Vec<f64>> {
        if self.priors.is_empty() {
            return Err(PredictError::Setup(format!(
                "choosing {what} needs a run that corrects a prior"
            )));
        }
        if scenes.is_empty() || candidates.is_empty() {
            return Err(PredictError::Setup(format!(
                "choosing {what} needs at least one scene with ground truth and one candidate"
            )));
        }
        let map = self.map_predictor();
        let mut totals = vec![0.0; candidates.len()];
        let mut n = 0usize;
        for scene in scenes {
            let offset = prior_offsets(&self.priors, scene)?;
            let truth: Vec<(usize, &Grid)> = self
                .spec
                .targets
                .iter()
                .enumerate()
                .filter(|(_, t)| t.is_distribution())
                .map(|(i, &t)| {
                    scene.target(t).map(|g| (i, g)).ok_or_else(|| {
                        PredictError::Setup(format!(
                            "scene {} has no {t} ground truth to choose {what} on",
                            scene.meta.name
                        ))
                    })
                })
                .collect::<Result<_>>()?;
            let windows = scene_windows(scene, self.crop_size, stride)?;
            let kls =
                map.candidate_kls(scene, &windows, batch, Some(&offset), &truth, candidates)?;
            for (total, kl) in totals.iter_mut().zip(kls) {
                *total += kl;
            }
            n += truth.len();
        }
        if n == 0 {
            return Err(PredictError::Setup(format!(
                "choosing {what} scores KL(P‖Q) of distributions; this run predicts speed only"
            )));
        }
        Ok(totals.into_iter().map(|t| t / n as f64).collect())
    }

    /// Chooses the correction weight of the run in `run_dir` (loaded as
    /// this predictor was) on the run's own validation maps, found in
    /// `scenes`, at the run's validation stride, and saves the choice as
    /// [`CORRECTION_FILE`] for [`Predictor::saved_correction`].
    pub fn choose_for_run(&self, run_dir: &Path, scenes: &[Scene]) -> Result<CorrectionChoice> {
        #[derive(Deserialize)]
        struct Validation {
            val_scenes: Vec<String>,
            val_stride: usize,
        }
        let config: Validation = crate::io::read_json(&run_dir.join("config.json"))?;
        let val: Vec<&Scene> = config
            .val_scenes
            .iter()
            .map(|n| {
                scenes.iter().find(|s| &s.meta.name == n).ok_or_else(|| {
                    PredictError::Setup(format!("validation scene {n} is not in the dataset"))
                })
            })
            .collect::<Result<_>>()?;
        let choice =
            self.choose_correction_weight(&val, config.val_stride.max(1), 32, &CORRECTION_WEIGHTS)?;
        crate::io::write_json(&run_dir.join(CORRECTION_FILE), &choice)?;
        Ok(choice)
    }

    /// The correction weight saved in a run by [`Predictor::choose_for_run`].
    pub fn saved_correction(run_dir: &Path) -> Result<CorrectionChoice> {
        let path = run_dir.join(CORRECTION_FILE);
        if !path.is_file() {
            return Err(PredictError::Run {
                path,
                message: "not found: `semapp train` chooses a correction weight only for a run \
                          that corrects a prior and has validation maps"
                    .into(),
            });
        }
        Ok(crate::io::read_json(&path)?)
    }

    /// Loads the best (or, with `last`, the latest) weights of a run.
    pub fn load(run_dir: &Path, last: bool, device: Device) -> Result<Self> {
        let config_path = run_dir.join("config.json");
        if !config_path.exists() {
            return Err(PredictError::Run {
                path: config_path,
                message: "not found: is this a run directory (made by `semapp train`)?".into(),
            });
        }
        let config: RunConfig = crate::io::read_json(&config_path)?;
        let file = if last { "last.bpk" } else { "best.bpk" };
        let path = run_dir.join(file);
        if !path.exists() {
            return Err(PredictError::Run {
                path,
                message: "no weights yet (has an epoch finished?)".into(),
            });
        }
        let priors = if config.objective.prior().is_some() {
            crate::io::read_json(&run_dir.join(PRIOR_FILE))?
        } else {
            Vec::new()
        };
        let net = Network::load(&config.model, &path, &device)?.valid();
        Ok(Self {
            spec: config.model,
            net,
            crop_size: config.crops.size,
            target_scale: config.target_scale,
            objective: config.objective,
            priors,
            stitching: Stitching::default(),
            correction_weight: 1.0,
            prior_mix: 0.0,
            device,
        })
    }

    /// Predicts `[targets, S, S]` for each crop: the paper's activations,
    /// or under the Poisson objective the log-intensity correction `f(x)`
    /// (without the prior's log-intensity, which depends on the whole map).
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
        unbatch(output(&self.net, self.objective, x, mask.as_ref(), None))
    }

    fn map_predictor(&self) -> MapPredictor<'_> {
        MapPredictor {
            net: &self.net,
            spec: &self.spec,
            objective: self.objective,
            target_scale: self.target_scale,
            device: &self.device,
            stitching: &self.stitching,
            correction_weight: self.correction_weight as f32,
            prior_mix: self.prior_mix as f32,
        }
    }

    /// Whole-map prediction from semantics alone: every window's
    /// prediction, averaged over overlaps, then mapped back to physical
    /// units (distributions normalised to sum 1, speed in m/s). Returns one
    /// grid per target and the coverage. A run that corrects a prior needs
    /// the whole scene: use [`Predictor::predict_scene`].
    pub fn predict_map(
        &self,
        semantics: &Layers,
        windows: &[CropWindow],
        batch: usize,
    ) -> Result<(Vec<Grid>, f64)> {
        if !self.priors.is_empty() {
            return Err(PredictError::Setup(
                "this run corrects a prior, which needs the scene's cell size: predict a scene"
                    .into(),
            ));
        }
        let map = self.map_predictor();
        let (raw, coverage) = map.assemble(semantics, windows, batch)?;
        Ok((map.finish(&raw, None), coverage))
    }

    /// Sliding windows of the run's crop size over `scene` at `stride`, the
    /// windows [`Predictor::predict_scene`] expects (a map smaller than a
    /// window is zero-padded to one).
    pub fn scene_windows(&self, scene: &Scene, stride: usize) -> Result<Vec<CropWindow>> {
        scene_windows(scene, self.crop_size, stride)
    }

    /// Whole-map prediction of a scene, with the run's prior when it has one
    /// (the prior was fitted on the run's training maps; the scene's own
    /// ground truth is never read).
    pub fn predict_scene(
        &self,
        scene: &Scene,
        windows: &[CropWindow],
        batch: usize,
    ) -> Result<(Vec<Grid>, f64)> {
        let map = self.map_predictor();
        let (raw, coverage) = map.assemble(&scene.semantics, windows, batch)?;
        let offset = if self.priors.is_empty() {
            None
        } else {
            Some(prior_offsets(&self.priors, scene)?)
        };
        Ok((map.finish(&raw, offset.as_ref()), coverage))
    }
}
