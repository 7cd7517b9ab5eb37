//! Scaled dot-product attention with a fused CPU kernel and its own
//! backward, through burn's backend extension.
//!
//! burn's autodiff records attention as its decomposed pieces (two batched
//! matrix products, the scale, a softmax of max, subtract, exp, sum and
//! divide), each a full pass with its own buffer, and differentiates every
//! piece, which leaves it well behind PyTorch's attention on the CPU
//! (docs/performance.md). On flex this module runs each (sample, head) pair
//! as one task on the rayon pool: `S = Q K^T / sqrt(d)`, the softmax in
//! place, `O = P V`, with the products through `gemm` on the 65 x 65 score
//! matrix, which stays in cache; the backward recomputes `P` when the forward
//! kept none. The op takes the fused projection `qkv` itself,
//! `[batch, tokens, 3, heads, head_dim]` (a view of the qkv `linear`'s
//! output), reads each head in place through its strides, writes the result
//! in `[batch, tokens, heads, head_dim]` order (the model's head merge is
//! then a free reshape) and the backward writes the three gradients into one
//! `qkv`-shaped buffer: no split, merge or gradient concatenation copies, and
//! one projection product each way instead of three. Under autodiff the
//! forward keeps each head's `P` (`[batch, heads, tokens, tokens]`, 1.6 MB
//! per semapp2-tiny block) for the backward, which then skips one of its five
//! products and every `exp`; called on its own (as the tests do) the backward
//! recomputes `P`. Every other backend splits `qkv` and keeps burn's
//! `attention`.

use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{unary, Backward, Ops, OpsKind};
use burn::backend::autodiff::NodeId;
use burn::backend::tensor::FloatTensor;
use burn::backend::{backend_extension, Autodiff, Backend, Dispatch, Flex, TensorMetadata};
use burn::prelude::*;
use burn::tensor::module::attention as burn_attention;
use burn::tensor::ops::AttentionModuleOptions;
use burn::tensor::{DType, FloatDType, Shape, Slice, TensorData};
use multiversion::multiversion;
use multiversion::target::selected_target;
use rayon::prelude::*;

use super::extension::{assume_filled, contiguous, lane_sum2, LANES};

use super::gelu::exp_nonpos;

/// Unmasked scaled dot-product attention of a packed projection `qkv`,
/// `[batch, tokens, 3, heads, head_dim]` (q, k, v along dim 2), to
/// `[batch, tokens, heads, head_dim]`, as a backend operation with its own
/// backward.
#[backend_extension(Flex, Autodiff)]
pub trait AttentionOps: Backend {
    fn attention_packed(qkv: FloatTensor<Self>) -> FloatTensor<Self> {
        packed_by_primitives::<Self>(qkv)
    }

    /// [`Self::attention_packed`] and, where the backend's backward can
    /// reuse them, the softmax probabilities `[batch, heads, tokens,
    /// tokens]` for [`Self::attention_packed_backward`]; elsewhere an empty
    /// tensor. (A tensor, not an `Option`: burn 0.22's extension macro does
    /// not route optional tensor arguments.)
    fn attention_packed_saving(qkv: FloatTensor<Self>) -> (FloatTensor<Self>, FloatTensor<Self>) {
        let none = Self::float_zeros(Shape::new([0]), &qkv.device(), FloatDType::F32);
        (Self::attention_packed(qkv), none)
    }

    /// The gradient with respect to `qkv` of `sum(grad * attention(qkv))`,
    /// with the probabilities that [`Self::attention_packed_saving`] kept
    /// (an empty tensor: recomputed).
    fn attention_packed_backward(
        qkv: FloatTensor<Self>,
        probs: FloatTensor<Self>,
        grad: FloatTensor<Self>,
    ) -> FloatTensor<Self> {
        let _ = probs;
        packed_backward_by_primitives::<Self>(qkv, grad)
    }
}

/// [`AttentionOps::attention_packed`] from burn's primitive ops.
fn packed_by_primitives<B: Backend>(qkv: FloatTensor<B>) -> FloatTensor<B> {
    let [q, k, v] = split_packed::<B>(qkv);
    let out = B::attention(q, k, v, None, None, AttentionModuleOptions::default());
    B::float_swap_dims(out, 1, 2)
}

/// [`AttentionOps::attention_packed_backward`] from burn's primitive ops.
fn packed_backward_by_primitives<B: Backend>(
    qkv: FloatTensor<B>,
    grad: FloatTensor<B>,
) -> FloatTensor<B> {
    let [q, k, v] = split_packed::<B>(qkv);
    let (dq, dk, dv) = decomposed_backward::<B>(q, k, v, B::float_swap_dims(grad, 1, 2));
    // [b, h, n, d] each -> [b, n, 1, h, d], concatenated along dim 2.
    let pack = |t: FloatTensor<B>| {
        let t = B::float_swap_dims(t, 1, 2);
        let s = t.shape();
        B::float_reshape(t, Shape::new([s[0], s[1], 1, s[2], s[3]]))
    };
    B::float_cat(vec![pack(dq), pack(dk), pack(dv)], 2)
}

/// `q, k, v` as `[b, h, n, d]` views of a packed `[b, n, 3, h, d]` tensor.
fn split_packed<B: Backend>(qkv: FloatTensor<B>) -> [FloatTensor<B>; 3] {
    let s = qkv.shape();
    let (b, n, h, d) = (s[0], s[1], s[3], s[4]);
    [0, 1, 2].map(|i| {
        let all = || Slice::from(..);
        let part = B::float_slice(
            qkv.clone(),
            &[all(), all(), Slice::from(i..i + 1), all(), all()],
        );
        B::float_swap_dims(B::float_reshape(part, Shape::new([b, n, h, d])), 1, 2)
    })
}

/// `softmax(q k^T / sqrt(head_dim)) v` of a packed projection
/// `[batch, tokens, 3, heads, head_dim]` on any device, to `[batch, tokens,
/// heads, head_dim]`; fused on flex.
pub fn attention(qkv: Tensor<5>) -> Tensor<4> {
    if qkv.dtype() == DType::F32 && qkv.device() == Device::flex() {
        Tensor::from_dispatch(<Dispatch as AttentionOps>::attention_packed(
            qkv.into_dispatch(),
        ))
    } else {
        burn_packed(qkv)
    }
}

/// [`attention`] from burn's tensor ops (and their autodiff).
fn burn_packed(qkv: Tensor<5>) -> Tensor<4> {
    let [b, n, _, h, d] = qkv.dims();
    let part = |i: usize| {
        qkv.clone()
            .narrow(2, i, 1)
            .reshape([b, n, h, d])
            .swap_dims(1, 2)
    };
    burn_attention(
        part(0),
        part(1),
        part(2),
        None,
        None,
        AttentionModuleOptions::default(),
    )
    .swap_dims(1, 2)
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

/// Whether the fused kernels apply: an f32 `[b, n, 3, h, d]` projection with
/// at least one token and one channel (and, for the backward, an f32
/// `[b, n, h, d]` gradient).
fn fits(qkv: &FloatTensor<Flex>, grad: Option<&FloatTensor<Flex>>) -> bool {
    let s = qkv.shape();
    s.num_dims() == 5
        && s[2] == 3
        && s[1] > 0
        && s[4] > 0
        && qkv.dtype() == DType::F32
        && grad.is_none_or(|g| {
            g.dtype() == DType::F32 && g.shape().as_slice() == [s[0], s[1], s[3], s[4]]
        })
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
    mut n: usize,
    k: usize,
    mut dst: *mut f32,
    dst_rs: usize,
    lhs: Mat,
    mut rhs: Mat,
    beta: f32,
) {
    // gemm tiles dst's columns 64 at a time, so 65 of them (the 64 patches
    // and the class token of a score matrix) cost a second, mostly empty
    // tile pass, and the 65-column product runs far below the rate of its
    // 64-column part (bench/src/bin/gemm_shapes.rs). The first column therefore
    // goes as m dot products, the other 64 through gemm.
    if n % 64 == 1 && n > 1 && lhs.cs == 1 && rhs.rs == 1 {
        for i in 0..m {
            // SAFETY: row i of lhs and column 0 of rhs are k contiguous
            // elements within their operands (the caller's contract).
            let dot = unsafe {
                let a = std::slice::from_raw_parts(lhs.ptr.offset(i as isize * lhs.rs), k);
                let b = std::slice::from_raw_parts(rhs.ptr, k);
                lane_sum2(a, b, |x, y| x * y)
            };
            // SAFETY: dst row i has n writable elements.
            unsafe { *dst.add(i * dst_rs) = beta * dot };
        }
        // SAFETY: column 1 of dst and of rhs lie within them (n > 1).
        unsafe {
            dst = dst.add(1);
            rhs.ptr = rhs.ptr.offset(rhs.cs);
        }
        n -= 1;
    }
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
unsafe fn probabilities<const FMA: bool>(
    q: Mat,
    k: Mat,
    n: usize,
    d: usize,
    scale: f32,
    p: &mut [f32],
) {
    debug_assert_eq!(p.len(), n * n);
    // SAFETY: the caller's contract; p holds n x n.
    unsafe { product(n, n, d, p.as_mut_ptr(), n, q, k.t(), scale) };
    for row in p.chunks_exact_mut(n) {
        let max = row_max(row);
        let mut acc = [0.0f32; LANES];
        let mut chunks = row.chunks_exact_mut(LANES);
        for c in &mut chunks {
            for (s, x) in acc.iter_mut().zip(c.iter_mut()) {
                *x = exp_nonpos::<FMA>(*x - max);
                *s += *x;
            }
        }
        let mut sum = 0.0;
        for x in chunks.into_remainder() {
            *x = exp_nonpos::<FMA>(*x - max);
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
unsafe fn forward_head<const FMA: bool>(h: Head, out: *mut f32, p: &mut [f32]) {
    let (n, d) = (h.n, h.d);
    let p_mat = Mat {
        ptr: p.as_ptr(),
        rs: n as isize,
        cs: 1,
    };
    // SAFETY: the caller's contract; p is n x n.
    unsafe {
        probabilities::<FMA>(h.q, h.k, n, d, 1.0 / (d as f32).sqrt(), p);
        product(n, d, n, out, h.out_rs, p_mat, h.v, 1.0);
    }
}

/// `saved`: this head's `P` from the forward (`n x n`), else recomputed.
///
/// # Safety
/// As [`forward_head`], for each of `dq`, `dk` and `dv`.
#[inline(always)]
unsafe fn backward_head<const FMA: bool>(
    h: Head,
    dq: *mut f32,
    dk: *mut f32,
    dv: *mut f32,
    saved: Option<&[f32]>,
) {
    let (n, d) = (h.n, h.d);
    let scale = 1.0 / (d as f32).sqrt();
    let mut computed = Vec::new();
    let p: &[f32] = match saved {
        Some(p) => p,
        None => {
            computed.resize(n * n, 0.0f32);
            // SAFETY: the caller's contract for q and k; computed is n x n.
            unsafe { probabilities::<FMA>(h.q, h.k, n, d, scale, &mut computed) };
            &computed
        }
    };
    let mut ds = vec![0.0f32; n * n];
    let square = |buf: &[f32]| Mat {
        ptr: buf.as_ptr(),
        rs: n as isize,
        cs: 1,
    };
    // SAFETY (all products): the caller's contract for the head operands
    // and outputs; p and ds are n x n, row-major.
    unsafe {
        // dV = P^T dO
        product(n, d, n, dv, h.out_rs, square(p).t(), h.grad, 1.0);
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
unsafe fn forward_task(h: Head, out: *mut f32, p: &mut [f32]) {
    // SAFETY: the caller's contract.
    unsafe {
        if selected_target!().supports_feature_str("fma") {
            forward_head::<true>(h, out, p)
        } else {
            forward_head::<false>(h, out, p)
        }
    }
}

/// One head's backward (same targets).
///
/// # Safety
/// As [`backward_head`].
#[multiversion(targets("x86_64+avx512f", "x86_64+avx2+fma"))]
unsafe fn backward_task(h: Head, dq: *mut f32, dk: *mut f32, dv: *mut f32, saved: Option<&[f32]>) {
    // SAFETY: the caller's contract.
    unsafe {
        if selected_target!().supports_feature_str("fma") {
            backward_head::<true>(h, dq, dk, dv, saved)
        } else {
            backward_head::<false>(h, dq, dk, dv, saved)
        }
    }
}

/// `t` itself if its last dim has unit stride and no stride is negative
/// (the kernels read it in place), else a contiguous copy.
fn readable(t: FloatTensor<Flex>) -> FloatTensor<Flex> {
    let s = t.layout().strides();
    if s.last() == Some(&1) && s.iter().all(|&x| x >= 0) {
        t
    } else {
        t.to_contiguous()
    }
}

/// The heads of one operand as the kernels read them: head `(b, h)` is an
/// `n x d` matrix at `offset + b * b_stride + h * h_stride`, rows
/// `row_stride` apart, unit channel stride.
struct Heads {
    tensor: FloatTensor<Flex>,
    offset: usize,
    b_stride: usize,
    h_stride: usize,
    row_stride: usize,
}

impl Heads {
    /// Part `part` (0: q, 1: k, 2: v) of a [`readable`] `[b, n, 3, h, d]`
    /// projection.
    fn packed(t: &FloatTensor<Flex>, part: usize) -> Self {
        let s = t.layout().strides();
        Self {
            tensor: t.clone(),
            offset: t.layout().start_offset() + part * s[2] as usize,
            b_stride: s[0] as usize,
            h_stride: s[3] as usize,
            row_stride: s[1] as usize,
        }
    }

    /// A [`readable`] `[b, n, h, d]` tensor (the output's gradient).
    fn merged(t: &FloatTensor<Flex>) -> Self {
        let s = t.layout().strides();
        Self {
            tensor: t.clone(),
            offset: t.layout().start_offset(),
            b_stride: s[0] as usize,
            h_stride: s[2] as usize,
            row_stride: s[1] as usize,
        }
    }

    /// Head `(b, h)` as an `n x d` matrix.
    fn head(&self, b: usize, h: usize) -> Mat {
        let data = self.tensor.storage::<f32>();
        let start = self.offset + b * self.b_stride + h * self.h_stride;
        Mat {
            // SAFETY: start is the in-bounds offset of the head's first
            // element (the layout's own arithmetic).
            ptr: unsafe { data.as_ptr().add(start) },
            rs: self.row_stride as isize,
            cs: 1,
        }
    }
}

/// The output buffer of `parts` results over `[b, h, n, d]` heads (the
/// attention output: 1; the gradients of q, k and v: 3), filled by one
/// task per head, in `[b, n, parts, h, d]` order: the layout of the model's
/// merged heads (`[b, n, h * d]`) and of the packed projection.
struct HeadsOut {
    values: Vec<f32>,
    shape: [usize; 4],
    parts: usize,
}

/// A raw pointer that tasks writing disjoint elements may share.
#[derive(Clone, Copy)]
struct SharedPtr(*mut f32);
// SAFETY: every task writes its own heads' elements only (see `HeadsOut`).
unsafe impl Send for SharedPtr {}
unsafe impl Sync for SharedPtr {}

impl HeadsOut {
    fn new(shape: [usize; 4], parts: usize) -> Self {
        Self {
            values: Vec::with_capacity(shape.iter().product::<usize>() * parts),
            shape,
            parts,
        }
    }

    /// Where part `part` of head `(b, h)` starts (rows
    /// [`Self::row_stride`] apart).
    fn head(&self, base: SharedPtr, part: usize, b: usize, h: usize) -> *mut f32 {
        let [_, heads, n, d] = self.shape;
        // SAFETY: within the allocation of b * n * parts * heads * d elements.
        unsafe { base.0.add(((b * n * self.parts + part) * heads + h) * d) }
    }

    fn row_stride(&self) -> usize {
        self.parts * self.shape[1] * self.shape[3]
    }

    /// The filled buffer: `[b, n, h, d]` for one part, else
    /// `[b, n, parts, h, d]`.
    ///
    /// # Safety
    /// Every part of every head must have been written.
    unsafe fn finish(self) -> FloatTensor<Flex> {
        let [b, h, n, d] = self.shape;
        let shape = if self.parts == 1 {
            Shape::new([b, n, h, d])
        } else {
            Shape::new([b, n, self.parts, h, d])
        };
        // SAFETY: the caller's contract.
        unsafe { assume_filled(self.values, shape) }
    }
}

/// `[b, h, n, d]` of a packed `[b, n, 3, h, d]` shape.
fn head_shape(qkv: &FloatTensor<Flex>) -> [usize; 4] {
    let s = qkv.shape();
    [s[0], s[3], s[1], s[4]]
}

impl AttentionOps for Flex {
    fn attention_packed(qkv: FloatTensor<Flex>) -> FloatTensor<Flex> {
        if !fits(&qkv, None) {
            return packed_by_primitives::<Flex>(qkv);
        }
        forward(qkv, false).0
    }

    fn attention_packed_saving(qkv: FloatTensor<Flex>) -> (FloatTensor<Flex>, FloatTensor<Flex>) {
        let (out, probs) = if fits(&qkv, None) {
            forward(qkv, true)
        } else {
            (packed_by_primitives::<Flex>(qkv), None)
        };
        (out, probs.unwrap_or_else(no_probs))
    }

    fn attention_packed_backward(
        qkv: FloatTensor<Flex>,
        probs: FloatTensor<Flex>,
        grad: FloatTensor<Flex>,
    ) -> FloatTensor<Flex> {
        if !fits(&qkv, Some(&grad)) {
            return packed_backward_by_primitives::<Flex>(qkv, grad);
        }
        let shape = head_shape(&qkv);
        let [_, _, n, _] = shape;
        // Saved probabilities only as the forward wrote them (f32 `[b, h,
        // n, n]`); anything else (the empty tensor) is recomputed.
        let probs = Some(probs)
            .filter(|p| {
                p.dtype() == DType::F32 && p.shape().as_slice() == [shape[0], shape[1], n, n]
            })
            .map(contiguous);
        let saved = probs
            .as_ref()
            .map(|p| p.as_slice::<f32>().expect("contiguous f32"));
        let (qkv, grad) = (readable(qkv), readable(grad));
        let [q, k, v] = [0, 1, 2].map(|part| Heads::packed(&qkv, part));
        let g = Heads::merged(&grad);
        let mut dqkv = HeadsOut::new(shape, 3);
        let base = SharedPtr(dqkv.values.as_mut_ptr());
        let out_rs = dqkv.row_stride();
        (0..shape[0] * shape[1]).into_par_iter().for_each(|i| {
            let (b, h, head) = Head::at(i, shape, [&q, &k, &v, &g], out_rs);
            let p = saved.map(|p| &p[i * n * n..(i + 1) * n * n]);
            // SAFETY: as in the forward, for each of the three parts.
            unsafe {
                backward_task(
                    head,
                    dqkv.head(base, 0, b, h),
                    dqkv.head(base, 1, b, h),
                    dqkv.head(base, 2, b, h),
                    p,
                )
            }
        });
        // SAFETY: every part of every head was written above.
        unsafe { dqkv.finish() }
    }
}

/// The empty tensor that stands for "no probabilities kept".
fn no_probs() -> FloatTensor<Flex> {
    FloatTensor::<Flex>::from_data(TensorData::new(Vec::<f32>::new(), [0]))
}

/// The fused forward of a [`fits`] projection, and with `save` each head's
/// `P` as a `[b, h, n, n]` tensor (head `(b, h)` at `(b h_count + h) n^2`).
fn forward(qkv: FloatTensor<Flex>, save: bool) -> (FloatTensor<Flex>, Option<FloatTensor<Flex>>) {
    let shape = head_shape(&qkv);
    let [b_count, h_count, n, _] = shape;
    let qkv = readable(qkv);
    let [q, k, v] = [0, 1, 2].map(|part| Heads::packed(&qkv, part));
    let mut out = HeadsOut::new(shape, 1);
    let base = SharedPtr(out.values.as_mut_ptr());
    let out_rs = out.row_stride();
    let mut probs = if save {
        vec![0.0f32; b_count * h_count * n * n]
    } else {
        Vec::new()
    };
    let task = |i: usize, p: &mut [f32]| {
        // (the forward has no gradient: q stands in)
        let (b, h, head) = Head::at(i, shape, [&q, &k, &v, &q], out_rs);
        // SAFETY: the heads cover n x d elements at their strides (the
        // tensor's layout) and each task writes its own head of `out`.
        unsafe { forward_task(head, out.head(base, 0, b, h), p) }
    };
    if save {
        probs
            .par_chunks_mut(n * n)
            .enumerate()
            .for_each(|(i, p)| task(i, p));
    } else {
        (0..b_count * h_count)
            .into_par_iter()
            .for_each(|i| task(i, &mut vec![0.0f32; n * n]));
    }
    // SAFETY: every (b, h) head was written above.
    let out = unsafe { out.finish() };
    let probs = save
        .then(|| FloatTensor::<Flex>::from_data(TensorData::new(probs, [b_count, h_count, n, n])));
    (out, probs)
}

#[derive(Debug)]
struct AttentionBackward;

impl<B: Backend + AttentionOps> Backward<B, 1> for AttentionBackward {
    /// The checkpoint of `qkv`, and the probabilities the forward kept.
    type State = (NodeId, FloatTensor<B>);

    fn backward(
        self,
        ops: Ops<Self::State, 1>,
        grads: &mut Gradients,
        checkpointer: &mut Checkpointer,
    ) {
        let (qkv_state, probs) = ops.state;
        let qkv = checkpointer.retrieve_node_output(qkv_state);
        unary::<B, _>(ops.parents, ops.node, grads, |grad| {
            B::attention_packed_backward(qkv, probs, grad)
        });
    }
}

impl<B: Backend + AttentionOps, C: CheckpointStrategy> AttentionOps for Autodiff<B, C> {
    fn attention_packed(qkv: FloatTensor<Self>) -> FloatTensor<Self> {
        match AttentionBackward
            .prepare::<C>([qkv.node()])
            .compute_bound()
            .stateful()
        {
            OpsKind::Tracked(mut prep) => {
                let state = prep.checkpoint(&qkv);
                let (out, probs) = B::attention_packed_saving(qkv.primitive().clone());
                prep.finish((state, probs), out)
            }
            OpsKind::UnTracked(prep) => prep.finish(B::attention_packed(qkv.into_primitive())),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::Distribution;

    fn max_diff<const D: usize>(a: Tensor<D>, b: Tensor<D>) -> f32 {
        (a - b).abs().max().into_scalar::<f32>()
    }

    #[test]
    fn fused_attention_matches_burn_forward_and_backward() {
        // 37 tokens: two whole 16-lane blocks and a tail; 65 as semapp2's
        // (the score products' first column computed apart from gemm's).
        for n in [37, 65] {
            matches_burn_with_tokens(n);
        }
    }

    fn matches_burn_with_tokens(n: usize) {
        let device = Device::flex().autodiff();
        // 3 heads of 8 channels; the projection contiguous (as the model's
        // `linear` gives it) and as a permuted view (read through strides).
        let contiguous =
            Tensor::<5>::random([2, n, 3, 3, 8], Distribution::Normal(0.0, 1.5), &device)
                .require_grad();
        let permuted =
            Tensor::<5>::random([3, 2, 3, n, 8], Distribution::Normal(0.0, 1.5), &device)
                .require_grad();
        // Each path builds its own view of the leaf (a node of one graph is
        // consumed by that graph's backward).
        let view = |permuted: bool, t: Tensor<5>| {
            if permuted {
                t.permute([1, 3, 0, 2, 4])
            } else {
                t
            }
        };
        let cases = [
            ("contiguous", contiguous, false),
            ("permuted", permuted, true),
        ];
        for (name, leaf, permute) in cases {
            let ours = attention(view(permute, leaf.clone()));
            let theirs = burn_packed(view(permute, leaf.clone()));
            let diff = max_diff(ours.clone(), theirs.clone());
            assert!(diff < 1e-5, "{name}, {n} tokens: forward differs by {diff}");
            // The loss reads the output through the model's head merge.
            let w = Tensor::<3>::random([2, n, 24], Distribution::Normal(0.0, 1.0), &device);
            let merge = |t: Tensor<4>| t.reshape([2, n, 24]);
            let g1 = (merge(ours) * w.clone()).sum().backward();
            let g2 = (merge(theirs) * w).sum().backward();
            let diff = max_diff(leaf.grad(&g1).expect("grad"), leaf.grad(&g2).expect("grad"));
            assert!(
                diff < 1e-4,
                "{name}, {n} tokens: qkv gradient differs by {diff}"
            );
        }
    }

    #[test]
    fn fused_backward_matches_the_decomposed_formula() {
        let device = Device::flex();
        let random = |shape: Vec<usize>, std: f64| {
            let t = Tensor::<5>::random(
                [1, shape[0], shape[1], shape[2], shape[3]],
                Distribution::Normal(0.0, std),
                &device,
            );
            let values = t.into_data().try_into_vec::<f32>().expect("f32");
            FloatTensor::<Flex>::from_data(TensorData::new(values, shape))
        };
        // [b, n, 3, h, d] = [2, 37, 3, 2, 4] and its [b, n, h, d] gradient.
        let qkv = {
            let t = random(vec![2, 37, 6, 4], 2.0);
            t.reshape(Shape::new([2, 37, 3, 2, 4]))
        };
        let g = random(vec![2, 37, 2, 4], 1.0);
        let fused =
            <Flex as AttentionOps>::attention_packed_backward(qkv.clone(), no_probs(), g.clone());
        // The same with the probabilities the forward keeps.
        let (_, probs) = <Flex as AttentionOps>::attention_packed_saving(qkv.clone());
        assert_eq!(
            probs.shape().as_slice(),
            [2, 2, 37, 37],
            "the flex forward keeps P"
        );
        let with_saved =
            <Flex as AttentionOps>::attention_packed_backward(qkv.clone(), probs, g.clone());
        let reference = packed_backward_by_primitives::<Flex>(qkv, g);
        assert_eq!(fused.shape(), reference.shape());
        let to_vec = |t: FloatTensor<Flex>| t.into_data().try_into_vec::<f32>().expect("f32");
        let (a, b) = (to_vec(fused), to_vec(reference));
        assert_eq!(
            to_vec(with_saved),
            a,
            "saved and recomputed P give different gradients"
        );
        let diff = a
            .iter()
            .zip(&b)
            .map(|(p, q)| (p - q).abs())
            .fold(0.0, f32::max);
        assert!(diff < 1e-4, "d qkv differs by {diff}");
    }
}
