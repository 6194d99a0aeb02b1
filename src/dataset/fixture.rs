//! A small generated EuRoC sequence: a helical flight with analytic IMU and ground truth and
//! procedurally textured stereo images.
//!
//! It exists so the reader, writer, player and evaluation can be exercised end to end on any
//! machine, without the shared data. It is not the simulator: the images are a texture that
//! slides with the motion, not a rendering of a 3D scene.

use std::path::Path;

use image::GrayImage;
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};

use super::DatasetError;
use super::euroc_writer::{EurocWriter, WriterSetup};
use super::trajectory::GroundTruthState;
use crate::calib::{CameraCalibration, Distortion, ImuCalibration, Intrinsics};
use crate::types::{GRAVITY, ImuSample, TimestampNs};

/// What to generate.
#[derive(Debug, Clone, Copy)]
pub struct FixtureSpec {
    pub seconds: f64,
    pub width: u32,
    pub height: u32,
    pub cam_rate_hz: f64,
    pub imu_rate_hz: f64,
    /// First timestamp, ns.
    pub t0_ns: TimestampNs,
}

impl Default for FixtureSpec {
    fn default() -> Self {
        FixtureSpec {
            seconds: 2.0,
            width: 376,
            height: 240,
            cam_rate_hz: 20.0,
            imu_rate_hz: 200.0,
            t0_ns: 1_000_000_000_000,
        }
    }
}

/// Counts of what was written.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FixtureCounts {
    pub frames: usize,
    pub imu_samples: usize,
    pub groundtruth_rows: usize,
}

/// The fixture's motion: a helix of radius 1.5 m, yaw following the direction of travel.
/// Returns pose `T_w_b`, world velocity, world acceleration and body angular rate at `t` seconds.
pub fn helix(t: f64) -> (Isometry3<f64>, Vector3<f64>, Vector3<f64>, Vector3<f64>) {
    let (r, w, h, a, wz) = (1.5, 0.6, 1.2, 0.2, 1.4);
    let (s, c) = (w * t).sin_cos();
    let p = Vector3::new(r * c, r * s, h + a * (wz * t).sin());
    let v = Vector3::new(-r * w * s, r * w * c, a * wz * (wz * t).cos());
    let acc = Vector3::new(
        -r * w * w * c,
        -r * w * w * s,
        -a * wz * wz * (wz * t).sin(),
    );
    let q =
        UnitQuaternion::from_axis_angle(&Vector3::z_axis(), w * t + std::f64::consts::FRAC_PI_2);
    let pose = Isometry3::from_parts(Translation3::from(p), q);
    (pose, v, acc, Vector3::new(0.0, 0.0, w))
}

fn calibration(spec: &FixtureSpec, baseline: f64) -> CameraCalibration {
    // Camera looking forward along body x: optical z = body x, optical x = -body y, optical y = -body z.
    let r = nalgebra::Rotation3::from_matrix(&nalgebra::Matrix3::new(
        0.0, 0.0, 1.0, -1.0, 0.0, 0.0, 0.0, -1.0, 0.0,
    ));
    let f = 0.6 * spec.width as f64;
    CameraCalibration {
        width: spec.width,
        height: spec.height,
        rate_hz: spec.cam_rate_hz,
        intrinsics: Intrinsics {
            fx: f,
            fy: f,
            cx: 0.5 * spec.width as f64,
            cy: 0.5 * spec.height as f64,
        },
        distortion: Distortion::RadialTangential {
            k1: 0.0,
            k2: 0.0,
            p1: 0.0,
            p2: 0.0,
        },
        t_b_s: Isometry3::from_parts(
            Translation3::new(0.05, -baseline, 0.0),
            UnitQuaternion::from_rotation_matrix(&r),
        ),
    }
}

/// A smooth texture that slides with the yaw, so consecutive frames differ like a panning camera.
fn texture_frame(spec: &FixtureSpec, yaw: f64, shift: f64) -> GrayImage {
    let off = yaw * spec.width as f64 / 1.2 + shift;
    GrayImage::from_fn(spec.width, spec.height, |x, y| {
        let u = x as f64 + off;
        let v = y as f64;
        let val = 128.0
            + 50.0 * (u * 0.11).sin() * (v * 0.07).cos()
            + 40.0 * ((u * 0.031 + v * 0.045).sin())
            + 25.0 * ((u * 0.27).sin() * (v * 0.23).sin());
        image::Luma([val.clamp(0.0, 255.0) as u8])
    })
}

/// Writes the fixture sequence under `root` (creates `root/mav0`).
pub fn write_fixture(root: &Path, spec: &FixtureSpec) -> Result<FixtureCounts, DatasetError> {
    let cams = [calibration(spec, 0.0), calibration(spec, 0.11)];
    let imu_calib = ImuCalibration {
        rate_hz: spec.imu_rate_hz,
        ..ImuCalibration::euroc_default()
    };
    let mut w = EurocWriter::create(
        root,
        &WriterSetup {
            cameras: &cams,
            imu: Some(&imu_calib),
            groundtruth: true,
            comment: "rpeod generated fixture (helix)",
        },
    )?;
    let mut counts = FixtureCounts {
        frames: 0,
        imu_samples: 0,
        groundtruth_rows: 0,
    };
    let imu_dt_ns = (1e9 / spec.imu_rate_hz).round() as TimestampNs;
    let cam_every = (spec.imu_rate_hz / spec.cam_rate_hz).round().max(1.0) as usize;
    let n = (spec.seconds * spec.imu_rate_hz).round() as usize + 1;
    let g = Vector3::new(0.0, 0.0, -GRAVITY);
    for k in 0..n {
        let t_ns = spec.t0_ns + k as TimestampNs * imu_dt_ns;
        let t = (k as TimestampNs * imu_dt_ns) as f64 * 1e-9;
        let (pose, vel, acc, omega) = helix(t);
        let accel = pose.rotation.inverse() * (acc - g);
        w.write_imu(&ImuSample {
            t_ns,
            gyro: omega,
            accel,
        })?;
        counts.imu_samples += 1;
        w.write_groundtruth(&GroundTruthState {
            t_ns,
            pose,
            velocity: Some(vel),
            gyro_bias: Some(Vector3::zeros()),
            accel_bias: Some(Vector3::zeros()),
        })?;
        counts.groundtruth_rows += 1;
        if k % cam_every == 0 {
            let yaw = pose.rotation.euler_angles().2;
            w.write_frame(0, t_ns, &texture_frame(spec, yaw, 0.0))?;
            w.write_frame(1, t_ns, &texture_frame(spec, yaw, 6.0))?;
            counts.frames += 1;
        }
    }
    w.finish()?;
    Ok(counts)
}
