//! The vision health of the running service: what the estimator's camera-frame estimates say
//! about the pose PX4 is sent. [`VisionHealth`] is the state machine (pure: times are given to
//! it); the pipeline keeps one in [`super::shared::Shared`], fed by the estimator thread (a
//! camera-frame estimate) and aged by the supervisor's clock, and mirrors its state in a
//! [`SharedVisionState`] the link's ODOMETRY and follow logic, the status line and the report
//! read without locking.
//!
//! Only camera-frame estimates count: IMU propagation goes on without a camera, and a stream
//! fed by it alone drifts while looking healthy.

use std::sync::atomic::{AtomicU8, Ordering};

use crate::config::HealthTimeouts;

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
    pub const ALL: [VisionState; 4] = [
        VisionState::Initialising,
        VisionState::Tracking,
        VisionState::Degraded,
        VisionState::Lost,
    ];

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

/// One change of state, for the report.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Transition {
    /// When, on CLOCK_MONOTONIC, ns (the clock ODOMETRY is stamped with).
    pub mono_ns: i64,
    pub from: VisionState,
    pub to: VisionState,
}

/// What the report says about vision health.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct HealthSummary {
    pub state: VisionState,
    /// Seconds spent in each state, in [`VisionState::ALL`]'s order.
    pub seconds: [f64; 4],
    pub transitions: u64,
    /// The first [`MAX_LOGGED`] transitions.
    pub log: Vec<Transition>,
}

/// Transitions kept for the report (a flapping camera would otherwise grow it without bound).
pub const MAX_LOGGED: usize = 64;

/// The state machine: initialising until the first camera-frame estimate; tracking while they
/// keep coming; degraded `degraded_s` after the last one, lost `lost_s` after it; back to
/// tracking with the next one. Times are CLOCK_MONOTONIC ns.
#[derive(Debug, Clone)]
pub struct VisionHealth {
    degraded_ns: i64,
    lost_ns: i64,
    state: VisionState,
    since_ns: i64,
    last_frame_ns: Option<i64>,
    seconds: [f64; 4],
    transitions: u64,
    log: Vec<Transition>,
}

impl VisionHealth {
    /// Starts initialising at `now_ns`, with `[service] health_timeout_s`'s vision limits.
    pub fn new(limits: &HealthTimeouts, now_ns: i64) -> VisionHealth {
        VisionHealth {
            degraded_ns: (limits.degraded * 1e9) as i64,
            lost_ns: (limits.lost * 1e9) as i64,
            state: VisionState::Initialising,
            since_ns: now_ns,
            last_frame_ns: None,
            seconds: [0.0; 4],
            transitions: 0,
            log: Vec::new(),
        }
    }

    pub fn state(&self) -> VisionState {
        self.state
    }

    /// When the last camera-frame estimate was published, ns.
    pub fn last_frame_ns(&self) -> Option<i64> {
        self.last_frame_ns
    }

    /// A camera-frame estimate with a usable covariance was published at `now_ns`. The limits
    /// run from publication, not capture: a pipeline that keeps publishing frame estimates is
    /// tracking however late they are (their ODOMETRY stamps say when they were captured).
    pub fn frame_estimate(&mut self, now_ns: i64) -> VisionState {
        self.last_frame_ns = Some(now_ns);
        self.update(now_ns)
    }

    /// Ages the state to `now_ns` (called often: the supervisor's tick).
    pub fn update(&mut self, now_ns: i64) -> VisionState {
        let to = match self.last_frame_ns {
            None => VisionState::Initialising,
            Some(t) if now_ns - t >= self.lost_ns => VisionState::Lost,
            Some(t) if now_ns - t >= self.degraded_ns => VisionState::Degraded,
            Some(_) => VisionState::Tracking,
        };
        self.enter(to, now_ns);
        self.state
    }

    fn enter(&mut self, to: VisionState, now_ns: i64) {
        if to == self.state {
            return;
        }
        self.account(now_ns);
        if self.log.len() < MAX_LOGGED {
            self.log.push(Transition {
                mono_ns: now_ns,
                from: self.state,
                to,
            });
        }
        self.transitions += 1;
        self.state = to;
    }

    /// Adds the time since the last accounting to the current state.
    fn account(&mut self, now_ns: i64) {
        let dt = (now_ns - self.since_ns).max(0) as f64 * 1e-9;
        self.seconds[self.state as usize] += dt;
        self.since_ns = now_ns.max(self.since_ns);
    }

    /// The summary up to `now_ns`.
    pub fn summary(&mut self, now_ns: i64) -> HealthSummary {
        self.account(now_ns);
        HealthSummary {
            state: self.state,
            seconds: self.seconds,
            transitions: self.transitions,
            log: self.log.clone(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: i64 = 1_000_000;

    fn limits() -> HealthTimeouts {
        HealthTimeouts {
            degraded: 0.3,
            lost: 1.0,
            autopilot: 3.0,
        }
    }

    #[test]
    fn round_trips_every_state() {
        let s = SharedVisionState::default();
        assert_eq!(s.get(), VisionState::Initialising);
        for v in VisionState::ALL.iter().rev() {
            s.set(*v);
            assert_eq!(s.get(), *v);
        }
    }

    #[test]
    fn initialising_tracking_degraded_lost_and_back() {
        let mut h = VisionHealth::new(&limits(), 0);
        // No camera-frame estimate: initialising however long it takes.
        assert_eq!(h.update(5_000 * MS), VisionState::Initialising);
        assert_eq!(h.frame_estimate(5_000 * MS), VisionState::Tracking);
        assert_eq!(h.update(5_299 * MS), VisionState::Tracking);
        assert_eq!(h.update(5_300 * MS), VisionState::Degraded);
        assert_eq!(h.update(5_999 * MS), VisionState::Degraded);
        assert_eq!(h.update(6_000 * MS), VisionState::Lost);
        assert_eq!(h.update(9_000 * MS), VisionState::Lost);
        // Frames return: tracking at once.
        assert_eq!(h.frame_estimate(9_000 * MS), VisionState::Tracking);
        assert_eq!(h.update(9_100 * MS), VisionState::Tracking);
        let s = h.summary(10_000 * MS);
        assert_eq!(s.state, VisionState::Tracking);
        assert_eq!(s.transitions, 4);
        let to: Vec<_> = s.log.iter().map(|t| t.to).collect();
        use VisionState::*;
        assert_eq!(to, [Tracking, Degraded, Lost, Tracking]);
        assert_eq!(s.log[1].mono_ns, 5_300 * MS);
        let want = [5.0, 0.3 + 1.0, 0.7, 3.0];
        for (got, want) in s.seconds.iter().zip(want) {
            assert!((got - want).abs() < 1e-9, "{:?}", s.seconds);
        }
    }

    #[test]
    fn a_late_frame_from_degraded_recovers_without_passing_lost() {
        let mut h = VisionHealth::new(&limits(), 0);
        h.frame_estimate(0);
        assert_eq!(h.update(400 * MS), VisionState::Degraded);
        assert_eq!(h.frame_estimate(450 * MS), VisionState::Tracking);
        assert_eq!(h.update(1_000 * MS), VisionState::Degraded);
        assert_eq!(h.summary(1_000 * MS).transitions, 4);
    }

    #[test]
    fn the_log_is_bounded() {
        let mut h = VisionHealth::new(&limits(), 0);
        for k in 0..200 {
            h.frame_estimate(k * 1_000 * MS);
            h.update(k * 1_000 * MS + 500 * MS);
        }
        let s = h.summary(200_000 * MS);
        assert_eq!(s.transitions, 400);
        assert_eq!(s.log.len(), MAX_LOGGED);
    }
}
