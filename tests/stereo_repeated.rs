//! Stereo that cannot make things worse: on a room whose surfaces repeat a motif (the stereo
//! matcher's worst case, `simulate --repeated-texture`), the stereo VIO's ATE and rotation error
//! are at most the mono VIO's on the same flight.

mod common;

use rpeod::dataset::EurocSequence;
use rpeod::estimator::EstimatorParams;
use rpeod::eval::{AlignMode, EvalOptions, evaluate};
use rpeod::frontend::TrackerParams;
use rpeod::sim::{Faults, SimOptions};
use rpeod::vio::{RunOptions, run_sequence};

/// (ATE m, rotation RMSE deg, resets) of one run.
fn run(seq: &EurocSequence, mono: bool) -> (f64, f64, u32) {
    let opts = RunOptions {
        tracker: TrackerParams {
            stereo: !mono,
            ..TrackerParams::default()
        },
        estimator: EstimatorParams {
            mono,
            ..EstimatorParams::default()
        },
        max_frames: None,
    };
    let r = run_sequence(seq, &opts, |_, _| {}).unwrap();
    let eval = evaluate(
        &seq.groundtruth_trajectory(),
        &r.trajectory,
        &EvalOptions {
            align: AlignMode::Se3,
            ..EvalOptions::default()
        },
    )
    .unwrap();
    (eval.report.ate_rmse_m, eval.report.rot_rmse_deg, r.resets)
}

#[test]
fn stereo_is_no_worse_than_mono_on_repeated_texture() {
    let Some((_dir, seq)) = common::simulated_flight(SimOptions {
        seconds: 8.0,
        faults: Faults {
            repeated_texture: true,
            ..Faults::default()
        },
        ..SimOptions::default()
    }) else {
        return;
    };
    let (s_ate, s_rot, s_resets) = run(&seq, false);
    let (m_ate, m_rot, m_resets) = run(&seq, true);
    eprintln!(
        "8 s vicon-easy, repeated texture: stereo ATE {:.2} cm, rot {s_rot:.3} deg, {s_resets} resets; \
         mono ATE {:.2} cm, rot {m_rot:.3} deg, {m_resets} resets",
        s_ate * 100.0,
        m_ate * 100.0
    );
    assert!(s_ate <= m_ate, "stereo ATE {s_ate} m > mono {m_ate} m");
    assert!(
        s_rot <= m_rot,
        "stereo rotation RMSE {s_rot} deg > mono {m_rot} deg"
    );
    assert_eq!(s_resets, 0);
}
