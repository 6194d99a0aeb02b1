//! The follow part of the send thread ([`super::link_tx`]): the setpoint stream, the
//! OFFBOARD/ARM requests and the failsafe, fed with what PX4 reports.
//!
//! Every setpoint period: the PX4 parameters follow relies on are requested until answered
//! ([`crate::link::px4_params`]); the [`FollowController`] gives the setpoint for the newest
//! estimate and the tracked target (the vehicle held where it is while PX4 says it is on the
//! ground); the [`OffboardRequester`] decides what to ask of PX4 from the [`Conditions`] built
//! here (vision tracking, how long the target has been tracked, PX4's LOCAL_POSITION_NED
//! against our position). The target lost for `target_lost_failsafe_s` while PX4 flies
//! OFFBOARD starts the failsafe.
//!
//! Estimator lost ([`VisionState::Lost`]): no setpoint is sent (ODOMETRY stops too), so PX4's
//! own offboard-loss failsafe acts after `COM_OF_LOSS_T` with `COM_OBL_RC_ACT`: we cannot
//! command anything sensible without a pose, and PX4 still has its own estimate.
//!
//! On a stop ([`FollowLink::stop`]) while PX4 flies OFFBOARD, the failsafe mode is requested
//! and the thread waits up to `failsafe_wait_s` for its COMMAND_ACK and for PX4's HEARTBEAT to
//! show the mode; the receive thread keeps running until then (see `Shared::link_tx_done`).
//!
//! The operator re-enables OFFBOARD requests after PX4 left OFFBOARD (or refused) with
//! SIGUSR2 ([`Control::take_follow_reenable`]).

use std::time::{Duration, Instant};

use crossbeam_channel::Receiver;
use mavlink::dialects::common::MavMessage;
use nalgebra::{Isometry3, Vector3};

use crate::config::Config;
use crate::link::autopilot::AutopilotReport;
use crate::link::clock::monotonic_ns;
use crate::link::follow::{FollowController, setpoint_to_ned};
use crate::link::frames::enu_to_ned;
use crate::link::messages;
use crate::link::offboard::{Conditions, FailsafeState, FollowReport, OffboardRequester, Request};
use crate::link::px4_params::ParamReader;
use crate::service::control::Control;
use crate::service::health::VisionState;
use crate::service::shared::{Shared, lock};
use crate::service::stats::Counters;

/// LOCAL_POSITION_NED older than this is not compared with our position, s.
const LOCAL_POSITION_MAX_AGE_S: f64 = 1.0;

/// Nothing holds (only a failsafe under way is resent).
const NO_CONDITIONS: Conditions = Conditions {
    vision_tracking: false,
    target_tracked_s: 0.0,
    position_error_m: None,
};

/// The follow state of the send thread.
pub(super) struct FollowLink {
    controller: FollowController,
    requester: OffboardRequester,
    params: ParamReader,
    target_lost_failsafe_s: f64,
    failsafe_wait_s: f64,
    /// Since when the target has been tracked without a break / lost after having been tracked.
    tracked_since: Option<f64>,
    lost_since: Option<f64>,
    /// PX4's LOCAL_POSITION_NED and when it came.
    px4_position: Option<(Vector3<f64>, f64)>,
    /// PX4's land detector (EXTENDED_SYS_STATE), or disarmed (HEARTBEAT); unknown = on ground.
    landed: Option<bool>,
    armed: bool,
    last_sp_at: Option<Instant>,
    withheld: u64,
    lost_logged: bool,
    /// The target-lost failsafe was started in this loss (once per loss).
    lost_failsafe_started: bool,
}

/// How the send thread sends: true when the message went out.
pub(super) type Send<'a> = &'a dyn Fn(&MavMessage) -> bool;

impl FollowLink {
    pub fn new(cfg: &Config) -> Self {
        FollowLink {
            controller: FollowController::new(cfg.follow.clone()),
            requester: OffboardRequester::new(&cfg.follow),
            params: ParamReader::new(),
            target_lost_failsafe_s: cfg.follow.target_lost_failsafe_s,
            failsafe_wait_s: cfg.follow.failsafe_wait_s,
            tracked_since: None,
            lost_since: None,
            px4_position: None,
            landed: None,
            armed: false,
            last_sp_at: None,
            withheld: 0,
            lost_logged: false,
            lost_failsafe_started: false,
        }
    }

    /// What PX4 said at `t_s`.
    pub fn report(&mut self, r: &AutopilotReport, t_s: f64) {
        match r {
            AutopilotReport::Ack(cmd, res) => self.requester.ack(*cmd, *res, t_s),
            AutopilotReport::Heartbeat { mode, armed } => {
                self.armed = *armed;
                self.requester.heartbeat(*mode);
            }
            AutopilotReport::OnGround(g) => self.landed = Some(*g),
            AutopilotReport::Param { name, value } => self.params.take(name, *value),
            AutopilotReport::LocalPosition(p) => self.px4_position = Some((*p, t_s)),
        }
    }

    /// On the ground as far as we know: PX4's land detector says so or has not been heard, or
    /// PX4 is disarmed (a disarmed multicopter is not flying).
    fn on_ground(&self) -> bool {
        self.landed.unwrap_or(true) || !self.armed
    }

    /// One setpoint period at `now` (`t_s` on the thread's clock).
    #[allow(clippy::too_many_arguments)]
    pub fn tick(
        &mut self,
        now: Instant,
        t_s: f64,
        shared: &Shared,
        control: &Control,
        t_flu_imu: &Isometry3<f64>,
        target: (u8, u8),
        send: Send,
    ) {
        // Asked once PX4 has been heard (before, nothing reaches it on `udpin`).
        if lock(&shared.autopilot).is_some() {
            for p in self.params.poll(t_s) {
                send(&messages::param_request_read(p, target));
            }
        }
        if control.take_follow_reenable() && !self.requester.reenable() {
            tracing::info!(
                "follow: nothing to re-enable (OFFBOARD requests are {:?})",
                self.requester.state()
            );
        }
        let Some(e) = *lock(&shared.latest) else {
            return;
        };
        let vision = shared.vision.get();
        if vision == VisionState::Lost {
            // A failsafe under way is still resent (nothing else is: no condition holds).
            if let Some(r) = self.requester.poll(t_s, &NO_CONDITIONS) {
                send_request(r, target, send);
            }
            // No setpoint without a pose: PX4's offboard-loss failsafe takes over.
            if !self.lost_logged {
                tracing::warn!(
                    "follow: the estimator is lost: setpoints stop (PX4's COM_OF_LOSS_T / \
                     COM_OBL_RC_ACT act)"
                );
                self.lost_logged = true;
            }
            self.withheld += 1;
            self.last_sp_at = None;
            return;
        }
        self.lost_logged = false;
        let t_w_flu = e.out.state.pose() * t_flu_imu.inverse();
        let fwd = t_w_flu.rotation * Vector3::x();
        let vehicle = (t_w_flu.translation.vector, fwd.y.atan2(fwd.x));
        let tracked = lock(&shared.target).state_at(e.out.t_ns).map(|(p, _)| p);
        self.track_times(tracked.is_some(), t_s);
        let dt = self
            .last_sp_at
            .map_or(0.0, |t| now.duration_since(t).as_secs_f64());
        self.last_sp_at = Some(now);
        let on_ground = self.on_ground();
        let sp = self.controller.step(dt, vehicle, tracked, on_ground);
        let (p_ned, yaw_ned) = setpoint_to_ned(&sp);
        let boot_ms = (monotonic_ns() / 1_000_000) as u32;
        if !send(&messages::position_target(boot_ms, &p_ned, yaw_ned, target)) {
            return;
        }
        Counters::add(&shared.counters.setpoints_sent, 1);
        self.requester.setpoint_sent(t_s);
        let lost_s = self.lost_since.map_or(0.0, |l| t_s - l);
        let request = if self.lost_since.is_some()
            && lost_s >= self.target_lost_failsafe_s
            && !self.lost_failsafe_started
        {
            self.lost_failsafe_started = true;
            self.requester
                .start_failsafe(t_s, "the target is lost", false)
        } else {
            None
        };
        let conditions = Conditions {
            vision_tracking: vision == VisionState::Tracking,
            target_tracked_s: self.tracked_since.map_or(0.0, |s| t_s - s),
            position_error_m: self
                .px4_position
                .filter(|(_, at)| t_s - at <= LOCAL_POSITION_MAX_AGE_S)
                .map(|(p, _)| (p - enu_to_ned(&vehicle.0)).norm()),
        };
        if let Some(r) = request.or_else(|| self.requester.poll(t_s, &conditions)) {
            send_request(r, target, send);
        }
    }

    fn track_times(&mut self, tracked: bool, t_s: f64) {
        if tracked {
            self.tracked_since.get_or_insert(t_s);
            self.lost_since = None;
            self.lost_failsafe_started = false;
        } else if self.tracked_since.take().is_some() {
            self.lost_since = Some(t_s);
        }
    }

    /// The stop: while PX4 flies OFFBOARD, the failsafe requested (unless one is under way) and
    /// waited for (its COMMAND_ACK and the mode in PX4's HEARTBEAT) up to `failsafe_wait_s`,
    /// resent as needed.
    pub fn stop(
        &mut self,
        start: Instant,
        reports: &Receiver<AutopilotReport>,
        target: (u8, u8),
        send: Send,
    ) {
        let t_s = start.elapsed().as_secs_f64();
        if let Some(r) = self
            .requester
            .start_failsafe(t_s, "the service stops", true)
        {
            send_request(r, target, send);
        }
        self.wait_failsafe(start, reports, target, send);
    }

    fn wait_failsafe(
        &mut self,
        start: Instant,
        reports: &Receiver<AutopilotReport>,
        target: (u8, u8),
        send: Send,
    ) {
        let until = Instant::now() + Duration::from_secs_f64(self.failsafe_wait_s);
        while matches!(
            self.requester.failsafe(),
            FailsafeState::Requested | FailsafeState::Acknowledged
        ) {
            let left = until.saturating_duration_since(Instant::now());
            if left.is_zero() {
                tracing::error!(
                    "stopping: the failsafe is {:?} after {} s, not confirmed by PX4",
                    self.requester.failsafe(),
                    self.failsafe_wait_s
                );
                return;
            }
            if let Ok(r) = reports.recv_timeout(left.min(Duration::from_millis(50))) {
                self.report(&r, start.elapsed().as_secs_f64());
            }
            if let Some(r) = self
                .requester
                .poll(start.elapsed().as_secs_f64(), &NO_CONDITIONS)
            {
                send_request(r, target, send);
            }
        }
    }

    /// What follow did so far.
    pub fn summary(&self) -> FollowReport {
        FollowReport {
            state: Some(self.requester.state()),
            failsafe: Some(self.requester.failsafe()),
            counts: self.requester.counts(),
            setpoints_withheld: self.withheld,
            px4_params: self.params.values().clone(),
            px4_param_warnings: self.params.warnings().to_vec(),
        }
    }
}

fn send_request(r: Request, target: (u8, u8), send: Send) {
    match r {
        Request::SetMode { mode, confirmation } => {
            tracing::info!("requesting {} (try {})", mode.name(), confirmation + 1);
            send(&messages::set_mode(mode, target, confirmation));
        }
        Request::Arm { confirmation } => {
            tracing::info!("requesting ARM (try {})", confirmation + 1);
            send(&messages::arm(true, target, confirmation));
        }
    }
}
