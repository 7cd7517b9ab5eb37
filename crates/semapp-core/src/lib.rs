//! semapp-core: priors of human motion (occupancy, stops, speed) from semantic maps.
//!
//! The modules follow the pipeline: [`semantics`] (class sets, map loading,
//! rasterising) and [`tracks`] (trajectory formats) feed [`priors`]
//! (ground-truth grids), stored as scenes by [`dataset`], cut into training
//! samples by [`crops`] and scored by [`metrics`].

pub mod baselines;
pub mod crops;
pub mod dataset;
pub mod eval;
pub mod export;
pub mod grid;
pub mod import;
pub mod metrics;
pub mod models;
pub mod priors;
pub mod runtime;
pub mod semantics;
pub mod sim;
pub mod tracks;
pub mod train;
