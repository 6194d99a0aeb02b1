//! `rpeod eval --gt FILE --est FILE`: the numbers evo and rpg_trajectory_evaluation print.

use std::path::{Path, PathBuf};

use anyhow::Context as _;
use rpeod::dataset::{Trajectory, trajectory::read_trajectory};
use rpeod::eval::{AlignMode, EvalOptions, EvalReport, RpeUnit, evaluate, plot::plot_evaluation};
use rpeod::types::s_to_ns;

use super::{Context, print_json};

#[derive(clap::Args)]
pub struct Args {
    /// Ground truth: TUM file, EuRoC ground-truth CSV, or an ASL sequence folder.
    #[arg(long, value_name = "FILE")]
    pub gt: PathBuf,
    /// Estimate: TUM file or EuRoC-style CSV.
    #[arg(long, value_name = "FILE")]
    pub est: PathBuf,
    /// Alignment (default from [eval] align: se3).
    #[arg(long, value_enum)]
    pub align: Option<AlignMode>,
    /// Maximum timestamp difference of a pair, seconds (default 0.01).
    #[arg(long, value_name = "S")]
    pub max_diff: Option<f64>,
    /// Added to the estimate's timestamps, seconds.
    #[arg(long, value_name = "S", allow_hyphen_values = true)]
    pub offset: Option<f64>,
    /// RPE delta (0 disables).
    #[arg(long, value_name = "X")]
    pub rpe_delta: Option<f64>,
    /// RPE delta unit.
    #[arg(long, value_enum)]
    pub rpe_unit: Option<RpeUnit>,
    /// Pick RPE pairs (delta in m) along the ground truth, not the estimate (evo's
    /// --pairs_from_reference).
    #[arg(long)]
    pub rpe_pairs_from_reference: bool,
    /// Draw the aligned estimate over the ground truth (top view) and the error over time
    /// to this .svg or .png file.
    #[arg(long, value_name = "FILE")]
    pub plot: Option<PathBuf>,
    /// Print one JSON object instead of text.
    #[arg(long)]
    pub json: bool,
}

fn read_gt(path: &Path, ctx: &Context) -> anyhow::Result<Trajectory> {
    if path.is_dir() {
        let seq = ctx.open_sequence(path)?;
        let t = seq.groundtruth_trajectory();
        anyhow::ensure!(
            !t.is_empty(),
            "{}: the sequence has no state_groundtruth_estimate0/data.csv",
            path.display()
        );
        Ok(t)
    } else {
        Ok(read_trajectory(path)?)
    }
}

pub fn run(ctx: &Context, args: Args) -> anyhow::Result<()> {
    let cfg = &ctx.config.eval;
    let max_diff = args.max_diff.unwrap_or(cfg.max_diff_s);
    anyhow::ensure!(
        max_diff.is_finite() && max_diff > 0.0,
        "--max-diff must be a positive number of seconds"
    );
    let offset = args.offset.unwrap_or(cfg.offset_s);
    anyhow::ensure!(
        offset.is_finite(),
        "--offset must be a finite number of seconds"
    );
    let rpe_delta = args.rpe_delta.unwrap_or(cfg.rpe_delta);
    anyhow::ensure!(
        rpe_delta.is_finite() && rpe_delta >= 0.0,
        "--rpe-delta must be >= 0"
    );
    let opts = EvalOptions {
        align: args.align.unwrap_or(cfg.align),
        max_diff_ns: s_to_ns(max_diff),
        offset_ns: s_to_ns(offset),
        rpe: (rpe_delta > 0.0).then_some((rpe_delta, args.rpe_unit.unwrap_or(cfg.rpe_unit))),
        rpe_pairs_from_gt: args.rpe_pairs_from_reference || cfg.rpe_pairs_from_reference,
    };
    let gt = read_gt(&args.gt, ctx).context("cannot read the ground truth")?;
    let est = read_trajectory(&args.est).context("cannot read the estimate")?;
    let ev = evaluate(&gt, &est, &opts).with_context(|| {
        format!(
            "cannot evaluate {} against {}",
            args.est.display(),
            args.gt.display()
        )
    })?;
    if let Some(p) = &args.plot {
        let title = args
            .est
            .file_name()
            .map_or_else(String::new, |n| n.to_string_lossy().into_owned());
        plot_evaluation(&ev, p, &title).context("cannot draw the plot")?;
        tracing::info!("plot written to {}", p.display());
    }
    if args.json {
        print_json(&ev.report)
    } else {
        print_report(&ev.report);
        Ok(())
    }
}

/// The human-readable table.
pub fn print_report(r: &EvalReport) {
    println!(
        "pairs        {} (ground truth {} poses, estimate {}; max diff {} s, offset {} s, span {:.2} s)",
        r.pairs, r.gt_poses, r.est_poses, r.max_diff_s, r.offset_s, r.matched_span_s
    );
    println!("alignment    {}  scale {:.6}", r.align, r.scale);
    println!(
        "ATE [m]      rmse {:.6}  mean {:.6}  median {:.6}  std {:.6}  min {:.6}  max {:.6}",
        r.ate_rmse_m, r.ate_mean_m, r.ate_median_m, r.ate_std_m, r.ate_min_m, r.ate_max_m
    );
    println!(
        "rot [deg]    rmse {:.6}  mean {:.6}  max {:.6}",
        r.rot_rmse_deg, r.rot_mean_deg, r.rot_max_deg
    );
    if let Some(p) = &r.rpe {
        let unit = match p.unit {
            RpeUnit::Frames => "frames",
            RpeUnit::Meters => "m",
        };
        println!(
            "RPE ({} {unit}, {} pairs)  trans rmse {:.6} m  mean {:.6} m  max {:.6} m  rot rmse {:.6} deg",
            p.delta, p.pairs, p.trans_rmse_m, p.trans_mean_m, p.trans_max_m, p.rot_rmse_deg
        );
    }
}
