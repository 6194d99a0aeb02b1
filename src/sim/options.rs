//! What `rpeod simulate` can be asked, the requests it refuses before anything is read or
//! written, and what it reports.

use std::path::PathBuf;

use super::SimError;
use super::scenarios::Scenario;

/// Camera model of the simulated stereo pair.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum CameraKind {
    /// EuRoC's cam0/cam1 calibration (pinhole + radial-tangential).
    Pinhole,
    /// Kannala-Brandt equidistant fisheye on the same mounting (about 200 deg diagonal).
    Fisheye,
}

/// Where the motion comes from.
#[derive(Debug, Clone)]
pub enum MotionSource {
    Scenario(Scenario),
    /// A recorded trajectory (TUM or EuRoC CSV), fitted by a smoothing spline.
    Trajectory(PathBuf),
}

/// Everything `rpeod simulate` can be asked.
#[derive(Debug, Clone)]
pub struct SimOptions {
    pub motion: MotionSource,
    /// Length in seconds (a recorded trajectory is cropped to its first `seconds`).
    pub seconds: f64,
    /// Where a recorded trajectory starts, s after its first sample (0 for scenarios).
    pub start_s: f64,
    pub seed: u64,
    pub camera: CameraKind,
    /// Copy the real IMU of this ASL sequence (use with a trajectory from the same sequence).
    pub imu_from: Option<PathBuf>,
    pub target: bool,
    pub depth: bool,
    pub noise: bool,
    pub rate_cam_hz: f64,
    pub rate_imu_hz: f64,
    /// Folder with the CC0 photos used as textures (procedural textures otherwise).
    pub photos: Option<PathBuf>,
    /// Camera-IMU time offset `td`, s: every camera (and depth) stamp is written as the true
    /// capture time minus `td`, so an estimator needs `t_imu = t_cam + td` (the images are those
    /// of `td = 0`; IMU, ground truth and the target's track stay on the true clock).
    pub time_offset_s: f64,
    /// Calibration error written into cam0/cam1's `T_BS` (the images are rendered with the true
    /// mounting): see [`super::perturb_extrinsics`]. Rotation, deg, and translation, m.
    pub extrinsic_error_deg: f64,
    pub extrinsic_error_m: f64,
    /// Image faults: a real exposure's motion blur, gain drift, dropped frames, a blackout,
    /// and walls that make stereo matching ambiguous.
    pub faults: Faults,
}

/// A span with no camera frames (the camera stalls or is covered), seconds from the start.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Blackout {
    pub start_s: f64,
    pub seconds: f64,
}

impl std::str::FromStr for Blackout {
    type Err = String;

    /// `START_S:SECONDS`, e.g. `10:1`.
    fn from_str(s: &str) -> Result<Self, String> {
        let (a, b) = s
            .split_once(':')
            .ok_or_else(|| format!("blackout `{s}`: expected START_S:SECONDS, e.g. 10:1"))?;
        let num = |x: &str, what: &str| {
            x.trim()
                .parse::<f64>()
                .ok()
                .filter(|v| v.is_finite() && *v >= 0.0)
                .ok_or_else(|| format!("blackout `{s}`: {what} `{x}` is not a number >= 0"))
        };
        Ok(Blackout {
            start_s: num(a, "start")?,
            seconds: num(b, "length")?,
        })
    }
}

/// Faults of the camera stream, off by default. Every random choice is drawn from the seed,
/// so a faulted sequence is as reproducible as a clean one.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Faults {
    /// Exposure time, ms: each frame averages the views over this span (0 = an instantaneous
    /// shutter, or the hard scenarios' built-in 8 ms).
    pub exposure_ms: f64,
    /// Auto-exposure/gain changes: the gain wanders (and jumps) within 1 +- this (e.g. 0.3).
    pub gain_drift: f64,
    /// Share of stereo frames dropped (both cameras), 0..1.
    pub drop_frames: f64,
    pub blackout: Option<Blackout>,
    /// Walls, floor and boxes carry periodic patterns (stereo matching becomes ambiguous).
    pub repeated_texture: bool,
}

impl Faults {
    /// Whether a frame at `t` s after the start is written (dropped frames and the blackout
    /// are not); `draw` is the frame's uniform draw in [0, 1).
    pub fn keeps_frame(&self, t: f64, draw: f64) -> bool {
        let blacked_out = self
            .blackout
            .is_some_and(|b| t >= b.start_s && t < b.start_s + b.seconds);
        !blacked_out && draw >= self.drop_frames
    }
}

impl Default for SimOptions {
    fn default() -> Self {
        SimOptions {
            motion: MotionSource::Scenario(Scenario::ViconEasy),
            seconds: 20.0,
            start_s: 0.0,
            seed: 1,
            camera: CameraKind::Pinhole,
            imu_from: None,
            target: false,
            depth: false,
            noise: true,
            rate_cam_hz: 20.0,
            rate_imu_hz: 200.0,
            photos: crate::shared::shared_path("data/images"),
            time_offset_s: 0.0,
            extrinsic_error_deg: 0.0,
            extrinsic_error_m: 0.0,
            faults: Faults::default(),
        }
    }
}

/// What was written.
#[derive(Debug, Clone, serde::Serialize)]
pub struct SimReport {
    pub out: String,
    pub motion: String,
    pub frames: usize,
    pub imu_samples: usize,
    pub duration_s: f64,
    pub path_length_m: f64,
    pub max_speed_mps: f64,
    pub elapsed_s: f64,
}

impl SimOptions {
    /// Refuses a request the simulator cannot honour.
    pub fn validate(&self) -> Result<(), SimError> {
        if !(self.seconds > 0.0 && self.seconds.is_finite()) {
            return Err(SimError::Invalid(
                "--seconds must be a positive number".into(),
            ));
        }
        if !(self.start_s >= 0.0 && self.start_s.is_finite()) {
            return Err(SimError::Invalid(
                "--start-s must be a non-negative number".into(),
            ));
        }
        if self.start_s > 0.0 && matches!(self.motion, MotionSource::Scenario(_)) {
            return Err(SimError::Invalid(
                "--start-s applies to a recorded --trajectory, not to a scenario".into(),
            ));
        }
        if !(self.rate_cam_hz > 0.0
            && self.rate_imu_hz >= self.rate_cam_hz
            && self.rate_imu_hz <= 10_000.0)
        {
            return Err(SimError::Invalid(
                "rates must satisfy 0 < camera rate <= IMU rate <= 10000 Hz".into(),
            ));
        }
        if !(self.time_offset_s.is_finite() && self.time_offset_s.abs() <= 0.5) {
            return Err(SimError::Invalid(
                "--time-offset-ms must be between -500 and 500".into(),
            ));
        }
        if !(self.extrinsic_error_deg.is_finite()
            && self.extrinsic_error_m.is_finite()
            && self.extrinsic_error_deg.abs() <= 30.0
            && self.extrinsic_error_m.abs() <= 0.5)
        {
            return Err(SimError::Invalid(
                "--extrinsic-error-deg must be within 30 deg and --extrinsic-error-m within 0.5 m"
                    .into(),
            ));
        }
        let f = &self.faults;
        if !(f.exposure_ms.is_finite() && (0.0..=100.0).contains(&f.exposure_ms)) {
            return Err(SimError::Invalid(
                "--exposure-ms must be between 0 and 100".into(),
            ));
        }
        if !(f.gain_drift.is_finite() && (0.0..0.9).contains(&f.gain_drift)) {
            return Err(SimError::Invalid(
                "--gain-drift must be at least 0 and below 0.9".into(),
            ));
        }
        if !(f.drop_frames.is_finite() && (0.0..1.0).contains(&f.drop_frames)) {
            return Err(SimError::Invalid(
                "--drop-frames must be at least 0 and below 1".into(),
            ));
        }
        if let Some(b) = f.blackout
            && !(b.start_s.is_finite()
                && b.seconds.is_finite()
                && b.start_s >= 0.0
                && b.seconds >= 0.0)
        {
            return Err(SimError::Invalid(
                "--blackout needs START_S:SECONDS, both >= 0".into(),
            ));
        }
        Ok(())
    }

    /// Whether the written `T_BS` differ from the true mounting.
    pub fn perturbs_extrinsics(&self) -> bool {
        self.extrinsic_error_deg != 0.0 || self.extrinsic_error_m != 0.0
    }

    /// What the written calibration hides, for the sensor.yaml comments (empty when nothing).
    pub fn calibration_note(&self) -> String {
        let mut note = String::new();
        if self.time_offset_s != 0.0 {
            note += &format!(
                "; camera stamps = capture time - {} s (t_imu = t_cam + td)",
                self.time_offset_s
            );
        }
        if self.perturbs_extrinsics() {
            note += &format!(
                "; T_BS off by {} deg, {} m (sim::perturb_extrinsics)",
                self.extrinsic_error_deg, self.extrinsic_error_m
            );
        }
        let f = &self.faults;
        if f.exposure_ms > 0.0 {
            note += &format!("; exposure {} ms", f.exposure_ms);
        }
        if f.gain_drift > 0.0 {
            note += &format!("; gain drift +-{}", f.gain_drift);
        }
        if f.drop_frames > 0.0 {
            note += &format!("; {} of frames dropped", f.drop_frames);
        }
        if let Some(b) = f.blackout {
            note += &format!("; no frames for {} s from {} s", b.seconds, b.start_s);
        }
        if f.repeated_texture {
            note += "; repeated textures";
        }
        note
    }
}
