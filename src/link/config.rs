//! The link's config sections: `[mavlink]` (the connection to the flight controller) and
//! `[follow]` (flying after the target). Each section checks its own keys here; checks that
//! need another section (the IMU source) are made by `Config::validate`.

use serde::{Deserialize, Serialize};

/// `[mavlink]`: the link to the flight controller.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MavlinkConfig {
    /// `udpin:HOST:PORT` (listen; replies go to the autopilot's address), `udpout:HOST:PORT` or
    /// `serial:DEVICE:BAUD`; empty disables the link.
    pub url: String,
    /// The vehicle's system id: ours too (a companion computer shares the vehicle's id).
    pub system_id: u8,
    /// Our component id (197 = MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY).
    pub component_id: u8,
    /// The autopilot's system id; 0: the link locks onto the first autopilot HEARTBEAT
    /// (not a ground station, not MAV_AUTOPILOT_INVALID). Otherwise only
    /// (`autopilot_system_id`, `autopilot_component_id`) is listened to.
    pub autopilot_system_id: u8,
    /// The autopilot's component id, target of commands and setpoints.
    pub autopilot_component_id: u8,
    /// A MAVLink 2 signing key file (32 raw bytes or 64 hex digits); empty: no signing.
    pub signing_key: String,
    /// Our signing link id (per the spec, one per link of a system).
    pub signing_link_id: u8,
    /// With a key: refuse unsigned frames (and replays, always refused once signed).
    pub signing_required: bool,
    /// Where the signing timestamp is kept across restarts; empty: `$STATE_DIRECTORY` (set
    /// by the unit's `StateDirectory=`), else /var/lib/rpeod.
    pub signing_state_dir: String,
    /// HEARTBEAT rate, Hz.
    pub heartbeat_hz: f64,
    /// While vision is degraded ODOMETRY carries IMU-propagated states thinned to this rate,
    /// Hz (otherwise camera-frame states only: `service::ev_stream`).
    pub odometry_max_hz: f64,
    /// Our TIMESYNC requests per second, Hz (0 = never ask, only answer).
    pub timesync_hz: f64,
    /// `T_flu_imu`: the vehicle body (x forward, y left, z up) from the estimator's IMU frame,
    /// row-major 4x4. Unset: EuRoC's and the simulator's IMU (x up, y right, z forward) with
    /// `source.imu = "euroc"`, the identity with `"mavlink"` (PX4's IMU arrives in its FRD body
    /// frame, which ingest turns into FLU, so the estimator's body already is the FLU body).
    pub t_flu_imu: Option<[f64; 16]>,
    /// HIGHRES_IMU rate asked of the autopilot (MAV_CMD_SET_MESSAGE_INTERVAL) when
    /// `source.imu = "mavlink"`, Hz.
    pub highres_imu_hz: f64,
}

/// `T_flu_imu` of EuRoC's (and the simulator's) IMU: x up, y right, z forward.
pub const EUROC_T_FLU_IMU: [f64; 16] = [
    0.0, 0.0, 1.0, 0.0, 0.0, -1.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0,
];

/// The identity, as a row-major 4x4: the mounting of an IMU that already is the FLU body.
pub const IDENTITY_4X4: [f64; 16] = [
    1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0,
];

impl Default for MavlinkConfig {
    fn default() -> Self {
        MavlinkConfig {
            url: String::new(),
            system_id: 1,
            component_id: 197,
            autopilot_system_id: 0,
            autopilot_component_id: 1,
            signing_key: String::new(),
            signing_link_id: 0,
            signing_required: true,
            signing_state_dir: String::new(),
            heartbeat_hz: 1.0,
            odometry_max_hz: 50.0,
            timesync_hz: 1.0,
            t_flu_imu: None,
            highres_imu_hz: 200.0,
        }
    }
}

impl MavlinkConfig {
    /// The link options of this section: our ids, the autopilot's, signing.
    pub fn link_options(&self) -> super::LinkOptions {
        let signing = (!self.signing_key.is_empty()).then(|| super::SigningOptions {
            key_file: self.signing_key.clone().into(),
            link_id: self.signing_link_id,
            required: self.signing_required,
            state_dir: self.state_dir(),
        });
        super::LinkOptions {
            system_id: self.system_id,
            component_id: self.component_id,
            autopilot: (self.autopilot_system_id != 0)
                .then_some((self.autopilot_system_id, self.autopilot_component_id)),
            signing,
        }
    }

    /// `signing_state_dir`, else systemd's `$STATE_DIRECTORY` (its first entry), else
    /// /var/lib/rpeod.
    fn state_dir(&self) -> std::path::PathBuf {
        if !self.signing_state_dir.is_empty() {
            return self.signing_state_dir.clone().into();
        }
        std::env::var("STATE_DIRECTORY")
            .ok()
            .and_then(|v| {
                v.split(':')
                    .next()
                    .filter(|s| !s.is_empty())
                    .map(Into::into)
            })
            .unwrap_or_else(|| "/var/lib/rpeod".into())
    }

    /// The first key with a value the link cannot work with, and why.
    pub fn invalid(&self) -> Option<(&'static str, String)> {
        let bad = |key, msg: &str| Some((key, msg.to_string()));
        if !self.url.is_empty() {
            if let Err(e) = super::LinkUrl::parse(&self.url) {
                return bad("mavlink.url", &e.to_string());
            }
        }
        if self.system_id == 0 || self.component_id == 0 {
            return bad(
                "mavlink.system_id",
                "and mavlink.component_id must be 1..=255",
            );
        }
        if self.autopilot_component_id == 0 {
            return bad("mavlink.autopilot_component_id", "must be 1..=255");
        }
        if !(self.heartbeat_hz.is_finite() && self.heartbeat_hz > 0.0 && self.heartbeat_hz <= 10.0)
        {
            return bad("mavlink.heartbeat_hz", "must be in (0, 10] Hz");
        }
        let odometry = self.odometry_max_hz;
        if !(odometry.is_finite() && (5.0..=50.0).contains(&odometry)) {
            return bad(
                "mavlink.odometry_max_hz",
                "must be in [5, 50] Hz (EKF2 stops fusing below 5 Hz; 50 Hz keeps its minimum EV interval)",
            );
        }
        if !(self.timesync_hz.is_finite() && (0.0..=10.0).contains(&self.timesync_hz)) {
            return bad("mavlink.timesync_hz", "must be in [0, 10] Hz");
        }
        if let Some(m) = &self.t_flu_imu {
            if let Err(e) = crate::calib::isometry_from_row_major(m) {
                return bad(
                    "mavlink.t_flu_imu",
                    &format!("is not a rigid transform: {e}"),
                );
            }
        }
        let highres = self.highres_imu_hz;
        if !(highres.is_finite() && highres > 0.0 && highres <= 1000.0) {
            return bad("mavlink.highres_imu_hz", "must be in (0, 1000] Hz");
        }
        None
    }
}

/// `[follow]`: flying after the tracked target with PX4 OFFBOARD setpoints.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FollowConfig {
    /// Stream SET_POSITION_TARGET_LOCAL_NED setpoints (needs `target.model`).
    pub enabled: bool,
    /// Horizontal distance kept from the target, m.
    pub standoff_m: f64,
    /// Height of the setpoint above the target's centre, m.
    pub height_m: f64,
    /// Fastest the setpoint moves, m/s.
    pub max_speed_mps: f64,
    /// Setpoint stream rate, Hz (PX4 leaves OFFBOARD below 2 Hz).
    pub setpoint_hz: f64,
    /// Geofence box in the world frame (z up), minimum corner [x, y, z], m.
    pub geofence_min: [f64; 3],
    /// Geofence box maximum corner [x, y, z], m.
    pub geofence_max: [f64; 3],
    /// Ask PX4 to switch to OFFBOARD (MAV_CMD_DO_SET_MODE) once setpoints have streamed.
    pub request_offboard: bool,
    /// Ask PX4 to arm (MAV_CMD_COMPONENT_ARM_DISARM) after OFFBOARD is acknowledged.
    pub request_arm: bool,
    /// Setpoints stream at least this long before any request, s (>= 1).
    pub stream_before_request_s: f64,
    /// A command without COMMAND_ACK after this long is sent again, s.
    pub ack_timeout_s: f64,
    /// The target must have been tracked without a break this long before OFFBOARD (or ARM)
    /// is requested, s.
    pub track_before_request_s: f64,
    /// On the ground (PX4's land detector), the setpoint holds the vehicle where it is unless
    /// this is > 0: then, with a tracked target, it is this far above the take-off point, m.
    /// 0: the vehicle is never commanded up from the ground.
    pub takeoff_height_m: f64,
    /// What is asked of PX4 when the target stays lost `target_lost_failsafe_s` and when the
    /// service stops while it flies OFFBOARD: "loiter" (AUTO.LOITER), "land" (AUTO.LAND) or
    /// "hold" (our setpoint holds where the target was lost; on a stop, when nothing can be
    /// streamed any more, AUTO.LOITER).
    pub failsafe: FailsafeAction,
    /// The target lost this long (after the track's own `target.lost_after_s`) triggers the
    /// failsafe, s.
    pub target_lost_failsafe_s: f64,
    /// On a stop, how long to wait for the failsafe's COMMAND_ACK and PX4's mode change, s.
    pub failsafe_wait_s: f64,
    /// OFFBOARD is refused while PX4's LOCAL_POSITION_NED is farther than this from the
    /// position we send (EKF2 not on our frame yet), m.
    pub max_position_disagreement_m: f64,
}

/// `[follow] failsafe`: what PX4 is asked to do when following must end.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum FailsafeAction {
    /// PX4's AUTO.LOITER ("Hold": PX4 holds position on its own estimate).
    Loiter,
    /// PX4's AUTO.LAND.
    Land,
    /// Keep streaming a setpoint at the current position (AUTO.LOITER on a stop).
    Hold,
}

impl Default for FollowConfig {
    fn default() -> Self {
        FollowConfig {
            enabled: false,
            standoff_m: 2.5,
            height_m: 1.0,
            max_speed_mps: 2.0,
            setpoint_hz: 20.0,
            geofence_min: [-10.0, -10.0, 0.3],
            geofence_max: [10.0, 10.0, 5.0],
            request_offboard: false,
            request_arm: false,
            stream_before_request_s: 1.0,
            ack_timeout_s: 1.0,
            track_before_request_s: 2.0,
            takeoff_height_m: 0.0,
            failsafe: FailsafeAction::Loiter,
            target_lost_failsafe_s: 2.0,
            failsafe_wait_s: 2.0,
            max_position_disagreement_m: 0.5,
        }
    }
}

impl FollowConfig {
    /// The first key with a value the follower cannot work with, and why.
    pub fn invalid(&self) -> Option<(&'static str, String)> {
        let bad = |key, msg: &str| Some((key, msg.to_string()));
        let pos = |x: f64| x.is_finite() && x > 0.0;
        if !pos(self.standoff_m) {
            return bad("follow.standoff_m", "must be a positive distance in m");
        }
        if !self.height_m.is_finite() {
            return bad("follow.height_m", "must be a finite height in m");
        }
        if !pos(self.max_speed_mps) {
            return bad("follow.max_speed_mps", "must be a positive speed in m/s");
        }
        if !(self.setpoint_hz.is_finite() && (10.0..=100.0).contains(&self.setpoint_hz)) {
            return bad("follow.setpoint_hz", "must be in [10, 100] Hz");
        }
        let (lo, hi) = (self.geofence_min, self.geofence_max);
        if !(0..3).all(|i| lo[i].is_finite() && hi[i].is_finite() && lo[i] < hi[i]) {
            return bad(
                "follow.geofence_min",
                "must be finite and below follow.geofence_max on every axis",
            );
        }
        let stream = self.stream_before_request_s;
        if !(stream.is_finite() && stream >= 1.0) {
            return bad("follow.stream_before_request_s", "must be at least 1 s");
        }
        if !pos(self.ack_timeout_s) {
            return bad(
                "follow.ack_timeout_s",
                "must be a positive number of seconds",
            );
        }
        let nonneg = |x: f64| x.is_finite() && x >= 0.0;
        if !nonneg(self.track_before_request_s) {
            return bad("follow.track_before_request_s", "must be >= 0 s");
        }
        if !(nonneg(self.takeoff_height_m) && self.takeoff_height_m <= self.geofence_max[2]) {
            return bad(
                "follow.takeoff_height_m",
                "must be >= 0 m (0 = never climb from the ground) and within follow.geofence_max",
            );
        }
        if !nonneg(self.target_lost_failsafe_s) {
            return bad("follow.target_lost_failsafe_s", "must be >= 0 s");
        }
        if !pos(self.failsafe_wait_s) || self.failsafe_wait_s > 10.0 {
            return bad("follow.failsafe_wait_s", "must be in (0, 10] s");
        }
        if !pos(self.max_position_disagreement_m) {
            return bad(
                "follow.max_position_disagreement_m",
                "must be a positive distance in m",
            );
        }
        if self.request_arm && !self.request_offboard {
            return bad(
                "follow.request_arm",
                "needs follow.request_offboard (arming is only asked for in OFFBOARD)",
            );
        }
        None
    }
}
