//! Failure detection and resets: the checks after each solve (non-finite or implausible
//! states, lost tracking, a window inconsistent with its IMU or visual noise models), the last
//! state that passed them, and the reset that empties the window and resumes from that state.
//!
//! The consistency checks are statistical tests against the noise models the solve itself
//! assumes, so they hold across scenes rather than being tuned to one:
//! - the newest IMU factor's squared whitened residual is chi-square with 15 dof when the IMU
//!   model holds ([`IMU_CHI2_MAX`]): a corrupted IMU segment, or a window whose velocity or
//!   bias jumped away from what the IMU measured, fails it;
//! - the kept reprojection residuals' mean square, per dof, is about 1 when the tracks are as
//!   noisy as `pixel_sigma` says and far less on good tracks ([`VISUAL_CHI2_PER_DOF_MAX`]): a
//!   window that cannot fit its observations any more (wrong depths, a scale running away)
//!   fails it.
//!
//! - the newest frame's observations of estimated landmarks mostly survive the outlier gate
//!   ([`NEWEST_INLIER_MIN`]): the normalised innovation of the new frame. A window that follows
//!   a wrong IMU (or a wrong state) while the outlier gate drops the observations that disagree
//!   keeps small residuals among the few it keeps, so the visual chi-square alone cannot see it.
//!
//! One failing frame is an outlier, not a divergence: a reset needs [`SUSPECT_FRAMES`] in a row,
//! and the states of such a streak are not trusted to resume from.

use crate::estimator::prior::Vector15;
use crate::imu::{ImuBias, NavState, Preintegration};
use crate::types::TimestampNs;

use super::SlidingWindow;

/// The newest IMU factor's chi-square (15 dof) above which the frame is suspect: the upper
/// 1e-6 quantile, so that a consistent IMU model fails it once in about 14 hours at 20 Hz.
pub(super) const IMU_CHI2_MAX: f64 = 56.5;
/// The window's visual chi-square per dof above which the frame is suspect: the kept
/// residuals are, on average, noisier than the configured `pixel_sigma` (under which a
/// consistent window reads about 0.95, the 3 px outlier gate cutting the Gaussian's tail). The
/// solve's covariance assumes that noise; beyond it the estimate no longer explains its own
/// observations.
pub(super) const VISUAL_CHI2_PER_DOF_MAX: f64 = 1.0;
/// The newest frame's share of observations (of estimated landmarks) kept by the 3 px outlier
/// gate below which the frame is suspect: at the configured 1 px noise the gate drops about 1 %
/// of correct observations (`exp(-4.5)`), so a frame that loses half is not noise but a state
/// (or a burst of matches) that its image contradicts. Judged only with at least
/// `min_tracked_landmarks` such observations.
pub(super) const NEWEST_INLIER_MIN: f64 = 0.5;
/// Consecutive suspect frames that make a reset: 0.15 s at 20 Hz, which leaves the 1 s the
/// detection is allowed from the onset of a divergence to the solve's own lag.
pub(super) const SUSPECT_FRAMES: usize = 3;
/// Frames solved with visual residuals after the structure first appears (a monocular
/// alignment, a resume) before the visual checks count: as many as a reset needs in a row, so a
/// convergence transient cannot make one on its own.
pub(super) const VISUAL_SETTLE_FRAMES: usize = SUSPECT_FRAMES;
/// A last good state older than this is not propagated by the IMU alone (its velocity error
/// grows with the accelerometer bias and tilt errors times the age, the position's with its
/// square): the reset then keeps only position and yaw, s.
pub(super) const MAX_RESUME_AGE_S: f64 = 2.0;

/// Why the estimator last reset (for logs and counters).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ResetReason {
    GyroBias,
    AccelBias,
    Speed,
    Lost,
    NonFinite,
    /// The newest IMU factor failed [`IMU_CHI2_MAX`] for [`SUSPECT_FRAMES`] frames.
    ImuInconsistent,
    /// The window's reprojection residuals failed [`VISUAL_CHI2_PER_DOF_MAX`] or the newest
    /// frame's [`NEWEST_INLIER_MIN`] for [`SUSPECT_FRAMES`] frames.
    VisualInconsistent,
    Requested,
}

/// The statistics the checks read after a solve (logged at debug level per frame).
#[derive(Debug, Clone, Copy)]
pub(super) struct Consistency {
    /// The newest IMU factor's squared whitened residual (15 dof).
    pub(super) imu_chi2: f64,
    /// Mean squared whitened reprojection residual of the kept observations over its
    /// expectation (2 per observation): the window cost against its dof.
    pub(super) visual_chi2_per_dof: f64,
    /// The newest frame's share of observations kept by the outlier gate (NaN with fewer than
    /// `min_tracked_landmarks`).
    pub(super) newest_inlier_ratio: f64,
}

/// A state that passed every check: what a reset resumes from.
#[derive(Debug, Clone, Copy)]
pub(super) struct GoodState {
    pub(super) t_ns: TimestampNs,
    pub(super) state: NavState,
    pub(super) bias: ImuBias,
}

impl SlidingWindow {
    /// Why the window must reset after this frame's solve, if it must; counts the frames with
    /// too few tracks towards `lost_frames` and the inconsistent ones towards
    /// [`SUSPECT_FRAMES`], and keeps the newest state that passed everything.
    pub(super) fn failure(&mut self) -> Option<ResetReason> {
        let f = self.frames.last()?;
        let finite = f.state.position.iter().all(|x| x.is_finite())
            && f.state.velocity.iter().all(|x| x.is_finite())
            && f.bias.is_finite();
        if !finite {
            return Some(ResetReason::NonFinite);
        }
        if f.bias.gyro.norm() > self.params.max_gyro_bias {
            return Some(ResetReason::GyroBias);
        }
        if f.bias.accel.norm() > self.params.max_accel_bias {
            return Some(ResetReason::AccelBias);
        }
        if f.state.velocity.norm() > self.params.max_speed {
            return Some(ResetReason::Speed);
        }
        let c = self.consistency();
        tracing::debug!(
            "estimator: health at {} ns: imu chi2 {:.2}, visual chi2/dof {:.3}, newest inliers \
             {:.3}, sigma {:.3} px, speed {:.3}, |ba| {:.3}, |bg| {:.4}",
            f.t_ns,
            c.imu_chi2,
            c.visual_chi2_per_dof,
            c.newest_inlier_ratio,
            self.timing.residual_sigma_px,
            f.state.velocity.norm(),
            f.bias.accel.norm(),
            f.bias.gyro.norm()
        );
        // Tracking, not triangulation, decides "lost": a monocular window at rest has no depths
        // yet but is not lost.
        let lost = self.observed_in_newest < self.params.min_tracked_landmarks;
        if lost {
            self.lost_count += 1;
            if self.lost_count >= self.params.lost_frames {
                return Some(ResetReason::Lost);
            }
        } else {
            self.lost_count = 0;
        }
        // NaN statistics (no IMU factor or no kept residual yet) fail nothing. Right after the
        // structure first appears (a monocular alignment, a resume) its depths are still
        // converging and the newest frame's observations of fresh landmarks fail the outlier
        // gate for a few frames: the visual checks start after [`VISUAL_SETTLE_FRAMES`] frames
        // solved with visual residuals.
        if c.visual_chi2_per_dof.is_finite() {
            self.visual_frames += 1;
        }
        let visual_settled = self.visual_frames > VISUAL_SETTLE_FRAMES;
        let imu_bad = c.imu_chi2 > IMU_CHI2_MAX;
        let visual_bad = visual_settled
            && (c.visual_chi2_per_dof > VISUAL_CHI2_PER_DOF_MAX
                || c.newest_inlier_ratio < NEWEST_INLIER_MIN);
        if imu_bad || visual_bad {
            self.suspect_count += 1;
            if self.suspect_count >= SUSPECT_FRAMES {
                return Some(if imu_bad {
                    ResetReason::ImuInconsistent
                } else {
                    ResetReason::VisualInconsistent
                });
            }
        } else {
            self.suspect_count = 0;
        }
        if !lost && self.suspect_count == 0 {
            self.good = Some(GoodState {
                t_ns: f.t_ns,
                state: f.state,
                bias: f.bias,
            });
        }
        None
    }

    /// Whether the newest frame failed a consistency check (a streak towards a reset).
    pub(super) fn suspect(&self) -> bool {
        self.suspect_count > 0
    }

    /// The statistics of the window after this frame's solve.
    pub(super) fn consistency(&self) -> Consistency {
        let n = self.frames.len();
        let mut c = Consistency {
            imu_chi2: f64::NAN,
            visual_chi2_per_dof: f64::NAN,
            newest_inlier_ratio: f64::NAN,
        };
        let (kept, seen) = self.newest_inliers;
        if seen >= self.params.min_tracked_landmarks.max(1) {
            c.newest_inlier_ratio = kept as f64 / seen as f64;
        }
        if n >= 2 {
            let (fi, fj) = (&self.frames[n - 2], &self.frames[n - 1]);
            if let Some(pre) = &fj.preint {
                let r9 = pre.residual(&fi.state, &fj.state, &fi.bias);
                let mut r = Vector15::zeros();
                r.fixed_rows_mut::<9>(0).copy_from(&r9);
                r.fixed_rows_mut::<3>(9)
                    .copy_from(&(fj.bias.gyro - fi.bias.gyro));
                r.fixed_rows_mut::<3>(12)
                    .copy_from(&(fj.bias.accel - fi.bias.accel));
                c.imu_chi2 = r.dot(&(fj.info * r));
            }
        }
        let norms = &self.scratch.residual_norms;
        if !norms.is_empty() {
            c.visual_chi2_per_dof =
                norms.iter().map(|x| x * x).sum::<f64>() / (2.0 * norms.len() as f64);
        }
        c
    }

    /// The last good state propagated by the IMU to `t_ns` (its bias held), if there is one
    /// no older than [`MAX_RESUME_AGE_S`] and the IMU covers the span; and its age, s.
    pub(super) fn propagated_good(&self, t_ns: TimestampNs) -> Option<(GoodState, f64)> {
        let g = self.good?;
        let age = (t_ns - g.t_ns) as f64 * 1e-9;
        if !(0.0..=MAX_RESUME_AGE_S).contains(&age) {
            return None;
        }
        if age == 0.0 {
            return Some((g, 0.0));
        }
        let pre = Preintegration::new(&self.imu, g.t_ns, t_ns, g.bias, self.imu_params)
            .inspect_err(|e| {
                tracing::debug!("estimator: cannot propagate the last good state: {e}")
            })
            .ok()?;
        let state = pre.predict(&g.state, &g.bias);
        let ok = state
            .position
            .iter()
            .chain(state.velocity.iter())
            .all(|x| x.is_finite());
        ok.then_some((
            GoodState {
                t_ns,
                state,
                bias: g.bias,
            },
            age,
        ))
    }

    pub(super) fn reset(&mut self, reason: ResetReason) {
        // The fallback when no good state can be propagated: the newest finite state's
        // position and yaw, so the world frame the outputs live in does not jump.
        self.resume = self
            .frames
            .iter()
            .rev()
            .map(|f| f.state)
            .find(|s| {
                s.position
                    .iter()
                    .chain(s.velocity.iter())
                    .all(|x| x.is_finite())
                    && s.rotation.coords.iter().all(|x| x.is_finite())
            })
            .or(self.resume);
        self.frames.clear();
        self.spare_obs.extend(self.landmarks.drain(..).map(|mut l| {
            l.obs.clear();
            l.obs
        }));
        self.index.clear();
        self.prior = None;
        self.lost_count = 0;
        self.suspect_count = 0;
        self.visual_frames = 0;
        self.resets += 1;
        self.last_reset = Some(reason);
        self.newest_cov = [f64::NAN; 9];
        self.align_buffer.clear();
        self.align_since_ns = None;
        if self.layout.dim() > 0 {
            // The estimate may be what failed: start again from the configuration.
            self.set_calib(self.calib_cfg);
        }
    }
}

/// The velocity standard deviation of a state propagated by the IMU alone for `age_s` from one
/// known to `sigma_v0`, with its tilt known to `sigma_tilt` (rad) and its accelerometer bias to
/// `sigma_ba` (m/s^2): each error integrates into the velocity linearly, a tilt error as the
/// share of gravity (`g`, m/s^2) it leaks into the horizontal.
pub(super) fn propagated_velocity_sigma(
    sigma_v0: f64,
    sigma_tilt: f64,
    sigma_ba: f64,
    g: f64,
    age_s: f64,
) -> f64 {
    sigma_v0 + (sigma_ba + g * sigma_tilt) * age_s
}
