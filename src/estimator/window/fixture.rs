//! The unit tests' window: four frames with a prior on the first, IMU factors and stereo
//! landmarks, built directly (no front end, no initialisation).

use nalgebra::{DVector, Isometry3, Translation3, UnitQuaternion, Vector2, Vector3};

use crate::estimator::params::EstimatorParams;
use crate::estimator::prior::{FRAME_DOF, Matrix15, Prior, Vector15};
use crate::estimator::reprojection::RobustLoss;
use crate::geometry::so3;
use crate::imu::{ImuBias, NavState, Preintegration, PreintegrationParams};
use crate::types::ImuSample;

use super::landmarks::{Landmark, Obs};
use super::state::{Frame, information};
use super::{Rig, SlidingWindow};

/// A four-frame window with a prior on its first frame, IMU factors and stereo landmarks
/// (a few observations far off, so that the robust loss's outer branch is exercised).
pub(super) fn window() -> SlidingWindow {
    window_with(RobustLoss::Auto)
}

pub(super) fn window_with(robust_loss: RobustLoss) -> SlidingWindow {
    let r_b_c = UnitQuaternion::from_euler_angles(-std::f64::consts::FRAC_PI_2, 0.0, -1.5);
    let t_b_c0 = Isometry3::from_parts(Translation3::new(0.05, 0.02, -0.01), r_b_c);
    let rig = Rig {
        t_b_c0,
        t_b_c1: Some(t_b_c0 * Isometry3::translation(0.11, 0.0, 0.0)),
        focal_px: 450.0,
    };
    let mut w = SlidingWindow::new(
        EstimatorParams {
            robust_loss,
            // Its four frames are a full window (Cauchy applies from a full window on).
            window_size: 3,
            // Away from the fixture's ~0.9-sigma residuals: central differences straddling
            // Huber's kink (where its second derivative jumps) are off by ~h |J|^2 / 4.
            huber_delta: 2.0,
            ..EstimatorParams::default()
        },
        rig,
        PreintegrationParams::default(),
    );
    for k in 0..=40 {
        let t = k as f64 * 0.005;
        w.imu.push(ImuSample {
            t_ns: (t * 1e9) as i64,
            gyro: Vector3::new(0.1, -0.05, 0.2 + t),
            accel: Vector3::new(0.3, 0.1 - t, 9.7),
        });
    }
    let bias = ImuBias {
        gyro: Vector3::new(0.01, -0.02, 0.005),
        accel: Vector3::new(0.05, 0.02, -0.03),
    };
    for k in 0..4u64 {
        let t_ns = (k as i64) * 50_000_000;
        let state = NavState {
            rotation: UnitQuaternion::from_euler_angles(0.02 * k as f64, -0.01, 0.05 * k as f64),
            position: Vector3::new(0.1 * k as f64, 0.02 * k as f64, 1.0),
            velocity: Vector3::new(1.9, 0.5, 0.1),
        };
        let preint = (k > 0).then(|| {
            Preintegration::new(&w.imu, t_ns - 50_000_000, t_ns, bias, w.imu_params).unwrap()
        });
        let info = preint.as_ref().map_or(Matrix15::zeros(), information);
        w.frames.push(Frame {
            seq: k * 3,
            t_ns,
            state,
            bias,
            preint,
            info,
            td_ns: 0,
            fej: None,
            // One frame at rest exercises the zero-velocity factor.
            still: k == 1,
        });
    }
    let x0 = w.frames[0].lin_point();
    let mut info = Matrix15::identity() * 50.0;
    info[(3, 4)] = 10.0;
    info[(4, 3)] = 10.0;
    let mut prior = Prior::on_frame(0, x0, info);
    prior.g0 = DVector::from_fn(FRAME_DOF, |i, _| 0.3 * (i as f64 - 7.0));
    w.prior = Some(prior);
    for i in 0..40 {
        let p_w = Vector3::new(
            3.0 + (i % 5) as f64,
            -2.0 + 0.37 * (i % 11) as f64,
            0.2 + 0.29 * (i % 7) as f64,
        );
        let anchor = i % 2;
        let seen = |f: &Frame, cam: u8| {
            let t = f.state.pose() * w.rig.t_b_c(cam);
            let p = t.inverse_transform_point(&p_w.into());
            Vector2::new(p.x / p.z, p.y / p.z)
        };
        let a = &w.frames[anchor];
        let xy = seen(a, 0);
        let depth = (a.state.pose() * w.rig.t_b_c0)
            .inverse_transform_point(&p_w.into())
            .z;
        let mut obs = vec![];
        for (j, f) in w.frames.iter().enumerate().skip(anchor) {
            for cam in 0..2u8 {
                if j == anchor && cam == 0 {
                    continue;
                }
                // Mostly pixel-level noise; every seventh observation 20 px off.
                let off = if (i + j) % 7 == 0 { 0.045 } else { 0.002 };
                let n = Vector2::new(off * ((i * 3 + j) % 5) as f64 / 4.0, -off * 0.5);
                obs.push(Obs {
                    frame: f.seq,
                    cam,
                    xy: seen(f, cam) + n,
                    vel: Vector2::zeros(),
                });
            }
        }
        w.landmarks.push(Landmark {
            id: i as u64,
            anchor: w.frames[anchor].seq,
            bearing: Vector3::new(xy.x, xy.y, 1.0),
            rho: 1.0 / depth * 1.05,
            obs,
            bearing_vel: Vector2::zeros(),
            last_seq: 0,
            last_u: Vector2::zeros(),
            last_valid: false,
            first_fix: None,
        });
    }
    w
}

pub(super) fn perturb(w: &mut SlidingWindow, slot: usize, dof: usize, h: f64) {
    let f = &mut w.frames[slot];
    let mut d = Vector15::zeros();
    d[dof] = h;
    f.state.rotation *= so3::exp(&Vector3::new(d[0], d[1], d[2]));
    f.state.position += Vector3::new(d[3], d[4], d[5]);
    f.state.velocity += Vector3::new(d[6], d[7], d[8]);
}

/// The fixture with every frame's linearisation point fixed at its state, weights 1 (so
/// that two linearisations' information compares exactly); `moved`: then frames 1 and 2
/// move by `dx` (returned stacked per frame, landmarks unmoved).
pub(super) fn fixed_window(moved: bool) -> (SlidingWindow, DVector<f64>) {
    let mut w = window_with(RobustLoss::Huber);
    w.params.huber_delta = 1e6;
    w.params.first_estimate_jacobians = true;
    for f in &mut w.frames {
        f.fej = Some(f.lin_point());
    }
    let mut dx = DVector::zeros(w.frames.len() * FRAME_DOF);
    if moved {
        for (slot, dof, h) in [(1, 0, 2e-4), (1, 4, 3e-4), (2, 2, -1e-4), (2, 3, 2e-4)] {
            perturb(&mut w, slot, dof, h);
            dx[slot * FRAME_DOF + dof] = h;
        }
        for (slot, dof, h) in [(2, 7, 5e-4), (1, 8, -2e-4)] {
            perturb(&mut w, slot, dof, h);
            dx[slot * FRAME_DOF + dof] = h;
        }
    }
    (w, dx)
}
