//! A counting global allocator, for the binaries that measure allocations (`tests/detector_alloc`,
//! `benches/estimator`). Included by `#[path]`, not through `common`: the allocator is
//! process-wide, so only a binary that wants it may install it.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::sync::atomic::{AtomicUsize, Ordering};

struct Counting;

static ALLOCS: AtomicUsize = AtomicUsize::new(0);
static TRAPS_LEFT: AtomicUsize = AtomicUsize::new(0);

thread_local! {
    /// Set while a trap prints, so that its own allocations are not trapped.
    static TRAPPING: Cell<bool> = const { Cell::new(false) };
}

/// Allocations and reallocations so far in this process.
pub fn allocations() -> usize {
    ALLOCS.load(Ordering::Relaxed)
}

/// Prints a backtrace of each of the next `n` allocations to stderr: where a loop that should
/// not allocate still does.
#[allow(dead_code)]
pub fn trap_next(n: usize) {
    TRAPS_LEFT.store(n, Ordering::Relaxed);
}

fn trap(bytes: usize) {
    if TRAPS_LEFT.load(Ordering::Relaxed) == 0 {
        return;
    }
    let _ = TRAPPING.try_with(|busy| {
        if busy.replace(true) {
            return;
        }
        if TRAPS_LEFT
            .fetch_update(Ordering::Relaxed, Ordering::Relaxed, |n| n.checked_sub(1))
            .is_ok()
        {
            let bt = std::backtrace::Backtrace::force_capture();
            eprintln!("allocation of {bytes} bytes at:\n{bt}");
        }
        busy.set(false);
    });
}

// SAFETY: forwards to the system allocator, only counting calls.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        ALLOCS.fetch_add(1, Ordering::Relaxed);
        trap(l.size());
        // SAFETY: same contract as the caller's.
        unsafe { System.alloc(l) }
    }
    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        // SAFETY: same contract as the caller's.
        unsafe { System.dealloc(p, l) }
    }
    unsafe fn realloc(&self, p: *mut u8, l: Layout, n: usize) -> *mut u8 {
        ALLOCS.fetch_add(1, Ordering::Relaxed);
        trap(n);
        // SAFETY: same contract as the caller's.
        unsafe { System.realloc(p, l, n) }
    }
}

#[global_allocator]
static A: Counting = Counting;
