//! `rpeod record`: live cameras (and PX4's IMU, a depth stream) written as an EuRoC ASL folder
//! (see `camera::session`), until `--duration`, SIGINT or SIGTERM; the CSVs end on whole rows
//! either way.

use std::path::PathBuf;
use std::time::Duration;

use anyhow::Context as _;
use rpeod::calib::{CameraCalibration, ImuCalibration};
use rpeod::camera::depth::DepthCapture;
use rpeod::camera::record::{RecordLayout, Recorder, nominal_calibration};
use rpeod::camera::{CameraUrl, Rig};
use rpeod::dataset::sensor_yaml::SensorYaml;
use rpeod::link::imu_capture::ImuCapture;

use super::{Context, print_json};

#[derive(clap::Args)]
pub struct Args {
    /// Camera URL (`v4l2:/dev/videoN?width=..&height=..&fps=..&format=..&layout=sbs`); give it
    /// twice for a two-device stereo rig (cam0 first). Default: [source] cameras.
    #[arg(long = "camera", value_name = "URL")]
    pub cameras: Vec<String>,
    /// Depth stream URL (`v4l2:/dev/videoN?format=Z16`), written as depth0/ with the depth
    /// camera's own calibration ([source] depth_calibration). Default: [source] depth.
    #[arg(long, value_name = "URL")]
    pub depth: Option<String>,
    /// `mavlink`: record PX4's HIGHRES_IMU (on the --mavlink link, mapped by TIMESYNC) as imu0/.
    #[arg(long, value_name = "mavlink")]
    pub imu: Option<String>,
    /// MAVLink URL (udpin:HOST:PORT, udpout:HOST:PORT, serial:DEVICE:BAUD); overrides [mavlink] url.
    #[arg(long, value_name = "URL")]
    pub mavlink: Option<String>,
    /// The ASL folder to write (created; holds mav0/).
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
    /// Stop once the frames span S seconds, counted from the first frame written (default:
    /// until SIGINT/SIGTERM).
    #[arg(long, value_name = "S")]
    pub duration: Option<f64>,
}

pub fn run(ctx: &Context, a: Args) -> anyhow::Result<()> {
    let texts = if a.cameras.is_empty() {
        ctx.config.source.cameras.clone()
    } else {
        a.cameras.clone()
    };
    anyhow::ensure!(
        !texts.is_empty(),
        "no camera: pass --camera URL (see `rpeod devices`)"
    );
    let urls = texts
        .iter()
        .map(|t| CameraUrl::parse(t))
        .collect::<Result<Vec<_>, _>>()?;
    let depth_text = a
        .depth
        .clone()
        .unwrap_or_else(|| ctx.config.source.depth.clone());
    let depth_url = (!depth_text.is_empty())
        .then(|| CameraUrl::parse(&depth_text))
        .transpose()?;
    let with_imu = match a.imu.as_deref() {
        None => false,
        Some("mavlink") => true,
        Some(other) => anyhow::bail!("--imu {other}: expected `mavlink`"),
    };
    let mut mavlink = ctx.config.mavlink.clone();
    if let Some(u) = &a.mavlink {
        mavlink.url = u.clone();
    }
    anyhow::ensure!(
        !with_imu || !mavlink.url.is_empty(),
        "--imu mavlink needs a link: pass --mavlink URL or set [mavlink] url"
    );
    anyhow::ensure!(
        !with_imu || mavlink.timesync_hz > 0.0,
        "--imu mavlink needs [mavlink] timesync_hz > 0 (HIGHRES_IMU is put on our clock by TIMESYNC)"
    );
    if let Some(d) = a.duration {
        anyhow::ensure!(d.is_finite() && d > 0.0, "--duration {d}: must be > 0 s");
    }
    if a.out.join("mav0").exists() {
        anyhow::bail!("{}: already holds a recording (mav0/)", a.out.display());
    }
    // `[source] replay_start_mono_ns`: the `gst:` pipelines' common base time (file pipelines
    // playing a recording in step, and with a simulated autopilot's IMU).
    let base = Some(ctx.config.source.replay_start_mono_ns).filter(|&t| t > 0);
    let opener: rpeod::camera::rig::Opener = rpeod::camera::opener(base);
    let opts = ctx.config.source.rig_options();
    let rate = urls.iter().find_map(|u| u.fps).unwrap_or(20.0);
    // With --camchain, the imported calibration goes into sensor.yaml (and the sizes must match
    // it); without, the devices' sizes with nominal figures.
    let (rig, cameras, calibrated) = match &ctx.calibration.camchain {
        Some(chain) => {
            let cals: Vec<_> = chain.cameras.iter().map(|c| c.calibration(rate)).collect();
            let rig = Rig::open(&urls, &cals[0], cals.get(1), opener.clone(), opts)?;
            let n = if rig.stereo() { 2 } else { 1 };
            anyhow::ensure!(
                cals.len() >= n,
                "{}: a stereo rig needs cam1",
                chain.path.display()
            );
            (rig, cals[..n].to_vec(), true)
        }
        None => {
            let rig = Rig::open_uncalibrated(&urls, opener.clone(), opts)?;
            let cals = rig
                .camera_sizes()
                .into_iter()
                .map(|(w, h)| nominal_calibration(w, h, rate))
                .collect();
            (rig, cals, false)
        }
    };
    let depth = depth_url
        .as_ref()
        .map(|u| DepthCapture::open(u, ctx.config.source.depth_scale, opener, opts))
        .transpose()?;
    let depth_cal = match &depth {
        Some(d) => Some(depth_calibration(ctx, &cameras[0], d.size(), rate)?),
        None => None,
    };
    let imu_cal: Option<ImuCalibration> = with_imu.then(|| {
        let mut c = ctx
            .calibration
            .imu
            .clone()
            .unwrap_or_else(ImuCalibration::euroc_default);
        c.rate_hz = mavlink.highres_imu_hz;
        // The samples are in the FLU body (see link::highres_imu): the body IS the IMU.
        c.t_b_s = nalgebra::Isometry3::identity();
        c
    });
    let shift_ns = (ctx.config.estimator.time_offset_s * 1e9).round() as i64;
    let imu = if with_imu {
        let link = rpeod::link::Link::open_with(&mavlink.url, &mavlink.link_options())?;
        Some(ImuCapture::start(link, &mavlink).context("cannot start the MAVLink IMU thread")?)
    } else {
        None
    };
    eprintln!("recording {} into {}", rig.describe(), a.out.display());
    if shift_ns != 0 {
        eprintln!(
            "camera stamps shifted by {:.6} s onto the IMU clock (timeshift_cam_imu; noted in README.txt)",
            shift_ns as f64 * 1e-9
        );
    }
    let rec = Recorder::create(
        &a.out,
        &RecordLayout {
            cameras: &cameras,
            imu: imu_cal.as_ref(),
            depth: depth_cal.as_ref(),
            calibrated,
            time_shift_ns: shift_ns,
        },
    )
    .context("cannot create the recording")?;
    let control =
        rpeod::service::Control::with_signals().context("cannot install the signal handlers")?;
    let limit = a.duration.map(Duration::from_secs_f64);
    let stopped = || control.stop_requested();
    let report = rpeod::camera::session::record(rec, rig, imu, depth, limit, &stopped, &mut |p| {
        eprint!("\r{p}   ")
    });
    eprintln!();
    let report = report.context("the recording stopped early (what was written is flushed)")?;
    if let Some(cause) = control.stop_cause() {
        eprintln!("stopped by {cause}");
    }
    let s = &report.summary;
    eprintln!(
        "recorded {} frames in {:.1} s ({:.2} Hz), {} IMU samples ({:.2} Hz), {} depth; dropped: \
         {} unpaired, {} undecodable, {} out of order, {} before the first IMU sample",
        s.frames,
        s.seconds,
        s.rate_hz,
        s.imu_samples,
        s.imu_rate_hz,
        s.depth_frames,
        report.unpaired,
        report.undecodable,
        s.out_of_order,
        report.frames_before_imu
    );
    #[derive(serde::Serialize)]
    struct Report {
        out: PathBuf,
        #[serde(flatten)]
        report: rpeod::camera::session::SessionReport,
        calibrated: bool,
        time_shift_ns: i64,
    }
    print_json(&Report {
        out: a.out,
        report,
        calibrated,
        time_shift_ns: shift_ns,
    })
}

/// The depth camera's calibration: `[source] depth_calibration` (its own sensor.yaml), else
/// cam0's (a depth image registered to cam0). Its size must be the device's.
fn depth_calibration(
    ctx: &Context,
    cam0: &CameraCalibration,
    size: (u32, u32),
    rate: f64,
) -> anyhow::Result<CameraCalibration> {
    let path = &ctx.config.source.depth_calibration;
    let cal = if path.as_os_str().is_empty() {
        let mut c = cam0.clone();
        if (c.width, c.height) != size {
            // Unregistered and uncalibrated: nominal figures at the device's size.
            c = nominal_calibration(size.0, size.1, rate);
        }
        c
    } else {
        SensorYaml::read(path)?.camera()?
    };
    anyhow::ensure!(
        (cal.width, cal.height) == size,
        "the depth stream gives {}x{} images but its calibration ({}) is {}x{}",
        size.0,
        size.1,
        if path.as_os_str().is_empty() {
            "cam0's".to_string()
        } else {
            path.display().to_string()
        },
        cal.width,
        cal.height
    );
    Ok(cal)
}
