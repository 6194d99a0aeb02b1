//! The estimator hardly allocates once its window is full: a simulated flight's front-end output
//! is recorded, then replayed through `VioCore` under a counting global allocator. (Its own test
//! binary: the allocator is process-wide.) What may remain is amortised growth (a buffer
//! meeting a longer factor or more landmarks than ever before), not per-frame churn: 2 per
//! frame before the prior's buffers were kept, 0.11 after (`cargo bench --bench estimator`).

mod common;

use rpeod::dataset::player::{Event, Player, PlayerOptions};
use rpeod::dataset::{EurocSequence, ReadOptions};
use rpeod::estimator::{EstimatorParams, Rig};
use rpeod::frontend::{FrameFeatures, Tracker, TrackerParams};
use rpeod::sim::{SimOptions, simulate};
use rpeod::types::ImuSample;
use rpeod::vio::{VioCore, imu_params};

#[path = "common/counting_alloc.rs"]
mod counting_alloc;

enum Recorded {
    Imu(ImuSample),
    Frame(FrameFeatures),
}

#[test]
fn warm_estimator_allocates_less_than_once_per_frame() {
    let Some(photos) = common::shared("data/images") else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    simulate(
        dir.path(),
        &SimOptions {
            seconds: 12.0,
            photos: Some(photos),
            ..SimOptions::default()
        },
        &|_, _| {},
    )
    .unwrap();
    let seq = EurocSequence::open(dir.path(), &ReadOptions::default()).unwrap();
    let cam0 = &seq.cam0.as_ref().unwrap().calib;
    let cam1 = seq.cam1.as_ref().map(|c| &c.calib);
    let mut tracker = Tracker::new(TrackerParams::default(), cam0, cam1);
    let player = Player::new(
        &seq,
        PlayerOptions {
            speed: 0.0,
            stereo: true,
            load_images: true,
        },
    );
    let mut recorded = Vec::new();
    let mut ff = FrameFeatures::default();
    for ev in player {
        match ev.unwrap() {
            Event::Imu(s) => recorded.push(Recorded::Imu(s)),
            Event::Frame(f) => {
                let right = f.cam1.as_ref().map(|i| i.as_raw().as_slice());
                tracker
                    .process(f.t_ns, f.cam0.as_raw(), right, &mut ff)
                    .unwrap();
                recorded.push(Recorded::Frame(ff.clone()));
            }
        }
    }
    let rig = Rig::from_calibration(cam0, cam1);
    // No wall-clock budget: the same iterations, hence the same count, on any machine.
    let params = EstimatorParams {
        max_solve_ms: 0.0,
        ..EstimatorParams::default()
    };
    let mut core = VioCore::new(params, rig, imu_params(&seq));
    // The window (16 frames) fills within the first second; count over the last two thirds.
    let frames = recorded
        .iter()
        .filter(|r| matches!(r, Recorded::Frame(_)))
        .count();
    let warm = frames / 3;
    let (mut seen, mut before, mut outputs) = (0, 0, 0usize);
    for r in &recorded {
        let out = match r {
            Recorded::Imu(s) => core.push_imu(s).unwrap().0,
            Recorded::Frame(f) => {
                seen += 1;
                if seen == warm + 1 {
                    before = counting_alloc::allocations();
                }
                core.push_frame(f).unwrap()
            }
        };
        outputs += usize::from(out.is_some());
    }
    let n = counting_alloc::allocations() - before;
    let per_frame = n as f64 / (frames - warm) as f64;
    eprintln!(
        "{n} allocations over the last {} of {frames} frames ({per_frame:.2} per frame), {outputs} outputs",
        frames - warm
    );
    assert!(outputs > frames / 2, "the estimator ran: {outputs} outputs");
    assert_eq!(core.estimator().resets(), 0);
    // 0.35 on this flight (growth amortised over a short run); per-frame churn would be >= 1.
    assert!(
        per_frame < 1.0,
        "{per_frame:.2} allocations per frame once warmed up"
    );
}
