//! Scaled dot-product attention with a fused CPU kernel and its own
//! backward, through burn's backend extension.
//!
//! burn's autodiff records attention as its decomposed pieces (two batched
//! matrix products, the scale, a softmax of max, subtract, exp, sum and
//! divide), each a full pass with its own buffer, and differentiates every
//! piece: 10.1 ms forward + backward for one semapp2-tiny block's
//! `[32, 3, 65, 64]` heads against 7.0 ms in PyTorch (docs/performance.md).
//! On flex this module runs each (sample, head) pair as one task on the rayon
//! pool: `S = Q K^T / sqrt(d)`, the softmax in place, `O = P V`, with the
//! products through `gemm` on the 65 x 65 score matrix, which stays in cache.
//! The backward recomputes `P` rather than storing it. Every other backend
//! keeps burn's `attention`.

use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::autodiff::NodeId;
use burn::backend::ops::ModuleOps;
use burn::backend::tensor::FloatTensor;
use burn::backend::{backend_extension, Autodiff, Backend, Dispatch, Flex, TensorMetadata};
use burn::prelude::*;
use burn::tensor::module::attention as burn_attention;
use burn::tensor::ops::AttentionModuleOptions;
use burn::tensor::DType;
use multiversion::multiversion;
use rayon::prelude::*;
use std::mem::MaybeUninit;

use super::flex_kernels::{assume_filled, contiguous, filled_by, lane_sum2, LANES};

use super::gelu::exp_nonpos;

/// Unmasked scaled dot-product attention over `[batch, heads, tokens,
/// head_dim]` as a backend operation with its own backward.
#[backend_extension(Flex, Autodiff)]
pub trait AttentionOps: Backend {
    fn attention_fused(
        q: FloatTensor<Self>,
        k: FloatTensor<Self>,
        v: FloatTensor<Self>,
    ) -> FloatTensor<Self> {
        Self::attention(q, k, v, None, None, AttentionModuleOptions::default())
    }

    /// Gradients with respect to `q`, `k` and `v` of
    /// `sum(grad * attention(q, k, v))`.
    fn attention_fused_backward(
        q: FloatTensor<Self>,
        k: FloatTensor<Self>,
        v: FloatTensor<Self>,
        grad: FloatTensor<Self>,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>) {
        decomposed_backward::<Self>(q, k, v, grad)
    }
}

/// `softmax(q k^T / sqrt(head_dim)) v` on any device; fused on flex.
pub fn attention(q: Tensor<4>, k: Tensor<4>, v: Tensor<4>) -> Tensor<4> {
    if q.dtype() == DType::F32 && q.device() == Device::flex() {
        Tensor::from_dispatch(<Dispatch as AttentionOps>::attention_fused(
            q.into_dispatch(),
            k.into_dispatch(),
            v.into_dispatch(),
        ))
    } else {
        burn_attention(q, k, v, None, None, AttentionModuleOptions::default())
    }
}

/// The same gradients from burn's primitive ops (backends without a kernel).
fn decomposed_backward<B: Backend>(
    q: FloatTensor<B>,
    k: FloatTensor<B>,
    v: FloatTensor<B>,
    grad: FloatTensor<B>,
) -> (FloatTensor<B>, FloatTensor<B>, FloatTensor<B>) {
    let shape = q.shape();
    let scale = 1.0 / (shape[3] as f64).sqrt();
    let t = |x: FloatTensor<B>| B::float_swap_dims(x, 2, 3);
    let s = B::float_mul_scalar(B::float_matmul(q.clone(), t(k.clone())), scale.into());
    let s = B::float_sub(s.clone(), B::float_max_dim(s, 3));
    let e = B::float_exp(s);
    let p = B::float_div(e.clone(), B::float_sum_dim(e, 3));
    let dv = B::float_matmul(t(p.clone()), grad.clone());
    let dp = B::float_matmul(grad, t(v));
    let row = B::float_sum_dim(B::float_mul(p.clone(), dp.clone()), 3);
    let ds = B::float_mul(p, B::float_sub(dp, row));
    let dq = B::float_mul_scalar(B::float_matmul(ds.clone(), k), scale.into());
    let dk = B::float_mul_scalar(B::float_matmul(t(ds), q), scale.into());
    (dq, dk, dv)
}

/// `dst (m x n, row-major) = beta * lhs (m x k) * rhs (k x n)`, operands
/// given by their column and row strides.
///
/// # Safety
/// The pointers must cover the strided extents, `dst` m x n writable
/// elements that do not overlap the operands.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
unsafe fn product(
    m: usize,
    n: usize,
    k: usize,
    dst: *mut f32,
    lhs: *const f32,
    lhs_cs: isize,
    lhs_rs: isize,
    rhs: *const f32,
    rhs_cs: isize,
    rhs_rs: isize,
    beta: f32,
) {
    // SAFETY: the caller's contract; gemm does not read dst (read_dst false).
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst,
            1,
            n as isize,
            false,
            lhs,
            lhs_cs,
            lhs_rs,
            rhs,
            rhs_cs,
            rhs_rs,
            0.0,
            beta,
            false,
            false,
            false,
            gemm::Parallelism::None,
        );
    }
}

/// Maximum of a row.
#[inline(always)]
fn row_max(row: &[f32]) -> f32 {
    let mut acc = [f32::NEG_INFINITY; LANES];
    let mut chunks = row.chunks_exact(LANES);
    for c in &mut chunks {
        for (a, &v) in acc.iter_mut().zip(c) {
            *a = if v > *a { v } else { *a };
        }
    }
    let tail = chunks.remainder().iter();
    acc.iter()
        .chain(tail)
        .fold(f32::NEG_INFINITY, |m, &v| if v > m { v } else { m })
}

/// `P = softmax(q k^T * scale)` for one head, into `p` (`n x n`).
#[inline(always)]
fn probabilities(q: &[f32], k: &[f32], n: usize, d: usize, scale: f32, p: &mut [f32]) {
    debug_assert_eq!(p.len(), n * n);
    // SAFETY: q and k hold n x d row-major values (k^T is k read with
    // column stride d and row stride 1); p holds n x n.
    unsafe {
        product(
            n,
            n,
            d,
            p.as_mut_ptr(),
            q.as_ptr(),
            1,
            d as isize,
            k.as_ptr(),
            d as isize,
            1,
            scale,
        )
    };
    for row in p.chunks_exact_mut(n) {
        let max = row_max(row);
        let mut acc = [0.0f32; LANES];
        let mut chunks = row.chunks_exact_mut(LANES);
        for c in &mut chunks {
            for (s, x) in acc.iter_mut().zip(c.iter_mut()) {
                *x = exp_nonpos(*x - max);
                *s += *x;
            }
        }
        let mut sum = 0.0;
        for x in chunks.into_remainder() {
            *x = exp_nonpos(*x - max);
            sum += *x;
        }
        let inv = 1.0 / (sum + acc.iter().sum::<f32>());
        for x in row.iter_mut() {
            *x *= inv;
        }
    }
}

#[inline(always)]
fn forward_head(q: &[f32], k: &[f32], v: &[f32], n: usize, d: usize, out: &mut [MaybeUninit<f32>]) {
    debug_assert_eq!(out.len(), n * d);
    let mut p = vec![0.0f32; n * n];
    probabilities(q, k, n, d, 1.0 / (d as f32).sqrt(), &mut p);
    // SAFETY: p is n x n and v n x d, row-major; out holds n x d.
    unsafe {
        product(
            n,
            d,
            n,
            out.as_mut_ptr().cast(),
            p.as_ptr(),
            1,
            n as isize,
            v.as_ptr(),
            1,
            d as isize,
            1.0,
        )
    };
}

/// One head's inputs and gradient outputs in the backward pass.
struct Head<'a> {
    q: &'a [f32],
    k: &'a [f32],
    v: &'a [f32],
    grad: &'a [f32],
    dq: &'a mut [MaybeUninit<f32>],
    dk: &'a mut [MaybeUninit<f32>],
    dv: &'a mut [MaybeUninit<f32>],
}

#[inline(always)]
fn backward_head(h: Head<'_>, n: usize, d: usize) {
    let Head {
        q,
        k,
        v,
        grad: g,
        dq,
        dk,
        dv,
    } = h;
    debug_assert!(dq.len() == n * d && dk.len() == n * d && dv.len() == n * d);
    let scale = 1.0 / (d as f32).sqrt();
    let (ni, di) = (n as isize, d as isize);
    let mut p = vec![0.0f32; n * n];
    let mut ds = vec![0.0f32; n * n];
    probabilities(q, k, n, d, scale, &mut p);
    // SAFETY (all products): operands are the row-major n x d head slices
    // and the n x n buffers above; a transpose swaps the two strides; the
    // outputs hold n x d (dV, dQ, dK) or n x n (dP) elements.
    unsafe {
        // dV = P^T dO
        let dv = dv.as_mut_ptr().cast();
        product(n, d, n, dv, p.as_ptr(), ni, 1, g.as_ptr(), 1, di, 1.0);
        // dP = dO V^T
        let dp = ds.as_mut_ptr();
        product(n, n, d, dp, g.as_ptr(), 1, di, v.as_ptr(), di, 1, 1.0);
    }
    // dS = P * (dP - rowsum(P * dP))
    for (p_row, ds_row) in p.chunks_exact(n).zip(ds.chunks_exact_mut(n)) {
        let dot = lane_sum2(p_row, ds_row, |a, b| a * b);
        for (x, &pv) in ds_row.iter_mut().zip(p_row) {
            *x = pv * (*x - dot);
        }
    }
    unsafe {
        // dQ = dS K * scale, dK = dS^T Q * scale
        let (dq, dk) = (dq.as_mut_ptr().cast(), dk.as_mut_ptr().cast());
        product(n, d, n, dq, ds.as_ptr(), 1, ni, k.as_ptr(), 1, di, scale);
        product(n, d, n, dk, ds.as_ptr(), ni, 1, q.as_ptr(), 1, di, scale);
    }
}

/// One head's forward, compiled for AVX-512 and AVX2 + FMA besides the
/// baseline (the softmax; gemm picks its own kernels) and picked at run time.
#[multiversion(targets("x86_64+avx512f", "x86_64+avx2+fma"))]
fn forward_task(q: &[f32], k: &[f32], v: &[f32], n: usize, d: usize, out: &mut [MaybeUninit<f32>]) {
    forward_head(q, k, v, n, d, out)
}

/// One head's backward (same targets).
#[multiversion(targets("x86_64+avx512f", "x86_64+avx2+fma"))]
fn backward_task<'a>(h: Head<'a>, n: usize, d: usize) {
    backward_head(h, n, d)
}

/// The `head`-sized slices of a contiguous f32 tensor.
fn heads(t: &FloatTensor<Flex>, head: usize) -> Vec<&[f32]> {
    t.as_slice::<f32>()
        .expect("contiguous f32")
        .chunks(head)
        .collect()
}

/// Whether the fused kernels apply: f32 tensors of one `[b, h, n, d]` shape
/// with at least one token and one channel.
fn fits(tensors: &[&FloatTensor<Flex>]) -> bool {
    let shape = tensors[0].shape();
    shape.num_dims() == 4
        && shape[2] > 0
        && shape[3] > 0
        && tensors
            .iter()
            .all(|t| t.dtype() == DType::F32 && t.shape() == shape)
}

impl AttentionOps for Flex {
    fn attention_fused(
        q: FloatTensor<Flex>,
        k: FloatTensor<Flex>,
        v: FloatTensor<Flex>,
    ) -> FloatTensor<Flex> {
        if !fits(&[&q, &k, &v]) {
            return Flex::attention(q, k, v, None, None, AttentionModuleOptions::default());
        }
        let shape = q.shape();
        let (n, d) = (shape[2], shape[3]);
        let (q, k, v) = (contiguous(q), contiguous(k), contiguous(v));
        let head = n * d;
        let (qs, ks, vs) = (
            q.as_slice::<f32>().expect("contiguous f32"),
            k.as_slice::<f32>().expect("contiguous f32"),
            v.as_slice::<f32>().expect("contiguous f32"),
        );
        // SAFETY: one task per head, each writing its whole n x d output.
        unsafe {
            filled_by(shape, |out| {
                out.par_chunks_mut(head)
                    .zip(qs.par_chunks(head))
                    .zip(ks.par_chunks(head).zip(vs.par_chunks(head)))
                    .for_each(|((o, q), (k, v))| forward_task(q, k, v, n, d, o))
            })
        }
    }

    fn attention_fused_backward(
        q: FloatTensor<Flex>,
        k: FloatTensor<Flex>,
        v: FloatTensor<Flex>,
        grad: FloatTensor<Flex>,
    ) -> (FloatTensor<Flex>, FloatTensor<Flex>, FloatTensor<Flex>) {
        if !fits(&[&q, &k, &v, &grad]) {
            return decomposed_backward::<Flex>(q, k, v, grad);
        }
        let shape = q.shape();
        let (n, d) = (shape[2], shape[3]);
        let (q, k, v, grad) = (
            contiguous(q),
            contiguous(k),
            contiguous(v),
            contiguous(grad),
        );
        let head = n * d;
        let (qs, ks, vs, gs) = (
            heads(&q, head),
            heads(&k, head),
            heads(&v, head),
            heads(&grad, head),
        );
        let len = shape.num_elements();
        let (mut dq, mut dk, mut dv): (Vec<f32>, Vec<f32>, Vec<f32>) = (
            Vec::with_capacity(len),
            Vec::with_capacity(len),
            Vec::with_capacity(len),
        );
        dq.spare_capacity_mut()[..len]
            .par_chunks_mut(head)
            .zip(dk.spare_capacity_mut()[..len].par_chunks_mut(head))
            .zip(dv.spare_capacity_mut()[..len].par_chunks_mut(head))
            .enumerate()
            .for_each(|(i, ((dq, dk), dv))| {
                let (q, k, v, grad) = (qs[i], ks[i], vs[i], gs[i]);
                backward_task(
                    Head {
                        q,
                        k,
                        v,
                        grad,
                        dq,
                        dk,
                        dv,
                    },
                    n,
                    d,
                )
            });
        // SAFETY: one task per head wrote its whole n x d slice of each.
        unsafe {
            (
                assume_filled(dq, shape.clone()),
                assume_filled(dk, shape.clone()),
                assume_filled(dv, shape),
            )
        }
    }
}

#[derive(Debug)]
struct AttentionBackward;

impl<B: Backend + AttentionOps> Backward<B, 3> for AttentionBackward {
    /// Checkpoints of q, k and v.
    type State = (NodeId, NodeId, NodeId);

    fn backward(
        self,
        ops: Ops<Self::State, 3>,
        grads: &mut Gradients,
        checkpointer: &mut Checkpointer,
    ) {
        let [node_q, node_k, node_v] = ops.parents;
        let grad = grads.consume::<B>(&ops.node);
        let (q_id, k_id, v_id) = ops.state;
        let q = checkpointer.retrieve_node_output(q_id);
        let k = checkpointer.retrieve_node_output(k_id);
        let v = checkpointer.retrieve_node_output(v_id);
        let (dq, dk, dv) = B::attention_fused_backward(q, k, v, grad);
        for (node, g) in [(node_q, dq), (node_k, dk), (node_v, dv)] {
            if let Some(node) = node {
                grads.register::<B>(node.id, g);
            }
        }
    }
}

impl<B: Backend + AttentionOps, C: CheckpointStrategy> AttentionOps for Autodiff<B, C> {
    fn attention_fused(
        q: FloatTensor<Self>,
        k: FloatTensor<Self>,
        v: FloatTensor<Self>,
    ) -> FloatTensor<Self> {
        match AttentionBackward
            .prepare::<C>([q.node(), k.node(), v.node()])
            .compute_bound()
            .stateful()
        {
            OpsKind::Tracked(mut prep) => {
                let state = (
                    prep.checkpoint(&q),
                    prep.checkpoint(&k),
                    prep.checkpoint(&v),
                );
                let out = B::attention_fused(
                    q.primitive().clone(),
                    k.primitive().clone(),
                    v.primitive().clone(),
                );
                prep.finish(state, out)
            }
            OpsKind::UnTracked(prep) => prep.finish(B::attention_fused(
                q.into_primitive(),
                k.into_primitive(),
                v.into_primitive(),
            )),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::Distribution;

    fn max_diff(a: Tensor<4>, b: Tensor<4>) -> f32 {
        (a - b).abs().max().into_scalar::<f32>()
    }

    #[test]
    fn fused_attention_matches_burn_forward_and_backward() {
        let device = Device::flex().autodiff();
        // 37 tokens: two whole 16-lane blocks and a tail, as semapp2's 65;
        // queries from a transposed layout, as the model's head split
        // produces.
        let shape = [2, 3, 37, 8];
        let q = Tensor::<4>::random([2, 37, 3, 8], Distribution::Normal(0.0, 1.5), &device)
            .require_grad();
        let k = Tensor::<4>::random(shape, Distribution::Normal(0.0, 1.5), &device).require_grad();
        let v = Tensor::<4>::random(shape, Distribution::Normal(0.0, 1.0), &device).require_grad();
        let ours = attention(q.clone().swap_dims(1, 2), k.clone(), v.clone());
        let theirs = burn_attention(
            q.clone().swap_dims(1, 2),
            k.clone(),
            v.clone(),
            None,
            None,
            AttentionModuleOptions::default(),
        );
        let diff = max_diff(ours.clone(), theirs.clone());
        assert!(diff < 1e-5, "forward differs by {diff}");
        let w = Tensor::<4>::random(shape, Distribution::Normal(0.0, 1.0), &device);
        let g1 = (ours * w.clone()).sum().backward();
        let g2 = (theirs * w).sum().backward();
        for (name, x) in [("q", q), ("k", k), ("v", v)] {
            let diff = max_diff(x.grad(&g1).expect("grad"), x.grad(&g2).expect("grad"));
            assert!(diff < 1e-4, "{name} gradient differs by {diff}");
        }
    }

    #[test]
    fn fused_backward_matches_the_decomposed_formula() {
        let device = Device::flex();
        let random = |std: f64| {
            let t = Tensor::<4>::random([2, 2, 37, 4], Distribution::Normal(0.0, std), &device);
            let values = t.into_data().try_into_vec::<f32>().expect("f32");
            FloatTensor::<Flex>::from_data(TensorData::new(values, [2, 2, 37, 4]))
        };
        let (q, k, v, g) = (random(2.0), random(2.0), random(1.0), random(1.0));
        let fused = <Flex as AttentionOps>::attention_fused_backward(
            q.clone(),
            k.clone(),
            v.clone(),
            g.clone(),
        );
        let reference = decomposed_backward::<Flex>(q, k, v, g);
        let to_vec = |t: FloatTensor<Flex>| t.into_data().try_into_vec::<f32>().expect("f32");
        for (name, a, b) in [
            ("dq", fused.0, reference.0),
            ("dk", fused.1, reference.1),
            ("dv", fused.2, reference.2),
        ] {
            let (a, b) = (to_vec(a), to_vec(b));
            let diff = a
                .iter()
                .zip(&b)
                .map(|(p, q)| (p - q).abs())
                .fold(0.0, f32::max);
            assert!(diff < 1e-4, "{name} differs by {diff}");
        }
    }
}
