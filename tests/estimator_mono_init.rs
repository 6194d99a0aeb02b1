//! The monocular estimator started in flight: a short simulated vicon-easy flight trimmed to
//! begin 3 s in (1.3 m/s, past the 1 s hover and the take-off), where the old "moving" start
//! (tilt from the mean specific force, zero velocity with a 1 m/s prior) left the scale wrong.
//! The visual-inertial alignment (`estimator::vi_align`) must initialise within a bound and
//! keep the ATE down.

mod common;

use rpeod::dataset::{EurocSequence, ReadOptions};
use rpeod::estimator::EstimatorParams;
use rpeod::eval::{AlignMode, EvalOptions, evaluate};
use rpeod::frontend::TrackerParams;
use rpeod::sim::{SimOptions, simulate};
use rpeod::vio::{RunOptions, run_sequence};

fn run_mono(seq: &EurocSequence, mono_align: bool) -> (f64, Option<f64>, u32, usize) {
    let opts = RunOptions {
        tracker: TrackerParams {
            stereo: false,
            ..TrackerParams::default()
        },
        estimator: EstimatorParams {
            mono: true,
            mono_align,
            ..EstimatorParams::default()
        },
        max_frames: None,
    };
    let r = run_sequence(seq, &opts, |_, _| {}).unwrap();
    let eval = EvalOptions {
        align: AlignMode::Se3,
        ..EvalOptions::default()
    };
    let ate = evaluate(&seq.groundtruth_trajectory(), &r.trajectory, &eval)
        .unwrap()
        .report
        .ate_rmse_m;
    (ate, r.initialised_after_s, r.resets, r.trajectory.len())
}

#[test]
fn mono_moving_start_initialises_by_alignment() {
    let Some(photos) = common::shared("data/images") else {
        return;
    };
    let full = tempfile::tempdir().unwrap();
    simulate(
        full.path(),
        &SimOptions {
            seconds: 13.0,
            photos: Some(photos),
            ..SimOptions::default()
        },
        &|_, _| {},
    )
    .unwrap();
    let trimmed = tempfile::tempdir().unwrap();
    common::trim_euroc(full.path(), trimmed.path(), 3.0);
    let seq = EurocSequence::open(trimmed.path(), &ReadOptions::default()).unwrap();
    let frames = seq.cam0.as_ref().unwrap().frames.len();
    let (ate, init, resets, estimated) = run_mono(&seq, true);
    eprintln!(
        "10 s vicon-easy from 3 s, mono + alignment: ATE {ate:.4} m, initialised after {init:?} s, \
         {resets} resets, {estimated} of {frames} frames"
    );
    // For comparison (not run here to keep the test short): the weak-prior moving start
    // (`mono_align = false`) is far worse on this flight (`BENCHMARKS.md`).
    let init = init.expect("initialised");
    assert!(init <= 1.5, "initialised after {init} s");
    assert_eq!(resets, 0);
    assert!(
        estimated + 35 >= frames,
        "{estimated} of {frames} estimated"
    );
    assert!(ate < 0.06, "ATE {ate} m");
}
