//! `rpeod simulate --out DIR`: a synthetic EuRoC sequence (rendered stereo, IMU, ground truth).

use std::path::PathBuf;

use anyhow::Context as _;
use rpeod::sim::scenarios::Scenario;
use rpeod::sim::{Blackout, CameraKind, Faults, MotionSource, SimOptions, simulate};

use super::{Context, print_json};

#[derive(clap::ValueEnum, Clone, Copy, PartialEq, Eq)]
pub enum OnOff {
    On,
    Off,
}

#[derive(clap::Args)]
pub struct Args {
    /// Output ASL folder (created; `mav0/` goes inside).
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
    /// Named scenario.
    #[arg(long, value_enum, conflicts_with = "trajectory")]
    pub scenario: Option<Scenario>,
    /// Fly a recorded trajectory instead (TUM, EuRoC ground-truth CSV, or an ASL folder).
    #[arg(long, value_name = "FILE")]
    pub trajectory: Option<PathBuf>,
    /// Length in seconds (recorded trajectories are cropped to their first S seconds).
    #[arg(long, value_name = "S", default_value_t = 20.0)]
    pub seconds: f64,
    /// Start this far into the recorded `--trajectory` (and its `--imu-from` IMU), s: another
    /// span of a long recording.
    #[arg(long, value_name = "S", default_value_t = 0.0, requires = "trajectory")]
    pub start_s: f64,
    /// Seed of the world, noise and biases (same seed, same sequence).
    #[arg(long, value_name = "N", default_value_t = 1)]
    pub seed: u64,
    /// Camera model of the stereo pair.
    #[arg(long, value_enum, default_value_t = CameraKind::Pinhole)]
    pub camera: CameraKind,
    /// Copy the real IMU of this ASL sequence and render along `--trajectory`.
    #[arg(long, value_name = "ASL_DIR", requires = "trajectory")]
    pub imu_from: Option<PathBuf>,
    /// Add a walking person billboard and write its track to mav0/target0/data.csv.
    #[arg(long)]
    pub target: bool,
    /// Also write mav0/depth0 (16-bit PNG, millimetres, aligned with cam0).
    #[arg(long)]
    pub depth: bool,
    /// `off`: noise-free, bias-free IMU and clean images.
    #[arg(long, value_enum, default_value_t = OnOff::On)]
    pub noise: OnOff,
    /// Camera rate, Hz.
    #[arg(long, value_name = "HZ", default_value_t = 20.0)]
    pub rate_cam: f64,
    /// IMU rate, Hz.
    #[arg(long, value_name = "HZ", default_value_t = 200.0)]
    pub rate_imu: f64,
    /// Camera-IMU time offset td, ms: camera stamps are written as the capture time minus td
    /// (an estimator needs t_imu = t_cam + td, `[estimator] time_offset_s`).
    #[arg(
        long,
        value_name = "MS",
        default_value_t = 0.0,
        allow_negative_numbers = true
    )]
    pub time_offset_ms: f64,
    /// Write cam0/cam1 T_BS rotated by this much from the truth the images are rendered with
    /// (about a fixed camera-frame axis; cam1 keeps its mounting on cam0), deg.
    #[arg(long, value_name = "DEG", default_value_t = 0.0)]
    pub extrinsic_error_deg: f64,
    /// ... and shifted by this much (along a fixed body-frame direction), m.
    #[arg(long, value_name = "M", default_value_t = 0.0)]
    pub extrinsic_error_m: f64,
    /// Motion blur of a real exposure of MS milliseconds (sub-poses enough for the motion).
    #[arg(long, value_name = "MS", default_value_t = 0.0)]
    pub exposure_ms: f64,
    /// Auto-exposure/gain changes within +-F (e.g. 0.3), seeded.
    #[arg(long, value_name = "F", default_value_t = 0.0)]
    pub gain_drift: f64,
    /// Drop this share of stereo frames (both cameras), seeded.
    #[arg(long, value_name = "P", default_value_t = 0.0)]
    pub drop_frames: f64,
    /// No frames from START_S for SECONDS (e.g. 10:1).
    #[arg(long, value_name = "START_S:SECONDS")]
    pub blackout: Option<Blackout>,
    /// Walls, floor and boxes with periodic patterns (ambiguous for stereo matching).
    #[arg(long)]
    pub repeated_texture: bool,
    /// Print the summary as JSON.
    #[arg(long)]
    pub json: bool,
}

pub fn run(_ctx: &Context, a: Args) -> anyhow::Result<()> {
    let motion = match (&a.trajectory, a.scenario) {
        (Some(t), _) => MotionSource::Trajectory(t.clone()),
        (None, s) => MotionSource::Scenario(s.unwrap_or(Scenario::ViconEasy)),
    };
    let opts = SimOptions {
        motion,
        seconds: a.seconds,
        start_s: a.start_s,
        seed: a.seed,
        camera: a.camera,
        imu_from: a.imu_from.clone(),
        target: a.target,
        depth: a.depth,
        noise: a.noise == OnOff::On,
        rate_cam_hz: a.rate_cam,
        rate_imu_hz: a.rate_imu,
        time_offset_s: a.time_offset_ms * 1e-3,
        extrinsic_error_deg: a.extrinsic_error_deg,
        extrinsic_error_m: a.extrinsic_error_m,
        faults: Faults {
            exposure_ms: a.exposure_ms,
            gain_drift: a.gain_drift,
            drop_frames: a.drop_frames,
            blackout: a.blackout,
            repeated_texture: a.repeated_texture,
        },
        ..SimOptions::default()
    };
    if opts.photos.is_none() {
        tracing::info!("shared photos not found: walls use procedural textures only");
    }
    let bar = indicatif::ProgressBar::new(0);
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "rendering {bar:40} {pos}/{len} frames [{elapsed} < {eta}]",
        )
        .expect("static template"),
    );
    let progress = |done: usize, total: usize| {
        bar.set_length(total as u64);
        bar.set_position(done as u64);
    };
    let report = simulate(&a.out, &opts, &progress)
        .with_context(|| format!("cannot simulate into {}", a.out.display()))?;
    bar.finish_and_clear();
    if a.json {
        print_json(&report)
    } else {
        println!(
            "wrote {} ({}): {} stereo frames, {} IMU samples, {:.1} s, path {:.1} m, max speed {:.2} m/s, in {:.1} s",
            report.out,
            report.motion,
            report.frames,
            report.imu_samples,
            report.duration_s,
            report.path_length_m,
            report.max_speed_mps,
            report.elapsed_s
        );
        Ok(())
    }
}
