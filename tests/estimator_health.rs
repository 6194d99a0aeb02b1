//! Failure detection and resets on a short real-IMU flight (V1_02's IMU, stereo rendered along
//! its ground truth; at rest for 3.5 s, then 0.3-0.7 m/s): a provoked divergence is detected
//! within 1 s and the estimate recovers from the last good state; a requested reset at speed
//! (the service's SIGUSR1 path) resets once and keeps a plausible velocity.

mod common;

use std::path::PathBuf;
use std::sync::OnceLock;

use nalgebra::Vector3;
use rpeod::dataset::{EurocSequence, Event, Player};
use rpeod::estimator::{EstimatorOutput, EstimatorParams, ResetReason, Rig};
use rpeod::frontend::{FrameFeatures, Tracker, TrackerParams};
use rpeod::imu::PreintegrationParams;
use rpeod::sim::{MotionSource, SimOptions};
use rpeod::types::TimestampNs;
use rpeod::vio::VioCore;

const SECONDS: f64 = 7.5;

/// The flight, rendered once per test binary into the target's scratch folder.
fn flight() -> Option<EurocSequence> {
    static DIR: OnceLock<Option<PathBuf>> = OnceLock::new();
    let dir = DIR.get_or_init(|| {
        let imu = common::shared("data/imu/V1_02_40s")?;
        let photos = common::shared("data/images")?;
        let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("estimator_health_v1_02");
        let _ = std::fs::remove_dir_all(&dir);
        let opts = SimOptions {
            motion: MotionSource::Trajectory(imu.join("mav0/state_groundtruth_estimate0/data.csv")),
            seconds: SECONDS,
            imu_from: Some(imu),
            photos: Some(photos),
            ..SimOptions::default()
        };
        rpeod::sim::simulate(&dir, &opts, &|_, _| {}).unwrap();
        Some(dir)
    });
    Some(EurocSequence::open(dir.as_ref()?, &Default::default()).unwrap())
}

/// What to do to the data on its way into the estimator.
#[derive(Clone, Copy)]
enum Fault {
    None,
    /// Add this specific force (body frame, m/s^2) to every IMU sample in `[from, to)` ns.
    Imu(TimestampNs, TimestampNs, Vector3<f64>),
    /// Move every cam1 observation of the frames in `[from, to)` by this much along x
    /// (normalised image plane): wrong stereo matches, hence wrong depths.
    Stereo(TimestampNs, TimestampNs, f64),
    /// Request a reset at the first frame at or after this time.
    Reset(TimestampNs),
}

struct Run {
    /// Every frame estimate.
    outputs: Vec<EstimatorOutput>,
    resets: u32,
    last_reset: Option<ResetReason>,
}

fn run(seq: &EurocSequence, fault: Fault) -> Run {
    let cam0 = &seq.cam0.as_ref().unwrap().calib;
    let cam1 = &seq.cam1.as_ref().unwrap().calib;
    let imu = seq.imu.as_ref().unwrap();
    let imu_params = PreintegrationParams::from_calibration(imu.calib.as_ref().unwrap());
    let params = EstimatorParams {
        max_solve_ms: 0.0,
        ..EstimatorParams::default()
    };
    let mut tracker = Tracker::new(TrackerParams::default(), cam0, Some(cam1));
    let mut core = VioCore::new(params, Rig::from_calibration(cam0, Some(cam1)), imu_params);
    let mut ff = FrameFeatures::default();
    let mut outputs = Vec::new();
    let mut reset_done = false;
    for ev in Player::new(seq, Default::default()) {
        match ev.unwrap() {
            Event::Imu(mut s) => {
                if let Fault::Imu(from, to, da) = fault
                    && (from..to).contains(&s.t_ns)
                {
                    s.accel += da;
                }
                if let (Some(o), _) = core.push_imu(&s).unwrap() {
                    outputs.push(o);
                }
            }
            Event::Frame(f) => {
                let right = f.cam1.as_ref().map(|i| i.as_raw().as_slice());
                tracker
                    .process(f.t_ns, f.cam0.as_raw(), right, &mut ff)
                    .unwrap();
                match fault {
                    Fault::Stereo(from, to, dx) if (from..to).contains(&f.t_ns) => {
                        for o in ff.obs.iter_mut().filter(|o| o.cam == 1) {
                            o.x += dx;
                        }
                    }
                    Fault::Reset(at) if f.t_ns >= at && !reset_done => {
                        reset_done = true;
                        core.estimator_mut().request_reset();
                    }
                    _ => {}
                }
                if let Some(o) = core.push_frame(&ff).unwrap() {
                    outputs.push(o);
                }
            }
        }
    }
    Run {
        outputs,
        resets: core.estimator().resets(),
        last_reset: core.estimator().last_reset(),
    }
}

/// Ground-truth position and velocity at `t_ns` (nearest sample).
fn truth(seq: &EurocSequence, t_ns: TimestampNs) -> (Vector3<f64>, Vector3<f64>) {
    let gt = seq.groundtruth.as_ref().unwrap();
    let k = gt.partition_point(|s| s.t_ns < t_ns).min(gt.len() - 1);
    (gt[k].pose.translation.vector, gt[k].velocity.unwrap())
}

/// The estimate's position error against the truth, both taken relative to their values at
/// the first estimate (the world frames share gravity; the start's yaw is the truth's only
/// up to the estimator's gauge, so the error is of the horizontal distance and the height).
fn position_error(seq: &EurocSequence, first: &EstimatorOutput, o: &EstimatorOutput) -> f64 {
    let (p0, _) = truth(seq, first.t_ns);
    let (p, _) = truth(seq, o.t_ns);
    let d_true = p - p0;
    let d_est = o.state.position - first.state.position;
    let h = |v: Vector3<f64>| v.xy().norm();
    (h(d_true) - h(d_est)).hypot(d_true.z - d_est.z)
}

fn start_ns(seq: &EurocSequence) -> TimestampNs {
    seq.stereo_pairs[0].t_ns
}

fn s_to_ns(s: f64) -> TimestampNs {
    (s * 1e9) as TimestampNs
}

#[test]
fn clean_flight_does_not_reset() {
    let Some(seq) = flight() else {
        return;
    };
    let r = run(&seq, Fault::None);
    let first = r.outputs[0];
    let worst = r
        .outputs
        .iter()
        .map(|o| position_error(&seq, &first, o))
        .fold(0.0, f64::max);
    eprintln!(
        "clean {SECONDS} s real-IMU flight: {} estimates, {} resets, worst position error {worst:.3} m",
        r.outputs.len(),
        r.resets
    );
    assert_eq!(r.resets, 0, "{:?}", r.last_reset);
    assert!(worst < 0.1, "worst position error {worst} m");
}

/// The velocity's error against the truth in the gauge-free components (horizontal speed and
/// vertical velocity: the estimate's world yaw is its own).
fn velocity_error(seq: &EurocSequence, o: &EstimatorOutput) -> f64 {
    let (_, v) = truth(seq, o.t_ns);
    let e = o.state.velocity;
    (e.xy().norm() - v.xy().norm()).hypot(e.z - v.z)
}

/// Time of the first estimate after the first reset (the reset happened at the frame before).
fn first_reset_ns(r: &Run) -> Option<TimestampNs> {
    r.outputs.iter().find(|o| o.resets > 0).map(|o| o.t_ns)
}

/// The worst velocity error and the last position error (against the truth, see
/// [`position_error`]) of the estimates from `from_ns` on.
fn errors_from(seq: &EurocSequence, r: &Run, from_ns: TimestampNs) -> (f64, f64) {
    let first = r.outputs[0];
    let mut worst_v = 0.0f64;
    for o in r.outputs.iter().filter(|o| o.t_ns >= from_ns) {
        worst_v = worst_v.max(velocity_error(seq, o));
    }
    let last = r.outputs.last().unwrap();
    (worst_v, position_error(seq, &first, last))
}

#[test]
fn provoked_divergence_is_detected_within_a_second_and_recovered() {
    let Some(seq) = flight() else {
        return;
    };
    let t0 = start_ns(&seq);
    let (from, to) = (t0 + s_to_ns(4.5), t0 + s_to_ns(5.0));
    // The corrupted IMU diverges (1.5 m/s of velocity error by its end) and must be caught. The
    // wrong stereo matches may be ridden out by the robust loss instead: then the estimate must
    // not have diverged (the onset: 0.3 m off), which is what a reset would be for.
    for (name, fault, must_reset) in [
        (
            "IMU +3 m/s^2 across gravity",
            Fault::Imu(from, to, Vector3::new(0.0, 3.0, 0.0)),
            true,
        ),
        (
            "stereo matches 10 px off",
            Fault::Stereo(from, to, 0.022),
            false,
        ),
    ] {
        let r = run(&seq, fault);
        let detected = first_reset_ns(&r);
        if detected.is_none() && !must_reset {
            let first = r.outputs[0];
            let (mut worst_p, mut worst_v) = (0.0f64, 0.0f64);
            for o in r.outputs.iter().filter(|o| o.t_ns >= from) {
                worst_p = worst_p.max(position_error(&seq, &first, o));
                worst_v = worst_v.max(velocity_error(&seq, o));
            }
            eprintln!(
                "{name}: no reset; worst position error from the onset {worst_p:.3} m, worst \
                 velocity error {worst_v:.3} m/s"
            );
            assert!(worst_p < 0.3, "{name}: diverged ({worst_p} m) undetected");
            assert!(
                worst_v < 0.25,
                "{name}: velocity error {worst_v} m/s undetected"
            );
            continue;
        }
        let (worst_v, last_p) = errors_from(&seq, &r, to + s_to_ns(1.0));
        eprintln!(
            "{name} from {:.2} to {:.2} s: {} resets ({:?}), first estimate after it at {:?} s, \
             then worst velocity error {worst_v:.3} m/s, final position error {last_p:.3} m",
            (from - t0) as f64 * 1e-9,
            (to - t0) as f64 * 1e-9,
            r.resets,
            r.last_reset,
            detected.map(|t| (t - t0) as f64 * 1e-9)
        );
        let detected = detected.expect("the divergence was not detected");
        assert!(
            detected > from && detected - from <= s_to_ns(1.0),
            "{name}: detected {:.2} s after the fault began",
            (detected - from) as f64 * 1e-9
        );
        assert!(matches!(
            r.last_reset,
            Some(ResetReason::ImuInconsistent | ResetReason::VisualInconsistent)
        ));
        assert!(r.resets <= 3, "{name}: {} resets", r.resets);
        assert!(worst_v < 0.25, "{name}: velocity error {worst_v} m/s");
        assert!(last_p < 0.3, "{name}: position error {last_p} m");
    }
}

#[test]
fn requested_reset_at_speed_resets_once_and_keeps_velocity() {
    let Some(seq) = flight() else {
        return;
    };
    let at = start_ns(&seq) + s_to_ns(6.0);
    let r = run(&seq, Fault::Reset(at));
    assert_eq!(r.resets, 1, "{:?}", r.last_reset);
    assert_eq!(r.last_reset, Some(ResetReason::Requested));
    let k = r.outputs.iter().position(|o| o.resets == 1).unwrap();
    let (before, after) = (r.outputs[k - 1], r.outputs[k]);
    let (_, v_true) = truth(&seq, after.t_ns);
    // The step is gauge-free too: the position's displacement over the reset frame against the
    // truth's, in the horizontal distance and the height.
    let (p0, _) = truth(&seq, before.t_ns);
    let (p1, _) = truth(&seq, after.t_ns);
    let (de, dt) = (after.state.position - before.state.position, p1 - p0);
    let step = (de.xy().norm() - dt.xy().norm()).hypot(de.z - dt.z);
    let (worst_v, last_p) = errors_from(&seq, &r, after.t_ns);
    eprintln!(
        "reset at {:.2} m/s: velocity after it {:.3} m/s (error {:.3}), position step beyond \
         the motion {step:.4} m, worst velocity error after {worst_v:.3} m/s, final position \
         error {last_p:.3} m",
        v_true.norm(),
        after.state.velocity.norm(),
        velocity_error(&seq, &after)
    );
    assert!(v_true.norm() > 0.4, "the reset must happen in motion");
    assert!(
        worst_v < 0.2,
        "velocity error {worst_v} m/s after the reset"
    );
    assert!(step < 0.03, "the reset moved the position by {step} m");
    assert!(last_p < 0.1, "position error {last_p} m");
}
