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
//! The backward recomputes `P` rather than storing it. The heads are read in
//! place through their strides (the model's head split is a `swap_dims`
//! view) and results are written in `[batch, tokens, heads, head_dim]`
//! order and returned as the permuted view, so neither the split nor the
//! merge copies. Every other backend keeps burn's `attention`.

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
use burn::tensor::{DType, Shape};
use multiversion::multiversion;
use rayon::prelude::*;

use super::extension::{assume_filled, backward3, lane_sum2, LANES};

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

/// A strided matrix operand: `ptr[i * rs + j * cs]`.
#[derive(Clone, Copy)]
struct Mat {
    ptr: *const f32,
    rs: isize,
    cs: isize,
}

impl Mat {
    /// The transpose (the same memory, strides swapped).
    fn t(self) -> Self {
        Self {
            ptr: self.ptr,
            rs: self.cs,
            cs: self.rs,
        }
    }
}

/// `dst (m x n, row stride dst_rs, unit column stride) = beta * lhs (m x k)
/// * rhs (k x n)`, through `gemm`'s strided interface.
///
/// # Safety
/// The operands must cover their strided extents, and `dst` m rows of n
/// writable elements that overlap neither operand nor another task's.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
unsafe fn product(
    m: usize,
    n: usize,
    k: usize,
    dst: *mut f32,
    dst_rs: usize,
    lhs: Mat,
    rhs: Mat,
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
            dst_rs as isize,
            false,
            lhs.ptr,
            lhs.cs,
            lhs.rs,
            rhs.ptr,
            rhs.cs,
            rhs.rs,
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

/// `P = softmax(q k^T * scale)` for one head of `n` tokens and `d`
/// channels, into `p` (`n x n`, row-major).
///
/// # Safety
/// `q` and `k` must cover n x d elements at their strides.
#[inline(always)]
unsafe fn probabilities(q: Mat, k: Mat, n: usize, d: usize, scale: f32, p: &mut [f32]) {
    debug_assert_eq!(p.len(), n * n);
    // SAFETY: the caller's contract; p holds n x n.
    unsafe { product(n, n, d, p.as_mut_ptr(), n, q, k.t(), scale) };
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

/// One head: its operands, and where its outputs go (row stride `out_rs`).
#[derive(Clone, Copy)]
struct Head {
    q: Mat,
    k: Mat,
    v: Mat,
    /// The output gradient (backward only).
    grad: Mat,
    n: usize,
    d: usize,
    out_rs: usize,
}

impl Head {
    /// The `i`-th (sample, head) pair of `[b, h, n, d]` tensors `q, k, v,
    /// grad`, with the pair's indices.
    fn at(
        i: usize,
        shape: [usize; 4],
        [q, k, v, g]: [&Heads; 4],
        out_rs: usize,
    ) -> (usize, usize, Self) {
        let (b, h) = (i / shape[1], i % shape[1]);
        let head = Self {
            q: q.head(b, h),
            k: k.head(b, h),
            v: v.head(b, h),
            grad: g.head(b, h),
            n: shape[2],
            d: shape[3],
            out_rs,
        };
        (b, h, head)
    }
}

/// # Safety
/// The operands must cover n x d elements at their strides, `out` n rows of
/// d elements at row stride `out_rs` that no other task writes.
#[inline(always)]
unsafe fn forward_head(h: Head, out: *mut f32) {
    let (n, d) = (h.n, h.d);
    let mut p = vec![0.0f32; n * n];
    let p_mat = Mat {
        ptr: p.as_ptr(),
        rs: n as isize,
        cs: 1,
    };
    // SAFETY: the caller's contract; p is n x n.
    unsafe {
        probabilities(h.q, h.k, n, d, 1.0 / (d as f32).sqrt(), &mut p);
        product(n, d, n, out, h.out_rs, p_mat, h.v, 1.0);
    }
}

/// # Safety
/// As [`forward_head`], for each of `dq`, `dk` and `dv`.
#[inline(always)]
unsafe fn backward_head(h: Head, dq: *mut f32, dk: *mut f32, dv: *mut f32) {
    let (n, d) = (h.n, h.d);
    let scale = 1.0 / (d as f32).sqrt();
    let mut p = vec![0.0f32; n * n];
    let mut ds = vec![0.0f32; n * n];
    let square = |buf: &[f32]| Mat {
        ptr: buf.as_ptr(),
        rs: n as isize,
        cs: 1,
    };
    // SAFETY (all products): the caller's contract for the head operands
    // and outputs; p and ds are n x n, row-major.
    unsafe {
        probabilities(h.q, h.k, n, d, scale, &mut p);
        // dV = P^T dO
        product(n, d, n, dv, h.out_rs, square(&p).t(), h.grad, 1.0);
        // dP = dO V^T
        product(n, n, d, ds.as_mut_ptr(), n, h.grad, h.v.t(), 1.0);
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
        product(n, d, n, dq, h.out_rs, square(&ds), h.k, scale);
        product(n, d, n, dk, h.out_rs, square(&ds).t(), h.q, scale);
    }
}

/// One head's forward, compiled for AVX-512 and AVX2 + FMA besides the
/// baseline (the softmax; gemm picks its own kernels) and picked at run time.
///
/// # Safety
/// As [`forward_head`].
#[multiversion(targets("x86_64+avx512f", "x86_64+avx2+fma"))]
unsafe fn forward_task(h: Head, out: *mut f32) {
    unsafe { forward_head(h, out) }
}

/// One head's backward (same targets).
///
/// # Safety
/// As [`backward_head`].
#[multiversion(targets("x86_64+avx512f", "x86_64+avx2+fma"))]
unsafe fn backward_task(h: Head, dq: *mut f32, dk: *mut f32, dv: *mut f32) {
    unsafe { backward_head(h, dq, dk, dv) }
}

/// A `[b, h, n, d]` f32 tensor with unit channel stride and non-negative
/// strides, as the kernels read it (a copy only when the layout is not).
struct Heads {
    tensor: FloatTensor<Flex>,
    strides: [usize; 4],
    offset: usize,
}

impl Heads {
    fn new(t: FloatTensor<Flex>) -> Self {
        let readable = |t: &FloatTensor<Flex>| {
            let s = t.layout().strides();
            s.len() == 4 && s[3] == 1 && s.iter().all(|&x| x >= 0)
        };
        let tensor = if readable(&t) { t } else { t.to_contiguous() };
        let s = tensor.layout().strides();
        let strides = [s[0] as usize, s[1] as usize, s[2] as usize, 1];
        let offset = tensor.layout().start_offset();
        Self {
            tensor,
            strides,
            offset,
        }
    }

    /// Head `(b, h)` as an `n x d` matrix.
    fn head(&self, b: usize, h: usize) -> Mat {
        let data = self.tensor.storage::<f32>();
        let start = self.offset + b * self.strides[0] + h * self.strides[1];
        Mat {
            // SAFETY: start is the in-bounds offset of the head's first
            // element (the layout's own arithmetic).
            ptr: unsafe { data.as_ptr().add(start) },
            rs: self.strides[2] as isize,
            cs: 1,
        }
    }
}

/// The output buffer of one `[b, h, n, d]` result, filled by one task per
/// head in `[b, n, h, d]` order so that the model's head merge
/// (`swap_dims(1, 2)` then `reshape([b, n, h * d])`) needs no copy.
struct HeadsOut {
    values: Vec<f32>,
    shape: [usize; 4],
}

/// A raw pointer that tasks writing disjoint elements may share.
#[derive(Clone, Copy)]
struct SharedPtr(*mut f32);
// SAFETY: every task writes its own heads' elements only (see `HeadsOut`).
unsafe impl Send for SharedPtr {}
unsafe impl Sync for SharedPtr {}

impl HeadsOut {
    fn new(shape: [usize; 4]) -> Self {
        Self {
            values: Vec::with_capacity(shape.iter().product()),
            shape,
        }
    }

    /// Where head `(b, h)`'s first row goes (rows [`Self::row_stride`] apart).
    fn head(&self, base: SharedPtr, b: usize, h: usize) -> *mut f32 {
        let [_, heads, n, d] = self.shape;
        // SAFETY: within the allocation of b * n * heads * d elements.
        unsafe { base.0.add(b * n * heads * d + h * d) }
    }

    fn row_stride(&self) -> usize {
        self.shape[1] * self.shape[3]
    }

    /// The `[b, h, n, d]` view of the filled buffer.
    ///
    /// # Safety
    /// Every head must have been written.
    unsafe fn finish(self) -> FloatTensor<Flex> {
        let [b, h, n, d] = self.shape;
        // SAFETY: the caller's contract.
        let merged = unsafe { assume_filled(self.values, Shape::new([b, n, h, d])) };
        merged.transpose(1, 2)
    }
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
        let s = q.shape();
        let shape = [s[0], s[1], s[2], s[3]];
        let (q, k, v) = (Heads::new(q), Heads::new(k), Heads::new(v));
        let mut out = HeadsOut::new(shape);
        let base = SharedPtr(out.values.as_mut_ptr());
        let out_rs = out.row_stride();
        (0..shape[0] * shape[1]).into_par_iter().for_each(|i| {
            // (the forward has no gradient: q stands in)
            let (b, h, head) = Head::at(i, shape, [&q, &k, &v, &q], out_rs);
            // SAFETY: the heads cover n x d elements at their strides (the
            // tensors' layouts) and each task writes its own head of `out`.
            unsafe { forward_task(head, out.head(base, b, h)) }
        });
        // SAFETY: every (b, h) head was written above.
        unsafe { out.finish() }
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
        let s = q.shape();
        let shape = [s[0], s[1], s[2], s[3]];
        let (q, k, v, g) = (
            Heads::new(q),
            Heads::new(k),
            Heads::new(v),
            Heads::new(grad),
        );
        let (mut dq, mut dk, mut dv) = (
            HeadsOut::new(shape),
            HeadsOut::new(shape),
            HeadsOut::new(shape),
        );
        let bases = (
            SharedPtr(dq.values.as_mut_ptr()),
            SharedPtr(dk.values.as_mut_ptr()),
            SharedPtr(dv.values.as_mut_ptr()),
        );
        let out_rs = dq.row_stride();
        (0..shape[0] * shape[1]).into_par_iter().for_each(|i| {
            let (b, h, head) = Head::at(i, shape, [&q, &k, &v, &g], out_rs);
            // SAFETY: as in the forward, for each of the three outputs.
            unsafe {
                backward_task(
                    head,
                    dq.head(bases.0, b, h),
                    dk.head(bases.1, b, h),
                    dv.head(bases.2, b, h),
                )
            }
        });
        // SAFETY: every head of each was written above.
        unsafe { (dq.finish(), dk.finish(), dv.finish()) }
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
        backward3::<B, _>(ops, grads, |(q_id, k_id, v_id), grad| {
            let q = checkpointer.retrieve_node_output(q_id);
            let k = checkpointer.retrieve_node_output(k_id);
            let v = checkpointer.retrieve_node_output(v_id);
            let (dq, dk, dv) = B::attention_fused_backward(q, k, v, grad);
            [dq, dk, dv]
        });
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
        // The loss reads the output through the model's head merge, so the
        // gradient reaches the kernel as a strided view.
        let w = Tensor::<3>::random([2, 37, 24], Distribution::Normal(0.0, 1.0), &device);
        let merge = |t: Tensor<4>| t.swap_dims(1, 2).reshape([2, 37, 24]);
        let g1 = (merge(ours) * w.clone()).sum().backward();
        let g2 = (merge(theirs) * w).sum().backward();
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
