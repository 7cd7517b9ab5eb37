//! Summary statistics for paired comparisons across test maps.

/// Mean, population std (as the paper reports) and sample std.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Summary {
    pub n: usize,
    pub mean: f64,
    pub std_population: f64,
    pub std_sample: f64,
}

pub fn summarize(values: &[f64]) -> Summary {
    let n = values.len();
    if n == 0 {
        return Summary {
            n,
            mean: f64::NAN,
            std_population: f64::NAN,
            std_sample: f64::NAN,
        };
    }
    let mean = values.iter().sum::<f64>() / n as f64;
    let ss: f64 = values.iter().map(|v| (v - mean).powi(2)).sum();
    Summary {
        n,
        mean,
        std_population: (ss / n as f64).sqrt(),
        std_sample: if n > 1 {
            (ss / (n - 1) as f64).sqrt()
        } else {
            f64::NAN
        },
    }
}

/// Two-sided Wilcoxon signed-rank test of paired samples `a` and `b`.
///
/// Zero differences are dropped (Wilcoxon's convention) and tied absolute
/// differences get their average rank. The p-value is exact (all 2^n sign
/// patterns) for up to 20 non-zero pairs, and from the normal approximation
/// with tie correction beyond. Returns `None` when no pair differs.
pub fn wilcoxon_signed_rank(a: &[f64], b: &[f64]) -> Option<f64> {
    let d: Vec<f64> = a
        .iter()
        .zip(b)
        .map(|(x, y)| x - y)
        .filter(|d| *d != 0.0 && d.is_finite())
        .collect();
    let n = d.len();
    if n == 0 {
        return None;
    }
    let mut idx: Vec<usize> = (0..n).collect();
    idx.sort_by(|&i, &j| d[i].abs().total_cmp(&d[j].abs()));
    let mut ranks = vec![0f64; n];
    let mut i = 0;
    while i < n {
        let mut j = i;
        while j + 1 < n && d[idx[j + 1]].abs() == d[idx[i]].abs() {
            j += 1;
        }
        let r = (i + j) as f64 / 2.0 + 1.0;
        for k in i..=j {
            ranks[idx[k]] = r;
        }
        i = j + 1;
    }
    let w_plus: f64 = (0..n).filter(|&k| d[k] > 0.0).map(|k| ranks[k]).sum();
    let total = n as f64 * (n as f64 + 1.0) / 2.0;
    let stat = w_plus.min(total - w_plus);
    if n <= 20 {
        // Exact: count sign patterns whose smaller rank sum is <= the observed one.
        let mut extreme = 0u64;
        for mask in 0u64..(1u64 << n) {
            let s: f64 = (0..n)
                .filter(|&k| mask >> k & 1 == 1)
                .map(|k| ranks[k])
                .sum();
            if s.min(total - s) <= stat + 1e-9 {
                extreme += 1;
            }
        }
        return Some((extreme as f64 / (1u64 << n) as f64).min(1.0));
    }
    let mean = total / 2.0;
    let mut var = n as f64 * (n as f64 + 1.0) * (2.0 * n as f64 + 1.0) / 24.0;
    // Tie correction: subtract sum(t^3 - t) / 48 over tie groups.
    let mut k = 0;
    while k < n {
        let mut j = k;
        while j + 1 < n && d[idx[j + 1]].abs() == d[idx[k]].abs() {
            j += 1;
        }
        let t = (j - k + 1) as f64;
        var -= (t * t * t - t) / 48.0;
        k = j + 1;
    }
    let z = (stat - mean + 0.5) / var.sqrt(); // continuity correction
    Some((2.0 * normal_cdf(z)).min(1.0))
}

/// Standard normal CDF (Abramowitz-Stegun 7.1.26 erf, |error| < 1.5e-7).
fn normal_cdf(z: f64) -> f64 {
    let x = z / std::f64::consts::SQRT_2;
    let t = 1.0 / (1.0 + 0.3275911 * x.abs());
    let y = 1.0
        - (((((1.061405429 * t - 1.453152027) * t) + 1.421413741) * t - 0.284496736) * t
            + 0.254829592)
            * t
            * (-x * x).exp();
    let erf = if x >= 0.0 { y } else { -y };
    0.5 * (1.0 + erf)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn summary_by_hand() {
        let s = summarize(&[1.0, 2.0, 3.0, 4.0]);
        assert_eq!(s.mean, 2.5);
        assert!((s.std_population - 1.25f64.sqrt()).abs() < 1e-12);
        assert!((s.std_sample - (5.0f64 / 3.0).sqrt()).abs() < 1e-12);
    }

    #[test]
    fn wilcoxon_exact_values() {
        // All 5 differences positive: only 2 of 32 patterns are as extreme -> p = 2/32.
        let a = [2.0, 3.0, 4.0, 5.0, 6.0];
        let b = [1.0, 1.0, 1.0, 1.0, 1.0];
        assert!((wilcoxon_signed_rank(&a, &b).unwrap() - 0.0625).abs() < 1e-12);
        // scipy.stats.wilcoxon([1, -2, 3, -4, 5, 6], zeros) gives p = 0.4375 (exact).
        let a = [1.0, -2.0, 3.0, -4.0, 5.0, 6.0];
        let z = [0.0; 6];
        assert!((wilcoxon_signed_rank(&a, &z).unwrap() - 0.4375).abs() < 1e-12);
        assert_eq!(wilcoxon_signed_rank(&[1.0, 2.0], &[1.0, 2.0]), None);
        // Symmetric in its arguments.
        let x = [0.3, 0.5, 0.2, 0.9, 0.4, 0.7, 0.1];
        let y = [0.35, 0.45, 0.3, 0.6, 0.5, 0.2, 0.15];
        assert_eq!(wilcoxon_signed_rank(&x, &y), wilcoxon_signed_rank(&y, &x));
    }

    #[test]
    fn normal_approximation_is_close_to_exact_at_the_boundary() {
        let a: Vec<f64> = (0..20).map(|i| (i as f64 * 0.37).sin()).collect();
        let b = vec![0.0; 20];
        let exact = wilcoxon_signed_rank(&a, &b).unwrap();
        let mut a21 = a.clone();
        a21.push(0.001);
        let mut b21 = b.clone();
        b21.push(0.0);
        let approx = wilcoxon_signed_rank(&a21, &b21).unwrap();
        assert!((exact - approx).abs() < 0.08, "{exact} vs {approx}");
        assert!((normal_cdf(0.0) - 0.5).abs() < 1e-7);
        assert!((normal_cdf(1.959964) - 0.975).abs() < 1e-6);
    }
}
