//! Spatial Earth mover's distance in metres between two grid distributions.

use std::fmt;

use super::error::MetricsError;
use super::grid::{accurate_sum, normalised_pair, quantise};
use super::simplex::{FlowProblem, FlowSolution, SimplexError};

/// Largest number of (source cell, sink cell) pairs for which the Euclidean
/// EMD is solved exactly as a bipartite transport problem. Above it the
/// dense problem would need too much memory and time (each pair is an arc),
/// and [`spatial_emd`] falls back to the 16-neighbour grid graph.
pub const EXACT_EUCLIDEAN_MAX_ARCS: usize = 4_000_000;

/// Worst-case ratio between the shortest-path metric of the 16-neighbour
/// grid graph and the Euclidean distance: `1 / cos(atan(1/2) / 2)
/// = sqrt(2 sqrt5 / (sqrt5 + 2)) ≈ 1.0274863`, i.e. at most 2.75 % too long.
///
/// The 16 unit moves point at angles 0°, 26.57°, 45°, 63.43°, ...; a
/// displacement between two adjacent move directions `u`, `v` is best made of
/// `u` and `v` steps only, and the detour is worst halfway between them, so
/// the ratio is `1 / cos(α / 2)` for the widest gap `α = atan(1/2)` (between
/// (1,0) and (2,1)). Directions along a move are exact. The same bound holds
/// for the EMD because it holds for every pair of cells.
pub const GRID16_MAX_OVERESTIMATE: f64 = 1.027_486_296_746_015_7;

/// Total number of integer mass units each distribution is quantised to.
/// A power of two keeps `p * MASS_UNITS` exact in floating point; `2^50`
/// leaves room in `i64` for flows and in `i128` for total costs, and makes the
/// quantisation error negligible (see [`spatial_emd`]).
pub(super) const MASS_UNITS: i64 = 1 << 50;

/// Integer costs per cell of Euclidean length (1e-6 cell resolution).
pub(super) const EUCLIDEAN_COST_SCALE: f64 = 1e6;

/// The 16 moves of the approximate Euclidean grid graph.
pub(super) const MOVES_16: [(i64, i64); 16] = [
    (1, 0),
    (-1, 0),
    (0, 1),
    (0, -1),
    (1, 1),
    (1, -1),
    (-1, 1),
    (-1, -1),
    (1, 2),
    (1, -2),
    (-1, 2),
    (-1, -2),
    (2, 1),
    (2, -1),
    (-2, 1),
    (-2, -1),
];

/// Ground distance between cells used by [`spatial_emd`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub enum GroundDistance {
    /// L1 distance `(|dx| + |dy|) * cell_m`. The default because it is solved
    /// exactly and fast on any grid: agents walk on a grid-like floor plan,
    /// and L1 is what a 4-connected occupancy grid can represent.
    #[default]
    Manhattan,
    /// Straight-line distance `sqrt(dx² + dy²) * cell_m`: exact when the
    /// supports are small enough, otherwise approximated (see [`EmdMethod`]).
    Euclidean,
}

/// How a [`SpatialEmd`] value was obtained, so that approximations are never
/// mistaken for exact values in reports.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum EmdMethod {
    /// Exact EMD with Manhattan ground distance (min-cost flow on the
    /// 4-connected grid graph).
    ExactManhattan,
    /// Exact EMD with Euclidean ground distance (bipartite transport between
    /// source and sink cells), up to 1e-6 cell of cost resolution.
    ExactEuclidean,
    /// Approximate Euclidean EMD: min-cost flow on the 16-neighbour grid
    /// graph. Never below the exact value and at most
    /// [`GRID16_MAX_OVERESTIMATE`] times it (≤ 2.75 % too high).
    GridGraph16Euclidean,
}

impl EmdMethod {
    /// Whether the value is the exact EMD for its ground distance.
    pub fn is_exact(self) -> bool {
        !matches!(self, EmdMethod::GridGraph16Euclidean)
    }

    /// The ground distance the value refers to.
    pub fn ground_distance(self) -> GroundDistance {
        match self {
            EmdMethod::ExactManhattan => GroundDistance::Manhattan,
            EmdMethod::ExactEuclidean | EmdMethod::GridGraph16Euclidean => {
                GroundDistance::Euclidean
            }
        }
    }
}

impl fmt::Display for EmdMethod {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            EmdMethod::ExactManhattan => "exact, Manhattan ground distance",
            EmdMethod::ExactEuclidean => "exact, Euclidean ground distance",
            EmdMethod::GridGraph16Euclidean => {
                "APPROXIMATE, Euclidean ground distance via the 16-neighbour grid graph \
                 (over-estimates by at most 2.75%)"
            }
        })
    }
}

/// A spatial EMD in metres together with the method that produced it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SpatialEmd {
    /// Earth mover's distance between the normalised distributions, metres.
    pub metres: f64,
    /// Exact or approximate, and for which ground distance.
    pub method: EmdMethod,
}

impl fmt::Display for SpatialEmd {
    /// `"0.4640 m (exact, Euclidean ground distance)"`; honours a precision
    /// such as `{:.3}`.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match f.precision() {
            Some(prec) => write!(f, "{:.*} m ({})", prec, self.metres, self.method),
            None => write!(f, "{} m ({})", self.metres, self.method),
        }
    }
}

/// Earth mover's distance between P (ground truth) and Q (prediction), in
/// metres: the least average distance that mass must travel to turn the
/// normalised P into the normalised Q. Unlike the paper's histogram "EMD"
/// ([`paper_emd`](super::paper_emd)) it depends on where the mass is, which is
/// what a prior of human motion is about.
///
/// Both grids are row-major `width * height` cells of `cell_m` metres
/// (`f32` or `f64`), normalised to sum 1. Cell `(row, col)` is at
/// `(col * cell_m, row * cell_m)`.
///
/// * [`GroundDistance::Manhattan`]: exact, as a min-cost flow on the
///   4-connected grid graph (every cell is a transit node, each edge costs one
///   cell), whose optimal cost equals the EMD with L1 ground distance.
/// * [`GroundDistance::Euclidean`]: mass common to P and Q stays in place (for
///   a metric this is optimal), and if (cells with surplus) × (cells with
///   deficit) ≤ [`EXACT_EUCLIDEAN_MAX_ARCS`], the bipartite transport problem
///   between them is solved exactly (integer costs of 1e-6 cell, the plan is
///   then costed with exact lengths, so the value is within 1e-6 · `cell_m`
///   of the optimum); otherwise the 16-neighbour grid graph gives a value
///   between the exact EMD and [`GRID16_MAX_OVERESTIMATE`] times it. The
///   returned [`EmdMethod`] says which.
///
/// Masses are quantised to integers summing to 2^50 so that the network
/// simplex works in exact integer arithmetic; this changes the EMD by at most
/// `n_cells / 2^50` times the grid diameter (below 1e-10 of the diameter
/// for a million cells).
///
/// Run time (release build, `bench/src/bin/emd_speed.rs`, a shared 2-core
/// machine): on a 100 × 200 map the Manhattan EMD takes about 0.1–0.15 s for
/// dense maps, the exact Euclidean one about 0.2 s for supports of ~1,300
/// cells, and the 16-neighbour fallback about 0.4 s for dense maps.
///
/// # Errors
/// [`MetricsError`] if the sizes differ, a cell is negative or non-finite, a
/// grid sums to zero, `cell_m` is not positive and finite, or the grid is too
/// large for 32-bit node indices.
pub fn spatial_emd<P, Q>(
    p: &[P],
    q: &[Q],
    width: usize,
    height: usize,
    cell_m: f64,
    ground: GroundDistance,
) -> Result<SpatialEmd, MetricsError>
where
    P: Copy + Into<f64>,
    Q: Copy + Into<f64>,
{
    if !(cell_m.is_finite() && cell_m > 0.0) {
        return Err(MetricsError::InvalidParameter {
            name: "cell_m",
            value: cell_m,
            expected: "positive and finite",
        });
    }
    let supply = net_supply(p, q, width, height)?;
    let (cells, method) = match ground {
        GroundDistance::Manhattan => (
            manhattan_grid_cells(&supply, width, height)?,
            EmdMethod::ExactManhattan,
        ),
        GroundDistance::Euclidean => {
            let sources = supply.iter().filter(|&&b| b > 0).count();
            let sinks = supply.iter().filter(|&&b| b < 0).count();
            let pairs = sources.checked_mul(sinks);
            if pairs.is_some_and(|a| a <= EXACT_EUCLIDEAN_MAX_ARCS) {
                (
                    bipartite_cells(&supply, width, PairCost::Euclidean)?,
                    EmdMethod::ExactEuclidean,
                )
            } else {
                (
                    grid16_cells(&supply, width, height)?,
                    EmdMethod::GridGraph16Euclidean,
                )
            }
        }
    };
    Ok(SpatialEmd {
        metres: cells * cell_m,
        method,
    })
}

/// Quantised net supply per cell: P's units minus Q's units.
pub(super) fn net_supply<P, Q>(
    p: &[P],
    q: &[Q],
    width: usize,
    height: usize,
) -> Result<Vec<i64>, MetricsError>
where
    P: Copy + Into<f64>,
    Q: Copy + Into<f64>,
{
    let (p, q) = normalised_pair(p, q, width, height)?;
    let pu = quantise(&p, MASS_UNITS);
    let qu = quantise(&q, MASS_UNITS);
    Ok(pu.iter().zip(&qu).map(|(a, b)| a - b).collect())
}

fn solver_error(err: SimplexError, cells: usize) -> MetricsError {
    match err {
        SimplexError::TooLarge => MetricsError::TooLarge {
            cells,
            reason: "node indices or costs exceed the solver's integer range",
        },
        SimplexError::Unbalanced => MetricsError::SolverFailure("supplies do not balance"),
        SimplexError::Infeasible => MetricsError::SolverFailure("transport problem infeasible"),
        SimplexError::Unbounded => MetricsError::SolverFailure("transport problem unbounded"),
        SimplexError::NegativeCost => MetricsError::SolverFailure("negative arc cost"),
    }
}

fn check_node_count(cells: usize) -> Result<(), MetricsError> {
    if cells >= u32::MAX as usize {
        return Err(MetricsError::TooLarge {
            cells,
            reason: "more than 2^32 - 1 cells",
        });
    }
    Ok(())
}

/// Exact Manhattan EMD in cells: min-cost flow on the 4-connected grid.
pub(super) fn manhattan_grid_cells(
    supply: &[i64],
    width: usize,
    height: usize,
) -> Result<f64, MetricsError> {
    let cells = supply.len();
    check_node_count(cells)?;
    if supply.iter().all(|&b| b == 0) {
        return Ok(0.0);
    }
    let problem = manhattan_grid_problem(supply, width, height);
    let solution = problem.solve().map_err(|e| solver_error(e, cells))?;
    Ok(solution.total_cost as f64 / MASS_UNITS as f64)
}

/// The 4-connected grid graph: one node per cell, an arc each way between
/// horizontal and vertical neighbours, unit cost. Its shortest-path metric is
/// the L1 distance in cells.
pub(super) fn manhattan_grid_problem(supply: &[i64], width: usize, height: usize) -> FlowProblem {
    let edges = width.saturating_sub(1) * height + width * height.saturating_sub(1);
    let mut problem = FlowProblem::new(supply.to_vec(), 2 * edges);
    for r in 0..height {
        for c in 0..width {
            let i = r * width + c;
            if c + 1 < width {
                problem.add_arc(i, i + 1, 1);
                problem.add_arc(i + 1, i, 1);
            }
            if r + 1 < height {
                problem.add_arc(i, i + width, 1);
                problem.add_arc(i + width, i, 1);
            }
        }
    }
    problem
}

/// Ground cost between two cells of a bipartite transport problem.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum PairCost {
    /// `|dx| + |dy|` (used to cross-check the grid-graph solver).
    #[cfg_attr(not(test), allow(dead_code))]
    Manhattan,
    /// `sqrt(dx² + dy²)`.
    Euclidean,
}

impl PairCost {
    /// Integer cost used by the simplex and exact length in cells.
    fn cost(self, dx: i64, dy: i64) -> (i64, f64) {
        match self {
            PairCost::Manhattan => {
                let d = dx.abs() + dy.abs();
                (d, d as f64)
            }
            PairCost::Euclidean => {
                let len = ((dx * dx + dy * dy) as f64).sqrt();
                ((len * EUCLIDEAN_COST_SCALE).round() as i64, len)
            }
        }
    }
}

/// Exact EMD in cells as a bipartite transport problem between the cells with
/// surplus (sources) and the cells with deficit (sinks).
pub(super) fn bipartite_cells(
    supply: &[i64],
    width: usize,
    metric: PairCost,
) -> Result<f64, MetricsError> {
    let cells = supply.len();
    let sources: Vec<usize> = (0..cells).filter(|&i| supply[i] > 0).collect();
    let sinks: Vec<usize> = (0..cells).filter(|&i| supply[i] < 0).collect();
    if sources.is_empty() {
        return Ok(0.0);
    }
    check_node_count(sources.len() + sinks.len())?;
    let node_supply: Vec<i64> = sources.iter().chain(&sinks).map(|&i| supply[i]).collect();
    let k = sources.len();
    let mut problem = FlowProblem::new(node_supply, k * sinks.len());
    let mut lengths = Vec::with_capacity(k * sinks.len());
    let xy = |i: usize| ((i % width) as i64, (i / width) as i64);
    for (a, &s) in sources.iter().enumerate() {
        let (sx, sy) = xy(s);
        for (b, &t) in sinks.iter().enumerate() {
            let (tx, ty) = xy(t);
            let (cost, len) = metric.cost(tx - sx, ty - sy);
            problem.add_arc(a, k + b, cost);
            lengths.push(len);
        }
    }
    let solution = problem.solve().map_err(|e| solver_error(e, cells))?;
    Ok(match metric {
        PairCost::Manhattan => solution.total_cost as f64 / MASS_UNITS as f64,
        PairCost::Euclidean => exact_length_cost(&solution, &lengths),
    })
}

/// Cost of a plan in cells, using exact (unrounded) arc lengths.
fn exact_length_cost(solution: &FlowSolution, lengths: &[f64]) -> f64 {
    let total = accurate_sum(
        solution
            .flow
            .iter()
            .zip(lengths)
            .filter(|(&f, _)| f > 0)
            .map(|(&f, &len)| f as f64 * len),
    );
    total / MASS_UNITS as f64
}

/// Approximate Euclidean EMD in cells: min-cost flow on the 16-neighbour grid
/// graph (see [`GRID16_MAX_OVERESTIMATE`]).
pub(super) fn grid16_cells(
    supply: &[i64],
    width: usize,
    height: usize,
) -> Result<f64, MetricsError> {
    let cells = supply.len();
    check_node_count(cells)?;
    if supply.iter().all(|&b| b == 0) {
        return Ok(0.0);
    }
    let (problem, lengths) = grid16_problem(supply, width, height);
    let solution = problem.solve().map_err(|e| solver_error(e, cells))?;
    Ok(exact_length_cost(&solution, &lengths))
}

/// The 16-neighbour grid graph with integer costs (1e-6 cell) and the exact
/// length of each arc in cells.
pub(super) fn grid16_problem(
    supply: &[i64],
    width: usize,
    height: usize,
) -> (FlowProblem, Vec<f64>) {
    let (w, h) = (width as i64, height as i64);
    let costs = MOVES_16.map(|(dx, dy)| PairCost::Euclidean.cost(dx, dy));
    let mut problem = FlowProblem::new(supply.to_vec(), 16 * supply.len());
    let mut lengths = Vec::with_capacity(16 * supply.len());
    for r in 0..h {
        for c in 0..w {
            let i = (r * w + c) as usize;
            for (&(dx, dy), &(cost, len)) in MOVES_16.iter().zip(&costs) {
                let (tc, tr) = (c + dx, r + dy);
                if (0..w).contains(&tc) && (0..h).contains(&tr) {
                    problem.add_arc(i, (tr * w + tc) as usize, cost);
                    lengths.push(len);
                }
            }
        }
    }
    (problem, lengths)
}
