//! semapp-core: priors of human motion (occupancy, stops, speed) from semantic maps.
//!
//! The modules follow the pipeline: [`semantics`] (class sets, map loading,
//! rasterising) and [`tracks`] (trajectory formats) feed [`priors`]
//! (ground-truth grids), stored as scenes by [`dataset`], cut into training
//! samples by [`crops`] and scored by [`metrics`]. [`models`] defines the
//! networks (their CPU kernels live in [`kernels`]), [`objective`] what they predict and are trained against,
//! [`train`] fits them, [`predict`] applies them to whole maps, and
//! [`baselines`] and [`eval`] compare them; [`rendering`] draws pictures,
//! [`sim`] makes synthetic cities, and [`io`] holds the file helpers.

pub mod baselines;
pub mod crops;
pub mod dataset;
pub mod eval;
pub mod export;
pub mod grid;
pub mod import;
pub mod io;
pub mod kernels;
pub mod metrics;
pub mod models;
pub mod objective;
pub mod predict;
pub mod priors;
pub mod rendering;
pub mod runtime;
pub mod semantics;
pub mod sim;
pub mod tracks;
pub mod train;
