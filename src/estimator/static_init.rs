//! Static initialisation: a vehicle at rest reads gravity on its accelerometer and its bias on
//! its gyroscope, which fixes roll, pitch and the gyro bias before it moves.
//!
//! What rest cannot give: yaw (unobservable, set to 0 here) and the accelerometer bias (it is
//! indistinguishable from a tilt until the vehicle rotates). A bias of b m/s^2 across the gravity
//! axis tilts the estimate by about atan(b / g): EuRoC V1_01's ground-truth accelerometer bias of
//! 0.55 m/s^2 on y is 3.2 deg. The window optimiser must refine both once the vehicle moves.

use nalgebra::{Rotation3, UnitQuaternion, Vector3};

use crate::types::{GRAVITY, ImuSample, TimestampNs};

/// Thresholds that decide whether a window of IMU samples is "at rest".
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StillnessParams {
    /// Largest standard deviation of the specific-force norm, m/s^2.
    pub accel_std_max: f64,
    /// Largest standard deviation of each gyro axis, rad/s.
    pub gyro_std_max: f64,
    /// Shortest window, seconds.
    pub min_duration_s: f64,
}

impl Default for StillnessParams {
    fn default() -> Self {
        // A multirotor on the ground with its motors idling vibrates: EuRoC V1_01 before take-off
        // shows an accel-norm std of 0.2-0.25 m/s^2 and a gyro std of 0.015-0.035 rad/s per second
        // of data, while flight gives 1-2 m/s^2 and 0.1-0.2 rad/s.
        StillnessParams {
            accel_std_max: 0.35,
            gyro_std_max: 0.05,
            min_duration_s: 0.5,
        }
    }
}

/// The result of a static initialisation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StaticInit {
    /// `R_w_b` with yaw 0, rotating the measured specific force onto world +z (up).
    pub rotation: UnitQuaternion<f64>,
    /// Mean gyro reading = gyro bias, rad/s.
    pub gyro_bias: Vector3<f64>,
    /// Mean specific force, m/s^2 (its norm minus g hints at the accelerometer bias along gravity).
    pub mean_accel: Vector3<f64>,
    pub samples: usize,
    pub t_start_ns: TimestampNs,
    pub t_end_ns: TimestampNs,
}

/// Why the samples do not give a static initialisation.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum StaticInitError {
    #[error("{0} IMU samples over {1:.3} s: too short for a static initialisation")]
    TooShort(usize, f64),
    #[error(
        "the vehicle is moving (accel-norm std {accel_std:.3} m/s^2, max gyro std {gyro_std:.4} rad/s)"
    )]
    Moving { accel_std: f64, gyro_std: f64 },
    #[error("non-finite IMU sample at {0} ns")]
    NonFinite(TimestampNs),
}

/// Initialises from samples taken at rest (all of `samples`).
pub fn static_init(
    samples: &[ImuSample],
    p: &StillnessParams,
) -> Result<StaticInit, StaticInitError> {
    let n = samples.len();
    let span = match (samples.first(), samples.last()) {
        (Some(a), Some(b)) => (b.t_ns - a.t_ns) as f64 * 1e-9,
        _ => 0.0,
    };
    if n < 10 || span < p.min_duration_s {
        return Err(StaticInitError::TooShort(n, span));
    }
    if let Some(s) = samples
        .iter()
        .find(|s| !(s.gyro.iter().chain(s.accel.iter()).all(|v| v.is_finite())))
    {
        return Err(StaticInitError::NonFinite(s.t_ns));
    }
    let nf = n as f64;
    let mean_accel = samples.iter().map(|s| s.accel).sum::<Vector3<f64>>() / nf;
    let gyro_bias = samples.iter().map(|s| s.gyro).sum::<Vector3<f64>>() / nf;
    let norm_mean = samples.iter().map(|s| s.accel.norm()).sum::<f64>() / nf;
    let accel_std = (samples
        .iter()
        .map(|s| (s.accel.norm() - norm_mean).powi(2))
        .sum::<f64>()
        / nf)
        .sqrt();
    let gyro_var = samples
        .iter()
        .map(|s| (s.gyro - gyro_bias).component_mul(&(s.gyro - gyro_bias)))
        .sum::<Vector3<f64>>()
        / nf;
    let gyro_std = gyro_var.max().sqrt();
    if accel_std > p.accel_std_max || gyro_std > p.gyro_std_max {
        return Err(StaticInitError::Moving {
            accel_std,
            gyro_std,
        });
    }
    // At rest the specific force is R_w_b^T (0, 0, g): rotate the measured direction onto +z by
    // the smallest rotation, which leaves yaw at an arbitrary (but deterministic) value, then
    // remove that yaw so the body's heading is 0.
    let up_body = mean_accel.normalize();
    let r = UnitQuaternion::rotation_between(&up_body, &Vector3::z()).unwrap_or_else(|| {
        // Upside down: any half turn about a horizontal axis.
        UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI)
    });
    let yaw = Rotation3::from(r).euler_angles().2;
    let rotation = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), -yaw) * r;
    Ok(StaticInit {
        rotation,
        gyro_bias,
        mean_accel,
        samples: n,
        t_start_ns: samples[0].t_ns,
        t_end_ns: samples[n - 1].t_ns,
    })
}

/// Tilt (angle between the body's up axes) of two attitudes, degrees: the roll/pitch error
/// without the unobservable yaw.
pub fn tilt_error_deg(a: &UnitQuaternion<f64>, b: &UnitQuaternion<f64>) -> f64 {
    let (ua, ub) = (a.inverse() * Vector3::z(), b.inverse() * Vector3::z());
    ua.angle(&ub).to_degrees()
}

/// The magnitude of gravity the accelerometer saw, for sanity checks against [`GRAVITY`].
pub fn gravity_mismatch(init: &StaticInit) -> f64 {
    init.mean_accel.norm() - GRAVITY
}

#[cfg(test)]
mod tests {
    use super::*;

    fn still(q: UnitQuaternion<f64>, bg: Vector3<f64>, n: usize) -> Vec<ImuSample> {
        (0..n)
            .map(|k| ImuSample {
                t_ns: k as i64 * 5_000_000,
                gyro: bg + Vector3::new(1e-3, -1e-3, 5e-4) * ((k % 3) as f64 - 1.0),
                accel: q.inverse() * Vector3::new(0.0, 0.0, GRAVITY)
                    + Vector3::new(0.01, 0.0, -0.01) * ((k % 2) as f64),
            })
            .collect()
    }

    #[test]
    fn recovers_tilt_and_gyro_bias_at_rest() {
        let q = UnitQuaternion::from_euler_angles(0.2, -0.35, 1.3);
        let bg = Vector3::new(0.002, -0.02, 0.07);
        let init = static_init(&still(q, bg, 400), &StillnessParams::default()).unwrap();
        assert!(tilt_error_deg(&init.rotation, &q) < 0.1);
        assert!((init.gyro_bias - bg).norm() < 1e-3);
        // Yaw is set to zero: the body x axis projects onto world x.
        let x = init.rotation * Vector3::x();
        assert!(x.y.abs() < 1e-9 && x.x > 0.0);
    }

    #[test]
    fn refuses_motion_short_windows_and_nan() {
        let q = UnitQuaternion::identity();
        let mut s = still(q, Vector3::zeros(), 400);
        for (k, x) in s.iter_mut().enumerate() {
            x.gyro.z += 0.3 * ((k as f64) * 0.1).sin();
        }
        assert!(matches!(
            static_init(&s, &StillnessParams::default()),
            Err(StaticInitError::Moving { .. })
        ));
        assert!(matches!(
            static_init(&s[..5], &StillnessParams::default()),
            Err(StaticInitError::TooShort(..))
        ));
        let mut s = still(q, Vector3::zeros(), 400);
        s[7].accel.x = f64::NAN;
        assert!(matches!(
            static_init(&s, &StillnessParams::default()),
            Err(StaticInitError::NonFinite(_))
        ));
    }
}
