//! Exact (erf) GELU with a fast CPU kernel, through burn's backend extension.
//!
//! burn's flex backend evaluates GELU one element at a time with libm's
//! scalar `erff` on one thread: 12.8 ms for the 1.6M activations of one
//! semapp2-tiny MLP, against 0.6 ms in PyTorch, and it is the largest single
//! cost after the matrix products (docs/performance.md). On flex this module
//! evaluates `0.5 x (1 + erf(x / sqrt 2))` with the Abramowitz-Stegun 7.1.26
//! rational approximation of erf (absolute error below 1.5e-7, the same
//! formula as PyTorch's vectorised CPU kernel) in loops the compiler
//! vectorises, split over the rayon pool, forward and backward. Every other
//! backend keeps its own `gelu`.

use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{unary, Backward, Ops, OpsKind};
use burn::backend::ops::ActivationOps;
use burn::backend::tensor::FloatTensor;
use burn::backend::{backend_extension, Autodiff, Backend, Dispatch, Flex, TensorMetadata};
use burn::prelude::*;
use burn::tensor::DType;
use multiversion::multiversion;
use rayon::prelude::*;
use std::mem::MaybeUninit;

use super::extension::{contiguous, filled_by};

/// GELU as a backend operation with its own backward.
#[backend_extension(Flex, Autodiff)]
pub trait GeluOps: Backend {
    fn gelu_erf(x: FloatTensor<Self>) -> FloatTensor<Self> {
        Self::gelu(x)
    }

    fn gelu_erf_backward(x: FloatTensor<Self>, grad: FloatTensor<Self>) -> FloatTensor<Self> {
        Self::gelu_backward(x, grad)
    }
}

/// Exact GELU of a tensor on any device (fast path on flex).
pub fn gelu<const D: usize>(x: Tensor<D>) -> Tensor<D> {
    if x.dtype() == DType::F32 && x.device() == Device::flex() {
        Tensor::from_dispatch(<Dispatch as GeluOps>::gelu_erf(x.into_dispatch()))
    } else {
        burn::tensor::activation::gelu(x)
    }
}

const FRAC_1_SQRT_2: f32 = std::f32::consts::FRAC_1_SQRT_2;
/// 1 / sqrt(2 pi)
const INV_SQRT_2PI: f32 = 0.398_942_3;

/// `exp(x)` for `x <= 0` (Cephes' polynomial after range reduction, relative
/// error about 1e-7); flushes to 0 below -87.
#[inline(always)]
pub(crate) fn exp_nonpos(x: f32) -> f32 {
    let x = x.max(-87.0);
    // n = round(x / ln 2) via the 1.5 * 2^23 trick (vectorises without SSE4.1).
    let t = x * std::f32::consts::LOG2_E + 12_582_912.0;
    let n = t - 12_582_912.0;
    let r = x - n * 0.693_359_4 + n * 2.121_944_4e-4;
    let p = ((((1.987_569_1e-4 * r + 1.398_199_9e-3) * r + 8.333_452e-3) * r + 4.166_579_6e-2) * r
        + 1.666_666_5e-1)
        * r
        + 0.5;
    let e = p * r * r + r + 1.0;
    // The low bits of t hold n as an integer: 2^n without a float-to-int
    // conversion (whose saturating semantics would block vectorisation).
    let n_int = t.to_bits().wrapping_sub(0x4B40_0000);
    e * f32::from_bits(n_int.wrapping_add(127) << 23)
}

/// `(erf(x / sqrt 2), exp(-x^2 / 2))`, Abramowitz and Stegun 7.1.26.
#[inline(always)]
fn erf_and_gauss(x: f32) -> (f32, f32) {
    let z = x * FRAC_1_SQRT_2;
    let a = z.abs();
    let t = 1.0 / (1.0 + 0.327_591_1 * a);
    let poly = t
        * (0.254_829_6
            + t * (-0.284_496_74 + t * (1.421_413_8 + t * (-1.453_152 + t * 1.061_405_4))));
    let g = exp_nonpos(-a * a);
    ((1.0 - poly * g).copysign(z), g)
}

#[inline(always)]
fn gelu_rows(x: &[f32], out: &mut [MaybeUninit<f32>]) {
    for (o, &v) in out.iter_mut().zip(x) {
        let (erf, _) = erf_and_gauss(v);
        o.write(0.5 * v * (1.0 + erf));
    }
}

#[inline(always)]
fn gelu_backward_rows(x: &[f32], grad: &[f32], out: &mut [MaybeUninit<f32>]) {
    for ((o, &v), &g) in out.iter_mut().zip(x).zip(grad) {
        let (erf, gauss) = erf_and_gauss(v);
        o.write(g * (0.5 * (1.0 + erf) + v * INV_SQRT_2PI * gauss));
    }
}

/// GELU of a chunk, compiled for AVX-512 and AVX2 + FMA besides the
/// baseline and picked at run time.
#[multiversion(targets("x86_64+avx512f", "x86_64+avx2+fma"))]
fn gelu_chunk(x: &[f32], out: &mut [MaybeUninit<f32>]) {
    gelu_rows(x, out)
}

/// GELU's backward of a chunk (same targets).
#[multiversion(targets("x86_64+avx512f", "x86_64+avx2+fma"))]
fn backward_chunk(x: &[f32], g: &[f32], out: &mut [MaybeUninit<f32>]) {
    gelu_backward_rows(x, g, out)
}

const CHUNK: usize = 1 << 14;

impl GeluOps for Flex {
    fn gelu_erf(x: FloatTensor<Flex>) -> FloatTensor<Flex> {
        if x.dtype() != DType::F32 {
            return Flex::gelu(x);
        }
        let x = contiguous(x);
        let src = x.as_slice::<f32>().expect("contiguous f32");
        // SAFETY: the chunks of the output and of the input correspond one
        // to one and `gelu_chunk` writes every element of its output chunk.
        unsafe {
            filled_by(x.shape(), |out| {
                out.par_chunks_mut(CHUNK)
                    .zip(src.par_chunks(CHUNK))
                    .for_each(|(o, s)| gelu_chunk(s, o))
            })
        }
    }

    fn gelu_erf_backward(x: FloatTensor<Flex>, grad: FloatTensor<Flex>) -> FloatTensor<Flex> {
        if x.dtype() != DType::F32 || grad.dtype() != DType::F32 || x.shape() != grad.shape() {
            return Flex::gelu_backward(x, grad);
        }
        let (x, grad) = (contiguous(x), contiguous(grad));
        let xs = x.as_slice::<f32>().expect("contiguous f32");
        let gs = grad.as_slice::<f32>().expect("contiguous f32");
        // SAFETY: as in `gelu_erf`.
        unsafe {
            filled_by(x.shape(), |out| {
                out.par_chunks_mut(CHUNK)
                    .zip(xs.par_chunks(CHUNK).zip(gs.par_chunks(CHUNK)))
                    .for_each(|(o, (s, g))| backward_chunk(s, g, o))
            })
        }
    }
}

#[derive(Debug)]
struct GeluBackward;

impl<B: Backend + GeluOps> Backward<B, 1> for GeluBackward {
    type State = burn::backend::autodiff::NodeId;

    fn backward(
        self,
        ops: Ops<Self::State, 1>,
        grads: &mut Gradients,
        checkpointer: &mut Checkpointer,
    ) {
        let input = checkpointer.retrieve_node_output(ops.state);
        unary::<B, _>(ops.parents, ops.node, grads, |grad| {
            B::gelu_erf_backward(input, grad)
        });
    }
}

impl<B: Backend + GeluOps, C: CheckpointStrategy> GeluOps for Autodiff<B, C> {
    fn gelu_erf(x: FloatTensor<Self>) -> FloatTensor<Self> {
        match GeluBackward
            .prepare::<C>([x.node()])
            .compute_bound()
            .stateful()
        {
            OpsKind::Tracked(mut prep) => {
                let state = prep.checkpoint(&x);
                prep.finish(state, B::gelu_erf(x.primitive().clone()))
            }
            OpsKind::UnTracked(prep) => prep.finish(B::gelu_erf(x.into_primitive())),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::Distribution;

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
    fn fast_gelu_and_its_derivative_match_the_exact_formula() {
        let xs: Vec<f32> = (-2000..=2000).map(|i| i as f32 * 0.006).collect();
        let mut y = vec![MaybeUninit::new(0f32); xs.len()];
        let g = vec![1f32; xs.len()];
        let mut dy = vec![MaybeUninit::new(0f32); xs.len()];
        gelu_chunk(&xs, &mut y);
        backward_chunk(&xs, &g, &mut dy);
        // SAFETY: initialised above (and overwritten by the kernels).
        let (y, dy) = unsafe {
            (
                y.iter().map(|v| v.assume_init()).collect::<Vec<f32>>(),
                dy.iter().map(|v| v.assume_init()).collect::<Vec<f32>>(),
            )
        };
        for ((&x, &v), &d) in xs.iter().zip(&y).zip(&dy) {
            let (want, dwant) = reference(x as f64);
            assert!(
                (v as f64 - want).abs() < 5e-6,
                "gelu({x}) = {v}, want {want}"
            );
            assert!(
                (d as f64 - dwant).abs() < 5e-6,
                "gelu'({x}) = {d}, want {dwant}"
            );
        }
    }

    #[test]
    fn flex_path_matches_burn_gelu_forward_and_backward() {
        let device = Device::flex().autodiff();
        let x = Tensor::<3>::random([3, 70, 130], Distribution::Normal(0.0, 2.0), &device)
            .require_grad();
        let ours = gelu(x.clone());
        let theirs = burn::tensor::activation::gelu(x.clone());
        let diff: f32 = (ours.clone() - theirs.clone())
            .abs()
            .max()
            .into_scalar::<f32>();
        assert!(diff < 1e-5, "forward differs by {diff}");
        let w = Tensor::<3>::random([3, 70, 130], Distribution::Normal(0.0, 1.0), &device);
        let g1 = (ours * w.clone()).sum().backward();
        let g2 = (theirs * w).sum().backward();
        let d1 = x.grad(&g1).expect("grad");
        let d2 = x.grad(&g2).expect("grad");
        let diff: f32 = (d1 - d2).abs().max().into_scalar::<f32>();
        assert!(diff < 1e-5, "gradient differs by {diff}");
    }
}
