//! The typed configuration (`config.toml`). Every key has a default that works, so a missing file
//! or section is fine, but an unknown key is an error: a typo must not silently fall back to a
//! default on a flying vehicle.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::eval::{AlignMode, RpeUnit};

/// Why a configuration was refused.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("{}: {err}", path.display())]
    Io { path: PathBuf, err: std::io::Error },
    #[error("{}: {msg}", path.display())]
    Parse { path: PathBuf, msg: String },
    #[error("{}: `{key}` {msg}", path.display())]
    Invalid {
        path: PathBuf,
        key: &'static str,
        msg: String,
    },
}

#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Config {
    pub log: LogConfig,
    pub dataset: DatasetConfig,
    pub player: PlayerConfig,
    pub frontend: FrontendConfig,
    pub estimator: crate::estimator::EstimatorParams,
    pub eval: EvalConfig,
    pub source: SourceConfig,
    pub mavlink: MavlinkConfig,
    pub follow: FollowConfig,
    pub target: TargetConfig,
    pub service: ServiceConfig,
}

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
        }
    }
}

/// `[mavlink]`: the link to the flight controller.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MavlinkConfig {
    /// `udpin:HOST:PORT` (listen; replies go to the last sender), `udpout:HOST:PORT` or
    /// `serial:DEVICE:BAUD`; empty disables the link.
    pub url: String,
    /// The vehicle's system id: ours too (a companion computer shares the vehicle's id).
    pub system_id: u8,
    /// Our component id (197 = MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY).
    pub component_id: u8,
    /// The autopilot's component id, target of commands and setpoints.
    pub autopilot_component_id: u8,
    /// HEARTBEAT rate, Hz.
    pub heartbeat_hz: f64,
    /// IMU-rate ODOMETRY is thinned to this rate, Hz; every frame estimate is sent as well.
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

/// The identity, as a row-major 4x4.
const IDENTITY_4X4: [f64; 16] = [
    1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0,
];

impl Default for MavlinkConfig {
    fn default() -> Self {
        MavlinkConfig {
            url: String::new(),
            system_id: 1,
            component_id: 197,
            autopilot_component_id: 1,
            heartbeat_hz: 1.0,
            odometry_max_hz: 50.0,
            timesync_hz: 1.0,
            t_flu_imu: None,
            highres_imu_hz: 200.0,
        }
    }
}

impl MavlinkConfig {
    /// The mounting `T_flu_imu` for IMU samples from `imu` (validated by [`Config::load`]).
    pub fn mounting(
        &self,
        imu: ImuSourceKind,
    ) -> Result<nalgebra::Isometry3<f64>, crate::calib::RigidError> {
        let m = self.t_flu_imu.unwrap_or(match imu {
            ImuSourceKind::Euroc => EUROC_T_FLU_IMU,
            ImuSourceKind::Mavlink => IDENTITY_4X4,
        });
        crate::calib::isometry_from_row_major(&m)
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
        }
    }
}

/// `[target]`: detection, localisation and tracking of the target.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TargetConfig {
    /// YOLOv5 ONNX model; empty = no detector (odometry only).
    pub model: PathBuf,
    /// Class index followed (0 = COCO person).
    pub class: usize,
    /// Lowest detection score used.
    pub min_score: f32,
    /// Detector worker threads (0: all cores).
    pub detector_threads: usize,
    /// Side of the central box region whose valid depth pixels give the range, as a fraction of
    /// the box (0 < f <= 1).
    pub depth_window: f64,
    /// Depth pixels outside [min_depth_m, max_depth_m] are invalid, m.
    pub min_depth_m: f64,
    pub max_depth_m: f64,
    /// Standard deviation of one localised position, m.
    pub measurement_sigma_m: f64,
    /// White acceleration noise of the constant-velocity model, m/s^2 (per sqrt(s)).
    pub accel_noise: f64,
    /// Measurements farther than this many standard deviations (Mahalanobis) are rejected.
    pub gate_sigma: f64,
    /// The track is lost when not updated for this long, s.
    pub lost_after_s: f64,
}

impl Default for TargetConfig {
    fn default() -> Self {
        TargetConfig {
            model: PathBuf::new(),
            class: 0,
            min_score: 0.4,
            detector_threads: 0,
            depth_window: 0.3,
            min_depth_m: 0.2,
            max_depth_m: 30.0,
            measurement_sigma_m: 0.2,
            accel_noise: 1.0,
            gate_sigma: 4.0,
            lost_after_s: 1.5,
        }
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

/// Which implementation runs a GPU-capable stage.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Backend {
    Cpu,
    Gpu,
    /// The GPU when one is usable, else the CPU.
    Auto,
}

/// `[frontend]`: Shi-Tomasi + pyramidal KLT (defaults are VINS-Fusion's tracker settings).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FrontendConfig {
    /// Where the front end runs: `cpu`, `gpu` (wgpu: pyramids, corner response + NMS, KLT) or
    /// `auto` (GPU when an adapter opens).
    pub backend: Backend,
    /// Features kept per camera.
    pub max_features: usize,
    /// Minimum distance between features, pixels.
    pub min_distance_px: f32,
    /// Shi-Tomasi quality level relative to the strongest corner.
    pub quality_level: f32,
    /// Grid (columns, rows) over which new corners are balanced.
    pub grid: [usize; 2],
    /// KLT window side, pixels (odd, 3..=31).
    pub window_px: usize,
    /// Pyramid levels above full resolution.
    pub pyramid_levels: usize,
    /// KLT iterations per level.
    pub max_iterations: usize,
    /// KLT convergence threshold, pixels.
    pub epsilon_px: f32,
    /// Forward-backward check threshold, pixels.
    pub fb_threshold_px: f32,
    /// RANSAC threshold (Sampson distance), pixels; 0 disables RANSAC.
    pub ransac_threshold_px: f64,
    /// RANSAC samples at most (it stops once an all-inlier sample is 99.9 % certain).
    pub ransac_iterations: usize,
    /// Stereo matches farther from their epipolar line are rejected, pixels.
    pub epipolar_threshold_px: f64,
    /// Match features into cam1.
    pub stereo: bool,
    /// Drift correction: tracks are refined against each feature's anchor patch (affine);
    /// a correction larger than this renews the anchor, pixels; 0 disables it.
    pub anchor_max_px: f32,
}

impl Default for FrontendConfig {
    fn default() -> Self {
        FrontendConfig {
            backend: Backend::Cpu,
            max_features: 150,
            min_distance_px: 30.0,
            quality_level: 0.01,
            grid: [8, 5],
            window_px: 21,
            pyramid_levels: 3,
            max_iterations: 30,
            epsilon_px: 0.01,
            fb_threshold_px: 0.5,
            ransac_threshold_px: 1.0,
            ransac_iterations: 100,
            epipolar_threshold_px: 2.0,
            anchor_max_px: 1.0,
            stereo: true,
        }
    }
}

impl FrontendConfig {
    /// The tracker's parameters.
    pub fn tracker_params(&self) -> crate::frontend::TrackerParams {
        use crate::frontend::{klt::KltParams, shi_tomasi::DetectParams};
        crate::frontend::TrackerParams {
            max_features: self.max_features,
            detect: DetectParams {
                quality_level: self.quality_level,
                min_distance: self.min_distance_px,
                grid: (self.grid[0], self.grid[1]),
                ..DetectParams::default()
            },
            klt: KltParams {
                window: self.window_px,
                levels: self.pyramid_levels,
                max_iterations: self.max_iterations,
                epsilon: self.epsilon_px,
                ..KltParams::default()
            },
            fb_threshold_px: self.fb_threshold_px,
            ransac_threshold_px: self.ransac_threshold_px,
            ransac_iterations: self.ransac_iterations,
            epipolar_threshold_px: self.epipolar_threshold_px,
            stereo: self.stereo,
            anchor_max_px: self.anchor_max_px,
        }
    }
}

/// `[log]`
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LogConfig {
    /// A tracing filter: `error`, `warn`, `info`, `debug`, `trace`, or per-module directives.
    /// `RUST_LOG` overrides it.
    pub level: String,
}

/// `[dataset]`
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DatasetConfig {
    /// cam0 and cam1 frames closer than this form a stereo pair, nanoseconds.
    pub stereo_max_dt_ns: i64,
    /// IMU rows with NaN or infinite values: `false` fails with file and line, `true` skips them
    /// with one warning.
    pub skip_invalid_imu: bool,
}

/// `[player]`
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PlayerConfig {
    /// Replay speed relative to the recording (1.0 = real time); 0 = as fast as possible.
    pub speed: f64,
}

/// `[eval]`
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EvalConfig {
    /// Alignment before measuring: `none`, `se3`, `sim3` or `posyaw`.
    pub align: AlignMode,
    /// Maximum timestamp difference of an estimate/ground-truth pair, seconds.
    pub max_diff_s: f64,
    /// Added to the estimate's timestamps before association, seconds.
    pub offset_s: f64,
    /// RPE delta (in `rpe_unit`); 0 disables RPE.
    pub rpe_delta: f64,
    /// `frames` (matched poses) or `m` (distance travelled).
    pub rpe_unit: RpeUnit,
    /// With `rpe_unit = "m"`: measure the distance along the ground truth instead of the
    /// estimate (evo's `--pairs_from_reference`).
    pub rpe_pairs_from_reference: bool,
}

impl Default for LogConfig {
    fn default() -> Self {
        LogConfig {
            level: "info".into(),
        }
    }
}

impl Default for DatasetConfig {
    fn default() -> Self {
        DatasetConfig {
            stereo_max_dt_ns: 1_000_000,
            skip_invalid_imu: false,
        }
    }
}

impl Default for PlayerConfig {
    fn default() -> Self {
        PlayerConfig { speed: 0.0 }
    }
}

impl Default for EvalConfig {
    fn default() -> Self {
        EvalConfig {
            align: AlignMode::Se3,
            max_diff_s: 0.01,
            offset_s: 0.0,
            rpe_delta: 1.0,
            rpe_unit: RpeUnit::Frames,
            rpe_pairs_from_reference: false,
        }
    }
}

impl Config {
    /// Loads and validates a config file.
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|err| ConfigError::Io {
            path: path.to_path_buf(),
            err,
        })?;
        Self::parse(path, &text)
    }

    /// Parses and validates config text (`path` labels errors).
    pub fn parse(path: &Path, text: &str) -> Result<Self, ConfigError> {
        let cfg: Config = toml::from_str(text).map_err(|e| ConfigError::Parse {
            path: path.to_path_buf(),
            msg: e.to_string().trim_end().to_string(),
        })?;
        cfg.validate(path)?;
        Ok(cfg)
    }

    pub fn validate(&self, path: &Path) -> Result<(), ConfigError> {
        let bad = |key, msg: &str| {
            Err(ConfigError::Invalid {
                path: path.to_path_buf(),
                key,
                msg: msg.to_string(),
            })
        };
        if self.dataset.stereo_max_dt_ns < 0 {
            return bad("dataset.stereo_max_dt_ns", "must be >= 0");
        }
        if !(self.player.speed.is_finite() && self.player.speed >= 0.0) {
            return bad(
                "player.speed",
                "must be a finite number >= 0 (0 = as fast as possible)",
            );
        }
        if !(self.eval.max_diff_s.is_finite() && self.eval.max_diff_s > 0.0) {
            return bad("eval.max_diff_s", "must be a positive number of seconds");
        }
        if !self.eval.offset_s.is_finite() {
            return bad("eval.offset_s", "must be a finite number of seconds");
        }
        if !(self.eval.rpe_delta.is_finite() && self.eval.rpe_delta >= 0.0) {
            return bad("eval.rpe_delta", "must be >= 0 (0 disables RPE)");
        }
        let f = &self.frontend;
        if f.window_px < 3 || f.window_px > crate::frontend::klt::MAX_WINDOW || f.window_px % 2 == 0
        {
            return bad("frontend.window_px", "must be odd, between 3 and 31");
        }
        if f.pyramid_levels > 6 {
            return bad("frontend.pyramid_levels", "must be at most 6");
        }
        if f.max_features == 0 || f.max_iterations == 0 {
            return bad(
                "frontend.max_features",
                "and frontend.max_iterations must be positive",
            );
        }
        if !(f.quality_level > 0.0 && f.quality_level < 1.0) {
            return bad("frontend.quality_level", "must be in (0, 1)");
        }
        if f.grid[0] == 0 || f.grid[1] == 0 {
            return bad("frontend.grid", "needs positive [columns, rows]");
        }
        if !(f.min_distance_px >= 0.0 && f.epsilon_px > 0.0 && f.fb_threshold_px > 0.0) {
            return bad(
                "frontend.min_distance_px",
                "epsilon_px and fb_threshold_px must be positive",
            );
        }
        if !(f.ransac_threshold_px >= 0.0 && f.epipolar_threshold_px > 0.0) {
            return bad(
                "frontend.ransac_threshold_px",
                "must be >= 0 and epipolar_threshold_px > 0",
            );
        }
        if !(f.anchor_max_px.is_finite() && f.anchor_max_px >= 0.0) {
            return bad(
                "frontend.anchor_max_px",
                "must be >= 0 (0 disables drift correction)",
            );
        }
        if let Some((key, msg)) = self.estimator.invalid() {
            return bad(key, msg);
        }
        self.validate_service(path)?;
        if tracing_subscriber::EnvFilter::try_new(&self.log.level).is_err() {
            return bad("log.level", "is not a valid filter (try `info` or `debug`)");
        }
        Ok(())
    }

    /// `[source]`, `[mavlink]`, `[follow]`, `[target]`, `[service]`.
    fn validate_service(&self, path: &Path) -> Result<(), ConfigError> {
        let bad = |key, msg: &str| {
            Err(ConfigError::Invalid {
                path: path.to_path_buf(),
                key,
                msg: msg.to_string(),
            })
        };
        let pos = |x: f64| x.is_finite() && x > 0.0;
        let s = &self.source;
        if !pos(s.speed) {
            return bad(
                "source.speed",
                "must be a positive number (1.0 = real time)",
            );
        }
        if s.frame_queue == 0 {
            return bad("source.frame_queue", "must be at least 1");
        }
        if s.imu_queue < 10 {
            return bad("source.imu_queue", "must be at least 10");
        }
        let m = &self.mavlink;
        if !m.url.is_empty() {
            if let Err(e) = crate::link::LinkUrl::parse(&m.url) {
                return bad("mavlink.url", &e.to_string());
            }
        }
        if m.system_id == 0 || m.component_id == 0 {
            return bad(
                "mavlink.system_id",
                "and mavlink.component_id must be 1..=255",
            );
        }
        if !(pos(m.heartbeat_hz) && m.heartbeat_hz <= 10.0) {
            return bad("mavlink.heartbeat_hz", "must be in (0, 10] Hz");
        }
        if !(m.odometry_max_hz.is_finite() && (30.0..=1000.0).contains(&m.odometry_max_hz)) {
            return bad(
                "mavlink.odometry_max_hz",
                "must be in [30, 1000] Hz (EKF2 wants >= 30 Hz)",
            );
        }
        if !(m.timesync_hz.is_finite() && (0.0..=10.0).contains(&m.timesync_hz)) {
            return bad("mavlink.timesync_hz", "must be in [0, 10] Hz");
        }
        match m.mounting(s.imu) {
            Err(e) => {
                return bad(
                    "mavlink.t_flu_imu",
                    &format!("is not a rigid transform: {e}"),
                );
            }
            Ok(t) if s.imu == ImuSourceKind::Mavlink && !is_identity(&t) => {
                return bad(
                    "mavlink.t_flu_imu",
                    "must be the identity (or unset) with source.imu = \"mavlink\": PX4's IMU is \
                     turned from FRD into the FLU body at ingest, so the estimator's body is FLU",
                );
            }
            Ok(_) => {}
        }
        if s.imu == ImuSourceKind::Mavlink && m.timesync_hz <= 0.0 {
            return bad(
                "mavlink.timesync_hz",
                "must be > 0 with source.imu = \"mavlink\": HIGHRES_IMU is put on our clock with the TIMESYNC offset",
            );
        }
        if !(m.highres_imu_hz.is_finite() && m.highres_imu_hz > 0.0 && m.highres_imu_hz <= 1000.0) {
            return bad("mavlink.highres_imu_hz", "must be in (0, 1000] Hz");
        }
        if s.replay_start_mono_ns < 0 {
            return bad(
                "source.replay_start_mono_ns",
                "must be >= 0 (a CLOCK_MONOTONIC time in ns; 0 = at start)",
            );
        }
        let f = &self.follow;
        if !pos(f.standoff_m) {
            return bad("follow.standoff_m", "must be a positive distance in m");
        }
        if !f.height_m.is_finite() {
            return bad("follow.height_m", "must be a finite height in m");
        }
        if !pos(f.max_speed_mps) {
            return bad("follow.max_speed_mps", "must be a positive speed in m/s");
        }
        if !(f.setpoint_hz.is_finite() && (10.0..=100.0).contains(&f.setpoint_hz)) {
            return bad("follow.setpoint_hz", "must be in [10, 100] Hz");
        }
        if !(0..3).all(|i| {
            f.geofence_min[i].is_finite()
                && f.geofence_max[i].is_finite()
                && f.geofence_min[i] < f.geofence_max[i]
        }) {
            return bad(
                "follow.geofence_min",
                "must be finite and below follow.geofence_max on every axis",
            );
        }
        if !(f.stream_before_request_s.is_finite() && f.stream_before_request_s >= 1.0) {
            return bad("follow.stream_before_request_s", "must be at least 1 s");
        }
        if !pos(f.ack_timeout_s) {
            return bad(
                "follow.ack_timeout_s",
                "must be a positive number of seconds",
            );
        }
        if f.request_arm && !f.request_offboard {
            return bad(
                "follow.request_arm",
                "needs follow.request_offboard (arming is only asked for in OFFBOARD)",
            );
        }
        let t = &self.target;
        if !(0.0..=1.0).contains(&t.min_score) {
            return bad("target.min_score", "must be within [0, 1]");
        }
        if !(t.depth_window > 0.0 && t.depth_window <= 1.0) {
            return bad("target.depth_window", "must be in (0, 1]");
        }
        if !(t.min_depth_m >= 0.0 && pos(t.max_depth_m) && t.min_depth_m < t.max_depth_m) {
            return bad(
                "target.min_depth_m",
                "must be >= 0 and below target.max_depth_m",
            );
        }
        if !pos(t.measurement_sigma_m) {
            return bad(
                "target.measurement_sigma_m",
                "must be a positive distance in m",
            );
        }
        if !pos(t.accel_noise) {
            return bad("target.accel_noise", "must be positive");
        }
        if !pos(t.gate_sigma) {
            return bad("target.gate_sigma", "must be positive");
        }
        if !pos(t.lost_after_s) {
            return bad(
                "target.lost_after_s",
                "must be a positive number of seconds",
            );
        }
        let v = &self.service;
        if !pos(v.status_interval_s) {
            return bad(
                "service.status_interval_s",
                "must be a positive number of seconds",
            );
        }
        if !pos(v.health_timeout_s) {
            return bad(
                "service.health_timeout_s",
                "must be a positive number of seconds",
            );
        }
        if !(v.duration_s.is_finite() && v.duration_s >= 0.0) {
            return bad("service.duration_s", "must be >= 0 s (0 = no limit)");
        }
        Ok(())
    }

    /// The mounting `T_flu_imu` for the configured IMU source.
    pub fn mounting(&self) -> Result<nalgebra::Isometry3<f64>, crate::calib::RigidError> {
        self.mavlink.mounting(self.source.imu)
    }

    /// Reader options taken from `[dataset]`.
    pub fn read_options(&self) -> crate::dataset::ReadOptions {
        crate::dataset::ReadOptions {
            stereo_max_dt_ns: self.dataset.stereo_max_dt_ns,
            skip_invalid_imu: self.dataset.skip_invalid_imu,
        }
    }
}

/// Whether a rigid transform is the identity (to 1e-9).
fn is_identity(t: &nalgebra::Isometry3<f64>) -> bool {
    t.translation.vector.norm() < 1e-9 && t.rotation.angle() < 1e-9
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shipped_config_equals_the_defaults() {
        let path = Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/config.toml"));
        assert_eq!(Config::load(path).unwrap(), Config::default());
    }

    #[test]
    fn unknown_keys_and_bad_values_name_the_key_and_file() {
        let p = Path::new("my.toml");
        let e = Config::parse(p, "[eval]\nmax_dif_s = 0.02\n")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("my.toml") && e.contains("max_dif_s") && e.contains("line 2"),
            "{e}"
        );
        let e = Config::parse(p, "[evaluation]\n").unwrap_err().to_string();
        assert!(e.contains("evaluation"), "{e}");
        let e = Config::parse(p, "[player]\nspeed = -1.0\n")
            .unwrap_err()
            .to_string();
        assert!(e.contains("player.speed"), "{e}");
        let e = Config::parse(p, "[eval]\nalign = \"affine\"\n")
            .unwrap_err()
            .to_string();
        assert!(e.contains("affine"), "{e}");
        // 0 switches the solve's clock off; a negative budget is a mistake.
        let e = Config::parse(p, "[estimator]\nmax_solve_ms = -1.0\n")
            .unwrap_err()
            .to_string();
        assert!(e.contains("estimator.max_solve_ms"), "{e}");
        let c = Config::parse(p, "[estimator]\nmax_solve_ms = 0.0\n").unwrap();
        assert_eq!(c.estimator.max_solve_ms, 0.0);
        assert_eq!(Config::parse(p, "").unwrap(), Config::default());
    }

    #[test]
    fn service_tables_are_checked() {
        let p = Path::new("my.toml");
        let e = |t: &str| Config::parse(p, t).unwrap_err().to_string();
        assert!(e("[mavlink]\nurl = \"tcp:x\"\n").contains("mavlink.url"));
        assert!(e("[mavlink]\nodometry_max_hz = 10.0\n").contains("mavlink.odometry_max_hz"));
        assert!(
            e("[mavlink]\nt_flu_imu = [2.0,0,0,0, 0,1,0,0, 0,0,1,0, 0,0,0,1]\n")
                .contains("mavlink.t_flu_imu")
        );
        assert!(
            e("[follow]\nstream_before_request_s = 0.5\n")
                .contains("follow.stream_before_request_s")
        );
        assert!(e("[follow]\nrequest_arm = true\n").contains("follow.request_arm"));
        assert!(e("[follow]\ngeofence_min = [0.0, 0.0, 9.0]\n").contains("follow.geofence_min"));
        assert!(e("[target]\ndepth_window = 0.0\n").contains("target.depth_window"));
        assert!(e("[source]\nspeed = 0.0\n").contains("source.speed"));
        assert!(e("[source]\nkind = \"v4l2\"\n").contains("v4l2"));
        assert!(e("[source]\nimu = \"serial\"\n").contains("serial"));
        // PX4's IMU is FLU after ingest: another mounting would rotate ODOMETRY wrongly.
        let euroc = format!("{EUROC_T_FLU_IMU:?}");
        let mounted = format!("[source]\nimu = \"mavlink\"\n[mavlink]\nt_flu_imu = {euroc}\n");
        assert!(e(&mounted).contains("mavlink.t_flu_imu"), "{}", e(&mounted));
        assert!(e("[mavlink]\nhighres_imu_hz = 0.0\n").contains("mavlink.highres_imu_hz"));
        assert!(e("[source]\nreplay_start_mono_ns = -5\n").contains("source.replay_start_mono_ns"));
        // Unset, the mounting follows the IMU source.
        let c = Config::parse(p, "[source]\nimu = \"mavlink\"\n").unwrap();
        assert!(is_identity(&c.mounting().unwrap()));
        let d = Config::default().mounting().unwrap();
        assert!((d * nalgebra::Vector3::z() - nalgebra::Vector3::x()).norm() < 1e-12);
        assert!(e("[service]\nwatchdog = 1\n").contains("watchdog"));
        let c = Config::parse(p, "[mavlink]\nurl = \"udpin:0.0.0.0:14540\"\n").unwrap();
        assert_eq!(c.mavlink.url, "udpin:0.0.0.0:14540");
    }
}
