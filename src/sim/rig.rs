//! The simulated sensors: the stereo pair's calibration (EuRoC's pinhole pair or a fisheye pair
//! on its mounting), the calibration written for it (optionally wrong, to test online
//! calibration), the IMU's noise model, and the camera's exposure (motion blur and image effects
//! in the hard scenarios).

use nalgebra::{Isometry3, Vector3};

use super::flight::Flight;
use super::options::{CameraKind, SimOptions};
use super::render::Effects;
use crate::calib::{
    CameraCalibration, Distortion, ImuCalibration, Intrinsics, isometry_from_row_major,
};
use crate::types::TimestampNs;

/// Axis of the simulator's extrinsic rotation error, in the camera frame (unit).
pub const EXTRINSIC_ERROR_AXIS: [f64; 3] = [1.0 / 3.0, 2.0 / 3.0, -2.0 / 3.0];
/// Direction of its translation error, in the body frame (unit).
pub const EXTRINSIC_ERROR_DIRECTION: [f64; 3] = [2.0 / 3.0, -2.0 / 3.0, 1.0 / 3.0];

/// The stereo pair as written with a calibration error: cam0's `T_BS` becomes
/// `R Exp(deg * EXTRINSIC_ERROR_AXIS)`, `t + m * EXTRINSIC_ERROR_DIRECTION` (the estimator's
/// extrinsic perturbation), and cam1 keeps its true mounting on cam0 (`T_c0_c1`), so the pair
/// moves rigidly.
pub fn perturb_extrinsics(
    cams: &[CameraCalibration; 2],
    deg: f64,
    m: f64,
) -> [CameraCalibration; 2] {
    let axis = Vector3::from(EXTRINSIC_ERROR_AXIS);
    let dir = Vector3::from(EXTRINSIC_ERROR_DIRECTION);
    let t0 = cams[0].t_b_s;
    let t0_err = Isometry3::from_parts(
        (t0.translation.vector + dir * m).into(),
        t0.rotation * crate::geometry::so3::exp(&(axis * deg.to_radians())),
    );
    let t_c0_c1 = t0.inverse() * cams[1].t_b_s;
    let mut out = cams.clone();
    out[0].t_b_s = t0_err;
    out[1].t_b_s = t0_err * t_c0_c1;
    out
}

/// EuRoC's cam0 and cam1 calibration (from the dataset's sensor.yaml files).
pub fn euroc_stereo() -> [CameraCalibration; 2] {
    let t0 = isometry_from_row_major(&[
        0.0148655429818,
        -0.999880929698,
        0.00414029679422,
        -0.0216401454975,
        0.999557249008,
        0.0149672133247,
        0.025715529948,
        -0.064676986768,
        -0.0257744366974,
        0.00375618835797,
        0.999660727178,
        0.00981073058949,
        0.0,
        0.0,
        0.0,
        1.0,
    ])
    .expect("EuRoC cam0 T_BS is rigid");
    let t1 = isometry_from_row_major(&[
        0.0125552670891,
        -0.999755099723,
        0.0182237714554,
        -0.0198435579556,
        0.999598781151,
        0.0130119051815,
        0.0251588363115,
        0.0453689425024,
        -0.0253898008918,
        0.0179005838253,
        0.999517347078,
        0.00786212447038,
        0.0,
        0.0,
        0.0,
        1.0,
    ])
    .expect("EuRoC cam1 T_BS is rigid");
    let cam = |k: [f64; 4], d: [f64; 4], t| CameraCalibration {
        width: 752,
        height: 480,
        rate_hz: 20.0,
        intrinsics: Intrinsics {
            fx: k[0],
            fy: k[1],
            cx: k[2],
            cy: k[3],
        },
        distortion: Distortion::RadialTangential {
            k1: d[0],
            k2: d[1],
            p1: d[2],
            p2: d[3],
        },
        t_b_s: t,
    };
    [
        cam(
            [458.654, 457.296, 367.215, 248.375],
            [-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05],
            t0,
        ),
        cam(
            [457.587, 456.134, 379.999, 255.238],
            [-0.28368365, 0.07451284, -0.00010473, -3.55590700e-05],
            t1,
        ),
    ]
}

/// A fisheye pair on EuRoC's mounting.
pub fn fisheye_stereo() -> [CameraCalibration; 2] {
    euroc_stereo().map(|mut c| {
        c.intrinsics = Intrinsics {
            fx: 250.0,
            fy: 250.0,
            cx: 375.5,
            cy: 239.5,
        };
        c.distortion = Distortion::Equidistant {
            k1: 0.0121,
            k2: -0.0132,
            k3: 0.0043,
            k4: -0.0007,
        };
        c
    })
}

/// The sensors of one simulation.
pub struct Rig {
    /// The true stereo calibration, the images are rendered with.
    pub cams: [CameraCalibration; 2],
    /// What the calibration files say (the truth unless an error is asked for).
    pub written: [CameraCalibration; 2],
    pub imu: ImuCalibration,
    /// Camera-IMU time offset, ns: camera stamps are the capture time minus this.
    pub td_ns: TimestampNs,
    /// Motion blur and image effects (a hard scenario with noise on).
    rough: bool,
}

impl Rig {
    pub fn new(opts: &SimOptions, flight: &Flight) -> Self {
        let cams = match opts.camera {
            CameraKind::Pinhole => euroc_stereo(),
            CameraKind::Fisheye => fisheye_stereo(),
        }
        .map(|mut c| {
            c.rate_hz = opts.rate_cam_hz;
            c
        });
        let imu = ImuCalibration {
            rate_hz: opts.rate_imu_hz,
            ..ImuCalibration::euroc_default()
        };
        let written = if opts.perturbs_extrinsics() {
            perturb_extrinsics(&cams, opts.extrinsic_error_deg, opts.extrinsic_error_m)
        } else {
            cams.clone()
        };
        Rig {
            cams,
            written,
            imu,
            td_ns: (opts.time_offset_s * 1e9).round() as TimestampNs,
            rough: flight.hard && opts.noise,
        }
    }

    /// The body poses seen during the exposure of the frame at `t_ns` (8 ms: three sub-poses
    /// for motion blur when rough, else one), and the image effects.
    pub fn exposure(&self, flight: &Flight, t_ns: TimestampNs) -> (Vec<Isometry3<f64>>, Effects) {
        if !self.rough {
            return (vec![flight.state_at(t_ns).pose], Effects::default());
        }
        let poses = [-4_000_000, 0, 4_000_000]
            .iter()
            .map(|dt| {
                flight
                    .state_at((t_ns + dt).clamp(flight.t0_ns, flight.end_ns))
                    .pose
            })
            .collect();
        let t = (t_ns - flight.t0_ns) as f64 * 1e-9;
        let effects = Effects {
            noise_sigma: 2.5,
            vignetting: 0.35,
            gain: 1.0 + 0.25 * (0.5 * t).sin() as f32,
        };
        (poses, effects)
    }
}
