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
    /// Live cameras (`cameras`: V4L2 URLs), with the IMU from PX4 (`imu = "mavlink"`).
    Camera,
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
    /// sequence's IMU is given the same instant, so both sensors see one timeline. With
    /// `gst:` cameras it is the pipelines' base time (running time 0) instead, for file
    /// pipelines playing a recording.
    pub replay_start_mono_ns: i64,
    /// Replay speed relative to the recording (1.0 = real time); must be > 0 for a service.
    pub speed: f64,
    /// Frames waiting for the front end; when full the oldest is dropped (and counted).
    pub frame_queue: usize,
    /// IMU samples waiting for the estimator (never dropped; 4000 = 20 s at 200 Hz).
    pub imu_queue: usize,
    /// With `kind = "camera"`: the camera URLs, cam0 first (`v4l2:/dev/videoN?...` or
    /// `gst:PIPELINE`, see `camera::url`); one device (mono, or stereo with `layout=sbs` / `format=Y8I`) or two.
    pub cameras: Vec<String>,
    /// Two devices' frames closer than this form a stereo pair, ns.
    pub stereo_tolerance_ns: i64,
    /// A camera without a frame for this long is closed and reopened, s.
    pub stall_timeout_s: f64,
    /// Reopening a lost camera backs off, doubling from 0.25 s up to this, s.
    pub reopen_max_s: f64,
    /// Replay the folder this many times back to back on continuous time (each loop shifted
    /// by the recording's span; 0 or 1 = once), for soak tests on a short periodic flight.
    pub loops: u32,
    /// The depth stream's URL (`v4l2:/dev/videoN?format=Z16`, a RealSense depth node); empty
    /// = none. Feeds the target localisation and `rpeod record`'s depth0/.
    pub depth: String,
    /// Metres per depth unit (RealSense: 0.001; D405: 0.0001).
    pub depth_scale: f64,
    /// `rpeod run`: a detection's cam0 frame takes the depth frame nearest in time if within
    /// this, ns; else it is not ranged (counted `unpaired`). Synchronised depth (a RealSense's
    /// IR + depth) pairs within 1 ms; 20 ms covers an unsynchronised 30 Hz depth camera.
    pub depth_tolerance_ns: i64,
    /// The depth camera's own calibration, an EuRoC camera `sensor.yaml` (intrinsics,
    /// resolution, `T_BS` in the body frame): a RealSense depth image is not registered to the
    /// IR camera. Empty = registered to cam0 (cam0's calibration).
    pub depth_calibration: PathBuf,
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
            cameras: Vec::new(),
            stereo_tolerance_ns: 1_000_000,
            stall_timeout_s: 2.0,
            reopen_max_s: 5.0,
            loops: 1,
            depth: String::new(),
            depth_scale: 0.001,
            depth_tolerance_ns: 20_000_000,
            depth_calibration: PathBuf::new(),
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
        for url in &self.cameras {
            if let Err(e) = crate::camera::CameraUrl::parse(url) {
                return Some(("source.cameras", e.to_string()));
            }
        }
        if self.cameras.len() > 2 {
            return bad(
                "source.cameras",
                "one camera (mono or one stereo device) or two (cam0, cam1)",
            );
        }
        if self.kind == SourceKind::Camera && self.cameras.is_empty() {
            return bad(
                "source.cameras",
                "kind = \"camera\" needs at least one URL (e.g. \"v4l2:/dev/video0\")",
            );
        }
        if self.stereo_tolerance_ns < 0 {
            return bad("source.stereo_tolerance_ns", "must be >= 0");
        }
        let pos = |x: f64| x.is_finite() && x > 0.0;
        if !pos(self.stall_timeout_s) {
            return bad(
                "source.stall_timeout_s",
                "must be a positive number of seconds",
            );
        }
        if !(self.reopen_max_s.is_finite() && self.reopen_max_s >= 0.25) {
            return bad("source.reopen_max_s", "must be >= 0.25 s");
        }
        if !self.depth.is_empty() {
            match crate::camera::CameraUrl::parse(&self.depth) {
                Err(e) => return Some(("source.depth", e.to_string())),
                Ok(u) if u.is_stereo() => {
                    return bad(
                        "source.depth",
                        "a depth stream is one image (no layout=sbs)",
                    );
                }
                Ok(_) => {}
            }
        }
        if self.depth_tolerance_ns < 0 {
            return bad("source.depth_tolerance_ns", "must be >= 0");
        }
        if !pos(self.depth_scale) {
            return bad(
                "source.depth_scale",
                "must be a positive number of m per unit (RealSense: 0.001)",
            );
        }
        None
    }

    /// The live-camera keys as the camera rig takes them.
    pub fn rig_options(&self) -> crate::camera::RigOptions {
        use std::time::Duration;
        crate::camera::RigOptions {
            stereo_tolerance_ns: self.stereo_tolerance_ns,
            stall_timeout: Duration::from_secs_f64(self.stall_timeout_s),
            reopen_min: Duration::from_millis(250),
            reopen_max: Duration::from_secs_f64(self.reopen_max_s),
        }
    }

    /// The parsed camera URLs (validated with the config).
    pub fn camera_urls(&self) -> Result<Vec<crate::camera::CameraUrl>, crate::camera::CameraError> {
        self.cameras
            .iter()
            .map(|u| crate::camera::CameraUrl::parse(u))
            .collect()
    }
}

/// `[service]`: running under systemd.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ServiceConfig {
    /// A `status` log line every this many seconds, s.
    pub status_interval_s: f64,
    /// The health limits, s: vision degraded / lost after the last camera-frame estimate, and
    /// the autopilot's silence (the watchdog follows the threads, not these).
    pub health_timeout_s: HealthTimeouts,
    /// Stop after this long, s (0 = run until SIGTERM/SIGINT or the source ends).
    pub duration_s: f64,
    /// The estimator: `vio` (the sliding-window VIO) or `ground-truth` (replays the sequence's
    /// ground truth, as a motion-capture feed would; for link tests, not odometry).
    pub odometry: OdometryKind,
}

/// `[service] health_timeout_s`: `{ degraded = 0.3, lost = 1.0, autopilot = 3.0 }`, s.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct HealthTimeouts {
    /// Degraded (IMU only: the ODOMETRY covariance grows, its quality drops) this long after
    /// the last camera-frame estimate.
    pub degraded: f64,
    /// Lost (ODOMETRY stops, so EKF2's and PX4's own failsafes act) this long after it.
    pub lost: f64,
    /// No autopilot HEARTBEAT for this long is reported as unhealthy (with a link).
    pub autopilot: f64,
}

impl Default for HealthTimeouts {
    fn default() -> Self {
        HealthTimeouts {
            degraded: 0.3,
            lost: 1.0,
            autopilot: 3.0,
        }
    }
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
            health_timeout_s: HealthTimeouts::default(),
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
        let h = &self.health_timeout_s;
        if !(pos(h.degraded) && pos(h.lost) && pos(h.autopilot)) {
            return bad(
                "service.health_timeout_s",
                "degraded, lost and autopilot must be positive numbers of seconds",
            );
        }
        if h.lost <= h.degraded {
            return bad(
                "service.health_timeout_s",
                "lost must be longer than degraded",
            );
        }
        if !(self.duration_s.is_finite() && self.duration_s >= 0.0) {
            return bad("service.duration_s", "must be >= 0 s (0 = no limit)");
        }
        None
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn invalid(f: impl FnOnce(&mut SourceConfig)) -> Option<&'static str> {
        let mut s = SourceConfig::default();
        f(&mut s);
        s.invalid().map(|(k, _)| k)
    }

    #[test]
    fn camera_keys_are_checked() {
        assert_eq!(invalid(|_| {}), None);
        assert_eq!(
            invalid(|s| s.kind = SourceKind::Camera),
            Some("source.cameras")
        );
        assert_eq!(
            invalid(|s| {
                s.kind = SourceKind::Camera;
                s.cameras = vec!["v4l2:/dev/video0?layout=sbs".into()];
            }),
            None
        );
        assert_eq!(
            invalid(|s| s.cameras = vec!["v4l2:/dev/video0?format=RGB3".into()]),
            Some("source.cameras")
        );
        assert_eq!(
            invalid(|s| s.cameras = vec!["v4l2:/dev/video0".into(); 3]),
            Some("source.cameras")
        );
        assert_eq!(
            invalid(|s| s.stereo_tolerance_ns = -1),
            Some("source.stereo_tolerance_ns")
        );
        assert_eq!(
            invalid(|s| s.stall_timeout_s = 0.0),
            Some("source.stall_timeout_s")
        );
        assert_eq!(
            invalid(|s| s.reopen_max_s = 0.1),
            Some("source.reopen_max_s")
        );
        let parsed: SourceConfig = toml::from_str(
            "kind = \"camera\"\ncameras = [\"v4l2:/dev/video0\", \"v4l2:/dev/video2\"]\nstereo_tolerance_ns = 500000\n",
        )
        .unwrap();
        assert_eq!(parsed.camera_urls().unwrap().len(), 2);
        assert_eq!(parsed.rig_options().stereo_tolerance_ns, 500_000);
        assert!(toml::from_str::<SourceConfig>("camera = \"v4l2:/dev/video0\"\n").is_err());
        assert_eq!(
            invalid(|s| s.depth_tolerance_ns = -1),
            Some("source.depth_tolerance_ns")
        );
    }
}
