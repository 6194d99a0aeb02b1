//! Sensor calibration as the rest of rpeod uses it: camera intrinsics, lens distortion,
//! sensor-to-body extrinsics and IMU noise figures.
//!
//! Extrinsics follow the `T_a_b` convention: [`CameraCalibration::t_b_s`] maps points from the
//! sensor (camera optical) frame into the body (IMU) frame, exactly like EuRoC's `T_BS`.

use nalgebra::{Isometry3, Matrix3, Rotation3, Translation3, UnitQuaternion, Vector3};
use serde::Serialize;

/// Lens distortion model with its coefficients, named as in Kalibr/EuRoC `sensor.yaml` files.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
#[serde(tag = "model", rename_all = "kebab-case")]
pub enum Distortion {
    /// Brown-Conrady: radial k1, k2 and tangential p1, p2 (OpenCV order).
    RadialTangential { k1: f64, k2: f64, p1: f64, p2: f64 },
    /// Kannala-Brandt equidistant fisheye: theta_d = theta (1 + k1 theta^2 + ... + k4 theta^8).
    Equidistant { k1: f64, k2: f64, k3: f64, k4: f64 },
}

impl Distortion {
    /// The name used in `sensor.yaml` (`distortion_model`).
    pub fn yaml_name(&self) -> &'static str {
        match self {
            Distortion::RadialTangential { .. } => "radial-tangential",
            Distortion::Equidistant { .. } => "equidistant",
        }
    }

    /// Coefficients in file order.
    pub fn coefficients(&self) -> [f64; 4] {
        match *self {
            Distortion::RadialTangential { k1, k2, p1, p2 } => [k1, k2, p1, p2],
            Distortion::Equidistant { k1, k2, k3, k4 } => [k1, k2, k3, k4],
        }
    }
}

/// Pinhole intrinsics in pixels.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Intrinsics {
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
}

/// One camera's full calibration.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct CameraCalibration {
    /// Image width and height in pixels.
    pub width: u32,
    pub height: u32,
    /// Nominal frame rate in Hz, as stated by the calibration file.
    pub rate_hz: f64,
    pub intrinsics: Intrinsics,
    pub distortion: Distortion,
    /// `T_B_S`: camera optical frame -> body (IMU) frame.
    #[serde(serialize_with = "serialize_isometry")]
    pub t_b_s: Isometry3<f64>,
}

/// IMU calibration: extrinsics and the continuous-time noise model used by preintegration.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ImuCalibration {
    /// Nominal sample rate in Hz.
    pub rate_hz: f64,
    /// Gyroscope white noise density, rad/s/sqrt(Hz).
    pub gyro_noise_density: f64,
    /// Gyroscope bias random walk, rad/s^2/sqrt(Hz).
    pub gyro_random_walk: f64,
    /// Accelerometer white noise density, m/s^2/sqrt(Hz).
    pub accel_noise_density: f64,
    /// Accelerometer bias random walk, m/s^3/sqrt(Hz).
    pub accel_random_walk: f64,
    /// `T_B_S`: IMU sensor frame -> body frame (identity on EuRoC, where body = IMU).
    #[serde(serialize_with = "serialize_isometry")]
    pub t_b_s: Isometry3<f64>,
}

impl ImuCalibration {
    /// EuRoC's ADIS16448 figures (the `imu0/sensor.yaml` shipped with every EuRoC sequence).
    pub fn euroc_default() -> Self {
        ImuCalibration {
            rate_hz: 200.0,
            gyro_noise_density: 1.6968e-4,
            gyro_random_walk: 1.9393e-5,
            accel_noise_density: 2.0e-3,
            accel_random_walk: 3.0e-3,
            t_b_s: Isometry3::identity(),
        }
    }
}

/// Why a 4x4 matrix is not accepted as a rigid transform.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RigidError {
    #[error("expected 16 values (4x4, row-major), got {0}")]
    WrongSize(usize),
    #[error("the last row must be [0, 0, 0, 1], got {0:?}")]
    BadLastRow([f64; 4]),
    #[error("the rotation block is not orthonormal with determinant +1 (max deviation {0:.2e})")]
    NotRotation(f64),
    #[error("the matrix contains a non-finite value")]
    NonFinite,
}

/// Builds a rigid transform from 16 row-major values (a `T_BS` block), re-orthonormalising the
/// rotation: calibration files print 12 digits, so an exact orthonormality check would reject
/// every real file, while a deviation above 1e-5 means the matrix is not a rotation at all.
pub fn isometry_from_row_major(data: &[f64]) -> Result<Isometry3<f64>, RigidError> {
    if data.len() != 16 {
        return Err(RigidError::WrongSize(data.len()));
    }
    if data.iter().any(|v| !v.is_finite()) {
        return Err(RigidError::NonFinite);
    }
    let last = [data[12], data[13], data[14], data[15]];
    if last != [0.0, 0.0, 0.0, 1.0] {
        return Err(RigidError::BadLastRow(last));
    }
    let r = Matrix3::new(
        data[0], data[1], data[2], data[4], data[5], data[6], data[8], data[9], data[10],
    );
    let deviation = (r.transpose() * r - Matrix3::identity()).abs().max();
    if deviation > 1e-5 || r.determinant() <= 0.0 {
        return Err(RigidError::NotRotation(deviation));
    }
    let q = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix(&r));
    let t = Translation3::from(Vector3::new(data[3], data[7], data[11]));
    Ok(Isometry3::from_parts(t, q))
}

/// The 16 row-major values of a rigid transform (for writing `T_BS`).
pub fn isometry_to_row_major(t: &Isometry3<f64>) -> [f64; 16] {
    let m = t.to_homogeneous();
    let mut out = [0.0; 16];
    for r in 0..4 {
        for c in 0..4 {
            out[r * 4 + c] = m[(r, c)];
        }
    }
    out
}

fn serialize_isometry<S: serde::Serializer>(t: &Isometry3<f64>, s: S) -> Result<S::Ok, S::Error> {
    isometry_to_row_major(t).serialize(s)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn row_major_round_trip() {
        let t = Isometry3::new(Vector3::new(0.1, -0.2, 0.3), Vector3::new(0.3, 0.2, -0.1));
        let back = isometry_from_row_major(&isometry_to_row_major(&t)).unwrap();
        assert!((back.to_homogeneous() - t.to_homogeneous()).abs().max() < 1e-14);
    }

    #[test]
    fn rejects_non_rigid() {
        let mut d = isometry_to_row_major(&Isometry3::identity());
        d[0] = 2.0;
        assert!(matches!(
            isometry_from_row_major(&d),
            Err(RigidError::NotRotation(_))
        ));
        let mut d = isometry_to_row_major(&Isometry3::identity());
        d[15] = 0.0;
        assert!(matches!(
            isometry_from_row_major(&d),
            Err(RigidError::BadLastRow(_))
        ));
        assert!(matches!(
            isometry_from_row_major(&[1.0; 3]),
            Err(RigidError::WrongSize(3))
        ));
        // A reflection is orthonormal but not a rotation.
        let mut d = isometry_to_row_major(&Isometry3::identity());
        d[10] = -1.0;
        assert!(isometry_from_row_major(&d).is_err());
    }
}
