//! Errors of a predicted speed map.
//!
//! Speed is not a distribution: it says how fast people go where they go.
//! It is therefore scored only on the cells where the ground truth saw
//! someone pass (speed > 0), in m/s; where people walk at all is the
//! occupancy's business.

use super::error::{GridRole, MetricsError};
use super::scores::same_shape;
use crate::grid::Grid;

/// Errors over the cells with observed speed, m/s.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SpeedErrors {
    /// Cells with observed speed (the ones scored).
    pub cells: usize,
    /// Mean absolute error.
    pub mae: f64,
    /// Root mean squared error.
    pub rmse: f64,
    /// Mean of prediction minus truth (negative: too slow).
    pub bias: f64,
}

/// Scores a speed prediction against the ground truth on the cells whose
/// ground truth is positive.
pub fn speed_errors(truth: &Grid, prediction: &Grid) -> Result<SpeedErrors, MetricsError> {
    let (w, _) = same_shape(truth, prediction)?;
    let (mut n, mut abs, mut sq, mut sum) = (0usize, 0f64, 0f64, 0f64);
    for (i, (&t, &p)) in truth.data().iter().zip(prediction.data()).enumerate() {
        for (grid, v) in [(GridRole::GroundTruth, t), (GridRole::Prediction, p)] {
            let (row, col) = (i / w, i % w);
            if !v.is_finite() {
                return Err(MetricsError::NonFiniteValue {
                    grid,
                    row,
                    col,
                    value: v as f64,
                });
            }
            if v < 0.0 {
                return Err(MetricsError::NegativeValue {
                    grid,
                    row,
                    col,
                    value: v as f64,
                });
            }
        }
        if t > 0.0 {
            let d = p as f64 - t as f64;
            n += 1;
            abs += d.abs();
            sq += d * d;
            sum += d;
        }
    }
    if n == 0 {
        return Err(MetricsError::NoObservedSpeed);
    }
    let nf = n as f64;
    Ok(SpeedErrors {
        cells: n,
        mae: abs / nf,
        rmse: (sq / nf).sqrt(),
        bias: sum / nf,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn errors_on_observed_cells_only() {
        // Observed cells: 1.0 and 2.0 m/s; predicted 1.5 and 1.0; the
        // unobserved cell (truth 0) predicted 9 does not count.
        let truth = Grid::from_vec(3, 1, vec![1.0, 0.0, 2.0]).unwrap();
        let pred = Grid::from_vec(3, 1, vec![1.5, 9.0, 1.0]).unwrap();
        let e = speed_errors(&truth, &pred).unwrap();
        assert_eq!(e.cells, 2);
        assert!((e.mae - 0.75).abs() < 1e-12);
        assert!((e.rmse - (0.625f64).sqrt()).abs() < 1e-12);
        assert!((e.bias - (-0.25)).abs() < 1e-12);
        // A perfect prediction has no error.
        let e = speed_errors(&truth, &truth).unwrap();
        assert_eq!((e.mae, e.rmse, e.bias), (0.0, 0.0, 0.0));
    }

    #[test]
    fn rejects_bad_input() {
        let truth = Grid::from_vec(2, 1, vec![1.0, 0.0]).unwrap();
        let nan = Grid::from_vec(2, 1, vec![f32::NAN, 0.0]).unwrap();
        assert!(matches!(
            speed_errors(&truth, &nan),
            Err(MetricsError::NonFiniteValue {
                grid: GridRole::Prediction,
                ..
            })
        ));
        let empty = Grid::zeros(2, 1);
        assert!(speed_errors(&empty, &truth).is_err());
        assert!(speed_errors(&truth, &Grid::zeros(1, 2)).is_err());
    }
}
