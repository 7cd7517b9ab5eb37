//! All metrics of one prediction at once, as reports print them.

use std::fmt;

use super::{
    kl_divergence, paper_emd, reverse_kl, spatial_emd, GroundDistance, MetricsError, SpatialEmd,
    PAPER_EPS,
};
use crate::grid::Grid;

/// KL, reverse KL, the paper's histogram EMD and the spatial EMD of one
/// prediction Q against ground truth P.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Scores {
    /// KL(P‖Q), nats, the paper's zero handling.
    pub kl: f64,
    /// KL(Q‖P), nats.
    pub reverse_kl: f64,
    /// The paper's "EMD" between 8-bit value histograms (ignores where mass is).
    pub paper_emd: f64,
    /// Earth mover's distance in metres over the grid.
    pub spatial_emd: SpatialEmd,
}

/// Scores `prediction` against `truth` (same grid, both normalised to sum 1 first).
pub fn score(
    truth: &Grid,
    prediction: &Grid,
    cell_m: f64,
    ground: GroundDistance,
) -> Result<Scores, MetricsError> {
    let (w, h) = same_shape(truth, prediction)?;
    let (p, q) = (truth.data(), prediction.data());
    Ok(Scores {
        kl: kl_divergence(p, q, w, h, PAPER_EPS)?,
        reverse_kl: reverse_kl(p, q, w, h, PAPER_EPS)?,
        paper_emd: paper_emd(p, q, w, h)?,
        spatial_emd: spatial_emd(p, q, w, h, cell_m, ground)?,
    })
}

/// The common `(width, height)` of ground truth and prediction.
pub fn same_shape(truth: &Grid, prediction: &Grid) -> Result<(usize, usize), MetricsError> {
    let (w, h) = (truth.width(), truth.height());
    if (prediction.width(), prediction.height()) != (w, h) {
        return Err(MetricsError::ShapeMismatch {
            p_width: w,
            p_height: h,
            q_width: prediction.width(),
            q_height: prediction.height(),
        });
    }
    Ok((w, h))
}

impl Scores {
    pub fn to_json(&self) -> serde_json::Value {
        serde_json::json!({
            "kl": self.kl,
            "reverse_kl": self.reverse_kl,
            "paper_emd": self.paper_emd,
            "spatial_emd_m": self.spatial_emd.metres,
            "spatial_emd_method": self.spatial_emd.method.to_string(),
            "spatial_emd_exact": self.spatial_emd.method.is_exact(),
            "spatial_emd_bound_m": self.spatial_emd.bound_m,
        })
    }
}

impl fmt::Display for Scores {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(f, "KL(P||Q)     {:.4}", self.kl)?;
        writeln!(f, "KL(Q||P)     {:.4}", self.reverse_kl)?;
        writeln!(
            f,
            "paper EMD    {:.4}  (8-bit value histograms; ignores where the mass is)",
            self.paper_emd
        )?;
        write!(f, "spatial EMD  {:.3}", self.spatial_emd)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scores_of_a_shifted_impulse() {
        let mut p = Grid::zeros(3, 1);
        let mut q = Grid::zeros(3, 1);
        p.set(0, 0, 1.0);
        q.set(2, 0, 2.0);
        let s = score(&p, &q, 0.5, GroundDistance::Manhattan).unwrap();
        // Mass moves two cells of 0.5 m.
        assert!((s.spatial_emd.metres - 1.0).abs() < 1e-9);
        // KL(P||Q) = 1 * ln(1 / eps) (zeros -> eps, not renormalised) + 2 * eps * ln(1) ...
        let eps = PAPER_EPS;
        let expect = (1.0f64 / eps).ln() + eps * (eps / eps).ln() + eps * (eps / 1.0).ln();
        assert!((s.kl - expect).abs() < 1e-9, "{} vs {expect}", s.kl);
        assert!((s.kl - s.reverse_kl).abs() < 1e-9);
        assert!(s.to_string().contains("spatial EMD  1.000 m (exact"));
        let wrong = Grid::zeros(1, 3);
        assert!(matches!(
            score(&p, &wrong, 0.5, GroundDistance::Manhattan),
            Err(MetricsError::ShapeMismatch { .. })
        ));
    }
}
