//! The window's side of online calibration (`online_calib`): the frames' shift onto the IMU
//! clock, when the time offset and the extrinsics are held, and the estimate the rig follows.

use crate::estimator::online_calib::{CalibEstimate, CalibState};
use crate::measurement::FrameFeatures;
use crate::types::TimestampNs;

use super::SlidingWindow;

/// Median cam0 track speed below which the time offset is held (not updated), px/s: `td` shows
/// only as `td * v`, 0.05-0.2 px at 5-20 px/s for 10 ms, under the tracks' own errors; where the
/// simulated flights start moving at those speeds it ran far off before coming back above
/// 40 px/s (BENCHMARKS.md, online calibration).
pub(super) const TD_MIN_FLOW_PX_S: f64 = 40.0;
/// Rotation between the window's oldest and newest frames below which the extrinsics are held,
/// deg: without rotation they are unobservable (VINS-Mono waits for rotation too), and on the
/// real V1_01_micro, held still, they drifted steadily from the calibration (BENCHMARKS.md,
/// online calibration).
pub(super) const EXT_MIN_ROTATION_DEG: f64 = 5.0;

impl SlidingWindow {
    /// The IMU-clock time of a frame stamped `stamp` (`stamp + td`; kept after the last frame
    /// if `td` moved back further than the frames are apart), or `None` when the time offset
    /// is off.
    pub(super) fn frame_time(&self, stamp: TimestampNs) -> Option<TimestampNs> {
        let td = self.td_shift()?;
        let t = stamp + (td * 1e9).round() as TimestampNs;
        Some(match self.frames.last() {
            Some(last) if stamp > last.t_ns - last.td_ns && t <= last.t_ns => last.t_ns + 1,
            _ => t,
        })
    }

    /// The online calibration's current estimate (`None` for what is not estimated).
    pub fn calibration(&self) -> CalibEstimate {
        let (deg, m) = self.calib.extrinsic_change(&self.calib_cfg);
        let ext = self.layout.extrinsics;
        CalibEstimate {
            time_offset_s: self.layout.time_offset.then_some(self.calib.td),
            t_b_c0: ext.then_some(self.calib.t_b_c0),
            extrinsic_correction_deg: ext.then_some(deg),
            extrinsic_correction_m: ext.then_some(m),
        }
    }

    /// The time offset observations are moved by, when they are (estimated, or configured
    /// non-zero): `None` keeps the measured positions untouched.
    pub(super) fn td_shift(&self) -> Option<f64> {
        (self.layout.time_offset || self.calib.td != 0.0).then_some(self.calib.td)
    }

    /// Sets the calibration and the rig's extrinsics that follow it.
    pub(super) fn set_calib(&mut self, c: CalibState) {
        self.calib = c;
        if self.layout.extrinsics {
            self.rig.t_b_c0 = c.t_b_c0;
            self.rig.t_b_c1 = self.t_c0_c1.map(|t| c.t_b_c0 * t);
        }
    }
}

/// Median image speed of a frame's tracked cam0 features, px/s (0 without any); `v` is scratch.
pub(super) fn median_flow_px_s(ff: &FrameFeatures, focal_px: f64, v: &mut Vec<f64>) -> f64 {
    v.clear();
    v.extend(
        ff.obs
            .iter()
            .filter(|o| o.cam == 0 && o.track_len > 1)
            .map(|o| o.vx.hypot(o.vy) * focal_px),
    );
    if v.is_empty() {
        return 0.0;
    }
    let mid = v.len() / 2;
    *v.select_nth_unstable_by(mid, f64::total_cmp).1
}
