//! The supervisor, on the calling thread once every stage runs: READY=1 to systemd, then every
//! 20 ms the stop conditions (the [`Control`], `[service] duration_s`, the estimator's end),
//! health (an estimate within `[service] health_timeout_s`), which gates the watchdog pings,
//! and the status line; at the stop STOPPING=1 and every thread joined.

use std::path::Path;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

use super::control::Control;
use super::notify::{Notifier, watchdog_interval};
use super::report::{Outcome, status_line};
use super::shared::{Shared, lock};
use super::stages::Stage;
use crate::config::Config;

/// Supervises `threads` until a stop, then stops and joins them. `start` is when start-up
/// began (for the log), `root` the source folder, `frames_dropped` the front end queue's drops.
pub(super) fn supervise(
    cfg: &Config,
    shared: &Shared,
    control: &Control,
    threads: Vec<Stage>,
    frames_dropped: &AtomicU64,
    root: &Path,
    start: Instant,
) -> Outcome {
    let notifier = Notifier::from_env().unwrap_or_else(|e| {
        tracing::warn!("NOTIFY_SOCKET unusable: {e}");
        Notifier::disabled()
    });
    if let Err(e) = notifier.ready() {
        tracing::warn!("sd_notify READY: {e}");
    }
    tracing::info!(
        "running: {} (init {:.2} s)",
        root.display(),
        start.elapsed().as_secs_f64()
    );
    let running = Instant::now();
    let wd = watchdog_interval();
    let mut next_wd = running;
    let status_every = Duration::from_secs_f64(cfg.service.status_interval_s);
    let mut next_status = running + status_every;
    let mut last_status = (running, 0u64);
    let duration =
        (cfg.service.duration_s > 0.0).then(|| Duration::from_secs_f64(cfg.service.duration_s));
    let health = Duration::from_secs_f64(cfg.service.health_timeout_s);
    let stop_reason = loop {
        std::thread::sleep(Duration::from_millis(20));
        if let Some(cause) = control.stop_cause() {
            tracing::info!("stop asked by {cause}");
            break "signal";
        }
        if duration.is_some_and(|d| running.elapsed() >= d) {
            break "duration";
        }
        if threads
            .iter()
            .find(|(n, _)| *n == "estimator")
            .is_some_and(|(_, h)| h.is_finished())
        {
            break "end of source";
        }
        let now = Instant::now();
        let healthy = match *lock(&shared.latest) {
            Some(e) => now.duration_since(e.arrival) < health,
            None => running.elapsed() < health,
        };
        if let Some(every) = wd {
            if now >= next_wd && healthy {
                if let Err(e) = notifier.watchdog() {
                    tracing::warn!("sd_notify WATCHDOG: {e}");
                }
                next_wd = now + every;
            }
        }
        if now >= next_status {
            let line = status_line(
                shared,
                frames_dropped.load(Ordering::Relaxed),
                &mut last_status,
                healthy,
            );
            tracing::info!("status: {line}");
            let _ = notifier.status(&line);
            next_status = now + status_every;
        }
    };
    let stop_at = Instant::now();
    tracing::info!("stopping ({stop_reason})");
    let _ = notifier.stopping();
    shared.stop.store(true, Ordering::Relaxed);
    for (name, h) in threads {
        if h.join().is_err() {
            tracing::error!("the {name} thread panicked");
        }
    }
    Outcome {
        stop_reason,
        running,
        stop_s: stop_at.elapsed().as_secs_f64(),
    }
}
