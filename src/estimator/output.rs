//! What the estimator hands to the outputs (TUM writer, MAVLink link, target localisation).
//!
//! Frames: `state` is `T_w_b` with the world z-up and gravity-aligned and the body = IMU frame;
//! velocity in the world frame; angular velocity in the body frame (bias-corrected gyro). The
//! link converts to PX4's NED/FRD with `link::frames` (and the IMU -> FLU mounting).

use crate::imu::{ImuBias, NavState};
use crate::types::TimestampNs;
use nalgebra::Vector3;

/// One estimate, either at a camera frame (optimised) or at an IMU sample (propagated).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EstimatorOutput {
    pub t_ns: TimestampNs,
    pub state: NavState,
    pub bias: ImuBias,
    /// Body-frame angular velocity, rad/s (gyro minus bias).
    pub angular_velocity: Vector3<f64>,
    /// Marginal variances: world position (m^2), body rotation (rad^2, right perturbation),
    /// world velocity (m^2/s^2). NaN where the estimator does not know them.
    pub position_var: Vector3<f64>,
    pub rotation_var: Vector3<f64>,
    pub velocity_var: Vector3<f64>,
    /// Estimator resets (re-initialisations) so far; PX4's `reset_counter` follows it.
    pub resets: u32,
    /// Tracking health 0..=100 (0 = not initialised / lost): the tracked landmarks, halved
    /// while the window fails a consistency check (`estimator::window::health`).
    pub quality: u8,
    /// True for an optimised keyframe/frame estimate, false for an IMU-rate propagation.
    pub optimised: bool,
}
