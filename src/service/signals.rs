//! SIGTERM / SIGINT -> a stop flag the pipeline polls (systemd stops a service with SIGTERM);
//! SIGUSR1 -> a request to re-initialise the estimator (an operator's or a test's reset hook;
//! ODOMETRY's `reset_counter` then counts it).
//!
//! The handler only stores to an atomic, the one thing that is async-signal-safe here; the
//! threads notice within their poll interval (100 ms) and are joined.

use std::sync::atomic::{AtomicBool, Ordering};

static STOP: AtomicBool = AtomicBool::new(false);
static RESET: AtomicBool = AtomicBool::new(false);

extern "C" fn on_signal(sig: libc::c_int) {
    if sig == libc::SIGUSR1 {
        RESET.store(true, Ordering::SeqCst);
    } else {
        STOP.store(true, Ordering::SeqCst);
    }
}

/// Installs the handlers for SIGTERM, SIGINT and SIGUSR1.
pub fn install() -> std::io::Result<()> {
    for sig in [libc::SIGTERM, libc::SIGINT, libc::SIGUSR1] {
        // SAFETY: a zeroed sigaction with a handler that only touches an atomic; `sa_mask`
        // is emptied by sigemptyset before use.
        unsafe {
            let mut sa: libc::sigaction = std::mem::zeroed();
            sa.sa_sigaction = on_signal as extern "C" fn(libc::c_int) as libc::sighandler_t;
            libc::sigemptyset(&mut sa.sa_mask);
            sa.sa_flags = libc::SA_RESTART;
            if libc::sigaction(sig, &sa, std::ptr::null_mut()) != 0 {
                return Err(std::io::Error::last_os_error());
            }
        }
    }
    Ok(())
}

/// Whether SIGTERM or SIGINT arrived.
pub fn stop_requested() -> bool {
    STOP.load(Ordering::SeqCst)
}

/// Whether SIGUSR1 arrived since the last call (clears it).
pub fn take_reset_request() -> bool {
    RESET.swap(false, Ordering::SeqCst)
}
