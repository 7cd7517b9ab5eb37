//! Kullback–Leibler divergence as computed in the paper.

use super::error::MetricsError;
use super::grid::{accurate_sum, normalised_pair};

/// The `eps` the paper substituted for exact zeros before taking logarithms.
pub const PAPER_EPS: f64 = 1e-12;

/// KL(P || Q) in nats, computed the way the paper did, so that numbers can be
/// compared with its tables.
///
/// Both grids are normalised to sum 1, then every exact zero (in P or in Q) is
/// replaced by `eps` **without renormalising afterwards**, and
/// `sum_i p_i * ln(p_i / q_i)` is returned. Replacing zeros keeps the value
/// finite where the prediction misses ground-truth mass (each such cell costs
/// about `p_i * ln(p_i / eps)`), and cells where P is zero contribute only
/// `eps * ln(eps / q_i)`, which is negligible. Because the result is not
/// renormalised, it is not exactly a KL divergence between two distributions
/// (it can even be very slightly negative when P and Q nearly agree); use
/// [`PAPER_EPS`] to reproduce the paper.
///
/// `p` is the ground truth and `q` the prediction, both row-major grids of
/// `width * height` cells (`f32` or `f64`).
///
/// # Errors
/// [`MetricsError`] if the sizes differ, a cell is negative or non-finite, a
/// grid sums to zero, or `eps` is not positive and finite.
pub fn kl_divergence<P, Q>(
    p: &[P],
    q: &[Q],
    width: usize,
    height: usize,
    eps: f64,
) -> Result<f64, MetricsError>
where
    P: Copy + Into<f64>,
    Q: Copy + Into<f64>,
{
    check_eps(eps)?;
    let (p, q) = normalised_pair(p, q, width, height)?;
    Ok(kl_normalised(&p, &q, eps))
}

/// KL(Q || P), the reverse divergence, with the same zero handling as
/// [`kl_divergence`]. It penalises predicted mass where the ground truth has
/// none (false positives), whereas the forward divergence penalises missed
/// ground truth; reporting both shows which kind of error dominates.
///
/// The arguments keep their roles (`p` ground truth, `q` prediction), so
/// errors still name the right grid.
///
/// # Errors
/// As [`kl_divergence`].
pub fn reverse_kl<P, Q>(
    p: &[P],
    q: &[Q],
    width: usize,
    height: usize,
    eps: f64,
) -> Result<f64, MetricsError>
where
    P: Copy + Into<f64>,
    Q: Copy + Into<f64>,
{
    check_eps(eps)?;
    let (p, q) = normalised_pair(p, q, width, height)?;
    Ok(kl_normalised(&q, &p, eps))
}

fn check_eps(eps: f64) -> Result<(), MetricsError> {
    if eps.is_finite() && eps > 0.0 {
        Ok(())
    } else {
        Err(MetricsError::InvalidParameter {
            name: "eps",
            value: eps,
            expected: "positive and finite",
        })
    }
}

/// `sum a_i ln(a_i / b_i)` over normalised inputs with zeros replaced by `eps`.
fn kl_normalised(a: &[f64], b: &[f64], eps: f64) -> f64 {
    let fix = |x: f64| if x == 0.0 { eps } else { x };
    accurate_sum(a.iter().zip(b).map(|(&x, &y)| {
        let (x, y) = (fix(x), fix(y));
        x * (x / y).ln()
    }))
}
