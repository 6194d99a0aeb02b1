//! The supervisor, on the calling thread once every stage runs: READY=1 to systemd, then every
//! 20 ms the stop conditions (the [`Control`], `[service] duration_s`, the estimator's end),
//! the vision health (aged here, see [`super::health`]), the autopilot's silence, the watchdog
//! and the status line; at the stop STOPPING=1 and every thread joined.
//!
//! The watchdog follows the process, not vision: WATCHDOG=1 goes out while every stage thread
//! runs and its heartbeat ([`super::heartbeat::beat`]) moved within [`STALL`]. A vehicle in flight
//! is better served by a live service that stopped its ODOMETRY (vision lost) than by a
//! restart, which would also lose the estimator's state.

use std::path::Path;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

use super::control::Control;
use super::health::{HealthSummary, VisionState};
use super::notify::{Notifier, watchdog_interval};
use super::report::{Outcome, status_line};
use super::shared::{Shared, lock};
use super::stages::Stage;
use crate::config::Config;
use crate::link::clock::monotonic_ns;

/// A stage whose heartbeat has not moved for this long is stalled (every stage polls at least
/// every 100 ms between items; the slowest item, a CPU detector run, takes well under this).
pub(super) const STALL: Duration = Duration::from_secs(3);

/// Each stage's last heartbeat count and when it last moved.
struct Liveness {
    seen: Vec<(u64, Instant)>,
}

impl Liveness {
    fn new(threads: &[Stage]) -> Liveness {
        let now = Instant::now();
        Liveness {
            seen: threads.iter().map(|_| (0, now)).collect(),
        }
    }

    /// The first stage that stalled or ended, if any (once ingest ended, its source did, and
    /// the stages after it end in turn as their queues drain).
    fn check(&mut self, threads: &[Stage], now: Instant) -> Option<&'static str> {
        let draining = threads
            .iter()
            .any(|s| s.name == "ingest" && s.handle.is_finished());
        let mut bad = None;
        for (s, seen) in threads.iter().zip(self.seen.iter_mut()) {
            let b = s.beats.load(Ordering::Relaxed);
            if b != seen.0 {
                *seen = (b, now);
            }
            let ended = s.handle.is_finished() && !draining;
            let stalled = !s.handle.is_finished() && now.duration_since(seen.1) > STALL;
            if bad.is_none() && (ended || stalled) {
                bad = Some(s.name);
            }
        }
        bad
    }
}

/// Supervises `threads` until a stop, then stops and joins them. `start` is when start-up
/// began (for the log), `root` the source folder, `frames_dropped` the front end queue's drops,
/// `has_link` whether an autopilot link is open (its silence is then a health condition).
#[allow(clippy::too_many_arguments)]
pub(super) fn supervise(
    cfg: &Config,
    shared: &Shared,
    control: &Control,
    threads: Vec<Stage>,
    frames_dropped: &AtomicU64,
    root: &Path,
    start: Instant,
    has_link: bool,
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
    let mut watchdog_pings = 0u64;
    let status_every = Duration::from_secs_f64(cfg.service.status_interval_s);
    let mut next_status = running + status_every;
    let mut last_status = (running, 0u64);
    let duration =
        (cfg.service.duration_s > 0.0).then(|| Duration::from_secs_f64(cfg.service.duration_s));
    let autopilot_limit = cfg.service.health_timeout_s.autopilot;
    let mut liveness = Liveness::new(&threads);
    let mut vision = shared.vision.get();
    let mut autopilot_ok = true;
    let mut stalled: Option<&'static str> = None;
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
            .find(|s| s.name == "estimator")
            .is_some_and(|s| s.handle.is_finished())
        {
            break "end of source";
        }
        let now = Instant::now();
        let v = shared.age_health();
        if v != vision {
            log_vision_change(vision, v);
            vision = v;
        }
        let silent = shared
            .autopilot_silent_s()
            .unwrap_or_else(|| running.elapsed().as_secs_f64());
        let ok = !has_link || silent < autopilot_limit;
        if ok != autopilot_ok {
            match (ok, shared.autopilot_silent_s().is_some()) {
                (true, _) => tracing::info!("autopilot heard"),
                (false, true) => tracing::warn!("no autopilot HEARTBEAT for {silent:.1} s"),
                // Not yet heard (PX4 may still be booting): the status line says it.
                (false, false) => tracing::info!("no autopilot heard yet ({silent:.1} s)"),
            }
            autopilot_ok = ok;
        }
        let bad = liveness.check(&threads, now);
        if bad != stalled {
            if let Some(name) = bad {
                tracing::error!(
                    "the {name} thread stalled or ended: watchdog pings stop (systemd restarts the service)"
                );
            }
            stalled = bad;
        }
        if let Some(every) = wd {
            if now >= next_wd && stalled.is_none() {
                if let Err(e) = notifier.watchdog() {
                    tracing::warn!("sd_notify WATCHDOG: {e}");
                }
                watchdog_pings += 1;
                next_wd = now + every;
            }
        }
        if now >= next_status {
            let heard = shared.autopilot_silent_s().is_some();
            let health = health_words(vision, has_link.then_some((silent, ok, heard)), stalled);
            let line = status_line(
                shared,
                frames_dropped.load(Ordering::Relaxed),
                &mut last_status,
                &health,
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
    let vision: HealthSummary = lock(&shared.health).summary(monotonic_ns());
    for s in threads {
        if s.handle.join().is_err() {
            tracing::error!("the {} thread panicked", s.name);
        }
    }
    Outcome {
        stop_reason,
        running,
        stop_s: stop_at.elapsed().as_secs_f64(),
        vision,
        watchdog_pings,
    }
}

fn log_vision_change(from: VisionState, to: VisionState) {
    match to {
        VisionState::Tracking => tracing::info!("vision {} -> tracking", from.as_str()),
        VisionState::Initialising => {}
        VisionState::Degraded => tracing::warn!(
            "vision degraded: no camera-frame estimate (IMU only; ODOMETRY covariance grows)"
        ),
        VisionState::Lost => tracing::warn!("vision lost: ODOMETRY stopped"),
    }
}

/// The status line's first words: the vision state, the autopilot's silence (with a link:
/// seconds since its last HEARTBEAT or since the start, whether within the limit, whether it
/// was ever heard), a stalled thread.
pub(super) fn health_words(
    vision: VisionState,
    autopilot: Option<(f64, bool, bool)>,
    stalled: Option<&str>,
) -> String {
    let mut s = format!("vision {}", vision.as_str());
    match autopilot {
        Some((_, true, true)) => s.push_str(", autopilot heard"),
        Some((_, true, false)) => s.push_str(", autopilot not heard yet"),
        Some((silent, false, _)) => s.push_str(&format!(", NO AUTOPILOT for {silent:.1} s")),
        None => {}
    }
    if let Some(name) = stalled {
        s.push_str(&format!(", {name} thread STALLED"));
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn health_words_name_every_condition() {
        assert_eq!(
            health_words(VisionState::Tracking, None, None),
            "vision tracking"
        );
        assert_eq!(
            health_words(
                VisionState::Lost,
                Some((4.31, false, true)),
                Some("detector")
            ),
            "vision lost, NO AUTOPILOT for 4.3 s, detector thread STALLED"
        );
        assert_eq!(
            health_words(VisionState::Degraded, Some((0.5, true, true)), None),
            "vision degraded, autopilot heard"
        );
        assert_eq!(
            health_words(VisionState::Initialising, Some((0.5, true, false)), None),
            "vision initialising, autopilot not heard yet"
        );
    }
}
