//! The vision health of the running service: what the estimator's camera-frame estimates say
//! about the pose PX4 is sent. One writer (the supervisor's health check), many readers (the
//! link's ODOMETRY and follow logic, the status line, the report).

use std::sync::atomic::{AtomicU8, Ordering};

/// Where the estimate stands, from the camera-frame estimates (not from IMU propagation).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum VisionState {
    /// No camera-frame estimate yet (the estimator is initialising).
    Initialising,
    /// Camera-frame estimates arrive in time.
    Tracking,
    /// No camera-frame estimate for a short while: the state is IMU-propagated only.
    Degraded,
    /// No camera-frame estimate for too long: nothing is worth sending to the autopilot.
    Lost,
}

impl VisionState {
    pub fn as_str(self) -> &'static str {
        match self {
            VisionState::Initialising => "initialising",
            VisionState::Tracking => "tracking",
            VisionState::Degraded => "degraded",
            VisionState::Lost => "lost",
        }
    }

    fn from_u8(v: u8) -> VisionState {
        match v {
            1 => VisionState::Tracking,
            2 => VisionState::Degraded,
            3 => VisionState::Lost,
            _ => VisionState::Initialising,
        }
    }
}

/// The current [`VisionState`], shared lock-free between threads.
#[derive(Debug, Default)]
pub struct SharedVisionState(AtomicU8);

impl SharedVisionState {
    pub fn get(&self) -> VisionState {
        VisionState::from_u8(self.0.load(Ordering::Relaxed))
    }

    pub fn set(&self, s: VisionState) {
        self.0.store(s as u8, Ordering::Relaxed);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trips_every_state() {
        let s = SharedVisionState::default();
        assert_eq!(s.get(), VisionState::Initialising);
        for v in [
            VisionState::Tracking,
            VisionState::Degraded,
            VisionState::Lost,
            VisionState::Initialising,
        ] {
            s.set(v);
            assert_eq!(s.get(), v);
        }
    }
}
