//! The "EMD" of the paper: a 1-D Wasserstein distance between pixel-count
//! histograms of 8-bit quantised maps.

use super::error::{GridRole, MetricsError};
use super::grid::validated_pair;

/// The paper's "EMD", reproduced so that its numbers can be compared.
///
/// Each map is quantised to 8 bits by its own maximum,
/// `v = floor(x / max * 255)` (what numpy's `.astype(np.uint8)` does: it
/// truncates), the 256-bin histogram of pixel counts is taken (bin `k` =
/// number of cells whose quantised value is `k`), and
/// `scipy.stats.wasserstein_distance(hist_p, hist_q)` is returned. SciPy
/// treats the two histograms as 256 *sample values* each, so the result is
/// the mean absolute difference of the two sorted count arrays.
///
/// **This ignores where the mass is**: any permutation of the cells of either
/// map gives the same value, and so does any rescaling. It compares the
/// shapes of the two value histograms, not the spatial distributions; use
/// [`spatial_emd`](super::spatial_emd) for a transport distance in metres.
///
/// The quantisation is computed in `f64` on the values as given (dividing by
/// the maximum, then multiplying by 255, as numpy would in `float64`). A
/// `float32` numpy pipeline can put a cell lying exactly on a bin boundary
/// into the neighbouring bin.
///
/// # Errors
/// [`MetricsError`] if the sizes differ, a cell is negative or non-finite, or
/// a grid is all zero.
pub fn paper_emd<P, Q>(p: &[P], q: &[Q], width: usize, height: usize) -> Result<f64, MetricsError>
where
    P: Copy + Into<f64>,
    Q: Copy + Into<f64>,
{
    let (p, q) = validated_pair(p, q, width, height)?;
    let mut hp = u8_count_histogram(&p, GridRole::GroundTruth)?;
    let mut hq = u8_count_histogram(&q, GridRole::Prediction)?;
    hp.sort_unstable();
    hq.sort_unstable();
    let total: u64 = hp.iter().zip(&hq).map(|(a, b)| a.abs_diff(*b)).sum();
    Ok(total as f64 / 256.0)
}

/// Counts of each 8-bit value after quantising by the grid's own maximum.
pub(super) fn u8_count_histogram(
    values: &[f64],
    grid: GridRole,
) -> Result<[u64; 256], MetricsError> {
    let max = values.iter().copied().fold(0.0f64, f64::max);
    if max <= 0.0 {
        return Err(MetricsError::EmptyDistribution { grid });
    }
    let mut hist = [0u64; 256];
    for &x in values {
        // `as u8` saturates and truncates towards zero, like numpy's cast for
        // values in [0, 255]; x <= max keeps the product <= 255.
        let v = (x / max * 255.0) as u8;
        hist[usize::from(v)] += 1;
    }
    Ok(hist)
}
