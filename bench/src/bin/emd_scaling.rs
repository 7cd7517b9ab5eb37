//! How the spatial EMD scales with the map: time of the exact solve and of
//! the coarsened one, and the coarsened value's error against the exact
//! value (where the exact one runs) beside its bound.
//!
//! `cargo run --release -p semapp-bench --bin emd_scaling -- [--exact-max SIDE] SIDE...`
//! prints one Markdown row per (side, method), and the time of every metric
//! of a report at once (KL, reverse KL, the paper's EMD, spatial EMD). Maps: P is the visit counts of
//! random walks (like ground truth from tracks), Q a box blur of P plus a
//! uniform floor (like a prediction).

use std::time::Instant;

use semapp_core::grid::Grid;
use semapp_core::metrics::{score, spatial_emd, spatial_emd_coarsened, GroundDistance};

const CELL_M: f64 = 0.4;

fn xorshift(state: &mut u64) -> u64 {
    *state ^= *state << 13;
    *state ^= *state >> 7;
    *state ^= *state << 17;
    *state
}

/// Visit counts of `side / 4` random walks across a `side`² map.
fn walks(side: usize, seed: u64) -> Vec<f32> {
    let mut state = seed | 1;
    let mut map = vec![0f32; side * side];
    for _ in 0..(side / 4).max(1) {
        let (mut r, mut c) = (
            (xorshift(&mut state) % side as u64) as i64,
            (xorshift(&mut state) % side as u64) as i64,
        );
        for _ in 0..side * 2 {
            map[r as usize * side + c as usize] += 1.0;
            match xorshift(&mut state) % 5 {
                0 => r = (r - 1).max(0),
                1 => r = (r + 1).min(side as i64 - 1),
                2 => c = (c - 1).max(0),
                _ => c = (c + 1).min(side as i64 - 1),
            }
        }
    }
    map
}

/// A box blur of radius `rad` (summed-area table) plus `floor` per cell.
fn blurred(p: &[f32], side: usize, rad: usize, floor: f64) -> Vec<f32> {
    let mut sat = vec![0f64; (side + 1) * (side + 1)];
    for r in 0..side {
        let mut row = 0f64;
        for c in 0..side {
            row += p[r * side + c] as f64;
            sat[(r + 1) * (side + 1) + c + 1] = sat[r * (side + 1) + c + 1] + row;
        }
    }
    let total: f64 = p.iter().map(|&v| v as f64).sum();
    let mut q = vec![0f32; side * side];
    for r in 0..side {
        let (r0, r1) = (r.saturating_sub(rad), (r + rad + 1).min(side));
        for c in 0..side {
            let (c0, c1) = (c.saturating_sub(rad), (c + rad + 1).min(side));
            let s =
                sat[r1 * (side + 1) + c1] - sat[r0 * (side + 1) + c1] - sat[r1 * (side + 1) + c0]
                    + sat[r0 * (side + 1) + c0];
            let mean = s / ((r1 - r0) * (c1 - c0)) as f64;
            q[r * side + c] = (mean + floor * total / (side * side) as f64) as f32;
        }
    }
    q
}

fn main() {
    let mut exact_max = 256usize;
    let mut sides = Vec::new();
    let mut args = std::env::args().skip(1);
    while let Some(a) = args.next() {
        if a == "--exact-max" {
            exact_max = args
                .next()
                .and_then(|v| v.parse().ok())
                .unwrap_or_else(|| panic!("--exact-max takes a side in cells"));
        } else {
            sides.push(
                a.parse::<usize>()
                    .unwrap_or_else(|_| panic!("not a side: {a}")),
            );
        }
    }
    if sides.is_empty() {
        sides = vec![128, 256, 500, 1000, 2000, 5000];
    }
    println!("| cells | method | EMD (m) | bound (m) | error vs exact (m) | seconds |");
    println!("| --- | --- | --- | --- | --- | --- |");
    for side in sides {
        let p = walks(side, side as u64);
        let q = blurred(&p, side, 3, 0.05);
        let ground = GroundDistance::Manhattan;
        let exact = (side <= exact_max).then(|| {
            let t = Instant::now();
            let e = spatial_emd_coarsened(&p, &q, side, side, CELL_M, ground, 1).expect("valid");
            (e, t.elapsed().as_secs_f64())
        });
        if let Some((e, secs)) = &exact {
            println!("| {side}² | exact | {:.4} | 0 | 0 | {secs:.2} |", e.metres);
        }
        let blocks: Vec<usize> = if exact.is_some() {
            vec![2, 4, 8]
        } else {
            vec![]
        };
        for block in blocks {
            let t = Instant::now();
            let c =
                spatial_emd_coarsened(&p, &q, side, side, CELL_M, ground, block).expect("valid");
            let secs = t.elapsed().as_secs_f64();
            let err = exact
                .as_ref()
                .map(|(e, _)| format!("{:.4}", (c.metres - e.metres).abs()));
            println!(
                "| {side}² | blocks of {block} | {:.4} | {:.4} | {} | {secs:.2} |",
                c.metres,
                c.bound_m,
                err.unwrap_or_default()
            );
        }
        if side * side > semapp_core::metrics::EXACT_MAX_CELLS {
            let t = Instant::now();
            let c = spatial_emd(&p, &q, side, side, CELL_M, ground).expect("valid");
            println!(
                "| {side}² | spatial_emd ({}) | {:.4} | {:.4} | | {:.2} |",
                c.method,
                c.metres,
                c.bound_m,
                t.elapsed().as_secs_f64()
            );
        }
        // Every metric of a report at once, as `semapp score` computes them.
        let (pg, qg) = (
            Grid::from_vec(side, side, p).expect("square"),
            Grid::from_vec(side, side, q).expect("square"),
        );
        let t = Instant::now();
        let s = score(&pg, &qg, CELL_M, ground).expect("valid");
        println!(
            "| {side}² | all metrics (KL {:.3}, reverse KL {:.3}, paper EMD {:.1}) | {:.4} | {:.4} | | {:.2} |",
            s.kl,
            s.reverse_kl,
            s.paper_emd,
            s.spatial_emd.metres,
            s.spatial_emd.bound_m,
            t.elapsed().as_secs_f64()
        );
    }
}
