//! The patched paths of vendor/burn-flex (vendor/README.md) against plain
//! Rust references: products into uninitialised buffers, batched products
//! folded into one, and elementwise ops that split over the thread pool
//! above 256 Ki elements.

use burn::prelude::*;

/// Deterministic values in [-1, 1).
fn values(n: usize, seed: u32) -> Vec<f32> {
    (0..n as u32)
        .map(|i| {
            let h = (i ^ seed).wrapping_mul(2_654_435_761).rotate_left(13);
            (h % 2000) as f32 / 1000.0 - 1.0
        })
        .collect()
}

fn tensor<const D: usize>(v: Vec<f32>, shape: [usize; D]) -> Tensor<D> {
    Tensor::from_data(TensorData::new(v, shape), &Device::flex())
}

fn read<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data().try_into_vec::<f32>().expect("f32")
}

// 640 x 512 = 327,680 elements: above the threshold, not a multiple of the
// 16 Ki-element chunks.
const ROWS: usize = 640;
const COLS: usize = 512;

#[test]
fn large_row_broadcast_add_matches_the_elementwise_sum() {
    let x = values(ROWS * COLS, 1);
    let b = values(COLS, 2);
    let got = read(tensor(x.clone(), [ROWS, COLS]) + tensor(b.clone(), [1, COLS]));
    for (i, (g, v)) in got.iter().zip(&x).enumerate() {
        assert_eq!(*g, v + b[i % COLS], "element {i}");
    }
    // The same through a 3-D broadcast of the last dim.
    let got = read(
        tensor(x.clone(), [4, ROWS / 4, COLS]) * tensor(b.clone(), [COLS]).reshape([1, 1, COLS]),
    );
    for (i, (g, v)) in got.iter().zip(&x).enumerate() {
        assert_eq!(*g, v * b[i % COLS], "element {i}");
    }
}

#[test]
fn large_per_channel_broadcast_matches_the_elementwise_formula() {
    // A batch-norm-like `[b, c, h, w]` against `[1, c, 1, 1]` (294,912
    // elements), with the broadcast operand on either side.
    let (b, c, hw) = (8, 16, 48 * 48);
    let x = values(b * c * hw, 7);
    let scale = values(c, 8);
    let per_channel = || tensor(scale.clone(), [1, c, 1, 1]);
    let big = || tensor(x.clone(), [b, c, 48, 48]);
    let times = read(big() * per_channel());
    let minus = read(per_channel() - big());
    for (i, &v) in x.iter().enumerate() {
        let s = scale[(i / hw) % c];
        assert_eq!(times[i], v * s, "mul, element {i}");
        assert_eq!(minus[i], s - v, "reversed sub, element {i}");
    }
}

#[test]
fn large_unary_scalar_and_same_shape_ops_match_their_scalar_formulas() {
    let x = values(ROWS * COLS, 3);
    let y = values(ROWS * COLS, 4);
    let exp = read(tensor(x.clone(), [ROWS, COLS]).exp());
    let scaled = read(tensor(x.clone(), [ROWS, COLS]) * 3.0 - 0.5);
    let diff = read(tensor(x.clone(), [ROWS, COLS]) - tensor(y.clone(), [ROWS, COLS]));
    let pow = read(tensor(x.clone(), [ROWS, COLS]).powf(tensor(y.clone(), [ROWS, COLS]).abs()));
    for i in 0..x.len() {
        assert_eq!(exp[i], x[i].exp(), "exp, element {i}");
        assert_eq!(scaled[i], x[i] * 3.0 - 0.5, "scalar ops, element {i}");
        assert_eq!(diff[i], x[i] - y[i], "sub, element {i}");
        let want = x[i].powf(y[i].abs());
        assert!(
            pow[i] == want || (pow[i].is_nan() && want.is_nan()),
            "powf, element {i}: {} vs {want}",
            pow[i]
        );
    }
}

#[test]
fn matrix_products_fill_every_output_element() {
    // A product whose buffer comes from the allocator right after a large
    // buffer of NaNs was freed: any element gemm failed to write would show.
    drop(read(tensor(vec![f32::NAN; 300 * 300], [300, 300]) * 1.0));
    let (m, k, n) = (70, 33, 90);
    let a = values(m * k, 5);
    let b = values(k * n, 6);
    let got = read(tensor(a.clone(), [m, k]).matmul(tensor(b.clone(), [k, n])));
    let batched = read(
        tensor([a.clone(), a.clone()].concat(), [2, m, k]).matmul(tensor(b.clone(), [1, k, n])),
    );
    for i in 0..m {
        for j in 0..n {
            let want: f32 = (0..k).map(|t| a[i * k + t] * b[t * n + j]).sum();
            for (name, v) in [
                ("2-D", got[i * n + j]),
                ("batch 0", batched[i * n + j]),
                ("batch 1", batched[m * n + i * n + j]),
            ] {
                assert!((v - want).abs() < 1e-4, "{name} ({i}, {j}): {v} vs {want}");
            }
        }
    }
    // An empty inner dimension is a sum of nothing.
    let empty = read(tensor(vec![], [3, 0]).matmul(tensor(vec![], [0, 4])));
    assert_eq!(empty, vec![0.0; 12]);
}

/// `a [batch, m, k] x b [k, n]` computed by hand, batch by batch.
fn batched_reference(a: &[f32], b: &[f32], batch: usize, m: usize, k: usize, n: usize) -> Vec<f32> {
    let mut out = vec![0.0; batch * m * n];
    for s in 0..batch {
        for i in 0..m {
            for j in 0..n {
                out[(s * m + i) * n + j] =
                    (0..k).map(|t| a[(s * m + i) * k + t] * b[t * n + j]).sum();
            }
        }
    }
    out
}

#[test]
fn products_with_a_shared_right_operand_match_per_batch_products() {
    // A `linear`-shaped product (the weight broadcast over two batch dims),
    // whose batches fold into the rows of one product, and left operands
    // whose batches do not follow at the row stride (a transposed view, a
    // row slice, swapped last dims), which keep the per-batch loop.
    let (m, k, n) = (65, 24, 40);
    let b = values(k * n, 9);
    let rhs = || tensor(b.clone(), [k, n]);
    let check = |name: &str, lhs: Tensor<3>| {
        let [batch, rows, depth] = lhs.dims();
        let a = read(lhs.clone());
        let want = batched_reference(&a, &b, batch, rows, depth, n);
        let got = read(lhs.matmul(rhs().unsqueeze::<3>()));
        assert_eq!(got.len(), want.len(), "{name}");
        for (i, (g, w)) in got.iter().zip(&want).enumerate() {
            assert!((g - w).abs() < 1e-4, "{name}, element {i}: {g} vs {w}");
        }
    };
    let a = values(6 * m * k, 10);
    let contiguous = tensor(a.clone(), [6, m, k]);
    check("contiguous", contiguous.clone());
    let got4 = read(
        contiguous
            .clone()
            .reshape([2, 3, m, k])
            .matmul(rhs().unsqueeze::<4>()),
    );
    let want = batched_reference(&a, &b, 6, m, k, n);
    for (i, (g, w)) in got4.iter().zip(&want).enumerate() {
        assert!((g - w).abs() < 1e-4, "rank 4, element {i}: {g} vs {w}");
    }
    check(
        "transposed batches",
        tensor(a.clone(), [m, 6, k]).swap_dims(0, 1),
    );
    check("row slice", contiguous.clone().narrow(1, 1, m - 2));
    check(
        "swapped last dims",
        tensor(values(6 * m * k, 11), [6, k, m]).swap_dims(1, 2),
    );
}

#[test]
fn deep_products_split_over_the_inner_dimension_match_the_formula() {
    // Weight-gradient shapes: k far above m and n (split into per-thread
    // ranges of k, summed afterwards), with a transposed left operand as
    // `x^T dy` has, and k not a multiple of the part count (7.4 M
    // multiply-adds: above flex's threshold for threaded products).
    let (m, n, k) = (64, 48, 2401);
    let a = values(k * m, 12); // stored [k, m]
    let b = values(k * n, 13);
    let lhs = tensor(a.clone(), [k, m]).swap_dims(0, 1);
    let got = read(lhs.matmul(tensor(b.clone(), [k, n])));
    for i in 0..m {
        for j in 0..n {
            let want: f64 = (0..k)
                .map(|t| a[t * m + i] as f64 * b[t * n + j] as f64)
                .sum();
            let g = got[i * n + j] as f64;
            assert!((g - want).abs() < 1e-3, "({i}, {j}): {g} vs {want}");
        }
    }
}

#[test]
fn large_first_dim_sums_add_row_blocks_in_order_on_any_thread_count() {
    // `[rows, d]` summed over rows (a bias gradient), rows not a multiple
    // of the 64-row blocks, contiguous and as a column slice of a wider
    // tensor: each block of 64 rows is summed in row order, then the
    // blocks' sums in block order, so the sums are exact, and the same on
    // one thread as on several.
    let (rows, width, d) = (2080, 300, 200);
    let x = values(rows * width, 14);
    let sliced = tensor(x.clone(), [rows, width]).narrow(1, 10, d);
    let contiguous: Vec<f32> = (0..rows)
        .flat_map(|r| x[r * width + 10..r * width + 10 + d].to_vec())
        .collect();
    let mut want = vec![0.0f32; d];
    let mut row_order = vec![0.0f32; d];
    for block in contiguous.chunks(64 * d) {
        let mut partial = vec![0.0f32; d];
        for row in block.chunks(d) {
            for c in 0..d {
                partial[c] += row[c];
                row_order[c] += row[c];
            }
        }
        for c in 0..d {
            want[c] += partial[c];
        }
    }
    // The data tells the two orders apart, so the test checks the order.
    assert_ne!(want, row_order);
    let single = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .expect("pool");
    for threads in ["default", "one"] {
        let sum = |t: Tensor<2>| {
            if threads == "one" {
                single.install(|| read(t.sum_dim(0)))
            } else {
                read(t.sum_dim(0))
            }
        };
        assert_eq!(sum(sliced.clone()), want, "column slice, {threads} pool");
        assert_eq!(
            sum(tensor(contiguous.clone(), [rows, d])),
            want,
            "contiguous, {threads} pool"
        );
    }
}

#[test]
fn conv2d_input_gradients_match_the_formula() {
    // d/dx sum(conv2d(x, w) * g) = sum over co, kh, kw of g[b, co, oh, ow]
    // w[co, ci, kh, kw] at oh = ih + p - kh, ow = iw + p - kw: through the
    // flipped-kernel convolution (8 input channels and more, stride 1) and
    // through the transposed convolution (fewer channels, stride 2).
    use burn::tensor::module::conv2d;
    use burn::tensor::ops::ConvOptions;
    let device = Device::flex().autodiff();
    for (cin, k, p, stride) in [
        (33, 3, 1, 1),
        (40, 3, 0, 1),
        (36, 1, 0, 1),
        (4, 3, 1, 1),
        (33, 3, 1, 2),
    ] {
        let (b, co, h, w) = (2, 5, 7, 6);
        let oh = (h + 2 * p - k) / stride + 1;
        let ow = (w + 2 * p - k) / stride + 1;
        let xv = values(b * cin * h * w, 21);
        let wv = values(co * cin * k * k, 22);
        let gv = values(b * co * oh * ow, 23);
        let x = Tensor::<4>::from_data(TensorData::new(xv, [b, cin, h, w]), &device).require_grad();
        let wt = Tensor::<4>::from_data(TensorData::new(wv.clone(), [co, cin, k, k]), &device);
        let g = Tensor::<4>::from_data(TensorData::new(gv.clone(), [b, co, oh, ow]), &device);
        let y = conv2d(
            x.clone(),
            wt,
            None,
            ConvOptions::new([stride; 2], [p; 2], [1, 1], 1),
        );
        let grads = (y * g).sum().backward();
        let got = read(x.grad(&grads).expect("x grad"));
        for bi in 0..b {
            for ci in 0..cin {
                for ih in 0..h {
                    for iw in 0..w {
                        let mut want = 0.0f32;
                        for c in 0..co {
                            for kh in 0..k {
                                for kw in 0..k {
                                    let (sh, sw) = (ih + p, iw + p);
                                    if sh < kh
                                        || sw < kw
                                        || (sh - kh) % stride != 0
                                        || (sw - kw) % stride != 0
                                    {
                                        continue;
                                    }
                                    let (y0, x0) = ((sh - kh) / stride, (sw - kw) / stride);
                                    if y0 >= oh || x0 >= ow {
                                        continue;
                                    }
                                    want += gv[((bi * co + c) * oh + y0) * ow + x0]
                                        * wv[((c * cin + ci) * k + kh) * k + kw];
                                }
                            }
                        }
                        let at = ((bi * cin + ci) * h + ih) * w + iw;
                        assert!(
                            (got[at] - want).abs() < 1e-4,
                            "cin {cin} k {k} p {p} stride {stride} at ({bi}, {ci}, {ih}, {iw}): {} vs {want}",
                            got[at]
                        );
                    }
                }
            }
        }
    }
}

#[test]
fn conv2d_outputs_and_weight_gradients_match_the_formula() {
    // y[b, o, yy, xx] = bias[o] + sum over c, i, j of w[o, c, i, j]
    // x[b, c, yy * s + i - p_top, xx * s + j - p_left] (0 outside), and
    // d/dw sum(y * g) = sum over b, yy, xx of g[b, o, yy, xx] times the same
    // input value: the column products (stride 1, one group: 3x3 with and
    // without padding, 1x1, a 2x3 kernel, 17 samples, more than the 8
    // partial sums) and flex's general paths (stride 2, two groups,
    // asymmetric padding).
    use burn::tensor::module::conv2d;
    use burn::tensor::ops::ConvOptions;
    let device = Device::flex().autodiff();
    // (batch, c_in, c_out, kernel, padding (top, bottom, left, right), stride, groups)
    let cases = [
        (2, 5, 4, [3, 3], [1, 1, 1, 1], 1, 1),
        // 40 x 9 column rows of 45 x 70 positions: two tiles of output rows.
        (2, 40, 2, [3, 3], [1, 1, 1, 1], 1, 1),
        (17, 3, 2, [3, 3], [0, 0, 0, 0], 1, 1),
        (2, 6, 3, [1, 1], [0, 0, 0, 0], 1, 1),
        (2, 4, 3, [2, 3], [1, 1, 1, 1], 1, 1),
        (2, 4, 3, [3, 3], [1, 1, 1, 1], 2, 1),
        (2, 4, 6, [3, 3], [1, 1, 1, 1], 1, 2),
        (2, 4, 3, [3, 3], [1, 0, 2, 1], 1, 1),
    ];
    for (b, cin, co, [kh, kw], [pt, pb, pl, pr], s, groups) in cases {
        let (h, w) = (45, 70);
        let oh = (h + pt + pb - kh) / s + 1;
        let ow = (w + pl + pr - kw) / s + 1;
        let cg = cin / groups;
        let xv = values(b * cin * h * w, 31);
        let wv = values(co * cg * kh * kw, 32);
        let bv = values(co, 33);
        let gv = values(b * co * oh * ow, 34);
        let x = Tensor::<4>::from_data(TensorData::new(xv.clone(), [b, cin, h, w]), &device);
        let wt = Tensor::<4>::from_data(TensorData::new(wv.clone(), [co, cg, kh, kw]), &device)
            .require_grad();
        let bias = Tensor::<1>::from_data(TensorData::new(bv.clone(), [co]), &device);
        let g = Tensor::<4>::from_data(TensorData::new(gv.clone(), [b, co, oh, ow]), &device);
        let mut options = ConvOptions::new([s, s], [0, 0], [1, 1], groups);
        options.padding = [(pt, pb), (pl, pr)];
        let y = conv2d(x, wt.clone(), Some(bias), options);
        let got_y = read(y.clone());
        let grads = (y * g).sum().backward();
        let got_w = read(wt.grad(&grads).expect("w grad"));
        let input = |bi: usize, c: usize, yy: usize, xx: usize, i: usize, j: usize| {
            let (iy, ix) = (yy * s + i, xx * s + j);
            if iy < pt || ix < pl || iy - pt >= h || ix - pl >= w {
                0.0
            } else {
                xv[((bi * cin + c) * h + iy - pt) * w + ix - pl]
            }
        };
        let what = format!("batch {b} c_in {cin} kernel {kh}x{kw} padding {pt},{pb},{pl},{pr} stride {s} groups {groups}");
        // The weight gradient sums up to 17 x 45 x 70 terms: f64 here, and a
        // tolerance relative to the sum of their magnitudes.
        let mut want_w = vec![0.0f64; co * cg * kh * kw];
        let mut size_w = vec![0.0f64; co * cg * kh * kw];
        for bi in 0..b {
            for o in 0..co {
                for yy in 0..oh {
                    for xx in 0..ow {
                        let mut want = bv[o];
                        let gval = gv[((bi * co + o) * oh + yy) * ow + xx];
                        for c in 0..cg {
                            let ci = o / (co / groups) * cg + c;
                            for i in 0..kh {
                                for j in 0..kw {
                                    let v = input(bi, ci, yy, xx, i, j);
                                    let wi = ((o * cg + c) * kh + i) * kw + j;
                                    want += wv[wi] * v;
                                    want_w[wi] += f64::from(gval * v);
                                    size_w[wi] += f64::from((gval * v).abs());
                                }
                            }
                        }
                        let got = got_y[((bi * co + o) * oh + yy) * ow + xx];
                        assert!(
                            (got - want).abs() < 1e-4,
                            "{what}, y ({bi}, {o}, {yy}, {xx}): {got} vs {want}"
                        );
                    }
                }
            }
        }
        for (i, &got) in got_w.iter().enumerate() {
            let (want, size) = (want_w[i], size_w[i]);
            assert!(
                (f64::from(got) - want).abs() <= 1e-5 * size + 1e-5,
                "{what}, dw[{i}]: {got} vs {want}"
            );
        }
    }
}

/// Training-mode batch norm of `[b, c, plane]` values in f64: output,
/// and the gradients of `sum(y * g)` with respect to x, gamma and beta.
#[allow(clippy::type_complexity)]
fn batch_norm_reference(
    x: &[f32],
    gamma: &[f32],
    beta: &[f32],
    g: &[f32],
    (b, c, plane): (usize, usize, usize),
    eps: f64,
) -> (Vec<f64>, Vec<f64>, Vec<f64>, Vec<f64>) {
    let n = (b * plane) as f64;
    let at = |bi: usize, ci: usize, i: usize| (bi * c + ci) * plane + i;
    let (mut y, mut dx) = (vec![0.0; x.len()], vec![0.0; x.len()]);
    let (mut dgamma, mut dbeta) = (vec![0.0; c], vec![0.0; c]);
    for ci in 0..c {
        let idx: Vec<usize> = (0..b)
            .flat_map(|bi| (0..plane).map(move |i| at(bi, ci, i)))
            .collect();
        let mean = idx.iter().map(|&k| f64::from(x[k])).sum::<f64>() / n;
        let var = idx
            .iter()
            .map(|&k| (f64::from(x[k]) - mean).powi(2))
            .sum::<f64>()
            / n;
        let inv = 1.0 / (var + eps).sqrt();
        let xhat = |k: usize| (f64::from(x[k]) - mean) * inv;
        for &k in &idx {
            y[k] = xhat(k) * f64::from(gamma[ci]) + f64::from(beta[ci]);
            dbeta[ci] += f64::from(g[k]);
            dgamma[ci] += f64::from(g[k]) * xhat(k);
        }
        for &k in &idx {
            dx[k] = f64::from(gamma[ci])
                * inv
                * (f64::from(g[k]) - dbeta[ci] / n - xhat(k) * dgamma[ci] / n);
        }
    }
    (y, dx, dgamma, dbeta)
}

#[test]
fn batch_norm_matches_the_formula_in_training_and_inference() {
    // Above the thread-pool threshold or not, planes of 1 and 33 values, a
    // rank-3 input, and a permuted (non-contiguous) input that takes burn's
    // decomposed path.
    let device = Device::flex().autodiff();
    let eps = 1e-5;
    for (b, c, h, w, permuted) in [
        (3, 5, 7, 9, false),
        (32, 20, 24, 24, false),
        (4, 3, 1, 1, false),
        (2, 4, 3, 11, true),
    ] {
        let plane = h * w;
        let what = format!(
            "[{b}, {c}, {h}, {w}]{}",
            if permuted { " permuted" } else { "" }
        );
        // Offset values: a mean far from 0 tests the variance's centring.
        let xv: Vec<f32> = values(b * c * plane, 41)
            .iter()
            .map(|v| 3.0 + 2.0 * v)
            .collect();
        let gamma: Vec<f32> = values(c, 42).iter().map(|v| 1.0 + v).collect();
        let beta = values(c, 43);
        let gv = values(b * c * plane, 44);
        let x = if permuted {
            // The same [b, c, h, w] values, stored as [c, b, h, w].
            let mut stored = vec![0.0; xv.len()];
            for (k, &v) in xv.iter().enumerate() {
                let (bi, ci, i) = (k / (c * plane), k / plane % c, k % plane);
                stored[(ci * b + bi) * plane + i] = v;
            }
            Tensor::<4>::from_data(TensorData::new(stored, [c, b, h, w]), &device).swap_dims(0, 1)
        } else {
            Tensor::<4>::from_data(TensorData::new(xv.clone(), [b, c, h, w]), &device)
        }
        .require_grad();
        let mut bn = burn::nn::BatchNormConfig::new(c).init(&device);
        bn.gamma = burn::module::Param::from_tensor(
            Tensor::from_data(TensorData::new(gamma.clone(), [c]), &device).require_grad(),
        );
        bn.beta = burn::module::Param::from_tensor(
            Tensor::from_data(TensorData::new(beta.clone(), [c]), &device).require_grad(),
        );
        let y = bn.forward(x.clone());
        let g = Tensor::<4>::from_data(TensorData::new(gv.clone(), [b, c, h, w]), &device);
        let grads = (y.clone() * g).sum().backward();
        let (want_y, want_dx, want_dgamma, want_dbeta) =
            batch_norm_reference(&xv, &gamma, &beta, &gv, (b, c, plane), eps);
        let close = |name: &str, got: Vec<f32>, want: &[f64], tol: f64| {
            assert_eq!(got.len(), want.len(), "{what} {name}");
            for (i, (&a, &e)) in got.iter().zip(want).enumerate() {
                assert!(
                    (f64::from(a) - e).abs() <= tol * (1.0 + e.abs()),
                    "{what} {name}[{i}]: {a} vs {e}"
                );
            }
        };
        close("y", read(y), &want_y, 1e-5);
        close("dx", read(x.grad(&grads).expect("x grad")), &want_dx, 1e-4);
        let dgamma = read(bn.gamma.val().grad(&grads).expect("gamma grad"));
        let dbeta = read(bn.beta.val().grad(&grads).expect("beta grad"));
        close("dgamma", dgamma, &want_dgamma, 1e-4);
        close("dbeta", dbeta, &want_dbeta, 1e-4);
        // The running statistics moved a tenth of the way from (0, 1) to
        // the batch's mean and biased variance; inference normalises with
        // them.
        let (mean, var): (Vec<f64>, Vec<f64>) = (0..c)
            .map(|ci| {
                let vals: Vec<f64> = (0..b * plane)
                    .map(|k| f64::from(xv[(k / plane * c + ci) * plane + k % plane]))
                    .collect();
                let m = vals.iter().sum::<f64>() / vals.len() as f64;
                let v = vals.iter().map(|x| (x - m).powi(2)).sum::<f64>() / vals.len() as f64;
                (0.1 * m, 0.9 + 0.1 * v)
            })
            .unzip();
        let plain = Device::flex();
        let bn = bn.valid();
        let xs = Tensor::<4>::from_data(TensorData::new(xv.clone(), [b, c, h, w]), &plain);
        let want: Vec<f64> = xv
            .iter()
            .enumerate()
            .map(|(k, &v)| {
                let ci = k / plane % c;
                (f64::from(v) - mean[ci]) / (var[ci] + eps).sqrt() * f64::from(gamma[ci])
                    + f64::from(beta[ci])
            })
            .collect();
        close("inference y", read(bn.forward(xs)), &want, 1e-5);
    }
}

#[test]
fn large_bernoulli_tensors_are_seeded_masks_with_the_right_rate() {
    // 640 x 512 values (above the threshold: 20 chunks of 16 Ki) and
    // 655,361 (an odd count: the last element takes half a hash).
    use burn::tensor::Distribution;
    let device = Device::flex();
    for n in [ROWS * COLS, 655_361] {
        for p in [0.0, 0.651, 1.0] {
            device.seed(7);
            let a = read(Tensor::<1>::random(
                [n],
                Distribution::Bernoulli(p),
                &device,
            ));
            device.seed(7);
            let b = read(Tensor::<1>::random(
                [n],
                Distribution::Bernoulli(p),
                &device,
            ));
            assert_eq!(a, b, "n {n}, p {p}: the same seed gives the same mask");
            assert!(a.iter().all(|&v| v == 0.0 || v == 1.0), "n {n}, p {p}: 0/1");
            let rate = a.iter().sum::<f32>() as f64 / n as f64;
            // 7 standard deviations of the mean of n Bernoulli draws.
            let tol = 7.0 * (0.651f64 * 0.349 / n as f64).sqrt();
            assert!((rate - p).abs() <= tol, "n {n}, p {p}: rate {rate}");
            // Neighbours (the two halves of one hash) are independent: both
            // set at rate p^2.
            let both = a
                .chunks_exact(2)
                .filter(|c| c[0] == 1.0 && c[1] == 1.0)
                .count();
            let both = both as f64 / (n / 2) as f64;
            assert!(
                (both - p * p).abs() <= 2.0 * tol,
                "n {n}, p {p}: pairs {both}"
            );
        }
        device.seed(8);
        let c = read(Tensor::<1>::random(
            [n],
            Distribution::Bernoulli(0.5),
            &device,
        ));
        device.seed(9);
        let d = read(Tensor::<1>::random(
            [n],
            Distribution::Bernoulli(0.5),
            &device,
        ));
        let same = c.iter().zip(&d).filter(|(x, y)| x == y).count() as f64 / n as f64;
        assert!(
            (same - 0.5).abs() < 0.01,
            "n {n}: other seeds, other masks ({same})"
        );
    }
}
