//! [`Control`]: the one handle that asks a running service to stop or to re-initialise its
//! estimator, passed to [`super::run`]. Code drives it directly (tests, a program embedding the
//! service); [`Control::with_signals`] also lets signals drive it:
//!
//! - SIGTERM (how systemd stops a service), SIGINT and SIGHUP: a clean stop, every thread
//!   joined and the report printed (SIGHUP, sent when the terminal or ssh session goes, would
//!   otherwise end the process with no report);
//! - SIGUSR1: an estimator reset (an operator's or a test's hook; ODOMETRY's `reset_counter`
//!   then counts it);
//! - SIGUSR2: re-enable follow's OFFBOARD requests after PX4 left OFFBOARD (a pilot's or a
//!   ground station's switch, a failsafe) or refused them; until then none is sent.
//!
//! The handlers (signal-hook's) only store to atomics, the one thing that is
//! async-signal-safe; the threads notice within their poll interval (100 ms) and are joined.

use std::io;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};

use signal_hook::consts::{SIGHUP, SIGINT, SIGTERM, SIGUSR1, SIGUSR2};

/// The signals that stop the service cleanly.
pub const STOP_SIGNALS: [i32; 3] = [SIGTERM, SIGINT, SIGHUP];
/// The signal that resets the estimator.
pub const RESET_SIGNAL: i32 = SIGUSR1;
/// The signal that re-enables follow's OFFBOARD requests.
pub const FOLLOW_REENABLE_SIGNAL: i32 = SIGUSR2;

/// `stop`'s value after [`Control::stop`] (a signal stores its number, never this).
const STOP_BY_CALL: usize = usize::MAX;

/// Stop and reset requests for one run; clones share them.
#[derive(Debug, Clone, Default)]
pub struct Control {
    /// 0 while running, else what asked for the stop: a signal's number or `STOP_BY_CALL`.
    stop: Arc<AtomicUsize>,
    reset: Arc<AtomicBool>,
    follow_reenable: Arc<AtomicBool>,
}

impl Control {
    /// A handle nothing but code drives.
    pub fn new() -> Control {
        Control::default()
    }

    /// A handle [`STOP_SIGNALS`] and [`RESET_SIGNAL`] drive, for the rest of the process's life
    /// (the handlers stay installed; call it once, as `rpeod run` does).
    pub fn with_signals() -> io::Result<Control> {
        let c = Control::new();
        for sig in STOP_SIGNALS {
            signal_hook::flag::register_usize(sig, c.stop.clone(), sig as usize)?;
        }
        signal_hook::flag::register(RESET_SIGNAL, c.reset.clone())?;
        signal_hook::flag::register(FOLLOW_REENABLE_SIGNAL, c.follow_reenable.clone())?;
        Ok(c)
    }

    /// Asks for a clean stop.
    pub fn stop(&self) {
        let _ = self
            .stop
            .compare_exchange(0, STOP_BY_CALL, Ordering::SeqCst, Ordering::SeqCst);
    }

    /// Whether a stop was asked for.
    pub fn stop_requested(&self) -> bool {
        self.stop.load(Ordering::SeqCst) != 0
    }

    /// What asked for the stop, for the log: the signal's name, "a stop request" from code, or
    /// None while running.
    pub fn stop_cause(&self) -> Option<&'static str> {
        match self.stop.load(Ordering::SeqCst) {
            0 => None,
            STOP_BY_CALL => Some("a stop request"),
            sig => Some(
                i32::try_from(sig)
                    .ok()
                    .and_then(signal_hook::low_level::signal_name)
                    .unwrap_or("a signal"),
            ),
        }
    }

    /// Asks for an estimator reset.
    pub fn request_reset(&self) {
        self.reset.store(true, Ordering::SeqCst);
    }

    /// Whether a reset was asked for since the last call (clears it).
    pub fn take_reset(&self) -> bool {
        self.reset.swap(false, Ordering::SeqCst)
    }

    /// Asks follow to allow OFFBOARD requests again.
    pub fn request_follow_reenable(&self) {
        self.follow_reenable.store(true, Ordering::SeqCst);
    }

    /// Whether a follow re-enable was asked for since the last call (clears it).
    pub fn take_follow_reenable(&self) -> bool {
        self.follow_reenable.swap(false, Ordering::SeqCst)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn requests_from_code_are_seen_by_every_clone() {
        let c = Control::new();
        let seen = c.clone();
        assert!(!seen.stop_requested() && seen.stop_cause().is_none());
        assert!(!seen.take_reset());
        c.request_reset();
        assert!(seen.take_reset());
        assert!(!seen.take_reset(), "a reset request is taken once");
        c.request_follow_reenable();
        assert!(seen.take_follow_reenable() && !seen.take_follow_reenable());
        c.stop();
        assert!(seen.stop_requested());
        assert_eq!(seen.stop_cause(), Some("a stop request"));
    }

    #[test]
    fn signals_set_the_flags() {
        // SIGUSR1, SIGUSR2 and SIGHUP only: SIGINT/SIGTERM would stop the test harness if a handler were
        // missing. Raising them is harmless once handled (the handlers stay for the process).
        let c = Control::with_signals().unwrap();
        signal_hook::low_level::raise(RESET_SIGNAL).unwrap();
        assert!(c.take_reset());
        signal_hook::low_level::raise(FOLLOW_REENABLE_SIGNAL).unwrap();
        assert!(c.take_follow_reenable());
        signal_hook::low_level::raise(SIGHUP).unwrap();
        assert!(c.stop_requested());
        assert_eq!(c.stop_cause(), Some("SIGHUP"));
    }
}
