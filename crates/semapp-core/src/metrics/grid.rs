//! Validation, normalisation and integer quantisation of the input grids.

use super::error::{GridRole, MetricsError};

/// Checks that both grids have `width * height` cells and returns that count.
pub(super) fn check_sizes(
    p_len: usize,
    q_len: usize,
    width: usize,
    height: usize,
) -> Result<usize, MetricsError> {
    match width.checked_mul(height) {
        Some(n) if n == p_len && n == q_len => Ok(n),
        _ => Err(MetricsError::SizeMismatch {
            width,
            height,
            p_len,
            q_len,
        }),
    }
}

/// Converts a grid to `f64`, rejecting negative and non-finite cells (checked
/// first so that NaN is reported as non-finite, not silently passed through).
pub(super) fn to_f64_checked<T: Copy + Into<f64>>(
    data: &[T],
    width: usize,
    grid: GridRole,
) -> Result<Vec<f64>, MetricsError> {
    data.iter()
        .enumerate()
        .map(|(i, &x)| checked_cell(x.into(), i, width, grid))
        .collect()
}

/// Cell `i` of a grid `width` cells wide, rejected (with its row and
/// column) if negative or not finite.
pub(super) fn checked_cell(
    value: f64,
    i: usize,
    width: usize,
    grid: GridRole,
) -> Result<f64, MetricsError> {
    let (row, col) = (i / width.max(1), i % width.max(1));
    if !value.is_finite() {
        return Err(MetricsError::NonFiniteValue {
            grid,
            row,
            col,
            value,
        });
    }
    if value < 0.0 {
        return Err(MetricsError::NegativeValue {
            grid,
            row,
            col,
            value,
        });
    }
    Ok(value)
}

/// Compensated (Neumaier) sum: the grids can have 10^5 cells of very
/// different magnitudes, and the normalisation should not depend on order.
pub(super) fn accurate_sum(values: impl IntoIterator<Item = f64>) -> f64 {
    let mut sum = 0.0f64;
    let mut comp = 0.0f64;
    for x in values {
        let t = sum + x;
        if sum.abs() >= x.abs() {
            comp += (sum - t) + x;
        } else {
            comp += (x - t) + sum;
        }
        sum = t;
    }
    sum + comp
}

/// Scales a validated (non-negative, finite) grid in place to sum 1.
pub(super) fn normalise_in_place(values: &mut [f64], grid: GridRole) -> Result<(), MetricsError> {
    let mut total = accurate_sum(values.iter().copied());
    if !total.is_finite() {
        // Values near f64::MAX overflow the sum (the compensation then turns
        // it into NaN): bring them into range first.
        let max = values.iter().copied().fold(0.0f64, f64::max);
        values.iter_mut().for_each(|x| *x /= max);
        total = accurate_sum(values.iter().copied());
    }
    if total <= 0.0 {
        return Err(MetricsError::EmptyDistribution { grid });
    }
    values.iter_mut().for_each(|x| *x /= total);
    Ok(())
}

/// Validates both grids (sizes, then P's cells, then Q's) and returns them
/// as `f64` without normalising.
pub(super) fn validated_pair<P, Q>(
    p: &[P],
    q: &[Q],
    width: usize,
    height: usize,
) -> Result<(Vec<f64>, Vec<f64>), MetricsError>
where
    P: Copy + Into<f64>,
    Q: Copy + Into<f64>,
{
    check_sizes(p.len(), q.len(), width, height)?;
    let p = to_f64_checked(p, width, GridRole::GroundTruth)?;
    let q = to_f64_checked(q, width, GridRole::Prediction)?;
    Ok((p, q))
}

/// Validates both grids and normalises each to sum 1.
pub(super) fn normalised_pair<P, Q>(
    p: &[P],
    q: &[Q],
    width: usize,
    height: usize,
) -> Result<(Vec<f64>, Vec<f64>), MetricsError>
where
    P: Copy + Into<f64>,
    Q: Copy + Into<f64>,
{
    let (mut p, mut q) = validated_pair(p, q, width, height)?;
    normalise_in_place(&mut p, GridRole::GroundTruth)?;
    normalise_in_place(&mut q, GridRole::Prediction)?;
    Ok((p, q))
}

/// Quantises a normalised distribution to non-negative integers that sum to
/// exactly `total` (largest-remainder method).
///
/// Exact integer masses let the network simplex run in exact `i64`
/// arithmetic: no tolerance, no cycling from rounding noise. Only cells with
/// positive mass receive or lose units, so the support is never enlarged.
/// Each cell moves by less than one unit (plus the tiny excess caused by the
/// input not summing to exactly 1 in floating point), so with `total = 2^50`
/// the quantised distribution is within `n_cells / 2^50` of the input in L1.
pub(super) fn quantise(p: &[f64], total: i64) -> Vec<i64> {
    let scale = total as f64;
    let mut units = Vec::with_capacity(p.len());
    let mut remainder = Vec::with_capacity(p.len());
    let mut assigned: i64 = 0;
    for &x in p {
        let y = x * scale;
        let f = y.floor();
        units.push(f as i64);
        remainder.push(y - f);
        assigned += f as i64;
    }
    let mut deficit = total - assigned;
    if deficit == 0 {
        return units;
    }
    let mut order: Vec<usize> = (0..p.len()).filter(|&i| p[i] > 0.0).collect();
    // Largest remainder first; index as tie-break keeps the result deterministic.
    order.sort_unstable_by(|&a, &b| remainder[b].total_cmp(&remainder[a]).then(a.cmp(&b)));
    if deficit > 0 {
        // `order` is non-empty: the distribution has positive mass.
        for &i in order.iter().cycle() {
            if deficit == 0 {
                break;
            }
            units[i] += 1;
            deficit -= 1;
        }
    } else {
        // Rounding pushed the sum over `total`: take units back from the
        // cells with the smallest remainders.
        while deficit < 0 {
            for &i in order.iter().rev() {
                if deficit == 0 {
                    break;
                }
                if units[i] > 0 {
                    units[i] -= 1;
                    deficit += 1;
                }
            }
        }
    }
    units
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quantise_sums_exactly_and_keeps_support() {
        let p = [0.1, 0.0, 0.2, 0.3, 0.4, 0.0];
        for total in [7i64, 1000, 1 << 40, 1 << 50] {
            let u = quantise(&p, total);
            assert_eq!(u.iter().sum::<i64>(), total);
            for (x, k) in p.iter().zip(&u) {
                if *x == 0.0 {
                    assert_eq!(*k, 0);
                }
                assert!((*k as f64 - x * total as f64).abs() <= 1.0 + 1e-9);
            }
        }
    }

    #[test]
    fn quantise_handles_sums_slightly_above_one() {
        // Sums to a bit more than 1 in floating point.
        let p = [1.0 / 3.0 + 1e-15, 1.0 / 3.0 + 1e-15, 1.0 / 3.0 + 1e-15];
        let u = quantise(&p, 1 << 50);
        assert_eq!(u.iter().sum::<i64>(), 1 << 50);
        let u = quantise(&p, 2);
        assert_eq!(u.iter().sum::<i64>(), 2);
    }

    #[test]
    fn normalise_rejects_zero_and_handles_huge_values() {
        let mut z = vec![0.0; 4];
        assert_eq!(
            normalise_in_place(&mut z, GridRole::Prediction),
            Err(MetricsError::EmptyDistribution {
                grid: GridRole::Prediction
            })
        );
        let mut big = vec![f64::MAX, f64::MAX, 0.0, f64::MAX];
        normalise_in_place(&mut big, GridRole::GroundTruth).unwrap();
        assert!((big[0] - 1.0 / 3.0).abs() < 1e-15);
        assert_eq!(big[2], 0.0);
    }

    #[test]
    fn accurate_sum_is_compensated() {
        let v = [1e16, 1.0, -1e16, 1.0];
        assert_eq!(accurate_sum(v), 2.0);
    }
}
