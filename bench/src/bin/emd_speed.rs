//! Times the spatial EMD on a realistic 100 x 200 map (20,000 cells).
//!
//! Run with `cargo run --release -p semapp-bench --bin emd_speed`. Prints the median of
//! 5 runs for each case.

use std::time::{Duration, Instant};

use semapp_core::metrics::{spatial_emd, GroundDistance, SpatialEmd};

const WIDTH: usize = 200;
const HEIGHT: usize = 100;
const CELL_M: f64 = 0.1;

/// Sum of isotropic Gaussian blobs placed every `step` cells along a
/// polyline, plus a uniform floor: a smooth, dense "path" distribution like a
/// network's softmax output.
fn path_map(waypoints: &[(f64, f64)], sigma: f64, step: f64, floor: f64) -> Vec<f64> {
    let mut centres = Vec::new();
    for w in waypoints.windows(2) {
        let ((r0, c0), (r1, c1)) = (w[0], w[1]);
        let len = ((r1 - r0).powi(2) + (c1 - c0).powi(2)).sqrt();
        let k = (len / step).ceil() as usize;
        for i in 0..k {
            let t = i as f64 / k as f64;
            centres.push((r0 + t * (r1 - r0), c0 + t * (c1 - c0)));
        }
    }
    let mut map = vec![floor; WIDTH * HEIGHT];
    for r in 0..HEIGHT {
        for c in 0..WIDTH {
            let v: f64 = centres
                .iter()
                .map(|&(cr, cc)| {
                    let d2 = (r as f64 - cr).powi(2) + (c as f64 - cc).powi(2);
                    (-d2 / (2.0 * sigma * sigma)).exp()
                })
                .sum();
            map[r * WIDTH + c] += v;
        }
    }
    map
}

/// Sparse "observed trajectories" map: visit counts of a few noisy walks.
fn sparse_map(seed: u64, walks: usize) -> Vec<f64> {
    let mut state = seed;
    let mut next = move || {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        state
    };
    let mut map = vec![0.0; WIDTH * HEIGHT];
    for walk in 0..walks {
        let mut r = (10 + 80 * walk / walks) as i64;
        let mut c = 0i64;
        while c < WIDTH as i64 {
            map[(r as usize) * WIDTH + c as usize] += 1.0;
            match next() % 4 {
                0 => r = (r - 1).max(0),
                1 => r = (r + 1).min(HEIGHT as i64 - 1),
                _ => c += 1,
            }
        }
    }
    map
}

fn median_of_5(mut run: impl FnMut() -> SpatialEmd) -> (Duration, SpatialEmd) {
    let mut times = Vec::new();
    let mut value = None;
    for _ in 0..5 {
        let t = Instant::now();
        value = Some(run());
        times.push(t.elapsed());
    }
    times.sort();
    (times[2], value.expect("ran"))
}

fn main() {
    let p = path_map(&[(10.0, 5.0), (50.0, 90.0), (85.0, 195.0)], 3.0, 2.0, 1e-4);
    let q = path_map(
        &[(20.0, 5.0), (40.0, 70.0), (60.0, 120.0), (75.0, 195.0)],
        4.0,
        2.0,
        1e-3,
    );
    let q32: Vec<f32> = q.iter().map(|&x| x as f32).collect();
    let s1 = sparse_map(0x9E37_79B9_7F4A_7C15, 12);
    let s2 = sparse_map(0x2545_F491_4F6C_DD1D, 12);
    let t1 = sparse_map(0x1234_5678_9ABC_DEF1, 4);
    let t2 = sparse_map(0x0FED_CBA9_8765_4321, 4);
    let nz = |m: &[f64]| m.iter().filter(|&&x| x > 0.0).count();
    println!(
        "grid {HEIGHT} x {WIDTH} ({} cells), cell {CELL_M} m; sparse maps (12 walks) have {} and {} \
         nonzero cells, very sparse maps (4 walks) {} and {}",
        WIDTH * HEIGHT,
        nz(&s1),
        nz(&s2),
        nz(&t1),
        nz(&t2)
    );

    let cases: Vec<(&str, &[f64], GroundDistance)> = vec![
        ("dense vs dense", &p, GroundDistance::Manhattan),
        ("dense vs sparse", &s1, GroundDistance::Manhattan),
        ("sparse vs sparse", &s2, GroundDistance::Manhattan),
        ("dense vs dense", &p, GroundDistance::Euclidean),
        ("sparse vs sparse", &s2, GroundDistance::Euclidean),
    ];
    for (name, a, ground) in cases {
        let b: &[f64] = if name == "sparse vs sparse" { &s1 } else { &q };
        let other = if name == "dense vs sparse" { &p[..] } else { b };
        let (t, v) = median_of_5(|| {
            spatial_emd(a, other, WIDTH, HEIGHT, CELL_M, ground).expect("valid input")
        });
        println!("{ground:?} {name:<17} median {t:>10.2?}  EMD = {v:.4}");
    }
    for ground in [GroundDistance::Manhattan, GroundDistance::Euclidean] {
        let (t, v) = median_of_5(|| {
            spatial_emd(&t1, &t2, WIDTH, HEIGHT, CELL_M, ground).expect("valid input")
        });
        println!("{ground:?} very sparse pair  median {t:>10.2?}  EMD = {v:.4}");
    }
    // f32 input works the same way.
    let (t, v) = median_of_5(|| {
        spatial_emd(&p, &q32, WIDTH, HEIGHT, CELL_M, GroundDistance::Manhattan).expect("valid")
    });
    println!("Manhattan dense vs dense (Q as f32) median {t:>10.2?}  EMD = {v:.4}");
}
