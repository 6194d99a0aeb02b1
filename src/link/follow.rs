//! Following the target: where the vehicle should be, and when to ask PX4 for OFFBOARD.
//!
//! [`FollowController`] works in rpeod's world frame (z up, read as ENU); the link converts its
//! setpoints with [`setpoint_to_ned`] for SET_POSITION_TARGET_LOCAL_NED. Every step:
//!
//! 1. the goal is the point `standoff_m` from the target horizontally, on the side the vehicle
//!    is on now, `height_m` above the target's centre; yaw faces the target;
//! 2. without a tracked target (never seen, or lost) the goal is to hold: the position where
//!    the target was lost (or the vehicle's position when it never was seen);
//! 3. the setpoint moves toward the goal by at most `max_speed_mps * dt` and is clamped into
//!    the geofence box.
//!
//! [`OffboardRequester`] is the request state machine: nothing unless the config allows it;
//! OFFBOARD (DO_SET_MODE) only after the setpoint stream has run `stream_before_request_s`
//! without a gap; then ARM when allowed, each resent until PX4 acknowledges it (COMMAND_ACK),
//! a refusal ends the sequence (logged; PX4 said no for a reason).

use mavlink::dialects::common::{MavCmd, MavResult};
use nalgebra::Vector3;

use super::config::FollowConfig;

/// A position + yaw setpoint in the world frame (z up); yaw about z from the x axis, rad.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Setpoint {
    pub position: Vector3<f64>,
    pub yaw: f64,
    /// True when holding (no tracked target), false when following.
    pub holding: bool,
}

/// Converts a world (ENU) setpoint to PX4's local NED position and yaw (0 = north, clockwise).
/// `yaw` is the heading of the body's forward (FLU x) axis.
pub fn setpoint_to_ned(s: &Setpoint) -> (Vector3<f64>, f64) {
    let p = super::frames::enu_to_ned(&s.position);
    let yaw = std::f64::consts::FRAC_PI_2 - s.yaw;
    (p, wrap_pi(yaw))
}

/// Wraps an angle into (-pi, pi].
pub fn wrap_pi(a: f64) -> f64 {
    let t = std::f64::consts::TAU;
    let mut a = a % t;
    if a <= -std::f64::consts::PI {
        a += t;
    } else if a > std::f64::consts::PI {
        a -= t;
    }
    a
}

/// The follow controller.
#[derive(Debug, Clone)]
pub struct FollowController {
    cfg: FollowConfig,
    setpoint: Option<Setpoint>,
    hold: Option<Vector3<f64>>,
}

impl FollowController {
    pub fn new(cfg: FollowConfig) -> Self {
        FollowController {
            cfg,
            setpoint: None,
            hold: None,
        }
    }

    fn clamp_fence(&self, p: Vector3<f64>) -> Vector3<f64> {
        let (lo, hi) = (self.cfg.geofence_min, self.cfg.geofence_max);
        Vector3::from_fn(|i, _| p[i].clamp(lo[i], hi[i]))
    }

    /// One step of `dt_s` seconds. `vehicle` is the body position and heading (yaw of FLU x,
    /// world frame); `target` the tracked target's position when the track is alive.
    pub fn step(
        &mut self,
        dt_s: f64,
        vehicle: (Vector3<f64>, f64),
        target: Option<Vector3<f64>>,
    ) -> Setpoint {
        let (pv, vehicle_yaw) = vehicle;
        let prev = self.setpoint.unwrap_or(Setpoint {
            position: self.clamp_fence(pv),
            yaw: vehicle_yaw,
            holding: true,
        });
        let (goal, yaw, holding) = match target {
            Some(pt) => {
                self.hold = None;
                let mut d = pv - pt;
                d.z = 0.0;
                let dir = if d.norm() > 1e-3 {
                    d.normalize()
                } else {
                    // Right above the target: keep the side the setpoint is on.
                    let mut e = prev.position - pt;
                    e.z = 0.0;
                    if e.norm() > 1e-3 {
                        e.normalize()
                    } else {
                        Vector3::x()
                    }
                };
                let goal = pt + dir * self.cfg.standoff_m + Vector3::z() * self.cfg.height_m;
                let to = pt - goal;
                (goal, to.y.atan2(to.x), false)
            }
            None => {
                // Lost now (or never seen): hold where the setpoint is.
                let h = *self.hold.get_or_insert(prev.position);
                (h, prev.yaw, true)
            }
        };
        let step = goal - prev.position;
        let max = self.cfg.max_speed_mps * dt_s.max(0.0);
        let moved = if step.norm() > max {
            prev.position + step * (max / step.norm())
        } else {
            goal
        };
        let s = Setpoint {
            position: self.clamp_fence(moved),
            yaw,
            holding,
        };
        self.setpoint = Some(s);
        s
    }
}

/// Where the request sequence stands.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum OffboardState {
    /// Config does not allow requests, or follow is off.
    Disabled,
    /// Streaming setpoints, not yet long enough.
    Streaming,
    /// DO_SET_MODE sent, waiting for COMMAND_ACK.
    AwaitingMode,
    /// ARM sent, waiting for COMMAND_ACK.
    AwaitingArm,
    /// Everything asked for was accepted.
    Done,
    /// PX4 refused a command (or never answered after retries): no more requests.
    Refused,
}

/// What the requester wants sent now.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Request {
    SetModeOffboard { confirmation: u8 },
    Arm { confirmation: u8 },
}

/// The OFFBOARD / arm request state machine. Times are seconds on any monotonic clock.
#[derive(Debug, Clone)]
pub struct OffboardRequester {
    allow_arm: bool,
    stream_s: f64,
    ack_timeout_s: f64,
    state: OffboardState,
    stream_start: Option<f64>,
    last_setpoint: Option<f64>,
    sent_at: f64,
    tries: u8,
}

/// Sends of one command before giving up.
const MAX_TRIES: u8 = 5;

impl OffboardRequester {
    pub fn new(cfg: &FollowConfig) -> Self {
        let allow = cfg.enabled && cfg.request_offboard;
        OffboardRequester {
            allow_arm: allow && cfg.request_arm,
            stream_s: cfg.stream_before_request_s.max(1.0),
            ack_timeout_s: cfg.ack_timeout_s,
            state: if allow {
                OffboardState::Streaming
            } else {
                OffboardState::Disabled
            },
            stream_start: None,
            last_setpoint: None,
            sent_at: 0.0,
            tries: 0,
        }
    }

    pub fn state(&self) -> OffboardState {
        self.state
    }

    /// A setpoint was sent at `now`. A gap longer than 0.5 s restarts the stream's clock (PX4
    /// would drop out of OFFBOARD on such a gap anyway).
    pub fn setpoint_sent(&mut self, now: f64) {
        if self.last_setpoint.is_none_or(|t| now - t > 0.5) {
            self.stream_start = Some(now);
        }
        self.last_setpoint = Some(now);
    }

    /// What to send now, if anything.
    pub fn poll(&mut self, now: f64) -> Option<Request> {
        match self.state {
            OffboardState::Streaming => {
                let streamed = match (self.stream_start, self.last_setpoint) {
                    (Some(s), Some(l)) if now - l <= 0.5 => now - s,
                    _ => 0.0,
                };
                (streamed >= self.stream_s).then(|| {
                    self.state = OffboardState::AwaitingMode;
                    self.first(now, |c| Request::SetModeOffboard { confirmation: c })
                })
            }
            OffboardState::AwaitingMode => {
                self.retry(now, |c| Request::SetModeOffboard { confirmation: c })
            }
            OffboardState::AwaitingArm => self.retry(now, |c| Request::Arm { confirmation: c }),
            _ => None,
        }
    }

    fn first(&mut self, now: f64, r: fn(u8) -> Request) -> Request {
        self.sent_at = now;
        self.tries = 1;
        r(0)
    }

    fn retry(&mut self, now: f64, r: fn(u8) -> Request) -> Option<Request> {
        if now - self.sent_at < self.ack_timeout_s {
            return None;
        }
        if self.tries >= MAX_TRIES {
            tracing::warn!(
                "no COMMAND_ACK after {MAX_TRIES} tries: giving up the OFFBOARD requests"
            );
            self.state = OffboardState::Refused;
            return None;
        }
        self.sent_at = now;
        self.tries += 1;
        Some(r(self.tries - 1))
    }

    /// A COMMAND_ACK arrived.
    pub fn ack(&mut self, command: MavCmd, result: MavResult, now: f64) {
        let accepted = matches!(result, MavResult::MAV_RESULT_ACCEPTED);
        let in_progress = matches!(result, MavResult::MAV_RESULT_IN_PROGRESS);
        match (self.state, command) {
            (OffboardState::AwaitingMode, MavCmd::MAV_CMD_DO_SET_MODE)
            | (OffboardState::AwaitingArm, MavCmd::MAV_CMD_COMPONENT_ARM_DISARM) => {
                if in_progress {
                    self.sent_at = now;
                } else if accepted {
                    tracing::info!("PX4 accepted {command:?}");
                    self.state = if self.state == OffboardState::AwaitingMode && self.allow_arm {
                        // The ARM goes out on the next poll.
                        self.sent_at = now - self.ack_timeout_s;
                        self.tries = 0;
                        OffboardState::AwaitingArm
                    } else {
                        OffboardState::Done
                    };
                } else {
                    tracing::warn!("PX4 refused {command:?}: {result:?}");
                    self.state = OffboardState::Refused;
                }
            }
            _ => {}
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg() -> FollowConfig {
        FollowConfig {
            enabled: true,
            standoff_m: 2.0,
            height_m: 1.0,
            max_speed_mps: 1.0,
            geofence_min: [-5.0, -5.0, 0.5],
            geofence_max: [5.0, 5.0, 3.0],
            ..FollowConfig::default()
        }
    }

    #[test]
    fn converges_to_the_standoff_facing_the_target() {
        let mut c = FollowController::new(cfg());
        let target = Vector3::new(1.0, 1.0, 0.6);
        let vehicle = Vector3::new(4.0, 1.0, 1.5);
        let mut s = c.step(0.05, (vehicle, 0.0), Some(target));
        assert!(!s.holding);
        // The first step moves at most max_speed * dt from the vehicle.
        assert!((s.position - vehicle).norm() <= 0.05 + 1e-9);
        for _ in 0..200 {
            s = c.step(0.05, (vehicle, 0.0), Some(target));
        }
        assert!(
            (s.position - Vector3::new(3.0, 1.0, 1.6)).norm() < 1e-9,
            "{s:?}"
        );
        // Facing the target: -x in the world.
        assert!((wrap_pi(s.yaw - std::f64::consts::PI)).abs() < 1e-9);
        // In NED: north = world y, east = world x; yaw -90 deg (facing west).
        let (p, yaw) = setpoint_to_ned(&s);
        assert!((p - Vector3::new(1.0, 3.0, -1.6)).norm() < 1e-9);
        assert!((yaw + std::f64::consts::FRAC_PI_2).abs() < 1e-9, "{yaw}");
    }

    #[test]
    fn speed_limit_geofence_and_hold() {
        let mut c = FollowController::new(cfg());
        let vehicle = Vector3::new(0.0, 0.0, 1.0);
        // A target far outside the fence: the setpoint stops at the fence, 1 m/s on the way.
        let far = Vector3::new(20.0, 0.0, 0.0);
        let mut last = vehicle;
        for _ in 0..400 {
            let s = c.step(0.1, (vehicle, 0.0), Some(far));
            assert!((s.position - last).norm() <= 0.1 + 1e-9);
            last = s.position;
        }
        assert!((last - Vector3::new(5.0, 0.0, 1.0)).norm() < 1e-9, "{last}");
        // Lost: holds where it was, whatever the vehicle does.
        for _ in 0..10 {
            let s = c.step(0.1, (Vector3::new(-3.0, 2.0, 1.0), 1.0), None);
            assert!(s.holding);
            assert!((s.position - last).norm() < 1e-12);
        }
        // Never seen: holds at the vehicle (inside the fence).
        let mut c = FollowController::new(cfg());
        let s = c.step(0.1, (Vector3::new(9.0, 0.0, 0.0), 0.3), None);
        assert!(s.holding && (s.position - Vector3::new(5.0, 0.0, 0.5)).norm() < 1e-12);
        assert_eq!(s.yaw, 0.3);
    }

    #[test]
    fn requests_only_when_allowed_after_one_second_with_acks() {
        // Not allowed: never.
        let mut r = OffboardRequester::new(&cfg());
        for k in 0..100 {
            r.setpoint_sent(k as f64 * 0.05);
            assert_eq!(r.poll(k as f64 * 0.05), None);
        }
        assert_eq!(r.state(), OffboardState::Disabled);

        let mut c = cfg();
        c.request_offboard = true;
        c.request_arm = true;
        let mut r = OffboardRequester::new(&c);
        assert_eq!(r.poll(5.0), None, "nothing streamed yet");
        let mut t = 10.0;
        let mut first = None;
        while t < 12.0 {
            r.setpoint_sent(t);
            if let Some(q) = r.poll(t) {
                first = Some((t, q));
                break;
            }
            t += 0.05;
        }
        let (at, q) = first.unwrap();
        assert!(at - 10.0 >= 1.0 - 1e-9, "requested after {} s", at - 10.0);
        assert_eq!(q, Request::SetModeOffboard { confirmation: 0 });
        // No ACK: resent after the timeout with the confirmation counted up.
        assert_eq!(r.poll(at + 0.5), None);
        assert_eq!(
            r.poll(at + 1.01),
            Some(Request::SetModeOffboard { confirmation: 1 })
        );
        r.ack(
            MavCmd::MAV_CMD_DO_SET_MODE,
            MavResult::MAV_RESULT_ACCEPTED,
            at + 1.1,
        );
        assert_eq!(r.state(), OffboardState::AwaitingArm);
        assert_eq!(r.poll(at + 1.1), Some(Request::Arm { confirmation: 0 }));
        // An ACK for another command changes nothing; a refusal ends it.
        r.ack(
            MavCmd::MAV_CMD_DO_SET_MODE,
            MavResult::MAV_RESULT_ACCEPTED,
            at + 1.2,
        );
        assert_eq!(r.state(), OffboardState::AwaitingArm);
        r.ack(
            MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
            MavResult::MAV_RESULT_DENIED,
            at + 1.3,
        );
        assert_eq!(r.state(), OffboardState::Refused);
        assert_eq!(r.poll(at + 5.0), None);
    }

    #[test]
    fn a_gap_in_the_stream_restarts_the_wait() {
        let mut c = cfg();
        c.request_offboard = true;
        let mut r = OffboardRequester::new(&c);
        for k in 0..15 {
            r.setpoint_sent(k as f64 * 0.05);
        }
        // 0.7 s streamed, then a 1 s gap, then 0.5 s more: still not 1 s of stream.
        for k in 0..10 {
            let t = 1.7 + k as f64 * 0.05;
            r.setpoint_sent(t);
            assert_eq!(r.poll(t), None);
        }
    }
}
