//! Inference allocates nothing once warmed up: a counting global allocator around `Engine::run`.
//! (Its own test binary: the allocator is process-wide.)

mod common;

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicUsize, Ordering};

use rpeod::detector::{Engine, PlanOptions};

struct Counting;

static ALLOCS: AtomicUsize = AtomicUsize::new(0);

// SAFETY: forwards to the system allocator, only counting calls.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        ALLOCS.fetch_add(1, Ordering::Relaxed);
        // SAFETY: same contract as the caller's.
        unsafe { System.alloc(l) }
    }
    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        // SAFETY: same contract as the caller's.
        unsafe { System.dealloc(p, l) }
    }
    unsafe fn realloc(&self, p: *mut u8, l: Layout, n: usize) -> *mut u8 {
        ALLOCS.fetch_add(1, Ordering::Relaxed);
        // SAFETY: same contract as the caller's.
        unsafe { System.realloc(p, l, n) }
    }
}

#[global_allocator]
static A: Counting = Counting;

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
        let before = ALLOCS.load(Ordering::Relaxed);
        for _ in 0..3 {
            e.run();
        }
        let n = ALLOCS.load(Ordering::Relaxed) - before;
        eprintln!("{threads} threads: {n} allocations in 3 warm runs");
        assert_eq!(n, 0, "{threads} threads: {n} allocations in 3 warm runs");
    }
}
