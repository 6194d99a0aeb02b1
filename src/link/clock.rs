//! The one clock the link stamps with: `CLOCK_MONOTONIC` in nanoseconds.
//!
//! Monotonic (never steps with NTP), shared by every thread and process on the machine, so a
//! TIMESYNC answer and an ODOMETRY stamp taken in different threads are comparable.

use nix::time::{ClockId, clock_gettime};

/// Nanoseconds of `CLOCK_MONOTONIC` (since an arbitrary point, usually boot).
// `time_t` and `c_long` are i64 here but narrower on 32-bit targets: the casts stay.
#[allow(clippy::unnecessary_cast)]
pub fn monotonic_ns() -> i64 {
    // CLOCK_MONOTONIC always exists on Linux: the call cannot fail.
    let ts = clock_gettime(ClockId::CLOCK_MONOTONIC);
    debug_assert!(ts.is_ok(), "{ts:?}");
    ts.map_or(0, |ts| {
        ts.tv_sec() as i64 * 1_000_000_000 + ts.tv_nsec() as i64
    })
}

#[cfg(test)]
mod tests {
    #[test]
    fn never_goes_back() {
        let a = super::monotonic_ns();
        let b = super::monotonic_ns();
        assert!(a > 0 && b >= a);
    }
}
