//! Leave-one-map-out cross-validation: every method on the same folds, the
//! same validation draws, the same crops and seeds; folds run one after
//! another, or each in its own process ([`run_fold`], merged by
//! [`merge_report`]), and a killed run resumes from the finished (fold,
//! method) pairs.
//! With [`GroupBy::Scene`] every fold still tests one map, but keeps the
//! other views of the same place (SDD's coupa0-3, gates0-6, ...) out of
//! training and validation: leave-one-scene-out.
//!
//! Layout of the output directory:
//! ```text
//! <out>/crossval.json                 the configuration (checked on resume)
//! <out>/folds/<test>/.lock            held by the process running the fold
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

pub use super::config::{
    scene_of, split_methods, CrossvalConfig, GroundDistanceName, GroupBy, Method, ParseMethodError,
};
use super::report::{CrossvalReport, MapResult, MetricRow};
use crate::baselines::{
    median_speed_prior, uniform_walkable_prior, BaselineError, ClassPrior, LogLinear,
};
use crate::crops::{scene_seed, CropSampler};
use crate::dataset::{read_npy, write_npy, Scene, Target};
use crate::grid::Grid;
use crate::io::at as io;
use crate::io::{read_json, write_json};
use crate::metrics::{score, speed_errors, MetricsError};
use crate::models::{Arch, DenseNetConfig, DenseNetPreset, ModelKind, ModelSpec};
use crate::objective::{Objective, TargetScale};
use crate::predict::{scene_windows, PredictError, Predictor, CORRECTION_WEIGHTS, PRIOR_MIXES};
use crate::rendering::{render_comparison, render_heatmap, render_semantics};
use crate::train::{
    initial_weights, RunState, Selection, TrainConfig, TrainError, TrainObserver, Trainer,
};

#[derive(Debug, thiserror::Error)]
pub enum CrossvalError {
    #[error(transparent)]
    Baseline(#[from] BaselineError),
    #[error(transparent)]
    Train(#[from] TrainError),
    #[error(transparent)]
    Predict(#[from] PredictError),
    #[error(transparent)]
    Metrics(#[from] MetricsError),
    #[error(transparent)]
    Models(#[from] crate::models::ModelsError),
    #[error(transparent)]
    Dataset(#[from] crate::dataset::DatasetError),
    #[error(transparent)]
    Crops(#[from] crate::crops::CropsError),
    #[error(transparent)]
    Io(#[from] crate::io::IoError),
    #[error(transparent)]
    Method(#[from] ParseMethodError),
    #[error("{path}: {message}")]
    Invalid { path: PathBuf, message: String },
    #[error("cross-validation setup: {0}")]
    Setup(String),
}

type Result<T> = std::result::Result<T, CrossvalError>;

/// Progress of a cross-validation.
pub trait CrossvalObserver: TrainObserver {
    fn on_task(&self, _fold: usize, _folds: usize, _test: &str, _method: &str, _resumed: bool) {}
    fn on_result(&self, _result: &MapResult) {}
}

/// The split of one fold, `(train, validation)`: the same for every method.
/// Validation maps are drawn by seed from the maps the fold's grouping does
/// not keep out; by scene ([`CrossvalConfig::val_group_by`]) they are whole
/// places of at most `val_count` maps together, possibly fewer.
pub fn fold_split(
    cfg: &CrossvalConfig,
    scenes: &[Scene],
    test: &str,
) -> (Vec<String>, Vec<String>) {
    let mut pool: Vec<String> = scenes
        .iter()
        .filter(|s| !cfg.group_by.same_group(&s.meta.name, test))
        .filter(|s| s.target(cfg.target).is_some())
        .filter(|s| s.meta.width >= cfg.crop_size && s.meta.height >= cfg.crop_size)
        .map(|s| s.meta.name.clone())
        .collect();
    pool.sort();
    // scene_seed(0, name) is the plain FNV-1a hash of the name.
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed ^ scene_seed(0, test));
    pool.shuffle(&mut rng);
    // Whole groups in the shuffled order of their first map, each taken if
    // it still fits in val_count (by map: the first val_count maps). A
    // group met again is either taken already or still too large, as val
    // only grows.
    let mut val: Vec<String> = Vec::new();
    for name in &pool {
        if val.len() == cfg.val_count {
            break;
        }
        if val.contains(name) {
            continue;
        }
        let group: Vec<&String> = pool
            .iter()
            .filter(|m| cfg.val_group_by.same_group(m, name))
            .collect();
        if val.len() + group.len() <= cfg.val_count {
            val.extend(group.into_iter().cloned());
        }
    }
    let mut train: Vec<String> = pool.into_iter().filter(|n| !val.contains(n)).collect();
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
    prepare(cfg, scenes, out)?;
    let mut results = Vec::new();
    for fi in 0..cfg.folds.len() {
        results.extend(run_fold_at(cfg, scenes, out, fi, device.clone(), observer)?);
    }
    write_report(cfg, results, out)
}

/// Runs (or resumes) fold `index` of the cross-validation alone (`--fold-index`,
/// e.g. one task of a Slurm array), beside other processes running other
/// folds into the same `out`; [`merge_report`] makes the report once they
/// are done. A fold is the unit: its methods share training runs.
pub fn run_fold(
    cfg: &CrossvalConfig,
    scenes: &[Scene],
    out: &Path,
    index: usize,
    device: Device,
    observer: &dyn CrossvalObserver,
) -> Result<Vec<MapResult>> {
    if index >= cfg.folds.len() {
        return Err(CrossvalError::Setup(format!(
            "fold index {index}: this cross-validation has folds 0..{} ({})",
            cfg.folds.len().saturating_sub(1),
            cfg.folds.join(", ")
        )));
    }
    prepare(cfg, scenes, out)?;
    run_fold_at(cfg, scenes, out, index, device, observer)
}

/// The report of every (fold, method) result in `out` (as `run_crossval`
/// writes it at its end), written to `report.json` and `report.md`.
/// Refuses while results are missing, naming them, unless `partial`.
pub fn merge_report(out: &Path, partial: bool) -> Result<CrossvalReport> {
    let cfg_path = out.join("crossval.json");
    if !cfg_path.is_file() {
        return Err(CrossvalError::Setup(format!(
            "{}: not found: is {} a cross-validation's output directory?",
            cfg_path.display(),
            out.display()
        )));
    }
    let cfg: CrossvalConfig = read_json(&cfg_path)?;
    let mut results = Vec::new();
    let mut missing = Vec::new();
    for test in &cfg.folds {
        for m in &cfg.methods {
            let path = out
                .join("folds")
                .join(test)
                .join(format!("{}.json", m.label()));
            if path.is_file() {
                results.push(read_json::<MapResult>(&path)?);
            } else {
                missing.push(format!("{test}/{}", m.label()));
            }
        }
    }
    if !missing.is_empty() && !partial {
        return Err(CrossvalError::Setup(format!(
            "{} of {} (fold, method) results are not in {} yet: {}",
            missing.len(),
            cfg.folds.len() * cfg.methods.len(),
            out.display(),
            missing.join(", ")
        )));
    }
    write_report(&cfg, results, out)
}

fn write_report(
    cfg: &CrossvalConfig,
    results: Vec<MapResult>,
    out: &Path,
) -> Result<CrossvalReport> {
    let report = CrossvalReport::build(cfg, results);
    write_json(&out.join("report.json"), &report)?;
    crate::io::atomic_write(&out.join("report.md"), report.to_markdown().as_bytes())?;
    Ok(report)
}

/// Checks (or records) the configuration in `out` and the test maps.
fn prepare(cfg: &CrossvalConfig, scenes: &[Scene], out: &Path) -> Result<()> {
    if cfg.folds.is_empty() || cfg.methods.is_empty() {
        return Err(CrossvalError::Setup("no fold or no method to run".into()));
    }
    // Every fold's training and validation maps, once.
    let splits: Vec<(Vec<String>, Vec<String>)> = cfg
        .folds
        .iter()
        .map(|f| fold_split(cfg, scenes, f))
        .collect();
    for m in &cfg.methods {
        let Method::Network {
            objective,
            shrink,
            prior_mix,
            also,
            refit,
            ..
        } = m
        else {
            continue;
        };
        if *refit && splits.iter().any(|(_, val)| val.is_empty()) {
            return Err(CrossvalError::Setup(format!(
                "{}: @refit trains again on the validation maps for the epochs chosen on them; \
                 this cross-validation has none (--val 0)",
                m.label()
            )));
        }
        if also.contains(&cfg.target) {
            return Err(CrossvalError::Setup(format!(
                "{}: @also names {}, the target it is scored on; @also lists the other targets",
                m.label(),
                cfg.target
            )));
        }
        // Every head's target, the scored one's and @also's.
        let heads = std::iter::once(cfg.target).chain(also.iter().copied());
        if let Some(t) = heads.clone().find(|&t| !objective.fits(t)) {
            return Err(CrossvalError::Setup(format!(
                "{}: its objective does not model {t} (Poisson objectives model distributions, \
                 MAE objectives speed)",
                m.label()
            )));
        }
        if !also.is_empty() && (*shrink || *prior_mix) {
            return Err(CrossvalError::Setup(format!(
                "{}: @shrink and @mix choose on the validation KL of every head, not of the \
                 scored target alone; use them without @also",
                m.label()
            )));
        }
        for &t in also {
            let learns_from = |name: &String| {
                splits
                    .iter()
                    .any(|(train, val)| train.contains(name) || val.contains(name))
            };
            let lacking = scenes
                .iter()
                .find(|s| s.target(t).is_none() && learns_from(&s.meta.name));
            if let Some(s) = lacking {
                return Err(CrossvalError::Setup(format!(
                    "{}: map {} trains or validates it but has no {t} ground truth to learn",
                    m.label(),
                    s.meta.name
                )));
            }
        }
        if (*shrink || *prior_mix) && !cfg.target.is_distribution() {
            return Err(CrossvalError::Setup(format!(
                "{}: @shrink and @mix choose by KL on the validation maps, which speed has not",
                m.label()
            )));
        }
    }
    // A blend reads its parts' predictions on the same map: they must be
    // methods of this run, computed before it in the fold.
    for (i, m) in cfg.methods.iter().enumerate() {
        let Method::Blend { parts } = m else {
            continue;
        };
        for part in parts {
            if !cfg.methods[..i].contains(part) {
                return Err(CrossvalError::Setup(format!(
                    "{}: its part {} is not among the methods listed before it; list it \
                     before the blend",
                    m.label(),
                    part.label()
                )));
            }
        }
    }
    let trains_networks = cfg
        .methods
        .iter()
        .any(|m| matches!(m, Method::Network { .. }));
    for (test_name, (_, val)) in cfg.folds.iter().zip(&splits) {
        if trains_networks && cfg.val_count > 0 && val.is_empty() {
            return Err(CrossvalError::Setup(format!(
                "fold {test_name}: no place of at most {} maps is left to validate on \
                 (validation by scene takes whole places): raise the validation count or \
                 validate by map",
                cfg.val_count
            )));
        }
    }
    std::fs::create_dir_all(out).map_err(io(out))?;
    let cfg_path = out.join("crossval.json");
    if cfg_path.exists() {
        // (fold, method) results are independent: a rerun may add or drop
        // test maps and methods, but everything else must match the results
        // already there.
        // The training recipes are checked per training run instead (below),
        // so that a model family can join a finished run with its own budget
        // (e.g. the CNN with fewer epochs than the ViTs).
        // The selection of epochs binds only the Poisson networks already run.
        let old: CrossvalConfig = read_json(&cfg_path)?;
        let selection = if selects_epochs(&old) {
            old.selection
        } else {
            cfg.selection
        };
        let expected = CrossvalConfig {
            folds: cfg.folds.clone(),
            methods: cfg.methods.clone(),
            vit_recipe: cfg.vit_recipe.clone(),
            cnn_recipe: cfg.cnn_recipe.clone(),
            cnn_dropout: cfg.cnn_dropout,
            vit_dropout: cfg.vit_dropout,
            selection,
            ..old
        };
        if &expected != cfg {
            return Err(CrossvalError::Setup(format!(
                "{} holds a cross-validation with another configuration ({}); use the same \
                 flags and --data path, or another --out",
                out.display(),
                config_differences(&expected, cfg)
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
    Ok(())
}

/// The fields of `crossval.json` in which `old` and `new` differ, each
/// with both values (shortened), for the refusal to mix them.
fn config_differences(old: &CrossvalConfig, new: &CrossvalConfig) -> String {
    let (Ok(serde_json::Value::Object(a)), Ok(serde_json::Value::Object(b))) =
        (serde_json::to_value(old), serde_json::to_value(new))
    else {
        return "unreadable".into();
    };
    let short = |v: Option<&serde_json::Value>| {
        let s = v.map_or_else(|| "none".to_string(), |v| v.to_string());
        if s.chars().count() > 80 {
            s.chars().take(77).collect::<String>() + "..."
        } else {
            s
        }
    };
    let mut keys: Vec<&String> = a.keys().chain(b.keys()).collect();
    keys.sort();
    keys.dedup();
    keys.into_iter()
        .filter(|k| a.get(*k) != b.get(*k))
        .map(|k| format!("{k}: {} there, {} here", short(a.get(k)), short(b.get(k))))
        .collect::<Vec<_>>()
        .join("; ")
}

/// One fold: every method on test map `cfg.folds[fi]`, resuming from the
/// methods already finished. A lock on the fold's directory keeps a second
/// process off it (the OS lifts it when a task dies; its finished results
/// stay, each written whole).
fn run_fold_at(
    cfg: &CrossvalConfig,
    scenes: &[Scene],
    out: &Path,
    fi: usize,
    device: Device,
    observer: &dyn CrossvalObserver,
) -> Result<Vec<MapResult>> {
    let find = |n: &str| scenes.iter().find(|s| s.meta.name == n);
    let figures = out.join("figures");
    std::fs::create_dir_all(&figures).map_err(io(&figures))?;
    let mut results = Vec::new();
    let test_name = &cfg.folds[fi];
    let test = find(test_name)
        .ok_or_else(|| CrossvalError::Setup(format!("test map {test_name} not in the dataset")))?;
    let truth = test
        .target(cfg.target)
        .ok_or_else(|| CrossvalError::Setup(format!("{test_name}: no ground truth")))?;
    let (train, val) = fold_split(cfg, scenes, test_name);
    if train.is_empty() {
        return Err(CrossvalError::Setup(format!(
            "fold {test_name}: no training map left"
        )));
    }
    // What a network under @refit trains on in the end.
    let mut trained_on: Vec<String> = train.iter().chain(&val).cloned().collect();
    trained_on.sort();
    let fold_dir = out.join("folds").join(test_name);
    std::fs::create_dir_all(&fold_dir).map_err(io(&fold_dir))?;
    let lock_path = fold_dir.join(".lock");
    let lock = std::fs::File::create(&lock_path).map_err(io(&lock_path))?;
    if let Err(e) = lock.try_lock() {
        return Err(CrossvalError::Setup(format!(
            "fold {test_name} is being run by another process ({}: {e})",
            lock_path.display()
        )));
    }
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
            // Results written before learning curves and best epochs were
            // kept: the run's own state has them.
            let state = fold_dir.join(method.run_label(0)).join("state.json");
            if (r.curve.is_empty() || r.best_epoch.is_none()) && state.exists() {
                let state: RunState = read_json(&state)?;
                if r.curve.is_empty() {
                    r.curve = state.history;
                }
                r.best_epoch.get_or_insert(state.best_epoch);
            }
            results.push(r);
            continue;
        }
        observer.on_task(fi, cfg.folds.len(), test_name, &label, false);
        let start = Instant::now();
        let mut curve = Vec::new();
        let mut best_epoch = None;
        let mut correction_weights = Vec::new();
        let mut prior_mixes = Vec::new();
        let prediction = match method {
            Method::Uniform if cfg.target == Target::Speed => {
                let refs: Vec<&Scene> = train.iter().filter_map(|n| find(n)).collect();
                median_speed_prior(&refs, test)?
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
            Method::Blend { parts } => blend(out, test_name, parts)?,
            Method::Network {
                kind,
                preset,
                mask_ratio,
                objective,
                stitching,
                members,
                seed_offset,
                init,
                shrink,
                prior_mix,
                cross_fit,
                also,
                refit,
            } => {
                // The scored target's head first: its prediction is grid 0.
                let targets = std::iter::once(cfg.target).chain(also.iter().copied());
                let spec = ModelSpec::new(
                    *kind,
                    preset,
                    test.semantics.channels(),
                    targets.collect(),
                    cfg.crop_size,
                    cfg.patch,
                    *mask_ratio,
                )?;
                let dropout = match kind {
                    ModelKind::Semapp => cfg.cnn_dropout,
                    ModelKind::Semapp2 | ModelKind::MaeSemapp2 => cfg.vit_dropout,
                };
                let spec = match dropout {
                    Some(p) => spec.with_dropout(p)?,
                    None => spec,
                };
                let windows = scene_windows(test, cfg.crop_size, cfg.stride)?;
                // @shrink and @mix choose on the fold's validation maps, as
                // the epoch was chosen: the test map is not looked at.
                let val_scenes: Vec<&Scene> = val.iter().filter_map(|n| find(n)).collect();
                let mut mean: Option<Grid> = None;
                for k in 0..*members {
                    let run_dir = fold_dir.join(method.run_label(k));
                    let seed = (seed_offset + k) as u64;
                    let init = init.as_deref().map(|p| initial_weights(Path::new(p)));
                    let config = |train: &[String], val: &[String]| {
                        let mut tc =
                            network_config(cfg, &spec, *objective, train, val, seed, init.clone());
                        tc.cross_fit_prior = cross_fit.then_some(cfg.group_by);
                        tc
                    };
                    let open_or_create = |dir: &Path, tc: TrainConfig| {
                        if dir.join("config.json").exists() {
                            Trainer::open(dir, device.clone())
                        } else {
                            Trainer::create(tc, dir, device.clone())
                        }
                    };
                    let trainer = open_or_create(&run_dir, config(&train, &val))?;
                    let state = trainer.run(scenes, observer)?;
                    if k == 0 {
                        curve = state.history;
                        best_epoch = Some(state.best_epoch);
                    }
                    let (run_dir, last) = if *refit {
                        // The epochs chosen on the validation maps, now
                        // trained on them too: the same schedule, stopped
                        // there, and nothing left to stop early on.
                        let dir = fold_dir.join(format!("{}-refit", method.run_label(k)));
                        let mut tc = config(&trained_on, &[]);
                        tc.recipe.patience = 0;
                        open_or_create(&dir, tc)?.run_until(scenes, observer, state.best_epoch)?;
                        (dir, true)
                    } else {
                        (run_dir, false)
                    };
                    let mut predictor = Predictor::load(&run_dir, last, device.clone())?
                        .with_stitching(stitching.clone());
                    if *shrink {
                        let choice = predictor.choose_correction_weight(
                            &val_scenes,
                            cfg.stride,
                            32,
                            &CORRECTION_WEIGHTS,
                        )?;
                        correction_weights.push(choice.weight);
                        predictor = predictor.with_correction_weight(choice.weight)?;
                    }
                    if *prior_mix {
                        let choice = predictor.choose_prior_mix(
                            &val_scenes,
                            cfg.stride,
                            32,
                            &PRIOR_MIXES,
                        )?;
                        prior_mixes.push(choice.mix);
                        predictor = predictor.with_prior_mix(choice.mix)?;
                    }
                    let (grids, _) = predictor.predict_scene(test, &windows, 32)?;
                    let g = grids
                        .into_iter()
                        .next()
                        .unwrap_or_else(|| Grid::zeros(test.meta.width, test.meta.height));
                    // Members' distributions (or speeds) are averaged:
                    // the mixture's KL is at most the members' mean KL.
                    mean = Some(add_grid(mean, g));
                }
                let mut g = mean.unwrap_or_else(|| Grid::zeros(test.meta.width, test.meta.height));
                let n = (*members).max(1) as f32;
                g.data_mut().iter_mut().for_each(|v| *v /= n);
                g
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
        let refits = matches!(method, Method::Network { refit: true, .. });
        let r = MapResult {
            test: test_name.clone(),
            method: label,
            train: if refits {
                trained_on.clone()
            } else {
                train.clone()
            },
            val: val.clone(),
            metrics,
            seconds: start.elapsed().as_secs_f64(),
            curve,
            best_epoch,
            correction_weights,
            prior_mixes,
        };
        write_json(&res_path, &r)?;
        observer.on_result(&r);
        results.push(r);
    }
    Ok(results)
}

/// The training run of ensemble member `k` of a network in one fold (member
/// `k` draws its initialisation, batches and crops from `seed + k`).
fn network_config(
    cfg: &CrossvalConfig,
    spec: &ModelSpec,
    objective: Objective,
    train: &[String],
    val: &[String],
    k: u64,
    init: Option<PathBuf>,
) -> TrainConfig {
    let tc = TrainConfig {
        model: spec.clone(),
        recipe: if spec.kind == ModelKind::Semapp {
            cfg.cnn_recipe.clone()
        } else {
            cfg.vit_recipe.clone()
        },
        crops: CropSampler {
            seed: cfg.crops.seed.wrapping_add(k),
            ..cfg.crops.clone()
        },
        symmetries: cfg.symmetries.clone(),
        val_crops_per_scene: cfg.val_crops_per_scene,
        target_scale: cfg.target_scale,
        train_scenes: train.to_vec(),
        val_scenes: val.to_vec(),
        seed: cfg.seed.wrapping_add(k),
        dataset: cfg.dataset.clone(),
        objective,
        selection: selection_of(cfg, objective),
        val_stride: cfg.stride,
        loglinear: cfg.loglinear.clone(),
        init,
        cross_fit_prior: None,
    };
    match objective {
        Objective::Paper | Objective::Mae { .. } => tc,
        Objective::Poisson { .. } => TrainConfig {
            target_scale: TargetScale::Mean,
            // Windows nobody crossed teach "nobody walks here".
            crops: CropSampler {
                min_mass: -1.0,
                ..tc.crops
            },
            ..tc
        },
    }
}

/// How a network trained with `objective` picks its best epoch: the paper's
/// and the MAE objective by validation loss, the Poisson one as configured.
fn selection_of(cfg: &CrossvalConfig, objective: Objective) -> Selection {
    match objective {
        Objective::Paper | Objective::Mae { .. } => Selection::ValLoss,
        Objective::Poisson { .. } => cfg.selection,
    }
}

/// Whether a method of `cfg` picks its best epoch by `cfg.selection`.
fn selects_epochs(cfg: &CrossvalConfig) -> bool {
    cfg.methods.iter().any(|m| {
        matches!(
            m,
            Method::Network {
                objective: Objective::Poisson { .. },
                ..
            }
        )
    })
}

/// Refuses to reuse a network's finished or started training run in `out`
/// whose recipe differs from the one `cfg` gives its family.
fn check_recipes(cfg: &CrossvalConfig, out: &Path) -> Result<()> {
    let Ok(entries) = std::fs::read_dir(out.join("folds")) else {
        return Ok(());
    };
    let folds: Vec<PathBuf> = entries.filter_map(|e| e.ok().map(|e| e.path())).collect();
    for m in &cfg.methods {
        let Method::Network {
            kind,
            preset,
            members,
            objective,
            ..
        } = m
        else {
            continue;
        };
        let selection = selection_of(cfg, *objective);
        // The dropout each family's runs must have: the flag's, else the
        // preset's (the ViTs' presets have none).
        let (recipe, family, flag, dropout) = if *kind == ModelKind::Semapp {
            let preset = DenseNetPreset::parse(preset).map(|p| DenseNetConfig::preset(p, 1, 1));
            let dropout = preset.map(|c| cfg.cnn_dropout.unwrap_or(c.dropout));
            (&cfg.cnn_recipe, "CNN", "--cnn-dropout", dropout)
        } else {
            let dropout = Some(cfg.vit_dropout.unwrap_or(0.0));
            (&cfg.vit_recipe, "ViT", "--vit-dropout", dropout)
        };
        for (d, k) in folds
            .iter()
            .flat_map(|d| (0..*members).map(move |k| (d, k)))
        {
            let path = d.join(m.run_label(k)).join("config.json");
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
            if run.selection != selection {
                return Err(CrossvalError::Setup(format!(
                    "{} chose its best epoch by {} (this command: by {}); use the same \
                     --select-by or another --out",
                    path.display(),
                    run.selection,
                    selection
                )));
            }
            let trained = match &run.model.arch {
                Arch::DenseNet(c) => c.dropout,
                Arch::Vit(c) => c.dropout,
            };
            if let Some(want) = dropout.filter(|&want| want != trained) {
                return Err(CrossvalError::Setup(format!(
                    "{} was trained with {family} dropout {trained} (this command: {want}); \
                     use the same {flag} or another --out",
                    path.display()
                )));
            }
        }
    }
    Ok(())
}

/// The cell-by-cell mean of the predictions of `parts` on `test`, as the
/// fold has written them.
fn blend(out: &Path, test: &str, parts: &[Method]) -> Result<Grid> {
    let mut mean: Option<Grid> = None;
    for part in parts {
        let label = part.label();
        let g = read_prediction(out, test, &label).map_err(|e| {
            CrossvalError::Setup(format!(
                "the blend needs {label}'s prediction on {test}, which cannot be read ({e}); \
                 its result was kept without its prediction: run the blend in a fresh --out"
            ))
        })?;
        if let Some(m) = &mean {
            if (m.width(), m.height()) != (g.width(), g.height()) {
                return Err(CrossvalError::Setup(format!(
                    "the blend's parts predict {test} at different sizes ({}x{} and {}x{} \
                     for {label})",
                    m.width(),
                    m.height(),
                    g.width(),
                    g.height()
                )));
            }
        }
        mean = Some(add_grid(mean, g));
    }
    let mut g = mean.ok_or_else(|| CrossvalError::Setup("a blend of no method".into()))?;
    let n = parts.len() as f32;
    g.data_mut().iter_mut().for_each(|v| *v /= n);
    Ok(g)
}

/// `sum + g` cell by cell (`g` itself for the first term): the running
/// sum behind an ensemble's and a blend's mean prediction on one map.
fn add_grid(sum: Option<Grid>, g: Grid) -> Grid {
    match sum {
        None => g,
        Some(mut m) => {
            for (a, b) in m.data_mut().iter_mut().zip(g.data()) {
                *a += b;
            }
            m
        }
    }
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
