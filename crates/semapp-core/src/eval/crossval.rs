//! Leave-one-map-out cross-validation: every method on the same folds, the
//! same validation draws, the same crops and seeds; folds run one after
//! another and a killed run resumes from the finished (fold, method) pairs.
//! With [`GroupBy::Scene`] every fold still tests one map, but keeps the
//! other views of the same place (SDD's coupa0-3, gates0-6, ...) out of
//! training and validation: leave-one-scene-out.
//!
//! Layout of the output directory:
//! ```text
//! <out>/crossval.json                 the configuration (checked on resume)
//! <out>/folds/<test>/<method>.json    metrics of one method on one test map
//! <out>/folds/<test>/<method>.npy     its whole-map prediction
//! <out>/folds/<test>/<method>/        its training run (networks only)
//! <out>/figures/<test>_*.png          pictures per test map
//! <out>/report.json, report.md        the summary (see `report`)
//! ```

use std::path::{Path, PathBuf};
use std::time::Instant;

use burn::prelude::Device;
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::report::{CrossvalReport, MapResult, MetricRow};
use crate::baselines::{
    mean_speed_prior, uniform_walkable_prior, BaselineError, ClassPrior, LogLinear,
    LogLinearConfig, PriorKind,
};
use crate::crops::{scene_seed, sliding_windows, CropSampler, Symmetry};
use crate::dataset::{read_npy, write_npy, Scene, Target};
use crate::export::{render_comparison, render_heatmap, render_semantics};
use crate::grid::Grid;
use crate::metrics::{score, speed_errors, GroundDistance, MetricsError};
use crate::models::{ModelKind, ModelSpec};
use crate::train::{
    read_json, write_json, Objective, Predictor, Recipe, RunState, Selection, TargetScale,
    TrainConfig, TrainError, TrainObserver, Trainer,
};

#[derive(Debug, thiserror::Error)]
pub enum CrossvalError {
    #[error(transparent)]
    Baseline(#[from] BaselineError),
    #[error(transparent)]
    Train(#[from] TrainError),
    #[error(transparent)]
    Metrics(#[from] MetricsError),
    #[error(transparent)]
    Models(#[from] crate::models::ModelsError),
    #[error(transparent)]
    Dataset(#[from] crate::dataset::DatasetError),
    #[error(transparent)]
    Crops(#[from] crate::crops::CropsError),
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: {message}")]
    Invalid { path: PathBuf, message: String },
    #[error("cross-validation setup: {0}")]
    Setup(String),
}

type Result<T> = std::result::Result<T, CrossvalError>;

/// A method under evaluation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", tag = "type")]
pub enum Method {
    Network {
        kind: ModelKind,
        preset: String,
        mask_ratio: f64,
        /// What it is trained against (the paper's loss by default).
        #[serde(default)]
        objective: Objective,
    },
    /// Uniform prior over walkable cells.
    Uniform,
    /// Per-class mean density from the training maps.
    ClassPrior,
    /// The log-linear model of multi-scale class context (ridge regression for speed).
    LogLinear,
}

impl Method {
    /// `semapp2[:preset][/objective]`, `mae-semapp2[:preset][/objective]`,
    /// `semapp[:preset][/objective]`, `uniform`, `class-prior`, `log-linear`.
    /// Objectives: `paper` (the default), `poisson`, `poisson+class-prior`,
    /// `poisson+log-linear` (see [`Objective`]).
    pub fn parse(spec: &str, mask_ratio: f64) -> Result<Self> {
        let (spec, objective) = match spec.split_once('/') {
            Some((s, o)) => (s, o.parse().map_err(CrossvalError::Setup)?),
            None => (spec, Objective::Paper),
        };
        let (name, preset) = spec.split_once(':').unwrap_or((spec, ""));
        match name {
            "uniform" => Ok(Method::Uniform),
            "class-prior" => Ok(Method::ClassPrior),
            "log-linear" => Ok(Method::LogLinear),
            other => {
                let kind = ModelKind::parse(other)?;
                let preset = if preset.is_empty() {
                    if kind == ModelKind::Semapp {
                        "cnn31"
                    } else {
                        "tiny"
                    }
                    .to_string()
                } else {
                    preset.to_string()
                };
                Ok(Method::Network {
                    kind,
                    preset,
                    mask_ratio: if kind == ModelKind::MaeSemapp2 {
                        mask_ratio
                    } else {
                        0.0
                    },
                    objective,
                })
            }
        }
    }

    /// Name used in file names and tables.
    pub fn label(&self) -> String {
        match self {
            Method::Uniform => "uniform".into(),
            Method::ClassPrior => "class-prior".into(),
            Method::LogLinear => "log-linear".into(),
            Method::Network {
                kind,
                preset,
                mask_ratio,
                objective,
            } => {
                let base = match kind {
                    ModelKind::MaeSemapp2 => {
                        format!(
                            "{kind}-{preset}-m{:02}",
                            (mask_ratio * 100.0).round() as u32
                        )
                    }
                    _ => format!("{kind}-{preset}"),
                };
                match objective {
                    Objective::Paper => base,
                    Objective::Poisson { prior: None } => format!("{base}-poisson"),
                    Objective::Poisson {
                        prior: Some(PriorKind::ClassPrior),
                    } => format!("{base}-poisson-cp"),
                    Objective::Poisson {
                        prior: Some(PriorKind::LogLinear),
                    } => format!("{base}-poisson-ll"),
                }
            }
        }
    }
}

/// Everything a cross-validation depends on (saved as `crossval.json`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CrossvalConfig {
    pub methods: Vec<Method>,
    pub target: Target,
    /// Test maps, one fold each.
    pub folds: Vec<String>,
    /// Validation maps per fold, drawn by seed from the non-test maps.
    pub val_count: usize,
    pub seed: u64,
    pub crop_size: usize,
    pub patch: usize,
    pub vit_recipe: Recipe,
    pub cnn_recipe: Recipe,
    pub crops: CropSampler,
    pub symmetries: Vec<Symmetry>,
    pub val_crops_per_scene: usize,
    pub target_scale: TargetScale,
    /// Sliding-window stride for whole-map prediction.
    pub stride: usize,
    pub ground: GroundDistanceName,
    pub dataset: String,
    /// Which maps a fold keeps out of training besides its test map.
    #[serde(default)]
    pub group_by: GroupBy,
    /// The log-linear baseline's features and penalty (also the networks'
    /// prior when they use it).
    #[serde(default)]
    pub loglinear: LogLinearConfig,
    /// How networks trained with the Poisson objective pick their best
    /// epoch (networks with the paper's objective follow the paper: by
    /// validation loss).
    #[serde(default)]
    pub selection: Selection,
}

/// The unit a fold leaves out.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum GroupBy {
    /// Only the test map (the paper's leave-one-map-out).
    #[default]
    Map,
    /// The test map and every other map of the same scene ([`scene_of`]).
    Scene,
}

impl std::str::FromStr for GroupBy {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        match s {
            "map" => Ok(GroupBy::Map),
            "scene" => Ok(GroupBy::Scene),
            other => Err(format!("unknown grouping \"{other}\": use map or scene")),
        }
    }
}

/// The place a map shows: its name without the trailing video number
/// (`stanford_coupa3` and `stanford_coupa0` are both `stanford_coupa`;
/// a name without digits is its own place).
pub fn scene_of(map: &str) -> &str {
    let stem = map.trim_end_matches(|c: char| c.is_ascii_digit());
    if stem.is_empty() {
        map
    } else {
        stem
    }
}

/// Serializable ground distance.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum GroundDistanceName {
    Manhattan,
    Euclidean,
}

impl From<GroundDistanceName> for GroundDistance {
    fn from(g: GroundDistanceName) -> Self {
        match g {
            GroundDistanceName::Manhattan => GroundDistance::Manhattan,
            GroundDistanceName::Euclidean => GroundDistance::Euclidean,
        }
    }
}

/// Progress of a cross-validation.
pub trait CrossvalObserver: TrainObserver {
    fn on_task(&self, _fold: usize, _folds: usize, _test: &str, _method: &str, _resumed: bool) {}
    fn on_result(&self, _result: &MapResult) {}
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> CrossvalError + '_ {
    move |source| CrossvalError::Io {
        path: path.to_owned(),
        source,
    }
}

/// The split of one fold: the same for every method.
pub fn fold_split(
    cfg: &CrossvalConfig,
    scenes: &[Scene],
    test: &str,
) -> (Vec<String>, Vec<String>) {
    let mut pool: Vec<String> = scenes
        .iter()
        .filter(|s| s.meta.name != test)
        .filter(|s| cfg.group_by == GroupBy::Map || scene_of(&s.meta.name) != scene_of(test))
        .filter(|s| s.target(cfg.target).is_some())
        .filter(|s| s.meta.width >= cfg.crop_size && s.meta.height >= cfg.crop_size)
        .map(|s| s.meta.name.clone())
        .collect();
    pool.sort();
    // scene_seed(0, name) is the plain FNV-1a hash of the name.
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed ^ scene_seed(0, test));
    pool.shuffle(&mut rng);
    let val: Vec<String> = pool.iter().take(cfg.val_count).cloned().collect();
    let mut train: Vec<String> = pool.into_iter().skip(cfg.val_count).collect();
    train.sort();
    (train, val)
}

/// Runs (or resumes) the cross-validation and writes the report.
pub fn run_crossval(
    cfg: &CrossvalConfig,
    scenes: &[Scene],
    out: &Path,
    device: Device,
    observer: &dyn CrossvalObserver,
) -> Result<CrossvalReport> {
    std::fs::create_dir_all(out).map_err(io(out))?;
    let cfg_path = out.join("crossval.json");
    if cfg_path.exists() {
        // (fold, method) results are independent: a rerun may add or drop
        // test maps and methods, but everything else must match the results
        // already there.
        // The training recipes are checked per training run instead (below),
        // so that a model family can join a finished run with its own budget
        // (e.g. the CNN with fewer epochs than the ViTs).
        let old: CrossvalConfig = read_json(&cfg_path)?;
        let expected = CrossvalConfig {
            folds: cfg.folds.clone(),
            methods: cfg.methods.clone(),
            vit_recipe: cfg.vit_recipe.clone(),
            cnn_recipe: cfg.cnn_recipe.clone(),
            ..old
        };
        if &expected != cfg {
            return Err(CrossvalError::Setup(format!(
                "{} holds a cross-validation with another configuration; use another --out",
                out.display()
            )));
        }
    }
    check_recipes(cfg, out)?;
    write_json(&cfg_path, cfg)?;
    let find = |n: &str| scenes.iter().find(|s| s.meta.name == n);
    for t in &cfg.folds {
        let s = find(t)
            .ok_or_else(|| CrossvalError::Setup(format!("test map {t} not in the dataset")))?;
        if s.target(cfg.target).is_none() {
            return Err(CrossvalError::Setup(format!(
                "test map {t} has no {} ground truth",
                cfg.target
            )));
        }
    }
    let figures = out.join("figures");
    std::fs::create_dir_all(&figures).map_err(io(&figures))?;
    let mut results = Vec::new();
    for (fi, test_name) in cfg.folds.iter().enumerate() {
        let test = find(test_name).ok_or_else(|| {
            CrossvalError::Setup(format!("test map {test_name} not in the dataset"))
        })?;
        let truth = test
            .target(cfg.target)
            .ok_or_else(|| CrossvalError::Setup(format!("{test_name}: no ground truth")))?;
        let (train, val) = fold_split(cfg, scenes, test_name);
        if train.is_empty() {
            return Err(CrossvalError::Setup(format!(
                "fold {test_name}: no training map left"
            )));
        }
        let fold_dir = out.join("folds").join(test_name);
        std::fs::create_dir_all(&fold_dir).map_err(io(&fold_dir))?;
        let px = 4;
        let sem_png = figures.join(format!("{test_name}_semantics.png"));
        save_png(
            &render_semantics(&test.semantics, &test.meta.class_set, px),
            &sem_png,
        )?;
        save_png(
            &render_heatmap(truth, px, None),
            &figures.join(format!("{test_name}_truth.png")),
        )?;
        for method in &cfg.methods {
            let label = method.label();
            let res_path = fold_dir.join(format!("{label}.json"));
            if res_path.exists() {
                observer.on_task(fi, cfg.folds.len(), test_name, &label, true);
                let mut r: MapResult = read_json(&res_path)?;
                // Results written before learning curves were kept: the
                // run's own state has them.
                let state = fold_dir.join(&label).join("state.json");
                if r.curve.is_empty() && state.exists() {
                    r.curve = read_json::<RunState>(&state)?.history;
                }
                results.push(r);
                continue;
            }
            observer.on_task(fi, cfg.folds.len(), test_name, &label, false);
            let start = Instant::now();
            let mut curve = Vec::new();
            let prediction = match method {
                Method::Uniform if cfg.target == Target::Speed => {
                    let refs: Vec<&Scene> = train.iter().filter_map(|n| find(n)).collect();
                    mean_speed_prior(&refs, test)?
                }
                Method::Uniform => uniform_walkable_prior(test)?,
                Method::ClassPrior => {
                    let refs: Vec<&Scene> = train.iter().filter_map(|n| find(n)).collect();
                    ClassPrior::fit(&refs, cfg.target)?.predict(test)?
                }
                Method::LogLinear => {
                    let refs: Vec<&Scene> = train.iter().filter_map(|n| find(n)).collect();
                    LogLinear::fit(&refs, cfg.target, &cfg.loglinear)?.predict(test)?
                }
                Method::Network {
                    kind,
                    preset,
                    mask_ratio,
                    objective,
                } => {
                    let run_dir = fold_dir.join(&label);
                    let spec = ModelSpec::new(
                        *kind,
                        preset,
                        test.semantics.channels(),
                        vec![cfg.target],
                        cfg.crop_size,
                        cfg.patch,
                        *mask_ratio,
                    )?;
                    let tc = TrainConfig {
                        model: spec,
                        recipe: if *kind == ModelKind::Semapp {
                            cfg.cnn_recipe.clone()
                        } else {
                            cfg.vit_recipe.clone()
                        },
                        crops: cfg.crops.clone(),
                        symmetries: cfg.symmetries.clone(),
                        val_crops_per_scene: cfg.val_crops_per_scene,
                        target_scale: cfg.target_scale,
                        train_scenes: train.clone(),
                        val_scenes: val.clone(),
                        seed: cfg.seed,
                        dataset: cfg.dataset.clone(),
                        objective: *objective,
                        selection: match objective {
                            Objective::Paper => Selection::ValLoss,
                            Objective::Poisson { .. } => cfg.selection,
                        },
                        val_stride: cfg.stride,
                        loglinear: cfg.loglinear.clone(),
                    };
                    let tc = match objective {
                        Objective::Paper => tc,
                        Objective::Poisson { .. } => TrainConfig {
                            target_scale: TargetScale::Mean,
                            // Windows nobody crossed teach "nobody walks here".
                            crops: CropSampler {
                                min_mass: -1.0,
                                ..tc.crops
                            },
                            ..tc
                        },
                    };
                    let trainer = if run_dir.join("config.json").exists() {
                        Trainer::open(&run_dir, device.clone())?
                    } else {
                        Trainer::create(tc, &run_dir, device.clone())?
                    };
                    curve = trainer.run(scenes, observer)?.history;
                    let predictor = Predictor::load(&run_dir, false, device.clone())?;
                    let size = cfg.crop_size;
                    let (w, h) = (test.meta.width.max(size), test.meta.height.max(size));
                    let windows = sliding_windows(w, h, size, cfg.stride)?;
                    let (grids, _) = predictor.predict_scene(test, &windows, 32)?;
                    grids
                        .into_iter()
                        .next()
                        .unwrap_or_else(|| Grid::zeros(test.meta.width, test.meta.height))
                }
            };
            let metrics = if cfg.target.is_distribution() {
                MetricRow::from(&score(
                    truth,
                    &prediction,
                    test.meta.cell_m,
                    cfg.ground.into(),
                )?)
            } else {
                MetricRow::from(&speed_errors(truth, &prediction)?)
            };
            let npy = fold_dir.join(format!("{label}.npy"));
            write_npy(
                &npy,
                &[prediction.height() as u64, prediction.width() as u64],
                prediction.data(),
            )?;
            save_png(
                &render_heatmap(&prediction, px, None),
                &figures.join(format!("{test_name}_{label}.png")),
            )?;
            save_png(
                &render_comparison(truth, &prediction, px),
                &figures.join(format!("{test_name}_{label}_vs_truth.png")),
            )?;
            let r = MapResult {
                test: test_name.clone(),
                method: label,
                train: train.clone(),
                val: val.clone(),
                metrics,
                seconds: start.elapsed().as_secs_f64(),
                curve,
            };
            write_json(&res_path, &r)?;
            observer.on_result(&r);
            results.push(r);
        }
    }
    let report = CrossvalReport::build(cfg, results);
    write_json(&out.join("report.json"), &report)?;
    let md = out.join("report.md");
    std::fs::write(&md, report.to_markdown()).map_err(io(&md))?;
    Ok(report)
}

/// Refuses to reuse a network's finished or started training run in `out`
/// whose recipe differs from the one `cfg` gives its family.
fn check_recipes(cfg: &CrossvalConfig, out: &Path) -> Result<()> {
    let Ok(entries) = std::fs::read_dir(out.join("folds")) else {
        return Ok(());
    };
    let folds: Vec<PathBuf> = entries.filter_map(|e| e.ok().map(|e| e.path())).collect();
    for m in &cfg.methods {
        let Method::Network { kind, .. } = m else {
            continue;
        };
        let (recipe, family) = if *kind == ModelKind::Semapp {
            (&cfg.cnn_recipe, "CNN")
        } else {
            (&cfg.vit_recipe, "ViT")
        };
        for d in &folds {
            let path = d.join(m.label()).join("config.json");
            if !path.exists() {
                continue;
            }
            let run: TrainConfig = read_json(&path)?;
            if &run.recipe != recipe {
                return Err(CrossvalError::Setup(format!(
                    "{} was trained with another {family} recipe (epochs, learning rate, ...) \
                     than this command's; use the same training flags or another --out",
                    path.display()
                )));
            }
        }
    }
    Ok(())
}

/// Reads a finished method's prediction back (for figures and re-scoring).
pub fn read_prediction(out: &Path, test: &str, label: &str) -> Result<Grid> {
    let p = out.join("folds").join(test).join(format!("{label}.npy"));
    let (shape, data) = read_npy(&p)?;
    let [h, w] = shape[..] else {
        return Err(CrossvalError::Invalid {
            path: p,
            message: format!("expected [H, W], got {shape:?}"),
        });
    };
    Grid::from_vec(w, h, data).ok_or(CrossvalError::Invalid {
        path: p,
        message: "size mismatch".into(),
    })
}

fn save_png(img: &image::RgbImage, path: &Path) -> Result<()> {
    img.save(path).map_err(|e| CrossvalError::Invalid {
        path: path.to_owned(),
        message: e.to_string(),
    })
}
