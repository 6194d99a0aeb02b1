//! The built-in demo: what `rpeod` runs with no arguments.
//!
//! The main job on a built-in default, checking itself: the simulator renders a short stereo
//! flight, which goes through the reader and the player into the visual-inertial odometry, and
//! the estimate is scored against the simulator's ground truth; the evaluation recovers a known
//! transform; when the shared data is present, the odometry runs on the real V1_01_micro frames
//! and the reference evaluation case is compared with the values evo and
//! rpg_trajectory_evaluation print.

use anyhow::Context as _;
use nalgebra::{Isometry3, Vector3};
use rpeod::dataset::trajectory::read_tum;
use rpeod::dataset::{EurocSequence, Event, Player, PlayerOptions, Trajectory};
use rpeod::eval::{AlignMode, EvalOptions, evaluate};
use rpeod::shared::shared_path;
use rpeod::sim::{SimOptions, simulate};
use rpeod::vio::{RunOptions, RunResult, run_sequence};

use super::Context;

#[derive(clap::Args, Default)]
pub struct Args {}

/// The reference answers of `shared/data/eval/V1_02_rpg` (evo 1.38.1 and rpg_trajectory_evaluation).
const REFERENCE: [(AlignMode, f64); 3] = [
    (AlignMode::Se3, 0.06491964058008368),
    (AlignMode::Sim3, 0.06187063208562845),
    (AlignMode::Posyaw, 0.06544980098966469),
];
const REFERENCE_ROT_DEG: f64 = 3.02124508013928;

pub fn run(ctx: &Context, _args: Args) -> anyhow::Result<()> {
    println!(
        "rpeod demo: stereo visual-inertial odometry on a simulated flight, checked against its"
    );
    println!(
        "ground truth, then (with ../shared) on real EuRoC frames and the evaluation reference.\n"
    );
    self_check(ctx)?;
    match (
        shared_path("data/euroc/V1_01_micro"),
        shared_path("data/eval/V1_02_rpg"),
    ) {
        (Some(seq), Some(eval)) => shared_checks(ctx, &seq, &eval)?,
        _ => println!(
            "\nshared data not found (set RPEOD_SHARED or place it at ../shared): skipping the real-data part"
        ),
    }
    Ok(())
}

fn self_check(ctx: &Context) -> anyhow::Result<()> {
    let dir = tempfile::tempdir().context("cannot create a temporary folder")?;
    let opts = SimOptions {
        seconds: 8.0,
        ..SimOptions::default()
    };
    let sim = simulate(dir.path(), &opts, &|_, _| {})?;
    let seq = EurocSequence::open(dir.path(), &ctx.config.read_options())?;
    let s = seq.summary();
    println!(
        "[1] simulated {} for {} s (rendered in {:.1} s): {} stereo frames, {} IMU samples, path {:.2} m",
        sim.motion, sim.duration_s, sim.elapsed_s, sim.frames, sim.imu_samples, sim.path_length_m
    );
    println!(
        "    read back: {} stereo pairs, {} IMU samples at {:.1} Hz, {} ground-truth rows",
        s.stereo_pairs, s.imu_samples, s.imu_rate_hz, s.groundtruth_rows
    );
    anyhow::ensure!(
        s.stereo_pairs == sim.frames && s.imu_samples == sim.imu_samples,
        "writer/reader round trip lost data"
    );
    let (mut frames, mut imu, mut last_t, mut ordered) = (0usize, 0usize, i64::MIN, true);
    for ev in Player::new(&seq, PlayerOptions::default()) {
        let ev = ev?;
        ordered &= ev.t_ns() >= last_t;
        last_t = ev.t_ns();
        match ev {
            Event::Imu(_) => imu += 1,
            Event::Frame(_) => frames += 1,
        }
    }
    println!("    replayed {frames} frames and {imu} IMU samples, time-ordered: {ordered}");
    anyhow::ensure!(
        ordered && frames == sim.frames,
        "player delivered a wrong stream"
    );

    let vio = run_vio(&seq, ctx)?;
    let ev = evaluate(
        &seq.groundtruth_trajectory(),
        &vio.trajectory,
        &EvalOptions::default(),
    )?;
    let ms: Vec<f64> = vio.times.iter().map(|t| t.total_ms).collect();
    println!(
        "[2] stereo VIO: initialised after {:.2} s, {} poses, ATE RMSE {:.4} m (se3), rotation RMSE {:.3} deg, {} resets, {:.1} ms/frame median",
        vio.initialised_after_s.unwrap_or(f64::NAN),
        vio.trajectory.len(),
        ev.report.ate_rmse_m,
        ev.report.rot_rmse_deg,
        vio.resets,
        median(&ms)
    );
    anyhow::ensure!(
        ev.report.ate_rmse_m < 0.05 && vio.resets == 0,
        "the odometry drifted on the built-in flight"
    );

    // Move the ground truth by a known similarity; the alignment must undo it exactly.
    let gt = seq.groundtruth_trajectory();
    let moved = Isometry3::new(Vector3::new(3.0, -1.0, 0.5), Vector3::new(0.0, 0.0, 1.1));
    let mut est = Trajectory::default();
    for (t, p) in gt.stamps_ns.iter().zip(&gt.poses) {
        let mut q = moved * p;
        q.translation.vector *= 0.5;
        est.push(*t, q);
    }
    let ev = evaluate(
        &gt,
        &est,
        &EvalOptions {
            align: AlignMode::Sim3,
            ..Default::default()
        },
    )?;
    println!(
        "[3] ground truth moved by a known yaw + translation and scaled by 0.5: sim3 alignment finds scale {:.12} (the inverse), ATE RMSE {:.2e} m",
        ev.report.scale, ev.report.ate_rmse_m
    );
    anyhow::ensure!(
        ev.report.ate_rmse_m < 1e-9,
        "alignment failed to recover a known transform"
    );
    Ok(())
}

fn run_vio(seq: &EurocSequence, ctx: &Context) -> anyhow::Result<RunResult> {
    let opts = RunOptions {
        tracker: ctx.config.frontend.tracker_params(),
        estimator: ctx.config.estimator,
        max_frames: None,
    };
    run_sequence(seq, &opts, |_, _| {}).with_context(|| format!("odometry on {}", seq.name))
}

fn median(v: &[f64]) -> f64 {
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    s.get(s.len() / 2).copied().unwrap_or(f64::NAN)
}

fn shared_checks(
    ctx: &Context,
    seq: &std::path::Path,
    eval: &std::path::Path,
) -> anyhow::Result<()> {
    let s = EurocSequence::open(seq, &ctx.config.read_options())?.summary();
    println!(
        "\n[4] real EuRoC frames {}: {} stereo pairs over {:.2} s, IMU {} samples at {:.1} Hz, ground truth: {}",
        s.sequence, s.stereo_pairs, s.duration_s, s.imu_samples, s.imu_rate_hz, s.has_groundtruth
    );
    let gt = read_tum(&eval.join("stamped_groundtruth.txt"))?;
    let est = read_tum(&eval.join("stamped_traj_estimate.txt"))?;
    let vio = run_vio(&EurocSequence::open(seq, &ctx.config.read_options())?, ctx)?;
    let first = vio.trajectory.poses.first().map(|p| p.translation.vector);
    let spread = first.map_or(f64::NAN, |f| {
        vio.trajectory
            .poses
            .iter()
            .map(|p| (p.translation.vector - f).norm())
            .fold(0.0, f64::max)
    });
    println!(
        "    stereo VIO on the still vehicle: initialised after {:.2} s, position spread {:.4} m over {} poses",
        vio.initialised_after_s.unwrap_or(f64::NAN),
        spread,
        vio.trajectory.len()
    );
    println!("[5] reference evaluation case V1_02_rpg (a real VI-SLAM estimate):");
    println!("    alignment  pairs  ATE RMSE [m] ours       reference            rel. diff");
    for (align, reference) in REFERENCE {
        let r = evaluate(
            &gt,
            &est,
            &EvalOptions {
                align,
                ..Default::default()
            },
        )?
        .report;
        println!(
            "    {:<9}  {:>5}  {:<19.17}  {:<19.17}  {:.1e}",
            align.to_string(),
            r.pairs,
            r.ate_rmse_m,
            reference,
            (r.ate_rmse_m - reference).abs() / reference
        );
        if align == AlignMode::Se3 {
            println!(
                "    rotation RMSE after se3: {:.14} deg (reference {REFERENCE_ROT_DEG}, rel. diff {:.1e})",
                r.rot_rmse_deg,
                (r.rot_rmse_deg - REFERENCE_ROT_DEG).abs() / REFERENCE_ROT_DEG
            );
        }
    }
    Ok(())
}
