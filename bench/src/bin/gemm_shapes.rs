//! The `gemm` crate alone on semapp2 tiny's matrix-product shapes (batch 32
//! of 65 tokens = 2080 rows): GFLOP/s of one product on two threads (gemm's
//! own threading) and on one, of 32 per-sample products over the pool (a
//! batched `linear` left unfolded), and of a deep product split into two
//! halves of its inner dimension (the vendored flex's split-k path for
//! weight gradients). Best of 30 runs each. Then, with the variants taking
//! turns (medians of 40 turns, which a shared machine's slow minutes move
//! far less than a best-of): gemm's threads against row blocks of one thread
//! each, the weight gradients' operand layouts, and gemm's blocking of the
//! inner dimension against calls of fewer inner steps. `small` instead
//! times semapp2 small's forward products. See docs/performance.md.
//!
//! ```sh
//! cargo run --release -p semapp-bench --bin gemm_shapes [-- small]
//! ```

use std::time::Instant;

use gemm::Parallelism;
use rayon::prelude::*;

/// `[m, k]` (stored transposed as `[k, m]` when `lhs_t`) times `[k, n]`.
struct Shape {
    name: &'static str,
    m: usize,
    n: usize,
    k: usize,
    lhs_t: bool,
}

/// A forward product of the batch's 2080 token rows.
const fn fwd(name: &'static str, n: usize, k: usize) -> Shape {
    Shape {
        name,
        m: 2080,
        n,
        k,
        lhs_t: false,
    }
}

const SHAPES: [Shape; 8] = [
    fwd("qkv part, forward", 192, 192),
    fwd("fc1, forward", 768, 192),
    fwd("fc2, forward", 192, 768),
    Shape {
        name: "patch embedding",
        m: 2048,
        n: 192,
        k: 832,
        lhs_t: false,
    },
    Shape {
        name: "qkv part, dW",
        m: 192,
        n: 192,
        k: 2080,
        lhs_t: true,
    },
    Shape {
        name: "fc1, dW",
        m: 192,
        n: 768,
        k: 2080,
        lhs_t: true,
    },
    Shape {
        name: "fc2, dW",
        m: 768,
        n: 192,
        k: 2080,
        lhs_t: true,
    },
    Shape {
        name: "decoder fc1, dW",
        m: 128,
        n: 512,
        k: 2080,
        lhs_t: true,
    },
];

fn best_gflops(flops: usize, mut f: impl FnMut()) -> f64 {
    let mut best = f64::MAX;
    for _ in 0..30 {
        let t = Instant::now();
        f();
        best = best.min(t.elapsed().as_secs_f64());
    }
    flops as f64 / best / 1e9
}

/// GFLOP/s of each variant, median of 40 turns in which every variant runs
/// once, so that a slow minute of a shared machine hits all of them alike.
fn turns<const N: usize>(flops: usize, mut variants: [&mut dyn FnMut(); N]) -> [f64; N] {
    let mut times = [(); N].map(|_| Vec::with_capacity(40));
    for _ in 0..40 {
        for (f, t) in variants.iter_mut().zip(&mut times) {
            let start = Instant::now();
            f();
            t.push(start.elapsed().as_secs_f64());
        }
    }
    times.map(|mut t| {
        t.sort_by(f64::total_cmp);
        flops as f64 / t[t.len() / 2] / 1e9
    })
}

/// One product `c = a b` of `k` inner steps starting at `k0`.
///
/// # Safety
/// `c` holds `m * n` values; `a` and `b` hold the shape's operands.
unsafe fn product(
    s: &Shape,
    c: *mut f32,
    a: &[f32],
    b: &[f32],
    k0: usize,
    k: usize,
    par: Parallelism,
) {
    // SAFETY: the caller's contract.
    unsafe { product_into(s, c, a, b, k0, k, false, par) }
}

/// [`product`], added to `c` when `acc`.
///
/// # Safety
/// As [`product`].
#[allow(clippy::too_many_arguments)]
unsafe fn product_into(
    s: &Shape,
    c: *mut f32,
    a: &[f32],
    b: &[f32],
    k0: usize,
    k: usize,
    acc: bool,
    par: Parallelism,
) {
    let (a_cs, a_rs) = if s.lhs_t {
        (s.m as isize, 1)
    } else {
        (1, s.k as isize)
    };
    unsafe {
        gemm::gemm(
            s.m,
            s.n,
            k,
            c,
            1,
            s.n as isize,
            acc,
            a.as_ptr().offset(k0 as isize * a_cs),
            a_cs,
            a_rs,
            b.as_ptr().add(k0 * s.n),
            1,
            s.n as isize,
            if acc { 1.0 } else { 0.0 },
            1.0,
            false,
            false,
            false,
            par,
        )
    }
}

/// semapp2 small's forward products (encoder 384 wide, decoder 512), for
/// `gemm_shapes small`: the row whose ratio to PyTorch is closest to 1
/// (docs/performance.md).
const SMALL: [Shape; 9] = [
    fwd("qkv, forward", 1152, 384),
    fwd("proj, forward", 384, 384),
    fwd("fc1, forward", 1536, 384),
    fwd("fc2, forward", 384, 1536),
    fwd("dec qkv, forward", 1536, 512),
    fwd("dec proj, forward", 512, 512),
    fwd("dec fc1, forward", 2048, 512),
    fwd("dec fc2, forward", 512, 2048),
    fwd("dec pred, forward", 192, 512),
];

fn main() {
    let threads = 2;
    let shapes: &[Shape] = match std::env::args().nth(1).as_deref() {
        None | Some("tiny") => &SHAPES,
        Some("small") => &SMALL,
        Some(other) => {
            eprintln!("usage: gemm_shapes [tiny|small] (got {other:?})");
            std::process::exit(2);
        }
    };
    // As the CLI does: this thread is one of the pool's.
    assert!(
        semapp_core::runtime::join_thread_pool(Some(threads)),
        "thread pool"
    );
    println!(
        "{:20} {:>5} {:>4} {:>5}  {:>9} {:>9} {:>9} {:>9}",
        "shape", "m", "n", "k", "2 threads", "1 thread", "per-batch", "split-k"
    );
    for s in shapes {
        let (m, n, k) = (s.m, s.n, s.k);
        let flops = 2 * m * n * k;
        let a = vec![0.5f32; m * k];
        let b = vec![0.25f32; k * n];
        let mut c = vec![0.0f32; m * n];
        let mut run = |par| {
            best_gflops(flops, || unsafe {
                product(s, c.as_mut_ptr(), &a, &b, 0, k, par)
            })
        };
        let (two, one) = (run(Parallelism::Rayon(threads)), run(Parallelism::None));
        let extra = if s.lhs_t {
            // Halves of k on the two threads, then their sum.
            let mut c1 = vec![0.0f32; m * n];
            let h = k / 2;
            let split = best_gflops(flops, || {
                rayon::join(
                    || unsafe { product(s, c.as_mut_ptr(), &a, &b, 0, h, Parallelism::None) },
                    || unsafe { product(s, c1.as_mut_ptr(), &a, &b, h, k - h, Parallelism::None) },
                );
                c.par_chunks_mut(16 << 10)
                    .zip(c1.par_chunks(16 << 10))
                    .for_each(|(x, y)| x.iter_mut().zip(y).for_each(|(x, y)| *x += y));
            });
            format!("{:>9} {split:9.1}", "")
        } else {
            // 32 products of 65 rows against the shared right operand.
            let per = best_gflops(flops, || row_blocks(s, &mut c, &a, &b, 32));
            format!("{per:9.1}")
        };
        println!(
            "{:20} {m:5} {n:4} {k:5}  {two:9.1} {one:9.1} {extra}",
            s.name
        );
    }
    // gemm's own two threads against the rows split into blocks, one
    // single-threaded product each (rayon balances the blocks); the
    // variants take turns (medians of 40).
    header(
        "forward, turns",
        ["2 threads", "2 blocks", "4 blocks", "16 blocks"],
    );
    for s in shapes.iter().filter(|s| !s.lhs_t) {
        let (m, n, k) = (s.m, s.n, s.k);
        let a = vec![0.5f32; m * k];
        let b = vec![0.25f32; k * n];
        let mut c = vec![0.0f32; m * n];
        let (mut c1, mut c2, mut c3) = (c.clone(), c.clone(), c.clone());
        let flops = 2 * m * n * k;
        let [two, b2, b4, b16] = turns(
            flops,
            [
                &mut || unsafe {
                    product(s, c.as_mut_ptr(), &a, &b, 0, k, Parallelism::Rayon(threads))
                },
                &mut || row_blocks(s, &mut c1, &a, &b, 2),
                &mut || row_blocks(s, &mut c2, &a, &b, 4),
                &mut || row_blocks(s, &mut c3, &a, &b, 16),
            ],
        );
        println!(
            "{:20} {m:5} {n:4} {k:5}  {two:9.1} {b2:9.1} {b4:9.1} {b16:9.1}",
            s.name
        );
    }
    // The weight gradients' layouts, one thread (each split-k part runs on
    // one): `dW [m, n] = x^T dY` with x `[k, m]` and dY `[k, n]` row-major,
    // k = 1040 (one of two parts). "as now" is flex's call (row-major dW);
    // the others write dW column-major, or copy x or dY transposed first
    // (the copy's time included). The variants take turns: medians of 40.
    header(
        "dW, 1 thread",
        ["as now", "dW col", "x^T copy", "dY^T copy"],
    );
    for s in shapes.iter().filter(|s| s.lhs_t) {
        let (m, n, k) = (s.m, s.n, s.k / 2);
        let flops = 2 * m * n * k;
        let x = vec![0.5f32; k * m];
        let dy = vec![0.25f32; k * n];
        let mut xt = vec![0.0f32; k * m];
        let mut dyt = vec![0.0f32; k * n];
        let (mut c, mut c1, mut c2, mut c3) = (
            vec![0.0f32; m * n],
            vec![0.0f32; m * n],
            vec![0.0f32; m * n],
            vec![0.0f32; m * n],
        );
        // SAFETY (all four): every pointer/stride pair stays inside its
        // vector of m * k, k * n or m * n values.
        let call = |c: *mut f32,
                    dst: (isize, isize),
                    lhs: (&[f32], isize, isize),
                    rhs: (&[f32], isize, isize)| unsafe {
            gemm::gemm(
                m,
                n,
                k,
                c,
                dst.0,
                dst.1,
                false,
                lhs.0.as_ptr(),
                lhs.1,
                lhs.2,
                rhs.0.as_ptr(),
                rhs.1,
                rhs.2,
                0.0,
                1.0,
                false,
                false,
                false,
                Parallelism::None,
            )
        };
        let (mi, ni, ki) = (m as isize, n as isize, k as isize);
        let mut now = || call(c.as_mut_ptr(), (1, ni), (&x, mi, 1), (&dy, 1, ni));
        let mut col = || call(c1.as_mut_ptr(), (mi, 1), (&x, mi, 1), (&dy, 1, ni));
        let mut x_t = || {
            transpose(&x, &mut xt, k, m);
            call(c2.as_mut_ptr(), (1, ni), (&xt, 1, ki), (&dy, 1, ni))
        };
        let mut dy_t = || {
            transpose(&dy, &mut dyt, k, n);
            call(c3.as_mut_ptr(), (1, ni), (&x, mi, 1), (&dyt, ki, 1))
        };
        let [now, col, x_t, dy_t] = turns(flops, [&mut now, &mut col, &mut x_t, &mut dy_t]);
        println!(
            "{:20} {m:5} {n:4} {k:5}  {now:9.1} {col:9.1} {x_t:9.1} {dy_t:9.1}",
            s.name
        );
    }
    // gemm's own blocking of the inner dimension (its kc, picked from the
    // CPU's cache sizes and the product's shape) against calls of 256, 192
    // or 128 inner steps each, added into the output: does a smaller kc
    // than gemm picks pay? One thread, the variants take turns (medians of
    // 40).
    header("k pieces, 1 thread", ["one call", "256", "192", "128"]);
    for s in shapes.iter().filter(|s| !s.lhs_t) {
        let (m, n, k) = (s.m, s.n, s.k);
        let a = vec![0.5f32; m * k];
        let b = vec![0.25f32; k * n];
        let mut out = [(); 4].map(|_| vec![0.0f32; m * n]);
        let [c0, c1, c2, c3] = &mut out;
        let pieces = |c: &mut [f32], piece: usize| {
            for k0 in (0..k).step_by(piece) {
                // SAFETY: k0 + piece.min(k - k0) <= k inner steps of the
                // shape's operands; c holds m * n values.
                unsafe {
                    product_into(
                        s,
                        c.as_mut_ptr(),
                        &a,
                        &b,
                        k0,
                        piece.min(k - k0),
                        k0 > 0,
                        Parallelism::None,
                    )
                }
            }
        };
        let [one, p256, p192, p128] = turns(
            2 * m * n * k,
            [
                &mut || pieces(c0, k),
                &mut || pieces(c1, 256),
                &mut || pieces(c2, 192),
                &mut || pieces(c3, 128),
            ],
        );
        println!(
            "{:20} {m:5} {n:4} {k:5}  {one:9.1} {p256:9.1} {p192:9.1} {p128:9.1}",
            s.name
        );
    }
    // One attention head's products (65 tokens, head width 64 or 32), one
    // thread each as the fused attention kernel runs them.
    for (name, m, n, k) in [
        ("scores q k^T, d 64", 65, 65, 64),
        ("p v, d 64", 65, 64, 65),
        ("scores q k^T, d 32", 65, 65, 32),
        ("scores, 64 tokens", 64, 64, 64),
        // What the attention kernel hands gemm once the class token's
        // column is apart (kernels/attention.rs `product`).
        ("scores, 64 columns", 65, 64, 64),
    ] {
        let s = Shape {
            name,
            m,
            n,
            k,
            lhs_t: false,
        };
        let a = vec![0.5f32; m * k];
        let b = vec![0.25f32; k * n];
        let mut c = vec![0.0f32; m * n];
        let one = best_gflops(2 * m * n * k, || {
            for _ in 0..100 {
                unsafe { product(&s, c.as_mut_ptr(), &a, &b, 0, k, Parallelism::None) }
            }
        }) * 100.0;
        println!("{name:20} {m:5} {n:4} {k:5}  {:>9} {one:9.1}", "");
    }
}

/// A table's header line: its title, the shape columns and four variants.
fn header(title: &str, variants: [&str; 4]) {
    let [a, b, c, d] = variants;
    println!(
        "\n{title:20} {:>5} {:>4} {:>5}  {a:>9} {b:>9} {c:>9} {d:>9}",
        "m", "n", "k"
    );
}

/// `c = a b` as `parts` blocks of rows, one single-threaded product each,
/// over the pool.
fn row_blocks(s: &Shape, c: &mut [f32], a: &[f32], b: &[f32], parts: usize) {
    let (n, k) = (s.n, s.k);
    let rows = s.m.div_ceil(parts);
    c.par_chunks_mut(rows * n).enumerate().for_each(|(i, cc)| {
        let sub = Shape {
            name: "",
            m: cc.len() / n,
            n,
            k,
            lhs_t: false,
        };
        // SAFETY: block i's rows of `a` and `c`, all of `b`.
        unsafe {
            product(
                &sub,
                cc.as_mut_ptr(),
                &a[i * rows * k..],
                b,
                0,
                k,
                Parallelism::None,
            )
        }
    });
}

/// `dst [cols, rows] = src [rows, cols]^T`, in 32 x 32 tiles.
fn transpose(src: &[f32], dst: &mut [f32], rows: usize, cols: usize) {
    const T: usize = 32;
    for r0 in (0..rows).step_by(T) {
        for c0 in (0..cols).step_by(T) {
            for r in r0..(r0 + T).min(rows) {
                for c in c0..(c0 + T).min(cols) {
                    dst[c * rows + r] = src[r * cols + c];
                }
            }
        }
    }
}
