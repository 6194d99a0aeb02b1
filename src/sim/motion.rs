//! Smooth vehicle motion with exact derivatives, so the synthetic IMU is consistent with the
//! ground-truth poses by construction.
//!
//! Attitude follows a multirotor: the thrust axis is aligned with the commanded acceleration
//! (`a - g`) and yaw is free, so roll and pitch come out of the motion as on a real MAV. The body
//! frame is EuRoC's IMU frame (x up, y right, z forward when level), because the simulator uses
//! EuRoC's camera-IMU calibration by default.

use nalgebra::{Isometry3, Matrix3, Rotation3, Translation3, UnitQuaternion, Vector3};

use crate::types::GRAVITY;

/// Pose, world velocity and acceleration, and body angular rate at one instant.
#[derive(Debug, Clone, Copy)]
pub struct MotionState {
    /// `T_w_b`.
    pub pose: Isometry3<f64>,
    pub velocity: Vector3<f64>,
    pub acceleration: Vector3<f64>,
    /// Angular velocity of the body in the body frame, rad/s.
    pub omega_body: Vector3<f64>,
}

/// A trajectory defined for `t` in `[0, duration]` seconds.
pub trait Motion: Sync {
    fn duration(&self) -> f64;
    /// Position, velocity and acceleration at `t`, world frame.
    fn translational(&self, t: f64) -> (Vector3<f64>, Vector3<f64>, Vector3<f64>);
    /// The attitude `R_w_b` at `t`.
    fn rotation(&self, t: f64) -> UnitQuaternion<f64>;

    /// The full state; the body rate is the central difference of the attitude over 2 us,
    /// accurate to ~1e-9 rad/s for motions this smooth.
    fn state(&self, t: f64) -> MotionState {
        let (p, v, a) = self.translational(t);
        let q = self.rotation(t);
        let h = 1e-6;
        let dq = self.rotation(t - h).inverse() * self.rotation(t + h);
        MotionState {
            pose: Isometry3::from_parts(Translation3::from(p), q),
            velocity: v,
            acceleration: a,
            omega_body: dq.scaled_axis() / (2.0 * h),
        }
    }
}

/// `R_v_b`: EuRoC IMU axes (x up, y right, z forward) in a forward-left-up vehicle frame.
pub fn vehicle_from_body() -> Rotation3<f64> {
    Rotation3::from_matrix_unchecked(Matrix3::new(0.0, 0.0, 1.0, 0.0, -1.0, 0.0, 1.0, 0.0, 0.0))
}

/// Multirotor attitude for an acceleration and a yaw (differential flatness).
pub fn multirotor_attitude(acc: &Vector3<f64>, yaw: f64) -> UnitQuaternion<f64> {
    let thrust = acc + Vector3::new(0.0, 0.0, GRAVITY);
    let z = thrust.normalize();
    let heading = Vector3::new(yaw.cos(), yaw.sin(), 0.0);
    let y = z.cross(&heading).normalize();
    let x = y.cross(&z);
    let r_wv = Rotation3::from_matrix_unchecked(Matrix3::from_columns(&[x, y, z]));
    UnitQuaternion::from_rotation_matrix(&(r_wv * vehicle_from_body()))
}

/// C3 smoothstep (septic: 35x^4 - 84x^5 + 70x^6 - 20x^7) and its first two derivatives. Its
/// first three derivatives vanish at both ends, so jerk, and with it the multirotor's body rate
/// (which follows the direction of the acceleration), stays continuous when a flight starts.
fn smoothstep(x: f64) -> (f64, f64, f64) {
    if x <= 0.0 {
        (0.0, 0.0, 0.0)
    } else if x >= 1.0 {
        (1.0, 0.0, 0.0)
    } else {
        let (x2, y) = (x * x, 1.0 - x);
        (
            x2 * x2 * (35.0 - 84.0 * x + 70.0 * x2 - 20.0 * x2 * x),
            140.0 * x2 * x * y * y * y,
            420.0 * x2 * y * y * (1.0 - 2.0 * x),
        )
    }
}

/// One sinusoidal component per axis: amplitude (m), angular frequency (rad/s), phase.
#[derive(Debug, Clone, Copy)]
pub struct Wave {
    pub amp: Vector3<f64>,
    pub freq: Vector3<f64>,
    pub phase: Vector3<f64>,
}

/// Lissajous-like flight: hover for `rest_s`, ramp into a sum of sinusoids over `ramp_s`
/// (C3, so neither the accelerometer nor the gyro jumps), yaw oscillating about a mean heading.
#[derive(Debug, Clone)]
pub struct Lissajous {
    pub centre: Vector3<f64>,
    pub waves: Vec<Wave>,
    pub yaw_mean: f64,
    pub yaw_amp: f64,
    pub yaw_freq: f64,
    pub rest_s: f64,
    pub ramp_s: f64,
    pub duration_s: f64,
}

impl Lissajous {
    fn ramp(&self, t: f64) -> (f64, f64, f64) {
        let (s, ds, dds) = smoothstep((t - self.rest_s) / self.ramp_s);
        (s, ds / self.ramp_s, dds / (self.ramp_s * self.ramp_s))
    }

    fn yaw(&self, t: f64) -> f64 {
        let (s, _, _) = self.ramp(t);
        self.yaw_mean + s * self.yaw_amp * (self.yaw_freq * t).sin()
    }
}

impl Motion for Lissajous {
    fn duration(&self) -> f64 {
        self.duration_s
    }

    fn translational(&self, t: f64) -> (Vector3<f64>, Vector3<f64>, Vector3<f64>) {
        // f(t) = sum of waves, with time counted from the end of the hover so that f is small
        // while the ramp blends it in.
        let (mut f, mut df, mut ddf) = (Vector3::zeros(), Vector3::zeros(), Vector3::zeros());
        for w in &self.waves {
            for i in 0..3 {
                let arg = w.freq[i] * (t - self.rest_s) + w.phase[i];
                let (s, c) = arg.sin_cos();
                f[i] += w.amp[i] * s;
                df[i] += w.amp[i] * w.freq[i] * c;
                ddf[i] -= w.amp[i] * w.freq[i] * w.freq[i] * s;
            }
        }
        let (s, ds, dds) = self.ramp(t);
        let p = self.centre + f * s;
        let v = df * s + f * ds;
        let a = ddf * s + df * (2.0 * ds) + f * dds;
        (p, v, a)
    }

    fn rotation(&self, t: f64) -> UnitQuaternion<f64> {
        let (_, _, a) = self.translational(t);
        multirotor_attitude(&a, self.yaw(t))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hover_attitude_is_level_with_body_x_up() {
        let q = multirotor_attitude(&Vector3::zeros(), 0.3);
        let x_up = q * Vector3::x();
        assert!((x_up - Vector3::z()).norm() < 1e-12);
        let forward = q * Vector3::z();
        assert!((forward - Vector3::new(0.3f64.cos(), 0.3f64.sin(), 0.0)).norm() < 1e-12);
    }

    #[test]
    fn derivatives_match_finite_differences() {
        let m = Lissajous {
            centre: Vector3::new(0.0, 0.0, 1.5),
            waves: vec![Wave {
                amp: Vector3::new(1.0, 0.8, 0.3),
                freq: Vector3::new(0.5, 0.7, 0.9),
                phase: Vector3::new(0.0, 1.0, 2.0),
            }],
            yaw_mean: 0.0,
            yaw_amp: 0.5,
            yaw_freq: 0.3,
            rest_s: 1.0,
            ramp_s: 2.0,
            duration_s: 10.0,
        };
        for t in [0.5, 1.5, 2.9, 5.0] {
            let h = 1e-5;
            let (p0, v0, a0) = m.translational(t);
            let (p1, v1, _) = m.translational(t + h);
            let (pm, vm, _) = m.translational(t - h);
            assert!(((p1 - pm) / (2.0 * h) - v0).norm() < 1e-7);
            assert!(((v1 - vm) / (2.0 * h) - a0).norm() < 1e-6);
            let _ = p0;
        }
        // The body rate is continuous where the ramp starts and ends (no jerk jump).
        // A continuous rate changes ten times less over a ten times shorter interval.
        for t in [1.0, 3.0] {
            let change = |h: f64| (m.state(t + h).omega_body - m.state(t - h).omega_body).norm();
            let (a, b) = (change(1e-3), change(1e-4));
            assert!(
                b < 0.2 * a + 1e-7,
                "body rate jumps at {t} s: {b} over 2e-4 s vs {a} over 2e-3 s"
            );
        }
        let (s, ds, dds) = smoothstep(0.3);
        let (s1, ds1, _) = smoothstep(0.3 + 1e-6);
        let (s0, ds0, _) = smoothstep(0.3 - 1e-6);
        assert!(((s1 - s0) / 2e-6 - ds).abs() < 1e-6 && ((ds1 - ds0) / 2e-6 - dds).abs() < 1e-5);
        assert!(s > 0.0 && s < 1.0);
        // At rest the vehicle hovers: zero body rate.
        assert!(m.state(0.5).omega_body.norm() < 1e-9);
    }
}
