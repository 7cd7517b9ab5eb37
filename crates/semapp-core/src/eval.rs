//! Evaluation: baselines that need no network (cross-validation and reports
//! build on these).

use crate::dataset::Scene;
use crate::grid::Grid;

#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    #[error("scene \"{0}\" has no walkable cell for a uniform prior")]
    NothingWalkable(String),
}

/// The uniform prior over walkable cells: each cell weighted by the fraction
/// of its area covered by walkable classes ([`ClassSet::walkable`]),
/// normalised to sum 1.
///
/// [`ClassSet::walkable`]: crate::semantics::ClassSet::walkable
pub fn uniform_walkable_prior(scene: &Scene) -> Result<Grid, EvalError> {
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
        return Err(EvalError::NothingWalkable(scene.meta.name.clone()));
    }
    Ok(g)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dataset::{Provenance, SceneMeta};
    use crate::grid::Layers;
    use crate::semantics::ClassSet;

    #[test]
    fn uniform_prior_spreads_over_walkable_area_only() {
        let set = ClassSet::ynet5(); // 0 pavement, 2 structure
        let mut sem = Layers::zeros(5, 2, 1);
        sem.channel_mut(0).copy_from_slice(&[1.0, 0.25]);
        sem.channel_mut(2).copy_from_slice(&[0.0, 0.75]);
        let scene = Scene {
            meta: SceneMeta {
                name: "t".into(),
                cell_m: 1.0,
                width: 2,
                height: 1,
                track_count: None,
                class_set: set,
                provenance: Provenance::default(),
            },
            semantics: sem,
            occupancy: None,
            dwell: None,
            stops: None,
            speed: None,
            reference: None,
        };
        let g = uniform_walkable_prior(&scene).unwrap();
        assert_eq!(g.data(), &[0.8, 0.2]);
    }
}
