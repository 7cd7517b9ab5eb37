//! Times one training step (forward, backward, optimiser) of a model at
//! batch 32 of 13x64x64 crops on the flex CPU backend:
//! `cargo run --release -p semapp-bench --bin train_step -- [semapp2|semapp] [preset]`.

use std::time::Instant;

use burn::optim::{AdamWConfig, GradientsParams};
use burn::prelude::*;
use burn::tensor::Distribution;
use semapp_core::dataset::Target;
use semapp_core::models::{ModelKind, ModelSpec};
use semapp_core::objective::loss;

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let kind = ModelKind::parse(args.get(1).map_or("semapp2", String::as_str)).expect("model");
    let preset = args
        .get(2)
        .cloned()
        .unwrap_or_else(|| kind.default_preset().into());
    // As the CLI does; `SEMAPP_MALLOC=default` measures without it.
    eprintln!(
        "keep_freed_memory: {}",
        semapp_core::runtime::keep_freed_memory()
    );
    // As the CLI does: this thread is one of the pool's.
    semapp_core::runtime::join_thread_pool(None);
    let device = Device::flex().autodiff();
    let spec =
        ModelSpec::new(kind, &preset, 13, vec![Target::Occupancy], 64, 8, 0.0).expect("spec");
    let mut net = spec.init(&device).expect("init");
    let mut optim = AdamWConfig::new().init();
    let x = Tensor::<4>::random([32, 13, 64, 64], Distribution::Uniform(0.0, 1.0), &device);
    let y = Tensor::<4>::random([32, 1, 64, 64], Distribution::Uniform(0.0, 1.0), &device);
    let mut times = Vec::new();
    for i in 0..4 {
        let t = Instant::now();
        let pred = net.forward(x.clone(), None);
        let t_fwd = t.elapsed();
        let l = loss(kind, pred, y.clone());
        let grads = GradientsParams::from_grads(l.backward(), &net);
        let t_bwd = t.elapsed();
        net = optim.step(1e-4, net, grads);
        let total = t.elapsed();
        println!(
            "step {i}: forward {:.3} s, +backward {:.3} s, total {:.3} s",
            t_fwd.as_secs_f64(),
            t_bwd.as_secs_f64(),
            total.as_secs_f64()
        );
        if i > 0 {
            times.push(total.as_secs_f64());
        }
    }
    times.sort_by(f64::total_cmp);
    println!(
        "{kind} {preset}: median step {:.3} s",
        times[times.len() / 2]
    );
}
