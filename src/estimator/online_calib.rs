//! Optional online calibration: the camera-IMU time offset `td` and cam0's extrinsics
//! `T_b_c0`, both off by default (`[estimator] estimate_time_offset`, `estimate_extrinsics`).
//!
//! Conventions:
//! - `t_imu = t_cam + td`: an image stamped `t` was taken at IMU time `t + td`. As in
//!   VINS-Fusion, a frame enters the window at IMU time `stamp + td_k`, `td_k` the estimate when
//!   it arrived (the IMU is integrated to that time and never re-integrated), and each of its
//!   observations is moved along its image velocity on the normalised plane by what `td` has moved
//!   since: `xy(td) = xy - (td - td_k) v` (the anchor's bearing likewise). Once `td` settles the
//!   shifts vanish, and with them the velocities' errors: a time shift is mostly absorbed by the
//!   poses, `td` being seen only through second-order effects (angular acceleration, jerk), so
//!   with the whole offset carried by `v` (frames at their stamps) velocity errors of `a dt`
//!   biased it well short of the truth, where this scheme recovers it (noise-free exact
//!   projections: `examples/oracle_vio.rs` with `ORACLE_TIME_OFFSET_S`; figures in
//!   `BENCHMARKS.md`, online calibration). Outputs carry the frames' IMU-clock times.
//! - Velocities: from the front end's per-feature velocity (backward difference to the previous
//!   frame, on the normalised plane, 1/s), chosen so that an observation's velocity never contains
//!   its own position noise (which biases `td`: see `Landmark::observe_velocity` in
//!   `window::landmarks`): the central difference once the next frame is in, the previous
//!   sighting's for the newest, two frames on for a first sighting. cam1 observations take the
//!   velocity of the same feature in cam0 (the front end tracks cam1 by stereo only): exact for a
//!   rotation of parallel cameras, the difference being the rate of the stereo disparity.
//! - `td` is held (its step pinned to zero) while the newest frame's median track speed is under
//!   40 px/s: below that `td v` is under the tracks' own errors, and where the simulated flights
//!   start moving it wandered far off. The extrinsics are held while the window's oldest and
//!   newest frames are less than 5 deg apart: without rotation they are unobservable, and at
//!   rest (real V1_01_micro) they drifted.
//! - What remains: with white noise on exact projections the estimate stays short of the truth,
//!   towards where it started, the early, less certain linearisations staying in the
//!   marginalisation prior; the front end's tracks on the simulator's images do better.
//! - On the real V1_02 IMU with stereo rendered along its ground truth, the estimate follows a
//!   written offset exactly and ends at the same value from different starts; that ground truth
//!   sits off the real IMU's clock, so a written offset reads short (`tests/online_calib.rs`;
//!   the figures of this list are in `BENCHMARKS.md`, online calibration).
//! - Extrinsics: `R_b_c0 <- R_b_c0 Exp(dtheta)` (right, in the camera frame, as every rotation in
//!   the estimator), `t_b_c0 <- t_b_c0 + dt` (body frame). cam1 is rigidly attached to cam0
//!   through the calibrated `T_c0_c1` (`T_b_c1 = T_b_c0 T_c0_c1`): the stereo baseline is known
//!   far better than a window can tell, and the pair's rigid motion is what the IMU sees.
//!
//! The enabled states are global: one block `[td, dtheta, dt]` (only the enabled parts, in this
//! order) appended after the frames' 15-dof blocks of the pose system. Each has a prior around its
//! configured value (`time_offset_prior_s`, `extrinsic_prior_deg`, `extrinsic_prior_m`), a unary
//! factor that stays in the window (never folded into the marginalisation prior, so counted
//! once). The marginalisation prior keeps the global block (never marginalised) with its own
//! first-estimate linearisation point, like the frames'. A reset puts them back to the
//! configured values: the estimate may be what failed.

use nalgebra::{DMatrix, DVector, Isometry3, Matrix3, SMatrix, SVector, Vector3};

use super::params::EstimatorParams;
use crate::geometry::so3;

/// Most global states: `td` and 6 extrinsic.
pub const MAX_GLOBAL: usize = 7;
pub type GlobalVector = SVector<f64, MAX_GLOBAL>;
/// Jacobian of a 2-d residual w.r.t. the global states, packed in the first `dim()` columns.
pub type GlobalJacobian = SMatrix<f64, 2, MAX_GLOBAL>;

/// Which global states the window has.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct CalibLayout {
    pub time_offset: bool,
    pub extrinsics: bool,
}

impl CalibLayout {
    pub fn from_params(p: &EstimatorParams) -> Self {
        CalibLayout {
            time_offset: p.estimate_time_offset,
            extrinsics: p.estimate_extrinsics,
        }
    }

    /// Number of global error states (0, 1, 6 or 7).
    pub fn dim(&self) -> usize {
        usize::from(self.time_offset) + if self.extrinsics { 6 } else { 0 }
    }

    /// Index of `dtheta` (then `dt`) within the global block.
    pub fn extrinsic_index(&self) -> usize {
        usize::from(self.time_offset)
    }

    /// Packs a residual's `td` column and `[dtheta, dt]` columns into the layout.
    pub fn pack(
        &self,
        d_td: &nalgebra::Vector2<f64>,
        d_ext: &SMatrix<f64, 2, 6>,
    ) -> GlobalJacobian {
        let mut j = GlobalJacobian::zeros();
        if self.time_offset {
            j.set_column(0, d_td);
        }
        if self.extrinsics {
            j.fixed_view_mut::<2, 6>(0, self.extrinsic_index())
                .copy_from(d_ext);
        }
        j
    }
}

/// The global calibration states.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CalibState {
    /// `t_imu = t_cam + td`, s.
    pub td: f64,
    /// cam0's mounting in the body (IMU) frame.
    pub t_b_c0: Isometry3<f64>,
}

impl CalibState {
    /// `self [-] x0` in the layout's components (`td - td0`, `Log(R0^T R)`, `t - t0`).
    pub fn difference(&self, x0: &CalibState, layout: &CalibLayout, out: &mut [f64]) {
        if layout.time_offset {
            out[0] = self.td - x0.td;
        }
        if layout.extrinsics {
            let k = layout.extrinsic_index();
            let dth = so3::log(&(x0.t_b_c0.rotation.inverse() * self.t_b_c0.rotation));
            let dt = self.t_b_c0.translation.vector - x0.t_b_c0.translation.vector;
            out[k..k + 3].copy_from_slice(dth.as_slice());
            out[k + 3..k + 6].copy_from_slice(dt.as_slice());
        }
    }

    /// Applies an update of the layout's components.
    pub fn retract(&mut self, layout: &CalibLayout, d: &[f64]) {
        if layout.time_offset {
            self.td += d[0];
        }
        if layout.extrinsics {
            let k = layout.extrinsic_index();
            self.t_b_c0.rotation *= so3::exp(&Vector3::new(d[k], d[k + 1], d[k + 2]));
            self.t_b_c0.translation.vector += Vector3::new(d[k + 3], d[k + 4], d[k + 5]);
        }
    }

    /// Rotation angle (deg) and translation (m) from `x0`'s extrinsics to these.
    pub fn extrinsic_change(&self, x0: &CalibState) -> (f64, f64) {
        let rot = (x0.t_b_c0.rotation.inverse() * self.t_b_c0.rotation).angle();
        let t = (self.t_b_c0.translation.vector - x0.t_b_c0.translation.vector).norm();
        (rot.to_degrees(), t)
    }
}

/// The marginalisation prior's global block: its layout and linearisation point.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CalibPoint {
    pub layout: CalibLayout,
    pub x0: CalibState,
}

/// Weight that pins a held state's step to zero (s^-2, rad^-2, m^-2).
const HOLD_WEIGHT: f64 = 1e12;

/// Adds the calibration priors (`(td - td_c) / s_td`, `Log(R_c^T R) / s_r`, `(t - t_c) / s_t`
/// around the configured `x_cfg`) to the global block of `(h, g)` at `offset`; returns their cost
/// (squared whitened norm). The rotation's Jacobian is `Jr^-1(Log(R_c^T R)) / s_r`. With
/// `hold_td` / `hold_ext` those steps are also pinned to zero (a stiff term at the current value,
/// no cost).
pub fn add_priors(
    (layout, hold_td, hold_ext): (&CalibLayout, bool, bool),
    x: &CalibState,
    x_cfg: &CalibState,
    p: &EstimatorParams,
    h: &mut DMatrix<f64>,
    g: &mut DVector<f64>,
    offset: usize,
) -> f64 {
    let mut cost = 0.0;
    if layout.time_offset {
        let w = 1.0 / (p.time_offset_prior_s * p.time_offset_prior_s);
        let r = x.td - x_cfg.td;
        cost += w * r * r;
        h[(offset, offset)] += w + if hold_td { HOLD_WEIGHT } else { 0.0 };
        g[offset] += w * r;
    }
    if layout.extrinsics {
        let k = offset + layout.extrinsic_index();
        let wr = 1.0 / p.extrinsic_prior_deg.to_radians().powi(2);
        let wt = 1.0 / (p.extrinsic_prior_m * p.extrinsic_prior_m);
        let dth = so3::log(&(x_cfg.t_b_c0.rotation.inverse() * x.t_b_c0.rotation));
        let jr = so3::right_jacobian_inv(&dth);
        cost += wr * dth.norm_squared();
        let hr: Matrix3<f64> = jr.transpose() * jr * wr;
        let gr: Vector3<f64> = jr.transpose() * dth * wr;
        for i in 0..3 {
            g[k + i] += gr[i];
            for j in 0..3 {
                h[(k + i, k + j)] += hr[(i, j)];
            }
        }
        let dt = x.t_b_c0.translation.vector - x_cfg.t_b_c0.translation.vector;
        cost += wt * dt.norm_squared();
        for i in 0..3 {
            h[(k + 3 + i, k + 3 + i)] += wt;
            g[k + 3 + i] += wt * dt[i];
        }
        if hold_ext {
            for i in 0..6 {
                h[(k + i, k + i)] += HOLD_WEIGHT;
            }
        }
    }
    cost
}

/// What the window estimated, for the reports (`None` where not estimated).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct CalibEstimate {
    /// `td`, s (`t_imu = t_cam + td`).
    pub time_offset_s: Option<f64>,
    /// The refined `T_b_c0`.
    pub t_b_c0: Option<Isometry3<f64>>,
    /// ... and how far it moved from the calibration: rotation angle, deg, and translation, m.
    pub extrinsic_correction_deg: Option<f64>,
    pub extrinsic_correction_m: Option<f64>,
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Translation3, UnitQuaternion};

    fn state() -> CalibState {
        CalibState {
            td: 0.004,
            t_b_c0: Isometry3::from_parts(
                Translation3::new(0.02, -0.06, 0.01),
                UnitQuaternion::from_euler_angles(-1.55, 0.02, -1.58),
            ),
        }
    }

    #[test]
    fn retract_and_difference_are_inverse() {
        for layout in [
            CalibLayout {
                time_offset: true,
                extrinsics: true,
            },
            CalibLayout {
                time_offset: false,
                extrinsics: true,
            },
            CalibLayout {
                time_offset: true,
                extrinsics: false,
            },
        ] {
            let x0 = state();
            let mut x = x0;
            let d: Vec<f64> = (0..layout.dim())
                .map(|i| 0.001 * (i as f64 - 2.5))
                .collect();
            x.retract(&layout, &d);
            let mut back = vec![0.0; layout.dim()];
            x.difference(&x0, &layout, &mut back);
            for (a, b) in d.iter().zip(&back) {
                assert!((a - b).abs() < 1e-12, "{d:?} vs {back:?}");
            }
        }
    }

    #[test]
    fn prior_gradient_matches_central_differences() {
        let layout = CalibLayout {
            time_offset: true,
            extrinsics: true,
        };
        let p = EstimatorParams::default();
        let x_cfg = state();
        let mut x = x_cfg;
        x.retract(&layout, &[0.003, 0.01, -0.02, 0.015, 0.004, -0.003, 0.002]);
        let n = layout.dim();
        let cost = |x: &CalibState| {
            let mut h = DMatrix::zeros(n, n);
            let mut g = DVector::zeros(n);
            add_priors((&layout, false, false), x, &x_cfg, &p, &mut h, &mut g, 0)
        };
        let mut h = DMatrix::zeros(n, n);
        let mut g = DVector::zeros(n);
        add_priors((&layout, false, false), &x, &x_cfg, &p, &mut h, &mut g, 0);
        for i in 0..n {
            let eps = 1e-7;
            let mut d = vec![0.0; n];
            d[i] = eps;
            let mut xp = x;
            xp.retract(&layout, &d);
            d[i] = -eps;
            let mut xm = x;
            xm.retract(&layout, &d);
            // cost = |r|^2, so its gradient is 2 J^T r = 2 g.
            let num = (cost(&xp) - cost(&xm)) / (2.0 * eps);
            assert!(
                (num - 2.0 * g[i]).abs() < 1e-5 * (1.0 + num.abs()),
                "component {i}: {num} vs {}",
                2.0 * g[i]
            );
        }
    }
}
