//! `rpeod record`: live cameras written as an EuRoC ASL folder (see `camera::record`), until
//! `--duration`, SIGINT or SIGTERM; the CSVs end on whole rows either way.

use std::path::PathBuf;
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::Context as _;
use rpeod::camera::record::{Recorder, nominal_calibration};
use rpeod::camera::{CameraUrl, Rig, RigStats};

use super::{Context, print_json};

#[derive(clap::Args)]
pub struct Args {
    /// Camera URL (`v4l2:/dev/videoN?width=..&height=..&fps=..&format=..&layout=sbs`); give it
    /// twice for a two-device stereo rig (cam0 first). Default: [source] cameras.
    #[arg(long = "camera", value_name = "URL")]
    pub cameras: Vec<String>,
    /// The ASL folder to write (created; holds mav0/).
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
    /// Stop after S seconds (default: until SIGINT/SIGTERM).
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
    if let Some(d) = a.duration {
        anyhow::ensure!(d.is_finite() && d > 0.0, "--duration {d}: must be > 0 s");
    }
    if a.out.join("mav0").exists() {
        anyhow::bail!("{}: already holds a recording (mav0/)", a.out.display());
    }
    let opener: rpeod::camera::rig::Opener = Arc::new(rpeod::camera::v4l2::open);
    let opts = ctx.config.source.rig_options();
    let rate = urls.iter().find_map(|u| u.fps).unwrap_or(20.0);
    // With --camchain, the imported calibration goes into sensor.yaml (and the sizes must match
    // it); without, the devices' sizes with nominal figures.
    let (rig, cameras, calibrated) = match &ctx.calibration.camchain {
        Some(chain) => {
            let cals: Vec<_> = chain.cameras.iter().map(|c| c.calibration(rate)).collect();
            let rig = Rig::open(&urls, &cals[0], cals.get(1), opener, opts)?;
            let n = if rig.stereo() { 2 } else { 1 };
            anyhow::ensure!(
                cals.len() >= n,
                "{}: a stereo rig needs cam1",
                chain.path.display()
            );
            (rig, cals[..n].to_vec(), true)
        }
        None => {
            let rig = Rig::open_uncalibrated(&urls, opener, opts)?;
            let cals = rig
                .camera_sizes()
                .into_iter()
                .map(|(w, h)| nominal_calibration(w, h, rate))
                .collect();
            (rig, cals, false)
        }
    };
    eprintln!("recording {} into {}", rig.describe(), a.out.display());
    let mut rec = Recorder::create(&a.out, &cameras, None, calibrated)
        .context("cannot create the recording")?;
    let control =
        rpeod::service::Control::with_signals().context("cannot install the signal handlers")?;
    let stats = rig.stats();
    let t0 = Instant::now();
    let limit = a.duration.map(Duration::from_secs_f64);
    let mut last_progress = Instant::now();
    let mut error = None;
    let stopped = || control.stop_requested() || limit.is_some_and(|l| t0.elapsed() >= l);
    rig.run(&stopped, &mut |f| {
        if let Err(e) = rec.write(&f) {
            error = Some(e);
            return false;
        }
        if last_progress.elapsed() >= Duration::from_secs(1) {
            last_progress = Instant::now();
            eprint!(
                "\r{:.0} s: {} frames, {} unpaired, {} reopenings   ",
                t0.elapsed().as_secs_f64(),
                rec.frames(),
                RigStats::get(&stats.unpaired),
                RigStats::get(&stats.reopens)
            );
        }
        true
    });
    eprintln!();
    let summary = rec.finish().context("cannot finish the recording")?;
    if let Some(e) = error {
        return Err(e).context("the recording stopped early");
    }
    #[derive(serde::Serialize)]
    struct Report {
        out: PathBuf,
        #[serde(flatten)]
        summary: rpeod::camera::record::RecordSummary,
        unpaired: u64,
        undecodable: u64,
        reopens: u64,
        calibrated: bool,
    }
    print_json(&Report {
        out: a.out,
        summary,
        unpaired: RigStats::get(&stats.unpaired),
        undecodable: RigStats::get(&stats.undecodable),
        reopens: RigStats::get(&stats.reopens),
        calibrated,
    })
}
