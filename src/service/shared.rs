//! What the pipeline's threads share: counters and latencies, the newest estimate, the pose
//! history the detector localises with, the target track, the TIMESYNC state, and the internal
//! stop flag every thread polls; plus the sample wrapper ([`Stamped`]) and the blocking send
//! that gives up when the pipeline stops.

use std::collections::VecDeque;
use std::sync::Mutex;
use std::sync::atomic::{AtomicBool, AtomicI64, Ordering};
use std::time::{Duration, Instant};

use crossbeam_channel::Sender;
use nalgebra::Isometry3;

use super::ev_stream::usable;
use super::health::{SharedVisionState, VisionHealth};
use super::stats::{Counters, Latencies};
use crate::config::Config;
use crate::estimator::EstimatorOutput;
use crate::link::clock::monotonic_ns;
use crate::link::connection::LinkCounters;
use crate::link::highres_imu::MavlinkImuStats;
use crate::link::offboard::FollowReport;
use crate::link::timesync::TimeSync;
use crate::target::{StereoPoint, TargetTrack, TrackParams};
use crate::types::{ImuSample, TimestampNs};

/// Seconds of pose history kept for the detector (its latency is well below).
pub(super) const POSE_HISTORY_NS: i64 = 5_000_000_000;
/// Longest gap between a detection's frame and the nearest pose, ns.
const POSE_MATCH_NS: i64 = 30_000_000;
/// Every blocking wait in the pipeline is at most this, so the stop flag is seen.
pub(super) const POLL: Duration = Duration::from_millis(100);

/// One estimate on its way to the link, with when its input arrived (a camera frame's
/// estimate is `out.optimised`; it may come out with the IMU sample that closes the frame).
#[derive(Debug, Clone, Copy)]
pub(super) struct Estimate {
    pub out: EstimatorOutput,
    pub arrival: Instant,
    pub arrival_mono_ns: i64,
}

/// A sample with the moment ingest delivered it (latencies are measured from there).
pub(super) struct Stamped<T> {
    pub v: T,
    pub arrival: Instant,
    pub mono_ns: i64,
}

impl<T> AsRef<T> for Stamped<T> {
    fn as_ref(&self) -> &T {
        &self.v
    }
}

impl<T> AsMut<T> for Stamped<T> {
    fn as_mut(&mut self) -> &mut T {
        &mut self.v
    }
}

impl<T> Stamped<T> {
    pub fn now(v: T) -> Self {
        Stamped {
            v,
            arrival: Instant::now(),
            mono_ns: monotonic_ns(),
        }
    }
}

/// What the threads share.
pub(super) struct Shared {
    pub stop: AtomicBool,
    pub counters: Counters,
    pub frame_latency: Latencies,
    pub imu_latency: Latencies,
    pub detector_latency: Latencies,
    /// Per stage, ms: frame arrival -> front end start (queueing), the front end's work, the
    /// estimator's work on a frame.
    pub frontend_wait: Latencies,
    pub frontend_work: Latencies,
    pub estimator_work: Latencies,
    pub latest: Mutex<Option<Estimate>>,
    /// The vision health: [`Shared::frame_estimate`] and the supervisor's clock drive it, and
    /// every change is mirrored in `vision` (read by the link and the reports).
    pub health: Mutex<VisionHealth>,
    pub vision: SharedVisionState,
    /// When the autopilot's last HEARTBEAT came, CLOCK_MONOTONIC ns (0 = never).
    pub autopilot_heard_ns: AtomicI64,
    /// ODOMETRY's stamps minus the estimates' times, ns, once known (a replay's anchor).
    pub odometry_shift_ns: Mutex<Option<i64>>,
    /// ODOMETRY stamp (the state's measurement time) -> sent, ms: what EKF2 sees as delay.
    pub stamp_age: Latencies,
    /// Recent body poses `T_w_b` by sensor time, for localising detections.
    pub poses: Mutex<VecDeque<(TimestampNs, Isometry3<f64>)>>,
    /// The front end's stereo-triangulated features of recent frames (the target's range when
    /// there is no depth stream).
    pub stereo_points: Mutex<VecDeque<(TimestampNs, Vec<StereoPoint>)>>,
    pub target: Mutex<TargetTrack>,
    pub timesync: Mutex<TimeSync>,
    /// The autopilot's (system, component), once its HEARTBEAT was heard.
    pub autopilot: Mutex<Option<(u8, u8)>>,
    /// What the link's receive saw and threw away (set by the receive thread).
    pub link: Mutex<LinkCounters>,
    pub ingest_s: Mutex<Option<f64>>,
    /// The MAVLink IMU ingest's counters (`[source] imu = "mavlink"`), else None.
    pub imu_mavlink: Mutex<Option<MavlinkImuStats>>,
    /// The live cameras' counters (`[source] kind = "camera"`), else None.
    pub cameras: Option<std::sync::Arc<crate::camera::RigStats>>,
    /// The live depth stream's counters (`[source] depth`, set by the detector thread).
    pub depth: Mutex<Option<super::depth::DepthReport>>,
    /// What follow did (set by the send thread when it ends).
    pub follow: Mutex<Option<FollowReport>>,
    /// Set when the send thread has ended (its stop path may still talk to the autopilot after
    /// the stop flag, so the receive thread runs until then).
    pub link_tx_done: AtomicBool,
    /// Whether the IMU queue was full at the last forward (the error is logged once per episode).
    imu_queue_full: AtomicBool,
}

/// Locks, taking over a poisoned mutex (a panicked thread is reported when joined; the data
/// are counters and latest values, still worth reading).
pub(super) fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}

impl Shared {
    /// Empty state for a run with `cfg` (`live_imu`: `[source] imu = "mavlink"`).
    pub fn new(cfg: &Config, live_imu: bool) -> Shared {
        Shared {
            stop: AtomicBool::new(false),
            counters: Counters::default(),
            frame_latency: Latencies::default(),
            imu_latency: Latencies::default(),
            detector_latency: Latencies::default(),
            frontend_wait: Latencies::default(),
            frontend_work: Latencies::default(),
            estimator_work: Latencies::default(),
            latest: Mutex::new(None),
            health: Mutex::new(VisionHealth::new(
                &cfg.service.health_timeout_s,
                monotonic_ns(),
            )),
            vision: SharedVisionState::default(),
            autopilot_heard_ns: AtomicI64::new(0),
            odometry_shift_ns: Mutex::new(None),
            stamp_age: Latencies::default(),
            poses: Mutex::new(VecDeque::new()),
            stereo_points: Mutex::new(VecDeque::new()),
            target: Mutex::new(TargetTrack::new(TrackParams::from_config(&cfg.target))),
            timesync: Mutex::new(TimeSync::new()),
            autopilot: Mutex::new(None),
            link: Mutex::new(LinkCounters::default()),
            ingest_s: Mutex::new(None),
            imu_mavlink: Mutex::new(live_imu.then(MavlinkImuStats::default)),
            cameras: None,
            depth: Mutex::new(None),
            follow: Mutex::new(None),
            link_tx_done: AtomicBool::new(false),
            imu_queue_full: AtomicBool::new(false),
        }
    }

    /// Whether the pipeline stops; polled by every thread, so it is also their heartbeat.
    pub fn stopped(&self) -> bool {
        super::heartbeat::beat();
        self.stop.load(Ordering::Relaxed)
    }

    /// A camera-frame estimate was just published: with a usable covariance it makes vision
    /// tracking at once (the link may send it before the supervisor's next tick).
    pub fn frame_estimate(&self, out: &EstimatorOutput) {
        if usable(out) {
            let s = lock(&self.health).frame_estimate(monotonic_ns());
            self.vision.set(s);
        }
    }

    /// Ages the vision health to now; returns the state.
    pub fn age_health(&self) -> super::health::VisionState {
        let s = lock(&self.health).update(monotonic_ns());
        self.vision.set(s);
        s
    }

    /// The autopilot's HEARTBEAT was just heard.
    pub fn heard_autopilot(&self) {
        self.autopilot_heard_ns
            .store(monotonic_ns(), Ordering::Relaxed);
    }

    /// Seconds since the autopilot's last HEARTBEAT, None before the first.
    pub fn autopilot_silent_s(&self) -> Option<f64> {
        match self.autopilot_heard_ns.load(Ordering::Relaxed) {
            0 => None,
            t => Some((monotonic_ns() - t) as f64 * 1e-9),
        }
    }

    /// The body pose nearest in time to `t` (within `POSE_MATCH_NS`).
    pub fn pose_at(&self, t: TimestampNs) -> Option<Isometry3<f64>> {
        let poses = lock(&self.poses);
        let k = poses.partition_point(|p| p.0 < t);
        [k.checked_sub(1), Some(k)]
            .into_iter()
            .flatten()
            .filter_map(|i| poses.get(i))
            .filter(|p| (p.0 - t).abs() <= POSE_MATCH_NS)
            .min_by_key(|p| (p.0 - t).abs())
            .map(|p| p.1)
    }

    /// The one IMU path of both sources: counts the sample and queues it for the estimator. IMU
    /// is never dropped: a full queue (the estimator `imu_queue` samples behind) makes the caller
    /// wait (logged once per episode); false when the pipeline stops meanwhile.
    pub fn forward_imu(&self, tx: &Sender<Stamped<ImuSample>>, s: Stamped<ImuSample>) -> bool {
        Counters::add(&self.counters.imu_in, 1);
        let full = tx.is_full();
        if full && !self.imu_queue_full.load(Ordering::Relaxed) {
            tracing::error!(
                "the estimator is {} IMU samples behind: IMU ingest waits",
                tx.len()
            );
        }
        self.imu_queue_full.store(full, Ordering::Relaxed);
        self.send_or_stop(tx, s)
    }

    /// Sends on a bounded channel, waiting while it is full but giving up when the pipeline
    /// stops.
    pub fn send_or_stop<T>(&self, tx: &Sender<T>, mut v: T) -> bool {
        loop {
            match tx.send_timeout(v, POLL) {
                Ok(()) => return true,
                Err(crossbeam_channel::SendTimeoutError::Timeout(back)) => {
                    if self.stopped() {
                        return false;
                    }
                    v = back;
                }
                Err(crossbeam_channel::SendTimeoutError::Disconnected(_)) => return false,
            }
        }
    }
}
