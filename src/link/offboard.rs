//! When to ask PX4 for OFFBOARD, ARM and the failsafe mode, and what PX4 made of it.
//!
//! [`OffboardRequester`] is a state machine fed with the setpoints sent, what PX4 said
//! ([`super::autopilot::AutopilotReport`]) and the [`Conditions`] of the moment:
//!
//! - nothing unless `[follow] request_offboard` allows it;
//! - OFFBOARD (MAV_CMD_DO_SET_MODE) only once every condition holds: the estimator tracking, the
//!   target tracked for `track_before_request_s`, PX4's LOCAL_POSITION_NED within
//!   `max_position_disagreement_m` of ours (EKF2 on our frame), and the setpoint stream running
//!   `stream_before_request_s` without a gap (PX4 switches to OFFBOARD only after more than a
//!   second of setpoints, `flight_modes/offboard.md`); then ARM when allowed, under the same
//!   conditions; each resent until PX4 acknowledges it (COMMAND_ACK); a refusal ends the
//!   sequence (PX4 said no for a reason);
//! - once PX4 has been seen in OFFBOARD and then in another mode (a pilot's switch, a ground
//!   station's, a PX4 failsafe, or our own failsafe), nothing is requested again until
//!   [`OffboardRequester::reenable`] (the operator's SIGUSR2);
//! - the failsafe ([`OffboardRequester::start_failsafe`]: the target lost too long, or the
//!   service stopping) asks for AUTO.LOITER or AUTO.LAND, only while we hold the vehicle in
//!   OFFBOARD, and is resent until acknowledged; the mode change is checked in PX4's
//!   HEARTBEATs.
//!
//! Times are seconds on any monotonic clock.

use mavlink::dialects::common::{MavCmd, MavResult};

use super::autopilot::Px4Mode;
use super::config::{FailsafeAction, FollowConfig};

/// Where the request sequence stands.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum OffboardState {
    /// Config does not allow requests, or follow is off.
    Disabled,
    /// Streaming setpoints, waiting for every condition.
    Waiting,
    /// DO_SET_MODE OFFBOARD sent, waiting for COMMAND_ACK.
    AwaitingMode,
    /// ARM sent, waiting for COMMAND_ACK.
    AwaitingArm,
    /// Everything asked for was accepted.
    Engaged,
    /// PX4 left OFFBOARD after we had it: nothing more until re-enabled.
    Released,
    /// PX4 refused a command (or never answered after retries): nothing more until re-enabled.
    Refused,
}

/// What the requester wants sent now.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Request {
    SetMode { mode: Px4Mode, confirmation: u8 },
    Arm { confirmation: u8 },
}

/// What must hold, now, before OFFBOARD or ARM is requested.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Conditions {
    /// The estimator's vision state is tracking.
    pub vision_tracking: bool,
    /// How long the target has been tracked without a break, s (0 when it is not).
    pub target_tracked_s: f64,
    /// Distance between PX4's latest LOCAL_POSITION_NED and our position, m (None: none heard
    /// recently).
    pub position_error_m: Option<f64>,
}

/// The failsafe's progress.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum FailsafeState {
    /// Not requested.
    Idle,
    /// DO_SET_MODE sent, no COMMAND_ACK yet.
    Requested,
    /// Acknowledged, PX4's HEARTBEAT not yet in the mode.
    Acknowledged,
    /// PX4's HEARTBEAT shows the mode.
    Confirmed,
    /// Refused, or never acknowledged.
    Failed,
}

/// What happened, for the run report.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct OffboardCounts {
    pub offboard_requests: u32,
    pub offboard_accepted: u32,
    pub arm_requests: u32,
    pub arm_accepted: u32,
    pub refused: u32,
    /// PX4 seen leaving OFFBOARD for another mode (not our failsafe).
    pub left_offboard: u32,
    /// Requests blocked because PX4's LOCAL_POSITION_NED disagreed with ours (or was missing)
    /// when everything else held (counted once per blocked episode).
    pub blocked_by_position: u32,
    pub failsafe_requests: u32,
    pub failsafe_acked: u32,
    pub failsafe_mode_seen: u32,
    pub reenabled: u32,
}

/// What follow did, for the run report.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize)]
pub struct FollowReport {
    pub state: Option<OffboardState>,
    pub failsafe: Option<FailsafeState>,
    #[serde(flatten)]
    pub counts: OffboardCounts,
    /// Setpoints not sent because the estimator was lost.
    pub setpoints_withheld: u64,
    /// The PX4 parameters read at start, and the warnings they gave.
    pub px4_params: std::collections::BTreeMap<String, f64>,
    pub px4_param_warnings: Vec<String>,
}

/// Sends of one command before giving up.
const MAX_TRIES: u8 = 5;
/// A setpoint gap longer than this restarts the stream's clock (PX4 needs > 2 Hz), s.
const MAX_STREAM_GAP_S: f64 = 0.5;

/// The OFFBOARD / ARM / failsafe request state machine.
#[derive(Debug, Clone)]
pub struct OffboardRequester {
    allow_arm: bool,
    stream_s: f64,
    track_s: f64,
    max_position_error_m: f64,
    ack_timeout_s: f64,
    failsafe_action: FailsafeAction,
    state: OffboardState,
    stream_start: Option<f64>,
    last_setpoint: Option<f64>,
    sent_at: f64,
    tries: u8,
    /// PX4's mode in its last HEARTBEAT.
    px4_mode: Option<Px4Mode>,
    failsafe: FailsafeState,
    failsafe_mode: Px4Mode,
    failsafe_sent_at: f64,
    failsafe_tries: u8,
    /// The blocker last logged (so each change is logged once).
    blocker: Option<&'static str>,
    counts: OffboardCounts,
}

impl OffboardRequester {
    pub fn new(cfg: &FollowConfig) -> Self {
        let allow = cfg.enabled && cfg.request_offboard;
        OffboardRequester {
            allow_arm: allow && cfg.request_arm,
            stream_s: cfg.stream_before_request_s.max(1.0),
            track_s: cfg.track_before_request_s,
            max_position_error_m: cfg.max_position_disagreement_m,
            ack_timeout_s: cfg.ack_timeout_s,
            failsafe_action: cfg.failsafe,
            state: if allow {
                OffboardState::Waiting
            } else {
                OffboardState::Disabled
            },
            stream_start: None,
            last_setpoint: None,
            sent_at: 0.0,
            tries: 0,
            px4_mode: None,
            failsafe: FailsafeState::Idle,
            failsafe_mode: Px4Mode::AUTO_LOITER,
            failsafe_sent_at: 0.0,
            failsafe_tries: 0,
            blocker: None,
            counts: OffboardCounts::default(),
        }
    }

    pub fn state(&self) -> OffboardState {
        self.state
    }

    pub fn failsafe(&self) -> FailsafeState {
        self.failsafe
    }

    pub fn counts(&self) -> OffboardCounts {
        self.counts
    }

    /// Whether PX4 flies on our setpoints (as far as we know): its last HEARTBEAT said
    /// OFFBOARD, or it accepted our OFFBOARD and has not been heard leaving it.
    pub fn in_control(&self) -> bool {
        self.px4_mode.is_some_and(|m| m.is(Px4Mode::OFFBOARD))
            || matches!(
                self.state,
                OffboardState::AwaitingArm | OffboardState::Engaged
            )
    }

    /// A setpoint was sent at `now`.
    pub fn setpoint_sent(&mut self, now: f64) {
        if self
            .last_setpoint
            .is_none_or(|t| now - t > MAX_STREAM_GAP_S)
        {
            self.stream_start = Some(now);
        }
        self.last_setpoint = Some(now);
    }

    /// The first condition that does not hold, if any.
    fn blocker(&self, now: f64, c: &Conditions) -> Option<&'static str> {
        let streamed = match (self.stream_start, self.last_setpoint) {
            (Some(s), Some(l)) if now - l <= MAX_STREAM_GAP_S => now - s,
            _ => 0.0,
        };
        if !c.vision_tracking {
            Some("the estimator is not tracking")
        } else if c.target_tracked_s < self.track_s.max(1e-9) {
            Some("the target is not tracked long enough")
        } else if streamed < self.stream_s {
            Some("the setpoint stream is too short")
        } else {
            match c.position_error_m {
                None => Some("no LOCAL_POSITION_NED from PX4"),
                // NaN disagrees too.
                Some(e) if e.is_nan() || e > self.max_position_error_m => {
                    Some("PX4's LOCAL_POSITION_NED disagrees with our position")
                }
                Some(_) => None,
            }
        }
    }

    /// What to send now, if anything.
    pub fn poll(&mut self, now: f64, c: &Conditions) -> Option<Request> {
        if matches!(
            self.failsafe,
            FailsafeState::Requested | FailsafeState::Acknowledged
        ) {
            return self.retry_failsafe(now);
        }
        if !matches!(
            self.state,
            OffboardState::Waiting | OffboardState::AwaitingMode | OffboardState::AwaitingArm
        ) {
            return None;
        }
        let blocker = self.blocker(now, c);
        if blocker != self.blocker {
            match blocker {
                Some(b) => tracing::info!("follow: no OFFBOARD/ARM request while {b}"),
                None => tracing::info!("follow: every condition for OFFBOARD/ARM holds"),
            }
            if blocker.is_some_and(|b| b.contains("LOCAL_POSITION_NED")) {
                self.counts.blocked_by_position += 1;
            }
            self.blocker = blocker;
        }
        match self.state {
            OffboardState::Waiting if blocker.is_none() => {
                self.state = OffboardState::AwaitingMode;
                self.sent_at = now;
                self.tries = 1;
                self.counts.offboard_requests += 1;
                Some(Request::SetMode {
                    mode: Px4Mode::OFFBOARD,
                    confirmation: 0,
                })
            }
            // Resent only while the conditions still hold (the target may have gone).
            OffboardState::AwaitingMode if blocker.is_none() => {
                self.retry(now).map(|confirmation| {
                    self.counts.offboard_requests += 1;
                    Request::SetMode {
                        mode: Px4Mode::OFFBOARD,
                        confirmation,
                    }
                })
            }
            // ARM waits for the conditions too.
            OffboardState::AwaitingArm if blocker.is_none() => {
                self.retry(now).map(|confirmation| {
                    self.counts.arm_requests += 1;
                    Request::Arm { confirmation }
                })
            }
            _ => None,
        }
    }

    /// The confirmation number of a resend when due; gives up after `MAX_TRIES`.
    fn retry(&mut self, now: f64) -> Option<u8> {
        if now - self.sent_at < self.ack_timeout_s {
            return None;
        }
        if self.tries >= MAX_TRIES {
            tracing::warn!(
                "no COMMAND_ACK after {MAX_TRIES} tries: giving up the OFFBOARD requests"
            );
            self.state = OffboardState::Refused;
            self.counts.refused += 1;
            return None;
        }
        self.sent_at = now;
        self.tries += 1;
        Some(self.tries - 1)
    }

    fn retry_failsafe(&mut self, now: f64) -> Option<Request> {
        if self.failsafe != FailsafeState::Requested
            || now - self.failsafe_sent_at < self.ack_timeout_s
        {
            return None;
        }
        if self.failsafe_tries >= MAX_TRIES {
            tracing::error!(
                "failsafe {}: no COMMAND_ACK after {MAX_TRIES} tries",
                self.failsafe_mode.name()
            );
            self.failsafe = FailsafeState::Failed;
            return None;
        }
        self.failsafe_sent_at = now;
        self.failsafe_tries += 1;
        self.counts.failsafe_requests += 1;
        Some(Request::SetMode {
            mode: self.failsafe_mode,
            confirmation: self.failsafe_tries - 1,
        })
    }

    /// A COMMAND_ACK arrived.
    pub fn ack(&mut self, command: MavCmd, result: MavResult, now: f64) {
        let accepted = matches!(result, MavResult::MAV_RESULT_ACCEPTED);
        let in_progress = matches!(result, MavResult::MAV_RESULT_IN_PROGRESS);
        if command == MavCmd::MAV_CMD_DO_SET_MODE && self.failsafe == FailsafeState::Requested {
            if in_progress {
                self.failsafe_sent_at = now;
            } else if accepted {
                tracing::info!("PX4 accepted the failsafe {}", self.failsafe_mode.name());
                self.counts.failsafe_acked += 1;
                self.failsafe = if self.px4_mode.is_some_and(|m| m.is(self.failsafe_mode)) {
                    FailsafeState::Confirmed
                } else {
                    FailsafeState::Acknowledged
                };
            } else {
                tracing::error!(
                    "PX4 refused the failsafe {}: {result:?}",
                    self.failsafe_mode.name()
                );
                self.failsafe = FailsafeState::Failed;
            }
            return;
        }
        match (self.state, command) {
            (OffboardState::AwaitingMode, MavCmd::MAV_CMD_DO_SET_MODE)
            | (OffboardState::AwaitingArm, MavCmd::MAV_CMD_COMPONENT_ARM_DISARM) => {
                if in_progress {
                    self.sent_at = now;
                } else if accepted {
                    tracing::info!("PX4 accepted {command:?}");
                    if self.state == OffboardState::AwaitingMode {
                        self.counts.offboard_accepted += 1;
                    } else {
                        self.counts.arm_accepted += 1;
                    }
                    self.state = if self.state == OffboardState::AwaitingMode && self.allow_arm {
                        // The ARM goes out on the next poll.
                        self.sent_at = now - self.ack_timeout_s;
                        self.tries = 0;
                        OffboardState::AwaitingArm
                    } else {
                        OffboardState::Engaged
                    };
                } else {
                    tracing::warn!("PX4 refused {command:?}: {result:?}");
                    self.state = OffboardState::Refused;
                    self.counts.refused += 1;
                }
            }
            _ => {}
        }
    }

    /// PX4's HEARTBEAT: its mode now. Leaving OFFBOARD releases the vehicle for good (until
    /// re-enabled); reaching the failsafe's mode confirms the failsafe.
    pub fn heartbeat(&mut self, mode: Px4Mode) {
        let was_offboard = self.px4_mode.is_some_and(|m| m.is(Px4Mode::OFFBOARD));
        self.px4_mode = Some(mode);
        let failsafe_pending = matches!(
            self.failsafe,
            FailsafeState::Requested | FailsafeState::Acknowledged
        );
        if failsafe_pending && mode.is(self.failsafe_mode) {
            tracing::info!("PX4 is in the failsafe mode {}", mode.name());
            self.counts.failsafe_mode_seen += 1;
            self.failsafe = FailsafeState::Confirmed;
        }
        if was_offboard && !mode.is(Px4Mode::OFFBOARD) {
            if self.failsafe == FailsafeState::Idle {
                self.counts.left_offboard += 1;
                tracing::warn!(
                    "PX4 left OFFBOARD for {}: OFFBOARD is not requested again until re-enabled \
                     (SIGUSR2)",
                    mode.name()
                );
            }
            if self.state != OffboardState::Disabled {
                self.state = OffboardState::Released;
            }
        }
    }

    /// The failsafe, for `why`: AUTO.LOITER or AUTO.LAND as configured (`hold` means our
    /// hold setpoint: nothing to request unless `stopping`, when AUTO.LOITER is asked for since
    /// no setpoint will follow). Only while we hold the vehicle in OFFBOARD, once.
    pub fn start_failsafe(&mut self, now: f64, why: &str, stopping: bool) -> Option<Request> {
        if !self.in_control() || self.failsafe != FailsafeState::Idle {
            return None;
        }
        self.failsafe_mode = match self.failsafe_action {
            FailsafeAction::Land => Px4Mode::AUTO_LAND,
            FailsafeAction::Loiter => Px4Mode::AUTO_LOITER,
            FailsafeAction::Hold if stopping => Px4Mode::AUTO_LOITER,
            FailsafeAction::Hold => {
                tracing::warn!("failsafe ({why}): holding position on our setpoints");
                return None;
            }
        };
        tracing::warn!("failsafe ({why}): requesting {}", self.failsafe_mode.name());
        self.failsafe = FailsafeState::Requested;
        self.failsafe_sent_at = now;
        self.failsafe_tries = 1;
        self.counts.failsafe_requests += 1;
        Some(Request::SetMode {
            mode: self.failsafe_mode,
            confirmation: 0,
        })
    }

    /// The operator's re-enable: after a release or a refusal, requests may start again (from
    /// the beginning: every condition checked anew). False when there was nothing to re-enable.
    pub fn reenable(&mut self) -> bool {
        if !matches!(self.state, OffboardState::Released | OffboardState::Refused) {
            return false;
        }
        tracing::info!("follow: OFFBOARD requests re-enabled by the operator");
        self.state = OffboardState::Waiting;
        self.failsafe = FailsafeState::Idle;
        self.blocker = None;
        self.counts.reenabled += 1;
        true
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg(arm: bool) -> FollowConfig {
        FollowConfig {
            enabled: true,
            request_offboard: true,
            request_arm: arm,
            ..FollowConfig::default()
        }
    }

    const READY: Conditions = Conditions {
        vision_tracking: true,
        target_tracked_s: 10.0,
        position_error_m: Some(0.1),
    };

    /// Streams from `t` at 20 Hz until a request comes (or `until`).
    fn stream(
        r: &mut OffboardRequester,
        t: &mut f64,
        until: f64,
        c: &Conditions,
    ) -> Option<Request> {
        while *t < until {
            r.setpoint_sent(*t);
            if let Some(q) = r.poll(*t, c) {
                return Some(q);
            }
            *t += 0.05;
        }
        None
    }

    /// Streams until OFFBOARD is requested, accepts it, and has PX4 report it; the time then.
    fn into_offboard(r: &mut OffboardRequester) -> f64 {
        let mut t = 0.0;
        stream(r, &mut t, 3.0, &READY).unwrap();
        r.ack(
            MavCmd::MAV_CMD_DO_SET_MODE,
            MavResult::MAV_RESULT_ACCEPTED,
            t,
        );
        r.heartbeat(Px4Mode::OFFBOARD);
        t
    }

    #[test]
    fn requests_only_when_allowed_and_every_condition_holds() {
        let mut r = OffboardRequester::new(&FollowConfig {
            enabled: true,
            ..FollowConfig::default()
        });
        let mut t = 0.0;
        assert_eq!(stream(&mut r, &mut t, 5.0, &READY), None);
        assert_eq!(r.state(), OffboardState::Disabled);
        // Each condition missing alone blocks the request.
        for c in [
            Conditions {
                vision_tracking: false,
                ..READY
            },
            Conditions {
                target_tracked_s: 1.5,
                ..READY
            },
            Conditions {
                position_error_m: None,
                ..READY
            },
            Conditions {
                position_error_m: Some(0.8),
                ..READY
            },
            Conditions {
                position_error_m: Some(f64::NAN),
                ..READY
            },
        ] {
            let mut r = OffboardRequester::new(&cfg(true));
            let mut t = 0.0;
            assert_eq!(stream(&mut r, &mut t, 10.0, &c), None, "{c:?}");
            assert_eq!(r.state(), OffboardState::Waiting);
        }
        let mut r = OffboardRequester::new(&cfg(true));
        let mut t = 0.0;
        stream(
            &mut r,
            &mut t,
            10.0,
            &Conditions {
                position_error_m: Some(2.0),
                ..READY
            },
        );
        assert_eq!(r.counts().blocked_by_position, 1);
        // All hold: OFFBOARD after >= 1 s of stream, then ARM after its ACK.
        let mut r = OffboardRequester::new(&cfg(true));
        let mut t = 10.0;
        let q = stream(&mut r, &mut t, 13.0, &READY);
        assert_eq!(
            q,
            Some(Request::SetMode {
                mode: Px4Mode::OFFBOARD,
                confirmation: 0
            })
        );
        assert!(t - 10.0 >= 1.0 - 1e-9, "requested after {} s", t - 10.0);
        // No ACK: resent after the timeout with the confirmation counted up, while the
        // conditions still hold.
        let t0 = t;
        t += 0.05;
        assert_eq!(stream(&mut r, &mut t, t0 + 0.95, &READY), None);
        let no_vision = Conditions {
            vision_tracking: false,
            ..READY
        };
        assert_eq!(stream(&mut r, &mut t, t0 + 1.5, &no_vision), None);
        assert_eq!(
            stream(&mut r, &mut t, t0 + 2.0, &READY),
            Some(Request::SetMode {
                mode: Px4Mode::OFFBOARD,
                confirmation: 1
            })
        );
        r.ack(
            MavCmd::MAV_CMD_DO_SET_MODE,
            MavResult::MAV_RESULT_ACCEPTED,
            t,
        );
        assert_eq!(r.state(), OffboardState::AwaitingArm);
        assert!(r.in_control());
        // ARM waits while the target is gone.
        let lost = Conditions {
            target_tracked_s: 0.0,
            ..READY
        };
        let until = t + 1.0;
        assert_eq!(stream(&mut r, &mut t, until, &lost), None);
        assert_eq!(r.poll(t, &READY), Some(Request::Arm { confirmation: 0 }));
        r.ack(
            MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
            MavResult::MAV_RESULT_ACCEPTED,
            t + 0.1,
        );
        assert_eq!(r.state(), OffboardState::Engaged);
        let c = r.counts();
        assert_eq!(
            (
                c.offboard_requests,
                c.offboard_accepted,
                c.arm_requests,
                c.arm_accepted
            ),
            (2, 1, 1, 1)
        );
    }

    #[test]
    fn a_refusal_or_silence_ends_the_sequence() {
        let mut r = OffboardRequester::new(&cfg(true));
        let mut t = 0.0;
        stream(&mut r, &mut t, 3.0, &READY).unwrap();
        r.ack(MavCmd::MAV_CMD_DO_SET_MODE, MavResult::MAV_RESULT_DENIED, t);
        assert_eq!(r.state(), OffboardState::Refused);
        assert_eq!(stream(&mut r, &mut t, 10.0, &READY), None);
        let mut r = OffboardRequester::new(&cfg(false));
        let mut t = 0.0;
        stream(&mut r, &mut t, 3.0, &READY).unwrap();
        let resent = (1..400)
            .filter(|k| {
                let tk = t + *k as f64 * 0.05;
                r.setpoint_sent(tk);
                r.poll(tk, &READY).is_some()
            })
            .count();
        assert_eq!(resent, 4, "five sends in all");
        assert_eq!(r.state(), OffboardState::Refused);
    }

    #[test]
    fn a_gap_in_the_stream_restarts_the_wait() {
        let mut r = OffboardRequester::new(&cfg(false));
        for k in 0..15 {
            r.setpoint_sent(k as f64 * 0.05);
        }
        // 0.7 s streamed, then a 1 s gap, then 0.5 s more: still not 1 s of stream.
        for k in 0..10 {
            let t = 1.7 + k as f64 * 0.05;
            r.setpoint_sent(t);
            assert_eq!(r.poll(t, &READY), None);
        }
    }

    #[test]
    fn a_switch_out_of_offboard_is_final_until_reenabled() {
        let mut r = OffboardRequester::new(&cfg(false));
        let mut t = into_offboard(&mut r);
        assert_eq!(r.state(), OffboardState::Engaged);
        // The pilot takes over: POSCTL.
        r.heartbeat(Px4Mode { main: 3, sub: 0 });
        assert_eq!(r.state(), OffboardState::Released);
        assert!(!r.in_control());
        assert_eq!(r.counts().left_offboard, 1);
        assert_eq!(stream(&mut r, &mut t, 20.0, &READY), None);
        // No failsafe either: the pilot flies.
        assert_eq!(r.start_failsafe(t, "stop", true), None);
        // The operator re-enables: the whole wait again, then OFFBOARD.
        assert!(r.reenable());
        assert!(!r.reenable(), "once");
        let t0 = t;
        assert!(stream(&mut r, &mut t, t0 + 3.0, &READY).is_some());
        assert_eq!(r.counts().reenabled, 1);
    }

    #[test]
    fn failsafe_is_acknowledged_and_its_mode_seen() {
        for (action, mode) in [
            (FailsafeAction::Loiter, Px4Mode::AUTO_LOITER),
            (FailsafeAction::Land, Px4Mode::AUTO_LAND),
            (FailsafeAction::Hold, Px4Mode::AUTO_LOITER),
        ] {
            let mut c = cfg(false);
            c.failsafe = action;
            let mut r = OffboardRequester::new(&c);
            assert_eq!(
                r.start_failsafe(0.0, "stop", true),
                None,
                "not in control yet"
            );
            let t = into_offboard(&mut r);
            if action == FailsafeAction::Hold {
                assert_eq!(r.start_failsafe(t, "target lost", false), None);
                assert_eq!(r.failsafe(), FailsafeState::Idle);
            }
            assert_eq!(
                r.start_failsafe(t, "stop", true),
                Some(Request::SetMode {
                    mode,
                    confirmation: 0
                })
            );
            assert_eq!(r.start_failsafe(t, "stop", true), None, "once");
            // Resent until acknowledged, whatever the conditions.
            let none = Conditions {
                vision_tracking: false,
                target_tracked_s: 0.0,
                position_error_m: None,
            };
            assert_eq!(
                r.poll(t + 1.01, &none),
                Some(Request::SetMode {
                    mode,
                    confirmation: 1
                })
            );
            r.ack(
                MavCmd::MAV_CMD_DO_SET_MODE,
                MavResult::MAV_RESULT_ACCEPTED,
                t + 1.1,
            );
            assert_eq!(r.failsafe(), FailsafeState::Acknowledged);
            r.heartbeat(mode);
            assert_eq!(r.failsafe(), FailsafeState::Confirmed);
            assert_eq!(r.state(), OffboardState::Released);
            let k = r.counts();
            assert_eq!(
                (
                    k.failsafe_requests,
                    k.failsafe_acked,
                    k.failsafe_mode_seen,
                    k.left_offboard
                ),
                (2, 1, 1, 0),
                "our own failsafe is not a pilot's switch"
            );
        }
    }
}
