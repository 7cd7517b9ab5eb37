//! Where the time of a semapp2-tiny forward goes: times each tensor op of
//! the model at its real shapes (batch 32, 65 tokens, width 192, 3 heads;
//! decoder 128 wide, 4 heads) on flex, forward only (plain device) and
//! forward + backward (autodiff device). `bench/pytorch/profile_ops.py`
//! times the same ops in PyTorch.
//!
//! `cargo run --release -p semapp-bench --bin profile_ops -- [--threads 2] [--runs 15] [--only TEXT]`
//! (`--only`: the ops whose name contains TEXT)
//!
//! Prints JSON lines `{op, count, fwd_ms, fwd_bwd_ms}`: `count` is how often
//! the op runs in one forward, the times are per call (median).

use std::sync::OnceLock;
use std::time::Instant;

use burn::prelude::*;
use burn::tensor::activation::{gelu, sigmoid};
use burn::tensor::module::{attention, conv2d, layer_norm, linear};
use burn::tensor::ops::{AttentionModuleOptions, ConvOptions};
use burn::tensor::Distribution;
use serde_json::json;

const B: usize = 32;
const N: usize = 65;

/// `--only`: time just the ops whose name contains this.
static ONLY: OnceLock<String> = OnceLock::new();

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// Median ms per call of `f` (which must read its result back).
fn time(runs: usize, mut f: impl FnMut()) -> f64 {
    f();
    f();
    median(
        (0..runs)
            .map(|_| {
                let t = Instant::now();
                f();
                t.elapsed().as_secs_f64() * 1e3
            })
            .collect(),
    )
}

fn rand<const D: usize>(shape: [usize; D], device: &Device) -> Tensor<D> {
    Tensor::random(shape, Distribution::Normal(0.0, 1.0), device)
}

/// Times `op` forward on plain flex and forward + backward on flex + autodiff.
fn bench<const D: usize, const E: usize>(
    name: &str,
    count: usize,
    runs: usize,
    inputs: &[[usize; D]],
    op: impl Fn(&[Tensor<D>]) -> Tensor<E>,
) {
    if ONLY.get().is_some_and(|only| !name.contains(only.as_str())) {
        return;
    }
    let plain = Device::flex();
    let ad = Device::flex().autodiff();
    let xs: Vec<Tensor<D>> = inputs.iter().map(|&s| rand(s, &plain)).collect();
    let fwd = time(runs, || {
        let _ = op(&xs).into_data();
    });
    let xa: Vec<Tensor<D>> = inputs
        .iter()
        .map(|&s| rand(s, &ad).require_grad())
        .collect();
    let fwd_bwd = time(runs, || {
        let y = op(&xa);
        let g = y.sum().backward();
        for x in &xa {
            let _ = x.grad(&g).map(|t| t.into_data());
        }
    });
    println!(
        "{}",
        json!({ "op": name, "count": count, "fwd_ms": fwd, "fwd_bwd_ms": fwd_bwd })
    );
}

fn main() {
    let mut threads = 2;
    let mut runs = 15;
    let mut it = std::env::args().skip(1);
    while let Some(a) = it.next() {
        match a.as_str() {
            "--threads" => threads = it.next().and_then(|s| s.parse().ok()).expect("N"),
            "--runs" => runs = it.next().and_then(|s| s.parse().ok()).expect("N"),
            "--only" => {
                let _ = ONLY.set(it.next().expect("--only TEXT"));
            }
            other => panic!("unknown argument {other}"),
        }
    }
    // As the CLI does: this thread is one of the pool's.
    assert!(
        semapp_core::runtime::join_thread_pool(Some(threads)),
        "thread pool"
    );
    let dev = Device::flex();
    // Weights are created once per op on the device of the input (plain);
    // for the autodiff timing they are constants (only input gradients).
    for &(name, count, d_in, d_out) in &[
        ("linear 192->576 (qkv)", 6, 192, 576),
        ("linear 192->192 (proj)", 6, 192, 192),
        ("linear 192->768 (fc1)", 6, 192, 768),
        ("linear 768->192 (fc2)", 6, 768, 192),
        ("linear 128->384 (dec qkv)", 2, 128, 384),
        ("linear 128->512 (dec fc1)", 2, 128, 512),
        ("linear 512->128 (dec fc2)", 2, 512, 128),
    ] {
        let w = rand([d_in, d_out], &dev).into_data();
        let b = rand([d_out], &dev).into_data();
        bench(name, count, runs, &[[B, N, d_in]], move |x| {
            let device = x[0].device();
            let w = Tensor::<2>::from_data(w.clone(), &device);
            let b = Tensor::<1>::from_data(b.clone(), &device);
            linear(x[0].clone(), w, Some(b))
        });
    }
    for &(name, count, h, hd) in &[
        ("attention 3 heads x 64", 6, 3, 64),
        ("attention 4 heads x 32 (dec)", 2, 4, 32),
    ] {
        let s = [B, h, N, hd];
        bench(name, count, runs, &[s, s, s], |x| {
            attention(
                x[0].clone(),
                x[1].clone(),
                x[2].clone(),
                None,
                None,
                AttentionModuleOptions::default(),
            )
        });
    }
    // semapp's fused kernel reads q, k and v from the packed projection.
    for &(name, count, h, hd) in &[
        ("attention 3 heads x 64, semapp's flex kernel", 6, 3, 64),
        (
            "attention 4 heads x 32 (dec), semapp's flex kernel",
            2,
            4,
            32,
        ),
    ] {
        bench(name, count, runs, &[[B, N, 3, h, hd]], |x| {
            semapp_core::kernels::attention::attention(x[0].clone())
        });
    }
    let g = rand([192], &dev).into_data();
    bench("layer_norm 192", 13, runs, &[[B, N, 192]], move |x| {
        let device = x[0].device();
        let gamma = Tensor::<1>::from_data(g.clone(), &device);
        let beta = Tensor::<1>::zeros([192], &device);
        layer_norm(x[0].clone(), gamma, Some(beta), 1e-6)
    });
    bench("gelu [32,65,768]", 6, runs, &[[B, N, 768]], |x| {
        gelu(x[0].clone())
    });
    bench("gelu, semapp's flex kernel", 6, runs, &[[B, N, 768]], |x| {
        semapp_core::kernels::gelu::gelu(x[0].clone(), None)
    });
    bench(
        "add [32,65,192]",
        12,
        runs,
        &[[B, N, 192], [B, N, 192]],
        |x| x[0].clone() + x[1].clone(),
    );
    bench(
        "qkv split: reshape+permute+narrow x3",
        6,
        runs,
        &[[B, N, 576]],
        |x| {
            let qkv = x[0]
                .clone()
                .reshape([B, N, 3, 3, 64])
                .permute([2, 0, 3, 1, 4]);
            let q = qkv.clone().narrow(0, 0, 1).reshape([B, 3, N, 64]);
            let k = qkv.clone().narrow(0, 1, 1).reshape([B, 3, N, 64]);
            let v = qkv.narrow(0, 2, 1).reshape([B, 3, N, 64]);
            Tensor::cat(vec![q, k, v], 0)
        },
    );
    bench(
        "heads merge: swap_dims+reshape",
        6,
        runs,
        &[[B, 3, N, 64]],
        |x| x[0].clone().swap_dims(1, 2).reshape([B, N, 192]),
    );
    let wconv = rand([192, 13, 8, 8], &dev).into_data();
    bench(
        "patch_embed conv 13->192 k8 s8",
        1,
        runs,
        &[[B, 13, 64, 64]],
        move |x| {
            let device = x[0].device();
            let w = Tensor::<4>::from_data(wconv.clone(), &device);
            conv2d(
                x[0].clone(),
                w,
                None,
                ConvOptions::new([8, 8], [0, 0], [1, 1], 1),
            )
        },
    );
    bench("unpatchify + sigmoid", 1, runs, &[[B, 64, 64]], |x| {
        sigmoid(
            x[0].clone()
                .reshape([B, 8, 8, 8, 8, 1])
                .permute([0, 5, 1, 3, 2, 4])
                .reshape([B, 1, 64, 64]),
        )
    });
}
