//! Training end to end on a tiny synthetic scene: resumption is exact and
//! a trained model predicts whole maps.

mod common;

use common::{stripes, stripes_with_stops};

use burn::prelude::Device;
use semapp_core::baselines::{LogLinearConfig, NetworkPrior, PriorKind, PRIOR_FLOOR};
use semapp_core::crops::{sliding_windows, CropSampler, Symmetry};
use semapp_core::dataset::Scene;
use semapp_core::dataset::Target;
use semapp_core::grid::Layers;
use semapp_core::models::{ModelKind, ModelSpec};
use semapp_core::objective::{Objective, TargetScale};
use semapp_core::predict::{Predictor, Stitching};
use semapp_core::train::{Recipe, Selection, Silent, TrainConfig, Trainer};

/// The largest absolute difference between two equally long grids.
fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
    a.iter()
        .zip(b)
        .map(|(a, b)| (a - b).abs())
        .fold(0f32, f32::max)
}

/// burn's random generator is per process, not per device: runs in parallel
/// test threads would draw from it in an arbitrary interleaving.
static RNG_LOCK: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn config(kind: ModelKind, preset: &str) -> TrainConfig {
    let model = ModelSpec::new(kind, preset, 5, vec![Target::Occupancy], 16, 4, 0.5).unwrap();
    TrainConfig {
        model,
        recipe: Recipe {
            epochs: 3,
            batch_size: 4,
            base_lr: 2e-2,
            warmup_epochs: 1.0,
            patience: 0,
            ..Recipe::for_kind(kind)
        },
        crops: CropSampler {
            size: 16,
            per_scene: 4,
            min_mass: 0.0,
            seed: 5,
        },
        symmetries: vec![Symmetry::Identity, Symmetry::Rot90],
        val_crops_per_scene: 2,
        target_scale: TargetScale::Max,
        train_scenes: vec!["a".into(), "b".into()],
        val_scenes: vec!["c".into()],
        seed: 9,
        dataset: String::new(),
        objective: Objective::Paper,
        selection: Selection::ValLoss,
        val_stride: 8,
        loglinear: LogLinearConfig::default(),
        init: None,
        cross_fit_prior: None,
    }
}

/// The Poisson objective, correcting `prior`, best epoch by validation KL.
fn poisson_config(kind: ModelKind, preset: &str, prior: Option<PriorKind>) -> TrainConfig {
    let mut cfg = config(kind, preset);
    cfg.objective = Objective::Poisson { prior };
    cfg.target_scale = TargetScale::Mean;
    cfg.selection = Selection::ValKl;
    cfg.crops.min_mass = -1.0;
    cfg
}

#[test]
fn resumed_run_equals_uninterrupted_run() {
    let _guard = RNG_LOCK.lock().unwrap_or_else(|e| e.into_inner());
    let scenes = vec![stripes("a", 0), stripes("b", 3), stripes("c", 6)];
    for (kind, preset) in [
        (ModelKind::MaeSemapp2, "tiny"),
        (ModelKind::Semapp, "cnn31"),
    ] {
        let tmp = tempfile::tempdir().unwrap();
        let whole = Trainer::create(
            config(kind, preset),
            &tmp.path().join("whole"),
            Device::flex(),
        )
        .unwrap()
        .run(&scenes, &Silent)
        .unwrap();
        let dir = tmp.path().join("split");
        let first = Trainer::create(config(kind, preset), &dir, Device::flex())
            .unwrap()
            .run_until(&scenes, &Silent, 1)
            .unwrap();
        assert_eq!(first.epochs_done, 1);
        let resumed = Trainer::open(&dir, Device::flex())
            .unwrap()
            .run(&scenes, &Silent)
            .unwrap();
        assert_eq!(resumed.epochs_done, 3);
        for (a, b) in whole.history.iter().zip(&resumed.history) {
            assert!(
                (a.train_loss - b.train_loss).abs() <= 1e-5 * a.train_loss.abs().max(1e-3),
                "{kind}: {a:?} vs {b:?}"
            );
            assert!(
                (a.val_loss - b.val_loss).abs() <= 1e-5 * a.val_loss.abs().max(1e-3),
                "{kind}: {a:?} vs {b:?}"
            );
        }
        // The run directory documents itself.
        let csv = std::fs::read_to_string(dir.join("metrics.csv")).unwrap();
        assert_eq!(csv.lines().count(), 4, "{csv}");
        assert!(dir.join("loss.png").is_file() && dir.join("config.json").is_file());
        // Creating a run over an existing one is refused.
        assert!(Trainer::create(config(kind, preset), &dir, Device::flex()).is_err());
    }
}

#[test]
fn trained_model_predicts_whole_maps() {
    let _guard = RNG_LOCK.lock().unwrap_or_else(|e| e.into_inner());
    let scenes = vec![stripes("a", 0), stripes("b", 3), stripes("c", 6)];
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("run");
    let mut cfg = config(ModelKind::Semapp2, "tiny");
    cfg.recipe.epochs = 2;
    Trainer::create(cfg, &dir, Device::flex())
        .unwrap()
        .run(&scenes, &Silent)
        .unwrap();
    let p = Predictor::load(&dir, false, Device::flex()).unwrap();
    let test = stripes("t", 1);
    let windows = sliding_windows(32, 32, 16, 4).unwrap();
    let (grids, coverage) = p.predict_map(&test.semantics, &windows, 8).unwrap();
    assert_eq!(coverage, 1.0);
    assert_eq!(grids.len(), 1);
    assert_eq!((grids[0].width(), grids[0].height()), (32, 32));
    assert!((grids[0].sum() - 1.0).abs() < 1e-4);
    assert_eq!(windows.len(), 25);
    // Each window is predicted on its own: how the windows are split into
    // batches (25 windows: batches of 7, 7, 7, 4 at batch 8) does not
    // change the map.
    for batch in [1, 25, 100] {
        let (other, _) = p.predict_map(&test.semantics, &windows, batch).unwrap();
        let diff = max_abs_diff(grids[0].data(), other[0].data());
        assert!(diff < 1e-6, "batch {batch}: max diff {diff}");
    }
}

/// A run started from another run's weights (`init`, e.g. pretrained on
/// simulated cities) starts exactly there: at learning rate 0 it predicts
/// what the other run predicts. Weights that are not there are refused
/// before anything is written.
#[test]
fn run_started_from_weights_starts_from_them() {
    let _guard = RNG_LOCK.lock().unwrap_or_else(|e| e.into_inner());
    let scenes = vec![stripes("a", 0), stripes("b", 3), stripes("c", 6)];
    let tmp = tempfile::tempdir().unwrap();
    let pre = tmp.path().join("pre");
    let mut cfg = config(ModelKind::Semapp2, "tiny");
    cfg.recipe.epochs = 2;
    Trainer::create(cfg.clone(), &pre, Device::flex())
        .unwrap()
        .run(&scenes, &Silent)
        .unwrap();
    let fine = tmp.path().join("fine");
    let mut frozen = cfg.clone();
    frozen.recipe.epochs = 1;
    frozen.recipe.base_lr = 0.0;
    frozen.recipe.min_lr = 0.0;
    frozen.seed = 123;
    frozen.init = Some(semapp_core::train::initial_weights(&pre));
    Trainer::create(frozen.clone(), &fine, Device::flex())
        .unwrap()
        .run(&scenes, &Silent)
        .unwrap();
    let test = stripes("t", 1);
    let windows = sliding_windows(32, 32, 16, 4).unwrap();
    let predict = |dir: &std::path::Path| {
        let p = Predictor::load(dir, false, Device::flex()).unwrap();
        p.predict_map(&test.semantics, &windows, 8).unwrap().0
    };
    let (a, b) = (predict(&pre), predict(&fine));
    assert_eq!(max_abs_diff(a[0].data(), b[0].data()), 0.0);
    // From a random start instead, the same frozen run predicts otherwise.
    let random = tmp.path().join("random");
    frozen.init = None;
    Trainer::create(frozen.clone(), &random, Device::flex())
        .unwrap()
        .run(&scenes, &Silent)
        .unwrap();
    assert!(max_abs_diff(a[0].data(), predict(&random)[0].data()) > 1e-4);
    frozen.init = Some(tmp.path().join("nowhere").join("best.bpk"));
    let err = Trainer::create(frozen, &tmp.path().join("x"), Device::flex())
        .err()
        .unwrap()
        .to_string();
    assert!(
        err.contains("nowhere") && err.contains("not found"),
        "{err}"
    );
    assert!(!tmp.path().join("x").exists());
}

/// Test-time augmentation over the 8 symmetries of the square makes a
/// whole-map prediction equivariant (on windows placed symmetrically):
/// predicting a rotated or mirrored map gives the rotated or mirrored
/// prediction, which a single view of each window does not. Tapered
/// overlaps keep the map a distribution.
#[test]
fn test_time_symmetries_make_predictions_equivariant() {
    let _guard = RNG_LOCK.lock().unwrap_or_else(|e| e.into_inner());
    let cfg = config(ModelKind::Semapp2, "tiny");
    let device = Device::flex();
    let net = cfg.model.init(&device).unwrap();
    let plain = Predictor::new(cfg.model.clone(), net, 16, device);
    let tta = Predictor::new(cfg.model.clone(), plain.net.clone(), 16, Device::flex())
        .with_stitching(Stitching {
            symmetries: Symmetry::ALL.to_vec(),
            taper: true,
        });
    let test = stripes("t", 1);
    // Offsets 0, 8, 16 on a 32-cell side: the same set read from either end.
    let windows = sliding_windows(32, 32, 16, 8).unwrap();
    let as_layers = |p: &Predictor, sem: &Layers| {
        let (g, _) = p.predict_map(sem, &windows, 8).unwrap();
        assert!((g[0].sum() - 1.0).abs() < 1e-4);
        Layers::stack(&g).unwrap()
    };
    let mut worst_plain = 0f32;
    for g in [Symmetry::Rot90, Symmetry::FlipH, Symmetry::Transpose] {
        let moved = g.apply(&test.semantics);
        let want = g.apply(&as_layers(&tta, &test.semantics));
        let got = as_layers(&tta, &moved);
        let diff = max_abs_diff(got.channel(0), want.channel(0));
        assert!(diff < 1e-6, "{g:?}: max diff {diff}");
        let want = g.apply(&as_layers(&plain, &test.semantics));
        let got = as_layers(&plain, &moved);
        worst_plain = worst_plain.max(max_abs_diff(got.channel(0), want.channel(0)));
    }
    assert!(
        worst_plain > 1e-5,
        "a single view is equivariant too ({worst_plain}): the test shows nothing"
    );
}

/// An untrained correction (last layer zero) adds nothing: the whole-map
/// prediction is the fitted prior's floored distribution exactly, for both
/// priors and both network families, however the windows overlap.
#[test]
fn untrained_correction_reproduces_the_prior_exactly() {
    let _guard = RNG_LOCK.lock().unwrap_or_else(|e| e.into_inner());
    let train = [stripes("a", 0), stripes("b", 3)];
    let refs: Vec<&Scene> = train.iter().collect();
    let test = stripes("t", 1);
    for prior in [PriorKind::ClassPrior, PriorKind::LogLinear] {
        let fitted =
            NetworkPrior::fit(prior, &refs, Target::Occupancy, &LogLinearConfig::default())
                .unwrap();
        let q = fitted.distribution(&test).unwrap();
        let n = q.len() as f64;
        for (kind, preset) in [(ModelKind::Semapp2, "tiny"), (ModelKind::Semapp, "cnn31")] {
            let cfg = poisson_config(kind, preset, Some(prior));
            let device = Device::flex();
            let net = cfg.model.init(&device).unwrap().zero_head();
            let mut p = Predictor::new(cfg.model.clone(), net, 16, device);
            p.objective = cfg.objective;
            p.target_scale = TargetScale::Mean;
            p.priors = vec![fitted.clone()];
            let stitchings = [
                Stitching::default(),
                Stitching {
                    symmetries: Symmetry::ALL.to_vec(),
                    taper: true,
                },
            ];
            for (stride, stitching) in [4, 16].into_iter().zip(stitchings) {
                p.stitching = stitching;
                let windows = sliding_windows(32, 32, 16, stride).unwrap();
                let (grids, _) = p.predict_scene(&test, &windows, 8).unwrap();
                for (got, &want) in grids[0].data().iter().zip(q.data()) {
                    let want = (1.0 - PRIOR_FLOOR) * want as f64 + PRIOR_FLOOR / n;
                    assert!(
                        (*got as f64 - want).abs() < 1e-6 * want.max(1e-3),
                        "{prior} {kind} stride {stride}: {got} vs {want}"
                    );
                }
            }
            // Without the scene (and so its cell size), a prior cannot be placed.
            let windows = sliding_windows(32, 32, 16, 4).unwrap();
            assert!(p.predict_map(&test.semantics, &windows, 8).is_err());
        }
    }
}

/// `stripes` with a speed map: 3.6 m/s on the vertical walkways, 6 m/s on
/// the horizontal ones (both above the paper's 3 m/s cap), nobody on terrain.
fn with_speed(name: &str, offset: usize) -> Scene {
    let mut s = stripes(name, offset);
    let (w, h) = (s.meta.width, s.meta.height);
    let mut speed = semapp_core::grid::Grid::zeros(w, h);
    for r in 0..h {
        for c in 0..w {
            if (r + offset) % 12 < 2 {
                speed.set(c, r, 6.0);
            } else if (c + offset) % 10 < 3 {
                speed.set(c, r, 3.6);
            }
        }
    }
    s.speed = Some(speed);
    s
}

/// The MAE objective on speed, correcting `prior`.
fn speed_config(prior: Option<PriorKind>) -> TrainConfig {
    let mut cfg = config(ModelKind::Semapp2, "tiny");
    cfg.model.targets = vec![Target::Speed];
    cfg.objective = Objective::Mae { prior };
    cfg
}

/// An untrained correction of a speed prior predicts the prior's speeds
/// (m/s) exactly, for both network families and both priors.
#[test]
fn untrained_speed_correction_reproduces_the_prior_speed() {
    let _guard = RNG_LOCK.lock().unwrap_or_else(|e| e.into_inner());
    let train = [with_speed("a", 0), with_speed("b", 3)];
    let refs: Vec<&Scene> = train.iter().collect();
    let test = with_speed("t", 1);
    let windows = sliding_windows(32, 32, 16, 4).unwrap();
    for prior in [PriorKind::ClassPrior, PriorKind::LogLinear] {
        let fitted =
            NetworkPrior::fit(prior, &refs, Target::Speed, &LogLinearConfig::default()).unwrap();
        let want = fitted.distribution(&test).unwrap();
        assert!(want.max() > 3.0, "{prior}: the prior never passes 3 m/s");
        for (kind, preset) in [(ModelKind::Semapp2, "tiny"), (ModelKind::Semapp, "cnn31")] {
            let mut cfg = speed_config(Some(prior));
            cfg.model = ModelSpec::new(kind, preset, 5, vec![Target::Speed], 16, 4, 0.0).unwrap();
            let device = Device::flex();
            let net = cfg.model.init(&device).unwrap().zero_head();
            let mut p = Predictor::new(cfg.model.clone(), net, 16, device);
            p.objective = cfg.objective;
            p.priors = vec![fitted.clone()];
            let (grids, _) = p.predict_scene(&test, &windows, 8).unwrap();
            let diff = max_abs_diff(grids[0].data(), want.data());
            assert!(diff < 1e-5, "{prior} {kind}: max diff {diff} m/s");
            // A speed prior is not banded: tiled prediction says so.
            let tmp = tempfile::tempdir().unwrap();
            let sem_path = tmp.path().join("sem.npy");
            semapp_core::dataset::write_npy(&sem_path, &[5, 32, 32], test.semantics.data())
                .unwrap();
            let out = tmp.path().join("speed.npy");
            let err = p
                .predict_tiled(
                    &mut semapp_core::dataset::NpyRows::open(&sem_path).unwrap(),
                    0.4,
                    &semapp_core::predict::TiledOptions {
                        stride: 4,
                        batch: 8,
                        strip_rows: 20,
                    },
                    std::slice::from_ref(&out),
                    &mut |_, _| {},
                )
                .unwrap_err();
            assert!(err.to_string().contains("whole-map"), "{err}");
            assert!(!out.exists());
            // Weights and mixes are chosen by KL, which speed has not.
            assert!(p
                .choose_correction_weight(&[&test], 4, 8, &[1.0, 0.0])
                .is_err());
        }
    }
}

/// MAE training on speed end to end: the prior is a candidate (an epoch is
/// kept only if its validation error beats the prior's), training moves
/// the prediction, and predicted speeds are never negative.
#[test]
fn mae_run_keeps_its_prior_unless_an_epoch_beats_it() {
    let _guard = RNG_LOCK.lock().unwrap_or_else(|e| e.into_inner());
    let scenes = vec![with_speed("a", 0), with_speed("b", 3), with_speed("c", 6)];
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("run");
    let mut cfg = speed_config(Some(PriorKind::LogLinear));
    cfg.recipe.epochs = 2;
    let state = Trainer::create(cfg, &dir, Device::flex())
        .unwrap()
        .run(&scenes, &Silent)
        .unwrap();
    let prior_loss = state.prior_val_loss.unwrap();
    assert!(state.prior_val_kl.is_none());
    let best = state
        .history
        .iter()
        .map(|r| r.val_loss)
        .fold(prior_loss, f64::min);
    assert_eq!(state.best_val, best);
    assert_eq!(state.best_epoch == 0, best == prior_loss);
    let test = with_speed("t", 1);
    let windows = sliding_windows(32, 32, 16, 4).unwrap();
    let last = Predictor::load(&dir, true, Device::flex()).unwrap();
    assert_eq!(last.priors[0].target(), Target::Speed);
    let prior = last.priors[0].distribution(&test).unwrap();
    let (trained, _) = last.predict_scene(&test, &windows, 8).unwrap();
    assert!(trained[0].data().iter().all(|&v| v >= 0.0));
    let moved = max_abs_diff(trained[0].data(), prior.data());
    assert!(moved > 1e-4, "the trained map equals the prior ({moved})");
}

/// Poisson training end to end: the prior is fitted from the training maps
/// and saved, the best epoch is chosen by whole-map validation KL (recorded
/// per epoch), and the predicted map sums to 1 whatever the batching.
#[test]
fn poisson_run_selects_by_validation_kl_and_predicts_scenes() {
    let _guard = RNG_LOCK.lock().unwrap_or_else(|e| e.into_inner());
    let scenes = vec![stripes("a", 0), stripes("b", 3), stripes("c", 6)];
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("run");
    let mut cfg = poisson_config(ModelKind::Semapp2, "tiny", Some(PriorKind::LogLinear));
    cfg.recipe.epochs = 2;
    let state = Trainer::create(cfg, &dir, Device::flex())
        .unwrap()
        .run(&scenes, &Silent)
        .unwrap();
    let kls: Vec<f64> = state.history.iter().map(|r| r.val_kl.unwrap()).collect();
    assert_eq!(kls.len(), 2);
    // The prior itself is the first candidate: an epoch is kept only if it beats it.
    let prior_kl = state.prior_val_kl.unwrap();
    let best = kls.iter().cloned().fold(prior_kl, f64::min);
    assert_eq!(state.best_val, best);
    assert_eq!(state.best_epoch == 0, best == prior_kl);
    let csv = std::fs::read_to_string(dir.join("metrics.csv")).unwrap();
    assert!(
        csv.starts_with("epoch,train_loss,val_loss,val_kl,"),
        "{csv}"
    );
    assert!(dir.join("prior.json").is_file());
    let p = Predictor::load(&dir, false, Device::flex()).unwrap();
    assert_eq!(p.priors.len(), 1);
    let test = stripes("t", 1);
    let windows = sliding_windows(32, 32, 16, 4).unwrap();
    let (grids, _) = p.predict_scene(&test, &windows, 8).unwrap();
    assert!((grids[0].sum() - 1.0).abs() < 1e-4);
    // Training moved the correction away from zero: the last weights' map
    // is not the prior's (the best may be, when no epoch beat the prior).
    let prior = p.priors[0].distribution(&test).unwrap();
    let last = Predictor::load(&dir, true, Device::flex()).unwrap();
    let (trained, _) = last.predict_scene(&test, &windows, 8).unwrap();
    let moved = max_abs_diff(trained[0].data(), prior.data());
    assert!(
        moved > 1e-4,
        "the trained map equals the prior (max diff {moved})"
    );
    for batch in [1, 25] {
        let (other, _) = p.predict_scene(&test, &windows, batch).unwrap();
        let diff = max_abs_diff(grids[0].data(), other[0].data());
        assert!(diff < 1e-6, "batch {batch}: max diff {diff}");
    }
}

/// A log-linear model of two striped scenes at two radii.
fn small_log_linear() -> NetworkPrior {
    let train = [stripes("a", 0), stripes("b", 3)];
    let refs: Vec<&Scene> = train.iter().collect();
    let ll = LogLinearConfig {
        radii_m: vec![1.0, 3.0],
        ..LogLinearConfig::default()
    };
    NetworkPrior::fit(PriorKind::LogLinear, &refs, Target::Occupancy, &ll).unwrap()
}

/// A network with random weights (a correction far from zero; the same
/// weights at every call), predicting as a correction to a log-linear
/// model fitted on two scenes.
fn random_correction(device: &Device) -> Predictor {
    let fitted = small_log_linear();
    let cfg = poisson_config(ModelKind::Semapp2, "tiny", Some(PriorKind::LogLinear));
    device.seed(17);
    let mut p = Predictor::new(
        cfg.model.clone(),
        cfg.model.init(device).unwrap(),
        16,
        device.clone(),
    );
    p.objective = cfg.objective;
    p.target_scale = TargetScale::Mean;
    p.priors = vec![fitted];
    p
}

/// The correction weight scales the network's log-intensity correction: 0
/// is the prior exactly, 1 the network as it is, and any weight `w` the
/// normalised geometric interpolation `q0^(1-w) q1^w` of the two, whole map
/// or tiled.
#[test]
fn correction_weight_interpolates_prior_and_network_in_log_space() {
    let _guard = RNG_LOCK.lock().unwrap_or_else(|e| e.into_inner());
    let device = Device::flex();
    let test = stripes("t", 1);
    let windows = sliding_windows(32, 32, 16, 4).unwrap();
    let at = |w: f64| {
        random_correction(&device)
            .with_correction_weight(w)
            .unwrap()
            .predict_scene(&test, &windows, 8)
            .unwrap()
            .0
            .remove(0)
    };
    let (q0, q1, q_half, q_amp) = (at(0.0), at(1.0), at(0.5), at(1.5));
    let prior = random_correction(&device).priors[0]
        .distribution(&test)
        .unwrap();
    let n = prior.len() as f64;
    for (got, &want) in q0.data().iter().zip(prior.data()) {
        let want = (1.0 - PRIOR_FLOOR) * want as f64 + PRIOR_FLOOR / n;
        assert!((*got as f64 - want).abs() < 1e-6 * want.max(1e-3));
    }
    let (plain, _) = random_correction(&device)
        .predict_scene(&test, &windows, 8)
        .unwrap();
    assert!(max_abs_diff(plain[0].data(), q1.data()) < 1e-7);
    assert!(
        max_abs_diff(q0.data(), q1.data()) > 1e-4,
        "no correction to scale"
    );
    for (w, q) in [(0.5, &q_half), (1.5, &q_amp)] {
        // ln q_w - (1-w) ln q0 - w ln q1 is the same constant in every cell.
        let c: Vec<f64> = q
            .data()
            .iter()
            .zip(q0.data().iter().zip(q1.data()))
            .map(|(&q, (&a, &b))| {
                (q as f64).ln() - (1.0 - w) * (a as f64).ln() - w * (b as f64).ln()
            })
            .collect();
        let spread =
            c.iter().cloned().fold(f64::MIN, f64::max) - c.iter().cloned().fold(f64::MAX, f64::min);
        assert!(spread < 1e-4, "weight {w}: log-offset spread {spread}");
    }
    // Tiled prediction scales the correction the same way.
    let tiled = tiled_occupancy(
        &random_correction(&device)
            .with_correction_weight(0.5)
            .unwrap(),
        &test,
    );
    assert!(max_abs_diff(&tiled, q_half.data()) <= 1e-5 * q_half.max());
    // Refused: a weight that is not a number, and any weight but 1 for a
    // network without a prior.
    assert!(random_correction(&device)
        .with_correction_weight(f64::NAN)
        .is_err());
    assert!(without_prior(&device).with_correction_weight(0.5).is_err());
    assert!(without_prior(&device).with_correction_weight(1.0).is_ok());
}

/// `p`'s occupancy prediction of the 32 x 32 scene `test` in strips of 20
/// rows (16-cell windows at stride 4), as `semapp predict --tiled` makes it.
fn tiled_occupancy(p: &Predictor, test: &Scene) -> Vec<f32> {
    use semapp_core::dataset::{read_npy, write_npy, NpyRows};
    use semapp_core::predict::TiledOptions;
    let tmp = tempfile::tempdir().unwrap();
    let sem_path = tmp.path().join("sem.npy");
    write_npy(&sem_path, &[5, 32, 32], test.semantics.data()).unwrap();
    let out = tmp.path().join("occupancy.npy");
    let options = TiledOptions {
        stride: 4,
        batch: 8,
        strip_rows: 20,
    };
    p.predict_tiled(
        &mut NpyRows::open(&sem_path).unwrap(),
        test.meta.cell_m,
        &options,
        std::slice::from_ref(&out),
        &mut |_, _| {},
    )
    .unwrap();
    read_npy(&out).unwrap().1
}

/// An untrained network with the paper's objective: no prior to correct.
fn without_prior(device: &Device) -> Predictor {
    let cfg = config(ModelKind::Semapp2, "tiny");
    Predictor::new(
        cfg.model.clone(),
        cfg.model.init(device).unwrap(),
        16,
        device.clone(),
    )
}

/// The mean KL(P‖Q) of `q`'s whole-map occupancy predictions of `scenes`
/// (32 x 32 stripes, 16-cell windows at stride 4), computed here as a user
/// would, to check what a predictor reports of itself.
fn mean_kl(q: &Predictor, scenes: &[Scene]) -> f64 {
    use semapp_core::metrics::{kl_divergence, PAPER_EPS};
    let windows = sliding_windows(32, 32, 16, 4).unwrap();
    scenes
        .iter()
        .map(|s| {
            let (g, _) = q.predict_scene(s, &windows, 8).unwrap();
            let t = s.occupancy.as_ref().unwrap();
            kl_divergence(t.data(), g[0].data(), 32, 32, PAPER_EPS).unwrap()
        })
        .sum::<f64>()
        / scenes.len() as f64
}

/// The candidate with the lowest KL among `(candidate, KL)` pairs.
fn lowest(tried: &[(f64, f64)]) -> f64 {
    tried
        .iter()
        .cloned()
        .fold(
            (f64::NAN, f64::INFINITY),
            |b, t| if t.1 < b.1 { t } else { b },
        )
        .0
}

/// The weight chosen on scenes with ground truth is the one with the lowest
/// mean KL, and each KL it reports is the KL of that weight's prediction.
#[test]
fn correction_weight_is_chosen_by_kl_on_the_given_scenes() {
    let _guard = RNG_LOCK.lock().unwrap_or_else(|e| e.into_inner());
    let device = Device::flex();
    let val = [stripes("v", 2), stripes("w", 5)];
    let refs: Vec<&Scene> = val.iter().collect();
    let weights = [1.0, 0.0, 0.5, 1.5];
    let p = random_correction(&device);
    let choice = p.choose_correction_weight(&refs, 4, 8, &weights).unwrap();
    assert_eq!(choice.tried.len(), weights.len());
    for &(w, kl) in &choice.tried {
        let q = random_correction(&device)
            .with_correction_weight(w)
            .unwrap();
        let mean = mean_kl(&q, &val);
        assert!(
            (kl - mean).abs() < 1e-9 * mean.max(1.0),
            "weight {w}: {kl} vs {mean}"
        );
    }
    assert_eq!(choice.weight, lowest(&choice.tried));
    // A scene without ground truth cannot choose.
    let mut blind = stripes("x", 0);
    blind.occupancy = None;
    assert!(p
        .choose_correction_weight(&[&blind], 4, 8, &weights)
        .is_err());
    assert!(p.choose_correction_weight(&refs, 4, 8, &[]).is_err());
}

/// The prior mix `a` predicts `(1 - a) q + a q_prior`, cell by cell, with
/// `q` the network's distribution (its correction weight applied) and
/// `q_prior` the prior's: 0 is the network, 1 the prior, whole map or tiled.
#[test]
fn prior_mix_is_the_mixture_of_network_and_prior_distributions() {
    let _guard = RNG_LOCK.lock().unwrap_or_else(|e| e.into_inner());
    let device = Device::flex();
    let test = stripes("t", 1);
    let windows = sliding_windows(32, 32, 16, 4).unwrap();
    let at = |w: f64, a: f64| {
        random_correction(&device)
            .with_correction_weight(w)
            .unwrap()
            .with_prior_mix(a)
            .unwrap()
            .predict_scene(&test, &windows, 8)
            .unwrap()
            .0
            .remove(0)
    };
    let (net, prior, half) = (at(1.0, 0.0), at(0.0, 0.0), at(0.5, 0.0));
    let (plain, _) = random_correction(&device)
        .predict_scene(&test, &windows, 8)
        .unwrap();
    assert!(max_abs_diff(plain[0].data(), net.data()) < 1e-7);
    assert!(
        max_abs_diff(net.data(), prior.data()) > 1e-4,
        "network and prior agree: nothing to mix"
    );
    assert!(max_abs_diff(at(1.0, 1.0).data(), prior.data()) < 1e-7);
    for (q, w, a) in [(&net, 1.0, 0.3), (&half, 0.5, 0.3), (&net, 1.0, 0.05)] {
        let got = at(w, a);
        let want: Vec<f32> = q
            .data()
            .iter()
            .zip(prior.data())
            .map(|(&q, &p)| ((1.0 - a) * q as f64 + a * p as f64) as f32)
            .collect();
        assert!(
            max_abs_diff(got.data(), &want) < 1e-7,
            "weight {w}, mix {a}"
        );
        assert!((got.data().iter().map(|&v| v as f64).sum::<f64>() - 1.0).abs() < 1e-5);
    }
    // Tiled prediction mixes the same way.
    let tiled = tiled_occupancy(
        &random_correction(&device)
            .with_correction_weight(0.5)
            .unwrap()
            .with_prior_mix(0.3)
            .unwrap(),
        &test,
    );
    let whole = at(0.5, 0.3);
    assert!(max_abs_diff(&tiled, whole.data()) <= 1e-5 * whole.max());
    // Refused: shares outside [0, 1], and any share but 0 without a prior.
    for bad in [-0.1, 1.5, f64::NAN] {
        assert!(
            random_correction(&device).with_prior_mix(bad).is_err(),
            "{bad}"
        );
    }
    assert!(without_prior(&device).with_prior_mix(0.3).is_err());
    assert!(without_prior(&device).with_prior_mix(0.0).is_ok());
}

/// The prior's share chosen on scenes with ground truth is the one with
/// the lowest mean KL, each reported KL that share's, under the
/// predictor's own correction weight.
#[test]
fn prior_mix_is_chosen_by_kl_on_the_given_scenes() {
    let _guard = RNG_LOCK.lock().unwrap_or_else(|e| e.into_inner());
    let device = Device::flex();
    let val = [stripes("v", 2), stripes("w", 5)];
    let refs: Vec<&Scene> = val.iter().collect();
    let mixes = [0.0, 0.1, 0.5, 1.0];
    let p = random_correction(&device)
        .with_correction_weight(1.5)
        .unwrap();
    let choice = p.choose_prior_mix(&refs, 4, 8, &mixes).unwrap();
    assert_eq!(choice.tried.len(), mixes.len());
    for &(a, kl) in &choice.tried {
        let q = random_correction(&device)
            .with_correction_weight(1.5)
            .unwrap()
            .with_prior_mix(a)
            .unwrap();
        let mean = mean_kl(&q, &val);
        assert!(
            (kl - mean).abs() < 1e-9 * mean.max(1.0),
            "mix {a}: {kl} vs {mean}"
        );
    }
    assert_eq!(choice.mix, lowest(&choice.tried));
    // Shares outside [0, 1], none at all, or scenes without ground truth
    // cannot choose.
    assert!(p.choose_prior_mix(&refs, 4, 8, &[0.0, 1.2]).is_err());
    assert!(p.choose_prior_mix(&refs, 4, 8, &[]).is_err());
    let mut blind = stripes("x", 0);
    blind.occupancy = None;
    assert!(p.choose_prior_mix(&[&blind], 4, 8, &mixes).is_err());
}

#[test]
fn configurations_that_cannot_train_are_refused() {
    let tmp = tempfile::tempdir().unwrap();
    let mut bad = Vec::new();
    let mut c = config(ModelKind::Semapp2, "tiny");
    c.recipe.batch_size = 0;
    bad.push(c);
    let mut c = config(ModelKind::Semapp2, "tiny");
    c.recipe.epochs = 0;
    bad.push(c);
    // Poisson needs mean-scaled targets; the paper's outputs cannot reach them.
    let mut c = poisson_config(ModelKind::Semapp2, "tiny", None);
    c.target_scale = TargetScale::Max;
    bad.push(c);
    let mut c = config(ModelKind::Semapp2, "tiny");
    c.target_scale = TargetScale::Mean;
    bad.push(c);
    let mut c = poisson_config(ModelKind::Semapp2, "tiny", None);
    c.model.targets = vec![Target::Speed];
    bad.push(c);
    // The MAE objective models speed only.
    let mut c = speed_config(Some(PriorKind::ClassPrior));
    c.model.targets = vec![Target::Occupancy];
    bad.push(c);
    let mut c = speed_config(None);
    c.selection = Selection::ValKl;
    bad.push(c);
    for (i, c) in bad.into_iter().enumerate() {
        let dir = tmp.path().join(format!("r{i}"));
        assert!(
            Trainer::create(c, &dir, Device::flex()).is_err(),
            "case {i}"
        );
        assert!(!dir.exists(), "case {i} left a directory behind");
    }
}

/// A run leaves burn as a safetensors file and comes back as the same run:
/// the same configuration and prior, and exactly the same predictions. A
/// file from elsewhere (no run in its metadata) imports once told which
/// network it holds.
#[test]
fn runs_round_trip_through_safetensors_exactly() {
    use semapp_core::export::weights::{export_run, import_run, ForeignNetwork};
    let _guard = RNG_LOCK.lock().unwrap_or_else(|e| e.into_inner());
    let scenes = vec![stripes("a", 0), stripes("b", 3), stripes("c", 6)];
    let test = stripes("t", 1);
    let windows = sliding_windows(32, 32, 16, 8).unwrap();
    let tmp = tempfile::tempdir().unwrap();
    for (kind, preset, prior) in [
        (ModelKind::Semapp2, "tiny", Some(PriorKind::LogLinear)),
        (ModelKind::Semapp, "cnn31", None),
    ] {
        let run = tmp.path().join(format!("{kind}-run"));
        let mut cfg = poisson_config(kind, preset, prior);
        cfg.recipe.epochs = 1;
        cfg.recipe.warmup_epochs = 0.0;
        cfg.selection = Selection::ValLoss;
        Trainer::create(cfg, &run, Device::flex())
            .unwrap()
            .run(&scenes, &Silent)
            .unwrap();
        let file = tmp.path().join(format!("{kind}.safetensors"));
        export_run(&run, false, &file).unwrap();
        let back = tmp.path().join(format!("{kind}-back"));
        import_run(&file, &back, None).unwrap();
        for f in ["config.json", "prior.json"] {
            assert_eq!(
                std::fs::read_to_string(run.join(f))
                    .ok()
                    .map(|s| s.trim().to_owned()),
                std::fs::read_to_string(back.join(f))
                    .ok()
                    .map(|s| s.trim().to_owned()),
                "{kind}: {f}"
            );
        }
        let predict = |dir: &std::path::Path| {
            let p = Predictor::load(dir, false, Device::flex()).unwrap();
            p.predict_scene(&test, &windows, 8).unwrap().0.remove(0)
        };
        assert_eq!(predict(&run).data(), predict(&back).data(), "{kind}");
        // A run is never replaced.
        assert!(import_run(&file, &back, None).is_err());
    }
    // Weights without semapp's metadata: refused until the network is named.
    let spec = ModelSpec::new(
        ModelKind::Semapp2,
        "tiny",
        5,
        vec![Target::Occupancy],
        16,
        4,
        0.0,
    )
    .unwrap();
    let net = spec.init(&Device::flex()).unwrap();
    let bare = tmp.path().join("bare.safetensors");
    net.save_safetensors(&spec, &bare, &[]).unwrap();
    let dir = tmp.path().join("foreign");
    let e = import_run(&bare, &dir, None).unwrap_err().to_string();
    assert!(
        e.contains("bare.safetensors") && e.contains("--model"),
        "{e}"
    );
    assert!(!dir.exists());
    let foreign = ForeignNetwork {
        spec: spec.clone(),
        crop_size: 16,
    };
    import_run(&bare, &dir, Some(foreign)).unwrap();
    let direct = Predictor::new(spec, net, 16, Device::flex());
    let imported = Predictor::load(&dir, false, Device::flex()).unwrap();
    let (a, _) = direct.predict_map(&test.semantics, &windows, 8).unwrap();
    let (b, _) = imported.predict_map(&test.semantics, &windows, 8).unwrap();
    assert_eq!(a[0].data(), b[0].data());
}

/// A map predicted in strips of rows, streamed to disk, equals the
/// whole-map prediction in memory: with a prior (whose normalisers come
/// from passes over the map) and test-time views, and with the paper's
/// objective; on maps smaller than a crop, not a multiple of the stride,
/// and read from a `.npy` on disk.
#[test]
fn tiled_prediction_equals_whole_map_prediction() {
    use semapp_core::dataset::{read_npy, write_npy, NpyRows};
    use semapp_core::predict::TiledOptions;
    let _guard = RNG_LOCK.lock().unwrap_or_else(|e| e.into_inner());
    let fitted = small_log_linear();
    let tmp = tempfile::tempdir().unwrap();
    let device = Device::flex();
    let poisson = {
        let cfg = poisson_config(ModelKind::Semapp2, "tiny", Some(PriorKind::LogLinear));
        let mut p = Predictor::new(
            cfg.model.clone(),
            cfg.model.init(&device).unwrap(),
            16,
            device.clone(),
        )
        .with_stitching(Stitching {
            symmetries: Symmetry::ALL.to_vec(),
            taper: true,
        });
        p.objective = cfg.objective;
        p.target_scale = TargetScale::Mean;
        p.priors = vec![fitted];
        p
    };
    let cfg = config(ModelKind::Semapp, "cnn31");
    let paper = Predictor::new(
        cfg.model.clone(),
        cfg.model.init(&device).unwrap(),
        16,
        device.clone(),
    );
    let base = stripes("t", 1);
    for (w, h) in [(30, 27), (12, 20)] {
        let mut scene = base.clone();
        scene.semantics = base.semantics.window(0, 0, w, h);
        scene.meta.width = w;
        scene.meta.height = h;
        scene.occupancy = None;
        scene.speed = None;
        scene.reference = None;
        let sem_path = tmp.path().join(format!("sem-{w}x{h}.npy"));
        write_npy(&sem_path, &[5, h as u64, w as u64], scene.semantics.data()).unwrap();
        for (name, p) in [("poisson", &poisson), ("paper", &paper)] {
            let stride = 5;
            let windows = sliding_windows(w.max(16), h.max(16), 16, stride).unwrap();
            let (want, want_cov) = p.predict_scene(&scene, &windows, 8).unwrap();
            for strip_rows in [16, 21, 200] {
                let out = tmp.path().join(format!("{name}-{w}-{strip_rows}.npy"));
                let options = TiledOptions {
                    stride,
                    batch: 8,
                    strip_rows,
                };
                let mut calls = 0;
                let mut rows = NpyRows::open(&sem_path).unwrap();
                let got = p
                    .predict_tiled(
                        &mut rows,
                        scene.meta.cell_m,
                        &options,
                        std::slice::from_ref(&out),
                        &mut |_, _| calls += 1,
                    )
                    .unwrap();
                assert_eq!((got.width, got.height), (w, h));
                assert_eq!(got.windows, windows.len());
                assert!((got.coverage - want_cov).abs() < 1e-12);
                assert!(calls > 0);
                let (shape, data) = read_npy(&out).unwrap();
                assert_eq!(shape, [h, w]);
                let diff = max_abs_diff(&data, want[0].data());
                let peak = want[0].max();
                assert!(
                    diff <= 1e-5 * peak,
                    "{name} {w}x{h} strips of {strip_rows}: max diff {diff} (peak {peak})"
                );
                let sum: f64 = data.iter().map(|&v| v as f64).sum();
                assert!((sum - 1.0).abs() < 1e-4, "{name}: sums to {sum}");
            }
        }
    }
    // A map whose channels are not the model's is refused before any work.
    let wrong = Layers::zeros(3, 20, 20);
    let mut rows = &wrong;
    let out = tmp.path().join("wrong.npy");
    let options = TiledOptions {
        stride: 4,
        batch: 8,
        strip_rows: 16,
    };
    let err = paper
        .predict_tiled(
            &mut rows,
            0.4,
            &options,
            std::slice::from_ref(&out),
            &mut |_, _| {},
        )
        .unwrap_err();
    assert!(err.to_string().contains("3 semantic channels"), "{err}");
    assert!(!out.exists());
}

/// With several targets the validation KL is their mean, or the first
/// target's alone under `ValKlFirst` (the others auxiliary): checked on the
/// untrained network, which is its priors exactly.
#[test]
fn validation_kl_of_several_targets_is_their_mean_or_the_first_alone() {
    use semapp_core::metrics::{kl_divergence, PAPER_EPS};
    let _guard = RNG_LOCK.lock().unwrap_or_else(|e| e.into_inner());
    let scenes: Vec<Scene> = [("a", 0), ("b", 3), ("c", 6)]
        .into_iter()
        .map(|(n, o)| stripes_with_stops(n, o))
        .collect();
    let val = &scenes[2];
    for selection in [Selection::ValKl, Selection::ValKlFirst] {
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path().join("run");
        let mut cfg = poisson_config(ModelKind::Semapp2, "tiny", Some(PriorKind::LogLinear));
        let targets = vec![Target::Occupancy, Target::Stops];
        cfg.model = ModelSpec::new(ModelKind::Semapp2, "tiny", 5, targets, 16, 4, 0.5).unwrap();
        cfg.recipe.epochs = 1;
        cfg.selection = selection;
        let state = Trainer::create(cfg, &dir, Device::flex())
            .unwrap()
            .run(&scenes, &Silent)
            .unwrap();
        let p = Predictor::load(&dir, false, Device::flex()).unwrap();
        let kl = |i: usize, t: Target| {
            assert_eq!(p.priors[i].target(), t);
            let q = p.priors[i].distribution(val).unwrap();
            let truth = val.target(t).unwrap();
            kl_divergence(truth.data(), q.data(), 32, 32, PAPER_EPS).unwrap()
        };
        let (occupancy, stops) = (kl(0, Target::Occupancy), kl(1, Target::Stops));
        assert!((occupancy - stops).abs() > 1e-2, "{occupancy} {stops}");
        let want = match selection {
            Selection::ValKlFirst => occupancy,
            _ => 0.5 * (occupancy + stops),
        };
        let got = state.prior_val_kl.unwrap();
        // f32 stitching against the priors' maps: equal to about 2e-4; the
        // mean and the first target's KL differ by more than 5e-3.
        assert!(
            (got - want).abs() < 1e-3 * want,
            "{selection}: {got} against {want}"
        );
        assert!(state.history[0].val_kl.is_some());
    }
}
