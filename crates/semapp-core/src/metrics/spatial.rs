//! Spatial Earth mover's distance in metres between two grid distributions.

use std::fmt;

use super::error::GridRole;
use super::error::MetricsError;
use super::grid::{accurate_sum, check_sizes, checked_cell, normalised_pair, quantise};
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

/// Largest grid (in cells) whose EMD [`spatial_emd`] solves as it is. A
/// larger grid is first coarsened into square blocks of cells, few enough
/// blocks to fit this limit, and the EMD between the coarsened maps is
/// returned with a bound on its distance from the exact value
/// ([`spatial_emd_coarsened`]): the network simplex on the full grid of a
/// city-sized map would take hours.
pub const EXACT_MAX_CELLS: usize = 1 << 16;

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
    /// Approximate Manhattan EMD: the exact EMD between the two maps
    /// coarsened into `block` × `block`-cell blocks, each block's mass at
    /// its centre. Within [`SpatialEmd::bound_m`] of the exact value.
    CoarseManhattan { block: u32 },
    /// Approximate Euclidean EMD between the coarsened maps (the coarse
    /// problem solved exactly, or on the 16-neighbour graph when `grid16`).
    /// Within [`SpatialEmd::bound_m`] of the exact value.
    CoarseEuclidean { block: u32, grid16: bool },
}

impl EmdMethod {
    /// Whether the value is the exact EMD for its ground distance.
    pub fn is_exact(self) -> bool {
        matches!(self, EmdMethod::ExactManhattan | EmdMethod::ExactEuclidean)
    }

    /// The ground distance the value refers to.
    pub fn ground_distance(self) -> GroundDistance {
        match self {
            EmdMethod::ExactManhattan | EmdMethod::CoarseManhattan { .. } => {
                GroundDistance::Manhattan
            }
            EmdMethod::ExactEuclidean
            | EmdMethod::GridGraph16Euclidean
            | EmdMethod::CoarseEuclidean { .. } => GroundDistance::Euclidean,
        }
    }
}

impl fmt::Display for EmdMethod {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            EmdMethod::ExactManhattan => f.write_str("exact, Manhattan ground distance"),
            EmdMethod::ExactEuclidean => f.write_str("exact, Euclidean ground distance"),
            EmdMethod::GridGraph16Euclidean => f.write_str(
                "APPROXIMATE, Euclidean ground distance via the 16-neighbour grid graph \
                 (over-estimates by at most 2.75%)",
            ),
            EmdMethod::CoarseManhattan { block } => write!(
                f,
                "APPROXIMATE, Manhattan ground distance between {block}x{block}-cell blocks"
            ),
            EmdMethod::CoarseEuclidean { block, grid16 } => write!(
                f,
                "APPROXIMATE, Euclidean ground distance between {block}x{block}-cell blocks{}",
                if *grid16 {
                    " via the 16-neighbour grid graph"
                } else {
                    ""
                }
            ),
        }
    }
}

/// A spatial EMD in metres together with the method that produced it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SpatialEmd {
    /// Earth mover's distance between the normalised distributions, metres.
    pub metres: f64,
    /// Exact or approximate, and for which ground distance.
    pub method: EmdMethod,
    /// The exact EMD lies within `metres ± bound_m` (0 when exact, up to
    /// the quantisation of the masses; see [`spatial_emd`]).
    pub bound_m: f64,
}

impl SpatialEmd {
    fn exact(metres: f64, method: EmdMethod) -> Self {
        Self {
            metres,
            method,
            bound_m: 0.0,
        }
    }
}

impl fmt::Display for SpatialEmd {
    /// `"0.4640 m (exact, Euclidean ground distance)"`, with `± bound` for an
    /// approximation; honours a precision such as `{:.3}`.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let prec = f.precision().unwrap_or(4);
        write!(f, "{:.*} m", prec, self.metres)?;
        if self.bound_m > 0.0 {
            write!(f, " ± {:.*} m", prec, self.bound_m)?;
        }
        write!(f, " ({})", self.method)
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
/// A grid of more than [`EXACT_MAX_CELLS`] cells is coarsened first
/// ([`spatial_emd_coarsened`] with the smallest block that fits), and the
/// value comes with its bound.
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
    check_cell_m(cell_m)?;
    let cells = check_sizes(p.len(), q.len(), width, height)?;
    if cells > EXACT_MAX_CELLS {
        let block = block_to_fit(width, height, EXACT_MAX_CELLS);
        return spatial_emd_coarsened(p, q, width, height, cell_m, ground, block);
    }
    full_grid_emd(p, q, width, height, cell_m, ground)
}

/// [`spatial_emd`] on the grid as it is, however large.
fn full_grid_emd<P, Q>(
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
    let metres = cells * cell_m;
    Ok(match method {
        EmdMethod::GridGraph16Euclidean => SpatialEmd {
            metres,
            method,
            // The exact value lies in [metres / ratio, metres].
            bound_m: metres * (1.0 - 1.0 / GRID16_MAX_OVERESTIMATE),
        },
        _ => SpatialEmd::exact(metres, method),
    })
}

fn check_cell_m(cell_m: f64) -> Result<(), MetricsError> {
    if !(cell_m.is_finite() && cell_m > 0.0) {
        return Err(MetricsError::InvalidParameter {
            name: "cell_m",
            value: cell_m,
            expected: "positive and finite",
        });
    }
    Ok(())
}

/// The smallest block side `k` for which `ceil(w / k) * ceil(h / k) <= max_cells`.
pub(super) fn block_to_fit(width: usize, height: usize, max_cells: usize) -> usize {
    let mut k = 1;
    while width.div_ceil(k) * height.div_ceil(k) > max_cells.max(1) {
        k += 1;
    }
    k
}

/// The EMD between P and Q coarsened into `block` × `block`-cell blocks
/// (the map padded with empty cells to whole blocks), each block's mass at
/// its centre, and a bound on its distance from the exact EMD.
///
/// The bound: with `s = P - Q` and `s_k` its coarsening, the EMD is a norm
/// of the signed measure, so `|EMD(s) - EMD(s_k)| <= EMD(s - s_k)`, and
/// `s - s_k` moves each cell's net mass `|s_i|` to its block's centre, so
/// `EMD(s - s_k) <= Σ_i |s_i| d(i, centre(i))` (at most `block - 1` cells for
/// Manhattan). Mass that P and Q share costs nothing, so the bound is tight
/// where the prediction is close to the truth. An inexact coarse solve (the
/// 16-neighbour graph) adds its own bound.
///
/// Validates like [`spatial_emd`]; memory is two `f64` per block, and the
/// full grid is read twice. A block of 1 solves the full grid exactly,
/// whatever its size.
pub fn spatial_emd_coarsened<P, Q>(
    p: &[P],
    q: &[Q],
    width: usize,
    height: usize,
    cell_m: f64,
    ground: GroundDistance,
    block: usize,
) -> Result<SpatialEmd, MetricsError>
where
    P: Copy + Into<f64>,
    Q: Copy + Into<f64>,
{
    check_cell_m(cell_m)?;
    if block == 0 {
        return Err(MetricsError::InvalidParameter {
            name: "block",
            value: 0.0,
            expected: "at least 1",
        });
    }
    check_sizes(p.len(), q.len(), width, height)?;
    if block == 1 {
        return full_grid_emd(p, q, width, height, cell_m, ground);
    }
    let p_scale = checked_scale(p, width, GridRole::GroundTruth)?;
    let q_scale = checked_scale(q, width, GridRole::Prediction)?;
    let (cw, ch) = (width.div_ceil(block), height.div_ceil(block));
    let mut cp = vec![0f64; cw * ch];
    let mut cq = vec![0f64; cw * ch];
    let half = (block as f64 - 1.0) / 2.0;
    let mut bound_cells = 0f64;
    for r in 0..height {
        let dy = (r % block) as f64 - half;
        let row = (r / block) * cw;
        for c in 0..width {
            let i = r * width + c;
            let a = p[i].into() / p_scale.0 / p_scale.1;
            let b = q[i].into() / q_scale.0 / q_scale.1;
            let j = row + c / block;
            cp[j] += a;
            cq[j] += b;
            let dx = (c % block) as f64 - half;
            let d = match ground {
                GroundDistance::Manhattan => dx.abs() + dy.abs(),
                GroundDistance::Euclidean => dx.hypot(dy),
            };
            bound_cells += (a - b).abs() * d;
        }
    }
    let coarse = spatial_emd(&cp, &cq, cw, ch, cell_m * block as f64, ground)?;
    let method = match (ground, coarse.method) {
        (GroundDistance::Manhattan, _) => EmdMethod::CoarseManhattan {
            block: block as u32,
        },
        (GroundDistance::Euclidean, m) => EmdMethod::CoarseEuclidean {
            block: block as u32,
            grid16: m == EmdMethod::GridGraph16Euclidean,
        },
    };
    Ok(SpatialEmd {
        metres: coarse.metres,
        method,
        // A little slack for the rounding of the sum itself.
        bound_m: coarse.bound_m + bound_cells * cell_m * (1.0 + 1e-12),
    })
}

/// Validates a grid (finite, non-negative, not all zero) cell by cell and
/// returns `(max, sum / max)`: dividing by both normalises it, and values
/// near `f64::MAX` cannot overflow the sum.
fn checked_scale<T: Copy + Into<f64>>(
    data: &[T],
    width: usize,
    grid: GridRole,
) -> Result<(f64, f64), MetricsError> {
    let mut max = 0f64;
    for (i, &x) in data.iter().enumerate() {
        max = max.max(checked_cell(x.into(), i, width, grid)?);
    }
    if max <= 0.0 {
        return Err(MetricsError::EmptyDistribution { grid });
    }
    Ok((max, accurate_sum(data.iter().map(|&x| x.into() / max))))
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
