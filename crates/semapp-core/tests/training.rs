//! Training end to end on a tiny synthetic scene: resumption is exact and
//! a trained model predicts whole maps.

mod common;

use common::stripes;

use burn::prelude::Device;
use semapp_core::crops::{sliding_windows, CropSampler, Symmetry};
use semapp_core::dataset::Target;
use semapp_core::models::{ModelKind, ModelSpec};
use semapp_core::train::{Predictor, Recipe, Silent, TargetScale, TrainConfig, Trainer};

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
    }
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
        let diff = grids[0]
            .data()
            .iter()
            .zip(other[0].data())
            .map(|(a, b)| (a - b).abs())
            .fold(0f32, f32::max);
        assert!(diff < 1e-6, "batch {batch}: max diff {diff}");
    }
}
