//! What a run tells: the status line while it runs (rates since the last line, drops,
//! latencies, target and link state; also systemd's STATUS) and the [`RunReport`] at its end
//! (printed as JSON by `rpeod run`).

use std::time::Instant;

use super::health::HealthSummary;
use super::shared::{Shared, lock};
use super::stats::{Counters, Percentiles};
use crate::link::connection::LinkCounters;
use crate::link::highres_imu::MavlinkImuStats;
use crate::link::offboard::FollowReport;

/// What a run did (printed as JSON by `rpeod run`).
#[derive(Debug, Clone, serde::Serialize)]
pub struct RunReport {
    pub estimator: &'static str,
    /// `[source] imu`: "euroc" or "mavlink".
    pub imu_source: &'static str,
    pub stop_reason: &'static str,
    pub elapsed_s: f64,
    /// From the stop request to every thread joined, s.
    pub stop_s: f64,
    /// How long ingest took to deliver the whole source (None when stopped before its end), s.
    pub ingest_s: Option<f64>,
    pub imu_in: u64,
    /// Breaks in the IMU stream (each a reset of the estimator) and lone spikes replaced
    /// (`service::imu_guard`).
    pub imu_gaps: u64,
    pub imu_spikes: u64,
    pub frames_in: u64,
    /// With live cameras (`[source] kind = "camera"`): the rig's frames and device buffers,
    /// buffers that could not be decoded, frames of a two-device rig dropped without a partner
    /// within `stereo_tolerance_ns`, and reopenings of a lost or stalled device.
    pub cameras: Option<crate::camera::RigCounts>,
    pub frames_dropped: u64,
    pub frames_tracked: u64,
    /// Frames skipped as repeats of the previous image (a stalled camera driver).
    pub frames_repeated: u64,
    pub estimates: u64,
    pub estimates_dropped: u64,
    pub odometry_sent: u64,
    /// Of those, IMU-propagated states sent while vision was degraded.
    pub odometry_degraded: u64,
    /// Estimates not sent (no covariance yet, propagated while tracking, lost, too close).
    pub odometry_withheld: u64,
    pub odometry_hz: f64,
    /// ODOMETRY's stamp minus the estimate's own time, ns (a replay's anchor on our clock; 0
    /// when estimates are on our clock; None before the first ODOMETRY or at speed != 1).
    pub odometry_stamp_shift_ns: Option<i64>,
    /// The state's measurement time (ODOMETRY's stamp) -> sent, ms: the delay EKF2 sees.
    pub latency_stamp_to_odometry: Percentiles,
    pub latency_frame_to_odometry: Percentiles,
    pub latency_imu_to_odometry: Percentiles,
    /// Per stage of a frame: waiting for the front end, the front end, the estimator (ms).
    pub frontend_wait_ms: Percentiles,
    pub frontend_ms: Percentiles,
    pub estimator_frame_ms: Percentiles,
    pub detector_ms: Percentiles,
    pub detections: u64,
    pub target_updates: u64,
    pub setpoints_sent: u64,
    pub heartbeats_sent: u64,
    pub timesync_answered: u64,
    pub timesync_offset_ns: Option<i64>,
    /// What the link's receive saw: messages from the autopilot, and what it threw away
    /// (garbage, other senders, frames refused by signing).
    pub link: LinkCounters,
    /// With `[source] imu = "mavlink"`: HIGHRES_IMU received, used, skipped by reason, and the
    /// TIMESYNC offset applied.
    pub imu_mavlink: Option<MavlinkImuStats>,
    /// Vision health: the final state, seconds per state, the transitions.
    pub vision: HealthSummary,
    /// With `[source] depth`: the live depth stream (frames, drops, losses and reopenings) and
    /// how detections paired with it.
    pub depth: Option<super::depth::DepthReport>,
    /// Seconds since the autopilot's last HEARTBEAT at the end (None: never heard).
    pub autopilot_silent_s: Option<f64>,
    /// WATCHDOG=1 sent to systemd (0 without a watchdog).
    pub watchdog_pings: u64,
    /// With `[follow] enabled`: the OFFBOARD / ARM / failsafe outcomes and the PX4 parameters
    /// read.
    pub follow: Option<FollowReport>,
}

/// How a run ended.
pub(super) struct Outcome {
    /// "signal" (the service's `Control`), "duration" or "end of source".
    pub stop_reason: &'static str,
    /// When the service began running (after READY=1).
    pub running: Instant,
    /// From the stop request to every thread joined, s.
    pub stop_s: f64,
    pub vision: HealthSummary,
    pub watchdog_pings: u64,
}

impl RunReport {
    /// The report of a run of `estimator` that stopped for `stop_reason`, from the shared
    /// counters once every thread is joined.
    pub(super) fn collect(
        shared: &Shared,
        run: &Outcome,
        estimator: &'static str,
        live_imu: bool,
        frames_dropped: u64,
    ) -> RunReport {
        let c = &shared.counters;
        let elapsed = run.running.elapsed().as_secs_f64();
        let sent = Counters::get(&c.odometry_sent);
        RunReport {
            estimator,
            imu_source: if live_imu { "mavlink" } else { "euroc" },
            stop_reason: run.stop_reason,
            elapsed_s: elapsed,
            stop_s: run.stop_s,
            ingest_s: *lock(&shared.ingest_s),
            imu_in: Counters::get(&c.imu_in),
            imu_gaps: Counters::get(&c.imu_gaps),
            imu_spikes: Counters::get(&c.imu_spikes),
            frames_in: Counters::get(&c.frames_in),
            cameras: shared.cameras.as_ref().map(|s| s.counts()),
            frames_dropped,
            frames_tracked: Counters::get(&c.frames_tracked),
            frames_repeated: Counters::get(&c.frames_repeated),
            estimates: Counters::get(&c.estimates),
            estimates_dropped: Counters::get(&c.estimates_dropped),
            odometry_sent: sent,
            odometry_degraded: Counters::get(&c.odometry_degraded),
            odometry_withheld: Counters::get(&c.odometry_withheld),
            odometry_hz: sent as f64 / elapsed.max(1e-9),
            odometry_stamp_shift_ns: *lock(&shared.odometry_shift_ns),
            latency_stamp_to_odometry: shared.stamp_age.total(),
            latency_frame_to_odometry: shared.frame_latency.total(),
            latency_imu_to_odometry: shared.imu_latency.total(),
            frontend_wait_ms: shared.frontend_wait.total(),
            frontend_ms: shared.frontend_work.total(),
            estimator_frame_ms: shared.estimator_work.total(),
            detector_ms: shared.detector_latency.total(),
            detections: Counters::get(&c.detections),
            target_updates: Counters::get(&c.target_updates),
            setpoints_sent: Counters::get(&c.setpoints_sent),
            heartbeats_sent: Counters::get(&c.heartbeats_sent),
            timesync_answered: Counters::get(&c.timesync_answered),
            timesync_offset_ns: lock(&shared.timesync).offset_ns(),
            link: *lock(&shared.link),
            imu_mavlink: *lock(&shared.imu_mavlink),
            vision: run.vision.clone(),
            depth: lock(&shared.depth).clone(),
            autopilot_silent_s: shared.autopilot_silent_s(),
            watchdog_pings: run.watchdog_pings,
            follow: lock(&shared.follow).clone(),
        }
    }
}

/// One status line: `health` (the supervisor's words: vision, autopilot, threads), then rates
/// since the last line, drops, latencies, target and link state.
pub(super) fn status_line(
    shared: &Shared,
    dropped: u64,
    last: &mut (Instant, u64),
    health: &str,
) -> String {
    let c = &shared.counters;
    let now = Instant::now();
    let sent = Counters::get(&c.odometry_sent);
    let hz = (sent - last.1) as f64 / now.duration_since(last.0).as_secs_f64().max(1e-9);
    *last = (now, sent);
    let fl = shared.frame_latency.window();
    let il = shared.imu_latency.window();
    let dl = shared.detector_latency.window();
    let (qw, fw, ew) = (
        shared.frontend_wait.window(),
        shared.frontend_work.window(),
        shared.estimator_work.window(),
    );
    let latest = *lock(&shared.latest);
    let tracking = latest.is_some_and(|e| lock(&shared.target).is_tracking(e.out.t_ns));
    let imu = match *lock(&shared.imu_mavlink) {
        None => String::new(),
        Some(m) => format!(
            "; HIGHRES_IMU rx {} used {} skipped {} (before timesync {}, non-finite {}, stale {}, out of order {}, bad time {}), offset in use {}",
            m.received,
            m.used,
            m.skipped(),
            m.before_timesync,
            m.non_finite,
            m.not_updated,
            m.out_of_order,
            m.bad_time,
            m.offset_ns
                .map_or("none".to_string(), |o| format!("{:.3} ms", o as f64 * 1e-6)),
        ),
    };
    let cameras = match &shared.cameras {
        None => String::new(),
        Some(s) => {
            let c = s.counts();
            format!(
                "; cameras {} frames from {} buffers, unpaired {} undecodable {} reopened {}",
                c.frames, c.buffers, c.unpaired, c.undecodable, c.reopens
            )
        }
    };
    let depth = match &*lock(&shared.depth) {
        None => String::new(),
        Some(d) => format!(
            "; depth frames {} (dropped {}, undecodable {}), detections paired {} unpaired {}, lost {} reopened {}",
            d.device.frames,
            d.device.dropped,
            d.device.undecodable,
            d.paired,
            d.unpaired,
            d.device.lost,
            d.device.reopens
        ),
    };
    format!(
        "{}; frames in {} dropped {} tracked {}; odometry {:.1} Hz (sent {}, degraded {}); latency frame->odometry median {:.1} ms p99 {:.1} ms (queue {:.1}, front end {:.1}, estimator {:.2} ms), imu->odometry median {:.2} ms; detector {} runs median {:.0} ms, {} detections, target {}; setpoints {}; timesync offset {}; link {}{}",
        health,
        Counters::get(&c.frames_in),
        dropped,
        Counters::get(&c.frames_tracked),
        hz,
        sent,
        Counters::get(&c.odometry_degraded),
        fl.median_ms,
        fl.p99_ms,
        qw.median_ms,
        fw.median_ms,
        ew.median_ms,
        il.median_ms,
        Counters::get(&c.detector_runs),
        dl.median_ms,
        Counters::get(&c.detections),
        if tracking { "tracked" } else { "not tracked" },
        Counters::get(&c.setpoints_sent),
        lock(&shared.timesync)
            .offset_ns()
            .map_or("unknown".to_string(), |o| format!(
                "{:.3} ms",
                o as f64 * 1e-6
            )),
        link_summary(&lock(&shared.link)),
        imu,
    ) + &cameras
        + &depth
}

/// The link's counters for the status line: what came from the autopilot, what was refused.
fn link_summary(l: &LinkCounters) -> String {
    let mut s = format!(
        "rx {}, ignored {} from other senders, garbage {} B ({} bad frames)",
        l.received,
        l.foreign + l.before_lock,
        l.garbage_bytes,
        l.bad_frames
    );
    let refused = l.unsigned_rejected + l.replayed_rejected + l.bad_signature;
    if refused > 0 {
        s += &format!(
            ", refused unsigned {} replayed {} bad signature {}",
            l.unsigned_rejected, l.replayed_rejected, l.bad_signature
        );
    }
    if l.socket_errors > 0 {
        s += &format!(", socket errors {}", l.socket_errors);
    }
    s
}

#[cfg(test)]
mod tests {
    use std::sync::Arc;
    use std::sync::atomic::Ordering;

    use super::*;
    use crate::camera::RigStats;
    use crate::config::Config;
    use crate::service::depth::DepthReport;

    /// The live cameras' and the depth stream's counters are on the status line, only when
    /// there are such devices.
    #[test]
    fn the_status_line_counts_cameras_and_depth() {
        let mut shared = Shared::new(&Config::default(), true);
        let line = status_line(&shared, 0, &mut (Instant::now(), 0), "vision tracking");
        assert!(
            !line.contains("cameras") && !line.contains("depth"),
            "{line}"
        );
        let rig = Arc::new(RigStats::default());
        for (c, n) in [
            (&rig.frames, 40),
            (&rig.buffers, 86),
            (&rig.unpaired, 3),
            (&rig.undecodable, 2),
            (&rig.reopens, 1),
        ] {
            c.fetch_add(n, Ordering::Relaxed);
        }
        shared.cameras = Some(rig.clone());
        *lock(&shared.depth) = Some(DepthReport {
            paired: 5,
            unpaired: 2,
            ..DepthReport::default()
        });
        let line = status_line(&shared, 0, &mut (Instant::now(), 0), "vision tracking");
        assert!(
            line.contains(
                "; cameras 40 frames from 86 buffers, unpaired 3 undecodable 2 reopened 1"
            ),
            "{line}"
        );
        assert!(line.contains("detections paired 5 unpaired 2"), "{line}");
        // What the report takes is what the rig counted.
        let c = shared.cameras.as_ref().unwrap().counts();
        assert_eq!((c.frames, c.unpaired, c.undecodable), (40, 3, 2));
        rig.unpaired.fetch_add(1, Ordering::Relaxed);
        assert_eq!(shared.cameras.as_ref().unwrap().counts().unpaired, 4);
    }
}
