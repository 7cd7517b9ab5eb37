//! Cross-validation end to end on tiny synthetic scenes.

mod common;

use burn::prelude::Device;
use common::stripes;
use semapp_core::crops::{CropSampler, Symmetry};
use semapp_core::dataset::Target;
use semapp_core::eval::crossval::{
    run_crossval, CrossvalConfig, CrossvalObserver, GroundDistanceName, Method,
};
use semapp_core::train::{Recipe, TargetScale, TrainObserver};

struct Quiet;
impl TrainObserver for Quiet {}
impl CrossvalObserver for Quiet {}

fn config() -> CrossvalConfig {
    let short = |kind| Recipe {
        epochs: 2,
        batch_size: 4,
        base_lr: 2e-2,
        warmup_epochs: 1.0,
        patience: 0,
        ..Recipe::for_kind(kind)
    };
    CrossvalConfig {
        methods: vec![
            Method::parse("semapp2", 0.0).unwrap(),
            Method::parse("mae-semapp2", 0.5).unwrap(),
            Method::parse("semapp", 0.0).unwrap(),
            Method::Uniform,
            Method::ClassPrior,
        ],
        target: Target::Occupancy,
        folds: vec!["a".into(), "b".into(), "c".into()],
        val_count: 1,
        seed: 3,
        crop_size: 16,
        patch: 4,
        vit_recipe: short(semapp_core::models::ModelKind::Semapp2),
        cnn_recipe: short(semapp_core::models::ModelKind::Semapp),
        crops: CropSampler {
            size: 16,
            per_scene: 3,
            min_mass: 0.0,
            seed: 1,
        },
        symmetries: vec![Symmetry::Identity],
        val_crops_per_scene: 2,
        target_scale: TargetScale::Max,
        stride: 8,
        ground: GroundDistanceName::Manhattan,
        dataset: String::new(),
    }
}

#[test]
fn crossval_end_to_end_and_resume() {
    let scenes = vec![
        stripes("a", 0),
        stripes("b", 3),
        stripes("c", 6),
        stripes("d", 8),
    ];
    let tmp = tempfile::tempdir().unwrap();
    let cfg = config();
    let whole = run_crossval(
        &cfg,
        &scenes,
        &tmp.path().join("whole"),
        Device::flex(),
        &Quiet,
    )
    .unwrap();
    assert_eq!(whole.per_map.len(), 3 * 5);
    assert_eq!(whole.summary.len(), 5);
    assert_eq!(whole.pairwise.len(), 10);
    // The class prior is exact here (stripes have uniform densities): KL ~ 0.
    let cp = whole
        .summary
        .iter()
        .find(|s| s.method == "class-prior")
        .unwrap();
    assert!(cp.kl.mean.abs() < 1e-6, "{:?}", cp.kl);
    let md = std::fs::read_to_string(tmp.path().join("whole/report.md")).unwrap();
    assert!(md.contains("| class-prior | 3 |"), "{md}");
    assert!(tmp
        .path()
        .join("whole/figures/a_semapp2-tiny_vs_truth.png")
        .is_file());

    // Kill after fold "a" (simulated by deleting later results), then resume.
    let part = tmp.path().join("part");
    run_crossval(&cfg, &scenes, &part, Device::flex(), &Quiet).unwrap();
    for t in ["b", "c"] {
        std::fs::remove_dir_all(part.join("folds").join(t)).unwrap();
    }
    let resumed = run_crossval(&cfg, &scenes, &part, Device::flex(), &Quiet).unwrap();
    for (a, b) in whole.per_map.iter().zip(&resumed.per_map) {
        assert_eq!((&a.test, &a.method), (&b.test, &b.method));
        assert!(
            (a.metrics.kl - b.metrics.kl).abs() <= 1e-5 * a.metrics.kl.abs().max(1e-3),
            "{a:?} vs {b:?}"
        );
    }
    // More folds (or methods) may be added to a finished run; only the new
    // pairs are computed.
    let mut more = cfg.clone();
    more.folds.push("d".into());
    let extended = run_crossval(&more, &scenes, &part, Device::flex(), &Quiet).unwrap();
    assert_eq!(extended.per_map.len(), 4 * 5);
    assert_eq!(extended.per_map[..15], resumed.per_map[..]);
    // Another configuration in the same directory is refused.
    let mut other = cfg.clone();
    other.seed = 4;
    assert!(run_crossval(&other, &scenes, &part, Device::flex(), &Quiet).is_err());
}
