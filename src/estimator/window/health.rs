//! Failure detection and resets: the checks after each solve (non-finite or implausible
//! states, lost tracking, a window inconsistent with its IMU or visual noise models), the last
//! state that passed them, and the reset that empties the window and resumes from that state.
//!
//! The consistency checks are statistical tests against the noise models the solve itself
//! assumes, so they hold across scenes rather than being tuned to one:
//! - the newest IMU factor's squared whitened residual is chi-square with 15 dof when the IMU
//!   model holds ([`IMU_CHI2_MAX`]): a corrupted IMU segment, or a window whose velocity or
//!   bias jumped away from what the IMU measured, fails it;
//! - the kept reprojection residuals' mean square per dof against the window's own noise level
//!   ([`NoiseBaseline`], learnt from the frames that passed, and rising only slowly): a window
//!   that cannot fit its observations any more (wrong depths, a scale running away) sees it
//!   jump past [`VISUAL_CHI2_RATIO_MAX`] times that level and past the configured
//!   `pixel_sigma` (the noise the solve's covariance assumes). Against `pixel_sigma` alone, a
//!   camera noisier than configured would fail it on every frame; against the baseline alone,
//!   residuals that grow with the motion (a time offset, blur) would;
//! - the newest frame's observations of estimated landmarks mostly survive the outlier gate
//!   ([`NEWEST_INLIER_MIN`]): the normalised innovation of the new frame. A window that follows
//!   a wrong IMU (or a wrong state) while the outlier gate drops the observations that disagree
//!   keeps small residuals among the few it keeps, so the visual chi-square alone cannot see it.
//!
//!   A camera-IMU time offset that is not estimated fails it too in a fast turn (10 ms at
//!   2 rad/s moves every track by ~9 px) while the estimate stays good, so a frame whose
//!   residuals one time shift along their image motion explains
//!   ([`time_shift_explained`], within [`TIME_SHIFT_EXPLAINED_MAX_S`]) is judged on what is
//!   left: a wrong velocity or position moves the tracks by their parallax, not by their
//!   motion, and a plausible shift cannot explain it.
//!
//! One failing frame is an outlier, not a divergence: a reset needs [`SUSPECT_FRAMES`] in a row,
//! and the states of such a streak are not trusted to resume from.

use nalgebra::Vector2;

use crate::estimator::prior::Vector15;
use crate::imu::{ImuBias, NavState, Preintegration};
use crate::types::TimestampNs;

use super::SlidingWindow;

/// The newest IMU factor's chi-square (15 dof) above which the frame is suspect: the upper
/// 1e-6 quantile, so that a consistent IMU model fails it once in about 14 hours at 20 Hz.
pub(super) const IMU_CHI2_MAX: f64 = 56.5;
/// The window's visual chi-square per dof over its [`NoiseBaseline`] above which the frame is
/// suspect: the residuals' standard deviation doubled. Tracking noise changes with blur and
/// exposure, but by tens of percent between frames, not twice; a window whose states no longer
/// explain their tracks (a scale or velocity running away) grows its residuals by that much
/// within a second.
pub(super) const VISUAL_CHI2_RATIO_MAX: f64 = 4.0;
/// Frames that passed before the [`NoiseBaseline`] is the window's own (until then it is the
/// configured `pixel_sigma`): one second at 20 Hz.
pub(super) const BASELINE_MIN_FRAMES: usize = 20;
/// The [`NoiseBaseline`]'s rate of following the residuals upwards, per frame (in the log of
/// the chi-square): 200 frames, 10 s at 20 Hz, so a divergence that grows its residuals over
/// seconds still stands out against it; downwards it follows ten times faster.
pub(super) const BASELINE_RISE: f64 = 1.0 / 200.0;
pub(super) const BASELINE_FALL: f64 = 1.0 / 20.0;
/// The newest frame's share of observations (of estimated landmarks) kept by the 3 px outlier
/// gate, over the share the scene usually keeps ([`InlierBaseline`]), below which the frame is
/// suspect. At the configured 1 px noise the gate drops about 1 % of correct observations
/// (`exp(-4.5)`), and a scene keeps 90-100 %; a frame that loses half of what it usually keeps
/// is not noise but a state (or a burst of matches) that its image contradicts. A scene whose
/// tracks are often wrong (repeated textures: KLT locks onto the next period) keeps only half,
/// steadily, with a good state: against a fixed 0.5 it failed every few seconds. Judged only
/// with at least `min_tracked_landmarks` such observations.
pub(super) const NEWEST_INLIER_MIN: f64 = 0.5;
/// The [`InlierBaseline`]'s rate of following the share downwards, per frame (200 frames, 10 s
/// at 20 Hz, so a divergence that loses its tracks within a second stands out), and upwards.
const INLIER_BASELINE_FALL: f64 = 1.0 / 200.0;
const INLIER_BASELINE_RISE: f64 = 1.0 / 20.0;
/// The largest camera-IMU time shift that may explain the newest frame's misfit: unsynchronised
/// cameras are off by a few frames' exposure and transfer, tens of ms; a shift past this is a
/// state error that happens to correlate with the image motion.
pub(super) const TIME_SHIFT_EXPLAINED_MAX_S: f64 = 0.03;
/// Observations fast enough to show a time shift, at least this many, before one is fitted.
const TIME_SHIFT_MIN_TRACKS: usize = 8;
/// The share of the newest frame's observations that a refit of its pose alone must keep beyond
/// the window's pose for the difference to be the window's (`refit`): a fifth of them, well
/// beyond the few that a better fit to noise and to wrong tracks gains.
pub(super) const REFIT_GAIN_MIN: f64 = 0.2;
/// Consecutive suspect frames that make a reset: 0.15 s at 20 Hz, which leaves the 1 s the
/// detection is allowed from the onset of a divergence to the solve's own lag.
pub(super) const SUSPECT_FRAMES: usize = 3;
/// Frames solved with visual residuals after the structure first appears (a monocular
/// alignment, a resume) before the visual checks count: as many as a reset needs in a row, so a
/// convergence transient cannot make one on its own.
pub(super) const VISUAL_SETTLE_FRAMES: usize = SUSPECT_FRAMES;
/// A last good state older than this is not propagated by the IMU alone (its velocity error
/// grows with the accelerometer bias and tilt errors times the age, the position's with its
/// square): the reset then keeps only position and yaw, s. It must outlast a camera blackout
/// that the service rides out (its `health_timeout_s.lost` is 1 s) plus the `lost_frames` a
/// reset waits for (10 frames, 0.5 s at 20 Hz): after a 2 s blackout the last good state is
/// 2.5 s old, and a restart that
/// forgets the velocity (the fallback) is metres off where a propagation is centimetres off.
pub(super) const MAX_RESUME_AGE_S: f64 = 4.0;

/// The widest interval between IMU samples that a resume may propagate across, ns: 20 sample
/// periods at 200 Hz; a lost link or a rebooting autopilot leaves seconds.
pub(super) const MAX_RESUME_IMU_GAP_NS: i64 = 100_000_000;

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
    /// The window's reprojection residuals jumped past [`VISUAL_CHI2_RATIO_MAX`] times their baseline or the newest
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
    /// The newest frame's share of observations within the gate once its residuals are
    /// explained by one time shift along their image motion ([`time_shift_explained`]), and
    /// that shift, s (NaN where none could be fitted).
    pub(super) newest_shifted_ratio: f64,
    pub(super) newest_time_shift_s: f64,
    /// The same share at the pose the newest frame's observations agree on (`refit`).
    pub(super) newest_refit_ratio: f64,
}

/// The time shift `tau` (s) that best explains residuals `r` of observations moving at image
/// velocity `v` as `r = tau v` (each pair on the residual's scale, `v` per second), and how many
/// observations are then within `gate`. A time offset between the camera and the IMU moves
/// every observation along its own image motion by the same time; a state error does not.
/// `tau` is the median of the per-observation shifts of the observations fast enough to show
/// one ([`TIME_SHIFT_EXPLAINED_MAX_S`] of their motion is at least half the gate), refined by
/// least squares on those it then fits; NaN with fewer than [`TIME_SHIFT_MIN_TRACKS`] of them.
/// `shifts` is scratch.
pub(super) fn time_shift_explained(
    motion: &[(Vector2<f64>, Vector2<f64>)],
    gate: f64,
    shifts: &mut Vec<f64>,
) -> (usize, f64) {
    let v_min = 0.5 * gate / TIME_SHIFT_EXPLAINED_MAX_S;
    shifts.clear();
    shifts.extend(
        motion
            .iter()
            .filter(|(_, v)| v.norm() >= v_min)
            .map(|(r, v)| r.dot(v) / v.norm_squared()),
    );
    if shifts.len() < TIME_SHIFT_MIN_TRACKS {
        return (0, f64::NAN);
    }
    let mid = shifts.len() / 2;
    let (_, &mut median, _) = shifts.select_nth_unstable_by(mid, f64::total_cmp);
    let (mut rv, mut vv) = (0.0, 0.0);
    for (r, v) in motion {
        if v.norm() >= v_min && (r - median * v).norm() <= gate {
            rv += r.dot(v);
            vv += v.norm_squared();
        }
    }
    let tau = if vv > 0.0 { rv / vv } else { median };
    let kept = motion
        .iter()
        .filter(|(r, v)| (r - tau * v).norm() <= gate)
        .count();
    (kept, tau)
}

/// The window's visual noise level: the chi-square per dof (in units of `pixel_sigma`) of the
/// frames that passed every check, followed in the log domain, slowly upwards and faster
/// downwards ([`BASELINE_RISE`], [`BASELINE_FALL`]), the configured `pixel_sigma` (1) until
/// [`BASELINE_MIN_FRAMES`] have passed. It survives resets: the camera's noise is not the
/// estimate's.
#[derive(Debug, Clone, Copy, Default)]
pub(super) struct NoiseBaseline {
    log_level: f64,
    frames: usize,
}

impl NoiseBaseline {
    /// The chi-square per dof a consistent window reads now.
    pub(super) fn reference(&self) -> f64 {
        if self.frames < BASELINE_MIN_FRAMES {
            1.0
        } else {
            self.log_level.exp()
        }
    }

    /// Learns from a frame that passed; non-positive or non-finite values are ignored.
    pub(super) fn update(&mut self, chi2_per_dof: f64) {
        if !(chi2_per_dof.is_finite() && chi2_per_dof > 0.0) {
            return;
        }
        let x = chi2_per_dof.ln();
        self.frames += 1;
        if self.frames <= BASELINE_MIN_FRAMES {
            // The mean of the first ones.
            self.log_level += (x - self.log_level) / self.frames as f64;
            return;
        }
        let rate = if x > self.log_level {
            BASELINE_RISE
        } else {
            BASELINE_FALL
        };
        self.log_level += rate * (x - self.log_level);
    }
}

/// The share of the newest frame's observations the outlier gate usually keeps in this scene:
/// learnt from the frames that passed every check, slowly downwards and faster upwards
/// ([`INLIER_BASELINE_FALL`], [`INLIER_BASELINE_RISE`]), 1 until [`BASELINE_MIN_FRAMES`] have
/// passed (then their mean). It survives resets: the scene's outliers are not the estimate's.
#[derive(Debug, Clone, Copy, Default)]
pub(super) struct InlierBaseline {
    level: f64,
    frames: usize,
}

impl InlierBaseline {
    pub(super) fn reference(&self) -> f64 {
        if self.frames < BASELINE_MIN_FRAMES {
            1.0
        } else {
            self.level
        }
    }

    /// Learns from a frame that passed; shares outside (0, 1] are ignored.
    pub(super) fn update(&mut self, share: f64) {
        if !(share > 0.0 && share <= 1.0) {
            return;
        }
        self.frames += 1;
        if self.frames <= BASELINE_MIN_FRAMES {
            self.level += (share - self.level) / self.frames as f64;
            return;
        }
        let rate = if share < self.level {
            INLIER_BASELINE_FALL
        } else {
            INLIER_BASELINE_RISE
        };
        self.level += rate * (share - self.level);
    }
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
             {:.3} ({:.3} shifted by {:.1} ms, {:.3} refitted, usually {:.3}), sigma {:.3} px, baseline {:.3}, \
             speed {:.3}, |ba| {:.3}, |bg| {:.4}",
            f.t_ns,
            c.imu_chi2,
            c.visual_chi2_per_dof,
            c.newest_inlier_ratio,
            c.newest_shifted_ratio,
            c.newest_time_shift_s * 1e3,
            c.newest_refit_ratio,
            self.inlier_baseline.reference(),
            self.timing.residual_sigma_px,
            self.noise_baseline.reference(),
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
        // Never below the configured noise (chi-square per dof 1): residuals that grow with the
        // motion (a time offset, blur) from a sub-pixel baseline are not a divergence while the
        // solve's own noise model still covers them.
        let visual_max = (VISUAL_CHI2_RATIO_MAX * self.noise_baseline.reference()).max(1.0);
        // An unestimated time offset in a fast turn, not a wrong state: judged on the tracks
        // once shifted (see the module's notes).
        let inlier_min = NEWEST_INLIER_MIN * self.inlier_baseline.reference();
        let shift_explains = c.newest_time_shift_s.abs() <= TIME_SHIFT_EXPLAINED_MAX_S
            && c.newest_shifted_ratio >= inlier_min;
        if shift_explains && c.newest_inlier_ratio < inlier_min {
            tracing::debug!(
                "estimator: the newest frame's misfit at {} ns follows its image motion: a \
                 {:.1} ms camera-IMU time shift explains {:.2} of its tracks (estimate_time_offset)",
                f.t_ns,
                c.newest_time_shift_s * 1e3,
                c.newest_shifted_ratio
            );
        }
        // ... and only if the observations agree on another pose: a scene whose tracks are often
        // wrong keeps as few at any pose.
        let refit_explains = c.newest_refit_ratio >= inlier_min
            && c.newest_refit_ratio >= c.newest_inlier_ratio + REFIT_GAIN_MIN;
        let inliers_bad = c.newest_inlier_ratio < inlier_min && !shift_explains && refit_explains;
        let visual_bad = visual_settled && (c.visual_chi2_per_dof > visual_max || inliers_bad);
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
            if visual_settled && c.visual_chi2_per_dof.is_finite() {
                self.noise_baseline.update(c.visual_chi2_per_dof);
            }
            if visual_settled {
                self.inlier_baseline.update(c.newest_inlier_ratio);
            }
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
            newest_shifted_ratio: f64::NAN,
            newest_time_shift_s: f64::NAN,
            newest_refit_ratio: f64::NAN,
        };
        let (kept, seen) = self.newest_inliers;
        if seen >= self.params.min_tracked_landmarks.max(1) {
            c.newest_inlier_ratio = kept as f64 / seen as f64;
            c.newest_refit_ratio = self.newest_refit as f64 / seen as f64;
            let (shifted, tau) = self.newest_shifted;
            if tau.is_finite() {
                c.newest_shifted_ratio = shifted as f64 / seen as f64;
                c.newest_time_shift_s = tau;
            }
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
        // The IMU must cover the span without a break: across one (a lost link, an autopilot
        // reboot) the preintegration would bridge seconds of unmeasured motion.
        let k0 = self
            .imu
            .partition_point(|s| s.t_ns < g.t_ns)
            .saturating_sub(1);
        let widest = self.imu[k0..]
            .windows(2)
            .take_while(|w| w[0].t_ns < t_ns)
            .map(|w| w[1].t_ns - w[0].t_ns)
            .max()
            .unwrap_or(0);
        if widest > MAX_RESUME_IMU_GAP_NS {
            tracing::debug!(
                "estimator: the last good state is {age:.2} s old with a {:.2} s break in the \
                 IMU since: not propagated",
                widest as f64 * 1e-9
            );
            return None;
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
        self.resting = false;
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

#[cfg(test)]
mod tests {
    use super::*;

    /// Tracks moving in a turn (the rotation's flow, depth-free) and, at `depth`, a lateral
    /// position error's parallax: what a time offset and a wrong state do to the residuals.
    fn turn_tracks(n: usize) -> Vec<(Vector2<f64>, Vector2<f64>, f64)> {
        (0..n)
            .map(|k| {
                let (x, y) = ((k % 10) as f64 * 0.1 - 0.45, (k / 10) as f64 * 0.1 - 0.3);
                // Yaw and a little roll at 2 rad/s: flow (1 + x^2, xy) w_y + (y, -x) w_z.
                let (wy, wz) = (2.0, 0.4);
                let v = Vector2::new((1.0 + x * x) * wy + y * wz, x * y * wy - x * wz);
                let depth = 1.5 + (k * 7 % 11) as f64 * 0.4;
                (Vector2::new(x, y), v, depth)
            })
            .collect()
    }

    #[test]
    fn a_time_offset_is_explained_and_a_state_error_is_not() {
        // On the residual's scale of a 458 px camera at 1 px noise: the gate is 3 px.
        let f = 458.0;
        let gate = 3.0;
        let tracks = turn_tracks(60);
        let mut scratch = Vec::new();
        // 10 ms off: every track ~9 px along its motion, plus 0.3 px of alternating noise.
        let offset: Vec<_> = tracks
            .iter()
            .enumerate()
            .map(|(k, (_, v, _))| {
                let noise = if k % 2 == 0 { 0.3 } else { -0.3 };
                (v * f * 0.010 + Vector2::new(noise, -noise), v * f)
            })
            .collect();
        let raw = offset.iter().filter(|(r, _)| r.norm() <= gate).count();
        assert!(raw < 30, "the offset fails the gate for most ({raw})");
        let (kept, tau) = time_shift_explained(&offset, gate, &mut scratch);
        assert!((tau - 0.010).abs() < 5e-4, "{tau}");
        assert_eq!(kept, tracks.len());
        // A 10 cm lateral position error (the same turn): parallax f dp / depth, 9-30 px.
        let state: Vec<_> = tracks
            .iter()
            .map(|(_, v, depth)| (Vector2::new(f * 0.1 / depth, 0.0), v * f))
            .collect();
        let (kept, tau) = time_shift_explained(&state, gate, &mut scratch);
        let explained = tau.abs() <= TIME_SHIFT_EXPLAINED_MAX_S
            && kept as f64 >= NEWEST_INLIER_MIN * tracks.len() as f64;
        assert!(!explained, "{kept} of {} kept at {tau} s", tracks.len());
        // Tracks at rest show no shift.
        let still: Vec<_> = offset.iter().map(|(r, _)| (*r, Vector2::zeros())).collect();
        assert!(time_shift_explained(&still, gate, &mut scratch).1.is_nan());
    }

    #[test]
    fn inlier_baseline_learns_a_scene_that_keeps_half_and_still_sees_a_collapse() {
        let mut b = InlierBaseline::default();
        assert_eq!(b.reference(), 1.0);
        for _ in 0..BASELINE_MIN_FRAMES {
            b.update(0.95);
        }
        assert!((b.reference() - 0.95).abs() < 1e-12);
        // A collapse within a second (20 frames) still stands out against it.
        let mut c = b;
        for k in 1..=20 {
            let share = 0.95 - 0.03 * k as f64;
            if share < NEWEST_INLIER_MIN * c.reference() {
                break;
            }
            assert!(k < 20, "a fall to {share} over a second not seen");
            c.update(share);
        }
        // A scene that keeps half, for ten seconds: learnt, so 0.45 is no longer suspect.
        for _ in 0..200 {
            b.update(0.5);
        }
        assert!(
            0.45 >= NEWEST_INLIER_MIN * b.reference(),
            "{}",
            b.reference()
        );
        // Garbage teaches nothing; a cleaner scene is learnt within a second or two.
        let r = b.reference();
        b.update(f64::NAN);
        b.update(0.0);
        assert_eq!(b.reference(), r);
        for _ in 0..40 {
            b.update(0.95);
        }
        assert!(b.reference() > 0.9, "{}", b.reference());
    }

    #[test]
    fn noise_baseline_starts_at_the_configured_sigma_then_learns_the_cameras() {
        let mut b = NoiseBaseline::default();
        assert_eq!(b.reference(), 1.0);
        for _ in 0..BASELINE_MIN_FRAMES - 1 {
            b.update(0.0625);
        }
        assert_eq!(b.reference(), 1.0, "not yet the window's own");
        b.update(0.0625);
        assert!((b.reference() - 0.0625).abs() < 1e-12, "{}", b.reference());
        // Garbage teaches nothing.
        b.update(f64::NAN);
        b.update(0.0);
        assert!((b.reference() - 0.0625).abs() < 1e-12);
    }

    #[test]
    fn noise_baseline_rises_slowly_and_falls_fast() {
        let mut b = NoiseBaseline::default();
        for _ in 0..BASELINE_MIN_FRAMES {
            b.update(0.0625);
        }
        // A residual level growing 16x (0.25 px -> 1 px) over 7 s at 20 Hz: the baseline
        // follows it by less than the ratio, so the check fires before the end.
        let n = 140;
        let mut fired_at = None;
        for k in 1..=n {
            let x = 0.0625 * 16f64.powf(k as f64 / n as f64);
            if fired_at.is_none() && x > VISUAL_CHI2_RATIO_MAX * b.reference() {
                fired_at = Some(k);
            }
            b.update(x);
        }
        let k = fired_at.expect("a 16x rise over 7 s must stand out");
        assert!(k < n, "fired at frame {k}");
        // A cleaner camera is learnt within a second or two.
        let mut c = NoiseBaseline::default();
        for _ in 0..BASELINE_MIN_FRAMES {
            c.update(1.0);
        }
        for _ in 0..40 {
            c.update(0.1);
        }
        assert!(c.reference() < 0.2, "{}", c.reference());
    }
}
