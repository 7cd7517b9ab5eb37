//! Exact (erf) GELU with a fast CPU kernel, through burn's backend extension.
//!
//! burn's flex backend evaluates GELU one element at a time with libm's
//! scalar `erff` on one thread, many times slower than PyTorch's vectorised
//! kernel, which makes it the largest single cost after the matrix products
//! (docs/performance.md). On flex this module evaluates
//! `0.5 x (1 + erf(x / sqrt 2))` in loops the compiler vectorises, split
//! over the rayon pool, forward and backward: the forward with a
//! rational fit of erf without exp ([`erf_of_scaled`]), the backward with
//! the Abramowitz-Stegun 7.1.26 approximation (the formula of PyTorch's
//! vectorised CPU kernel), whose exp is the Gaussian the derivative needs;
//! both within 5.3e-7 of erf in f32. The op adds
//! a bias row first (`gelu(x W + b)` of the MLP's first layer, whose
//! product then runs without its bias): one pass over the activation
//! instead of a bias pass and a GELU pass; the backward sums the bias
//! gradient as it writes the input's (no pass of its own over the
//! gradient). Every other backend keeps its own add and `gelu`.

use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::autodiff::NodeId;
use burn::backend::ops::ActivationOps;
use burn::backend::tensor::FloatTensor;
use burn::backend::{backend_extension, Autodiff, Backend, Dispatch, Flex, TensorMetadata};
use burn::prelude::*;
use burn::tensor::{DType, TensorData};
use multiversion::multiversion;
use multiversion::target::selected_target;
use std::mem::MaybeUninit;

use super::extension::{
    add_bias_row, add_in_order, bias_row_grad, contiguous, filled_by_chunks, filled_by_chunks_with,
    fits_bias_rows, rows_chunk, update_in_place,
};

/// `gelu(x + bias)`, the bias (`[d]`) broadcast over the rows of `x`
/// (`[..., d]`), as a backend operation with its own backward.
#[backend_extension(Flex, Autodiff)]
pub trait GeluOps: Backend {
    fn gelu_erf(x: FloatTensor<Self>, bias: FloatTensor<Self>) -> FloatTensor<Self> {
        Self::gelu(add_bias_row::<Self>(x, bias))
    }

    /// The gradients with respect to `x` and to `bias` (the latter is the
    /// former summed over rows).
    fn gelu_erf_backward(
        x: FloatTensor<Self>,
        bias: FloatTensor<Self>,
        grad: FloatTensor<Self>,
    ) -> (FloatTensor<Self>, FloatTensor<Self>) {
        let dx = Self::gelu_backward(add_bias_row::<Self>(x, bias), grad);
        (dx.clone(), bias_row_grad::<Self>(dx))
    }
}

/// Exact GELU of `x + bias` on any device (fast path on flex), `bias` of
/// `x`'s last dim broadcast over its rows (none: 0).
pub fn gelu<const D: usize>(x: Tensor<D>, bias: Option<Tensor<1>>) -> Tensor<D> {
    let d = x.dims()[D - 1];
    if x.dtype() == DType::F32 && x.device() == Device::flex() {
        let bias = bias.unwrap_or_else(|| Tensor::zeros([d], &x.device()));
        Tensor::from_dispatch(<Dispatch as GeluOps>::gelu_erf(
            x.into_dispatch(),
            bias.into_dispatch(),
        ))
    } else {
        let x = match bias {
            Some(b) => {
                let mut dims = [1; D];
                dims[D - 1] = d;
                x + b.reshape(dims)
            }
            None => x,
        };
        burn::tensor::activation::gelu(x)
    }
}

const FRAC_1_SQRT_2: f32 = std::f32::consts::FRAC_1_SQRT_2;
/// 1 / sqrt(2 pi)
const INV_SQRT_2PI: f32 = 0.398_942_3;

/// `a * b + c`, as one fused multiply-add where `FMA` says the target has
/// the instruction (the kernels' multiversioned clones pass
/// `selected_target!().supports_feature_str("fma")`). Rust never contracts
/// `a * b + c` by itself, and `mul_add` without the instruction is a libm
/// call, hence the flag.
#[inline(always)]
fn madd<const FMA: bool>(a: f32, b: f32, c: f32) -> f32 {
    if FMA {
        a.mul_add(b, c)
    } else {
        a * b + c
    }
}

/// `exp(x)` for `x <= 0` (Cephes' polynomial after range reduction, relative
/// error about 1e-7); flushes to 0 below -87. `FMA`: see [`madd`].
#[inline(always)]
pub(crate) fn exp_nonpos<const FMA: bool>(x: f32) -> f32 {
    let m = madd::<FMA>;
    let x = x.max(-87.0);
    // n = round(x / ln 2) via the 1.5 * 2^23 trick (vectorises without SSE4.1).
    let t = m(x, std::f32::consts::LOG2_E, 12_582_912.0);
    let n = t - 12_582_912.0;
    let r = m(n, 2.121_944_4e-4, m(n, -0.693_359_4, x));
    let p = m(1.987_569_1e-4, r, 1.398_199_9e-3);
    let p = m(
        m(
            m(m(p, r, 8.333_452e-3), r, 4.166_579_6e-2),
            r,
            1.666_666_5e-1,
        ),
        r,
        0.5,
    );
    let e = m(p, r * r, r + 1.0);
    // The low bits of t hold n as an integer: 2^n without a float-to-int
    // conversion (whose saturating semantics would block vectorisation).
    let n_int = t.to_bits().wrapping_sub(0x4B40_0000);
    e * f32::from_bits(n_int.wrapping_add(127) << 23)
}

/// `(erf(x / sqrt 2), exp(-x^2 / 2))`, Abramowitz and Stegun 7.1.26.
#[inline(always)]
fn erf_and_gauss<const FMA: bool>(x: f32) -> (f32, f32) {
    let m = madd::<FMA>;
    let z = x * FRAC_1_SQRT_2;
    let a = z.abs();
    let t = 1.0 / m(0.327_591_1, a, 1.0);
    let poly = m(
        m(m(1.061_405_4, t, -1.453_152), t, 1.421_413_8),
        t,
        -0.284_496_74,
    );
    let poly = t * m(poly, t, 0.254_829_6);
    let g = exp_nonpos::<FMA>(-a * a);
    (m(-poly, g, 1.0).copysign(z), g)
}

/// `erf(a)` = 1 in f32 from here on (erfc(3.92) = 1.3e-8, under half an
/// ulp of 1).
const ERF_ONE_FROM: f32 = 3.92;

/// `erf(x / sqrt 2)` as `a P(a^2) / Q(a^2)` (`a` = |x / sqrt 2| up to
/// [`ERF_ONE_FROM`], exactly +-1 beyond), a rational fit of ours
/// (`bench/reference/erf_fit.py`: max abs error 4.3e-8 in f64, 4.0e-7
/// evaluated in f32, against 5.3e-7 for 7.1.26 in f32). No exp: ten
/// multiply-adds, three products and one division, a dependency chain
/// about half as long as [`erf_and_gauss`]'s: with 7.1.26 the forward's
/// time goes to that arithmetic rather than to its memory traffic, so the
/// shorter chain is what makes it faster (docs/performance.md). The
/// backward needs the Gaussian anyway and keeps 7.1.26, which shares it.
#[inline(always)]
fn erf_of_scaled<const FMA: bool>(x: f32) -> f32 {
    let m = madd::<FMA>;
    let z = x * FRAC_1_SQRT_2;
    let a = z.abs().min(ERF_ONE_FROM);
    let s = a * a;
    let p = m(1.992_155e-8, s, -1.994_295_4e-6);
    let p = m(m(m(p, s, 1.489_846_2e-4), s, 3.972_795e-3), s, 5.139_696e-2);
    let p = m(m(p, s, 2.061_118_8e-1), s, 1.128_378_7);
    let q = m(m(1.024_101e-3, s, 1.488_901_6e-2), s, 1.175_635_8e-1);
    let q = m(m(q, s, 5.159_907e-1), s, 1.0);
    let erf = if a >= ERF_ONE_FROM { 1.0 } else { a * p / q };
    erf.copysign(z)
}

/// `gelu(v)` = `0.5 v (1 + erf(v / sqrt 2))`.
#[inline(always)]
fn gelu_of<const FMA: bool>(v: f32) -> f32 {
    let erf = erf_of_scaled::<FMA>(v);
    let half = 0.5 * v;
    madd::<FMA>(half, erf, half)
}

/// `out = gelu(x + bias)` for rows of `bias.len()` values.
#[inline(always)]
fn gelu_rows<const FMA: bool>(x: &[f32], bias: &[f32], out: &mut [MaybeUninit<f32>]) {
    for (o, x) in out
        .chunks_exact_mut(bias.len())
        .zip(x.chunks_exact(bias.len()))
    {
        for ((o, &v), &b) in o.iter_mut().zip(x).zip(bias) {
            o.write(gelu_of::<FMA>(v + b));
        }
    }
}

/// `x = gelu(x + bias)` in place, for rows of `bias.len()` values.
#[inline(always)]
fn gelu_rows_in_place<const FMA: bool>(x: &mut [f32], bias: &[f32]) {
    for row in x.chunks_exact_mut(bias.len()) {
        for (v, &b) in row.iter_mut().zip(bias) {
            *v = gelu_of::<FMA>(*v + b);
        }
    }
}

/// `out = grad * gelu'(x + bias)` for rows of `bias.len()` values, each
/// row of `out` also added to `sums` (this run's share of the bias
/// gradient, while the values are in registers: no second pass over the
/// gradient to sum it).
#[inline(always)]
fn gelu_backward_rows<const FMA: bool>(
    x: &[f32],
    bias: &[f32],
    grad: &[f32],
    out: &mut [MaybeUninit<f32>],
    sums: &mut [f32],
) {
    let d = bias.len();
    for ((o, x), g) in out
        .chunks_exact_mut(d)
        .zip(x.chunks_exact(d))
        .zip(grad.chunks_exact(d))
    {
        for ((((o, &v), &g), &b), s) in o.iter_mut().zip(x).zip(g).zip(bias).zip(&mut *sums) {
            let v = v + b;
            let (erf, gauss) = erf_and_gauss::<FMA>(v);
            let m = madd::<FMA>;
            let dv = g * m(0.5, erf, m(v * INV_SQRT_2PI, gauss, 0.5));
            o.write(dv);
            *s += dv;
        }
    }
}

/// GELU of whole rows, compiled for AVX-512 and AVX2 + FMA besides the
/// baseline and picked at run time.
#[multiversion(targets("x86_64+avx512f", "x86_64+avx2+fma"))]
fn gelu_chunk(x: &[f32], bias: &[f32], out: &mut [MaybeUninit<f32>]) {
    if selected_target!().supports_feature_str("fma") {
        gelu_rows::<true>(x, bias, out)
    } else {
        gelu_rows::<false>(x, bias, out)
    }
}

/// [`gelu_chunk`] in place (same targets).
#[multiversion(targets("x86_64+avx512f", "x86_64+avx2+fma"))]
fn gelu_chunk_in_place(x: &mut [f32], bias: &[f32]) {
    if selected_target!().supports_feature_str("fma") {
        gelu_rows_in_place::<true>(x, bias)
    } else {
        gelu_rows_in_place::<false>(x, bias)
    }
}

/// GELU's backward of whole rows (same targets).
#[multiversion(targets("x86_64+avx512f", "x86_64+avx2+fma"))]
fn backward_chunk(
    x: &[f32],
    bias: &[f32],
    g: &[f32],
    out: &mut [MaybeUninit<f32>],
    sums: &mut [f32],
) {
    if selected_target!().supports_feature_str("fma") {
        gelu_backward_rows::<true>(x, bias, g, out, sums)
    } else {
        gelu_backward_rows::<false>(x, bias, g, out, sums)
    }
}

impl GeluOps for Flex {
    fn gelu_erf(x: FloatTensor<Flex>, bias: FloatTensor<Flex>) -> FloatTensor<Flex> {
        if !fits_bias_rows(&x, &bias) {
            return Flex::gelu(add_bias_row::<Flex>(x, bias));
        }
        let (mut x, bias) = (contiguous(x), contiguous(bias));
        let b = bias.as_slice::<f32>().expect("contiguous f32");
        let chunk = rows_chunk(b.len());
        // Inference owns the product's output (autodiff keeps its own
        // reference for the backward): overwrite it instead of streaming
        // it into a new buffer.
        if update_in_place(&mut x, chunk, [], |[], run| gelu_chunk_in_place(run, b)) {
            return x;
        }
        let src = x.as_slice::<f32>().expect("contiguous f32");
        // SAFETY: the runs hold whole rows, and `gelu_chunk` writes every
        // element of its output run.
        unsafe { filled_by_chunks(x.shape(), chunk, [src], |[s], o| gelu_chunk(s, b, o)) }
    }

    fn gelu_erf_backward(
        x: FloatTensor<Flex>,
        bias: FloatTensor<Flex>,
        grad: FloatTensor<Flex>,
    ) -> (FloatTensor<Flex>, FloatTensor<Flex>) {
        if !fits_bias_rows(&x, &bias) || grad.dtype() != DType::F32 || grad.shape() != x.shape() {
            let dx = Flex::gelu_backward(add_bias_row::<Flex>(x, bias), grad);
            return (dx.clone(), bias_row_grad::<Flex>(dx));
        }
        let (x, bias, grad) = (contiguous(x), contiguous(bias), contiguous(grad));
        let xs = x.as_slice::<f32>().expect("contiguous f32");
        let b = bias.as_slice::<f32>().expect("contiguous f32");
        let gs = grad.as_slice::<f32>().expect("contiguous f32");
        // SAFETY: as in `gelu_erf`. Each run's column sums come back in run
        // order and are added in that order (thread-count independent).
        let (dx, partials) = unsafe {
            filled_by_chunks_with(x.shape(), rows_chunk(b.len()), [xs, gs], |[s, g], o| {
                let mut sums = vec![0.0f32; b.len()];
                backward_chunk(s, b, g, o, &mut sums);
                sums
            })
        };
        let mut d_bias = vec![0.0f32; b.len()];
        add_in_order(&mut d_bias, partials.iter().map(Vec::as_slice));
        let d_bias = FloatTensor::<Flex>::from_data(TensorData::new(d_bias, [b.len()]));
        (dx, d_bias)
    }
}

#[derive(Debug)]
struct GeluBackward;

impl<B: Backend + GeluOps> Backward<B, 2> for GeluBackward {
    /// Checkpoints of `x` and `bias`.
    type State = (NodeId, NodeId);

    fn backward(
        self,
        ops: Ops<Self::State, 2>,
        grads: &mut Gradients,
        checkpointer: &mut Checkpointer,
    ) {
        let grad = grads.consume::<B>(&ops.node);
        let x = checkpointer.retrieve_node_output(ops.state.0);
        let bias = checkpointer.retrieve_node_output(ops.state.1);
        let (dx, d_bias) = B::gelu_erf_backward(x, bias, grad);
        let [node_x, node_bias] = ops.parents;
        if let Some(node) = node_bias {
            grads.register::<B>(node.id, d_bias);
        }
        if let Some(node) = node_x {
            grads.register::<B>(node.id, dx);
        }
    }
}

impl<B: Backend + GeluOps, C: CheckpointStrategy> GeluOps for Autodiff<B, C> {
    fn gelu_erf(x: FloatTensor<Self>, bias: FloatTensor<Self>) -> FloatTensor<Self> {
        match GeluBackward
            .prepare::<C>([x.node(), bias.node()])
            .compute_bound()
            .stateful()
        {
            OpsKind::Tracked(mut prep) => {
                let state = (prep.checkpoint(&x), prep.checkpoint(&bias));
                prep.finish(
                    state,
                    B::gelu_erf(x.primitive().clone(), bias.primitive().clone()),
                )
            }
            OpsKind::UnTracked(prep) => {
                prep.finish(B::gelu_erf(x.into_primitive(), bias.into_primitive()))
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::Distribution;

    type Forward = fn(&[f32], &[f32], &mut [MaybeUninit<f32>]);
    type Backward = fn(&[f32], &[f32], &[f32], &mut [MaybeUninit<f32>], &mut [f32]);

    fn reference(x: f64) -> (f64, f64) {
        let erf = libm_erf(x / std::f64::consts::SQRT_2);
        let cdf = 0.5 * (1.0 + erf);
        let pdf = (-0.5 * x * x).exp() / (2.0 * std::f64::consts::PI).sqrt();
        (x * cdf, cdf + x * pdf)
    }

    /// erf in f64 by its Taylor series (|x| <= 3) or continued-fraction tail.
    fn libm_erf(x: f64) -> f64 {
        let a = x.abs();
        let v = if a < 3.0 {
            let mut sum = 0.0;
            let mut term = a;
            let mut n = 0.0;
            while term.abs() > 1e-17 {
                sum += term / (2.0 * n + 1.0);
                n += 1.0;
                term *= -a * a / n;
            }
            sum * 2.0 / std::f64::consts::PI.sqrt()
        } else {
            // erfc(a) ~ exp(-a^2) / (a sqrt(pi)) * (1 - 1/(2a^2) + 3/(4a^4) - ...)
            let s = 1.0 - 1.0 / (2.0 * a * a) + 3.0 / (4.0 * a.powi(4)) - 15.0 / (8.0 * a.powi(6));
            1.0 - (-a * a).exp() / (a * std::f64::consts::PI.sqrt()) * s
        };
        v.copysign(x)
    }

    #[test]
    fn forward_erf_is_within_its_bound_odd_and_exact_in_the_tails() {
        for (name, erf) in [
            ("fma", erf_of_scaled::<true> as fn(f32) -> f32),
            ("no fma", erf_of_scaled::<false>),
        ] {
            let mut worst = 0f64;
            // x = 0 .. 12, so a = x / sqrt 2 runs past ERF_ONE_FROM.
            for i in 0..=200_000 {
                let x = i as f32 * 6e-5;
                let want = libm_erf(x as f64 / std::f64::consts::SQRT_2);
                worst = worst.max((erf(x) as f64 - want).abs());
                assert_eq!(erf(-x), -erf(x), "{name}: erf is odd at {x}");
            }
            // bench/reference/erf_fit.py: 4.0e-7 unfused; FMA rounds less.
            assert!(worst < 5e-7, "{name}: max |erf error| {worst:e}");
        }
        // erf is exactly +-1 beyond the fit, so GELU is exactly v or 0.
        for v in [5.6f32, 20.0, 1e4, f32::MAX] {
            assert_eq!(gelu_of::<true>(v), v);
            assert_eq!(gelu_of::<true>(-v), 0.0);
            assert_eq!(gelu_of::<false>(-v), 0.0);
        }
    }

    #[test]
    fn fast_gelu_and_its_derivative_match_the_exact_formula() {
        // One row of 4001 values and a bias row that shifts them by up to
        // +-0.3 (the kernels see x + bias).
        let bias: Vec<f32> = (0..4001).map(|j| (j % 7) as f32 * 0.1 - 0.3).collect();
        let xs: Vec<f32> = (-2000..=2000).map(|i| i as f32 * 0.006).collect();
        // The dispatching kernels (this CPU's clone) and both formulas,
        // with and without fused multiply-adds, whatever this CPU has.
        let variants: [(&str, Forward, Backward); 3] = [
            ("dispatched", gelu_chunk, backward_chunk),
            ("fma", gelu_rows::<true>, gelu_backward_rows::<true>),
            ("no fma", gelu_rows::<false>, gelu_backward_rows::<false>),
        ];
        for (name, forward, backward) in variants {
            check_against_exact_formula(name, forward, backward, &xs, &bias);
        }
    }

    fn check_against_exact_formula(
        name: &str,
        forward: Forward,
        backward: Backward,
        xs: &[f32],
        bias: &[f32],
    ) {
        let mut y = vec![MaybeUninit::new(0f32); xs.len()];
        forward(xs, bias, &mut y);
        // The backward over two rows, the same inputs with output
        // gradients 1 and 2: row 0 is gelu', and the sums it returns are
        // row 0 + row 1, added in row order.
        let two_rows: Vec<f32> = xs.iter().chain(xs).copied().collect();
        let g: Vec<f32> = (0..2 * xs.len())
            .map(|i| if i < xs.len() { 1.0 } else { 2.0 })
            .collect();
        let mut dy = vec![MaybeUninit::new(0f32); 2 * xs.len()];
        let mut sums = vec![0f32; xs.len()];
        backward(&two_rows, bias, &g, &mut dy, &mut sums);
        // SAFETY: initialised above (and overwritten by the kernels).
        let (y, dy) = unsafe {
            (
                y.iter().map(|v| v.assume_init()).collect::<Vec<f32>>(),
                dy.iter().map(|v| v.assume_init()).collect::<Vec<f32>>(),
            )
        };
        let (row0, row1) = dy.split_at(xs.len());
        for ((&s, &a), &b) in sums.iter().zip(row0).zip(row1) {
            assert_eq!(s, a + b, "{name}: bias-gradient sum");
            assert_eq!(b, 2.0 * a, "{name}: the gradient scales");
        }
        for (((&x, &b), &v), &d) in xs.iter().zip(bias).zip(&y).zip(row0) {
            let x = x + b;
            let (want, dwant) = reference(x as f64);
            assert!(
                (v as f64 - want).abs() < 5e-6,
                "{name}: gelu({x}) = {v}, want {want}"
            );
            assert!(
                (d as f64 - dwant).abs() < 5e-6,
                "{name}: gelu'({x}) = {d}, want {dwant}"
            );
        }
    }

    #[test]
    fn flex_path_matches_burn_gelu_forward_and_backward() {
        let device = Device::flex().autodiff();
        let x = Tensor::<3>::random([3, 70, 130], Distribution::Normal(0.0, 2.0), &device)
            .require_grad();
        let bias =
            Tensor::<1>::random([130], Distribution::Normal(0.0, 1.0), &device).require_grad();
        let ours = gelu(x.clone(), Some(bias.clone()));
        let theirs = burn::tensor::activation::gelu(x.clone() + bias.clone().reshape([1, 1, 130]));
        let diff: f32 = (ours.clone() - theirs.clone())
            .abs()
            .max()
            .into_scalar::<f32>();
        assert!(diff < 1e-5, "forward differs by {diff}");
        let w = Tensor::<3>::random([3, 70, 130], Distribution::Normal(0.0, 1.0), &device);
        let g1 = (ours * w.clone()).sum().backward();
        let g2 = (theirs * w).sum().backward();
        let diff: f32 = (x.grad(&g1).expect("grad") - x.grad(&g2).expect("grad"))
            .abs()
            .max()
            .into_scalar::<f32>();
        assert!(diff < 1e-5, "x gradient differs by {diff}");
        let diff: f32 = (bias.grad(&g1).expect("grad") - bias.grad(&g2).expect("grad"))
            .abs()
            .max()
            .into_scalar::<f32>();
        assert!(diff < 1e-3, "bias gradient differs by {diff}");
        // Without a bias: plain GELU.
        let plain = gelu(x.clone().detach(), None);
        let want = burn::tensor::activation::gelu(x.detach());
        let diff: f32 = (plain - want).abs().max().into_scalar::<f32>();
        assert!(diff < 1e-5, "unbiased forward differs by {diff}");
    }

    #[test]
    fn inference_gelu_overwrites_only_a_tensor_it_owns() {
        // Plain flex: a tensor passed by value with no other reference is
        // overwritten in place; one still referenced elsewhere is not.
        let device = Device::flex();
        let values: Vec<f32> = (0..3 * 70 * 130)
            .map(|i| (i % 97) as f32 / 16.0 - 3.0)
            .collect();
        let make =
            || Tensor::<3>::from_data(TensorData::new(values.clone(), [3, 70, 130]), &device);
        let bias = Tensor::<1>::random([130], Distribution::Normal(0.0, 1.0), &device);
        let want = burn::tensor::activation::gelu(make() + bias.clone().reshape([1, 1, 130]));
        let owned = gelu(make(), Some(bias.clone()));
        let diff: f32 = (owned - want.clone()).abs().max().into_scalar::<f32>();
        assert!(diff < 1e-5, "in-place forward differs by {diff}");
        let shared = make();
        let out = gelu(shared.clone(), Some(bias));
        let diff: f32 = (out - want).abs().max().into_scalar::<f32>();
        assert!(diff < 1e-5, "forward of a shared input differs by {diff}");
        assert_eq!(shared.into_data().try_to_vec::<f32>().unwrap(), values);
    }
}
