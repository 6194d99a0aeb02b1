//! Per-thread heartbeats for the watchdog: each stage thread owns a counter ([`install`] at its
//! start), and [`beat`] counts one turn of its loop. The supervisor pings systemd only while every
//! stage's count moves. Its own module so `shared` (whose `stopped` beats) and `stages` (which
//! installs) need not import each other.

use std::cell::RefCell;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};

thread_local! {
    /// The heartbeat of the stage running on this thread (none on other threads).
    static BEATS: RefCell<Option<Arc<AtomicU64>>> = const { RefCell::new(None) };
}

/// Makes `beats` this thread's heartbeat.
pub(super) fn install(beats: Arc<AtomicU64>) {
    BEATS.with(|b| *b.borrow_mut() = Some(beats));
}

/// One turn of this thread's loop. [`Shared::stopped`](super::shared::Shared::stopped), which
/// every stage polls at least every 100 ms, calls it.
pub(super) fn beat() {
    BEATS.with(|b| {
        if let Some(b) = &*b.borrow() {
            b.fetch_add(1, Ordering::Relaxed);
        }
    });
}
