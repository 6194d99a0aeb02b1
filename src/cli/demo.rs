//! The built-in demo: what `rpeod` runs with no arguments.
//!
//! Until the estimator lands, the demo shows what works and checks itself, and says so: the
//! simulator renders a short sequence, which goes through the reader and the player, the
//! evaluation recovers a known transform, and, when the shared data is present, the real EuRoC
//! frames are summarised and the reference evaluation case is compared with the values evo and
//! rpg_trajectory_evaluation print.

use anyhow::Context as _;
use nalgebra::{Isometry3, Vector3};
use rpeod::dataset::trajectory::read_tum;
use rpeod::dataset::{EurocSequence, Event, Player, PlayerOptions, Trajectory};
use rpeod::eval::{AlignMode, EvalOptions, evaluate};
use rpeod::shared::shared_path;
use rpeod::sim::{SimOptions, simulate};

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
    println!("rpeod demo. The VIO estimator is not built yet, so this demo exercises what is:");
    println!("the simulator, EuRoC dataset I/O, the replay player and trajectory evaluation.\n");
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
        seconds: 3.0,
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
        "[2] ground truth moved by a known yaw + translation and scaled by 0.5: sim3 alignment finds scale {:.12} (the inverse), ATE RMSE {:.2e} m",
        ev.report.scale, ev.report.ate_rmse_m
    );
    anyhow::ensure!(
        ev.report.ate_rmse_m < 1e-9,
        "alignment failed to recover a known transform"
    );
    Ok(())
}

fn shared_checks(
    ctx: &Context,
    seq: &std::path::Path,
    eval: &std::path::Path,
) -> anyhow::Result<()> {
    let s = EurocSequence::open(seq, &ctx.config.read_options())?.summary();
    println!(
        "\n[3] real EuRoC frames {}: {} stereo pairs over {:.2} s, IMU {} samples at {:.1} Hz, ground truth: {}",
        s.sequence, s.stereo_pairs, s.duration_s, s.imu_samples, s.imu_rate_hz, s.has_groundtruth
    );
    let gt = read_tum(&eval.join("stamped_groundtruth.txt"))?;
    let est = read_tum(&eval.join("stamped_traj_estimate.txt"))?;
    println!("[4] reference evaluation case V1_02_rpg (a real VI-SLAM estimate):");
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
