//! `rpeod track DIR`: the front end alone on an ASL folder, with its timing.

use std::io::Write as _;
use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context as _;
use rpeod::config::Backend;
use rpeod::dataset::euroc::load_image;
use rpeod::frontend::Tracker;
use rpeod::gpu::GpuContext;
use rpeod::measurement::FrameFeatures;

use super::{Context, print_json};

#[derive(clap::Args)]
pub struct Args {
    /// The sequence folder.
    pub dir: PathBuf,
    /// Implementation (default from [frontend] backend).
    #[arg(long, value_enum)]
    pub backend: Option<Backend>,
    /// Stop after N frames.
    #[arg(long, value_name = "N")]
    pub max_frames: Option<usize>,
    /// Write every observation as `timestamp_ns,cam,id,u,v`.
    #[arg(long, value_name = "FILE")]
    pub out: Option<PathBuf>,
    /// Print the statistics as one JSON object.
    #[arg(long)]
    pub json: bool,
}

/// What `--json` prints. Timings cover the front end's work on both cameras (pyramids,
/// tracking, detection, RANSAC, stereo), not PNG decoding. `backend` is where the front end ran.
/// On the GPU, `gpu` splits the frame's GPU step (medians over frames).
#[derive(serde::Serialize)]
struct TrackReport {
    sequence: String,
    backend: &'static str,
    frames: usize,
    features_mean: f64,
    stereo_matches_mean: f64,
    tracked_ratio_mean: f64,
    ms_per_frame_median: f64,
    ms_per_frame_p95: f64,
    ms_per_frame_mean: f64,
    #[serde(skip_serializing_if = "Option::is_none")]
    gpu: Option<GpuReport>,
}

/// Medians of the GPU step's host-side split, ms; `submits_per_frame` is the mean.
#[derive(serde::Serialize)]
struct GpuReport {
    adapter: String,
    upload_ms_median: f64,
    gpu_wait_ms_median: f64,
    readback_ms_median: f64,
    submits_per_frame: f64,
}

fn median(v: &mut [f64]) -> f64 {
    if v.is_empty() {
        return 0.0;
    }
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

pub fn run(ctx: &Context, a: Args) -> anyhow::Result<()> {
    let cfg = &ctx.config.frontend;
    let backend = match a.backend.unwrap_or(cfg.backend) {
        Backend::Gpu => Some(GpuContext::new().context("--backend gpu")?),
        Backend::Auto => match GpuContext::new() {
            Ok(g) => Some(g),
            Err(e) => {
                tracing::info!("backend auto: {e}; running on the CPU");
                None
            }
        },
        Backend::Cpu => None,
    };
    if let Some(g) = &backend {
        tracing::info!(
            "front end KLT on the GPU: {} ({:?})",
            g.info.name,
            g.info.backend
        );
    }
    let seq = ctx
        .open_sequence(&a.dir)
        .with_context(|| format!("cannot read sequence {}", a.dir.display()))?;
    let cam0 = seq.cam0.as_ref().context("the sequence has no cam0")?;
    let cam1 = seq.cam1.as_ref();
    let mut params = cfg.tracker_params();
    params.stereo &= cam1.is_some() && !seq.stereo_pairs.is_empty();
    let mut tracker = Tracker::new(params, &cam0.calib, cam1.map(|c| &c.calib));
    let adapter = backend.as_ref().map(|g| g.info.name.clone());
    let backend = match backend {
        Some(g) => {
            tracker = tracker.with_gpu(g);
            "gpu"
        }
        None => "cpu",
    };
    let frames: Vec<(usize, Option<usize>)> = if params.stereo {
        seq.stereo_pairs
            .iter()
            .map(|p| (p.left, Some(p.right)))
            .collect()
    } else {
        (0..cam0.frames.len()).map(|i| (i, None)).collect()
    };
    let n = a.max_frames.map_or(frames.len(), |m| m.min(frames.len()));
    let mut out = match &a.out {
        Some(p) => {
            let f = std::fs::File::create(p)
                .with_context(|| format!("cannot create {}", p.display()))?;
            let mut w = std::io::BufWriter::new(f);
            writeln!(w, "timestamp_ns,cam,id,u,v")?;
            Some(w)
        }
        None => None,
    };
    let bar = indicatif::ProgressBar::new(n as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "tracking {bar:40} {pos}/{len} [{elapsed} < {eta}]",
        )
        .expect("static template"),
    );
    let mut ff = FrameFeatures::default();
    let (mut gpu_split, mut submits): ([Vec<f64>; 3], usize) = Default::default();
    let (mut ms, mut feats, mut stereo, mut ratios) =
        (Vec::with_capacity(n), 0usize, 0usize, Vec::new());
    for &(l, r) in &frames[..n] {
        let row = &cam0.frames[l];
        let left = load_image(&row.path, Some(&cam0.calib))?;
        let right = match (r, cam1) {
            (Some(r), Some(c1)) => Some(load_image(&c1.frames[r].path, Some(&c1.calib))?),
            _ => None,
        };
        let start = Instant::now();
        tracker
            .process(
                row.t_ns,
                left.as_raw(),
                right.as_ref().map(|i| i.as_raw().as_slice()),
                &mut ff,
            )
            .with_context(|| format!("{}", row.path.display()))?;
        ms.push(start.elapsed().as_secs_f64() * 1e3);
        if let Some(t) = tracker.last_gpu_timing() {
            gpu_split[0].push(t.upload.as_secs_f64() * 1e3);
            gpu_split[1].push(t.gpu.as_secs_f64() * 1e3);
            gpu_split[2].push(t.readback.as_secs_f64() * 1e3);
            submits += t.submits as usize;
        }
        let n0 = ff.obs.iter().filter(|o| o.cam == 0).count();
        feats += n0;
        stereo += ff.obs.len() - n0;
        if ff.previous > 0 {
            ratios.push(ff.tracked as f64 / ff.previous as f64);
        }
        if let Some(w) = &mut out {
            for o in &ff.obs {
                writeln!(w, "{},{},{},{:.3},{:.3}", ff.t_ns, o.cam, o.id, o.u, o.v)?;
            }
        }
        bar.inc(1);
    }
    bar.finish_and_clear();
    if let Some(mut w) = out {
        w.flush()?;
    }
    anyhow::ensure!(n > 0, "{}: no frames to track", a.dir.display());
    let mut sorted = ms.clone();
    sorted.sort_by(f64::total_cmp);
    let pct = |q: f64| sorted[((sorted.len() - 1) as f64 * q).round() as usize];
    let report = TrackReport {
        sequence: seq.name.clone(),
        backend,
        frames: n,
        features_mean: feats as f64 / n as f64,
        stereo_matches_mean: stereo as f64 / n as f64,
        tracked_ratio_mean: if ratios.is_empty() {
            0.0
        } else {
            ratios.iter().sum::<f64>() / ratios.len() as f64
        },
        ms_per_frame_median: pct(0.5),
        ms_per_frame_p95: pct(0.95),
        ms_per_frame_mean: ms.iter().sum::<f64>() / n as f64,
        gpu: adapter.map(|adapter| GpuReport {
            adapter,
            upload_ms_median: median(&mut gpu_split[0]),
            gpu_wait_ms_median: median(&mut gpu_split[1]),
            readback_ms_median: median(&mut gpu_split[2]),
            submits_per_frame: submits as f64 / n as f64,
        }),
    };
    if a.json {
        print_json(&report)
    } else {
        println!(
            "{}: {} frames, {:.1} features/frame, {:.1} stereo matches/frame, {:.1}% tracked, {:.2} ms/frame median ({:.2} p95)",
            report.sequence,
            report.frames,
            report.features_mean,
            report.stereo_matches_mean,
            100.0 * report.tracked_ratio_mean,
            report.ms_per_frame_median,
            report.ms_per_frame_p95
        );
        Ok(())
    }
}
