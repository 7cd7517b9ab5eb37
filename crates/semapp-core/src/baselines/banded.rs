//! A network's prior on a map too large to hold: evaluated band by band of
//! rows, after passes over the map for the normalisers its distribution
//! needs (the class prior's total density; the log-linear model's
//! log-partition function).

use super::{BaselineError, ClassPrior, LogLinear, NetworkPrior, PRIOR_FLOOR};
use crate::dataset::SemanticRows;

/// Rows read at a time by the normalising passes.
const PASS_ROWS: usize = 256;

/// [`NetworkPrior::log_intensity`] of one map, a band of rows at a time.
pub struct BandedPrior<'a> {
    prior: &'a NetworkPrior,
    cell_m: f64,
    cells: f64,
    /// The class prior's unnormalised density summed over the map (the
    /// class prior itself, or the log-linear model's base).
    class_total: Option<f64>,
    /// `ln Σ exp(z)` of the log-linear predictor over the map.
    log_partition: f64,
}

impl NetworkPrior {
    /// Prepares band-wise evaluation on the map `rows` (cells of `cell_m`):
    /// one pass over the map for the class prior, two for the log-linear
    /// model (one more with a class-prior base).
    pub fn banded<'a>(
        &'a self,
        rows: &mut dyn SemanticRows,
        cell_m: f64,
    ) -> Result<BandedPrior<'a>, BaselineError> {
        let (_, w, h) = rows.shape();
        if let NetworkPrior::LogLinear(ll) = self {
            if ll.config.routes.is_some() {
                return Err(BaselineError::RoutesNeedWholeMap);
            }
        }
        let base = match self {
            NetworkPrior::ClassPrior(p) => Some(p),
            NetworkPrior::LogLinear(p) => p.base.as_ref(),
        };
        let class_total = match base {
            Some(cp) => Some(class_total(cp, rows)?),
            None => None,
        };
        let mut banded = BandedPrior {
            prior: self,
            cell_m,
            cells: (w * h) as f64,
            class_total,
            log_partition: 0.0,
        };
        if let NetworkPrior::LogLinear(ll) = self {
            let mut lse = LogSumExp::default();
            for r0 in (0..h).step_by(PASS_ROWS) {
                banded
                    .linear(ll, rows, r0, (r0 + PASS_ROWS).min(h))?
                    .into_iter()
                    .for_each(|z| lse.add(z));
            }
            banded.log_partition = lse.value();
        }
        Ok(banded)
    }
}

/// `ln Σ exp(z)` of values seen one at a time: the running maximum
/// rescales the sum, so nothing overflows and nothing is kept.
#[derive(Debug, Clone, Copy)]
pub(crate) struct LogSumExp {
    pub(crate) max: f64,
    pub(crate) sum: f64,
}

impl Default for LogSumExp {
    fn default() -> Self {
        Self {
            max: f64::NEG_INFINITY,
            sum: 0.0,
        }
    }
}

impl LogSumExp {
    pub(crate) fn add(&mut self, z: f64) {
        if z > self.max {
            self.sum = self.sum * (self.max - z).exp() + 1.0;
            self.max = z;
        } else {
            self.sum += (z - self.max).exp();
        }
    }

    pub(crate) fn value(&self) -> f64 {
        self.max + self.sum.ln()
    }
}

/// `Σ_i Σ_c fraction_ci density_c` over the map, as [`ClassPrior::predict`] sums it.
fn class_total(cp: &ClassPrior, rows: &mut dyn SemanticRows) -> Result<f64, BaselineError> {
    let (_, _, h) = rows.shape();
    let mut total = 0f64;
    for r0 in (0..h).step_by(PASS_ROWS) {
        let band = rows.rows(r0, (r0 + PASS_ROWS).min(h))?;
        total += cp
            .unnormalised(&band)
            .iter()
            .map(|&v| v as f64)
            .sum::<f64>();
    }
    Ok(total)
}

impl BandedPrior<'_> {
    /// The floored class-prior distribution of rows `band`'s cells, given
    /// the map's total (as [`ClassPrior::predict`] then [`NetworkPrior::log_intensity`]).
    fn class_distribution(&self, cp: &ClassPrior, band: &crate::grid::Layers) -> Vec<f32> {
        let inv = (1.0 / self.class_total.unwrap_or(1.0)) as f32;
        cp.unnormalised(band).into_iter().map(|v| v * inv).collect()
    }

    /// The log-linear predictor of map rows `r0..r1` (reading the halo it needs).
    fn linear(
        &self,
        ll: &LogLinear,
        rows: &mut dyn SemanticRows,
        r0: usize,
        r1: usize,
    ) -> Result<Vec<f64>, BaselineError> {
        let (_, _, h) = rows.shape();
        let halo = ll.halo_cells(self.cell_m);
        let (b0, b1) = (r0.saturating_sub(halo), (r1 + halo).min(h));
        let band = rows.rows(b0, b1)?;
        let interior = r0 - b0..r1 - b0;
        let offset: Vec<f64> = match &ll.base {
            None => vec![0.0; interior.len() * band.width()],
            Some(cp) => {
                let w = band.width();
                self.class_distribution(cp, &band)[interior.start * w..interior.end * w]
                    .iter()
                    .map(|&q| ((1.0 - PRIOR_FLOOR) * q as f64 + PRIOR_FLOOR / self.cells).ln())
                    .collect()
            }
        };
        Ok(ll.linear_rows(&band, interior, self.cell_m, &offset))
    }

    /// `ln(N q_i)` of the floored prior for map rows `r0..r1`, row-major:
    /// [`NetworkPrior::log_intensity`] of the whole map, restricted to them.
    pub fn log_intensity_rows(
        &self,
        rows: &mut dyn SemanticRows,
        r0: usize,
        r1: usize,
    ) -> Result<Vec<f32>, BaselineError> {
        let q: Vec<f32> = match self.prior {
            NetworkPrior::ClassPrior(cp) => self.class_distribution(cp, &rows.rows(r0, r1)?),
            NetworkPrior::LogLinear(ll) => self
                .linear(ll, rows, r0, r1)?
                .into_iter()
                .map(|z| (z - self.log_partition).exp() as f32)
                .collect(),
        };
        let n = self.cells;
        Ok(q.into_iter()
            .map(|v| (n * ((1.0 - PRIOR_FLOOR) * v as f64 + PRIOR_FLOOR / n)).ln() as f32)
            .collect())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::baselines::{LogLinearConfig, PriorKind};
    use crate::dataset::{Scene, Target};
    use crate::grid::Layers;

    /// A small scene with varied class fractions and a ground truth.
    fn scene(name: &str, seed: u64, w: usize, h: usize) -> Scene {
        let mut s = crate::dataset::tests::tiny_scene(name);
        let c = s.semantics.channels();
        let mut state = seed | 1;
        let mut next = move || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            (state % 1000) as f32 / 1000.0
        };
        let mut sem = Layers::zeros(c, w, h);
        let mut gt = crate::grid::Grid::zeros(w, h);
        for i in 0..w * h {
            let k = (i / 3 + i % w / 5) % c;
            let f = next();
            sem.channel_mut(k)[i] = f;
            sem.channel_mut((k + 1) % c)[i] = 1.0 - f;
            gt.data_mut()[i] = if k.is_multiple_of(2) { next() } else { 0.0 };
        }
        gt.normalize_sum();
        s.meta.width = w;
        s.meta.height = h;
        s.meta.cell_m = 0.5;
        s.semantics = sem;
        s.occupancy = Some(gt);
        s.speed = None;
        s.reference = None;
        s
    }

    #[test]
    fn banded_priors_equal_the_whole_map_ones() {
        let train = [scene("a", 3, 23, 19), scene("b", 5, 17, 21)];
        let refs: Vec<&Scene> = train.iter().collect();
        let test = scene("t", 11, 29, 31);
        for (kind, on_class_prior) in [
            (PriorKind::ClassPrior, false),
            (PriorKind::LogLinear, false),
            (PriorKind::LogLinear, true),
        ] {
            let config = LogLinearConfig {
                radii_m: vec![1.0, 2.5],
                on_class_prior,
                ..LogLinearConfig::default()
            };
            let prior = NetworkPrior::fit(kind, &refs, Target::Occupancy, &config).unwrap();
            let whole = prior.log_intensity(&test).unwrap();
            let (lo, hi) = whole
                .data()
                .iter()
                .fold((f32::MAX, f32::MIN), |(a, b), &v| (a.min(v), b.max(v)));
            assert!(
                hi - lo > 0.1,
                "{kind:?}: a flat prior tests nothing ({lo}..{hi})"
            );
            let mut rows = &test.semantics;
            let banded = prior.banded(&mut rows, test.meta.cell_m).unwrap();
            // Bands of every height, including ones thinner than the halo.
            for band in [1, 4, 7, 31] {
                let mut got = Vec::new();
                for r0 in (0..31).step_by(band) {
                    got.extend(
                        banded
                            .log_intensity_rows(&mut rows, r0, (r0 + band).min(31))
                            .unwrap(),
                    );
                }
                for (i, (a, b)) in got.iter().zip(whole.data()).enumerate() {
                    assert!(
                        (a - b).abs() <= 1e-5 * (1.0 + b.abs()),
                        "{kind:?} band {band} cell {i}: {a} vs {b}"
                    );
                }
                assert_eq!(got.len(), whole.len());
            }
        }
    }

    /// Route features need the whole map: a banded prior with them is
    /// refused, not computed band by band into something else.
    #[test]
    fn a_prior_with_routes_is_never_banded() {
        let train = [scene("a", 3, 23, 19), scene("b", 5, 17, 21)];
        let refs: Vec<&Scene> = train.iter().collect();
        let test = scene("t", 11, 29, 31);
        let config = LogLinearConfig {
            routes: Some(crate::baselines::RouteConfig::default()),
            ..LogLinearConfig::default()
        };
        let prior =
            NetworkPrior::fit(PriorKind::LogLinear, &refs, Target::Occupancy, &config).unwrap();
        assert!(prior.log_intensity(&test).is_ok(), "the whole map is fine");
        let mut rows = &test.semantics;
        assert!(matches!(
            prior.banded(&mut rows, test.meta.cell_m),
            Err(BaselineError::RoutesNeedWholeMap)
        ));
    }
}
