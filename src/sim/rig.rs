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
    /// `--exposure-ms`, ns (0: none asked).
    exposure_ns: i64,
    /// `--gain-drift`.
    gain: Option<GainDrift>,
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
            exposure_ns: (opts.faults.exposure_ms * 1e6).round() as i64,
            gain: (opts.faults.gain_drift > 0.0)
                .then(|| GainDrift::new(opts.seed, opts.faults.gain_drift, flight.duration)),
        }
    }

    /// The body poses seen during the exposure of the frame at `t_ns`, and the image effects of
    /// camera `cam`. An `--exposure-ms` shutter is sampled finely enough that the image moves at
    /// most [`BLUR_STEP_PX`] between sub-poses (see [`blur_sub_poses`]); without one, the hard
    /// scenarios keep their 8 ms of three sub-poses and the others a single pose.
    pub fn exposure(
        &self,
        flight: &Flight,
        t_ns: TimestampNs,
        cam: usize,
    ) -> (Vec<Isometry3<f64>>, Effects) {
        let at = |dt: i64| {
            flight
                .state_at((t_ns + dt).clamp(flight.t0_ns, flight.end_ns))
                .pose
        };
        let poses = if self.exposure_ns > 0 {
            let st = flight.state_at(t_ns);
            let n = blur_sub_poses(
                st.omega_body.norm(),
                st.velocity.norm(),
                self.exposure_ns as f64 * 1e-9,
                self.cams[0].intrinsics.fx,
            );
            (0..n)
                .map(|k| {
                    let f = (k as f64 + 0.5) / n as f64 - 0.5;
                    at((f * self.exposure_ns as f64).round() as i64)
                })
                .collect()
        } else if self.rough {
            [-4_000_000, 0, 4_000_000]
                .iter()
                .map(|&dt| at(dt))
                .collect()
        } else {
            vec![at(0)]
        };
        let t = (t_ns - flight.t0_ns) as f64 * 1e-9;
        let mut effects = if self.rough {
            Effects {
                noise_sigma: 2.5,
                vignetting: 0.35,
                gain: 1.0 + 0.25 * (0.5 * t).sin() as f32,
            }
        } else {
            Effects::default()
        };
        if let Some(g) = &self.gain {
            effects.gain = g.at(t, cam) as f32;
        }
        (poses, effects)
    }
}

/// Largest image motion between two blur sub-poses, px: finer than a pixel, so a long exposure
/// smears into a continuous streak rather than a few ghost copies.
pub const BLUR_STEP_PX: f64 = 0.75;
/// Nearest scene the blur estimate assumes, m (closer surfaces blur more than sampled).
const BLUR_NEAR_M: f64 = 1.0;
/// Most sub-poses per frame (rendering time grows with them).
const BLUR_MAX_SUB_POSES: usize = 24;

/// How many sub-poses an exposure of `exposure_s` needs at angular rate `omega` (rad/s) and
/// speed `speed` (m/s) with focal length `fx` (px): the image moves by about
/// `fx (omega + speed / BLUR_NEAR_M) exposure` pixels.
pub fn blur_sub_poses(omega: f64, speed: f64, exposure_s: f64, fx: f64) -> usize {
    let smear_px = fx * (omega + speed / BLUR_NEAR_M) * exposure_s;
    ((smear_px / BLUR_STEP_PX).ceil() as usize + 1).clamp(2, BLUR_MAX_SUB_POSES)
}

/// An auto-exposure that keeps changing the gain: a slow seeded wander plus seeded steps (the
/// exposure controller reacting to a new view), shared by both cameras with a small
/// per-camera part (each sensor's own analogue gain), always within `1 +- amplitude`.
#[derive(Debug, Clone)]
pub struct GainDrift {
    amplitude: f64,
    /// (period s, phase rad) of the two slow waves.
    waves: [(f64, f64); 2],
    /// Times of the steps, s, and the level after each (in -1..1).
    steps: Vec<(f64, f64)>,
    /// Per-camera phase of a small fast wave.
    cam_phase: [f64; 2],
}

impl GainDrift {
    pub fn new(seed: u64, amplitude: f64, duration_s: f64) -> Self {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ 0x6a1d_0d51);
        let waves = [
            (
                rng.random_range(4.0..9.0),
                rng.random_range(0.0..std::f64::consts::TAU),
            ),
            (
                rng.random_range(1.5..3.0),
                rng.random_range(0.0..std::f64::consts::TAU),
            ),
        ];
        let mut steps = Vec::new();
        let mut t = rng.random_range(1.0..4.0);
        while t < duration_s {
            steps.push((t, rng.random_range(-1.0..1.0)));
            t += rng.random_range(2.0..6.0);
        }
        GainDrift {
            amplitude,
            waves,
            steps,
            cam_phase: [rng.random_range(0.0..6.0), rng.random_range(0.0..6.0)],
        }
    }

    /// Gain of camera `cam` at `t` s from the start.
    pub fn at(&self, t: f64, cam: usize) -> f64 {
        let wave = |(period, phase): (f64, f64)| (std::f64::consts::TAU * t / period + phase).sin();
        let step = self
            .steps
            .iter()
            .rev()
            .find(|s| s.0 <= t)
            .map_or(0.0, |s| s.1);
        let own = (std::f64::consts::TAU * t / 0.9 + self.cam_phase[cam.min(1)]).sin();
        // Weights sum to 1, so |level| <= 1.
        let level =
            0.35 * wave(self.waves[0]) + 0.2 * wave(self.waves[1]) + 0.35 * step + 0.1 * own;
        1.0 + self.amplitude * level
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn blur_sampling_follows_the_motion() {
        // Still: the minimum; a fast turn: many; always within the bounds.
        assert_eq!(blur_sub_poses(0.0, 0.0, 0.008, 458.0), 2);
        let fast = blur_sub_poses(1.0, 1.0, 0.008, 458.0);
        assert!(fast > 8 && fast <= BLUR_MAX_SUB_POSES, "{fast}");
        assert!(blur_sub_poses(0.3, 0.2, 0.008, 458.0) < fast);
        assert_eq!(blur_sub_poses(50.0, 9.0, 0.1, 458.0), BLUR_MAX_SUB_POSES);
    }

    #[test]
    fn gain_drift_is_bounded_seeded_and_moves() {
        let a = GainDrift::new(3, 0.3, 30.0);
        let b = GainDrift::new(3, 0.3, 30.0);
        let c = GainDrift::new(4, 0.3, 30.0);
        let ts: Vec<f64> = (0..600).map(|k| k as f64 * 0.05).collect();
        let g: Vec<f64> = ts.iter().map(|&t| a.at(t, 0)).collect();
        assert!(g.iter().all(|v| (0.7 - 1e-9..=1.3 + 1e-9).contains(v)));
        let (lo, hi) = g
            .iter()
            .fold((f64::MAX, f64::MIN), |(l, h), &v| (l.min(v), h.max(v)));
        assert!(hi - lo > 0.2, "gain barely moves: {lo}..{hi}");
        assert!(ts.iter().all(|&t| a.at(t, 1) == b.at(t, 1)));
        assert!(ts.iter().any(|&t| (a.at(t, 0) - c.at(t, 0)).abs() > 0.05));
        // The cameras differ a little, not a lot.
        let d = ts
            .iter()
            .map(|&t| (a.at(t, 0) - a.at(t, 1)).abs())
            .fold(0.0, f64::max);
        assert!(d > 0.0 && d <= 0.2 * 0.3 + 1e-9, "{d}");
    }
}
