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
    /// Speed only: a linear head `r` (speed / [`SPEED_SCALE_MPS`], no upper
    /// bound) and the mean absolute error over the cells where the ground
    /// truth saw someone pass ([`mae_loss`]), the cells and the error speed
    /// is scored by; its optimum in each cell is the median speed there.
    /// With a `prior` the network predicts a correction, `r = s_prior + f(x)`,
    /// `f`'s last layer starting at zero, as under `Poisson`.
    Mae { prior: Option<PriorKind> },
}

impl Objective {
    pub fn prior(self) -> Option<PriorKind> {
        match self {
            Objective::Paper => None,
            Objective::Poisson { prior } | Objective::Mae { prior } => prior,
        }
    }

    /// Whether the objective models distributions (`Poisson`), speed
    /// (`Mae`), or either (the paper's).
    pub fn fits(self, target: Target) -> bool {
        match self {
            Objective::Paper => true,
            Objective::Poisson { .. } => target.is_distribution(),
            Objective::Mae { .. } => !target.is_distribution(),
        }
    }
}

impl std::str::FromStr for Objective {
    type Err = String;
    /// `paper`, `poisson`, `poisson+class-prior`, `poisson+log-linear`, and
    /// the same three for `mae` (speed).
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        match s.split_once('+') {
            None if s == "paper" => Ok(Objective::Paper),
            None if s == "poisson" => Ok(Objective::Poisson { prior: None }),
            None if s == "mae" => Ok(Objective::Mae { prior: None }),
            Some(("poisson", prior)) => Ok(Objective::Poisson {
                prior: Some(prior.parse()?),
            }),
            Some(("mae", prior)) => Ok(Objective::Mae {
                prior: Some(prior.parse()?),
            }),
            _ => Err(format!(
                "unknown objective \"{s}\": use paper, poisson, poisson+class-prior, \
                 poisson+log-linear (distributions), or mae, mae+class-prior, mae+log-linear \
                 (speed)"
            )),
        }
    }
}

/// Scales one scene's target grid into training values (see [`TargetScale`]).
/// Speed is divided by [`SPEED_SCALE_MPS`] whatever `scale` says, and
/// capped at 1 only under the paper's objective, whose sigmoid reaches no
/// more.
pub fn scale_target(grid: &Grid, target: Target, scale: TargetScale, objective: Objective) -> Grid {
    let mut g = grid.clone();
    if target == Target::Speed {
        let cap = if objective == Objective::Paper {
            1.0
        } else {
            f32::INFINITY
        };
        g.data_mut()
            .iter_mut()
            .for_each(|v| *v = (*v / SPEED_SCALE_MPS).clamp(0.0, cap));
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
        Objective::Poisson { .. } | Objective::Mae { .. } => {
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

/// The mean absolute error of predicted speeds `r` against targets `y`
/// over the cells with `y > 0` (someone passed; elsewhere speed is
/// undefined and not scored). A batch with no such cell has loss 0.
pub fn mae_loss(r: Tensor<4>, target: Tensor<4>) -> Tensor<1> {
    let seen = target.clone().greater_elem(0.0).float();
    let cells = seen.clone().sum().clamp_min(1.0);
    ((r - target).abs() * seen).sum() / cells
}

/// The loss of a batch under `objective`: [`poisson_loss`], [`mae_loss`],
/// or the paper's ([`loss`]).
pub fn objective_loss(
    objective: Objective,
    kind: ModelKind,
    pred: Tensor<4>,
    target: Tensor<4>,
) -> Tensor<1> {
    match objective {
        Objective::Paper => loss(kind, pred, target),
        Objective::Poisson { .. } => poisson_loss(pred, target),
        Objective::Mae { .. } => mae_loss(pred, target),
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
        let paper = Objective::Paper;
        let mean = scale_target(&g, Target::Occupancy, TargetScale::Mean, paper);
        assert_eq!(mean.data(), &[0.0, 0.4, 1.6, 2.0]);
        let max = scale_target(&g, Target::Occupancy, TargetScale::Max, paper);
        assert_eq!(max.data(), &[0.0, 0.2, 0.8, 1.0]);
        let sum = scale_target(&g, Target::Occupancy, TargetScale::Sum, paper);
        assert!((sum.sum() - 1.0).abs() < 1e-6);
        let sqrt = scale_target(&g, Target::Occupancy, TargetScale::SqrtMax, paper);
        assert!((sqrt.data()[1] - 0.2f32.sqrt()).abs() < 1e-6);
        for (a, b) in sqrt.data().iter().zip(max.data()) {
            assert!((TargetScale::SqrtMax.unscale(*a) - b).abs() < 1e-6);
        }
        // Speed keeps its own scale whatever the distribution scale, capped
        // at the sigmoid's 1 only under the paper's objective.
        let speed = Grid::from_vec(3, 1, vec![1.5, 0.0, 7.5]).unwrap();
        let s = scale_target(&speed, Target::Speed, TargetScale::SqrtMax, paper);
        assert_eq!(s.data(), &[0.5, 0.0, 1.0]);
        let mae = Objective::Mae { prior: None };
        let s = scale_target(&speed, Target::Speed, TargetScale::Max, mae);
        assert_eq!(s.data(), &[0.5, 0.0, 2.5]);
    }

    /// The MAE loss by hand: only cells someone passed count, each by its
    /// absolute error; in a cell it is smallest at the target (the median of
    /// one value), and a batch nobody crossed costs nothing.
    #[test]
    fn mae_loss_scores_the_cells_someone_passed() {
        let device = Device::flex();
        let t =
            |v: &[f32]| Tensor::<4>::from_data(TensorData::new(v.to_vec(), [1, 1, 2, 2]), &device);
        let y = [0.5f32, 0.0, 1.5, 0.25];
        let at = |r: &[f32], y: &[f32]| mae_loss(t(r), t(y)).into_scalar::<f32>();
        // |0.7 - 0.5| + |1.0 - 1.5| + |0.25 - 0.25| over 3 cells; cell 1 unseen.
        let r = [0.7f32, 9.0, 1.0, 0.25];
        assert!((at(&r, &y) - 0.7 / 3.0).abs() < 1e-6);
        let mut elsewhere = r;
        elsewhere[1] = -4.0;
        assert_eq!(at(&elsewhere, &y), at(&r, &y));
        assert_eq!(at(&y, &y), 0.0);
        for d in [-0.1f32, 0.1] {
            let mut off = y;
            off[2] += d;
            assert!(at(&off, &y) > 0.0);
        }
        assert_eq!(at(&r, &[0.0; 4]), 0.0);
    }

    #[test]
    fn objectives_parse_and_fit_their_targets() {
        let mae: Objective = "mae+log-linear".parse().unwrap();
        assert_eq!(
            mae,
            Objective::Mae {
                prior: Some(PriorKind::LogLinear)
            }
        );
        assert_eq!("mae".parse(), Ok(Objective::Mae { prior: None }));
        assert!(mae.fits(Target::Speed) && !mae.fits(Target::Occupancy));
        let poisson: Objective = "poisson+class-prior".parse().unwrap();
        assert!(poisson.fits(Target::Stops) && !poisson.fits(Target::Speed));
        assert!(Objective::Paper.fits(Target::Speed));
        let err = "mse".parse::<Objective>().unwrap_err();
        assert!(err.contains("mae+log-linear"), "{err}");
    }
}
