//! LayerNorm with a fused CPU kernel and its own backward, through burn's
//! backend extension.
//!
//! flex has a fused LayerNorm forward, but burn's autodiff does not: it
//! records the decomposed form (mean, centre, square, mean, sqrt, divide,
//! scale, shift) and differentiates each piece, about twenty single-threaded
//! passes over the activation per norm and step, several times PyTorch's
//! fused norm (docs/performance.md). On flex this module computes the
//! forward in one pass per row and the backward in closed form,
//! recomputing each row's mean and variance instead of storing them, with
//! rows split over the rayon pool. Every other backend keeps burn's
//! `LayerNorm`.

use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::autodiff::NodeId;
use burn::backend::ops::ModuleOps;
use burn::backend::tensor::FloatTensor;
use burn::backend::{backend_extension, Autodiff, Backend, Dispatch, Flex, TensorMetadata};
use burn::nn::LayerNorm;
use burn::prelude::*;
use burn::tensor::{DType, Shape};
use multiversion::multiversion;
use std::mem::MaybeUninit;

use super::extension::{
    add_in_order, backward3, contiguous, filled_by_chunks, filled_by_chunks_with, lane_sum2,
    lane_sum3,
};

/// LayerNorm over the last dimension as a backend operation with its own
/// backward.
#[backend_extension(Flex, Autodiff)]
pub trait LayerNormOps: Backend {
    fn layer_norm_fused(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        epsilon: f64,
    ) -> FloatTensor<Self> {
        Self::layer_norm(x, gamma, Some(beta), epsilon)
    }

    /// Gradients with respect to `x`, `gamma` and `beta` of
    /// `sum(grad * layer_norm(x, gamma, beta))`.
    fn layer_norm_fused_backward(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        grad: FloatTensor<Self>,
        epsilon: f64,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>) {
        decomposed_backward::<Self>(x, gamma, grad, epsilon)
    }
}

/// `layer_norm(x)` with `norm`'s parameters and the given epsilon (burn's
/// `LayerNorm` keeps its own private), on any device; fused on flex.
pub fn layer_norm<const D: usize>(norm: &LayerNorm, x: Tensor<D>, epsilon: f64) -> Tensor<D> {
    match &norm.beta {
        Some(beta) if x.dtype() == DType::F32 && x.device() == Device::flex() => {
            Tensor::from_dispatch(<Dispatch as LayerNormOps>::layer_norm_fused(
                x.into_dispatch(),
                norm.gamma.val().into_dispatch(),
                beta.val().into_dispatch(),
                epsilon,
            ))
        }
        _ => norm.forward(x),
    }
}

/// The same gradients from burn's primitive ops (backends without a kernel).
fn decomposed_backward<B: Backend>(
    x: FloatTensor<B>,
    gamma: FloatTensor<B>,
    grad: FloatTensor<B>,
    epsilon: f64,
) -> (FloatTensor<B>, FloatTensor<B>, FloatTensor<B>) {
    let shape = x.shape();
    let d = shape[shape.num_dims() - 1];
    let rows = shape.num_elements() / d;
    let x = B::float_reshape(x, Shape::new([rows, d]));
    let grad = B::float_reshape(grad, Shape::new([rows, d]));
    let gamma = B::float_reshape(gamma, Shape::new([1, d]));
    let centred = B::float_sub(x.clone(), B::float_mean_dim(x, 1));
    let var = B::float_mean_dim(B::float_mul(centred.clone(), centred.clone()), 1);
    let rstd = B::float_recip(B::float_sqrt(B::float_add_scalar(var, epsilon.into())));
    let xhat = B::float_mul(centred, rstd.clone());
    let d_beta = B::float_reshape(B::float_sum_dim(grad.clone(), 0), Shape::new([d]));
    let d_gamma = B::float_reshape(
        B::float_sum_dim(B::float_mul(grad.clone(), xhat.clone()), 0),
        Shape::new([d]),
    );
    let g = B::float_mul(grad, gamma);
    let mean_g = B::float_mean_dim(g.clone(), 1);
    let mean_gx = B::float_mean_dim(B::float_mul(g.clone(), xhat.clone()), 1);
    let dx = B::float_mul(
        B::float_sub(B::float_sub(g, mean_g), B::float_mul(xhat, mean_gx)),
        rstd,
    );
    (B::float_reshape(dx, shape), d_gamma, d_beta)
}

/// Rows per rayon task: enough work to amortise the task, enough tasks to
/// balance two to a few dozen threads at semapp2's 2,080 rows.
const ROWS_PER_TASK: usize = 32;

/// Mean and `1 / sqrt(var + epsilon)` of one row (two passes, f32 sums).
#[inline(always)]
fn row_stats(row: &[f32], epsilon: f32) -> (f32, f32) {
    let n = row.len() as f32;
    let mean = lane_sum2(row, row, |v, _| v) / n;
    let var = lane_sum2(row, row, |v, _| (v - mean) * (v - mean)) / n;
    (mean, 1.0 / (var + epsilon).sqrt())
}

#[inline(always)]
fn forward_rows(
    x: &[f32],
    gamma: &[f32],
    beta: &[f32],
    epsilon: f32,
    out: &mut [MaybeUninit<f32>],
) {
    let d = gamma.len();
    for (row, o) in x.chunks_exact(d).zip(out.chunks_exact_mut(d)) {
        let (mean, rstd) = row_stats(row, epsilon);
        for (((o, &v), &g), &b) in o.iter_mut().zip(row).zip(gamma).zip(beta) {
            o.write((v - mean) * rstd * g + b);
        }
    }
}

/// Writes the rows' input gradient into `dx` and adds their contribution to
/// the parameter gradients into `d_gamma` and `d_beta`.
#[inline(always)]
fn backward_rows(
    x: &[f32],
    grad: &[f32],
    gamma: &[f32],
    epsilon: f32,
    dx: &mut [MaybeUninit<f32>],
    d_gamma: &mut [f32],
    d_beta: &mut [f32],
) {
    let d = gamma.len();
    let n = d as f32;
    for ((row, g_row), dx_row) in x
        .chunks_exact(d)
        .zip(grad.chunks_exact(d))
        .zip(dx.chunks_exact_mut(d))
    {
        let (mean, rstd) = row_stats(row, epsilon);
        for ((&v, &dy), (dg, db)) in row
            .iter()
            .zip(g_row)
            .zip(d_gamma.iter_mut().zip(d_beta.iter_mut()))
        {
            *dg += dy * (v - mean) * rstd;
            *db += dy;
        }
        // means of g = grad * gamma and of g * xhat
        let mean_g = lane_sum2(g_row, gamma, |dy, w| dy * w) / n;
        let mean_gx = lane_sum3(g_row, gamma, row, |dy, w, v| dy * w * (v - mean)) * rstd / n;
        for (((o, &v), &dy), &w) in dx_row.iter_mut().zip(row).zip(g_row).zip(gamma) {
            let xhat = (v - mean) * rstd;
            o.write(rstd * (dy * w - mean_g - xhat * mean_gx));
        }
    }
}

/// The forward of whole rows, compiled for AVX-512 and AVX2 + FMA besides
/// the baseline and picked at run time.
#[multiversion(targets("x86_64+avx512f", "x86_64+avx2+fma"))]
fn forward_chunk(
    x: &[f32],
    gamma: &[f32],
    beta: &[f32],
    epsilon: f32,
    out: &mut [MaybeUninit<f32>],
) {
    forward_rows(x, gamma, beta, epsilon, out)
}

/// The backward of whole rows (same targets): dx, and the rows' parts of
/// the gamma and beta gradients.
#[multiversion(targets("x86_64+avx512f", "x86_64+avx2+fma"))]
fn backward_chunk(
    x: &[f32],
    grad: &[f32],
    gamma: &[f32],
    epsilon: f32,
    dx: &mut [MaybeUninit<f32>],
) -> (Vec<f32>, Vec<f32>) {
    let mut d_gamma = vec![0.0; gamma.len()];
    let mut d_beta = vec![0.0; gamma.len()];
    backward_rows(x, grad, gamma, epsilon, dx, &mut d_gamma, &mut d_beta);
    (d_gamma, d_beta)
}

/// Whether the fused kernels apply: f32 throughout, gamma (and beta) of the
/// last dimension's length.
fn fits(x: &FloatTensor<Flex>, params: &[&FloatTensor<Flex>]) -> bool {
    let shape = x.shape();
    let dims = shape.num_dims();
    dims >= 1
        && shape[dims - 1] > 0
        && x.dtype() == DType::F32
        && params.iter().all(|p| {
            p.dtype() == DType::F32 && p.shape().num_dims() == 1 && p.shape()[0] == shape[dims - 1]
        })
}

impl LayerNormOps for Flex {
    fn layer_norm_fused(
        x: FloatTensor<Flex>,
        gamma: FloatTensor<Flex>,
        beta: FloatTensor<Flex>,
        epsilon: f64,
    ) -> FloatTensor<Flex> {
        if !fits(&x, &[&gamma, &beta]) {
            return Flex::layer_norm(x, gamma, Some(beta), epsilon);
        }
        let (x, gamma, beta) = (contiguous(x), contiguous(gamma), contiguous(beta));
        let g = gamma.as_slice::<f32>().expect("contiguous f32");
        let b = beta.as_slice::<f32>().expect("contiguous f32");
        let src = x.as_slice::<f32>().expect("contiguous f32");
        // SAFETY: the runs hold whole rows, and `forward_chunk` writes every
        // element of its output run.
        unsafe {
            filled_by_chunks(x.shape(), ROWS_PER_TASK * g.len(), [src], |[s], o| {
                forward_chunk(s, g, b, epsilon as f32, o)
            })
        }
    }

    fn layer_norm_fused_backward(
        x: FloatTensor<Flex>,
        gamma: FloatTensor<Flex>,
        grad: FloatTensor<Flex>,
        epsilon: f64,
    ) -> (FloatTensor<Flex>, FloatTensor<Flex>, FloatTensor<Flex>) {
        if !fits(&x, &[&gamma]) || grad.shape() != x.shape() || grad.dtype() != DType::F32 {
            return decomposed_backward::<Flex>(x, gamma, grad, epsilon);
        }
        let (x, gamma, grad) = (contiguous(x), contiguous(gamma), contiguous(grad));
        let g = gamma.as_slice::<f32>().expect("contiguous f32");
        let d = g.len();
        let chunk = ROWS_PER_TASK * d;
        let xs = x.as_slice::<f32>().expect("contiguous f32");
        let gs = grad.as_slice::<f32>().expect("contiguous f32");
        // Per-task partial sums, added in task order: the same result
        // whichever thread ran which task.
        // SAFETY: as in the forward, `backward_chunk` writes every element
        // of its chunk of dx.
        let (dx, partials) = unsafe {
            filled_by_chunks_with(x.shape(), chunk, [xs, gs], |[s, dy], o| {
                backward_chunk(s, dy, g, epsilon as f32, o)
            })
        };
        let mut d_gamma = vec![0.0f32; d];
        let mut d_beta = vec![0.0f32; d];
        add_in_order(&mut d_gamma, partials.iter().map(|(pg, _)| pg.as_slice()));
        add_in_order(&mut d_beta, partials.iter().map(|(_, pb)| pb.as_slice()));
        let param = |v: Vec<f32>| FloatTensor::<Flex>::from_data(TensorData::new(v, [d]));
        (dx, param(d_gamma), param(d_beta))
    }
}

#[derive(Debug)]
struct LayerNormBackward;

impl<B: Backend + LayerNormOps> Backward<B, 3> for LayerNormBackward {
    /// The input's and gamma's checkpoints, and epsilon.
    type State = (NodeId, NodeId, f64);

    fn backward(
        self,
        ops: Ops<Self::State, 3>,
        grads: &mut Gradients,
        checkpointer: &mut Checkpointer,
    ) {
        backward3::<B, _>(ops, grads, |(x_id, gamma_id, epsilon), grad| {
            let x = checkpointer.retrieve_node_output(x_id);
            let gamma = checkpointer.retrieve_node_output(gamma_id);
            let (dx, d_gamma, d_beta) = B::layer_norm_fused_backward(x, gamma, grad, epsilon);
            [dx, d_gamma, d_beta]
        });
    }
}

impl<B: Backend + LayerNormOps, C: CheckpointStrategy> LayerNormOps for Autodiff<B, C> {
    fn layer_norm_fused(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        epsilon: f64,
    ) -> FloatTensor<Self> {
        match LayerNormBackward
            .prepare::<C>([x.node(), gamma.node(), beta.node()])
            .compute_bound()
            .stateful()
        {
            OpsKind::Tracked(mut prep) => {
                let state = (prep.checkpoint(&x), prep.checkpoint(&gamma), epsilon);
                let out = B::layer_norm_fused(
                    x.primitive().clone(),
                    gamma.primitive().clone(),
                    beta.into_primitive(),
                    epsilon,
                );
                prep.finish(state, out)
            }
            OpsKind::UnTracked(prep) => prep.finish(B::layer_norm_fused(
                x.into_primitive(),
                gamma.into_primitive(),
                beta.into_primitive(),
                epsilon,
            )),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::module::Param;
    use burn::nn::LayerNormConfig;
    use burn::tensor::Distribution;

    fn max_diff<const D: usize>(a: Tensor<D>, b: Tensor<D>) -> f32 {
        (a - b).abs().max().into_scalar::<f32>()
    }

    /// A norm with non-trivial gamma and beta (fresh leaves of the graph).
    fn norm(d: usize, device: &Device) -> LayerNorm {
        let mut norm = LayerNormConfig::new(d).with_epsilon(1e-6).init(device);
        norm.gamma =
            Param::from_tensor(Tensor::random([d], Distribution::Normal(1.0, 0.5), device));
        norm.beta = Some(Param::from_tensor(Tensor::random(
            [d],
            Distribution::Normal(0.0, 0.5),
            device,
        )));
        norm
    }

    #[test]
    fn fused_layer_norm_matches_burn_forward_and_backward() {
        let device = Device::flex().autodiff();
        // 3 x 70 rows: not a multiple of the rows per task; offset mean
        // and scale, as activations have.
        let x = Tensor::<3>::random([3, 70, 48], Distribution::Normal(2.0, 3.0), &device)
            .require_grad();
        let norm = norm(48, &device);
        let ours = layer_norm(&norm, x.clone(), 1e-6);
        let theirs = norm.forward(x.clone());
        let diff = max_diff(ours.clone(), theirs.clone());
        assert!(diff < 1e-5, "forward differs by {diff}");
        let w = Tensor::<3>::random([3, 70, 48], Distribution::Normal(0.0, 1.0), &device);
        let g1 = (ours * w.clone()).sum().backward();
        let g2 = (theirs * w).sum().backward();
        let dx = max_diff(x.grad(&g1).expect("grad"), x.grad(&g2).expect("grad"));
        assert!(dx < 1e-4, "input gradient differs by {dx}");
        let gamma = norm.gamma.val();
        let dg = max_diff(
            gamma.grad(&g1).expect("grad"),
            gamma.grad(&g2).expect("grad"),
        );
        assert!(dg < 1e-3, "gamma gradient differs by {dg}");
        let beta = norm.beta.as_ref().expect("beta").val();
        let db = max_diff(beta.grad(&g1).expect("grad"), beta.grad(&g2).expect("grad"));
        assert!(db < 1e-3, "beta gradient differs by {db}");
    }

    #[test]
    fn fused_backward_matches_the_decomposed_formula() {
        let device = Device::flex();
        let random = |shape: Vec<usize>, mean: f64, std: f64| {
            let t = Tensor::<2>::random(
                [shape.iter().product::<usize>(), 1],
                Distribution::Normal(mean, std),
                &device,
            );
            let values = t.into_data().try_into_vec::<f32>().expect("f32");
            FloatTensor::<Flex>::from_data(TensorData::new(values, shape))
        };
        let x = random(vec![100, 24], -1.0, 2.0);
        let gamma = random(vec![24], 1.0, 0.5);
        let grad = random(vec![100, 24], 0.0, 1.0);
        let fused = <Flex as LayerNormOps>::layer_norm_fused_backward(
            x.clone(),
            gamma.clone(),
            grad.clone(),
            1e-6,
        );
        let reference = decomposed_backward::<Flex>(x, gamma, grad, 1e-6);
        let to_vec = |t: FloatTensor<Flex>| t.into_data().try_into_vec::<f32>().expect("f32");
        for (name, a, b) in [
            ("dx", fused.0, reference.0),
            ("d_gamma", fused.1, reference.1),
            ("d_beta", fused.2, reference.2),
        ] {
            let (a, b) = (to_vec(a), to_vec(b));
            assert_eq!(a.len(), b.len(), "{name}");
            let diff = a
                .iter()
                .zip(&b)
                .map(|(p, q)| (p - q).abs())
                .fold(0.0, f32::max);
            assert!(diff < 1e-4, "{name} differs by {diff}");
        }
    }
}
