//! Helpers shared by the backend extensions (`gelu`, `layer_norm`,
//! `attention`): buffers and sums for their flex kernels, and the
//! bookkeeping of their autodiff steps.

use std::mem::MaybeUninit;

use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::Ops;
use burn::backend::tensor::FloatTensor;
use burn::backend::{Backend, Flex, TensorMetadata};
use burn::tensor::{DType, Shape, TensorData};
use rayon::prelude::*;

/// The body of a three-input op's backward step: takes the output's
/// gradient, lets `input_grads` turn it (with the step's state) into the
/// gradients of the three inputs, in parent order, and registers those of
/// the inputs that are tracked.
pub(crate) fn backward3<B: Backend, S>(
    ops: Ops<S, 3>,
    grads: &mut Gradients,
    input_grads: impl FnOnce(S, FloatTensor<B>) -> [FloatTensor<B>; 3],
) {
    let grad = grads.consume::<B>(&ops.node);
    let values = input_grads(ops.state, grad);
    for (node, g) in ops.parents.into_iter().zip(values) {
        if let Some(node) = node {
            grads.register::<B>(node.id, g);
        }
    }
}

/// `x + bias`, `bias` (`[d]`) broadcast over the rows of `x` (`[..., d]`).
pub(crate) fn add_bias_row<B: Backend>(x: FloatTensor<B>, bias: FloatTensor<B>) -> FloatTensor<B> {
    let rank = x.shape().num_dims();
    let mut dims = vec![1; rank];
    dims[rank - 1] = bias.shape()[0];
    B::float_add(x, B::float_reshape(bias, Shape::from(dims)))
}

/// The gradient of a bias row broadcast over `grad`'s rows: `grad`
/// (`[..., d]`) summed over every row, `[d]`.
pub(crate) fn bias_row_grad<B: Backend>(grad: FloatTensor<B>) -> FloatTensor<B> {
    let s = grad.shape();
    let d = s[s.num_dims() - 1];
    let rows = B::float_reshape(grad, Shape::new([s.num_elements() / d, d]));
    B::float_reshape(B::float_sum_dim(rows, 0), Shape::new([d]))
}

/// Whether an f32 kernel over rows applies: f32 `x` whose rows have the
/// length of the f32 `[d]` `bias`, d > 0.
pub(crate) fn fits_bias_rows(x: &FloatTensor<Flex>, bias: &FloatTensor<Flex>) -> bool {
    let (s, b) = (x.shape(), bias.shape());
    x.dtype() == DType::F32
        && bias.dtype() == DType::F32
        && b.num_dims() == 1
        && s.num_dims() >= 1
        && b[0] == s[s.num_dims() - 1]
        && b[0] > 0
}

/// Elements per task of a kernel over rows of `d` values: whole rows,
/// about 16 Ki values.
pub(crate) fn rows_chunk(d: usize) -> usize {
    (1usize << 14).div_ceil(d).max(1) * d
}

/// `t` itself if its f32 values are one contiguous run from offset 0, else
/// a contiguous copy.
pub(crate) fn contiguous(t: FloatTensor<Flex>) -> FloatTensor<Flex> {
    if t.as_slice::<f32>().is_some() {
        t
    } else {
        t.to_contiguous()
    }
}

/// A new f32 tensor of `shape` whose values `fill` writes, without zeroing
/// the buffer first (flex's `empty` zero-fills, a `memset` of every output
/// that the kernel then overwrites).
///
/// # Safety
/// `fill` must initialise every element of the slice it is given.
pub(crate) unsafe fn filled_by(
    shape: Shape,
    fill: impl FnOnce(&mut [MaybeUninit<f32>]),
) -> FloatTensor<Flex> {
    let n = shape.num_elements();
    let mut values: Vec<f32> = Vec::with_capacity(n);
    fill(&mut values.spare_capacity_mut()[..n]);
    // SAFETY: `fill` initialised the first n elements (the caller's contract).
    unsafe { assume_filled(values, shape) }
}

/// A new f32 tensor of `shape` written chunk by chunk on the rayon pool:
/// `kernel(inputs, out)` gets each `chunk`-element run of the output (the
/// last one shorter) with the same runs of every input, which must hold at
/// least as many values as the output.
///
/// # Safety
/// `kernel` must initialise every element of the output run it is given.
pub(crate) unsafe fn filled_by_chunks<const N: usize>(
    shape: Shape,
    chunk: usize,
    inputs: [&[f32]; N],
    kernel: impl Fn([&[f32]; N], &mut [MaybeUninit<f32>]) + Sync,
) -> FloatTensor<Flex> {
    // SAFETY: the caller's contract.
    unsafe { filled_by_chunks_with(shape, chunk, inputs, kernel).0 }
}

/// [`filled_by_chunks`] whose kernel also returns a value per chunk (a
/// partial sum, say): the tensor, and the values in chunk order, which
/// does not depend on which thread ran which chunk.
///
/// # Safety
/// As [`filled_by_chunks`].
pub(crate) unsafe fn filled_by_chunks_with<const N: usize, R: Send>(
    shape: Shape,
    chunk: usize,
    inputs: [&[f32]; N],
    kernel: impl Fn([&[f32]; N], &mut [MaybeUninit<f32>]) -> R + Sync,
) -> (FloatTensor<Flex>, Vec<R>) {
    let mut values = Vec::new();
    // SAFETY: every run of the output goes to `kernel`, which initialises
    // it (the caller's contract).
    let tensor = unsafe {
        filled_by(shape, |out| {
            values = out
                .par_chunks_mut(chunk)
                .enumerate()
                .map(|(i, o)| kernel(inputs.map(|s| &s[i * chunk..i * chunk + o.len()]), o))
                .collect();
        })
    };
    (tensor, values)
}

/// Runs `kernel` over `t`'s values in place, `chunk` elements at a time on
/// the rayon pool (the last run shorter), with the same runs of every input,
/// if `t` is the only reference to its buffer and holds exactly its
/// elements from offset 0; else leaves `t` alone and returns false. The
/// inputs must hold at least as many values as `t`.
pub(crate) fn update_in_place<const N: usize>(
    t: &mut FloatTensor<Flex>,
    chunk: usize,
    inputs: [&[f32]; N],
    kernel: impl Fn([&[f32]; N], &mut [f32]) + Sync,
) -> bool {
    let whole = t
        .as_slice::<f32>()
        .is_some_and(|s| std::mem::size_of_val(s) == t.bytes().len());
    if !whole {
        return false;
    }
    let Some(values) = t.try_storage_mut::<f32>() else {
        return false;
    };
    values
        .par_chunks_mut(chunk)
        .enumerate()
        .for_each(|(i, run)| kernel(inputs.map(|s| &s[i * chunk..i * chunk + run.len()]), run));
    true
}

/// `acc += part` for each part, in order (per-chunk partial sums of a
/// parameter's gradient added in a fixed order).
pub(crate) fn add_in_order<'a>(acc: &mut [f32], parts: impl IntoIterator<Item = &'a [f32]>) {
    for part in parts {
        for (a, v) in acc.iter_mut().zip(part) {
            *a += v;
        }
    }
}

/// `values` as a tensor of `shape`, after a kernel wrote its first
/// `shape.num_elements()` elements through `spare_capacity_mut`.
///
/// # Safety
/// Those elements must all have been initialised, and `values` must have
/// been empty with at least that capacity.
pub(crate) unsafe fn assume_filled(mut values: Vec<f32>, shape: Shape) -> FloatTensor<Flex> {
    let n = shape.num_elements();
    debug_assert!(values.is_empty() && values.capacity() >= n);
    // SAFETY: the caller's contract.
    unsafe { values.set_len(n) };
    FloatTensor::<Flex>::from_data(TensorData::new(values, shape))
}

/// Lanes of the explicit accumulators below: a float sum in a fixed lane
/// order, which the compiler keeps in vector registers (a plain `sum()` is
/// one sequential dependency chain, since float addition does not
/// reassociate).
pub(crate) const LANES: usize = 16;

/// `sum_i f(a_i, b_i)` with [`LANES`] accumulators.
#[inline(always)]
pub(crate) fn lane_sum2(a: &[f32], b: &[f32], f: impl Fn(f32, f32) -> f32) -> f32 {
    debug_assert_eq!(a.len(), b.len());
    let mut acc = [0.0f32; LANES];
    let (ca, cb) = (a.chunks_exact(LANES), b.chunks_exact(LANES));
    let tail: f32 = ca
        .remainder()
        .iter()
        .zip(cb.remainder())
        .map(|(&x, &y)| f(x, y))
        .sum();
    for (x, y) in ca.zip(cb) {
        for ((s, &p), &q) in acc.iter_mut().zip(x).zip(y) {
            *s += f(p, q);
        }
    }
    acc.iter().sum::<f32>() + tail
}

/// `sum_i f(a_i, b_i, c_i)` with [`LANES`] accumulators.
#[inline(always)]
pub(crate) fn lane_sum3(a: &[f32], b: &[f32], c: &[f32], f: impl Fn(f32, f32, f32) -> f32) -> f32 {
    debug_assert!(a.len() == b.len() && b.len() == c.len());
    let mut acc = [0.0f32; LANES];
    let (ca, cb, cc) = (
        a.chunks_exact(LANES),
        b.chunks_exact(LANES),
        c.chunks_exact(LANES),
    );
    let tail: f32 = ca
        .remainder()
        .iter()
        .zip(cb.remainder())
        .zip(cc.remainder())
        .map(|((&x, &y), &z)| f(x, y, z))
        .sum();
    for ((x, y), z) in ca.zip(cb).zip(cc) {
        for (((s, &p), &q), &r) in acc.iter_mut().zip(x).zip(y).zip(z) {
            *s += f(p, q, r);
        }
    }
    acc.iter().sum::<f32>() + tail
}
