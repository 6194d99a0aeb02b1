//! The estimator hardly allocates once its window is full: a simulated flight's front-end output
//! is recorded, then replayed through `VioCore` under a counting global allocator. (Its own test
//! binary: the allocator is process-wide.) What may remain is amortised growth (a buffer
//! meeting a longer factor or more landmarks than ever before), not per-frame churn
//! (`cargo bench --bench estimator` reports the steady-state rate).

mod common;

use rpeod::estimator::EstimatorParams;
use rpeod::sim::SimOptions;
use rpeod::vio::{VioCore, imu_params};

#[path = "common/counting_alloc.rs"]
mod counting_alloc;
#[path = "common/recorded.rs"]
mod recorded;
use recorded::{Recorded, record_frontend};

#[test]
fn warm_estimator_allocates_less_than_once_per_frame() {
    let Some((_dir, seq)) = common::simulated_flight(SimOptions {
        seconds: 12.0,
        ..SimOptions::default()
    }) else {
        return;
    };
    let recording = record_frontend(&seq);
    assert!(recording.stereo);
    // No wall-clock budget: the same iterations, hence the same count, on any machine.
    let params = EstimatorParams {
        max_solve_ms: 0.0,
        ..EstimatorParams::default()
    };
    let mut core = VioCore::new(params, recording.rig, imu_params(&seq));
    // The window (16 frames) fills within the first second; count over the last two thirds.
    let frames = recording.frames();
    let warm = frames / 3;
    let (mut seen, mut before, mut outputs) = (0, 0, 0usize);
    for r in &recording.inputs {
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
    // Growth amortised over a short run stays under 1; per-frame churn would be >= 1.
    assert!(
        per_frame < 1.0,
        "{per_frame:.2} allocations per frame once warmed up"
    );
}
