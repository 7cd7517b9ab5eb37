//! semapp's side of the PyTorch comparison (`bench/run.sh` runs both sides).
//!
//! ```sh
//! cargo run --release -p semapp-bench --bin bench_semapp -- --work DIR --prepare
//! cargo run --release -p semapp-bench --bin bench_semapp -- --work DIR [--rows a,b] [--quick]
//! ```
//!
//! `--prepare` writes the shared inputs into `DIR`: a generated ~4 MB SDD
//! annotations file, a 13 x 100 x 200 semantic map, the EMD grid pair
//! (ground-truth occupancy of the annotations, semapp2-tiny prediction of
//! the map), and for `bench/pytorch/parity.py` a seeded semapp2-tiny and
//! CNN-31 (every tensor under its burn path, an input batch and the output
//! in validation mode) as `.npy` files under `DIR/parity/<model>/`.
//! `bench/pytorch/bench_torch.py` then times the very same problems.
//!
//! Without `--prepare` it prints one JSON object with the median (after a
//! warm-up) of each row: training steps (forward, loss, backward,
//! optimiser as in `train`) of semapp2 tiny and small and CNN-31 at batch 32
//! of 13 x 64 x 64 on flex + autodiff; inference of a batch of 32 on plain
//! flex (no autodiff); whole-map `predict_map` of the 100 x 200 map with
//! semapp2 tiny; the exact Manhattan spatial EMD of the grid pair; the
//! ground truth (parse + `build_priors`) of the annotations file. The ViT
//! rows also carry `gflop`, their products' floating-point operations
//! (`vit_gflop`), from which `bench/report.py` gives both sides' rates.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use burn::module::Module;
use burn::optim::GradientsParams;
use burn::prelude::*;
use burn::store::ModuleSnapshot;
use burn::tensor::Distribution;
use semapp_core::crops::sliding_windows;
use semapp_core::dataset::{read_npy, write_npy, Target};
use semapp_core::grid::{Grid, Layers};
use semapp_core::metrics::{spatial_emd, GroundDistance};
use semapp_core::models::{Arch, ModelKind, ModelSpec, Network};
use semapp_core::objective::loss;
use semapp_core::predict::Predictor;
use semapp_core::priors::{build_priors, GridSpec, PriorOptions};
use semapp_core::tracks::{read_sdd_annotations, SddOptions};
use semapp_core::train::{optimizer, Recipe};
use serde_json::{json, Value};

const BATCH: usize = 32;
const CHANNELS: usize = 13;
const CROP: usize = 64;
const PATCH: usize = 8;
const MAP_W: usize = 200;
const MAP_H: usize = 100;
const CELL_M: f64 = 0.4;
const METRES_PER_PIXEL: f64 = 0.04;
const ANNOTATION_BYTES: usize = 4 << 20;

struct Args {
    work: PathBuf,
    rows: Option<Vec<String>>,
    quick: bool,
    prepare: bool,
    threads: usize,
}

/// Every row, in the order they run.
const ROW_IDS: [&str; 9] = [
    "train_semapp2_tiny",
    "train_semapp2_small",
    "train_semapp_cnn31",
    "infer_semapp2_tiny",
    "infer_semapp2_small",
    "infer_semapp_cnn31",
    "ground_truth",
    "predict_map_semapp2_tiny",
    "spatial_emd",
];

fn usage() -> String {
    format!(
        "usage: bench_semapp [--work DIR] [--prepare] [--rows ID,ID...] [--quick] [--threads N]

  --work DIR      inputs written by --prepare, read by the rows (default: $TMPDIR/semapp-bench)
  --prepare       write the shared inputs and parity exports into DIR, then stop
  --rows IDS      only these rows (default: all): {}
  --quick         1 warm-up and 2 timed runs per row
  --threads N     threads, N >= 1 (default 2)",
        ROW_IDS.join(", ")
    )
}

/// The arguments, or the usage on stderr and exit status 2 (0 for `--help`).
fn parse_args() -> Args {
    let mut a = Args {
        work: std::env::temp_dir().join("semapp-bench"),
        rows: None,
        quick: false,
        prepare: false,
        threads: 2,
    };
    let fail = |why: String| -> ! {
        eprintln!("bench_semapp: {why}\n{}", usage());
        std::process::exit(2)
    };
    let mut it = std::env::args().skip(1);
    while let Some(arg) = it.next() {
        let mut value = || {
            it.next()
                .unwrap_or_else(|| fail(format!("{arg} needs a value")))
        };
        match arg.as_str() {
            "--work" => a.work = value().into(),
            "--rows" => a.rows = Some(value().split(',').map(str::to_owned).collect()),
            "--quick" => a.quick = true,
            "--prepare" => a.prepare = true,
            "--threads" => {
                let v = value();
                a.threads = v.parse().ok().filter(|&n| n > 0).unwrap_or_else(|| {
                    fail(format!("--threads needs a positive integer, got {v:?}"))
                })
            }
            "-h" | "--help" => {
                println!("{}", usage());
                std::process::exit(0)
            }
            other => fail(format!("unknown argument {other:?}")),
        }
    }
    for id in a.rows.iter().flatten() {
        if !ROW_IDS.contains(&id.as_str()) {
            fail(format!("unknown row {id:?} (rows: {})", ROW_IDS.join(", ")));
        }
    }
    a
}

/// Median of `runs` timed calls after `warmup` untimed ones, and all times.
fn time_runs(warmup: usize, runs: usize, mut f: impl FnMut()) -> (f64, Vec<f64>) {
    for _ in 0..warmup {
        f();
    }
    let mut times: Vec<f64> = (0..runs)
        .map(|_| {
            let t = Instant::now();
            f();
            t.elapsed().as_secs_f64()
        })
        .collect();
    let all = times.clone();
    times.sort_by(f64::total_cmp);
    (times[times.len() / 2], all)
}

fn row(id: &str, unit: &str, median: f64, runs: Vec<f64>, extra: Value) -> Value {
    let mut v = json!({ "id": id, "unit": unit, "median": median, "runs": runs });
    if let (Value::Object(m), Value::Object(e)) = (&mut v, extra) {
        m.extend(e);
    }
    v
}

fn spec(kind: ModelKind, preset: &str) -> ModelSpec {
    ModelSpec::new(
        kind,
        preset,
        CHANNELS,
        vec![Target::Occupancy],
        CROP,
        PATCH,
        0.0,
    )
    .expect("spec")
}

/// GFLOP (2 per multiply-add) of semapp2's matrix products and attention
/// products for `crops` crops, to read a row's time as a rate: the patch
/// embedding, each block's qkv, projection and MLP products and its
/// `Q K^T` and `P V` over all heads, the decoder's embedding and
/// prediction head (elementwise work, a few percent, is left out). A
/// training step counts each product three times (forward, input gradient,
/// weight gradient) except the patch embedding's input gradient, which the
/// input does not need. `None` for the CNN.
fn vit_gflop(spec: &ModelSpec, crops: usize, training: bool) -> Option<f64> {
    let Arch::Vit(cfg) = &spec.arch else {
        return None;
    };
    let (np, p) = (cfg.num_patches(), cfg.patch);
    let tokens = np + 1;
    let rows = (crops * tokens) as f64;
    let block = |d: usize, depth: usize| {
        let hidden = (d as f64 * cfg.mlp_ratio).round();
        let d = d as f64;
        let products = 2.0 * rows * (d * 3.0 * d + d * d + 2.0 * d * hidden);
        let attention = 4.0 * (crops * tokens * tokens) as f64 * d;
        depth as f64 * (products + attention)
    };
    let patch_embed = 2.0 * (crops * np * cfg.in_channels * p * p * cfg.embed_dim) as f64;
    let forward = patch_embed
        + block(cfg.embed_dim, cfg.depth)
        + 2.0 * rows * (cfg.embed_dim * cfg.decoder_dim) as f64
        + block(cfg.decoder_dim, cfg.decoder_depth)
        + 2.0 * rows * (cfg.decoder_dim * p * p * cfg.out_channels) as f64;
    let total = if training {
        3.0 * forward - patch_embed
    } else {
        forward
    };
    Some(total / 1e9)
}

fn train_row(kind: ModelKind, preset: &str, warmup: usize, runs: usize) -> Value {
    let device = Device::flex().autodiff();
    device.seed(1);
    let spec = spec(kind, preset);
    let mut net = Some(spec.init(&device).expect("init"));
    let recipe = Recipe::for_kind(kind);
    let mut optim = optimizer(net.as_ref().expect("net"), &spec, &recipe);
    let x = Tensor::<4>::random(
        [BATCH, CHANNELS, CROP, CROP],
        Distribution::Uniform(0.0, 1.0),
        &device,
    );
    let y = Tensor::<4>::random(
        [BATCH, 1, CROP, CROP],
        Distribution::Uniform(0.0, 1.0),
        &device,
    );
    let (median, times) = time_runs(warmup, runs, || {
        let n = net.take().expect("net");
        let pred = n.forward(x.clone(), None);
        let l = loss(kind, pred, y.clone());
        let grads = GradientsParams::from_grads(l.backward(), &n);
        net = Some(optim.step(1e-4, n, grads));
    });
    row(
        &format!("train_{kind}_{preset}"),
        "s",
        median,
        times,
        json!({
            "params": net.expect("net").num_params(),
            "gflop": vit_gflop(&spec, BATCH, true),
        }),
    )
}

fn infer_row(kind: ModelKind, preset: &str, warmup: usize, runs: usize) -> Value {
    let device = Device::flex();
    device.seed(2);
    let spec = spec(kind, preset);
    let net = spec.init(&device).expect("init").valid();
    let x = Tensor::<4>::random(
        [BATCH, CHANNELS, CROP, CROP],
        Distribution::Uniform(0.0, 1.0),
        &device,
    );
    let (median, times) = time_runs(warmup, runs, || {
        let out = net.forward(x.clone(), None);
        // Read the result back, as a caller would.
        let _ = out.into_data();
    });
    row(
        &format!("infer_{kind}_{preset}"),
        "s",
        median,
        times,
        json!({
            "crops_per_s": BATCH as f64 / median,
            "gflop": vit_gflop(&spec, BATCH, false),
        }),
    )
}

/// A deterministic 13-class one-hot semantic map with blocks, roads and paths.
fn semantic_map() -> Layers {
    let mut data = vec![0f32; CHANNELS * MAP_W * MAP_H];
    let n = MAP_W * MAP_H;
    for r in 0..MAP_H {
        for c in 0..MAP_W {
            let class = if (r / 6) % 5 == 0 || (c / 7) % 9 == 0 {
                1 // road / footpath grid
            } else {
                (c / 17 * 7 + r / 11 * 3 + (c + r) / 23) % CHANNELS
            };
            data[class * n + r * MAP_W + c] = 1.0;
        }
    }
    Layers::from_vec(CHANNELS, MAP_W, MAP_H, data).expect("map")
}

/// xorshift64*: a tiny deterministic generator (the Python side only reads
/// the generated file, so the exact generator does not matter).
struct XorShift(u64);
impl XorShift {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_F491_4F6C_DD1D)
    }
    fn unit(&mut self) -> f64 {
        (self.next() >> 11) as f64 / (1u64 << 53) as f64
    }
}

/// An SDD `annotations.txt` of about `bytes` bytes: walkers crossing a
/// 2000 x 1000-pixel image (80 x 40 m at 0.04 m/px) at 30 fps, bouncing off
/// the edges, now and then standing still, with some lost rows and bikers.
fn write_annotations(path: &Path, bytes: usize) {
    let f = std::fs::File::create(path).expect("create annotations");
    let mut w = std::io::BufWriter::new(f);
    let mut rng = XorShift(0x9E37_79B9_7F4A_7C15);
    let (wpx, hpx) = (2000.0, 1000.0);
    let mut written = 0usize;
    let mut id = 0u64;
    while written < bytes {
        let label = if rng.unit() < 0.8 {
            "Pedestrian"
        } else {
            "Biker"
        };
        let (mut x, mut y) = (rng.unit() * wpx, rng.unit() * hpx);
        let speed = 0.8 + 0.8 * rng.unit(); // px per frame (1.0-2.0 m/s)
        let mut heading = rng.unit() * std::f64::consts::TAU;
        let start = rng.next() % 9000;
        let frames = 300 + rng.next() % 1200;
        let mut pause = 0u64;
        for f in 0..frames {
            if pause > 0 {
                pause -= 1;
            } else {
                if rng.unit() < 0.002 {
                    pause = 60 + rng.next() % 120;
                }
                heading += (rng.unit() - 0.5) * 0.1;
                x += speed * heading.cos();
                y += speed * heading.sin();
                if !(0.0..wpx).contains(&x) {
                    heading = std::f64::consts::PI - heading;
                    x = x.clamp(0.0, wpx - 1.0);
                }
                if !(0.0..hpx).contains(&y) {
                    heading = -heading;
                    y = y.clamp(0.0, hpx - 1.0);
                }
            }
            let lost = (rng.unit() < 0.03) as u8;
            let (bw, bh) = (30.0, 40.0);
            let line = format!(
                "{id} {} {} {} {} {} {lost} 0 0 \"{label}\"\n",
                (x - bw / 2.0).round() as i64,
                (y - bh / 2.0).round() as i64,
                (x + bw / 2.0).round() as i64,
                (y + bh / 2.0).round() as i64,
                start + f
            );
            written += line.len();
            w.write_all(line.as_bytes()).expect("write");
        }
        id += 1;
    }
    w.flush().expect("flush");
}

fn sdd_options() -> SddOptions {
    SddOptions::pedestrians(METRES_PER_PIXEL)
}

fn grid_spec() -> GridSpec {
    GridSpec {
        width: MAP_W,
        height: MAP_H,
        cell_m: CELL_M,
    }
}

/// Whole-map prediction with semapp2 tiny (flex, no autodiff).
fn predict_row(map: &Layers, warmup: usize, runs: usize) -> (Value, Grid) {
    let device = Device::flex();
    device.seed(3);
    let spec = spec(ModelKind::Semapp2, "tiny");
    let net = spec.init(&device).expect("init").valid();
    let windows = sliding_windows(MAP_W, MAP_H, CROP, CROP / 4).expect("windows");
    let gflop = vit_gflop(&spec, windows.len(), false);
    let predictor = Predictor::new(spec, net, CROP, device);
    let mut out = None;
    let (median, times) = time_runs(warmup, runs, || {
        let (grids, _) = predictor
            .predict_map(map, &windows, BATCH)
            .expect("predict");
        out = grids.into_iter().next();
    });
    (
        row(
            "predict_map_semapp2_tiny",
            "s",
            median,
            times,
            json!({
                "windows": windows.len(),
                "map": [MAP_H, MAP_W],
                "gflop": gflop,
            }),
        ),
        out.expect("prediction"),
    )
}

fn gt_row(annotations: &Path, warmup: usize, runs: usize) -> (Value, Grid) {
    let bytes = std::fs::metadata(annotations).map(|m| m.len()).unwrap_or(0);
    let mut occ = None;
    let mut samples = 0;
    let (median, times) = time_runs(warmup, runs, || {
        let tracks = read_sdd_annotations(annotations, &sdd_options()).expect("parse");
        samples = tracks.sample_count();
        let p = build_priors(&tracks, &grid_spec(), &PriorOptions::default());
        occ = Some(p.occupancy);
    });
    (
        row(
            "ground_truth",
            "s",
            median,
            times,
            json!({ "bytes": bytes, "samples": samples }),
        ),
        occ.expect("occupancy"),
    )
}

fn emd_row(p: &Grid, q: &Grid, warmup: usize, runs: usize) -> Value {
    let mut value = 0.0;
    let (median, times) = time_runs(warmup, runs, || {
        value = spatial_emd(
            p.data(),
            q.data(),
            MAP_W,
            MAP_H,
            CELL_M,
            GroundDistance::Manhattan,
        )
        .expect("emd")
        .metres;
    });
    row(
        "spatial_emd",
        "s",
        median,
        times,
        json!({ "emd_m": value, "ground": "manhattan" }),
    )
}

fn write_grid(path: &Path, g: &Grid) {
    write_npy(path, &[g.height() as u64, g.width() as u64], g.data()).expect("npy");
}

fn read_grid(path: &Path) -> Grid {
    let (shape, data) = read_npy(path).expect("run with --prepare first");
    Grid::from_vec(shape[1], shape[0], data).expect("grid shape")
}

/// Writes every tensor of `net` (burn paths, f32) plus input and output.
fn export_parity(dir: &Path, kind: ModelKind, preset: &str) -> Value {
    std::fs::create_dir_all(dir).expect("mkdir");
    let spec = spec(kind, preset);
    // Train-mode forwards on the autodiff device give the CNN's batch norms
    // non-trivial running statistics; the export is in validation mode.
    let ad = Device::flex().autodiff();
    ad.seed(7);
    let net = spec.init(&ad).expect("init");
    if kind == ModelKind::Semapp {
        for _ in 0..3 {
            let x = Tensor::<4>::random(
                [8, CHANNELS, CROP, CROP],
                Distribution::Normal(0.5, 1.0),
                &ad,
            );
            let _ = net.forward(x, None);
        }
    }
    let net: Network = net.valid();
    let device = Device::flex();
    let inner = match &net {
        Network::Vit(v) => v.collect(None, None, true),
        Network::DenseNet(d) => d.collect(None, None, true),
    };
    let mut names = Vec::new();
    for t in inner {
        let (name, _dtype, shape, _id, bytes) = t.into_parts().expect("tensor bytes");
        let data: Vec<f32> = bytes
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect();
        let dims: Vec<u64> = shape.iter().map(|&d| d as u64).collect();
        write_npy(&dir.join(format!("{name}.npy")), &dims, &data).expect("npy");
        names.push(name);
    }
    // The same weights as `semapp weights export` writes them.
    net.save_safetensors(&spec, &dir.join("weights.safetensors"), &[])
        .expect("safetensors");
    let x = Tensor::<4>::random(
        [4, CHANNELS, CROP, CROP],
        Distribution::Uniform(0.0, 1.0),
        &device,
    );
    let xd: Vec<f32> = x
        .to_data()
        .convert::<f32>()
        .try_to_vec::<f32>()
        .expect("f32");
    let y = net.forward(x, None);
    let dims = y.dims();
    let yd: Vec<f32> = y
        .into_data()
        .convert::<f32>()
        .try_to_vec::<f32>()
        .expect("f32");
    write_npy(
        &dir.join("input.npy"),
        &[4, CHANNELS as u64, CROP as u64, CROP as u64],
        &xd,
    )
    .expect("npy");
    write_npy(
        &dir.join("output.npy"),
        &dims.iter().map(|&d| d as u64).collect::<Vec<_>>(),
        &yd,
    )
    .expect("npy");
    let manifest = json!({ "kind": kind.name(), "preset": preset, "tensors": names });
    std::fs::write(dir.join("manifest.json"), manifest.to_string()).expect("manifest");
    manifest
}

fn cpu_model() -> String {
    std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("model name"))
                .and_then(|l| l.split(':').nth(1))
                .map(|m| m.trim().to_owned())
        })
        .unwrap_or_else(|| "unknown".into())
}

fn main() {
    // As the CLI does (`SEMAPP_MALLOC=default` measures without it).
    let tuned = semapp_core::runtime::keep_freed_memory();
    let args = parse_args();
    // As the CLI does: this thread is one of the pool's.
    assert!(
        semapp_core::runtime::join_thread_pool(Some(args.threads)),
        "thread pool"
    );
    std::fs::create_dir_all(&args.work).expect("work dir");
    let want = |id: &str| args.rows.as_ref().is_none_or(|r| r.iter().any(|x| x == id));
    // (warm-up, timed runs): fewer for the slow rows, fewer still with --quick.
    let reps = |fast: usize, slow: bool| -> (usize, usize) {
        match (args.quick, slow) {
            (true, _) => (1, 2),
            (false, true) => (1, 3),
            (false, false) => (2, fast),
        }
    };
    let annotations = args.work.join("annotations.txt");
    let map = semantic_map();
    if args.prepare {
        write_annotations(&annotations, ANNOTATION_BYTES);
        write_npy(
            &args.work.join("semantic_map.npy"),
            &[CHANNELS as u64, MAP_H as u64, MAP_W as u64],
            map.data(),
        )
        .expect("npy");
        let (_, occ) = gt_row(&annotations, 0, 1);
        write_grid(&args.work.join("gt_occupancy.npy"), &occ);
        let (_, pred) = predict_row(&map, 0, 1);
        write_grid(&args.work.join("pred_occupancy.npy"), &pred);
        let a = export_parity(
            &args.work.join("parity/semapp2_tiny"),
            ModelKind::Semapp2,
            "tiny",
        );
        let b = export_parity(
            &args.work.join("parity/semapp_cnn31"),
            ModelKind::Semapp,
            "cnn31",
        );
        println!(
            "{}",
            json!({ "prepared": args.work, "parity": [a["kind"], b["kind"]] })
        );
        return;
    }
    let mut rows = Vec::new();
    let mut log = |v: Value| {
        eprintln!("{v}");
        rows.push(v);
    };
    for (kind, preset, fast, slow) in [
        (ModelKind::Semapp2, "tiny", 7, false),
        (ModelKind::Semapp2, "small", 3, true),
        (ModelKind::Semapp, "cnn31", 3, true),
    ] {
        if want(&format!("train_{kind}_{preset}")) {
            let (w, r) = reps(fast, slow);
            log(train_row(kind, preset, w, r));
        }
    }
    for (kind, preset, fast, slow) in [
        (ModelKind::Semapp2, "tiny", 9, false),
        (ModelKind::Semapp2, "small", 5, false),
        (ModelKind::Semapp, "cnn31", 3, true),
    ] {
        if want(&format!("infer_{kind}_{preset}")) {
            let (w, r) = reps(fast, slow);
            log(infer_row(kind, preset, w, r));
        }
    }
    if want("ground_truth") {
        let (w, r) = reps(9, false);
        log(gt_row(&annotations, w, r).0);
    }
    if want("predict_map_semapp2_tiny") {
        let (w, r) = reps(9, false);
        log(predict_row(&map, w, r).0);
    }
    if want("spatial_emd") {
        let (w, r) = reps(7, false);
        let p = read_grid(&args.work.join("gt_occupancy.npy"));
        let q = read_grid(&args.work.join("pred_occupancy.npy"));
        log(emd_row(&p, &q, w, r));
    }
    let out = json!({
        "side": "semapp",
        "backend": "burn 0.22.1 flex",
        "cpu": cpu_model(),
        "threads": rayon::current_num_threads(),
        "keep_freed_memory": tuned,
        "rows": rows,
    });
    println!("{out}");
}
