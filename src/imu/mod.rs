//! IMU processing for the estimator: on-manifold preintegration between keyframes, the IMU
//! factor's residual and Jacobians, and IMU-rate state propagation for the flight controller.
//!
//! Conventions (shared with the rest of the crate):
//! - World frame `w`: z up, gravity aligned; gravity is `(0, 0, -GRAVITY)` m/s^2
//!   ([`crate::types::GRAVITY`]) unless [`PreintegrationParams::gravity`] says otherwise.
//! - Body frame `b` = IMU frame: gyro and accelerometer readings are in it, and so are the biases.
//!   A reading is `gyro = omega_b + b_g + noise`, `accel = R_w_b^T (a_w - g) + b_a + noise`.
//! - `NavState::rotation` is `R_w_b` (Hamilton `UnitQuaternion`), position and velocity are the
//!   body origin's in the world frame; `T_w_b` maps body points into the world.
//! - Timestamps are `i64` ns, everything else SI.
//! - Perturbations: rotations on the right, `R <- R Exp(dphi)` ([`crate::geometry::so3`]);
//!   positions, velocities and biases additively in their own frames (world for `p`, `v`).

pub mod factor;
pub mod preintegration;
pub mod propagator;
mod window;

pub use factor::{ImuFactorJacobians, imu_residual};
pub use preintegration::{PreintegratedDelta, Preintegration};
pub use propagator::{ImuPropagator, PropagatedState};

use crate::calib::ImuCalibration;
use crate::types::{GRAVITY, TimestampNs};
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};

/// Why IMU input was refused. Nothing in this module panics on bad input; it returns one of
/// these instead.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ImuError {
    #[error("IMU sample {index} at t = {t_ns} ns has a non-finite reading or timestamp")]
    NonFinite { index: usize, t_ns: TimestampNs },
    #[error("IMU sample {index} at t = {t_ns} ns does not follow the previous one at {prev_ns} ns")]
    NotIncreasing {
        index: usize,
        prev_ns: TimestampNs,
        t_ns: TimestampNs,
    },
    #[error("empty interval: end {t_j_ns} ns is not after start {t_i_ns} ns")]
    EmptyInterval {
        t_i_ns: TimestampNs,
        t_j_ns: TimestampNs,
    },
    #[error(
        "IMU samples span {first_ns:?}..{last_ns:?} ns, which does not cover {t_i_ns}..{t_j_ns} ns"
    )]
    NotCovered {
        t_i_ns: TimestampNs,
        t_j_ns: TimestampNs,
        first_ns: Option<TimestampNs>,
        last_ns: Option<TimestampNs>,
    },
    #[error("invalid IMU parameter {name} = {value}: {why}")]
    InvalidParameter {
        name: &'static str,
        value: f64,
        why: &'static str,
    },
    #[error("non-finite bias estimate")]
    NonFiniteBias,
}

/// Gyroscope and accelerometer biases in the body (IMU) frame: rad/s and m/s^2.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ImuBias {
    pub gyro: Vector3<f64>,
    pub accel: Vector3<f64>,
}

impl ImuBias {
    pub fn new(gyro: Vector3<f64>, accel: Vector3<f64>) -> Self {
        ImuBias { gyro, accel }
    }

    pub fn is_finite(&self) -> bool {
        self.gyro
            .iter()
            .chain(self.accel.iter())
            .all(|x| x.is_finite())
    }
}

/// The part of the vehicle state the IMU constrains: `R_w_b`, body position and velocity in the
/// world frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NavState {
    pub rotation: UnitQuaternion<f64>,
    pub position: Vector3<f64>,
    pub velocity: Vector3<f64>,
}

impl NavState {
    /// From a pose `T_w_b` and a world-frame velocity.
    pub fn from_pose(pose: &Isometry3<f64>, velocity: Vector3<f64>) -> Self {
        NavState {
            rotation: pose.rotation,
            position: pose.translation.vector,
            velocity,
        }
    }

    /// `T_w_b`.
    pub fn pose(&self) -> Isometry3<f64> {
        Isometry3::from_parts(Translation3::from(self.position), self.rotation)
    }
}

/// Continuous-time white-noise densities and bias random walks (the Kalibr / EuRoC `sensor.yaml`
/// figures). Preintegration discretises them per sample interval `dt`: white noise as
/// `sigma^2 / dt` on the interval's mean reading, random walk as `sigma^2 dt` on the bias.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ImuNoise {
    /// rad/s/sqrt(Hz).
    pub gyro_noise_density: f64,
    /// m/s^2/sqrt(Hz).
    pub accel_noise_density: f64,
    /// rad/s^2/sqrt(Hz).
    pub gyro_random_walk: f64,
    /// m/s^3/sqrt(Hz).
    pub accel_random_walk: f64,
}

impl ImuNoise {
    pub fn from_calibration(c: &ImuCalibration) -> Self {
        ImuNoise {
            gyro_noise_density: c.gyro_noise_density,
            accel_noise_density: c.accel_noise_density,
            gyro_random_walk: c.gyro_random_walk,
            accel_random_walk: c.accel_random_walk,
        }
    }

    fn validate(&self) -> Result<(), ImuError> {
        for (name, value) in [
            ("gyro_noise_density", self.gyro_noise_density),
            ("accel_noise_density", self.accel_noise_density),
            ("gyro_random_walk", self.gyro_random_walk),
            ("accel_random_walk", self.accel_random_walk),
        ] {
            if !(value.is_finite() && value >= 0.0) {
                return Err(ImuError::InvalidParameter {
                    name,
                    value,
                    why: "must be finite and non-negative",
                });
            }
        }
        Ok(())
    }
}

/// Everything preintegration needs besides the samples and the bias.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PreintegrationParams {
    pub noise: ImuNoise,
    /// Gravity in the world frame, m/s^2.
    pub gravity: Vector3<f64>,
    /// [`Preintegration::update_bias`] re-integrates the stored samples when the gyro bias
    /// estimate moves farther than this (rad/s) from the linearisation point: the first-order
    /// correction's error grows with the square of the move.
    pub repropagate_gyro_bias: f64,
    /// The same for the accelerometer bias, m/s^2.
    pub repropagate_accel_bias: f64,
}

impl PreintegrationParams {
    /// The calibration's noise, gravity `(0, 0, -GRAVITY)`, and re-integration thresholds of
    /// 0.01 rad/s and 0.1 m/s^2 (past them the first-order correction is off by more than the
    /// noise of a one-second window).
    pub fn from_calibration(c: &ImuCalibration) -> Self {
        PreintegrationParams {
            noise: ImuNoise::from_calibration(c),
            gravity: Vector3::new(0.0, 0.0, -GRAVITY),
            repropagate_gyro_bias: 0.01,
            repropagate_accel_bias: 0.1,
        }
    }

    pub(crate) fn validate(&self) -> Result<(), ImuError> {
        self.noise.validate()?;
        for (name, value) in [
            ("gravity.x", self.gravity.x),
            ("gravity.y", self.gravity.y),
            ("gravity.z", self.gravity.z),
        ] {
            if !value.is_finite() {
                return Err(ImuError::InvalidParameter {
                    name,
                    value,
                    why: "must be finite",
                });
            }
        }
        for (name, value) in [
            ("repropagate_gyro_bias", self.repropagate_gyro_bias),
            ("repropagate_accel_bias", self.repropagate_accel_bias),
        ] {
            if value.is_nan() || value < 0.0 {
                return Err(ImuError::InvalidParameter {
                    name,
                    value,
                    why: "must be non-negative (infinity disables re-integration)",
                });
            }
        }
        Ok(())
    }
}

impl Default for PreintegrationParams {
    fn default() -> Self {
        Self::from_calibration(&ImuCalibration::euroc_default())
    }
}
