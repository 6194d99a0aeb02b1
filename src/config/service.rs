//! The service's config sections: `[source]` (the sensors of `rpeod run`) and `[service]`
//! (running under systemd), with the checks of their own keys. Checks that need another section
//! (a MAVLink IMU needs TIMESYNC) are made by `Config::validate`.

use std::path::PathBuf;

use serde::{Deserialize, Serialize};

/// Where `rpeod run` gets its camera frames (and, with `imu = "euroc"`, its IMU samples).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SourceKind {
    /// Replay of an EuRoC ASL folder at `speed` x wall-clock (the stand-in for live sensors).
    Euroc,
}

/// Where `rpeod run` gets its IMU samples.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ImuSourceKind {
    /// The replayed folder's `imu0`, on the recording's clock with its frames (the default).
    #[default]
    Euroc,
    /// PX4's `HIGHRES_IMU` on the `[mavlink]` link, mapped onto our clock through TIMESYNC; the
    /// frames are then live too (stamped on our clock as they are delivered).
    Mavlink,
}

/// `[source]`: the sensors of `rpeod run`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SourceConfig {
    /// The camera source (and the IMU's too with `imu = "euroc"`).
    pub kind: SourceKind,
    /// The ASL folder (with `mav0/`) replayed by `kind = "euroc"`; empty = none configured.
    pub path: PathBuf,
    /// Where the IMU comes from.
    pub imu: ImuSourceKind,
    /// With `imu = "mavlink"`: the CLOCK_MONOTONIC time (ns) at which the replay's first cam0
    /// frame is due; 0 = when the service starts. A simulated autopilot replaying the same
    /// sequence's IMU is given the same instant, so both sensors see one timeline.
    pub replay_start_mono_ns: i64,
    /// Replay speed relative to the recording (1.0 = real time); must be > 0 for a service.
    pub speed: f64,
    /// Frames waiting for the front end; when full the oldest is dropped (and counted).
    pub frame_queue: usize,
    /// IMU samples waiting for the estimator (never dropped; 4000 = 20 s at 200 Hz).
    pub imu_queue: usize,
    /// Replay the folder this many times back to back on continuous time (each loop shifted
    /// by the recording's span; 0 or 1 = once), for soak tests on a short periodic flight.
    pub loops: u32,
}

impl Default for SourceConfig {
    fn default() -> Self {
        SourceConfig {
            kind: SourceKind::Euroc,
            path: PathBuf::new(),
            imu: ImuSourceKind::Euroc,
            replay_start_mono_ns: 0,
            speed: 1.0,
            frame_queue: 4,
            imu_queue: 4000,
            loops: 1,
        }
    }
}

impl SourceConfig {
    /// The first key with a value the sensors cannot run with, and why.
    pub fn invalid(&self) -> Option<(&'static str, String)> {
        let bad = |key, msg: &str| Some((key, msg.to_string()));
        if !(self.speed.is_finite() && self.speed > 0.0) {
            return bad(
                "source.speed",
                "must be a positive number (1.0 = real time)",
            );
        }
        if self.frame_queue == 0 {
            return bad("source.frame_queue", "must be at least 1");
        }
        if self.imu_queue < 10 {
            return bad("source.imu_queue", "must be at least 10");
        }
        if self.replay_start_mono_ns < 0 {
            return bad(
                "source.replay_start_mono_ns",
                "must be >= 0 (a CLOCK_MONOTONIC time in ns; 0 = at start)",
            );
        }
        None
    }
}

/// `[service]`: running under systemd.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ServiceConfig {
    /// A `status` log line every this many seconds, s.
    pub status_interval_s: f64,
    /// The pipeline is healthy (systemd WATCHDOG=1 pings) while an estimate came within this, s.
    pub health_timeout_s: f64,
    /// Stop after this long, s (0 = run until SIGTERM/SIGINT or the source ends).
    pub duration_s: f64,
    /// The estimator: `vio` (the sliding-window VIO) or `ground-truth` (replays the sequence's
    /// ground truth, as a motion-capture feed would; for link tests, not odometry).
    pub odometry: OdometryKind,
}

/// `[service] odometry`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum OdometryKind {
    Vio,
    GroundTruth,
}

impl Default for ServiceConfig {
    fn default() -> Self {
        ServiceConfig {
            status_interval_s: 5.0,
            health_timeout_s: 2.0,
            duration_s: 0.0,
            odometry: OdometryKind::Vio,
        }
    }
}

impl ServiceConfig {
    /// The first key with a value the service cannot run with, and why.
    pub fn invalid(&self) -> Option<(&'static str, String)> {
        let bad = |key, msg: &str| Some((key, msg.to_string()));
        let pos = |x: f64| x.is_finite() && x > 0.0;
        if !pos(self.status_interval_s) {
            return bad(
                "service.status_interval_s",
                "must be a positive number of seconds",
            );
        }
        if !pos(self.health_timeout_s) {
            return bad(
                "service.health_timeout_s",
                "must be a positive number of seconds",
            );
        }
        if !(self.duration_s.is_finite() && self.duration_s >= 0.0) {
            return bad("service.duration_s", "must be >= 0 s (0 = no limit)");
        }
        None
    }
}
