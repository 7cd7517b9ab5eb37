//! Errors shared by all metrics.

use std::fmt;

/// Which of the two compared grids a value or problem belongs to, so that an
/// error message tells the caller which input to look at.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum GridRole {
    /// P, the ground-truth distribution.
    GroundTruth,
    /// Q, the predicted distribution.
    Prediction,
}

impl fmt::Display for GridRole {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            GridRole::GroundTruth => f.write_str("P (ground truth)"),
            GridRole::Prediction => f.write_str("Q (prediction)"),
        }
    }
}

/// Why a metric could not be computed.
///
/// Inputs are rejected rather than silently repaired: a negative or NaN cell
/// or an all-zero map almost always means a bug upstream, and a metric value
/// computed from it would be meaningless.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum MetricsError {
    /// The two grids do not both have `width * height` cells.
    #[error(
        "size mismatch: a grid of width {width} x height {height} needs {} cells, \
         but P (ground truth) has {p_len} and Q (prediction) has {q_len}",
        expected_cells(.width, .height)
    )]
    SizeMismatch {
        /// Declared grid width (columns).
        width: usize,
        /// Declared grid height (rows).
        height: usize,
        /// Number of values in P.
        p_len: usize,
        /// Number of values in Q.
        q_len: usize,
    },
    /// The two grids have different shapes (width x height).
    #[error(
        "shape mismatch: P (ground truth) is {p_width} x {p_height} cells but Q (prediction) is \
         {q_width} x {q_height}"
    )]
    ShapeMismatch {
        p_width: usize,
        p_height: usize,
        q_width: usize,
        q_height: usize,
    },
    /// A cell holds a negative value (a distribution cannot be negative).
    #[error("{grid} has a negative value {value} at (row {row}, col {col})")]
    NegativeValue {
        /// The grid holding the value.
        grid: GridRole,
        /// Row of the cell (0 = first row of the row-major data).
        row: usize,
        /// Column of the cell.
        col: usize,
        /// The offending value.
        value: f64,
    },
    /// A cell holds NaN or an infinity.
    #[error("{grid} has a non-finite value {value} at (row {row}, col {col})")]
    NonFiniteValue {
        /// The grid holding the value.
        grid: GridRole,
        /// Row of the cell.
        row: usize,
        /// Column of the cell.
        col: usize,
        /// The offending value.
        value: f64,
    },
    /// A grid has zero total mass, so it cannot be normalised to sum 1.
    #[error(
        "{grid} is empty: its total mass is zero, so it cannot be normalised to a distribution"
    )]
    EmptyDistribution {
        /// The empty grid.
        grid: GridRole,
    },
    /// A speed ground truth in which nobody passed (no cell above zero).
    #[error(
        "the speed ground truth has no cell where someone passed, so there is nothing to score"
    )]
    NoObservedSpeed,
    /// A scalar parameter (such as `eps` or `cell_m`) is out of range.
    #[error("invalid parameter {name} = {value}: it must be {expected}")]
    InvalidParameter {
        /// Parameter name as in the function signature.
        name: &'static str,
        /// The value given.
        value: f64,
        /// What the value must be.
        expected: &'static str,
    },
    /// The grid is too large for the exact solver's integer ranges.
    #[error("grid of {cells} cells is too large for the exact EMD solver ({reason})")]
    TooLarge {
        /// Number of cells of the grid.
        cells: usize,
        /// Which limit was hit.
        reason: &'static str,
    },
    /// The network simplex ended in a state that a correct implementation
    /// cannot reach; this is a bug, not a problem with the input.
    #[error("internal error in the EMD network simplex: {0} (this is a bug, please report it)")]
    SolverFailure(&'static str),
}

// Takes references because thiserror passes fields by reference.
fn expected_cells(width: &usize, height: &usize) -> String {
    match width.checked_mul(*height) {
        Some(n) => n.to_string(),
        None => "more than usize::MAX".to_string(),
    }
}
