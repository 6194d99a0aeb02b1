//! The sliding-window estimator end to end: a short simulated flight (stereo and mono) against
//! its ground truth, the real V1_01_micro sequence at rest, resets and bad IMU input.

mod common;

use rpeod::dataset::{EurocSequence, ReadOptions};
use rpeod::estimator::EstimatorParams;
use rpeod::estimator::static_init::tilt_error_deg;
use rpeod::eval::{AlignMode, EvalOptions, evaluate};
use rpeod::frontend::TrackerParams;
use rpeod::sim::SimOptions;
use rpeod::vio::{RunOptions, RunResult, run_sequence};

fn run(seq: &EurocSequence, mono: bool) -> RunResult {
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
    run_sequence(seq, &opts, |_, _| {}).unwrap()
}

fn ate(seq: &EurocSequence, r: &RunResult) -> f64 {
    let opts = EvalOptions {
        align: AlignMode::Se3,
        ..EvalOptions::default()
    };
    evaluate(&seq.groundtruth_trajectory(), &r.trajectory, &opts)
        .unwrap()
        .report
        .ate_rmse_m
}

#[test]
fn short_simulated_flight_stereo_and_mono() {
    let Some((dir, seq)) = common::simulated_flight(SimOptions {
        seconds: 8.0,
        ..SimOptions::default()
    }) else {
        return;
    };
    let frames = seq.stereo_pairs.len();
    for (mono, bound) in [(false, 0.03), (true, 0.08)] {
        let r = run(&seq, mono);
        let e = ate(&seq, &r);
        eprintln!(
            "8 s vicon-easy {}: ATE {e:.4} m over {} of {frames} frames, {} resets",
            if mono { "mono" } else { "stereo" },
            r.trajectory.len(),
            r.resets
        );
        assert_eq!(r.resets, 0);
        assert!(r.initialised_after_s.unwrap() <= 1.0);
        assert!(
            r.trajectory.len() + 15 >= frames,
            "{} estimated",
            r.trajectory.len()
        );
        assert!(e < bound, "ATE {e} m >= {bound} m");
        // The IMU-rate output covers the flight at ~10x the frame rate.
        assert!(r.imu_rate.len() > 8 * r.trajectory.len());
        // Every estimate is finite and its covariance is positive where known.
        for o in &r.outputs {
            assert!(o.state.position.iter().all(|x| x.is_finite()));
            assert!(o.position_var.iter().all(|v| v.is_nan() || *v > 0.0));
        }
    }
    // The CLI's report carries the keys and the covariance's consistency.
    let out = common::rpeod(&["-q", "euroc", dir.path().to_str().unwrap(), "--json"]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_str(common::stdout(&out).trim()).unwrap();
    for key in [
        "sequence",
        "frames",
        "initialized_after_s",
        "ate_rmse_m",
        "ate_rmse_posyaw_m",
        "rot_rmse_deg",
        "resets",
        "ms_per_frame_median",
        "ms_per_frame_p95",
    ] {
        assert!(!v[key].is_null(), "{key} missing in {v}");
    }
    let nees = v["position_nees_mean"].as_f64().unwrap();
    let inside = v["position_within_3_sigma"].as_f64().unwrap();
    eprintln!(
        "8 s vicon-easy stereo, CLI: position NEES mean {nees:.1}, {inside:.3} within 3 sigma"
    );
    assert!((0.0..=1.0).contains(&inside));
    // The tracks' noise after the solve: small, the simulator's images are clean.
    let sigma = v["residual_sigma_px_median"].as_f64().unwrap();
    assert!(sigma > 0.01 && sigma < 0.5, "residual sigma {sigma} px");
    // 3 is consistent; a covariance read from the last damped LM factorisation fails this bound
    // (`BENCHMARKS.md`, covariance consistency).
    assert!(nees.is_finite() && nees > 0.0 && nees < 12.0, "NEES {nees}");
}

#[test]
fn v1_01_micro_at_rest() {
    let Some(dir) = common::shared("data/euroc/V1_01_micro") else {
        return;
    };
    let seq = EurocSequence::open(&dir, &ReadOptions::default()).unwrap();
    let r = run(&seq, false);
    assert_eq!(r.resets, 0);
    let init = r.initialised_after_s.unwrap();
    assert!(init <= 1.0, "initialised after {init} s");
    let first = r.trajectory.poses[0].translation.vector;
    let spread = r
        .trajectory
        .poses
        .iter()
        .map(|p| (p.translation.vector - first).norm())
        .fold(0.0, f64::max);
    let gt = seq.groundtruth_trajectory();
    let pairs = rpeod::eval::associate(&gt.stamps_ns, &r.trajectory.stamps_ns, 10_000_000, 0);
    let tilt = pairs
        .iter()
        .map(|&(g, e)| tilt_error_deg(&gt.poses[g].rotation, &r.trajectory.poses[e].rotation))
        .fold(0.0, f64::max);
    eprintln!(
        "V1_01_micro: initialised after {init:.2} s, position spread {spread:.4} m, max tilt error {tilt:.2} deg over {} frames",
        r.trajectory.len()
    );
    assert!(spread < 0.01, "the still vehicle moved {spread} m");
    // Rest cannot separate tilt from the accelerometer bias (ground truth: 0.55 m/s^2 across
    // gravity, 3.2 deg): the bound is what the data allows, not the 0.5 deg wanted.
    assert!(tilt < 3.5, "tilt error {tilt} deg");
}

#[test]
fn requested_reset_is_counted_and_recovers() {
    let Some(dir) = common::shared("data/euroc/V1_01_micro") else {
        return;
    };
    let seq = EurocSequence::open(&dir, &ReadOptions::default()).unwrap();
    let cam0 = &seq.cam0.as_ref().unwrap().calib;
    let cam1 = &seq.cam1.as_ref().unwrap().calib;
    let imu = seq.imu.as_ref().unwrap();
    let params = rpeod::imu::PreintegrationParams::from_calibration(imu.calib.as_ref().unwrap());
    let mut vio = rpeod::vio::Vio::new(
        TrackerParams::default(),
        EstimatorParams::default(),
        cam0,
        Some(cam1),
        params,
    );
    let mut outputs = 0;
    let mut frames = 0;
    let player = rpeod::dataset::Player::new(&seq, Default::default());
    for ev in player {
        match ev.unwrap() {
            rpeod::dataset::Event::Imu(mut s) => {
                // A NaN sample in the middle must be skipped, not poison the window.
                if frames == 40 {
                    s.accel.x = f64::NAN;
                }
                if vio.push_imu(&s).unwrap().0.is_some() {
                    outputs += 1;
                }
            }
            rpeod::dataset::Event::Frame(f) => {
                frames += 1;
                if frames == 50 {
                    vio.estimator_mut().request_reset();
                }
                let right = f.cam1.as_ref().map(|i| i.as_raw().as_slice());
                if let Some(o) = vio.push_frame(f.t_ns, f.cam0.as_raw(), right).unwrap() {
                    outputs += 1;
                    assert!(o.state.position.iter().all(|x| x.is_finite()));
                    if frames > 50 {
                        assert_eq!(o.resets, 1);
                    }
                }
            }
        }
    }
    assert_eq!(vio.estimator().resets(), 1);
    assert_eq!(
        vio.estimator().last_reset(),
        Some(rpeod::estimator::ResetReason::Requested)
    );
    assert!(outputs > 60, "{outputs} estimates");
}
