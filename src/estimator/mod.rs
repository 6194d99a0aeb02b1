//! The estimator: initialisation and the tightly coupled sliding-window optimiser.
//!
//! Split as Basalt splits it: the factors (`reprojection`, and `imu::factor` for inertial
//! terms) know residuals and Jacobians; `window` owns the state, linearises, solves
//! (`cholesky`) and marginalises (`prior`); `static_init` gives gravity and the gyro bias.

pub mod cholesky;
pub mod online_calib;
pub mod output;
pub mod params;
pub mod prior;
pub mod reprojection;
pub mod static_init;
pub mod vi_align;
pub mod window;

pub use online_calib::CalibEstimate;
pub use output::EstimatorOutput;
pub use params::EstimatorParams;
pub use window::{EstimatorError, FrameTiming, ResetReason, Rig, SlidingWindow};
