//! Frame conversions between rpeod and PX4.
//!
//! rpeod's world is z-up and gravity-aligned; this module reads it as ENU (x east, y north,
//! z up), and the vehicle body as FLU (x forward, y left, z up). PX4 wants NED (x north, y east,
//! z down) and FRD (x forward, y right, z down). Both changes are fixed axis permutations:
//!
//! - position ENU -> NED: (x, y, z) -> (y, x, -z), the matrix `R_ned_enu`;
//! - body FLU -> FRD: (x, y, z) -> (x, -y, -z), the matrix `R_flu_frd` (its own inverse);
//! - attitude: `R_ned_frd = R_ned_enu * R_enu_flu * R_flu_frd`;
//! - body rates and body velocities: FLU -> FRD as above.
//!
//! The estimator's body is the IMU frame, which is rarely mounted FLU (EuRoC's IMU has x up):
//! `T_flu_imu` (the vehicle body from the IMU) turns an IMU pose into the FLU body pose first.

use nalgebra::{Isometry3, Matrix3, Rotation3, UnitQuaternion, Vector3};

/// `R_ned_enu`: maps ENU vectors into NED.
pub fn r_ned_enu() -> Rotation3<f64> {
    Rotation3::from_matrix_unchecked(Matrix3::new(0.0, 1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, -1.0))
}

/// `R_flu_frd` (= `R_frd_flu`): maps FRD vectors into FLU.
pub fn r_flu_frd() -> Rotation3<f64> {
    Rotation3::from_matrix_unchecked(Matrix3::new(1.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, -1.0))
}

/// ENU position -> NED position.
pub fn enu_to_ned(p: &Vector3<f64>) -> Vector3<f64> {
    Vector3::new(p.y, p.x, -p.z)
}

/// FLU body vector (velocity, angular rate) -> FRD.
pub fn flu_to_frd(v: &Vector3<f64>) -> Vector3<f64> {
    Vector3::new(v.x, -v.y, -v.z)
}

/// FRD body vector (PX4's IMU readings: specific force, angular rate) -> FLU. The same sign
/// flips as [`flu_to_frd`]: a 180 degree turn about x is its own inverse.
pub fn frd_to_flu(v: &Vector3<f64>) -> Vector3<f64> {
    Vector3::new(v.x, -v.y, -v.z)
}

/// Attitude `R_enu_flu` -> `R_ned_frd`, normalised.
pub fn attitude_to_ned_frd(q_enu_flu: &UnitQuaternion<f64>) -> UnitQuaternion<f64> {
    let r = r_ned_enu() * q_enu_flu.to_rotation_matrix() * r_flu_frd();
    UnitQuaternion::from_rotation_matrix(&r)
}

/// A vehicle state in PX4's conventions, ready for ODOMETRY.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NedState {
    /// Position of the body in the local NED frame, m.
    pub position: Vector3<f64>,
    /// `q_ned_frd` (Hamilton, w first when sent).
    pub attitude: UnitQuaternion<f64>,
    /// Velocity in the FRD body frame, m/s.
    pub velocity_body: Vector3<f64>,
    /// Angular rate in the FRD body frame, rad/s.
    pub rates_body: Vector3<f64>,
}

/// Converts an estimate of the IMU (`T_w_imu`, world velocity, IMU-frame angular rate) into the
/// FRD body's state in NED, given the mounting `T_flu_imu`.
pub fn imu_state_to_ned(
    t_w_imu: &Isometry3<f64>,
    v_world: &Vector3<f64>,
    omega_imu: &Vector3<f64>,
    t_flu_imu: &Isometry3<f64>,
) -> NedState {
    let t_w_flu = t_w_imu * t_flu_imu.inverse();
    let r_flu_w = t_w_flu.rotation.inverse();
    let v_flu = r_flu_w * v_world;
    let omega_flu = t_flu_imu.rotation * omega_imu;
    NedState {
        position: enu_to_ned(&t_w_flu.translation.vector),
        attitude: attitude_to_ned_frd(&t_w_flu.rotation),
        velocity_body: flu_to_frd(&v_flu),
        rates_body: flu_to_frd(&omega_flu),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::FRAC_PI_2;

    #[test]
    fn axis_permutations() {
        assert_eq!(
            enu_to_ned(&Vector3::new(1.0, 2.0, 3.0)),
            Vector3::new(2.0, 1.0, -3.0)
        );
        assert_eq!(
            flu_to_frd(&Vector3::new(1.0, 2.0, 3.0)),
            Vector3::new(1.0, -2.0, -3.0)
        );
        assert!(
            (r_ned_enu() * Vector3::new(1.0, 2.0, 3.0) - Vector3::new(2.0, 1.0, -3.0)).norm()
                < 1e-15
        );
        assert!((r_ned_enu().matrix().determinant() - 1.0).abs() < 1e-15);
        assert!((r_flu_frd().matrix().determinant() - 1.0).abs() < 1e-15);
    }

    #[test]
    fn headings_map_to_px4_yaw() {
        // FLU body facing north (ENU yaw 90 deg) is NED/FRD identity (yaw 0).
        let north = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), FRAC_PI_2);
        let q = attitude_to_ned_frd(&north);
        assert!(q.angle_to(&UnitQuaternion::identity()) < 1e-12);
        // Facing east (ENU identity) is NED yaw +90 deg (clockwise seen from above).
        let q = attitude_to_ned_frd(&UnitQuaternion::identity());
        let (roll, pitch, yaw) = q.euler_angles();
        assert!(roll.abs() < 1e-12 && pitch.abs() < 1e-12 && (yaw - FRAC_PI_2).abs() < 1e-12);
        // Nose up in ENU/FLU (pitch about FLU y, i.e. left, by -30 deg) is positive PX4 pitch.
        let nose_up = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), FRAC_PI_2)
            * UnitQuaternion::from_axis_angle(&Vector3::y_axis(), -0.5);
        let (_, pitch, _) = attitude_to_ned_frd(&nose_up).euler_angles();
        assert!((pitch - 0.5).abs() < 1e-12, "{pitch}");
    }

    #[test]
    fn random_attitudes_stay_consistent() {
        for k in 0..50 {
            let a = k as f64 * 0.37;
            let q =
                UnitQuaternion::from_euler_angles(a.sin(), 0.5 * a.cos(), 3.0 * (0.3 * a).sin());
            let n = attitude_to_ned_frd(&q);
            assert!((n.quaternion().norm() - 1.0).abs() < 1e-6);
            // A body vector mapped either way lands on the same world vector.
            let v_flu = Vector3::new(0.3, -1.2, 0.7);
            let via_enu = enu_to_ned(&(q * v_flu));
            let via_frd = n * flu_to_frd(&v_flu);
            assert!((via_enu - via_frd).norm() < 1e-12);
        }
    }

    #[test]
    fn imu_mounting_is_applied() {
        // EuRoC-style IMU: x up, y right, z forward (in FLU: x_imu = up, y_imu = -left, z_imu = forward).
        let r_flu_imu = Rotation3::from_matrix_unchecked(Matrix3::new(
            0.0, 0.0, 1.0, 0.0, -1.0, 0.0, 1.0, 0.0, 0.0,
        ));
        let t_flu_imu = Isometry3::from_parts(
            Vector3::new(0.1, 0.0, 0.0).into(),
            UnitQuaternion::from_rotation_matrix(&r_flu_imu),
        );
        // Vehicle level, facing north, 2 m up, flying north at 1 m/s, yawing left at 0.2 rad/s.
        let t_w_flu = Isometry3::from_parts(
            Vector3::new(5.0, 3.0, 2.0).into(),
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), FRAC_PI_2),
        );
        let t_w_imu = t_w_flu * t_flu_imu;
        let omega_imu = t_flu_imu.rotation.inverse() * Vector3::new(0.0, 0.0, 0.2);
        let s = imu_state_to_ned(
            &t_w_imu,
            &Vector3::new(0.0, 1.0, 0.0),
            &omega_imu,
            &t_flu_imu,
        );
        assert!((s.position - Vector3::new(3.0, 5.0, -2.0)).norm() < 1e-12);
        assert!(s.attitude.angle_to(&UnitQuaternion::identity()) < 1e-12);
        assert!((s.velocity_body - Vector3::new(1.0, 0.0, 0.0)).norm() < 1e-12);
        // Yawing left is a negative FRD z rate.
        assert!((s.rates_body - Vector3::new(0.0, 0.0, -0.2)).norm() < 1e-12);
    }
}
