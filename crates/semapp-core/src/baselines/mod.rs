//! Baselines that need no network: the uniform prior over walkable cells,
//! the semantic class prior and the log-linear model of context
//! ([`loglinear`]). Each is fitted on a fold's training maps only; the
//! networks can also start from one of them ([`NetworkPrior`]).

pub mod loglinear;
pub mod routes;

pub use loglinear::{LogLinear, LogLinearConfig};
pub use routes::RouteConfig;

mod banded;

pub use banded::BandedPrior;
pub(crate) use banded::LogSumExp;

use crate::dataset::{Scene, Target};
use crate::grid::{Grid, Layers};
use crate::semantics::ChannelKind;

#[derive(Debug, thiserror::Error)]
pub enum BaselineError {
    #[error("scene \"{0}\" has no walkable cell for a uniform prior")]
    NothingWalkable(String),
    #[error("no training scene has {0} ground truth for the class prior")]
    NoTrainingTruth(Target),
    #[error("scenes use different class sets ({0} and {1})")]
    ClassSetMismatch(String, String),
    #[error("the class prior is zero everywhere on scene \"{0}\"")]
    EmptyPrior(String),
    #[error(
        "the log-linear prior's route features are computed over the whole map at once, so a \
         network using them cannot predict a map in tiles (--tiled, or any map above 2^22 cells)"
    )]
    RoutesNeedWholeMap,
    #[error(
        "a cross-fitted prior for {0} leaves no training map: every other training map shows the \
         same place (cross-fit by map, or train on more places)"
    )]
    NothingLeftToFit(String),
    #[error(transparent)]
    Read(#[from] crate::dataset::DatasetError),
}

/// The semantic class prior: each exclusive class's mean ground-truth
/// density over the training maps (each map's ground truth scaled to mean 1
/// per cell, so maps of different sizes weigh alike), spread over a test
/// map by its class fractions and normalised to sum 1. It shows how much
/// of a prior the classes alone explain, before any context.
///
/// For speed, which is not a distribution, it is each class's median speed
/// (m/s) over the training cells where someone passed, each cell weighing
/// its fraction of the class (a class nobody crossed gets the median over
/// all passed cells), mixed by the class fractions: speed is scored by its
/// mean absolute error, whose best constant is the median, and the mean is
/// pulled up by the few cyclists of a class.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ClassPrior {
    pub target: Target,
    /// Mean density per channel (0 for overlays, which are not used).
    pub density: Vec<f64>,
}

impl ClassPrior {
    pub fn fit(train: &[&Scene], target: Target) -> Result<Self, BaselineError> {
        let first = train
            .iter()
            .find(|s| s.target(target).is_some())
            .ok_or(BaselineError::NoTrainingTruth(target))?;
        let set = &first.meta.class_set;
        let nc = set.len();
        let (mut mass, mut area) = (vec![0f64; nc], vec![0f64; nc]);
        let speed = !target.is_distribution();
        // Speed: (speed, class fraction) of every passed cell, per class.
        let mut passed: Vec<Vec<(f64, f64)>> = vec![Vec::new(); if speed { nc } else { 0 }];
        let mut all_passed: Vec<(f64, f64)> = Vec::new();
        for s in train {
            let Some(gt) = s.target(target) else { continue };
            if s.meta.class_set.channels != set.channels {
                return Err(BaselineError::ClassSetMismatch(
                    set.name.clone(),
                    s.meta.class_set.name.clone(),
                ));
            }
            let mean = if speed {
                1.0
            } else {
                gt.sum() / gt.len().max(1) as f64
            };
            if mean <= 0.0 {
                continue;
            }
            if speed {
                all_passed.extend(
                    gt.data()
                        .iter()
                        .filter(|&&g| g > 0.0)
                        .map(|&g| (g as f64, 1.0)),
                );
            }
            for (c, ch) in set.channels.iter().enumerate() {
                if ch.kind != ChannelKind::Exclusive {
                    continue;
                }
                for (&f, &g) in s.semantics.channel(c).iter().zip(gt.data()) {
                    // Speed is only defined where someone passed.
                    if speed && g <= 0.0 {
                        continue;
                    }
                    if speed && f > 0.0 {
                        passed[c].push((g as f64, f as f64));
                    }
                    mass[c] += f as f64 * g as f64 / mean;
                    area[c] += f as f64;
                }
            }
        }
        let fallback = if !speed {
            0.0
        } else {
            weighted_median(&mut all_passed).ok_or(BaselineError::NoTrainingTruth(target))?
        };
        let density = (0..nc)
            .map(|c| match (set.channels[c].kind, area[c] > 0.0) {
                (ChannelKind::Exclusive, true) if speed => {
                    weighted_median(&mut passed[c]).unwrap_or(fallback)
                }
                (ChannelKind::Exclusive, true) => mass[c] / area[c],
                (ChannelKind::Exclusive, false) => fallback,
                _ => 0.0,
            })
            .collect();
        Ok(Self { target, density })
    }

    pub fn predict(&self, scene: &Scene) -> Result<Grid, BaselineError> {
        let (w, h) = (scene.meta.width, scene.meta.height);
        let mut g = Grid::from_vec(w, h, self.unnormalised(&scene.semantics))
            .ok_or_else(|| BaselineError::EmptyPrior(scene.meta.name.clone()))?;
        if self.target.is_distribution() && !g.normalize_sum() {
            return Err(BaselineError::EmptyPrior(scene.meta.name.clone()));
        }
        Ok(g)
    }
}

impl ClassPrior {
    /// `Σ_c fraction_c · density_c` per cell of `semantics` (any rows of a
    /// map): the prediction before it is normalised over the map.
    pub(crate) fn unnormalised(&self, semantics: &Layers) -> Vec<f32> {
        let mut g = vec![0f32; semantics.width() * semantics.height()];
        for (c, &d) in self.density.iter().enumerate() {
            if d == 0.0 || c >= semantics.channels() {
                continue;
            }
            for (v, &f) in g.iter_mut().zip(semantics.channel(c)) {
                *v += (f as f64 * d) as f32;
            }
        }
        g
    }
}

/// The smallest value whose weights, with those of the values below it,
/// reach half of the total weight (the lower weighted median; `None` for
/// no weight). Sorts `values` (value, weight) in place.
pub(crate) fn weighted_median(values: &mut [(f64, f64)]) -> Option<f64> {
    values.sort_by(|a, b| a.0.total_cmp(&b.0));
    let total: f64 = values.iter().map(|v| v.1).sum();
    if total <= 0.0 {
        return None;
    }
    let mut below = 0.0;
    values.iter().find_map(|&(v, w)| {
        below += w;
        (below >= 0.5 * total).then_some(v)
    })
}

/// The uniform baseline for speed: the training maps' median speed over
/// the cells where someone passed, everywhere (the constant with the least
/// absolute error on them).
pub fn median_speed_prior(train: &[&Scene], test: &Scene) -> Result<Grid, BaselineError> {
    let mut passed: Vec<(f64, f64)> = train
        .iter()
        .filter_map(|s| s.target(Target::Speed))
        .flat_map(|gt| {
            gt.data()
                .iter()
                .filter(|v| **v > 0.0)
                .map(|&v| (v as f64, 1.0))
        })
        .collect();
    let median =
        weighted_median(&mut passed).ok_or(BaselineError::NoTrainingTruth(Target::Speed))?;
    let mut g = Grid::zeros(test.meta.width, test.meta.height);
    g.data_mut().fill(median as f32);
    Ok(g)
}

/// The uniform prior over walkable cells: each cell weighted by the fraction
/// of its area covered by walkable classes ([`ClassSet::walkable`]),
/// normalised to sum 1.
///
/// [`ClassSet::walkable`]: crate::semantics::ClassSet::walkable
pub fn uniform_walkable_prior(scene: &Scene) -> Result<Grid, BaselineError> {
    let set = &scene.meta.class_set;
    let (w, h) = (scene.semantics.width(), scene.semantics.height());
    let mut g = Grid::zeros(w, h);
    for (c, walkable) in set.walkable().into_iter().enumerate() {
        if walkable {
            for (d, &s) in g.data_mut().iter_mut().zip(scene.semantics.channel(c)) {
                *d += s;
            }
        }
    }
    if !g.normalize_sum() {
        return Err(BaselineError::NothingWalkable(scene.meta.name.clone()));
    }
    Ok(g)
}

/// A baseline as the starting point of a network: the network predicts a
/// correction to its log-intensity (see `objective::Objective::Poisson`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum PriorKind {
    ClassPrior,
    LogLinear,
}

impl PriorKind {
    pub fn name(self) -> &'static str {
        match self {
            PriorKind::ClassPrior => "class-prior",
            PriorKind::LogLinear => "log-linear",
        }
    }
}

impl std::fmt::Display for PriorKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for PriorKind {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "class-prior" => Ok(PriorKind::ClassPrior),
            "log-linear" => Ok(PriorKind::LogLinear),
            other => Err(format!(
                "unknown prior \"{other}\": use class-prior or log-linear"
            )),
        }
    }
}

/// The share of a uniform distribution mixed into a prior before its
/// logarithm is taken, so that classes nobody crossed in training keep a
/// finite log-intensity a network can still raise.
pub const PRIOR_FLOOR: f64 = 1e-4;

/// A fitted baseline used as a network's prior.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case", tag = "type")]
pub enum NetworkPrior {
    ClassPrior(ClassPrior),
    LogLinear(Box<LogLinear>),
}

impl NetworkPrior {
    /// Fits `kind` on the training maps (never the test map).
    pub fn fit(
        kind: PriorKind,
        train: &[&Scene],
        target: Target,
        loglinear: &LogLinearConfig,
    ) -> Result<Self, BaselineError> {
        Ok(match kind {
            PriorKind::ClassPrior => NetworkPrior::ClassPrior(ClassPrior::fit(train, target)?),
            PriorKind::LogLinear => {
                NetworkPrior::LogLinear(Box::new(LogLinear::fit(train, target, loglinear)?))
            }
        })
    }

    /// One prior per training map, each fitted on the other training maps
    /// (`GroupBy::Map`) or on those of other places (`GroupBy::Scene`,
    /// [`crate::dataset::scene_of`]): every map then carries the prior as
    /// it is on a map it was not fitted on, as a test map's is, instead of
    /// the in-sample fit a network would otherwise learn to correct.
    pub fn cross_fitted(
        kind: PriorKind,
        train: &[&Scene],
        target: Target,
        loglinear: &LogLinearConfig,
        by: crate::dataset::GroupBy,
    ) -> Result<Vec<Self>, BaselineError> {
        train
            .iter()
            .map(|held| {
                let name = &held.meta.name;
                let rest: Vec<&Scene> = train
                    .iter()
                    .filter(|s| !by.same_group(&s.meta.name, name))
                    .copied()
                    .collect();
                if rest.is_empty() {
                    return Err(BaselineError::NothingLeftToFit(name.clone()));
                }
                Self::fit(kind, &rest, target, loglinear)
            })
            .collect()
    }

    /// Which baseline this is.
    pub fn kind(&self) -> PriorKind {
        match self {
            NetworkPrior::ClassPrior(_) => PriorKind::ClassPrior,
            NetworkPrior::LogLinear(_) => PriorKind::LogLinear,
        }
    }

    /// The target the prior was fitted on.
    pub fn target(&self) -> Target {
        match self {
            NetworkPrior::ClassPrior(p) => p.target,
            NetworkPrior::LogLinear(p) => p.target,
        }
    }

    /// The baseline's own prediction: a distribution summing to 1, or
    /// speeds in m/s.
    pub fn distribution(&self, scene: &Scene) -> Result<Grid, BaselineError> {
        match self {
            NetworkPrior::ClassPrior(p) => p.predict(scene),
            NetworkPrior::LogLinear(p) => p.predict(scene),
        }
    }

    /// `ln(N q_i)` per cell with `q` the floored distribution
    /// `(1 - PRIOR_FLOOR) q + PRIOR_FLOOR / N`: the log-intensity in units
    /// of the map's mean cell, the scale a Poisson-trained network predicts.
    /// Its softmax over the map is the floored distribution exactly.
    pub fn log_intensity(&self, scene: &Scene) -> Result<Grid, BaselineError> {
        let mut g = self.distribution(scene)?;
        let n = g.len() as f64;
        for v in g.data_mut() {
            let q = (1.0 - PRIOR_FLOOR) * *v as f64 + PRIOR_FLOOR / n;
            *v = (n * q).ln() as f32;
        }
        Ok(g)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dataset::{Provenance, SceneMeta};
    use crate::grid::Layers;
    use crate::semantics::ClassSet;

    /// A scene whose classes have uniform densities: pavement 3, terrain 1,
    /// road 0, laid out as stripes shifted by `offset` (same proportions).
    fn uniform_density_scene(name: &str, offset: usize) -> Scene {
        let set = ClassSet::ynet5();
        let (w, h) = (12, 6);
        let mut sem = Layers::zeros(set.len(), w, h);
        let mut gt = Grid::zeros(w, h);
        for r in 0..h {
            for c in 0..w {
                let (ch, d) = match (c + offset) % 6 {
                    0 | 1 => (0, 3.0), // pavement
                    2 | 3 => (3, 1.0), // terrain
                    _ => (1, 0.0),     // road
                };
                sem.channel_mut(ch)[r * w + c] = 1.0;
                gt.set(c, r, d);
            }
        }
        gt.normalize_sum();
        let mut s = ynet5_scene(name, 0.4, sem);
        s.occupancy = Some(gt);
        s
    }

    /// A scene of the Y-Net 5-class set with no ground truth yet.
    pub(crate) fn ynet5_scene(name: &str, cell_m: f64, semantics: Layers) -> Scene {
        Scene {
            meta: SceneMeta {
                name: name.into(),
                cell_m,
                width: semantics.width(),
                height: semantics.height(),
                track_count: None,
                class_set: ClassSet::ynet5(),
                provenance: Provenance::default(),
            },
            semantics,
            occupancy: None,
            dwell: None,
            stops: None,
            speed: None,
            reference: None,
        }
    }

    #[test]
    fn class_prior_is_exact_on_uniform_density_classes() {
        let train = [uniform_density_scene("a", 0), uniform_density_scene("b", 1)];
        let refs: Vec<&Scene> = train.iter().collect();
        let prior = ClassPrior::fit(&refs, Target::Occupancy).unwrap();
        // Densities in units of the map mean (here 4/3): 3 / (4/3), 1 / (4/3), 0.
        assert!((prior.density[0] - 2.25).abs() < 1e-6);
        assert!((prior.density[3] - 0.75).abs() < 1e-6);
        assert_eq!(prior.density[1], 0.0);
        let test = uniform_density_scene("t", 4);
        let pred = prior.predict(&test).unwrap();
        for (p, t) in pred
            .data()
            .iter()
            .zip(test.occupancy.as_ref().unwrap().data())
        {
            assert!((p - t).abs() < 1e-6);
        }
    }

    #[test]
    fn weighted_median_by_hand() {
        assert_eq!(
            weighted_median(&mut [(3.0, 1.0), (1.0, 1.0), (2.0, 1.0)]),
            Some(2.0)
        );
        // The lower median of an even count; a heavy value wins.
        assert_eq!(weighted_median(&mut [(4.0, 1.0), (1.0, 1.0)]), Some(1.0));
        assert_eq!(
            weighted_median(&mut [(9.0, 3.0), (1.0, 1.0), (2.0, 1.0)]),
            Some(9.0)
        );
        assert_eq!(weighted_median(&mut []), None);
        assert_eq!(weighted_median(&mut [(1.0, 0.0)]), None);
    }

    /// Speed: each class's median over the cells someone passed, so a few
    /// fast cells of a class do not move it (their mean would), and the
    /// uniform baseline is the median of every passed cell.
    #[test]
    fn speed_class_prior_is_each_class_median() {
        let (w, h) = (10, 1);
        let mut sem = Layers::zeros(5, w, h);
        let mut speed = Grid::zeros(w, h);
        // Pavement (channel 0): 1.0 on four cells, 10.0 on one. Terrain
        // (channel 3): 0.5 on three cells, nobody on two.
        for (c, v) in [1.0, 1.0, 10.0, 1.0, 1.0].into_iter().enumerate() {
            sem.channel_mut(0)[c] = 1.0;
            speed.set(c, 0, v);
        }
        for c in 5..10 {
            sem.channel_mut(3)[c] = 1.0;
            speed.set(c, 0, if c < 8 { 0.5 } else { 0.0 });
        }
        let mut s = ynet5_scene("a", 0.4, sem);
        s.speed = Some(speed);
        let prior = ClassPrior::fit(&[&s], Target::Speed).unwrap();
        assert_eq!(prior.density[0], 1.0);
        assert_eq!(prior.density[3], 0.5);
        // Road: never seen, gets the median of all eight passed cells.
        assert_eq!(prior.density[1], 1.0);
        let p = prior.predict(&s).unwrap();
        assert_eq!(p.get(2, 0), 1.0);
        let u = median_speed_prior(&[&s], &s).unwrap();
        assert!(u.data().iter().all(|&v| v == 1.0));
    }

    #[test]
    fn uniform_prior_spreads_over_walkable_area_only() {
        // Y-Net classes: 0 pavement, 2 structure.
        let mut sem = Layers::zeros(5, 2, 1);
        sem.channel_mut(0).copy_from_slice(&[1.0, 0.25]);
        sem.channel_mut(2).copy_from_slice(&[0.0, 0.75]);
        let scene = ynet5_scene("t", 1.0, sem);
        let g = uniform_walkable_prior(&scene).unwrap();
        assert_eq!(g.data(), &[0.8, 0.2]);
    }
}
