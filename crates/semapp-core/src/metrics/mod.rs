//! Metrics for comparing a predicted human-motion prior Q with a ground-truth
//! occupancy distribution P on the same 2-D grid.
//!
//! All inputs are row-major grids (`&[f32]` or `&[f64]`) of `width * height`
//! cells; cell `(row, col)` is at index `row * width + col`. Both grids are
//! validated (same size, finite, non-negative, not all zero) and normalised
//! to sum 1 before any metric is computed; everything is computed in `f64`.
//!
//! * [`kl_divergence`] / [`reverse_kl`]: KL divergence exactly as in Falqueto
//!   et al. 2024 (zeros replaced by [`PAPER_EPS`], no renormalisation), to
//!   compare with the paper's tables.
//! * [`paper_emd`]: the paper's "EMD", a 1-D Wasserstein distance between
//!   8-bit value histograms. It ignores where the mass is.
//! * [`spatial_emd`]: the Earth mover's distance in metres, with an exact
//!   network-simplex solver for Manhattan (and small Euclidean) problems and
//!   a labelled, bounded approximation for large Euclidean ones; maps of
//!   more than [`EXACT_MAX_CELLS`] cells are coarsened first, the value
//!   reported with a bound on its error.

mod error;
mod grid;
mod kl;
mod paper_emd;
mod scores;
mod simplex;
mod spatial;
mod speed;

#[cfg(test)]
mod reference_tests;
#[cfg(test)]
mod tests;

pub use error::{GridRole, MetricsError};
pub use kl::{kl_divergence, reverse_kl, PAPER_EPS};
pub use paper_emd::paper_emd;
pub use scores::{same_shape, score, Scores};
pub use spatial::{
    spatial_emd, spatial_emd_coarsened, EmdMethod, GroundDistance, SpatialEmd,
    EXACT_EUCLIDEAN_MAX_ARCS, EXACT_MAX_CELLS, GRID16_MAX_OVERESTIMATE,
};
pub use speed::{speed_errors, SpeedErrors};
