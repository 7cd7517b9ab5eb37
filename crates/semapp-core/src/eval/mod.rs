//! Evaluation: leave-one-map-out (or leave-one-scene-out) cross-validation,
//! paired statistics and reports. The baselines themselves live in
//! [`crate::baselines`].

pub mod config;
pub mod crossval;
pub mod report;
pub mod stats;

pub use crate::baselines::{
    median_speed_prior, uniform_walkable_prior, BaselineError, ClassPrior, LogLinear,
};
