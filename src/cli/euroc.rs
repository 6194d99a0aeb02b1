//! `rpeod euroc PATH`: the odometry on one ASL sequence or a folder of them, with the paper's
//! table (ATE RMSE, ms per frame) and the files to check it.

use std::path::{Path, PathBuf};

use anyhow::Context as _;
use rpeod::dataset::trajectory::write_tum;
use rpeod::dataset::{EurocSequence, Trajectory};
use rpeod::estimator::static_init::tilt_error_deg;
use rpeod::eval::{AlignMode, EvalOptions, evaluate};
use rpeod::vio::{RunOptions, RunResult, run_sequence, write_timing};

use super::{Context, print_json};

#[derive(clap::Args)]
pub struct Args {
    /// One ASL sequence (a folder holding mav0/) or a folder of sequences.
    pub path: PathBuf,
    /// Monocular: cam0 only, depth from motion.
    #[arg(long)]
    pub mono: bool,
    /// Output folder: trajectory.tum, trajectory_imu_rate.tum, timing.csv (per sequence in a
    /// sub-folder when PATH holds several).
    #[arg(long, value_name = "DIR")]
    pub out: Option<PathBuf>,
    /// Stop each sequence after N frames.
    #[arg(long, value_name = "N")]
    pub max_frames: Option<usize>,
    /// Print one JSON object per sequence instead of the table.
    #[arg(long)]
    pub json: bool,
}

/// What `--json` prints per sequence. Errors in metres and degrees, times in ms per frame
/// (front end + estimator, image decoding excluded).
#[derive(serde::Serialize)]
pub struct SequenceReport {
    pub sequence: String,
    pub mode: &'static str,
    pub frames: usize,
    pub estimated_frames: usize,
    pub initialized_after_s: Option<f64>,
    pub ate_rmse_m: Option<f64>,
    pub ate_rmse_posyaw_m: Option<f64>,
    pub rot_rmse_deg: Option<f64>,
    /// Roll/pitch against the ground truth without any alignment (both worlds are
    /// gravity-aligned): median and max over the estimated frames.
    pub tilt_err_median_deg: Option<f64>,
    pub tilt_err_max_deg: Option<f64>,
    /// Largest distance of an estimated position from the first one, m.
    pub position_spread_m: Option<f64>,
    /// Consistency of the position variances sent to PX4 (`eval::consistency`): NEES with the
    /// diagonal variances after removing the first frame's gauge, mean and median (3 when
    /// consistent, more when overconfident), and the fraction of axis errors within 3 sigma.
    /// `null` without `[estimator] covariance`.
    pub position_nees_mean: Option<f64>,
    pub position_nees_median: Option<f64>,
    pub position_within_3_sigma: Option<f64>,
    pub resets: u32,
    /// Frames skipped as byte-identical repeats of the previous image (a stalled driver).
    pub frames_repeated: u64,
    pub ms_per_frame_median: f64,
    pub ms_per_frame_p95: f64,
    pub frontend_ms_median: f64,
    pub estimator_ms_median: f64,
    pub estimator_ms_p95: f64,
    pub iterations_mean: f64,
    /// Median over frames of the window's reprojection noise after the solve, px
    /// (`residual_sigma_px` in timing.csv): how good the tracks are.
    pub residual_sigma_px_median: Option<f64>,
    /// Online calibration (`null` unless estimated): the time offset at the end of the run, s
    /// (`t_imu = t_cam + td`)...
    pub time_offset_s: Option<f64>,
    /// ... and how far the refined cam0 extrinsics moved from the calibration (rotation, deg;
    /// translation, m), with the refined `T_BS` of cam0 (row-major 4x4, as in sensor.yaml).
    pub extrinsic_correction_deg: Option<f64>,
    pub extrinsic_correction_m: Option<f64>,
    pub cam0_t_bs_estimated: Option<[f64; 16]>,
}

fn percentile(v: &[f64], q: f64) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    s[((s.len() - 1) as f64 * q).round() as usize]
}

fn sequences(path: &Path) -> anyhow::Result<Vec<PathBuf>> {
    if path.join("mav0").is_dir() {
        return Ok(vec![path.to_path_buf()]);
    }
    let mut v: Vec<PathBuf> = std::fs::read_dir(path)
        .with_context(|| format!("cannot read {}", path.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.join("mav0").is_dir())
        .collect();
    v.sort();
    anyhow::ensure!(
        !v.is_empty(),
        "{}: neither an ASL sequence (no mav0/) nor a folder of sequences",
        path.display()
    );
    Ok(v)
}

fn report(seq: &EurocSequence, r: &RunResult, mono: bool) -> SequenceReport {
    let gt = seq.groundtruth_trajectory();
    let ate = |align| {
        if gt.is_empty() || r.trajectory.len() < 3 {
            return None;
        }
        let opts = EvalOptions {
            align,
            ..EvalOptions::default()
        };
        evaluate(&gt, &r.trajectory, &opts)
            .map_err(|e| tracing::warn!("{}: evaluation failed: {e}", seq.name))
            .ok()
    };
    let se3 = ate(AlignMode::Se3);
    let posyaw = ate(AlignMode::Posyaw);
    let tilts = tilt_errors(&gt, &r.trajectory);
    let with_var: Vec<_> = r
        .outputs
        .iter()
        .filter(|o| o.optimised)
        .map(|o| (o.t_ns, o.state.pose(), o.position_var))
        .collect();
    let consistency = rpeod::eval::consistency::position_consistency(&gt, &with_var);
    let first = r.trajectory.poses.first().map(|p| p.translation.vector);
    let spread = first.map(|f| {
        r.trajectory
            .poses
            .iter()
            .map(|p| (p.translation.vector - f).norm())
            .fold(0.0, f64::max)
    });
    let total: Vec<f64> = r.times.iter().map(|t| t.total_ms).collect();
    let fe: Vec<f64> = r.times.iter().map(|t| t.frontend_ms).collect();
    let est: Vec<f64> = r
        .times
        .iter()
        .map(|t| t.solve_ms + t.marginalise_ms)
        .collect();
    SequenceReport {
        sequence: seq.name.clone(),
        mode: if mono { "mono" } else { "stereo" },
        frames: r.frames,
        estimated_frames: r.trajectory.len(),
        initialized_after_s: r.initialised_after_s,
        ate_rmse_m: se3.as_ref().map(|e| e.report.ate_rmse_m),
        ate_rmse_posyaw_m: posyaw.as_ref().map(|e| e.report.ate_rmse_m),
        rot_rmse_deg: se3.as_ref().map(|e| e.report.rot_rmse_deg),
        tilt_err_median_deg: (!tilts.is_empty()).then(|| percentile(&tilts, 0.5)),
        tilt_err_max_deg: tilts.iter().copied().reduce(f64::max),
        position_spread_m: spread,
        position_nees_mean: consistency.map(|c| c.nees_mean),
        position_nees_median: consistency.map(|c| c.nees_median),
        position_within_3_sigma: consistency.map(|c| c.within_3_sigma),
        resets: r.resets,
        frames_repeated: r.frames_repeated,
        ms_per_frame_median: percentile(&total, 0.5),
        ms_per_frame_p95: percentile(&total, 0.95),
        frontend_ms_median: percentile(&fe, 0.5),
        estimator_ms_median: percentile(&est, 0.5),
        estimator_ms_p95: percentile(&est, 0.95),
        iterations_mean: r.times.iter().map(|t| t.iterations as f64).sum::<f64>()
            / r.times.len().max(1) as f64,
        residual_sigma_px_median: {
            let v: Vec<f64> = r
                .times
                .iter()
                .map(|t| t.residual_sigma_px)
                .filter(|x| x.is_finite())
                .collect();
            (!v.is_empty()).then(|| percentile(&v, 0.5))
        },
        time_offset_s: r.calibration.time_offset_s,
        extrinsic_correction_deg: r.calibration.extrinsic_correction_deg,
        extrinsic_correction_m: r.calibration.extrinsic_correction_m,
        cam0_t_bs_estimated: r
            .calibration
            .t_b_c0
            .as_ref()
            .map(rpeod::calib::isometry_to_row_major),
    }
}

/// Tilt error of every estimated pose against the nearest ground truth (within 10 ms).
fn tilt_errors(gt: &Trajectory, est: &Trajectory) -> Vec<f64> {
    let pairs = rpeod::eval::associate::associate(&gt.stamps_ns, &est.stamps_ns, 10_000_000, 0);
    pairs
        .iter()
        .map(|&(g, e)| tilt_error_deg(&gt.poses[g].rotation, &est.poses[e].rotation))
        .collect()
}

pub fn run(ctx: &Context, a: Args) -> anyhow::Result<()> {
    let seqs = sequences(&a.path)?;
    let mut estimator = ctx.config.estimator;
    estimator.mono |= a.mono;
    let mut tracker = ctx.config.frontend.tracker_params();
    tracker.stereo &= !estimator.mono;
    let opts = RunOptions {
        tracker,
        estimator,
        max_frames: a.max_frames,
    };
    let mut reports = Vec::new();
    let mut failed = Vec::new();
    for dir in &seqs {
        // A folder run reports a broken sequence and goes on with the others.
        match run_one(ctx, &a, dir, &opts, seqs.len() > 1) {
            Ok(r) => reports.push(r),
            Err(e) if seqs.len() > 1 => {
                eprintln!("error: {e:#}");
                failed.push(dir.display().to_string());
            }
            Err(e) => return Err(e),
        }
    }
    if !a.json {
        print_table(&reports);
    }
    anyhow::ensure!(
        failed.is_empty(),
        "{} of {} sequences failed: {}",
        failed.len(),
        seqs.len(),
        failed.join(", ")
    );
    Ok(())
}

fn run_one(
    ctx: &Context,
    a: &Args,
    dir: &Path,
    opts: &RunOptions,
    several: bool,
) -> anyhow::Result<SequenceReport> {
    let estimator = opts.estimator;
    {
        let seq = ctx
            .open_sequence(dir)
            .with_context(|| format!("cannot read sequence {}", dir.display()))?;
        let bar = indicatif::ProgressBar::new(0);
        bar.set_style(
            indicatif::ProgressStyle::with_template(
                "{msg} {bar:40} {pos}/{len} frames [{elapsed} < {eta}]",
            )
            .expect("static template"),
        );
        bar.set_message(seq.name.clone());
        let result = run_sequence(&seq, opts, |done, total| {
            bar.set_length(total as u64);
            bar.set_position(done as u64);
        })
        .with_context(|| format!("odometry on {}", dir.display()))?;
        bar.finish_and_clear();
        if let Some(out) = &a.out {
            let dir = if several {
                out.join(&seq.name)
            } else {
                out.clone()
            };
            std::fs::create_dir_all(&dir)
                .with_context(|| format!("cannot create {}", dir.display()))?;
            write_tum(&dir.join("trajectory.tum"), &result.trajectory)?;
            write_tum(&dir.join("trajectory_imu_rate.tum"), &result.imu_rate)?;
            write_timing(&dir.join("timing.csv"), &result.times)?;
        }
        let r = report(&seq, &result, estimator.mono);
        if a.json {
            print_json(&r)?;
        } else {
            eprintln!(
                "{}: {} frames, ATE {} m, {:.2} ms/frame median, reprojection noise {} px",
                r.sequence,
                r.frames,
                fmt(r.ate_rmse_m, 3),
                r.ms_per_frame_median,
                fmt(r.residual_sigma_px_median, 2)
            );
            if let Some(td) = r.time_offset_s {
                eprintln!(
                    "{}: estimated time offset {:.2} ms (t_imu = t_cam + td)",
                    r.sequence,
                    td * 1e3
                );
            }
            if let (Some(deg), Some(m), Some(t)) = (
                r.extrinsic_correction_deg,
                r.extrinsic_correction_m,
                &r.cam0_t_bs_estimated,
            ) {
                eprintln!(
                    "{}: cam0 extrinsics refined by {deg:.3} deg, {:.1} mm; T_BS: {t:?}",
                    r.sequence,
                    m * 1e3
                );
            }
        }
        Ok(r)
    }
}

fn fmt(v: Option<f64>, digits: usize) -> String {
    v.map_or("-".into(), |x| format!("{x:.digits$}"))
}

fn print_table(reports: &[SequenceReport]) {
    println!(
        "{:<24} {:>7} {:>10} {:>12} {:>9} {:>7} {:>10} {:>9}",
        "sequence",
        "frames",
        "ATE [m]",
        "ATE4dof [m]",
        "rot [deg]",
        "resets",
        "ms median",
        "ms p95"
    );
    for r in reports {
        println!(
            "{:<24} {:>7} {:>10} {:>12} {:>9} {:>7} {:>10.2} {:>9.2}",
            r.sequence,
            r.frames,
            fmt(r.ate_rmse_m, 3),
            fmt(r.ate_rmse_posyaw_m, 3),
            fmt(r.rot_rmse_deg, 2),
            r.resets,
            r.ms_per_frame_median,
            r.ms_per_frame_p95
        );
    }
    if reports.len() > 1 {
        let mean = |f: &dyn Fn(&SequenceReport) -> Option<f64>| {
            let v: Vec<f64> = reports.iter().filter_map(f).collect();
            (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64)
        };
        println!(
            "{:<24} {:>7} {:>10} {:>12} {:>9} {:>7} {:>10} {:>9}",
            "average",
            "",
            fmt(mean(&|r| r.ate_rmse_m), 3),
            fmt(mean(&|r| r.ate_rmse_posyaw_m), 3),
            fmt(mean(&|r| r.rot_rmse_deg), 2),
            "",
            fmt(mean(&|r| Some(r.ms_per_frame_median)), 2),
            fmt(mean(&|r| Some(r.ms_per_frame_p95)), 2)
        );
    }
}
