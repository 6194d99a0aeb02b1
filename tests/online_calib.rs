//! Online calibration end to end (`[estimator] estimate_time_offset`, `estimate_extrinsics`):
//! short simulated flights written with a known camera-IMU time offset or a known error in the
//! cameras' `T_BS`, estimated against the simulator's truth.

mod common;

use nalgebra::Isometry3;
use rpeod::dataset::{EurocSequence, ReadOptions};
use rpeod::estimator::EstimatorParams;
use rpeod::eval::{AlignMode, EvalOptions, evaluate};
use rpeod::frontend::TrackerParams;
use rpeod::sim::scenarios::Scenario;
use rpeod::sim::{MotionSource, SimOptions, euroc_stereo};
use rpeod::vio::{RunOptions, RunResult, run_sequence};

/// A 10 s simulated flight (`None`: skipped). vicon-fast turns and accelerates enough to
/// observe both the offset and the extrinsics within seconds.
fn flight(opts: SimOptions) -> Option<(tempfile::TempDir, EurocSequence)> {
    flight_of(Scenario::ViconFast, opts)
}

fn flight_of(scenario: Scenario, opts: SimOptions) -> Option<(tempfile::TempDir, EurocSequence)> {
    common::simulated_flight(SimOptions {
        motion: MotionSource::Scenario(scenario),
        seconds: 10.0,
        ..opts
    })
}

fn run(seq: &EurocSequence, estimator: EstimatorParams) -> (RunResult, f64) {
    let opts = RunOptions {
        tracker: TrackerParams::default(),
        estimator,
        max_frames: None,
    };
    let r = run_sequence(seq, &opts, |_, _| {}).unwrap();
    let eval = EvalOptions {
        align: AlignMode::Se3,
        ..EvalOptions::default()
    };
    // Too few estimates to evaluate count as infinitely wrong.
    let ate = evaluate(&seq.groundtruth_trajectory(), &r.trajectory, &eval)
        .map_or(f64::INFINITY, |e| e.report.ate_rmse_m);
    (r, ate)
}

/// Rotation angle (deg) and translation (m) between two extrinsics.
fn extrinsic_error(a: &Isometry3<f64>, b: &Isometry3<f64>) -> (f64, f64) {
    (
        a.rotation.angle_to(&b.rotation).to_degrees(),
        (a.translation.vector - b.translation.vector).norm(),
    )
}

#[test]
fn time_offset_of_10_ms_is_recovered() {
    let td = 0.010;
    let Some((_dir, seq)) = flight(SimOptions {
        time_offset_s: td,
        ..SimOptions::default()
    }) else {
        return;
    };
    // Sign convention: the camera is stamped td early (t_imu = t_cam + td).
    let first_cam = seq.stereo_pairs[0].t_ns;
    let first_imu = seq.imu.as_ref().unwrap().samples[0].t_ns;
    assert_eq!(first_imu - first_cam, 10_000_000);

    let (off, ate_off) = run(&seq, EstimatorParams::default());
    assert_eq!(off.calibration.time_offset_s, None);
    let (on, ate_on) = run(
        &seq,
        EstimatorParams {
            estimate_time_offset: true,
            ..EstimatorParams::default()
        },
    );
    assert_eq!((off.resets, on.resets), (0, 0));
    let est = on.calibration.time_offset_s.unwrap();
    eprintln!(
        "10 s vicon-fast, td 10 ms: estimated {:.3} ms; ATE {:.4} m estimated, {:.4} m not",
        est * 1e3,
        ate_on,
        ate_off
    );
    assert!((est - td).abs() < 1e-3, "td estimated {est} s, true {td} s");
    assert!(ate_on < 0.5 * ate_off, "ATE {ate_on} m on, {ate_off} m off");

    // The offset configured, not estimated: frames move to the IMU clock by it.
    let (fixed, ate_fixed) = run(
        &seq,
        EstimatorParams {
            time_offset_s: td,
            ..EstimatorParams::default()
        },
    );
    eprintln!("... with time_offset_s = 0.010 fixed: ATE {ate_fixed:.4} m");
    assert_eq!(fixed.resets, 0);
    assert!(ate_fixed < 0.5 * ate_off, "ATE {ate_fixed} m fixed");
    // An offset beyond the frame interval (wrong: the window may reset): frames wait for their
    // IMU, in order, rather than being replaced by the next.
    let (far, _) = run(
        &seq,
        EstimatorParams {
            time_offset_s: 0.08,
            ..EstimatorParams::default()
        },
    );
    eprintln!(
        "... with time_offset_s = 0.080 fixed: {} frames estimated, {} resets",
        far.trajectory.len(),
        far.resets
    );
    assert!(
        far.trajectory.len() + 40 >= on.trajectory.len(),
        "{} of {} frames estimated with an 80 ms offset",
        far.trajectory.len(),
        on.trajectory.len()
    );
}

/// Real sensor data: the real V1_02 IMU (its noise, biases and timing), stereo rendered along its
/// ground truth with the camera stamped 10 ms early. The ground truth itself is not quite on the
/// IMU's clock: the same flight rendered without an offset estimates a negative offset of a
/// couple of ms (a simulated IMU: none; `BENCHMARKS.md`), so the estimate here sits short of
/// 10 ms, and the test asks it to be where the data put it from two starts 10 ms apart.
#[test]
fn time_offset_on_the_real_imu() {
    let Some(v102) = common::shared("data/imu/V1_02_40s") else {
        return;
    };
    let Some((_dir, seq)) = common::simulated_flight(SimOptions {
        motion: MotionSource::Trajectory(v102.join("mav0/state_groundtruth_estimate0/data.csv")),
        imu_from: Some(v102),
        seconds: 15.0,
        time_offset_s: 0.010,
        ..SimOptions::default()
    }) else {
        return;
    };
    // No solve clock: the same result on any machine.
    let base = EstimatorParams {
        max_solve_ms: 0.0,
        ..EstimatorParams::default()
    };
    let estimating = EstimatorParams {
        estimate_time_offset: true,
        ..base
    };
    let (off, ate_off) = run(&seq, base);
    let (on, ate_on) = run(&seq, estimating);
    let (from10, _) = run(
        &seq,
        EstimatorParams {
            time_offset_s: 0.010,
            ..estimating
        },
    );
    assert_eq!((off.resets, on.resets, from10.resets), (0, 0, 0));
    let est = on.calibration.time_offset_s.unwrap();
    let est10 = from10.calibration.time_offset_s.unwrap();
    eprintln!(
        "15 s real-IMU V1_02, td 10 ms: estimated {:.3} ms from 0, {:.3} ms from 10 ms; ATE {ate_on:.4} m estimated, {ate_off:.4} m not",
        est * 1e3,
        est10 * 1e3
    );
    assert!(
        (est - est10).abs() < 0.5e-3,
        "{est} s from 0, {est10} s from 10 ms"
    );
    assert!(
        (est - 0.010).abs() < 3e-3,
        "td estimated {est} s, 10 ms written"
    );
    assert!(ate_on < 0.5 * ate_off, "ATE {ate_on} m on, {ate_off} m off");
}

#[test]
fn time_offset_survives_a_gentle_start() {
    // vicon-easy starts moving slowly: where the image barely moves the offset is held (without
    // the hold it ran far off there), and recovered once the tracks are fast enough.
    let Some((_dir, seq)) = flight_of(
        Scenario::ViconEasy,
        SimOptions {
            time_offset_s: 0.010,
            ..SimOptions::default()
        },
    ) else {
        return;
    };
    let (on, ate_on) = run(
        &seq,
        EstimatorParams {
            estimate_time_offset: true,
            ..EstimatorParams::default()
        },
    );
    assert_eq!(on.resets, 0);
    let est = on.calibration.time_offset_s.unwrap();
    eprintln!(
        "10 s vicon-easy, td 10 ms: estimated {:.3} ms over {} of {} frames; ATE {ate_on:.4} m",
        est * 1e3,
        on.trajectory.len(),
        seq.stereo_pairs.len()
    );
    assert!(on.trajectory.len() + 15 >= seq.stereo_pairs.len());
    assert!((est - 0.010).abs() < 1.5e-3, "td estimated {est} s");
}

#[test]
fn extrinsic_error_of_1_deg_1_cm_is_reduced() {
    let Some((_dir, seq)) = flight(SimOptions {
        extrinsic_error_deg: 1.0,
        extrinsic_error_m: 0.01,
        ..SimOptions::default()
    }) else {
        return;
    };
    let truth = euroc_stereo().map(|c| c.t_b_s);
    let written = [
        seq.cam0.as_ref().unwrap().calib.t_b_s,
        seq.cam1.as_ref().unwrap().calib.t_b_s,
    ];
    let (deg0, m0) = extrinsic_error(&written[0], &truth[0]);
    assert!((deg0 - 1.0).abs() < 1e-6 && (m0 - 0.01).abs() < 1e-9);
    // cam1 is written rigidly attached to cam0 (the estimator's model).
    let rigid = extrinsic_error(
        &(written[0].inverse() * written[1]),
        &(truth[0].inverse() * truth[1]),
    );
    assert!(rigid.0 < 1e-6 && rigid.1 < 1e-9);

    let (off, ate_off) = run(&seq, EstimatorParams::default());
    assert_eq!(off.calibration.t_b_c0, None);
    let (on, ate_on) = run(
        &seq,
        EstimatorParams {
            estimate_extrinsics: true,
            ..EstimatorParams::default()
        },
    );
    assert_eq!((off.resets, on.resets), (0, 0));
    let refined = on.calibration.t_b_c0.unwrap();
    let (deg, m) = extrinsic_error(&refined, &truth[0]);
    eprintln!(
        "10 s vicon-fast, T_BS off by 1 deg / 10 mm: refined to {deg:.4} deg / {:.2} mm from the \
         truth (moved {:.3} deg / {:.2} mm); ATE {ate_on:.4} m refined, {ate_off:.4} m not",
        m * 1e3,
        on.calibration.extrinsic_correction_deg.unwrap(),
        on.calibration.extrinsic_correction_m.unwrap() * 1e3
    );
    assert!(deg < 0.25 * deg0, "rotation error {deg} deg (was {deg0})");
    assert!(m < 0.5 * m0, "translation error {m} m (was {m0})");
    assert!(ate_on < ate_off, "ATE {ate_on} m on, {ate_off} m off");
}

#[test]
fn calibration_is_held_at_rest() {
    // The real V1_01_micro, held still: neither is observable, and without the hold the
    // extrinsics drift away from the calibration.
    let Some(dir) = common::shared("data/euroc/V1_01_micro") else {
        return;
    };
    let seq = EurocSequence::open(&dir, &ReadOptions::default()).unwrap();
    let (r, _) = run(
        &seq,
        EstimatorParams {
            estimate_time_offset: true,
            estimate_extrinsics: true,
            ..EstimatorParams::default()
        },
    );
    assert_eq!(r.resets, 0);
    let c = r.calibration;
    let (td, deg, m) = (
        c.time_offset_s.unwrap(),
        c.extrinsic_correction_deg.unwrap(),
        c.extrinsic_correction_m.unwrap(),
    );
    eprintln!(
        "V1_01_micro at rest: td {:.4} ms, extrinsics moved {deg:.4} deg / {:.3} mm",
        td * 1e3,
        m * 1e3
    );
    assert!(td.abs() < 1e-4 && deg < 0.01 && m < 1e-4);
}
