//! `rpeod run`: the onboard service (what systemd starts). Options override the config's most
//! changed keys so a test or a user needs no config edit.

use std::path::PathBuf;

use anyhow::Context as _;
use rpeod::config::{ImuSourceKind, SourceKind};

use super::{Context, print_json};

#[derive(clap::Args)]
pub struct Args {
    /// Sensor source, `euroc:DIR` (replay of an ASL folder); overrides [source].
    #[arg(long, value_name = "euroc:DIR")]
    pub source: Option<String>,
    /// Live camera URL (`v4l2:/dev/videoN?width=..&height=..&fps=..&format=..&layout=sbs`, see
    /// `rpeod devices`; or `gst:PIPELINE` with the `gstreamer` feature); twice for a two-device stereo rig, cam0 first. Sets [source] kind =
    /// "camera" and cameras; the IMU then comes from PX4 (--imu mavlink is implied).
    #[arg(long = "camera", value_name = "URL")]
    pub cameras: Vec<String>,
    /// Where the IMU comes from: `euroc` (the replayed folder's imu0) or `mavlink` (PX4's
    /// HIGHRES_IMU on the --mavlink link; the folder's frames then replay live on our clock);
    /// overrides [source] imu.
    #[arg(long, value_name = "euroc|mavlink")]
    pub imu: Option<String>,
    /// Replay speed (1.0 = real time); overrides [source] speed.
    #[arg(long, value_name = "X")]
    pub speed: Option<f64>,
    /// MAVLink URL (udpin:HOST:PORT, udpout:HOST:PORT, serial:DEVICE:BAUD); overrides [mavlink] url.
    #[arg(long, value_name = "URL")]
    pub mavlink: Option<String>,
    /// Stream follow setpoints (needs --model or [target] model).
    #[arg(long)]
    pub follow: bool,
    /// Detector model (YOLOv5 ONNX), e.g. ../shared/models/yolov5n/yolov5n.onnx; overrides [target] model.
    #[arg(long, value_name = "FILE")]
    pub model: Option<PathBuf>,
    /// Stop cleanly after S seconds; overrides [service] duration_s.
    #[arg(long, value_name = "S")]
    pub duration: Option<f64>,
}

pub fn run(ctx: &Context, a: Args) -> anyhow::Result<()> {
    let mut cfg = ctx.config.clone();
    if let Some(s) = &a.source {
        let (kind, path) = s
            .split_once(':')
            .with_context(|| format!("--source {s}: expected euroc:DIR"))?;
        anyhow::ensure!(
            kind == "euroc",
            "--source {s}: only `euroc:DIR` is supported"
        );
        cfg.source.kind = SourceKind::Euroc;
        cfg.source.path = PathBuf::from(path);
    }
    if !a.cameras.is_empty() {
        anyhow::ensure!(
            a.source.is_none(),
            "--camera and --source exclude each other"
        );
        cfg.source.kind = SourceKind::Camera;
        cfg.source.cameras = a.cameras.clone();
        cfg.source.imu = ImuSourceKind::Mavlink;
    }
    if let Some(imu) = &a.imu {
        cfg.source.imu = match imu.as_str() {
            "euroc" => ImuSourceKind::Euroc,
            "mavlink" => ImuSourceKind::Mavlink,
            _ => anyhow::bail!("--imu {imu}: expected `euroc` or `mavlink`"),
        };
    }
    if let Some(x) = a.speed {
        cfg.source.speed = x;
    }
    if let Some(u) = a.mavlink {
        cfg.mavlink.url = u;
    }
    if a.follow {
        cfg.follow.enabled = true;
    }
    if let Some(m) = a.model {
        cfg.target.model = m;
    }
    if let Some(d) = a.duration {
        cfg.service.duration_s = d;
    }
    cfg.validate(std::path::Path::new("command line"))
        .context("invalid options")?;
    let control =
        rpeod::service::Control::with_signals().context("cannot install the signal handlers")?;
    let report = rpeod::service::run(&cfg, &control).context("cannot start the service")?;
    print_json(&report)
}
