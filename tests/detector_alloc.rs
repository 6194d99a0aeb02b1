//! Inference allocates nothing once warmed up: a counting global allocator around `Engine::run`.
//! (Its own test binary: the allocator is process-wide.)

mod common;

use rpeod::detector::{Engine, PlanOptions};

#[path = "common/counting_alloc.rs"]
mod counting_alloc;

#[test]
fn warm_inference_does_not_allocate() {
    let Some(m) = common::shared("models/yolov5n/yolov5n.onnx") else {
        return;
    };
    for threads in [1, 2] {
        let mut e = Engine::from_file(&m, &PlanOptions::default(), threads).unwrap();
        e.input_mut().fill(0.5);
        e.run();
        e.run();
        let before = counting_alloc::allocations();
        for _ in 0..3 {
            e.run();
        }
        let n = counting_alloc::allocations() - before;
        eprintln!("{threads} threads: {n} allocations in 3 warm runs");
        assert_eq!(n, 0, "{threads} threads: {n} allocations in 3 warm runs");
    }
}
