//! The estimator: static initialisation, and the sliding-window optimiser (in progress).

pub mod output;
pub mod static_init;

pub use output::EstimatorOutput;
