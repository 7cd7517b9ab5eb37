//! AdamW as one pass per parameter tensor, through burn's backend extension.
//!
//! burn's `AdamW` composes its update from about fourteen whole-tensor
//! operations (moments, bias corrections, square root, decay, step), each
//! a pass over the 3.3 M parameters of semapp2 tiny, which adds up to a
//! visible share of a training step (docs/performance.md). On flex this
//! optimiser reads the parameter, its gradient and both moments once and
//! writes the three updated tensors in place, split over the rayon pool.
//! It evaluates burn's formula operation by operation in the same f32
//! order, so results are bit-identical to `burn::optim::AdamW` (tested),
//! and it keeps burn's state type, so optimiser checkpoints written by
//! either load in the other. Other backends run burn's operations.

use burn::backend::tensor::FloatTensor;
use burn::backend::{backend_extension, Backend, Dispatch, Flex, TensorMetadata};
use burn::optim::{AdamWState, AdaptiveMomentumState, LearningRate, Optimizer};
use burn::prelude::*;
use burn::tensor::{DType, TensorData};
use multiversion::multiversion;
use rayon::prelude::*;

/// A flex tensor primitive.
type FlexTensor = FloatTensor<Flex>;

/// The scalars of one update: burn's hyper-parameters and this step's bias
/// corrections, each rounded to f32 exactly where burn rounds it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AdamWScalars {
    beta_1: f32,
    beta_2: f32,
    /// `1 - beta_1`, `1 - beta_2` (in f32, as burn).
    factor_1: f32,
    factor_2: f32,
    /// `1 - beta^t` of the bias corrections.
    correction_1: f32,
    correction_2: f32,
    epsilon: f32,
    lr: f32,
    /// `1 - lr * weight_decay` (rounded from f64), none without decay.
    keep: Option<f32>,
    /// First step: no moments yet (both start from the gradient).
    fresh: bool,
}

/// One fused AdamW update of a parameter tensor, as a backend operation.
#[backend_extension(Flex)]
pub trait AdamWOps: Backend {
    /// `(param, moment_1, moment_2)` after one step. With `s.fresh` the
    /// moment inputs are ignored.
    fn adamw_update(
        param: FloatTensor<Self>,
        grad: FloatTensor<Self>,
        moment_1: FloatTensor<Self>,
        moment_2: FloatTensor<Self>,
        s: AdamWScalars,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>);
}

/// AdamW (decoupled weight decay, no AMSGrad) with burn's update formula
/// and state; fused into one pass per tensor on flex.
#[derive(Debug, Clone)]
pub struct FusedAdamW {
    pub beta_1: f32,
    pub beta_2: f32,
    pub epsilon: f32,
    pub weight_decay: f32,
    /// burn's operations even on flex (to test them against the kernel).
    ops_only: bool,
}

impl FusedAdamW {
    /// burn's `AdamWConfig` defaults (`epsilon` 1e-5, decay 1e-4).
    pub fn new(beta_1: f32, beta_2: f32, weight_decay: f32) -> Self {
        Self {
            beta_1,
            beta_2,
            epsilon: 1e-5,
            weight_decay,
            ops_only: false,
        }
    }

    /// The same optimiser through burn's tensor operations on every
    /// backend, as other backends than flex run it.
    #[cfg(test)]
    fn by_ops_only(self) -> Self {
        Self {
            ops_only: true,
            ..self
        }
    }
}

impl Optimizer for FusedAdamW {
    type State<const D: usize> = AdamWState<D>;

    fn step<const D: usize>(
        &self,
        lr: LearningRate,
        tensor: Tensor<D>,
        grad: Tensor<D>,
        state: Option<Self::State<D>>,
    ) -> (Tensor<D>, Option<Self::State<D>>) {
        let (time, moments) = match state {
            Some(s) => (
                s.momentum.time + 1,
                Some((s.momentum.moment_1, s.momentum.moment_2)),
            ),
            None => (1, None),
        };
        let decay_rate = lr * self.weight_decay as f64;
        let s = AdamWScalars {
            beta_1: self.beta_1,
            beta_2: self.beta_2,
            factor_1: 1.0 - self.beta_1,
            factor_2: 1.0 - self.beta_2,
            correction_1: 1f32 - self.beta_1.powi(time as i32),
            correction_2: 1f32 - self.beta_2.powi(time as i32),
            epsilon: self.epsilon,
            lr: lr as f32,
            keep: (decay_rate != 0.0).then_some((1.0 - decay_rate) as f32),
            fresh: moments.is_none(),
        };
        let (p, m, v) = if self.ops_only {
            by_ops(tensor, grad, moments, s)
        } else {
            update(tensor, grad, moments, s)
        };
        let momentum = AdaptiveMomentumState::new(time, m, v);
        (p, Some(AdamWState::new(momentum)))
    }

    fn to_device<const D: usize>(mut state: Self::State<D>, device: &Device) -> Self::State<D> {
        state.momentum = state.momentum.to_device(device);
        state
    }
}

/// Both moments of a parameter, none before its first step.
type Moments<const D: usize> = Option<(Tensor<D>, Tensor<D>)>;
/// `(param, moment_1, moment_2)` after a step.
type Updated<const D: usize> = (Tensor<D>, Tensor<D>, Tensor<D>);

/// One step on any device: the fused kernel on flex, burn's operations
/// elsewhere.
fn update<const D: usize>(
    param: Tensor<D>,
    grad: Tensor<D>,
    moments: Moments<D>,
    s: AdamWScalars,
) -> Updated<D> {
    let flex = param.dtype() == DType::F32
        && grad.dtype() == DType::F32
        && param.device() == Device::flex()
        && grad.device() == Device::flex();
    if !flex {
        return by_ops(param, grad, moments, s);
    }
    let (m, v) = moments.unwrap_or_else(|| (grad.clone(), grad.clone()));
    let (p, m, v) = <Dispatch as AdamWOps>::adamw_update(
        param.into_dispatch(),
        grad.into_dispatch(),
        m.into_dispatch(),
        v.into_dispatch(),
        s,
    );
    (
        Tensor::from_dispatch(p),
        Tensor::from_dispatch(m),
        Tensor::from_dispatch(v),
    )
}

/// One step from burn's tensor operations, in burn's order.
fn by_ops<const D: usize>(
    param: Tensor<D>,
    grad: Tensor<D>,
    moments: Moments<D>,
    s: AdamWScalars,
) -> Updated<D> {
    let (m, v) = match moments {
        Some((m, v)) => (
            m.mul_scalar(s.beta_1)
                .add(grad.clone().mul_scalar(s.factor_1)),
            v.mul_scalar(s.beta_2)
                .add(grad.square().mul_scalar(s.factor_2)),
        ),
        None => (
            grad.clone().mul_scalar(s.factor_1),
            grad.square().mul_scalar(s.factor_2),
        ),
    };
    let delta = m.clone().div_scalar(s.correction_1).div(
        v.clone()
            .div_scalar(s.correction_2)
            .sqrt()
            .add_scalar(s.epsilon),
    );
    let decayed = match s.keep {
        Some(k) => param.mul_scalar(k),
        None => param,
    };
    (decayed - delta.mul_scalar(s.lr), m, v)
}

/// Elements per rayon task.
const CHUNK: usize = 1 << 14;

/// `t` as a contiguous f32 tensor that owns its buffer alone (from offset
/// 0), so that the kernel can overwrite it: `t` itself when it already is,
/// else a copy.
fn owned(t: FlexTensor) -> FlexTensor {
    let n = t.shape().num_elements();
    if t.is_unique() && t.layout().contiguous_offsets() == Some((0, n)) {
        return t;
    }
    let values = match t.as_slice::<f32>() {
        Some(v) => v.to_vec(),
        None => t.to_contiguous().as_slice::<f32>().expect("f32").to_vec(),
    };
    FlexTensor::from_data(TensorData::new(values, t.shape()))
}

impl AdamWOps for Flex {
    fn adamw_update(
        param: FlexTensor,
        grad: FlexTensor,
        moment_1: FlexTensor,
        moment_2: FlexTensor,
        s: AdamWScalars,
    ) -> (FlexTensor, FlexTensor, FlexTensor) {
        let shape = param.shape();
        let n = shape.num_elements();
        let grad = if grad.as_slice::<f32>().is_some() {
            grad
        } else {
            grad.to_contiguous()
        };
        let (mut p, mut m, mut v) = if s.fresh {
            // Fresh moments: new buffers, written without being read.
            let zeros = || FlexTensor::from_data(TensorData::new(vec![0f32; n], shape.clone()));
            (owned(param), zeros(), zeros())
        } else {
            (owned(param), owned(moment_1), owned(moment_2))
        };
        {
            let g = grad.as_slice::<f32>().expect("contiguous f32");
            let ps = &mut p.try_storage_mut::<f32>().expect("unique")[..n];
            let ms = &mut m.try_storage_mut::<f32>().expect("unique")[..n];
            let vs = &mut v.try_storage_mut::<f32>().expect("unique")[..n];
            ps.par_chunks_mut(CHUNK)
                .zip(g.par_chunks(CHUNK))
                .zip(ms.par_chunks_mut(CHUNK).zip(vs.par_chunks_mut(CHUNK)))
                .for_each(|((p, g), (m, v))| update_chunk(p, g, m, v, &s));
        }
        (p, m, v)
    }
}

/// The update of one chunk, burn's operations in burn's order (no fused
/// multiply-adds: Rust does not contract `a * b + c`), compiled for
/// AVX-512 and AVX2 besides the baseline and picked at run time.
#[multiversion(targets("x86_64+avx512f", "x86_64+avx2+fma"))]
fn update_chunk(p: &mut [f32], g: &[f32], m: &mut [f32], v: &mut [f32], s: &AdamWScalars) {
    let step = |p: &mut f32, m: f32, v: f32| {
        let delta = (m / s.correction_1) / ((v / s.correction_2).sqrt() + s.epsilon);
        let decayed = match s.keep {
            Some(k) => *p * k,
            None => *p,
        };
        *p = decayed - delta * s.lr;
    };
    let iter = p.iter_mut().zip(g).zip(m.iter_mut().zip(v.iter_mut()));
    if s.fresh {
        for ((p, &g), (m, v)) in iter {
            *m = g * s.factor_1;
            *v = (g * g) * s.factor_2;
            step(p, *m, *v);
        }
    } else {
        for ((p, &g), (m, v)) in iter {
            *m = *m * s.beta_1 + g * s.factor_1;
            *v = *v * s.beta_2 + (g * g) * s.factor_2;
            step(p, *m, *v);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::module::{Module, Param};
    use burn::optim::{AdamWConfig, GradientsParams, ModuleOptimizer};
    use burn::tensor::Distribution;

    #[derive(Module, Debug)]
    struct Toy {
        w: Param<Tensor<2>>,
        b: Param<Tensor<1>>,
    }

    fn toy(device: &Device) -> Toy {
        let w = Tensor::<2>::random([48, 700], Distribution::Normal(0.0, 0.5), device);
        let b = Tensor::<1>::random([700], Distribution::Normal(0.0, 0.5), device);
        Toy {
            w: Param::from_tensor(w),
            b: Param::from_tensor(b),
        }
    }

    fn loss(t: &Toy, x: &Tensor<2>) -> Tensor<1> {
        let y = x.clone().matmul(t.w.val()) + t.b.val().unsqueeze();
        (y.clone() * y).mean() + t.w.val().abs().mean()
    }

    fn same_bits<const D: usize>(a: Tensor<D>, b: Tensor<D>, what: &str) {
        let bits = |t: Tensor<D>| -> Vec<u32> {
            let v = t.into_data().try_to_vec::<f32>().expect("f32");
            v.iter().map(|x| x.to_bits()).collect()
        };
        let (a, b) = (bits(a), bits(b));
        assert_eq!(a.len(), b.len(), "{what}");
        let differ: Vec<usize> = (0..a.len()).filter(|&i| a[i] != b[i]).collect();
        assert!(
            differ.is_empty(),
            "{what}: {} of {} values differ, the first at {}",
            differ.len(),
            a.len(),
            differ[0]
        );
    }

    /// Steps of burn's AdamW and of the fused one (and of the operations
    /// that other backends run) from the same weights and inputs, with and
    /// without weight decay, over a learning-rate change: every weight
    /// bit-identical. Halfway, each optimiser continues from the other's
    /// saved state, so the moments are compatible (and equal) as well.
    #[test]
    fn matches_burn_adamw_bit_for_bit() {
        let device = Device::flex().autodiff();
        for decay in [0.0f32, 0.05] {
            let burn_adamw = || {
                AdamWConfig::new()
                    .with_beta_1(0.9)
                    .with_beta_2(0.95)
                    .with_weight_decay(decay)
                    .init()
            };
            let fused = || -> ModuleOptimizer { FusedAdamW::new(0.9, 0.95, decay).into() };
            let ops =
                || -> ModuleOptimizer { FusedAdamW::new(0.9, 0.95, decay).by_ops_only().into() };
            let start = toy(&device);
            let mut nets = [start.clone(), start.clone(), start];
            let mut optims = [burn_adamw(), fused(), ops()];
            for step in 0..6 {
                if step == 3 {
                    // Swap states: burn's continues from the fused one's and
                    // vice versa; the by-ops one from burn's.
                    let [burns, fuseds, _] = &optims;
                    optims = [
                        burn_adamw().load_record(fuseds.to_record()),
                        fused().load_record(burns.to_record()),
                        ops().load_record(burns.to_record()),
                    ];
                }
                let x = Tensor::<2>::random([16, 48], Distribution::Normal(0.0, 1.0), &device);
                let lr = 1e-2 / (1.0 + step as f64);
                for (net, optim) in nets.iter_mut().zip(optims.iter_mut()) {
                    let grads = GradientsParams::from_grads(loss(net, &x).backward(), &*net);
                    *net = optim.step(lr, net.clone(), grads);
                }
                for (i, net) in nets.iter().enumerate().skip(1) {
                    let what = format!("optimiser {i}, step {step}, decay {decay}");
                    same_bits(net.w.val(), nets[0].w.val(), &format!("w, {what}"));
                    same_bits(net.b.val(), nets[0].b.val(), &format!("b, {what}"));
                }
            }
        }
    }
}
