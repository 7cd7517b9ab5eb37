//! flex's 3x3 convolutions on CNN-31's dense-layer shapes (batch 32, 12
//! output channels, input channels and sizes of its blocks): the forward,
//! the input gradient both ways (burn's transposed convolution and the
//! flipped-kernel convolution that vendor/burn-flex uses from 8 input
//! channels) and the weight gradient, each with its GFLOP/s.
//!
//! `RAYON_NUM_THREADS=2 cargo run --release -p semapp-bench --bin conv_shapes`
//!
//! Median of 7 timed runs after one warm-up; runs vary with the machine's
//! load, so compare rows of one run.

use burn::prelude::*;
use burn::tensor::module::{conv2d, conv2d_weight_backward, conv_transpose2d};
use burn::tensor::ops::{ConvOptions, ConvTransposeOptions};
use burn::tensor::Distribution;
use std::time::Instant;

/// Median milliseconds of `runs` calls of `f` after one untimed call.
fn median_ms(runs: usize, mut f: impl FnMut()) -> f64 {
    f();
    let mut v: Vec<f64> = (0..runs)
        .map(|_| {
            let s = Instant::now();
            f();
            s.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    v.sort_by(f64::total_cmp);
    v[runs / 2]
}

fn main() {
    let dev = Device::flex();
    let (batch, c_out) = (32, 12);
    println!("c_in  size   forward   dx transposed  dx flipped   dw   (ms; GFLOP/s)");
    for (c_in, hw) in [
        (8usize, 64usize),
        (16, 64),
        (32, 64),
        (44, 64),
        (68, 32),
        (116, 32),
        (128, 16),
        (248, 32),
    ] {
        let x = Tensor::<4>::random([batch, c_in, hw, hw], Distribution::Normal(0.0, 1.0), &dev);
        let w = Tensor::<4>::random([c_out, c_in, 3, 3], Distribution::Normal(0.0, 1.0), &dev);
        let dy = Tensor::<4>::random([batch, c_out, hw, hw], Distribution::Normal(0.0, 1.0), &dev);
        let opt = ConvOptions::new([1, 1], [1, 1], [1, 1], 1);
        let transposed = ConvTransposeOptions::new([1, 1], [1, 1], [0, 0], [1, 1], 1);
        let fwd = median_ms(7, || {
            let _ = conv2d(x.clone(), w.clone(), None, opt.clone()).into_data();
        });
        let dx_transposed = median_ms(7, || {
            let _ = conv_transpose2d(dy.clone(), w.clone(), None, transposed.clone()).into_data();
        });
        let dx_flipped = median_ms(7, || {
            let flipped = w.clone().swap_dims(0, 1).flip([2, 3]);
            let _ = conv2d(dy.clone(), flipped, None, opt.clone()).into_data();
        });
        let dw = median_ms(7, || {
            let _ =
                conv2d_weight_backward(x.clone(), w.clone(), dy.clone(), opt.clone()).into_data();
        });
        let mflop = (batch * c_out * c_in * 9 * hw * hw * 2) as f64 / 1e6;
        let rate = |ms: f64| mflop / ms;
        println!(
            "{c_in:4} {hw:3}x{hw:<3} {fwd:6.1} ({:3.0})  {dx_transposed:6.1} ({:3.0})  {dx_flipped:6.1} ({:3.0})  {dw:6.1} ({:3.0})",
            rate(fwd),
            rate(dx_transposed),
            rate(dx_flipped),
            rate(dw)
        );
    }
}
