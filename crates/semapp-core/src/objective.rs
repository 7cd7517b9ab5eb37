//! What a network predicts and what it is trained against: the scale of
//! its targets, its output (the paper's activations or a log-intensity),
//! and the loss of each objective.

use burn::prelude::*;
use serde::{Deserialize, Serialize};

use crate::baselines::PriorKind;
use crate::dataset::Target;
use crate::grid::Grid;
use crate::models::{ModelKind, Network, PatchMask};

/// Speeds are divided by this before training (and multiplied back after
/// prediction), so that targets lie in [0, 1] like the sigmoid output.
pub const SPEED_SCALE_MPS: f32 = 3.0;

/// How ground-truth distributions are scaled into training targets.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TargetScale {
    /// Each map divided by its maximum (values in [0, 1]; the authors' CNN
    /// recipe, and our default for every model).
    Max,
    /// Each map normalised to sum 1, as the paper trained its ViT: values
    /// of about 1e-4, which a sigmoid output reaches only with tiny gradients.
    Sum,
    /// The square root of each map divided by its maximum; predictions are
    /// squared back. MSE on square roots is the Hellinger distance, which
    /// weighs the many small densities (where KL is lost) far more than MSE
    /// on the densities themselves.
    SqrtMax,
    /// Each map divided by its mean cell value (mean 1 per map): the
    /// intensity scale of the Poisson objective.
    Mean,
}

impl TargetScale {
    /// Maps a network output back to the scale of [`TargetScale::Max`]
    /// (distributions only; normalising to sum 1 happens after assembly).
    pub(crate) fn unscale(self, v: f32) -> f32 {
        match self {
            TargetScale::SqrtMax => v * v,
            _ => v,
        }
    }
}

/// What a network is trained to predict, and against what.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", tag = "type")]
pub enum Objective {
    /// The paper's: outputs in [0, 1] (sigmoid / softmax pair), MSE for
    /// the ViTs and binary cross entropy for the CNN, on scaled targets.
    #[default]
    Paper,
    /// A log-intensity head `z` and the Poisson loss `mean(exp(z) − y z)`
    /// against targets scaled to mean 1 per map ([`TargetScale::Mean`]).
    /// For one map, its optimum over the total is the multinomial
    /// likelihood, so minimising it minimises KL(P‖Q), the score. With a
    /// `prior`, the network predicts a correction: `z = ln λ_prior + f(x)`,
    /// the prior refitted on the run's training maps, and `f`'s last layer
    /// starts at zero, so the untrained network is the prior exactly.
    /// Distributions only (not speed).
    Poisson { prior: Option<PriorKind> },
}

impl Objective {
    pub fn prior(self) -> Option<PriorKind> {
        match self {
            Objective::Paper => None,
            Objective::Poisson { prior } => prior,
        }
    }
}

impl std::str::FromStr for Objective {
    type Err = String;
    /// `paper`, `poisson`, `poisson+class-prior` or `poisson+log-linear`.
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        match s.split_once('+') {
            None if s == "paper" => Ok(Objective::Paper),
            None if s == "poisson" => Ok(Objective::Poisson { prior: None }),
            Some(("poisson", prior)) => Ok(Objective::Poisson {
                prior: Some(prior.parse()?),
            }),
            _ => Err(format!(
                "unknown objective \"{s}\": use paper, poisson, poisson+class-prior or \
                 poisson+log-linear"
            )),
        }
    }
}

/// Scales one scene's target grid into training values (see [`TargetScale`]).
pub fn scale_target(grid: &Grid, target: Target, scale: TargetScale) -> Grid {
    let mut g = grid.clone();
    if target == Target::Speed {
        g.data_mut()
            .iter_mut()
            .for_each(|v| *v = (*v / SPEED_SCALE_MPS).clamp(0.0, 1.0));
        return g;
    }
    match scale {
        TargetScale::Max => {
            let m = g.max();
            if m > 0.0 {
                g.data_mut().iter_mut().for_each(|v| *v /= m);
            }
        }
        TargetScale::Sum => {
            g.normalize_sum();
        }
        TargetScale::SqrtMax => {
            let m = g.max();
            if m > 0.0 {
                g.data_mut().iter_mut().for_each(|v| *v = (*v / m).sqrt());
            }
        }
        TargetScale::Mean => {
            let m = g.sum() / g.len().max(1) as f64;
            if m > 0.0 {
                g.data_mut()
                    .iter_mut()
                    .for_each(|v| *v = (*v as f64 / m) as f32);
            }
        }
    }
    g
}

/// The network's output under `objective`: the paper's activations, or
/// the log-intensity (plus the prior's, when there is one).
pub(crate) fn output(
    net: &Network,
    objective: Objective,
    x: Tensor<4>,
    mask: Option<&PatchMask>,
    offset: Option<Tensor<4>>,
) -> Tensor<4> {
    match objective {
        Objective::Paper => net.forward(x, mask),
        Objective::Poisson { .. } => {
            let z = net.log_intensity(x, mask);
            match offset {
                Some(o) => z + o,
                None => z,
            }
        }
    }
}

/// Log-intensities are clamped here in the Poisson loss: `exp` of more
/// stays finite in f32, and no map's cell is 10^6 times its mean.
const MAX_LOG_INTENSITY: f32 = 14.0;

/// The Poisson loss `mean(exp(z) − y z)` of log-intensities `z` against
/// targets `y` (mean 1 per map); its minimum over `z` is at `exp(z) = y`.
pub fn poisson_loss(z: Tensor<4>, target: Tensor<4>) -> Tensor<1> {
    let z = z.clamp_max(MAX_LOG_INTENSITY);
    (z.clone().exp() - target * z).mean()
}

/// The loss of a batch under `objective`: [`poisson_loss`], or the paper's
/// ([`loss`]).
pub fn objective_loss(
    objective: Objective,
    kind: ModelKind,
    pred: Tensor<4>,
    target: Tensor<4>,
) -> Tensor<1> {
    match objective {
        Objective::Paper => loss(kind, pred, target),
        Objective::Poisson { .. } => poisson_loss(pred, target),
    }
}

/// The paper's loss of a batch: MSE for the ViTs (the mean over patches of
/// the per-patch mean squared error, equal to the plain mean for equal
/// patches), binary cross entropy for the CNN.
pub fn loss(kind: ModelKind, pred: Tensor<4>, target: Tensor<4>) -> Tensor<1> {
    match kind {
        ModelKind::Semapp => {
            let eps = 1e-7;
            let p = pred.clamp(eps, 1.0 - eps);
            let l = target.clone() * p.clone().log() + (target.neg() + 1.0) * (p.neg() + 1.0).log();
            l.mean().neg()
        }
        _ => (pred - target).powi_scalar(2).mean(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The Poisson loss is smallest at `exp(z) = y` cell by cell (so its
    /// softmax over a map is the normalised target: KL 0), and keeps
    /// pushing `z` down where nobody walked.
    #[test]
    fn poisson_loss_optimum_is_the_target() {
        let device = Device::flex();
        let y = [0.5f32, 2.0, 1.5, 0.0];
        let t =
            |v: &[f32]| Tensor::<4>::from_data(TensorData::new(v.to_vec(), [1, 1, 2, 2]), &device);
        let at = |z: &[f32]| poisson_loss(t(z), t(&y)).into_scalar::<f32>();
        let best = [0.5f32.ln(), 2.0f32.ln(), 1.5f32.ln(), -8.0];
        let l0 = at(&best);
        for cell in 0..3 {
            for d in [-0.05f32, 0.05] {
                let mut z = best;
                z[cell] += d;
                assert!(at(&z) > l0, "cell {cell} step {d}");
            }
        }
        let mut lower = best;
        lower[3] = -9.0;
        assert!(at(&lower) < l0);
        // By hand: mean of exp(z) - y z over the four cells.
        let z = [0.0f32, 1.0, -1.0, 0.5];
        let want: f32 = z.iter().zip(&y).map(|(z, y)| z.exp() - y * z).sum::<f32>() / 4.0;
        assert!((at(&z) - want).abs() < 1e-6);
        // The softmax of the optimum is the normalised target.
        let q = crate::baselines::loglinear::softmax(&best.map(|v| v as f64));
        for (q, y) in q.iter().zip(y) {
            assert!((q - y as f64 / 4.0).abs() < 1e-3, "{q} vs {y}");
        }
    }

    #[test]
    fn target_scales_by_hand_and_sqrt_round_trips() {
        let g = Grid::from_vec(2, 2, vec![0.0, 0.1, 0.4, 0.5]).unwrap();
        let mean = scale_target(&g, Target::Occupancy, TargetScale::Mean);
        assert_eq!(mean.data(), &[0.0, 0.4, 1.6, 2.0]);
        let max = scale_target(&g, Target::Occupancy, TargetScale::Max);
        assert_eq!(max.data(), &[0.0, 0.2, 0.8, 1.0]);
        let sum = scale_target(&g, Target::Occupancy, TargetScale::Sum);
        assert!((sum.sum() - 1.0).abs() < 1e-6);
        let sqrt = scale_target(&g, Target::Occupancy, TargetScale::SqrtMax);
        assert!((sqrt.data()[1] - 0.2f32.sqrt()).abs() < 1e-6);
        for (a, b) in sqrt.data().iter().zip(max.data()) {
            assert!((TargetScale::SqrtMax.unscale(*a) - b).abs() < 1e-6);
        }
        // Speed keeps its own scale whatever the distribution scale.
        let speed = Grid::from_vec(1, 1, vec![1.5]).unwrap();
        let s = scale_target(&speed, Target::Speed, TargetScale::SqrtMax);
        assert_eq!(s.data(), &[0.5]);
    }
}
