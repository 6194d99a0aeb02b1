//! Failure detection and resets: the checks after each solve (non-finite or implausible
//! states, lost tracking) and the reset that empties the window and keeps what the next
//! initialisation continues from.

use super::SlidingWindow;

/// Why the estimator last reset (for logs and counters).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ResetReason {
    GyroBias,
    AccelBias,
    Speed,
    Lost,
    NonFinite,
    Requested,
}

impl SlidingWindow {
    /// Why the window must reset after this frame's solve, if it must; counts the frames with
    /// too few tracks towards `lost_frames`.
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
        // Tracking, not triangulation, decides "lost": a monocular window at rest has no depths
        // yet but is not lost.
        if self.observed_in_newest < self.params.min_tracked_landmarks {
            self.lost_count += 1;
            if self.lost_count >= self.params.lost_frames {
                return Some(ResetReason::Lost);
            }
        } else {
            self.lost_count = 0;
        }
        None
    }

    pub(super) fn reset(&mut self, reason: ResetReason) {
        // Resume from the newest state unless it is the reason for the reset.
        let trusted = matches!(reason, ResetReason::Requested | ResetReason::Lost);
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
            .map(|s| (s, trusted))
            .or(self.resume);
        self.frames.clear();
        self.spare_obs.extend(self.landmarks.drain(..).map(|mut l| {
            l.obs.clear();
            l.obs
        }));
        self.index.clear();
        self.prior = None;
        self.lost_count = 0;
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
