//! Route flow: where the cheapest routes between a map's way in and way
//! out run. People in a drone video enter and leave at the frame's border
//! and at building entrances, and between them they take short, easy
//! paths; a cell's class says how easy it is to walk on, but only the
//! whole map says whether it lies on the way from anywhere to anywhere.
//!
//! The flow of a map, given a per-cell density `d` (the class prior's,
//! relative to its mean over the map):
//!
//! - *endpoints*: cells every `step_m` along the border and on entrances,
//!   weighted by `d` (an entrance by at least `entrance_weight`), the ones
//!   lighter than `min_weight` of the heaviest dropped;
//! - *cost* of crossing a cell `1 / max(d, 0.01)^alpha`, between 8-connected
//!   neighbours the step's length times the mean of the two cells' costs;
//! - *flow* of a cell: the sum over ordered pairs of endpoints (s, t) of
//!   `w_s w_t` if the cheapest route from s to t passes it (t included,
//!   s not).
//!
//! Every endpoint's cheapest routes form one shortest-path tree, so the
//! flow is one Dijkstra per endpoint and a sum over its tree: cost
//! `O(E N log N)` for `E` endpoints on `N` cells (E is capped by
//! `max_endpoints`, the spacing doubling until they fit). The log-linear
//! model takes `ln(box mean of flow / mean flow + 0.1)` over the squares
//! of [`RouteConfig::radii_m`] as features ([`super::LogLinearConfig::routes`]).

use std::cmp::Reverse;
use std::collections::{BTreeSet, BinaryHeap};

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::grid::Layers;

/// How route-flow features are computed.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RouteConfig {
    /// Radii (m) of the squares over which the flow is averaged, one
    /// feature each.
    pub radii_m: Vec<f64>,
    /// A cell costs `(relative density)^-alpha` to cross.
    pub alpha: f64,
    /// Spacing (m) of the endpoints along the border and on entrances.
    pub step_m: f64,
    /// An entrance's endpoint weight at least, in units of the map's mean density.
    pub entrance_weight: f64,
    /// Endpoints lighter than this fraction of the heaviest are dropped.
    pub min_weight: f64,
    /// At most this many endpoints (the spacing doubles until they fit).
    pub max_endpoints: usize,
}

impl Default for RouteConfig {
    fn default() -> Self {
        Self {
            radii_m: vec![1.6],
            alpha: 3.0,
            step_m: 0.8,
            entrance_weight: 2.0,
            min_weight: 0.2,
            max_endpoints: 600,
        }
    }
}

/// Added to the relative flow before its logarithm: a cell no route
/// crosses is unlikely, not impossible.
const FLOW_FLOOR: f64 = 0.1;
/// The relative density below which a cell costs as much as at it.
const DENSITY_FLOOR: f64 = 0.01;
/// Sources whose trees are summed by one task (a fixed grouping keeps the
/// sum's order, and so the flow, the same on any number of threads).
const SOURCES_PER_TASK: usize = 8;

/// The route flow of a `w x h` map with per-cell density `density`
/// (row-major, any scale) and the fraction of entrance per cell
/// (`entrance`, or none), cells of `cell_m` metres. `None` when the
/// density is zero everywhere.
pub fn route_flow(
    density: &[f64],
    entrance: Option<&[f32]>,
    w: usize,
    h: usize,
    cell_m: f64,
    config: &RouteConfig,
) -> Option<Vec<f64>> {
    let n = w * h;
    assert_eq!(density.len(), n, "density has one value per cell");
    let mean = density.iter().sum::<f64>() / n as f64;
    if !(mean > 0.0 && mean.is_finite()) {
        return None;
    }
    let rel: Vec<f64> = density.iter().map(|&d| d / mean).collect();
    let cost: Vec<f64> = rel
        .iter()
        .map(|&d| d.max(DENSITY_FLOOR).powf(-config.alpha))
        .collect();
    let endpoints = endpoints(&rel, entrance, w, h, cell_m, config);
    let mut target = vec![0f64; n];
    for &(i, wt) in &endpoints {
        target[i] = wt;
    }
    let partial: Vec<Vec<f64>> = endpoints
        .par_chunks(SOURCES_PER_TASK)
        .map(|chunk| {
            let mut flow = vec![0f64; n];
            let mut tree = Tree::new(n);
            for &(s, ws) in chunk {
                tree.grow(&cost, w, h, s);
                let acc = tree.subtree_sums(&target);
                for (f, a) in flow.iter_mut().zip(acc) {
                    *f += ws * a;
                }
                flow[s] -= ws * tree.acc[s];
            }
            flow
        })
        .collect();
    let mut flow = vec![0f64; n];
    for p in partial {
        for (f, v) in flow.iter_mut().zip(p) {
            *f += v;
        }
    }
    Some(flow)
}

/// The endpoints (cell, weight) of a map of relative density `rel`.
fn endpoints(
    rel: &[f64],
    entrance: Option<&[f32]>,
    w: usize,
    h: usize,
    cell_m: f64,
    config: &RouteConfig,
) -> Vec<(usize, f64)> {
    let mut step = ((config.step_m / cell_m).round() as usize).max(1);
    loop {
        let mut cells = BTreeSet::new();
        for c in (0..w).step_by(step) {
            cells.insert(c);
            cells.insert((h - 1) * w + c);
        }
        for r in (0..h).step_by(step) {
            cells.insert(r * w);
            cells.insert(r * w + w - 1);
        }
        let is_entrance = |i: usize| entrance.is_some_and(|e| e[i] > 0.5);
        if entrance.is_some() {
            for r in (0..h).step_by(step) {
                for c in (0..w).step_by(step) {
                    if is_entrance(r * w + c) {
                        cells.insert(r * w + c);
                    }
                }
            }
        }
        let weighted: Vec<(usize, f64)> = cells
            .into_iter()
            .map(|i| {
                let door = if is_entrance(i) {
                    config.entrance_weight
                } else {
                    0.0
                };
                (i, rel[i].max(door))
            })
            .collect();
        let heaviest = weighted.iter().map(|e| e.1).fold(0.0, f64::max);
        let kept: Vec<(usize, f64)> = weighted
            .into_iter()
            .filter(|e| e.1 > config.min_weight * heaviest)
            .collect();
        if kept.len() <= config.max_endpoints.max(2) || step >= w.max(h) {
            return kept;
        }
        step *= 2;
    }
}

/// One source's shortest-path tree over the grid, reused between sources.
/// Written here rather than taken from a graph crate: the tree sum needs
/// the settle order and parents on a dense grid, which those crates return
/// through a hash map per source.
struct Tree {
    dist: Vec<f64>,
    parent: Vec<usize>,
    /// Cells in the order Dijkstra settled them.
    order: Vec<usize>,
    done: Vec<bool>,
    acc: Vec<f64>,
}

impl Tree {
    fn new(n: usize) -> Self {
        Self {
            dist: vec![f64::INFINITY; n],
            parent: vec![usize::MAX; n],
            order: Vec::with_capacity(n),
            done: vec![false; n],
            acc: vec![0.0; n],
        }
    }

    /// Dijkstra from `source` over 8-connected cells (ties settle the lower
    /// index first, so the tree does not depend on the heap's history).
    fn grow(&mut self, cost: &[f64], w: usize, h: usize, source: usize) {
        self.dist.fill(f64::INFINITY);
        self.parent.fill(usize::MAX);
        self.done.fill(false);
        self.order.clear();
        let mut heap = BinaryHeap::new();
        self.dist[source] = 0.0;
        heap.push(Reverse((Key(0.0), source)));
        while let Some(Reverse((Key(d), u))) = heap.pop() {
            if self.done[u] {
                continue;
            }
            self.done[u] = true;
            self.order.push(u);
            let (r, c) = ((u / w) as isize, (u % w) as isize);
            for (dr, dc, len) in STEPS {
                let (nr, nc) = (r + dr, c + dc);
                if nr < 0 || nc < 0 || nr >= h as isize || nc >= w as isize {
                    continue;
                }
                let v = nr as usize * w + nc as usize;
                if self.done[v] {
                    continue;
                }
                let nd = d + len * 0.5 * (cost[u] + cost[v]);
                if nd < self.dist[v] {
                    self.dist[v] = nd;
                    self.parent[v] = u;
                    heap.push(Reverse((Key(nd), v)));
                }
            }
        }
    }

    /// Per cell, the sum of `target` over the cells whose route from the
    /// source passes it (itself included).
    fn subtree_sums(&mut self, target: &[f64]) -> &[f64] {
        self.acc.copy_from_slice(target);
        for &v in self.order.iter().rev() {
            let p = self.parent[v];
            if p != usize::MAX {
                self.acc[p] += self.acc[v];
            }
        }
        &self.acc
    }
}

const DIAGONAL: f64 = std::f64::consts::SQRT_2;
const STEPS: [(isize, isize, f64); 8] = [
    (-1, 0, 1.0),
    (1, 0, 1.0),
    (0, -1, 1.0),
    (0, 1, 1.0),
    (-1, -1, DIAGONAL),
    (-1, 1, DIAGONAL),
    (1, -1, DIAGONAL),
    (1, 1, DIAGONAL),
];

/// A total order on finite distances for the heap.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Key(f64);

impl Eq for Key {}

impl PartialOrd for Key {
    fn partial_cmp(&self, other: &Self) -> Option<std::cmp::Ordering> {
        Some(self.cmp(other))
    }
}

impl Ord for Key {
    fn cmp(&self, other: &Self) -> std::cmp::Ordering {
        self.0.total_cmp(&other.0)
    }
}

/// The route features of a map: per radius, `ln(box mean of flow / mean
/// flow + 0.1)`, as `[cells, radii]` row-major (zeros' logarithm if no
/// route crosses the map).
pub fn route_features(flow: &[f64], w: usize, h: usize, cell_m: f64, radii_m: &[f64]) -> Vec<f32> {
    let n = w * h;
    let mean = flow.iter().sum::<f64>() / n as f64;
    let rel: Vec<f32> = flow
        .iter()
        .map(|&f| if mean > 0.0 { (f / mean) as f32 } else { 0.0 })
        .collect();
    let plane = Layers::from_vec(1, w, h, rel).expect("the flow has one value per cell");
    // The log-linear model's box means of one plane: its own value, then one per radius.
    let (boxes, nf) = super::loglinear::features(&plane, cell_m, radii_m);
    boxes
        .chunks(nf)
        .flat_map(|row| {
            row[1..]
                .iter()
                .map(|&m| (m as f64 + FLOW_FLOOR).ln() as f32)
        })
        .collect()
}

/// The fraction of entrance per cell of `semantics`, if its class set has
/// a class named "entrance".
pub fn entrance_plane<'a>(
    semantics: &'a Layers,
    class_set: &crate::semantics::ClassSet,
) -> Option<&'a [f32]> {
    class_set.index_of("entrance").map(|i| semantics.channel(i))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn config() -> RouteConfig {
        RouteConfig {
            step_m: 1.0,
            min_weight: 0.0,
            ..RouteConfig::default()
        }
    }

    /// On a 3 x 1 strip the endpoints are its three cells (every one is on
    /// the border); with unit weights each ordered pair's route adds 1 to
    /// the cells from the one after its source to its target.
    #[test]
    fn flow_on_a_strip_counts_the_routes_by_hand() {
        let flow = route_flow(&[1.0; 3], None, 3, 1, 1.0, &config()).unwrap();
        // Routes: 0->1 {1}, 0->2 {1,2}, 1->0 {0}, 1->2 {2}, 2->0 {1,0}, 2->1 {1}.
        assert_eq!(flow, vec![2.0, 4.0, 2.0]);
    }

    /// A cheap corridor draws the routes between the two ends of a map
    /// away from the straight line across expensive cells.
    #[test]
    fn routes_follow_the_cheap_cells() {
        let (w, h) = (9, 5);
        let mut d = vec![0.05; w * h];
        // A U-shaped corridor: down column 0, along row 4, up column 8.
        for r in 0..h {
            d[r * w] = 1.0;
            d[r * w + w - 1] = 1.0;
        }
        for c in 0..w {
            d[(h - 1) * w + c] = 1.0;
        }
        let cfg = RouteConfig {
            min_weight: 0.5,
            ..config()
        };
        let flow = route_flow(&d, None, w, h, 1.0, &cfg).unwrap();
        let mid = |r: usize| flow[r * w + w / 2];
        assert!(mid(4) > 0.0, "the corridor carries routes");
        for r in 1..4 {
            assert_eq!(mid(r), 0.0, "no route crosses the expensive middle");
        }
    }

    /// Entrances inside the map become endpoints, of at least the
    /// entrance weight: more routes lead to them.
    #[test]
    fn entrances_are_endpoints() {
        let (w, h) = (7, 7);
        let d = vec![1.0; w * h];
        let door = 3 * w + 3;
        let mut plane = vec![0f32; w * h];
        plane[door] = 1.0;
        let cfg = RouteConfig {
            step_m: 3.0,
            ..config()
        };
        let ends = endpoints(&d, Some(&plane), w, h, 1.0, &cfg);
        assert!(ends.contains(&(door, cfg.entrance_weight)), "{ends:?}");
        assert!(!endpoints(&d, None, w, h, 1.0, &cfg)
            .iter()
            .any(|e| e.0 == door));
        let without = route_flow(&d, None, w, h, 1.0, &cfg).unwrap();
        let with = route_flow(&d, Some(&plane), w, h, 1.0, &cfg).unwrap();
        assert!(
            with[door] > without[door],
            "{} vs {}",
            with[door],
            without[door]
        );
    }

    #[test]
    fn spacing_doubles_until_the_endpoints_fit() {
        let (w, h) = (40, 40);
        let rel = vec![1.0; w * h];
        let cfg = RouteConfig {
            max_endpoints: 20,
            ..config()
        };
        let e = endpoints(&rel, None, w, h, 1.0, &cfg);
        assert!(e.len() <= 20 && e.len() >= 10, "{}", e.len());
    }

    /// The flow is summed in a fixed order: the same bits on any number of threads.
    #[test]
    fn flow_does_not_depend_on_the_thread_count() {
        let (w, h) = (23, 17);
        let d: Vec<f64> = (0..w * h).map(|i| 0.1 + ((i * 37) % 11) as f64).collect();
        let cfg = config();
        let many = route_flow(&d, None, w, h, 1.0, &cfg).unwrap();
        let one = rayon::ThreadPoolBuilder::new()
            .num_threads(1)
            .build()
            .unwrap()
            .install(|| route_flow(&d, None, w, h, 1.0, &cfg).unwrap());
        assert_eq!(many, one);
    }

    #[test]
    fn an_empty_density_has_no_flow() {
        assert!(route_flow(&[0.0; 4], None, 2, 2, 1.0, &config()).is_none());
    }

    #[test]
    fn features_are_the_log_of_the_relative_flow() {
        let flow = [0.0, 2.0, 4.0, 2.0];
        let x = route_features(&flow, 4, 1, 1.0, &[0.4]);
        // Radius 0.4 m rounds to one cell: means over [0,1], [0,1,2], [1,2,3], [2,3].
        let rel = [0.0, 1.0, 2.0, 1.0];
        let want = [
            (rel[0] + rel[1]) / 2.0,
            (rel[0] + rel[1] + rel[2]) / 3.0,
            (rel[1] + rel[2] + rel[3]) / 3.0,
            (rel[2] + rel[3]) / 2.0,
        ];
        for (got, m) in x.iter().zip(want) {
            assert!((*got as f64 - (m + FLOW_FLOOR).ln()).abs() < 1e-6);
        }
    }
}
