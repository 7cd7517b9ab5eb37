//! The machine's FP32 multiply-add peak, now: independent fused
//! multiply-add chains that touch no memory, on 1 thread and on `--threads N`
//! (default 2), with the widest vectors the CPU has (AVX-512, else AVX2 +
//! FMA). It is the ceiling for any matrix product on this machine, and on a
//! shared virtual machine it moves from minute to minute, so
//! `bench/run.sh` records it before and after its rounds: the benchmark's
//! GFLOP/s columns read against it. One JSON line on stdout.
//!
//! ```sh
//! cargo run --release -p semapp-bench --bin fma_peak -- --threads 2
//! ```

use std::time::Instant;

use serde_json::json;

/// Independent accumulator chains: more than FMA latency (4 cycles) times
/// FMA units (2) on the CPUs we run on, so the units never wait.
const CHAINS: usize = 12;

/// Repetitions per thread count; the report gives their best and median.
const REPS: usize = 7;

#[cfg(target_arch = "x86_64")]
mod x86 {
    use std::arch::x86_64::*;

    use super::CHAINS;

    /// `iters` rounds of `CHAINS` 8-lane FMAs; the sum keeps them live.
    ///
    /// # Safety
    /// The CPU must have AVX2 and FMA.
    #[target_feature(enable = "avx2,fma")]
    pub unsafe fn fma256(iters: u64) -> f32 {
        let b = _mm256_set1_ps(std::hint::black_box(0.999_999));
        let c = _mm256_set1_ps(std::hint::black_box(1e-7));
        let mut acc = [_mm256_set1_ps(1.0); CHAINS];
        for _ in 0..iters {
            for a in &mut acc {
                *a = _mm256_fmadd_ps(*a, b, c);
            }
        }
        let mut sum = _mm256_setzero_ps();
        for a in acc {
            sum = _mm256_add_ps(sum, a);
        }
        let mut out = [0.0f32; 8];
        // SAFETY: `out` holds 8 floats.
        unsafe { _mm256_storeu_ps(out.as_mut_ptr(), sum) };
        out.iter().sum()
    }

    /// `iters` rounds of `CHAINS` 16-lane FMAs.
    ///
    /// # Safety
    /// The CPU must have AVX-512F.
    #[target_feature(enable = "avx512f")]
    pub unsafe fn fma512(iters: u64) -> f32 {
        let b = _mm512_set1_ps(std::hint::black_box(0.999_999));
        let c = _mm512_set1_ps(std::hint::black_box(1e-7));
        let mut acc = [_mm512_set1_ps(1.0); CHAINS];
        for _ in 0..iters {
            for a in &mut acc {
                *a = _mm512_fmadd_ps(*a, b, c);
            }
        }
        let mut sum = _mm512_setzero_ps();
        for a in acc {
            sum = _mm512_add_ps(sum, a);
        }
        _mm512_reduce_add_ps(sum)
    }
}

/// One thread's FMA loop: `iters` rounds of `CHAINS` multiply-adds.
type Loop = fn(u64) -> f32;

/// The widest FMA loop this CPU runs: (name, lanes, loop).
fn kernel() -> Option<(&'static str, usize, Loop)> {
    #[cfg(target_arch = "x86_64")]
    {
        if is_x86_feature_detected!("avx512f") {
            // SAFETY: AVX-512F was detected.
            return Some(("avx512f", 16, |n| unsafe { x86::fma512(n) }));
        }
        if is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma") {
            // SAFETY: AVX2 and FMA were detected.
            return Some(("avx2+fma", 8, |n| unsafe { x86::fma256(n) }));
        }
    }
    None
}

/// GFLOP/s of `threads` threads each running `iters` rounds at once: best
/// and median of `REPS`.
fn rate(run: Loop, lanes: usize, iters: u64, threads: usize) -> (f64, f64) {
    let flops = (2 * CHAINS * lanes) as f64 * iters as f64 * threads as f64;
    let mut g: Vec<f64> = (0..REPS)
        .map(|_| {
            let t = Instant::now();
            std::thread::scope(|s| {
                for _ in 0..threads {
                    s.spawn(|| std::hint::black_box(run(iters)));
                }
            });
            flops / t.elapsed().as_secs_f64() / 1e9
        })
        .collect();
    g.sort_by(f64::total_cmp);
    (g[REPS - 1], g[REPS / 2])
}

fn main() {
    const USAGE: &str = "usage: fma_peak [--threads N]   (N >= 1, default 2)";
    let mut threads = 2;
    let mut args = std::env::args().skip(1);
    while let Some(a) = args.next() {
        if a == "-h" || a == "--help" {
            println!("{USAGE}");
            return;
        }
        match (a.as_str(), args.next().and_then(|v| v.parse().ok())) {
            ("--threads", Some(n)) if n > 0 => threads = n,
            _ => {
                eprintln!("fma_peak: bad argument {a:?}\n{USAGE}");
                std::process::exit(2);
            }
        }
    }
    let Some((isa, lanes, run)) = kernel() else {
        println!(
            "{}",
            json!({ "isa": null, "note": "no AVX2+FMA or AVX-512F on this CPU" })
        );
        return;
    };
    // About 0.1 s per repetition at 100 GFLOP/s per thread.
    let iters = 100_000_000 / (2 * CHAINS * lanes) as u64 * 100;
    let (best1, med1) = rate(run, lanes, iters, 1);
    let (best_n, med_n) = rate(run, lanes, iters, threads);
    let round = |g: f64| (g * 10.0).round() / 10.0;
    println!(
        "{}",
        json!({
            "isa": isa,
            "threads": threads,
            "one_thread": { "best": round(best1), "median": round(med1) },
            "all_threads": { "best": round(best_n), "median": round(med_n) },
        })
    );
}
