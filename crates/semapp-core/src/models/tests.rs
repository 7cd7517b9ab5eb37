use burn::prelude::*;
use burn::tensor::Distribution;

use super::vit::{mask_rng, patchify, sincos_2d, unpatchify};
use super::*;
use crate::objective::loss;
use crate::train::{learning_rate, Recipe};

fn device() -> Device {
    Device::flex()
}

/// burn's random generator is per process: tests that draw from it hold
/// this lock so that a seeded test sees the same numbers in every run.
static RNG_LOCK: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn lock() -> std::sync::MutexGuard<'static, ()> {
    RNG_LOCK.lock().unwrap_or_else(|e| e.into_inner())
}

fn to_vec(t: Tensor<4>) -> Vec<f32> {
    t.into_data().convert::<f32>().try_into_vec().unwrap()
}

#[test]
fn patchify_round_trip_and_layout() {
    let _g = lock();
    let d = device();
    let x = Tensor::<4>::random([2, 3, 8, 8], Distribution::Uniform(0.0, 1.0), &d);
    let p = patchify(x.clone(), 4);
    assert_eq!(p.dims(), [2, 4, 48]);
    let back = unpatchify(p.clone(), 4, 2, 3);
    assert_eq!(to_vec(back), to_vec(x.clone()));
    // Patch 1 (top-right), element (row 0, col 0, channel c) is x[:, c, 0, 4].
    let pv: Vec<f32> = p.into_data().convert::<f32>().try_into_vec().unwrap();
    let xv = to_vec(x);
    for c in 0..3 {
        assert_eq!(pv[48 + c], xv[c * 64 + 4]);
    }
}

#[test]
fn sincos_matches_the_mae_formula() {
    // dim 8, grid 2: per axis a 4-wide 1-D embedding with omega = [1, 1/100].
    let e = sincos_2d(8, 2, true);
    assert_eq!(e.len(), 5 * 8);
    assert!(e[..8].iter().all(|&v| v == 0.0)); // class token
                                               // Patch (row 0, col 1): column part sin(1), sin(0.01), cos(1), cos(0.01); row part 0,0,1,1.
    let p = &e[2 * 8..3 * 8];
    let expect = [
        1f64.sin(),
        0.01f64.sin(),
        1f64.cos(),
        0.01f64.cos(),
        0.0,
        0.0,
        1.0,
        1.0,
    ];
    for (a, b) in p.iter().zip(expect) {
        assert!((*a as f64 - b).abs() < 1e-6, "{p:?}");
    }
    // Patch (row 1, col 0): the halves swap roles.
    let q = &e[3 * 8..4 * 8];
    assert!((q[4] as f64 - 1f64.sin()).abs() < 1e-6 && q[0] == 0.0);
}

#[test]
fn masking_keeps_round_l_times_one_minus_r_and_restores_order() {
    let mut rng = mask_rng(3);
    for (l, r) in [(64, 0.75), (64, 0.5), (16, 0.3), (10, 0.25)] {
        let m = PatchMask::random(3, l, r, &mut rng);
        let keep = ((l as f64) * (1.0 - r)).round() as usize;
        assert_eq!(m.keep_len(), keep);
        for (k, rs) in m.keep.iter().zip(&m.restore) {
            // Every kept patch is distinct, and restore inverts the shuffle.
            let mut sorted = k.clone();
            sorted.sort();
            sorted.dedup();
            assert_eq!(sorted.len(), keep);
            for (pos, &p) in k.iter().enumerate() {
                assert_eq!(rs[p], pos);
            }
        }
    }
}

#[test]
fn every_preset_builds_and_runs_forward() {
    let _g = lock();
    let d = device();
    let x = Tensor::<4>::random([1, 5, 32, 32], Distribution::Uniform(0.0, 1.0), &d);
    for p in VitPreset::ALL {
        let spec = ModelSpec::new(
            ModelKind::Semapp2,
            p.name(),
            5,
            vec![crate::dataset::Target::Occupancy],
            32,
            16,
            0.0,
        )
        .unwrap();
        let net = spec.init(&d).unwrap();
        let y = net.forward(x.clone(), None);
        assert_eq!(y.dims(), [1, 1, 32, 32], "{}", p.name());
        let v = to_vec(y);
        assert!(v.iter().all(|v| (0.0..=1.0).contains(v)), "{}", p.name());
    }
    for p in DenseNetPreset::ALL {
        let spec = ModelSpec::new(
            ModelKind::Semapp,
            p.name(),
            5,
            vec![
                crate::dataset::Target::Occupancy,
                crate::dataset::Target::Speed,
            ],
            32,
            8,
            0.0,
        )
        .unwrap();
        let net = spec.init(&d).unwrap().valid();
        let y = net.forward(x.clone(), None);
        assert_eq!(y.dims(), [1, 2, 32, 32], "{}", p.name());
    }
    // Patch sizes 4, 8, 16, 32 on a 32-cell crop, and a masked forward.
    for patch in [4, 8, 16, 32] {
        let spec = ModelSpec::new(
            ModelKind::MaeSemapp2,
            "tiny",
            5,
            vec![crate::dataset::Target::Occupancy],
            32,
            patch,
            0.5,
        )
        .unwrap();
        let net = spec.init(&d).unwrap();
        let l = (32 / patch) * (32 / patch);
        let mask = PatchMask::random(1, l, 0.5, &mut mask_rng(1));
        assert_eq!(net.forward(x.clone(), Some(&mask)).dims(), [1, 1, 32, 32]);
    }
    assert!(ModelSpec::new(
        ModelKind::Semapp2,
        "tiny",
        5,
        vec![crate::dataset::Target::Occupancy],
        30,
        8,
        0.0
    )
    .is_err());
    assert!(ModelSpec::new(
        ModelKind::Semapp,
        "cnn31",
        5,
        vec![crate::dataset::Target::Occupancy],
        30,
        8,
        0.0
    )
    .is_err());
}

#[test]
fn zero_mask_ratio_is_plain_semapp2() {
    let _g = lock();
    let d = device();
    let spec = ModelSpec::new(
        ModelKind::MaeSemapp2,
        "tiny",
        3,
        vec![crate::dataset::Target::Occupancy],
        16,
        4,
        0.0,
    );
    // Mask ratio 0 is rejected for nothing: it simply means no masking at all.
    let spec = spec.unwrap();
    assert_eq!(spec.mask_ratio, 0.0);
    let net = spec.init(&d).unwrap();
    let x = Tensor::<4>::random([2, 3, 16, 16], Distribution::Uniform(0.0, 1.0), &d);
    let a = to_vec(net.forward(x.clone(), None));
    let all = PatchMask {
        keep: vec![(0..16).collect(); 2],
        restore: vec![(0..16).collect(); 2],
    };
    let b = to_vec(net.forward(x, Some(&all)));
    for (u, v) in a.iter().zip(&b) {
        assert!((u - v).abs() < 1e-5);
    }
}

fn overfit(kind: ModelKind, preset: &str, steps: usize) -> (f64, f64) {
    use burn::optim::{AdamWConfig, GradientsParams};
    let _g = lock();
    let d = device().autodiff();
    d.seed(1);
    let spec = ModelSpec::new(
        kind,
        preset,
        3,
        vec![crate::dataset::Target::Occupancy],
        16,
        4,
        0.0,
    )
    .unwrap();
    let mut net = spec.init(&d).unwrap();
    let x = Tensor::<4>::random([4, 3, 16, 16], Distribution::Uniform(0.0, 1.0), &d);
    // A target that depends on the input: channel 0 smoothed-ish, in [0, 1].
    let y = (x.clone().narrow(1, 0, 1) * 0.8 + 0.1).detach();
    let mut optim = AdamWConfig::new().init();
    let mut first = 0.0;
    let mut last = 0.0;
    for i in 0..steps {
        let l = loss(kind, net.forward(x.clone(), None), y.clone());
        let v = l.clone().into_scalar::<f32>() as f64;
        if i == 0 {
            first = v;
        }
        last = v;
        let g = GradientsParams::from_grads(l.backward(), &net);
        net = optim.step(5e-4, net, g);
    }
    (first, last)
}

#[test]
fn tiny_vit_overfits_one_batch() {
    let (first, last) = overfit(ModelKind::Semapp2, "tiny", 150);
    assert!(last * 10.0 <= first, "loss {first} -> {last}");
}

#[test]
fn checkpoint_round_trip_gives_identical_predictions() {
    let _g = lock();
    let d = device();
    let dir = tempfile::tempdir().unwrap();
    for (kind, preset) in [(ModelKind::Semapp2, "tiny"), (ModelKind::Semapp, "cnn31")] {
        let spec = ModelSpec::new(
            kind,
            preset,
            3,
            vec![crate::dataset::Target::Occupancy],
            16,
            4,
            0.0,
        )
        .unwrap();
        let net = spec.init(&d).unwrap().valid();
        let path = dir.path().join(format!("{preset}.bpk"));
        net.save(&path).unwrap();
        let back = Network::load(&spec, &path, &d).unwrap().valid();
        let x = Tensor::<4>::random([2, 3, 16, 16], Distribution::Uniform(0.0, 1.0), &d);
        assert_eq!(
            to_vec(net.forward(x.clone(), None)),
            to_vec(back.forward(x, None))
        );
    }
}

#[test]
fn warmup_then_cosine() {
    let r = Recipe {
        epochs: 10,
        warmup_epochs: 2.0,
        batch_size: 256,
        base_lr: 1e-3,
        min_lr: 1e-5,
        ..Recipe::paper_vit()
    };
    let lr = |t| learning_rate(&r, ModelKind::Semapp2, t, 0);
    assert_eq!(lr(0.0), 0.0);
    assert!((lr(1.0) - 5e-4).abs() < 1e-12);
    assert!((lr(2.0) - 1e-3).abs() < 1e-12);
    assert!((lr(6.0) - (1e-5 + (1e-3 - 1e-5) * 0.5)).abs() < 1e-12);
    assert!((lr(10.0) - 1e-5).abs() < 1e-12);
    let c = Recipe::paper_cnn();
    assert!(
        (learning_rate(&c, ModelKind::Semapp, 0.0, 25) - 1.51e-4 * 0.9985f64.powi(2)).abs() < 1e-15
    );
}

/// A network of `kind` for 3-channel 16-cell crops, patch 4, occupancy only.
fn small_spec(kind: ModelKind, preset: &str) -> ModelSpec {
    ModelSpec::new(
        kind,
        preset,
        3,
        vec![crate::dataset::Target::Occupancy],
        16,
        4,
        0.0,
    )
    .unwrap()
}

#[test]
fn cnn_dropout_is_set_and_checked() {
    let _g = lock();
    let cnn = small_spec(ModelKind::Semapp, "cnn31");
    let Arch::DenseNet(c) = &cnn.arch else {
        panic!("cnn31 is a DenseNet")
    };
    assert_eq!(c.dropout, 0.349);
    assert!(cnn.clone().with_dropout(1.0).is_err());
    assert!(cnn.clone().with_dropout(-0.1).is_err());
    // Training-mode forwards draw dropout masks: two differ with dropout,
    // and are the same computation without it.
    let d = device().autodiff();
    d.seed(3);
    let x = Tensor::<4>::random([2, 3, 16, 16], Distribution::Uniform(0.0, 1.0), &d);
    for (p, same) in [(0.5, false), (0.0, true)] {
        let s = cnn.clone().with_dropout(p).unwrap();
        let Arch::DenseNet(c) = &s.arch else {
            panic!("still a DenseNet")
        };
        assert_eq!(c.dropout, p);
        let net = s.init(&d).unwrap();
        let a = to_vec(net.forward(x.clone(), None));
        let b = to_vec(net.forward(x.clone(), None));
        let max_diff = a
            .iter()
            .zip(&b)
            .map(|(u, v)| (u - v).abs())
            .fold(0.0, f32::max);
        assert_eq!(
            max_diff == 0.0,
            same,
            "dropout {p}: max difference {max_diff}"
        );
    }
}

/// A ViT's dropout draws masks while training only: two training-mode
/// forwards differ, the same network predicting (`valid()`, no autodiff)
/// gives the output of the network without dropout, and a checkpoint of one
/// loads into the other (the dropout holds no tensor).
#[test]
fn vit_dropout_is_training_only() {
    let _g = lock();
    let base = small_spec(ModelKind::Semapp2, "tiny");
    assert!(base.clone().with_dropout(1.0).is_err());
    let with = base.clone().with_dropout(0.3).unwrap();
    let Arch::Vit(c) = &with.arch else {
        panic!("semapp2 is a ViT")
    };
    assert_eq!(c.dropout, 0.3);
    let d = device().autodiff();
    d.seed(5);
    let x = Tensor::<4>::random([2, 3, 16, 16], Distribution::Uniform(0.0, 1.0), &d);
    let net = with.init(&d).unwrap();
    let max_diff = |a: &[f32], b: &[f32]| {
        a.iter()
            .zip(b)
            .map(|(u, v)| (u - v).abs())
            .fold(0.0, f32::max)
    };
    let a = to_vec(net.forward(x.clone(), None));
    let b = to_vec(net.forward(x.clone(), None));
    assert!(
        max_diff(&a, &b) > 0.0,
        "training forwards drew the same masks"
    );

    let tmp = tempfile::tempdir().unwrap();
    let path = tmp.path().join("vit.bpk");
    net.save(&path).unwrap();
    let plain = Network::load(&base, &path, &device()).unwrap();
    let again = Network::load(&with, &path, &device()).unwrap();
    let xv = Tensor::<4>::from_data(x.to_data(), &device());
    let p = to_vec(plain.forward(xv.clone(), None));
    let q = to_vec(again.forward(xv.clone(), None));
    assert_eq!(p, q, "predicting, dropout must be off");
    let r = to_vec(net.valid().forward(xv, None));
    assert_eq!(p, r, "the trained network predicts as its checkpoint");
}

#[test]
fn recalibrated_batch_norms_predict_as_training_without_dropout() {
    let _g = lock();
    let plain = device();
    let d = plain.clone().autodiff();
    d.seed(5);
    let spec = ModelSpec::new(
        ModelKind::Semapp,
        "cnn31",
        3,
        vec![crate::dataset::Target::Occupancy],
        16,
        4,
        0.0,
    )
    .unwrap();
    let x0 = Tensor::<4>::random([4, 3, 16, 16], Distribution::Uniform(0.0, 1.0), &plain);
    let x = Tensor::<4>::from_data(x0.to_data(), &d);
    let net = spec.init(&d).unwrap();
    let Network::DenseNet(dn) = &net else {
        panic!("cnn31 is a DenseNet")
    };
    // What training computes from x without dropout: x's batch statistics.
    let as_trained = to_vec(dn.clone().map_norms(0.0, 0.1).log_intensity(x.clone()));
    let gap = |v: &[f32]| {
        v.iter()
            .zip(&as_trained)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0f32, f32::max)
    };
    // Fresh running statistics (mean 0, variance 1) are not those of x.
    let before = to_vec(net.valid().log_intensity(x0.clone(), None));
    assert!(gap(&before) > 1e-2, "{}", gap(&before));
    // Recalibrated on x, predicting x is that computation.
    let recal = net.recalibrate_batch_norms(std::slice::from_ref(&x));
    let after = to_vec(recal.valid().log_intensity(x0, None));
    assert!(gap(&after) < 1e-3, "{}", gap(&after));
    // Dropout is back: training still drops out.
    let a = to_vec(recal.forward(x.clone(), None));
    let b = to_vec(recal.forward(x, None));
    assert!(a.iter().zip(&b).any(|(u, v)| u != v));
}
