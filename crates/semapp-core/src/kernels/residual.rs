//! The residual connection with the sublayer's output bias, `x + y + bias`,
//! as one pass, through burn's backend extension.
//!
//! A Transformer block ends each sublayer (attention's `proj`, the MLP's
//! `fc2`) with a `linear` whose bias add is a pass of its own over the
//! activation, followed by the residual add, another pass. On flex this op
//! takes the product without its bias and does both in one pass over rows
//! split across the rayon pool; the backward is burn's (the output's
//! gradient for `x` and `y`, its row sum for the bias). Every other backend
//! keeps the two adds.

use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops};
use burn::backend::tensor::FloatTensor;
use burn::backend::{backend_extension, Autodiff, Backend, Dispatch, Flex, TensorMetadata};
use burn::prelude::*;
use burn::tensor::DType;
use multiversion::multiversion;
use std::mem::MaybeUninit;

use super::extension::{
    add_bias_row, backward3, bias_row_grad, contiguous, filled_by_chunks, fits_bias_rows,
    rows_chunk, update_in_place,
};

/// `x + y + bias`, `x` and `y` of one shape `[..., d]`, `bias` `[d]`
/// broadcast over the rows, as a backend operation with its own backward.
#[backend_extension(Flex, Autodiff)]
pub trait ResidualOps: Backend {
    fn residual_add(
        x: FloatTensor<Self>,
        y: FloatTensor<Self>,
        bias: FloatTensor<Self>,
    ) -> FloatTensor<Self> {
        by_primitives::<Self>(x, y, bias)
    }
}

/// [`ResidualOps::residual_add`] from burn's primitive ops.
fn by_primitives<B: Backend>(
    x: FloatTensor<B>,
    y: FloatTensor<B>,
    bias: FloatTensor<B>,
) -> FloatTensor<B> {
    B::float_add(x, add_bias_row::<B>(y, bias))
}

/// `x + y + bias` on any device (one pass on flex), `bias` of the last dim
/// broadcast over the rows.
pub fn residual_add<const D: usize>(x: Tensor<D>, y: Tensor<D>, bias: Tensor<1>) -> Tensor<D> {
    if y.dtype() == DType::F32 && y.device() == Device::flex() {
        Tensor::from_dispatch(<Dispatch as ResidualOps>::residual_add(
            x.into_dispatch(),
            y.into_dispatch(),
            bias.into_dispatch(),
        ))
    } else {
        let mut dims = [1; D];
        dims[D - 1] = bias.dims()[0];
        x + (y + bias.reshape(dims))
    }
}

/// `out = x + y + bias` for rows of `bias.len()` values, compiled for
/// AVX-512 and AVX2 + FMA besides the baseline and picked at run time.
#[multiversion(targets("x86_64+avx512f", "x86_64+avx2+fma"))]
fn add_rows(x: &[f32], y: &[f32], bias: &[f32], out: &mut [MaybeUninit<f32>]) {
    let d = bias.len();
    for ((o, x), y) in out
        .chunks_exact_mut(d)
        .zip(x.chunks_exact(d))
        .zip(y.chunks_exact(d))
    {
        for (((o, &a), &b), &c) in o.iter_mut().zip(x).zip(y).zip(bias) {
            o.write(a + (b + c));
        }
    }
}

/// `y = x + y + bias` in place, for rows of `bias.len()` values (the same
/// arithmetic as [`add_rows`]).
#[multiversion(targets("x86_64+avx512f", "x86_64+avx2+fma"))]
fn add_rows_in_place(y: &mut [f32], x: &[f32], bias: &[f32]) {
    let d = bias.len();
    for (y, x) in y.chunks_exact_mut(d).zip(x.chunks_exact(d)) {
        for ((y, &a), &c) in y.iter_mut().zip(x).zip(bias) {
            *y = a + (*y + c);
        }
    }
}

impl ResidualOps for Flex {
    fn residual_add(
        x: FloatTensor<Flex>,
        y: FloatTensor<Flex>,
        bias: FloatTensor<Flex>,
    ) -> FloatTensor<Flex> {
        let s = y.shape();
        if !fits_bias_rows(&y, &bias) || x.dtype() != DType::F32 || x.shape() != s {
            return by_primitives::<Flex>(x, y, bias);
        }
        let (x, mut y, bias) = (contiguous(x), contiguous(y), contiguous(bias));
        let xs = x.as_slice::<f32>().expect("contiguous f32");
        let bs = bias.as_slice::<f32>().expect("contiguous f32");
        let chunk = rows_chunk(bs.len());
        // `y` is the sublayer's product, used only here: autodiff keeps a
        // product's inputs, not its output, and this op's backward needs
        // neither, so it is overwritten in training too unless shared.
        if update_in_place(&mut y, chunk, [xs], |[a], run| {
            add_rows_in_place(run, a, bs)
        }) {
            return y;
        }
        let ys = y.as_slice::<f32>().expect("contiguous f32");
        // SAFETY: the runs hold whole rows, and `add_rows` writes every
        // element of its run.
        unsafe { filled_by_chunks(s, chunk, [xs, ys], |[a, b], o| add_rows(a, b, bs, o)) }
    }
}

#[derive(Debug)]
struct ResidualBackward;

impl<B: Backend + ResidualOps> Backward<B, 3> for ResidualBackward {
    type State = ();

    fn backward(
        self,
        ops: Ops<Self::State, 3>,
        grads: &mut Gradients,
        _checkpointer: &mut Checkpointer,
    ) {
        backward3::<B, _>(ops, grads, |(), grad| {
            let db = bias_row_grad::<B>(grad.clone());
            [grad.clone(), grad, db]
        });
    }
}

impl<B: Backend + ResidualOps, C: CheckpointStrategy> ResidualOps for Autodiff<B, C> {
    fn residual_add(
        x: FloatTensor<Self>,
        y: FloatTensor<Self>,
        bias: FloatTensor<Self>,
    ) -> FloatTensor<Self> {
        let nodes = [x.node(), y.node(), bias.node()];
        ResidualBackward
            .prepare::<C>(nodes)
            .compute_bound()
            .stateless(B::residual_add(
                x.into_primitive(),
                y.into_primitive(),
                bias.into_primitive(),
            ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::Distribution;

    #[test]
    fn fused_residual_matches_the_two_adds_forward_and_backward() {
        let device = Device::flex().autodiff();
        // 70 rows of 130: chunks of whole rows, a row length that is not a
        // multiple of the SIMD width.
        let random = |shape: [usize; 3]| {
            Tensor::<3>::random(shape, Distribution::Normal(0.0, 1.0), &device).require_grad()
        };
        let (x, y) = (random([2, 35, 130]), random([2, 35, 130]));
        let bias =
            Tensor::<1>::random([130], Distribution::Normal(0.0, 1.0), &device).require_grad();
        let ours = residual_add(x.clone(), y.clone(), bias.clone());
        let theirs = x.clone() + (y.clone() + bias.clone().reshape([1, 1, 130]));
        let diff: f32 = (ours.clone() - theirs.clone())
            .abs()
            .max()
            .into_scalar::<f32>();
        assert!(diff < 1e-6, "forward differs by {diff}");
        let w = Tensor::<3>::random([2, 35, 130], Distribution::Normal(0.0, 1.0), &device);
        let g1 = (ours * w.clone()).sum().backward();
        let g2 = (theirs * w).sum().backward();
        for (name, a, b) in [
            ("x", x.grad(&g1), x.grad(&g2)),
            ("y", y.grad(&g1), y.grad(&g2)),
        ] {
            let diff: f32 = (a.expect("grad") - b.expect("grad"))
                .abs()
                .max()
                .into_scalar::<f32>();
            assert!(diff < 1e-6, "{name} gradient differs by {diff}");
        }
        let diff: f32 = (bias.grad(&g1).expect("grad") - bias.grad(&g2).expect("grad"))
            .abs()
            .max()
            .into_scalar::<f32>();
        assert!(diff < 1e-4, "bias gradient differs by {diff}");
    }

    #[test]
    fn inference_residual_overwrites_only_a_sublayer_output_it_owns() {
        // (1, 2) + (10, 20) + (100, 200) = (111, 222), per row; in place
        // when `y` has no other reference, into a new buffer when it has.
        let device = Device::flex();
        let x = Tensor::<2>::from_floats([[1.0, 2.0], [3.0, 4.0]], &device);
        let y = || Tensor::<2>::from_floats([[10.0, 20.0], [30.0, 40.0]], &device);
        let bias = Tensor::<1>::from_floats([100.0, 200.0], &device);
        let want = vec![111.0, 222.0, 133.0, 244.0];
        let owned = residual_add(x.clone(), y(), bias.clone());
        assert_eq!(owned.into_data().try_to_vec::<f32>().unwrap(), want);
        let shared = y();
        let out = residual_add(x, shared.clone(), bias);
        assert_eq!(out.into_data().try_to_vec::<f32>().unwrap(), want);
        assert_eq!(
            shared.into_data().try_to_vec::<f32>().unwrap(),
            vec![10.0, 20.0, 30.0, 40.0]
        );
    }
}
