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
}

type Result<T> = std::result::Result<T, PredictError>;

/// The file of a run's fitted priors.
pub const PRIOR_FILE: &str = "prior.json";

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

/// The prior's log-intensity of `scene` for each target (`[targets, H, W]`).
pub(crate) fn prior_offsets(priors: &[NetworkPrior], scene: &Scene) -> Result<Layers> {
    let grids = priors
        .iter()
        .map(|p| p.log_intensity(scene))
        .collect::<std::result::Result<Vec<_>, _>>()?;
    Layers::stack(&grids).ok_or_else(|| PredictError::Setup("a prior for no target".into()))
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

    /// Physical units from [`MapPredictor::assemble`]'s output: distributions
    /// summing to 1 (a softmax of the log-intensities plus the prior's
    /// `offset`, under the Poisson objective), speed in m/s.
    pub(crate) fn finish(&self, raw: Layers, offset: Option<&Layers>) -> Vec<Grid> {
        self.spec
            .targets
            .iter()
            .enumerate()
            .map(|(i, &t)| {
                let mut g = raw.channel_grid(i);
                if t == Target::Speed {
                    g.data_mut().iter_mut().for_each(|v| *v *= SPEED_SCALE_MPS);
                    return g;
                }
                if let Objective::Poisson { .. } = self.objective {
                    let mut z: Vec<f64> = g.data().iter().map(|&v| v as f64).collect();
                    if let Some(o) = offset {
                        for (z, &o) in z.iter_mut().zip(o.channel(i)) {
                            *z += o as f64;
                        }
                    }
                    let q = crate::baselines::loglinear::softmax(&z);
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
            objective: Objective::Paper,
            priors: Vec::new(),
            stitching: Stitching::default(),
            device,
        }
    }

    /// Predicts maps with `stitching` (test-time symmetries, tapered overlaps).
    pub fn with_stitching(mut self, stitching: Stitching) -> Self {
        self.stitching = stitching;
        self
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
        Ok((map.finish(raw, None), coverage))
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
        Ok((map.finish(raw, offset.as_ref()), coverage))
    }
}
