//! The log-linear model of context: a non-neural contender that knows more
//! than the class fractions of a cell. Each cell is described by its class
//! fractions and by the same fractions averaged over squares of several
//! radii around it (how much road, grass or entrance lies within 1, 2, 4,
//! 8, 16 m), and the model is
//!
//! ```text
//! q_i = exp(θ · x_i) / Σ_j exp(θ · x_j)        (over one map's cells)
//! ```
//!
//! fitted by maximum likelihood on the training maps: it minimises
//! `Σ_maps KL(P_m ‖ Q_m) / maps + λ/2 ‖θ‖²`, the score itself, by Newton's
//! method (the objective is convex). Features are standardised over the
//! training cells, so λ weighs every feature alike, and a test map's
//! features are clipped to the range seen in training: a linear predictor
//! extrapolated to a mix of classes no training map showed puts all the
//! mass on a few cells. The multinomial
//! likelihood per map is the Poisson likelihood with a free intercept per
//! map, so the model has no intercept of its own.
//!
//! With `on_class_prior`, the class prior's log-density is a fixed offset,
//! `q_i ∝ q_class(i) exp(θ · x_i)`: the features then only correct the
//! class prior, and the penalty shrinks the model towards it rather than
//! towards the uniform distribution.
//!
//! With `routes`, each cell also has route-flow features ([`super::routes`]):
//! whether the cheapest routes between the map's border and its entrances
//! pass it, along the density of an occupancy class prior fitted on the
//! same training maps.
//!
//! For speed (not a distribution) the same features feed a linear model of
//! the speed on the cells where someone passed, fitted by least absolute
//! deviations, `Σ_maps mean_i |y_i - θ · x_i - b| / maps + λ/2 ‖θ‖²` (an
//! unpenalised intercept `b`, each map weighing alike): speed is scored by
//! its mean absolute error, whose best constant is the median, and a few
//! fast cyclists pull a least-squares fit towards their speed everywhere.
//! It is solved by iteratively reweighted least squares from the ridge
//! solution (each step minimises a quadratic that majorises the
//! objective, so the objective never rises).

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::routes::{entrance_plane, route_features, route_flow, RouteConfig};
use super::{BaselineError, ClassPrior, PRIOR_FLOOR};
use crate::dataset::{Scene, Target};
use crate::grid::{Grid, Layers};

/// How the log-linear model is built and fitted.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LogLinearConfig {
    /// Radii (m) of the squares whose mean class fractions are features,
    /// besides each cell's own fractions.
    pub radii_m: Vec<f64>,
    /// L2 penalty on the standardised weights.
    pub l2: f64,
    /// Newton iterations at most.
    pub max_iter: usize,
    /// Correct the class prior (fitted on the same maps) instead of a uniform start.
    #[serde(default)]
    pub on_class_prior: bool,
    /// Route-flow features besides the class fractions ([`super::routes`]),
    /// from the class prior of occupancy fitted on the same maps.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub routes: Option<RouteConfig>,
}

impl Default for LogLinearConfig {
    fn default() -> Self {
        Self {
            radii_m: vec![1.0, 2.0, 4.0, 8.0, 16.0],
            l2: 1.0,
            max_iter: 50,
            on_class_prior: false,
            routes: None,
        }
    }
}

/// A fitted log-linear model (distributions) or least-absolute-deviations
/// regression (speed).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LogLinear {
    pub target: Target,
    pub config: LogLinearConfig,
    /// Per feature: mean and standard deviation over the training cells.
    pub mean: Vec<f64>,
    pub std: Vec<f64>,
    /// Per feature: the standardised range over the training cells.
    pub lo: Vec<f64>,
    pub hi: Vec<f64>,
    /// Weights of the standardised features.
    pub weights: Vec<f64>,
    /// Intercept (speed only; 0 for distributions).
    pub intercept: f64,
    /// The class prior the model corrects (`on_class_prior`, distributions only).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub base: Option<ClassPrior>,
    /// The occupancy class prior whose density the routes follow (with `config.routes`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub route_prior: Option<ClassPrior>,
    /// Newton (distributions) or reweighting (speed) iterations used, and
    /// the final objective.
    pub iterations: usize,
    pub objective: f64,
}

/// The features of every cell: `[cells, F]` row-major, `F = C * (1 + radii)`.
pub fn features(semantics: &Layers, cell_m: f64, radii_m: &[f64]) -> (Vec<f32>, usize) {
    let (c, w, h) = (semantics.channels(), semantics.width(), semantics.height());
    let nf = c * (1 + radii_m.len());
    let n = w * h;
    let mut x = vec![0f32; n * nf];
    let mut sat = vec![0f64; (w + 1) * (h + 1)];
    for ch in 0..c {
        let plane = semantics.channel(ch);
        for (i, &v) in plane.iter().enumerate() {
            x[i * nf + ch] = v;
        }
        // Summed-area table of this channel: O(1) box means.
        fill_summed_area(plane, w, h, &mut sat);
        for (ri, &rm) in radii_m.iter().enumerate() {
            let rad = radius_cells(rm, cell_m);
            let f = c + ri * c + ch;
            for r in 0..h {
                for k in 0..w {
                    x[(r * w + k) * nf + f] = box_mean(&sat, w, h, r, k, rad);
                }
            }
        }
    }
    (x, nf)
}

/// The features of every cell of `scene`: [`features`], then, with
/// `config.routes`, the route features of the flow along `route_prior`'s
/// density appended to each row.
fn scene_features(
    config: &LogLinearConfig,
    route_prior: Option<&ClassPrior>,
    scene: &Scene,
) -> Result<(Vec<f32>, usize), BaselineError> {
    let (x, nf) = features(&scene.semantics, scene.meta.cell_m, &config.radii_m);
    let (Some(routes), Some(prior)) = (&config.routes, route_prior) else {
        return Ok((x, nf));
    };
    let (w, h, cell_m) = (scene.meta.width, scene.meta.height, scene.meta.cell_m);
    let density: Vec<f64> = prior
        .unnormalised(&scene.semantics)
        .into_iter()
        .map(f64::from)
        .collect();
    let entrance = entrance_plane(&scene.semantics, &scene.meta.class_set);
    let flow = route_flow(&density, entrance, w, h, cell_m, routes)
        .ok_or_else(|| BaselineError::EmptyPrior(scene.meta.name.clone()))?;
    let extra = route_features(&flow, w, h, cell_m, &routes.radii_m);
    let nr = routes.radii_m.len();
    let mut out = Vec::with_capacity(x.len() + extra.len());
    for (row, more) in x.chunks(nf).zip(extra.chunks(nr)) {
        out.extend_from_slice(row);
        out.extend_from_slice(more);
    }
    Ok((out, nf + nr))
}

/// The summed-area table of a `w x h` plane into `sat` (`(w + 1) x (h + 1)`,
/// first row and column 0): any box's sum in four lookups.
fn fill_summed_area(plane: &[f32], w: usize, h: usize, sat: &mut [f64]) {
    for r in 0..h {
        let mut row = 0f64;
        for k in 0..w {
            row += plane[r * w + k] as f64;
            sat[(r + 1) * (w + 1) + k + 1] = sat[r * (w + 1) + k + 1] + row;
        }
    }
}

/// The mean over the part of the square of radius `rad` around cell
/// (`r`, `k`) that lies inside the `w x h` plane of summed-area table `sat`.
fn box_mean(sat: &[f64], w: usize, h: usize, r: usize, k: usize, rad: usize) -> f32 {
    let (r0, r1) = (r.saturating_sub(rad), (r + rad + 1).min(h));
    let (k0, k1) = (k.saturating_sub(rad), (k + rad + 1).min(w));
    let s = sat[r1 * (w + 1) + k1] - sat[r0 * (w + 1) + k1] - sat[r1 * (w + 1) + k0]
        + sat[r0 * (w + 1) + k0];
    (s / ((r1 - r0) * (k1 - k0)) as f64) as f32
}

/// A box radius in whole cells (at least one).
fn radius_cells(radius_m: f64, cell_m: f64) -> usize {
    ((radius_m / cell_m).round() as usize).max(1)
}

/// One training map: standardised features and its target.
struct MapData {
    x: Vec<f64>,
    /// Distribution (sums to 1) or speeds, per cell.
    y: Vec<f64>,
    /// Speed only: cells where someone passed.
    keep: Vec<bool>,
    /// A fixed log-density added to `θ · x` (the class prior's, or 0).
    offset: Vec<f64>,
}

/// `ln q` of the class prior, floored as [`PRIOR_FLOOR`] says (0 without one).
fn base_offset(base: Option<&ClassPrior>, scene: &Scene) -> Result<Vec<f64>, BaselineError> {
    let n = scene.meta.width * scene.meta.height;
    match base {
        None => Ok(vec![0.0; n]),
        Some(cp) => Ok(cp
            .predict(scene)?
            .data()
            .iter()
            .map(|&q| ((1.0 - PRIOR_FLOOR) * q as f64 + PRIOR_FLOOR / n as f64).ln())
            .collect()),
    }
}

impl LogLinear {
    pub fn fit(
        train: &[&Scene],
        target: Target,
        config: &LogLinearConfig,
    ) -> Result<Self, BaselineError> {
        let raw: Vec<(&Scene, &Grid)> = train
            .iter()
            .filter_map(|s| s.target(target).map(|g| (*s, g)))
            .filter(|(_, g)| g.sum() > 0.0)
            .collect();
        let Some((first, _)) = raw.first() else {
            return Err(BaselineError::NoTrainingTruth(target));
        };
        let set = &first.meta.class_set;
        for (s, _) in &raw {
            if s.meta.class_set.channels != set.channels {
                return Err(BaselineError::ClassSetMismatch(
                    set.name.clone(),
                    s.meta.class_set.name.clone(),
                ));
            }
        }
        let route_prior = match config.routes {
            Some(_) => Some(ClassPrior::fit(train, Target::Occupancy)?),
            None => None,
        };
        let feats: Vec<(Vec<f32>, usize)> = raw
            .par_iter()
            .map(|(s, _)| scene_features(config, route_prior.as_ref(), s))
            .collect::<Result<_, _>>()?;
        let nf = feats[0].1;
        // Standardise over all training cells.
        let (mut sum, mut sq, mut n) = (vec![0f64; nf], vec![0f64; nf], 0usize);
        for (x, _) in &feats {
            for row in x.chunks(nf) {
                for (j, &v) in row.iter().enumerate() {
                    sum[j] += v as f64;
                    sq[j] += v as f64 * v as f64;
                }
            }
            n += x.len() / nf;
        }
        let mean: Vec<f64> = sum.iter().map(|s| s / n as f64).collect();
        let std: Vec<f64> = sq
            .iter()
            .zip(&mean)
            .map(|(q, m)| {
                let v = (q / n as f64 - m * m).max(0.0).sqrt();
                if v > 1e-9 {
                    v
                } else {
                    1.0
                }
            })
            .collect();
        let (mut lo, mut hi) = (vec![f64::INFINITY; nf], vec![f64::NEG_INFINITY; nf]);
        for (x, _) in &feats {
            for row in x.chunks(nf) {
                for (j, &v) in row.iter().enumerate() {
                    let z = (v as f64 - mean[j]) / std[j];
                    lo[j] = lo[j].min(z);
                    hi[j] = hi[j].max(z);
                }
            }
        }
        let base = if config.on_class_prior && target.is_distribution() {
            Some(ClassPrior::fit(train, target)?)
        } else {
            None
        };
        let offsets = raw
            .iter()
            .map(|(s, _)| base_offset(base.as_ref(), s))
            .collect::<Result<Vec<_>, _>>()?;
        let maps: Vec<MapData> = raw
            .iter()
            .zip(feats)
            .zip(offsets)
            .map(|(((_, g), (x, _)), offset)| {
                let x = standardise(&x, nf, &mean, &std);
                let (y, keep) = if target.is_distribution() {
                    let total = g.sum();
                    (
                        g.data().iter().map(|&v| v as f64 / total).collect(),
                        vec![true; g.len()],
                    )
                } else {
                    (
                        g.data().iter().map(|&v| v as f64).collect(),
                        g.data().iter().map(|&v| v > 0.0).collect(),
                    )
                };
                MapData { x, y, keep, offset }
            })
            .collect();
        let (weights, intercept, iterations, objective) = if target.is_distribution() {
            fit_multinomial(&maps, nf, config)
        } else {
            fit_lad(&maps, nf, config)?
        };
        Ok(Self {
            target,
            config: config.clone(),
            mean,
            std,
            lo,
            hi,
            weights,
            intercept,
            base,
            route_prior,
            iterations,
            objective,
        })
    }

    /// `θ · x` per cell of `scene` (plus the intercept and the base's offset).
    fn linear(&self, scene: &Scene) -> Result<Vec<f64>, BaselineError> {
        let offset = base_offset(self.base.as_ref(), scene)?;
        let (x, nf) = scene_features(&self.config, self.route_prior.as_ref(), scene)?;
        let x = standardise(&x, nf, &self.mean, &self.std);
        Ok(x.chunks(nf)
            .map(|row| {
                let clipped = row
                    .iter()
                    .zip(self.lo.iter().zip(&self.hi))
                    .map(|(v, (lo, hi))| v.clamp(*lo, *hi));
                self.intercept + clipped.zip(&self.weights).map(|(x, w)| x * w).sum::<f64>()
            })
            .zip(offset)
            .map(|(z, o)| z + o)
            .collect())
    }

    /// The prediction: a distribution summing to 1, or speeds in m/s (never negative).
    pub fn predict(&self, scene: &Scene) -> Result<Grid, BaselineError> {
        let z = self.linear(scene)?;
        let values: Vec<f32> = if self.target.is_distribution() {
            softmax(&z).into_iter().map(|v| v as f32).collect()
        } else {
            z.into_iter().map(|v| v.max(0.0) as f32).collect()
        };
        Grid::from_vec(scene.meta.width, scene.meta.height, values)
            .ok_or_else(|| BaselineError::EmptyPrior(scene.meta.name.clone()))
    }
}

impl LogLinear {
    /// The largest box radius in cells: the rows of context a band of a map
    /// needs on each side for [`LogLinear::linear_rows`].
    pub(crate) fn halo_cells(&self, cell_m: f64) -> usize {
        self.config
            .radii_m
            .iter()
            .map(|&rm| radius_cells(rm, cell_m))
            .max()
            .unwrap_or(0)
    }

    /// `θ · x` (plus the intercept and `offset`) for the rows `interior` of
    /// `band`, a full-width band of a map's rows that reaches
    /// [`LogLinear::halo_cells`] rows beyond `interior` wherever the map
    /// does: the same values as [`LogLinear`]'s whole-map predictor, without
    /// the whole map's feature matrix (one summed-area table per channel of
    /// the band instead). `offset` has one value per interior cell.
    pub(crate) fn linear_rows(
        &self,
        band: &Layers,
        interior: std::ops::Range<usize>,
        cell_m: f64,
        offset: &[f64],
    ) -> Vec<f64> {
        let (c, w, h) = (band.channels(), band.width(), band.height());
        let rads: Vec<usize> = self
            .config
            .radii_m
            .iter()
            .map(|&rm| radius_cells(rm, cell_m))
            .collect();
        let sats: Vec<Vec<f64>> = (0..c)
            .map(|ch| {
                let mut sat = vec![0f64; (w + 1) * (h + 1)];
                fill_summed_area(band.channel(ch), w, h, &mut sat);
                sat
            })
            .collect();
        let mut z = Vec::with_capacity(interior.len() * w);
        for r in interior {
            for k in 0..w {
                // Features in the order of `features`: own fractions, then
                // each radius's box means; summed in that order.
                let mut acc = 0f64;
                let mut term = |f: usize, v: f32| {
                    let x = ((v as f64 - self.mean[f]) / self.std[f]).clamp(self.lo[f], self.hi[f]);
                    acc += x * self.weights[f];
                };
                for ch in 0..c {
                    term(ch, band.channel(ch)[r * w + k]);
                }
                for (ri, &rad) in rads.iter().enumerate() {
                    for (ch, sat) in sats.iter().enumerate() {
                        term(c + ri * c + ch, box_mean(sat, w, h, r, k, rad));
                    }
                }
                z.push(self.intercept + acc);
            }
        }
        for (z, o) in z.iter_mut().zip(offset) {
            *z += o;
        }
        z
    }
}

fn standardise(x: &[f32], nf: usize, mean: &[f64], std: &[f64]) -> Vec<f64> {
    x.chunks(nf)
        .flat_map(|row| {
            row.iter()
                .zip(mean.iter().zip(std))
                .map(|(&v, (m, s))| (v as f64 - m) / s)
        })
        .collect()
}

fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

/// A numerically safe softmax.
pub(crate) fn softmax(z: &[f64]) -> Vec<f64> {
    let m = z.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
    let e: Vec<f64> = z.iter().map(|v| (v - m).exp()).collect();
    let s: f64 = e.iter().sum();
    e.into_iter().map(|v| v / s).collect()
}

/// One map's cross-entropy `-Σ p ln q` (= KL + the entropy of P), its
/// gradient and (optionally) its Hessian, for weights `theta`.
fn map_terms(m: &MapData, nf: usize, theta: &[f64], hessian: bool) -> (f64, Vec<f64>, Vec<f64>) {
    let z: Vec<f64> =
        m.x.chunks(nf)
            .zip(&m.offset)
            .map(|(row, o)| o + dot(row, theta))
            .collect();
    let zmax = z.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
    let lse = zmax + z.iter().map(|v| (v - zmax).exp()).sum::<f64>().ln();
    let mut loss = 0.0;
    let mut g = vec![0f64; nf];
    let mut xq = vec![0f64; nf];
    let mut h = if hessian {
        vec![0f64; nf * nf]
    } else {
        Vec::new()
    };
    for ((row, &zi), &p) in m.x.chunks(nf).zip(&z).zip(&m.y) {
        let q = (zi - lse).exp();
        loss -= p * (zi - lse);
        let d = q - p;
        for j in 0..nf {
            g[j] += d * row[j];
            xq[j] += q * row[j];
        }
        if hessian {
            for a in 0..nf {
                let qa = q * row[a];
                let ha = &mut h[a * nf..a * nf + a + 1];
                for (hb, &xb) in ha.iter_mut().zip(&row[..=a]) {
                    *hb += qa * xb;
                }
            }
        }
    }
    if hessian {
        for a in 0..nf {
            for b in 0..=a {
                h[a * nf + b] -= xq[a] * xq[b];
            }
        }
    }
    (loss, g, h)
}

/// Newton's method with backtracking on the mean cross-entropy over maps
/// plus the L2 penalty. Returns (weights, intercept 0, iterations, objective).
fn fit_multinomial(
    maps: &[MapData],
    nf: usize,
    config: &LogLinearConfig,
) -> (Vec<f64>, f64, usize, f64) {
    let wm = 1.0 / maps.len() as f64;
    let lambda = config.l2;
    let objective = |theta: &[f64]| {
        let l: f64 = maps
            .par_iter()
            .map(|m| map_terms(m, nf, theta, false).0)
            .sum();
        l * wm + 0.5 * lambda * dot(theta, theta)
    };
    let mut theta = vec![0f64; nf];
    let mut current = objective(&theta);
    let mut iterations = 0;
    for it in 0..config.max_iter {
        iterations = it + 1;
        let parts: Vec<(f64, Vec<f64>, Vec<f64>)> = maps
            .par_iter()
            .map(|m| map_terms(m, nf, &theta, true))
            .collect();
        let mut g: Vec<f64> = theta.iter().map(|t| lambda * t).collect();
        let mut h = vec![0f64; nf * nf];
        for (_, gm, hm) in &parts {
            for j in 0..nf {
                g[j] += wm * gm[j];
            }
            for (a, b) in h.iter_mut().zip(hm) {
                *a += wm * b;
            }
        }
        for a in 0..nf {
            h[a * nf + a] += lambda;
            for b in 0..a {
                h[b * nf + a] = h[a * nf + b];
            }
        }
        let Some(step) = cholesky_solve(&h, &g, nf) else {
            break;
        };
        // The Newton decrement: half of it estimates the distance to the optimum.
        let decrement = dot(&g, &step);
        if decrement < 1e-12 {
            break;
        }
        let mut t = 1.0;
        loop {
            let cand: Vec<f64> = theta.iter().zip(&step).map(|(a, d)| a - t * d).collect();
            let value = objective(&cand);
            if value <= current - 0.25 * t * decrement || t < 1e-8 {
                if value < current {
                    theta = cand;
                    current = value;
                }
                break;
            }
            t *= 0.5;
        }
        if t < 1e-8 {
            break;
        }
    }
    (theta, 0.0, iterations, current)
}

/// Residuals below this (m/s) weigh as this in the reweighting: an exact
/// fit of a cell must not get an infinite weight.
const LAD_MIN_RESIDUAL: f64 = 1e-4;

/// Least-absolute-deviations regression of speed (see the module's
/// documentation): the ridge solution, then reweighted least squares, each
/// passed cell weighing `1 / max(|r|, LAD_MIN_RESIDUAL)` of its last
/// residual `r`, until the objective stops falling (relative change below
/// 1e-7) or after `config.max_iter` steps.
fn fit_lad(
    maps: &[MapData],
    nf: usize,
    config: &LogLinearConfig,
) -> Result<(Vec<f64>, f64, usize, f64), BaselineError> {
    let lambda = config.l2;
    let residuals = |sol: &[f64]| -> Vec<Vec<f64>> {
        maps.iter()
            .map(|m| {
                m.x.chunks(nf)
                    .zip(&m.y)
                    .map(|(row, &y)| {
                        y - sol[nf] - row.iter().zip(sol).map(|(x, t)| x * t).sum::<f64>()
                    })
                    .collect()
            })
            .collect()
    };
    let objective = |sol: &[f64], r: &[Vec<f64>]| -> f64 {
        let (mut total, mut used) = (0.0, 0usize);
        for (m, r) in maps.iter().zip(r) {
            let (sum, n) = r
                .iter()
                .zip(&m.keep)
                .filter(|(_, &k)| k)
                .fold((0.0, 0usize), |(s, n), (r, _)| (s + r.abs(), n + 1));
            if n > 0 {
                total += sum / n as f64;
                used += 1;
            }
        }
        total / used.max(1) as f64 + 0.5 * lambda * sol[..nf].iter().map(|t| t * t).sum::<f64>()
    };
    let mut sol = weighted_ridge(maps, nf, lambda, None)?;
    let mut r = residuals(&sol);
    let mut current = objective(&sol, &r);
    let mut iterations = 0;
    while iterations < config.max_iter {
        let weights: Vec<Vec<f64>> = r
            .iter()
            .map(|r| {
                r.iter()
                    .map(|r| 1.0 / r.abs().max(LAD_MIN_RESIDUAL))
                    .collect()
            })
            .collect();
        let next = weighted_ridge(maps, nf, lambda, Some(&weights))?;
        let next_r = residuals(&next);
        let value = objective(&next, &next_r);
        iterations += 1;
        if value > current {
            break;
        }
        let gain = (current - value) / current.max(1e-12);
        (sol, r, current) = (next, next_r, value);
        if gain < 1e-7 {
            break;
        }
    }
    Ok((sol[..nf].to_vec(), sol[nf], iterations, current))
}

/// Minimises `Σ_maps mean_i v_i (y_i - θ · x_i - b)² / (2 maps) + λ/2 ‖θ‖²`
/// over the passed cells, with cell weights `v` (1 without), each map's
/// cells weighing alike in all; returns `θ` then `b`.
fn weighted_ridge(
    maps: &[MapData],
    nf: usize,
    lambda: f64,
    weights: Option<&[Vec<f64>]>,
) -> Result<Vec<f64>, BaselineError> {
    let k = nf + 1; // the last column is the intercept
    let mut a = vec![0f64; k * k];
    let mut b = vec![0f64; k];
    let mut used = 0usize;
    for (mi, m) in maps.iter().enumerate() {
        let n = m.keep.iter().filter(|&&v| v).count();
        if n == 0 {
            continue;
        }
        used += 1;
        let map_weight = 1.0 / n as f64;
        for (ci, (row, &y)) in m.x.chunks(nf).zip(&m.y).enumerate() {
            if !m.keep[ci] {
                continue;
            }
            let w = map_weight * weights.map_or(1.0, |v| v[mi][ci]);
            for i in 0..k {
                let xi = if i < nf { row[i] } else { 1.0 };
                b[i] += w * xi * y;
                for j in 0..=i {
                    let xj = if j < nf { row[j] } else { 1.0 };
                    a[i * k + j] += w * xi * xj;
                }
            }
        }
    }
    if used == 0 {
        return Err(BaselineError::NoTrainingTruth(Target::Speed));
    }
    for v in a.iter_mut().chain(b.iter_mut()) {
        *v /= used as f64;
    }
    for i in 0..k {
        if i < nf {
            a[i * k + i] += lambda;
        }
        for j in 0..i {
            a[j * k + i] = a[i * k + j];
        }
    }
    cholesky_solve(&a, &b, k).ok_or(BaselineError::NoTrainingTruth(Target::Speed))
}

/// Solves `A x = b` for a symmetric positive definite `A` (`n x n`,
/// row-major). A dense solve of at most a few hundred unknowns, once per
/// Newton step: not worth a linear-algebra dependency.
pub(crate) fn cholesky_solve(a: &[f64], b: &[f64], n: usize) -> Option<Vec<f64>> {
    let mut l = vec![0f64; n * n];
    for i in 0..n {
        for j in 0..=i {
            let s: f64 = (0..j).map(|k| l[i * n + k] * l[j * n + k]).sum();
            if i == j {
                let d = a[i * n + i] - s;
                if d <= 0.0 || !d.is_finite() {
                    return None;
                }
                l[i * n + i] = d.sqrt();
            } else {
                l[i * n + j] = (a[i * n + j] - s) / l[j * n + j];
            }
        }
    }
    let mut y = vec![0f64; n];
    for i in 0..n {
        let s: f64 = (0..i).map(|k| l[i * n + k] * y[k]).sum();
        y[i] = (b[i] - s) / l[i * n + i];
    }
    let mut x = vec![0f64; n];
    for i in (0..n).rev() {
        let s: f64 = (i + 1..n).map(|k| l[k * n + i] * x[k]).sum();
        x[i] = (y[i] - s) / l[i * n + i];
    }
    Some(x)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scene(name: &str, sem: Layers, gt: Grid, target: Target) -> Scene {
        let mut s = super::super::tests::ynet5_scene(name, 0.4, sem);
        match target {
            Target::Speed => s.speed = Some(gt),
            _ => s.occupancy = Some(gt),
        }
        s
    }

    #[test]
    fn box_features_by_hand() {
        // One channel on a 3x1 strip: [1, 0, 0]; radius 0.4 m = 1 cell.
        let sem = Layers::from_vec(1, 3, 1, vec![1.0, 0.0, 0.0]).unwrap();
        let (x, nf) = features(&sem, 0.4, &[0.4]);
        assert_eq!(nf, 2);
        // Cell 0 averages cells 0-1, cell 1 cells 0-2, cell 2 cells 1-2.
        let means: Vec<f32> = x.chunks(2).map(|r| r[1]).collect();
        assert_eq!(means, vec![0.5, 1.0 / 3.0, 0.0]);
        assert_eq!(x[0], 1.0);
    }

    #[test]
    fn cholesky_solves_a_known_system() {
        let a = [4.0, 2.0, 2.0, 3.0];
        let x = cholesky_solve(&a, &[2.0, 1.0], 2).unwrap();
        assert!((x[0] - 0.5).abs() < 1e-12 && x[1].abs() < 1e-12);
        assert!(cholesky_solve(&[1.0, 2.0, 2.0, 1.0], &[1.0, 1.0], 2).is_none());
    }

    /// Density grows with distance from the road in a way no per-class
    /// constant can express: pavement next to road is avoided, pavement far
    /// from it is busy. The log-linear model must beat the class prior
    /// clearly, on a test map it never saw laid out differently.
    #[test]
    fn context_beats_the_class_prior() {
        let make = |name: &str, road_col: usize| {
            let (w, h) = (40, 10);
            let mut sem = Layers::zeros(5, w, h);
            let mut gt = Grid::zeros(w, h);
            for r in 0..h {
                for c in 0..w {
                    let d = (c as i64 - road_col as i64).unsigned_abs() as usize;
                    if d < 2 {
                        sem.channel_mut(1)[r * w + c] = 1.0; // road
                    } else {
                        sem.channel_mut(0)[r * w + c] = 1.0; // pavement
                        gt.set(c, r, if d > 12 { 1.0 } else { 0.05 });
                    }
                }
            }
            gt.normalize_sum();
            scene(name, sem, gt, Target::Occupancy)
        };
        let train = [make("a", 10), make("b", 25), make("c", 5)];
        let refs: Vec<&Scene> = train.iter().collect();
        let ll = LogLinear::fit(&refs, Target::Occupancy, &LogLinearConfig::default()).unwrap();
        let cp = super::super::ClassPrior::fit(&refs, Target::Occupancy).unwrap();
        let test = make("t", 30);
        let truth = test.occupancy.as_ref().unwrap();
        let kl = |q: &Grid| {
            crate::metrics::kl_divergence(truth.data(), q.data(), 40, 10, 1e-12).unwrap()
        };
        let (kl_ll, kl_cp) = (
            kl(&ll.predict(&test).unwrap()),
            kl(&cp.predict(&test).unwrap()),
        );
        assert!((ll.predict(&test).unwrap().sum() - 1.0).abs() < 1e-5);
        assert!(
            kl_ll < 0.5 * kl_cp,
            "log-linear {kl_ll} vs class prior {kl_cp}"
        );
    }

    /// Pavement fading into terrain from left to right, and a ground truth
    /// `law(f)` of the pavement fraction `f` of each cell.
    fn ramp(w: usize, h: usize, law: impl Fn(usize, f32) -> f32) -> (Layers, Grid) {
        let mut sem = Layers::zeros(5, w, h);
        let mut gt = Grid::zeros(w, h);
        for r in 0..h {
            for c in 0..w {
                let f = c as f32 / (w - 1) as f32;
                sem.channel_mut(0)[r * w + c] = f;
                sem.channel_mut(3)[r * w + c] = 1.0 - f;
                gt.set(c, r, law(c, f));
            }
        }
        (sem, gt)
    }

    /// Cell features only, almost no penalty.
    fn unpenalised(l2: f64) -> LogLinearConfig {
        LogLinearConfig {
            radii_m: vec![],
            l2,
            max_iter: 100,
            on_class_prior: false,
            routes: None,
        }
    }

    /// With almost no penalty, a model that can express the truth exactly
    /// recovers it: the fit reaches the likelihood optimum.
    #[test]
    fn fit_reaches_the_likelihood_optimum() {
        let (w, h) = (30, 4);
        let (sem, mut gt) = ramp(w, h, |_, f| (2.0 * f).exp());
        gt.normalize_sum();
        let s = scene("a", sem, gt.clone(), Target::Occupancy);
        let cfg = unpenalised(1e-8);
        let ll = LogLinear::fit(&[&s], Target::Occupancy, &cfg).unwrap();
        let q = ll.predict(&s).unwrap();
        let kl = crate::metrics::kl_divergence(gt.data(), q.data(), w, h, 1e-12).unwrap();
        assert!(kl.abs() < 1e-6, "KL at the optimum {kl}");
    }

    /// On a map of pavement alone the classes say nothing, but the routes
    /// between its border cells do: a truth that follows the route feature
    /// is out of reach without it and recovered with it.
    #[test]
    fn route_features_explain_a_truth_the_classes_cannot() {
        let (w, h) = (16, 12);
        let mut sem = Layers::zeros(5, w, h);
        sem.channel_mut(0).fill(1.0);
        let routes = RouteConfig {
            radii_m: vec![0.8],
            ..RouteConfig::default()
        };
        let flow = route_flow(&vec![1.0; w * h], None, w, h, 0.4, &routes).unwrap();
        let x = route_features(&flow, w, h, 0.4, &routes.radii_m);
        let mut gt = Grid::from_vec(w, h, x.iter().map(|v| (4.0 * v).exp()).collect()).unwrap();
        gt.normalize_sum();
        let s = scene("a", sem, gt.clone(), Target::Occupancy);
        let kl = |cfg: &LogLinearConfig| {
            let ll = LogLinear::fit(&[&s], Target::Occupancy, cfg).unwrap();
            assert_eq!(
                ll.weights.len(),
                5 + cfg.routes.as_ref().map_or(0, |r| r.radii_m.len())
            );
            let q = ll.predict(&s).unwrap();
            assert!((q.sum() - 1.0).abs() < 1e-5);
            crate::metrics::kl_divergence(gt.data(), q.data(), w, h, 1e-12).unwrap()
        };
        let without = kl(&unpenalised(1e-8));
        let with = kl(&LogLinearConfig {
            routes: Some(routes.clone()),
            ..unpenalised(1e-8)
        });
        assert!(without > 0.05, "the classes alone cannot fit it: {without}");
        assert!(with.abs() < 1e-6, "the route feature recovers it: {with}");
    }

    /// Least absolute deviations ignore a few wild cells: speeds following
    /// a linear law on most cells and 12 m/s on a tenth of them are fitted
    /// on the law (a least-squares fit would be pulled up everywhere), and
    /// the objective it reports is its mean absolute error.
    #[test]
    fn speed_fit_is_robust_to_a_few_fast_cells() {
        let (w, h) = (20, 3);
        let law = |c: usize, f: f32| if c == 0 { 0.0 } else { 0.5 + f };
        let (sem, mut gt) = ramp(w, h, law);
        let mut fast = 0;
        for r in 0..h {
            for c in 1..w {
                if (r * w + c) % 10 == 3 {
                    gt.set(c, r, 12.0);
                    fast += 1;
                }
            }
        }
        let s = scene("a", sem, gt.clone(), Target::Speed);
        let ll = LogLinear::fit(&[&s], Target::Speed, &unpenalised(1e-9)).unwrap();
        let p = ll.predict(&s).unwrap();
        let (_, truth) = ramp(w, h, law);
        let mut mae = 0.0;
        for r in 0..h {
            for c in 1..w {
                assert!(
                    (p.get(c, r) - truth.get(c, r)).abs() < 1e-2,
                    "({c}, {r}): {} vs {}",
                    p.get(c, r),
                    truth.get(c, r)
                );
                mae += (p.get(c, r) - gt.get(c, r)).abs() as f64;
            }
        }
        mae /= (h * (w - 1)) as f64;
        assert!(fast > 3 && ll.iterations > 1);
        assert!(
            (ll.objective - mae).abs() < 1e-3,
            "{} vs {mae}",
            ll.objective
        );
    }

    #[test]
    fn speed_fit_recovers_a_linear_law() {
        let (w, h) = (20, 3);
        // Nobody passed the first column: it must not pull the fit.
        let (sem, gt) = ramp(w, h, |c, f| if c == 0 { 0.0 } else { 0.5 + f });
        let s = scene("a", sem, gt.clone(), Target::Speed);
        let cfg = unpenalised(1e-9);
        let ll = LogLinear::fit(&[&s], Target::Speed, &cfg).unwrap();
        let p = ll.predict(&s).unwrap();
        for c in 1..w {
            assert!((p.get(c, 1) - gt.get(c, 1)).abs() < 1e-4, "col {c}");
        }
    }
}
