//! The real-time pipeline of `rpeod run`.
//!
//! ```text
//!  ingest ──frames (drop-oldest, frame_queue)──► front end ──features (8)──► estimator ──► link tx
//!    │   └─newest frame (drop-oldest, 1)──► detector ──► target track ─────────────────────┘ (follow)
//!    └────────IMU (bounded imu_queue, never dropped)──────────────────────► estimator
//!  link rx ──► TIMESYNC answers, autopilot HEARTBEAT, COMMAND_ACK ──► link tx
//!     └──HIGHRES_IMU ([source] imu = "mavlink"; FRD -> FLU, onto our clock)──► the IMU queue
//! ```
//!
//! With `[source] imu = "mavlink"` the camera source replays only frames, stamped on our clock
//! (`source::ReplayCamera`), the IMU comes from PX4's HIGHRES_IMU on the link (asked for with
//! MAV_CMD_SET_MESSAGE_INTERVAL by link tx), and the run ends when the frames end.
//!
//! Back-pressure: ingest never waits on the front end (its queue drops the oldest frame and
//! counts it) nor on the detector (it only ever sees the newest frame). IMU is never dropped:
//! its queue holds `source.imu_queue` samples (20 s at 200 Hz by default); only if the
//! estimator is that far behind does ingest wait, with an error logged. The estimator never
//! waits on the link: estimates the link thread cannot take are counted and dropped.
//!
//! Latency is measured on the monotonic clock from the moment ingest delivered a sample (a
//! live camera's arrival time) to the moment its ODOMETRY went out; frame-driven and IMU-driven
//! estimates are reported apart. Every thread polls the stop flag at least every 100 ms, so a
//! SIGTERM ends the process within a second.

use std::collections::VecDeque;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use crossbeam_channel::{Receiver, RecvTimeoutError, Sender, bounded, never, select, tick};
use nalgebra::{Isometry3, Vector3};

use super::notify::{Notifier, watchdog_interval};
use super::odometry::{GroundTruthOdometry, Odometry};
use super::queue::drop_oldest;
use super::signals;
use super::source::{EurocReplay, ReplayCamera, Source};
use super::stats::{Counters, Latencies, Percentiles};
use crate::config::{Backend, Config, ImuSourceKind, OdometryKind};
use crate::dataset::player::Frame;
use crate::dataset::{DatasetError, EurocSequence, Event};
use crate::detector::{Detector, DetectorError, DetectorOptions};
use crate::estimator::EstimatorOutput;
use crate::frontend::{FrameFeatures, Tracker};
use crate::geometry::Camera;
use crate::gpu::GpuContext;
use crate::link::clock::monotonic_ns;
use crate::link::follow::{FollowController, OffboardRequester, Request, setpoint_to_ned};
use crate::link::highres_imu::{HIGHRES_IMU_ID, HighresImuIngest, MavlinkImuStats};
use crate::link::message_interval::IntervalRequester;
use crate::link::timesync::{TimeSync, TimesyncKind, classify};
use crate::link::{Link, LinkError, messages};
use crate::target::{BoxPx, DepthStream, TargetError, TargetTrack, TrackParams};
use crate::types::{ImuSample, TimestampNs};
use mavlink::dialects::common::{MavAutopilot, MavCmd, MavMessage, MavResult};

/// Why the service could not start (once running, problems are logged, not fatal).
#[derive(Debug, thiserror::Error)]
pub enum ServiceError {
    #[error("no source: set [source] path or pass --source euroc:DIR")]
    NoSource,
    #[error(transparent)]
    Dataset(#[from] DatasetError),
    #[error(
        "{0}: no ground truth (state_groundtruth_estimate0), which [service] odometry = \"ground-truth\" replays"
    )]
    NoGroundTruth(PathBuf),
    #[error("{0}: no {1} stream")]
    MissingStream(PathBuf, &'static str),
    #[error(
        "follow mode needs the detector: set [target] model or pass --model FILE (e.g. ../shared/models/yolov5n/yolov5n.onnx)"
    )]
    FollowWithoutModel,
    #[error("follow mode needs a MAVLink link: set [mavlink] url or pass --mavlink URL")]
    FollowWithoutLink,
    #[error(
        "[source] imu = \"mavlink\" reads PX4's HIGHRES_IMU from the autopilot link: set [mavlink] url or pass --mavlink URL"
    )]
    MavlinkImuWithoutLink,
    #[error(
        "[source] imu = \"mavlink\" is live: [source] speed must be 1.0 (got {0}); replay faster only with imu = \"euroc\""
    )]
    LiveSpeed(f64),
    #[error(
        "[service] odometry = \"ground-truth\" replays the recording's clock and cannot run with [source] imu = \"mavlink\" (our clock)"
    )]
    LiveGroundTruth,
    #[error("cannot load the detector model {}: {err}", path.display())]
    Detector { path: PathBuf, err: DetectorError },
    #[error(transparent)]
    Link(#[from] LinkError),
    #[error(transparent)]
    Target(#[from] TargetError),
    #[error("[frontend] backend = \"gpu\": {0}")]
    Gpu(crate::gpu::GpuError),
    #[error("cannot start the {0} thread: {1}")]
    Spawn(&'static str, std::io::Error),
}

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
    pub frames_in: u64,
    pub frames_dropped: u64,
    pub frames_tracked: u64,
    pub estimates: u64,
    pub estimates_dropped: u64,
    pub odometry_sent: u64,
    pub odometry_hz: f64,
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
    pub link_received: u64,
    pub link_errors: u64,
    /// With `[source] imu = "mavlink"`: HIGHRES_IMU received, used, skipped by reason, and the
    /// TIMESYNC offset applied.
    pub imu_mavlink: Option<MavlinkImuStats>,
}

/// One estimate on its way to the link, with when its input arrived.
#[derive(Debug, Clone, Copy)]
struct Estimate {
    out: EstimatorOutput,
    arrival: Instant,
    arrival_mono_ns: i64,
    from_frame: bool,
}

struct Stamped<T> {
    v: T,
    arrival: Instant,
    mono_ns: i64,
}

impl<T> Stamped<T> {
    fn now(v: T) -> Self {
        Stamped {
            v,
            arrival: Instant::now(),
            mono_ns: monotonic_ns(),
        }
    }
}

/// What the threads share.
struct Shared {
    stop: AtomicBool,
    counters: Counters,
    frame_latency: Latencies,
    imu_latency: Latencies,
    detector_latency: Latencies,
    /// Per stage, ms: frame arrival -> front end start (queueing), the front end's work, the
    /// estimator's work on a frame.
    frontend_wait: Latencies,
    frontend_work: Latencies,
    estimator_work: Latencies,
    latest: Mutex<Option<Estimate>>,
    /// Recent body poses `T_w_b` by sensor time, for localising detections.
    poses: Mutex<VecDeque<(TimestampNs, Isometry3<f64>)>>,
    /// The front end's stereo-triangulated features of recent frames (the target's range when
    /// there is no depth stream).
    stereo_points: Mutex<VecDeque<(TimestampNs, Vec<crate::target::StereoPoint>)>>,
    target: Mutex<TargetTrack>,
    timesync: Mutex<TimeSync>,
    /// The autopilot's (system, component), once its HEARTBEAT was heard.
    autopilot: Mutex<Option<(u8, u8)>>,
    ingest_s: Mutex<Option<f64>>,
    /// The MAVLink IMU ingest's counters (`[source] imu = "mavlink"`), else None.
    imu_mavlink: Mutex<Option<MavlinkImuStats>>,
    /// Whether the IMU queue was full at the last forward (the error is logged once per episode).
    imu_queue_full: AtomicBool,
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}

/// Seconds of pose history kept for the detector (its latency is well below).
const POSE_HISTORY_NS: i64 = 5_000_000_000;
/// Longest gap between a detection's frame and the nearest pose, ns.
const POSE_MATCH_NS: i64 = 30_000_000;
/// Every blocking wait in the pipeline is at most this, so the stop flag is seen.
const POLL: Duration = Duration::from_millis(100);

impl Shared {
    fn stopped(&self) -> bool {
        self.stop.load(Ordering::Relaxed)
    }

    fn pose_at(&self, t: TimestampNs) -> Option<Isometry3<f64>> {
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
}

/// The one IMU path of both sources: counts the sample and queues it for the estimator. IMU is
/// never dropped: a full queue (the estimator `imu_queue` samples behind) makes the caller wait
/// (logged once per episode); false when the pipeline stops meanwhile.
fn forward_imu(tx: &Sender<Stamped<ImuSample>>, s: Stamped<ImuSample>, shared: &Shared) -> bool {
    Counters::add(&shared.counters.imu_in, 1);
    let full = tx.is_full();
    if full && !shared.imu_queue_full.load(Ordering::Relaxed) {
        tracing::error!(
            "the estimator is {} IMU samples behind: IMU ingest waits",
            tx.len()
        );
    }
    shared.imu_queue_full.store(full, Ordering::Relaxed);
    send_or_stop(tx, s, shared)
}

/// Sends on a bounded channel, waiting while it is full but giving up when the pipeline stops.
fn send_or_stop<T>(tx: &Sender<T>, mut v: T, shared: &Shared) -> bool {
    loop {
        match tx.send_timeout(v, POLL) {
            Ok(()) => return true,
            Err(crossbeam_channel::SendTimeoutError::Timeout(back)) => {
                if shared.stopped() {
                    return false;
                }
                v = back;
            }
            Err(crossbeam_channel::SendTimeoutError::Disconnected(_)) => return false,
        }
    }
}

fn spawn<F: FnOnce() + Send + 'static>(
    name: &'static str,
    f: F,
) -> Result<(&'static str, JoinHandle<()>), ServiceError> {
    std::thread::Builder::new()
        .name(name.into())
        .spawn(f)
        .map(|h| (name, h))
        .map_err(|e| ServiceError::Spawn(name, e))
}

/// [`GroundTruthOdometry`] over the sequence's ground truth (an error naming the folder when it
/// has none): `[service] odometry = "ground-truth"`.
pub fn ground_truth_odometry(seq: &EurocSequence) -> Result<Box<dyn Odometry>, ServiceError> {
    let gt = seq
        .groundtruth
        .clone()
        .ok_or_else(|| ServiceError::NoGroundTruth(seq.root.clone()))?;
    let o = GroundTruthOdometry::new(gt)
        .ok_or_else(|| ServiceError::NoGroundTruth(seq.root.clone()))?;
    Ok(Box::new(o))
}

/// The sliding-window VIO with `[estimator]` (the default, `[service] odometry = "vio"`).
pub fn vio_odometry(
    cfg: &Config,
) -> impl FnOnce(&EurocSequence) -> Result<Box<dyn Odometry>, ServiceError> + use<> {
    let params = cfg.estimator;
    let stereo = cfg.frontend.stereo;
    move |seq| {
        // The IMU noise model comes from the folder even when the IMU is PX4's.
        Ok(Box::new(super::VioOdometry::from_sequence(seq, params, stereo)?) as Box<dyn Odometry>)
    }
}

/// Runs the service with `cfg` and the estimator `[service] odometry` names until SIGTERM/SIGINT, `stop`,
/// `[service] duration_s` or the end of the source. Start-up problems are errors; READY=1 goes
/// to systemd once everything is open.
pub fn run(cfg: &Config, stop: Arc<AtomicBool>) -> Result<RunReport, ServiceError> {
    match cfg.service.odometry {
        crate::config::OdometryKind::Vio => run_with(cfg, stop, vio_odometry(cfg)),
        crate::config::OdometryKind::GroundTruth => run_with(cfg, stop, ground_truth_odometry),
    }
}

/// [`run`] with another estimator, made from the opened sequence (its calibration, IMU noise).
pub fn run_with(
    cfg: &Config,
    stop: Arc<AtomicBool>,
    make_odometry: impl FnOnce(&EurocSequence) -> Result<Box<dyn Odometry>, ServiceError>,
) -> Result<RunReport, ServiceError> {
    let start = Instant::now();
    if cfg.follow.enabled && cfg.target.model.as_os_str().is_empty() {
        return Err(ServiceError::FollowWithoutModel);
    }
    if cfg.follow.enabled && cfg.mavlink.url.is_empty() {
        return Err(ServiceError::FollowWithoutLink);
    }
    let live_imu = cfg.source.imu == ImuSourceKind::Mavlink;
    if live_imu {
        if cfg.mavlink.url.is_empty() {
            return Err(ServiceError::MavlinkImuWithoutLink);
        }
        if cfg.source.speed != 1.0 {
            return Err(ServiceError::LiveSpeed(cfg.source.speed));
        }
        if cfg.service.odometry == OdometryKind::GroundTruth {
            return Err(ServiceError::LiveGroundTruth);
        }
    }
    if cfg.source.path.as_os_str().is_empty() {
        return Err(ServiceError::NoSource);
    }
    let root = cfg.source.path.clone();
    let seq = EurocSequence::open(&root, &cfg.read_options())?;
    let cam0 = seq
        .cam0
        .as_ref()
        .ok_or_else(|| ServiceError::MissingStream(root.clone(), "cam0"))?
        .calib
        .clone();
    if seq.imu.is_none() && !live_imu {
        return Err(ServiceError::MissingStream(root.clone(), "imu0"));
    }
    let stereo = cfg.frontend.stereo && seq.cam1.is_some() && !seq.stereo_pairs.is_empty();
    let cam1 = seq
        .cam1
        .as_ref()
        .filter(|_| stereo)
        .map(|c| c.calib.clone());
    let odometry = make_odometry(&seq)?;
    let estimator_name = odometry.name();
    tracing::warn!("estimator: {estimator_name}");
    let detector = if cfg.target.model.as_os_str().is_empty() {
        None
    } else {
        let opts = DetectorOptions {
            threads: cfg.target.detector_threads,
            ..DetectorOptions::default()
        };
        let d =
            Detector::from_file(&cfg.target.model, opts).map_err(|err| ServiceError::Detector {
                path: cfg.target.model.clone(),
                err,
            })?;
        let depth = DepthStream::open(&root)?;
        if depth.is_none() {
            if stereo {
                tracing::info!(
                    "{}: no depth0 stream; the target's range comes from stereo matches in its box",
                    root.display()
                );
            } else {
                tracing::warn!(
                    "{}: no depth0 stream and no stereo; detections cannot be localised",
                    root.display()
                );
            }
        }
        Some((d, depth))
    };
    // The front end triangulates stereo ranges only when a detector needs them (no depth0).
    let detector_wants_stereo = detector.as_ref().is_some_and(|(_, d)| d.is_none());
    let link = if cfg.mavlink.url.is_empty() {
        tracing::info!("no [mavlink] url: estimates are not sent anywhere");
        None
    } else {
        let l = Link::open(
            &cfg.mavlink.url,
            cfg.mavlink.system_id,
            cfg.mavlink.component_id,
        )?;
        tracing::info!(
            "MAVLink on {} as system {} component {}",
            l.url(),
            cfg.mavlink.system_id,
            cfg.mavlink.component_id
        );
        Some(Arc::new(l))
    };
    let t_flu_imu = cfg.mounting().expect("validated with the config");

    let shared = Arc::new(Shared {
        stop: AtomicBool::new(false),
        counters: Counters::default(),
        frame_latency: Latencies::default(),
        imu_latency: Latencies::default(),
        detector_latency: Latencies::default(),
        frontend_wait: Latencies::default(),
        frontend_work: Latencies::default(),
        estimator_work: Latencies::default(),
        latest: Mutex::new(None),
        poses: Mutex::new(VecDeque::new()),
        stereo_points: Mutex::new(VecDeque::new()),
        target: Mutex::new(TargetTrack::new(TrackParams::from_config(&cfg.target))),
        timesync: Mutex::new(TimeSync::new()),
        autopilot: Mutex::new(None),
        ingest_s: Mutex::new(None),
        imu_mavlink: Mutex::new(live_imu.then(MavlinkImuStats::default)),
        imu_queue_full: AtomicBool::new(false),
    });

    let (frame_tx, frame_rx) = drop_oldest::<Arc<Stamped<Frame>>>(cfg.source.frame_queue);
    let frames_dropped = frame_tx.drop_counter();
    let (det_tx, det_rx) = drop_oldest::<Arc<Stamped<Frame>>>(1);
    let (imu_tx, imu_rx) = bounded::<Stamped<ImuSample>>(cfg.source.imu_queue);
    let (feat_tx, feat_rx) = bounded::<Stamped<FrameFeatures>>(8);
    let (est_tx, est_rx) = bounded::<Estimate>(256);
    let (ack_tx, ack_rx) = bounded::<(MavCmd, MavResult)>(16);
    let mut threads = Vec::new();

    // Ingest. With the MAVLink IMU the frames are live, on our clock: `depth_shift` maps their
    // times back onto the recording's for the depth0 stream.
    let (source, depth_shift): (Box<dyn Source>, TimestampNs) = if live_imu {
        let start = match cfg.source.replay_start_mono_ns {
            0 => monotonic_ns(),
            t => t,
        };
        let cam = ReplayCamera::new(seq, stereo, start);
        let shift = cam.shift_ns();
        (Box::new(cam), shift)
    } else {
        let replay = EurocReplay {
            seq,
            speed: cfg.source.speed,
            stereo,
        };
        (Box::new(replay), 0)
    };
    tracing::info!("source: {}", source.describe());
    tracing::info!(
        "IMU: {}",
        if live_imu {
            "PX4's HIGHRES_IMU on the MAVLink link (FRD -> FLU body), on our clock via TIMESYNC"
        } else {
            "the replayed folder's imu0"
        }
    );
    let live_imu_tx = live_imu.then(|| imu_tx.clone());
    {
        let shared = shared.clone();
        let with_detector = detector.is_some();
        threads.push(spawn("ingest", move || {
            let t0 = Instant::now();
            let mut complete = true;
            let stopped = || shared.stopped();
            source.run(&stopped, &mut |ev| {
                if shared.stopped() {
                    complete = false;
                    return false;
                }
                match ev {
                    Event::Imu(s) => {
                        if !forward_imu(&imu_tx, Stamped::now(s), &shared) {
                            complete = false;
                            return false;
                        }
                    }
                    Event::Frame(f) => {
                        Counters::add(&shared.counters.frames_in, 1);
                        let m = Arc::new(Stamped::now(f));
                        if with_detector {
                            det_tx.send(m.clone());
                        }
                        frame_tx.send(m);
                    }
                }
                true
            });
            if complete {
                *lock(&shared.ingest_s) = Some(t0.elapsed().as_secs_f64());
                tracing::info!("the source ended after {:.2} s", t0.elapsed().as_secs_f64());
            }
        })?);
    }

    // Front end, on the backend `[frontend] backend` names (never a silent CPU fallback for
    // `gpu`; `auto` says which it took).
    let gpu = match cfg.frontend.backend {
        Backend::Cpu => None,
        Backend::Gpu => Some(GpuContext::new().map_err(ServiceError::Gpu)?),
        Backend::Auto => GpuContext::new()
            .inspect_err(|e| tracing::info!("front end backend auto: {e}; running on the CPU"))
            .ok(),
    };
    if let Some(g) = &gpu {
        tracing::info!(
            "front end KLT on the GPU: {} ({:?})",
            g.info.name,
            g.info.backend
        );
    }
    {
        let shared = shared.clone();
        let mut params = cfg.frontend.tracker_params();
        params.stereo = stereo;
        let cam0 = cam0.clone();
        // cam1 -> cam0, for the stereo ranges of the target.
        let t_c0_c1 = cam1
            .as_ref()
            .map(|c1| cam0.t_b_s.inverse() * c1.t_b_s)
            .filter(|_| detector_wants_stereo);
        threads.push(spawn("frontend", move || {
            let mut tracker = Tracker::new(params, &cam0, cam1.as_ref());
            let mut stereo_depths = crate::target::StereoDepths::default();
            if let Some(g) = gpu {
                tracker = tracker.with_gpu(g);
            }
            let mut out = FrameFeatures::default();
            loop {
                let m = match frame_rx.recv_timeout(POLL) {
                    Ok(m) => m,
                    Err(RecvTimeoutError::Timeout) if !shared.stopped() => continue,
                    Err(_) => break,
                };
                let f = &m.v;
                let right = f.cam1.as_ref().map(|i| i.as_raw().as_slice());
                let t0 = Instant::now();
                shared
                    .frontend_wait
                    .push(t0.duration_since(m.arrival).as_secs_f64() * 1e3);
                let r = tracker.process(f.t_ns, f.cam0.as_raw(), right, &mut out);
                shared.frontend_work.push(t0.elapsed().as_secs_f64() * 1e3);
                match r {
                    Ok(()) => {
                        Counters::add(&shared.counters.frames_tracked, 1);
                        if let Some(t_c0_c1) = &t_c0_c1 {
                            let mut q = lock(&shared.stereo_points);
                            // Reuse the oldest buffer once the history is full.
                            let mut buf = if q.len() >= 8 {
                                q.pop_front().map(|e| e.1).unwrap_or_default()
                            } else {
                                Vec::new()
                            };
                            stereo_depths.compute(&out, t_c0_c1, &mut buf);
                            q.push_back((out.t_ns, buf));
                        }
                        let s = Stamped {
                            v: out.clone(),
                            arrival: m.arrival,
                            mono_ns: m.mono_ns,
                        };
                        if !send_or_stop(&feat_tx, s, &shared) {
                            break;
                        }
                    }
                    Err(e) => {
                        Counters::add(&shared.counters.frontend_errors, 1);
                        tracing::warn!("front end skipped the frame at {} ns: {e}", f.t_ns);
                    }
                }
            }
        })?);
    }

    // Estimator.
    let estimator_handle = {
        let shared = shared.clone();
        let est_tx = link.as_ref().map(|_| est_tx);
        let mut odometry = odometry;
        let publish = move |e: Option<EstimatorOutput>,
                            arrival: Instant,
                            mono: i64,
                            from_frame: bool,
                            shared: &Shared| {
            let Some(out) = e else { return };
            Counters::add(&shared.counters.estimates, 1);
            let est = Estimate {
                out,
                arrival,
                arrival_mono_ns: mono,
                from_frame,
            };
            *lock(&shared.latest) = Some(est);
            {
                let mut poses = lock(&shared.poses);
                poses.push_back((out.t_ns, out.state.pose()));
                while poses
                    .front()
                    .is_some_and(|p| p.0 < out.t_ns - POSE_HISTORY_NS)
                {
                    poses.pop_front();
                }
            }
            if let Some(tx) = &est_tx {
                if tx.try_send(est).is_err() {
                    Counters::add(&shared.counters.estimates_dropped, 1);
                }
            }
        };
        spawn("estimator", move || {
            let mut stash: Option<Stamped<ImuSample>> = None;
            let (mut imu_open, mut feat_open) = (true, true);
            let none_imu = never::<Stamped<ImuSample>>();
            let none_feat = never::<Stamped<FrameFeatures>>();
            // A live IMU never ends: the run ends with the frames. A replayed one is used up.
            while (feat_open || (imu_open && !live_imu)) && !shared.stopped() {
                if signals::take_reset_request() {
                    tracing::warn!("SIGUSR1: estimator reset requested");
                    odometry.request_reset();
                }
                let imu_r = if imu_open { &imu_rx } else { &none_imu };
                let feat_r = if feat_open { &feat_rx } else { &none_feat };
                select! {
                    recv(imu_r) -> m => match m {
                        Ok(m) => {
                            for s in stash.take().into_iter().chain(std::iter::once(m)) {
                                let e = odometry.imu(&s.v);
                                publish(e, s.arrival, s.mono_ns, false, &shared);
                            }
                        }
                        Err(_) => imu_open = false,
                    },
                    recv(feat_r) -> m => match m {
                        Ok(f) => {
                            // Every IMU sample up to the frame's time first.
                            loop {
                                let s = match stash.take() {
                                    Some(s) => s,
                                    None => match imu_rx.try_recv() {
                                        Ok(s) => s,
                                        Err(_) => break,
                                    },
                                };
                                if s.v.t_ns > f.v.t_ns {
                                    stash = Some(s);
                                    break;
                                }
                                let e = odometry.imu(&s.v);
                                publish(e, s.arrival, s.mono_ns, false, &shared);
                            }
                            let t0 = Instant::now();
                            let e = odometry.frame(&f.v);
                            shared.estimator_work.push(t0.elapsed().as_secs_f64() * 1e3);
                            publish(e, f.arrival, f.mono_ns, true, &shared);
                        }
                        Err(_) => feat_open = false,
                    },
                    default(POLL) => {}
                }
            }
            tracing::debug!("estimator finished");
        })?
    };
    threads.push(estimator_handle);

    // Detector + target localisation.
    if let Some((mut det, depth)) = detector {
        let shared = shared.clone();
        let tc = cfg.target.clone();
        let camera = Camera::from_calibration(&cam0);
        let t_b_c = cam0.t_b_s;
        threads.push(spawn("detector", move || {
            let mut warned_pose = false;
            loop {
                let m = match det_rx.recv_timeout(POLL) {
                    Ok(m) => m,
                    Err(RecvTimeoutError::Timeout) if !shared.stopped() => continue,
                    Err(_) => break,
                };
                let t = m.v.t_ns;
                let rgb = image::DynamicImage::ImageLuma8(m.v.cam0.clone()).to_rgb8();
                let t0 = Instant::now();
                let dets = match det.detect(&rgb) {
                    Ok(d) => d,
                    Err(e) => {
                        tracing::warn!("detector: frame at {t} ns skipped: {e}");
                        continue;
                    }
                };
                shared
                    .detector_latency
                    .push(t0.elapsed().as_secs_f64() * 1e3);
                Counters::add(&shared.counters.detector_runs, 1);
                let Some(best) = dets
                    .iter()
                    .filter(|d| d.class == tc.class && d.score >= tc.min_score)
                    .max_by(|a, b| a.score.total_cmp(&b.score))
                else {
                    continue;
                };
                Counters::add(&shared.counters.detections, 1);
                let b = BoxPx::from(best);
                let z = match depth.as_ref().map(|d| d.load(t - depth_shift, 2_000_000)) {
                    None => lock(&shared.stereo_points)
                        .iter()
                        .find(|e| e.0 == t)
                        .and_then(|e| {
                            crate::target::median_stereo_depth(
                                &e.1,
                                &b,
                                tc.depth_window.max(0.6),
                                tc.min_depth_m,
                                tc.max_depth_m,
                                2,
                            )
                        }),
                    Some(r) => match r {
                        Ok(Some(img)) => crate::target::median_depth(
                            &img,
                            &b,
                            tc.depth_window,
                            tc.min_depth_m,
                            tc.max_depth_m,
                        ),
                        Ok(None) => None,
                        Err(e) => {
                            tracing::warn!("depth: {e}");
                            None
                        }
                    },
                };
                let Some(z) = z else { continue };
                let Some(t_w_b) = shared.pose_at(t) else {
                    if !warned_pose {
                        tracing::warn!("no pose near the detection's frame time yet");
                        warned_pose = true;
                    }
                    continue;
                };
                if let Some(p) = crate::target::localise(&camera, &b, z, &t_w_b, &t_b_c) {
                    let outcome = lock(&shared.target).update(t, &p);
                    tracing::debug!("target at {p:?} ({outcome:?}), range {z:.2} m");
                    if matches!(
                        outcome,
                        crate::target::track::UpdateOutcome::Accepted
                            | crate::target::track::UpdateOutcome::Started
                    ) {
                        Counters::add(&shared.counters.target_updates, 1);
                    }
                }
            }
        })?);
    }

    // MAVLink.
    if let Some(link) = &link {
        {
            let shared = shared.clone();
            let link = link.clone();
            threads.push(spawn("mavlink-rx", move || {
                link_rx(&link, &shared, &ack_tx, live_imu_tx.as_ref());
            })?);
        }
        let shared = shared.clone();
        let link = link.clone();
        let cfg = cfg.clone();
        threads.push(spawn("mavlink-tx", move || {
            link_tx(&link, &shared, &cfg, &t_flu_imu, est_rx, ack_rx, live_imu);
        })?);
    }

    // Supervise: health, watchdog, status, stop.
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
        if signals::stop_requested() || stop.load(Ordering::Relaxed) {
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
                &shared,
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
    let stop_s = stop_at.elapsed().as_secs_f64();
    let c = &shared.counters;
    let elapsed = running.elapsed().as_secs_f64();
    let sent = Counters::get(&c.odometry_sent);
    let report = RunReport {
        estimator: estimator_name,
        imu_source: if live_imu { "mavlink" } else { "euroc" },
        stop_reason,
        elapsed_s: elapsed,
        stop_s,
        ingest_s: *lock(&shared.ingest_s),
        imu_in: Counters::get(&c.imu_in),
        frames_in: Counters::get(&c.frames_in),
        frames_dropped: frames_dropped.load(Ordering::Relaxed),
        frames_tracked: Counters::get(&c.frames_tracked),
        estimates: Counters::get(&c.estimates),
        estimates_dropped: Counters::get(&c.estimates_dropped),
        odometry_sent: sent,
        odometry_hz: sent as f64 / elapsed.max(1e-9),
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
        link_received: Counters::get(&c.link_received),
        link_errors: Counters::get(&c.link_errors),
        imu_mavlink: *lock(&shared.imu_mavlink),
    };
    tracing::info!("stopped in {:.3} s", stop_s);
    Ok(report)
}

/// One status line: rates since the last line, drops, latencies, target and link state.
fn status_line(shared: &Shared, dropped: u64, last: &mut (Instant, u64), healthy: bool) -> String {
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
    format!(
        "{} frames in {} dropped {} tracked {}; odometry {:.1} Hz (sent {}); latency frame->odometry median {:.1} ms p99 {:.1} ms (queue {:.1}, front end {:.1}, estimator {:.2} ms), imu->odometry median {:.2} ms; detector {} runs median {:.0} ms, {} detections, target {}; setpoints {}; timesync offset {}; link rx {} bad {}{}",
        if healthy { "healthy" } else { "UNHEALTHY" },
        Counters::get(&c.frames_in),
        dropped,
        Counters::get(&c.frames_tracked),
        hz,
        sent,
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
        Counters::get(&c.link_received),
        Counters::get(&c.link_errors),
        imu,
    )
}

/// Receiving: answers TIMESYNC requests at once (the answer's `tc1` should be as fresh as
/// possible), takes answers to ours, notes the autopilot and forwards COMMAND_ACKs; with
/// `imu` (the MAVLink IMU source) turns HIGHRES_IMU into samples on our clock with the current
/// TIMESYNC offset and queues them like the replayed IMU (never dropped).
fn link_rx(
    link: &Link,
    shared: &Shared,
    ack_tx: &Sender<(MavCmd, MavResult)>,
    imu: Option<&Sender<Stamped<ImuSample>>>,
) {
    let mut ingest = HighresImuIngest::new();
    let mut counters = crate::link::connection::LinkCounters::default();
    let mut seen = (0u64, 0u64);
    while !shared.stopped() {
        let got = link.recv(&mut counters);
        let c = &shared.counters;
        Counters::add(&c.link_received, counters.received - seen.0);
        Counters::add(&c.link_errors, counters.recv_errors - seen.1);
        seen = (counters.received, counters.recv_errors);
        let Some((h, m)) = got else { continue };
        let from = (h.system_id.min(255) as u8, h.component_id);
        match m {
            MavMessage::TIMESYNC(t) => match classify(t.tc1, t.ts1) {
                TimesyncKind::Request { ts1 } => {
                    match link.send(&messages::timesync_reply(ts1, monotonic_ns(), from)) {
                        Ok(true) => Counters::add(&c.timesync_answered, 1),
                        Ok(false) => {}
                        Err(e) => tracing::warn!("{e}"),
                    }
                }
                TimesyncKind::Response { tc1, ts1 } => {
                    lock(&shared.timesync).response(tc1, ts1, monotonic_ns());
                }
            },
            MavMessage::HEARTBEAT(hb) if hb.autopilot != MavAutopilot::MAV_AUTOPILOT_INVALID => {
                let mut a = lock(&shared.autopilot);
                if a.is_none() {
                    tracing::info!("autopilot heard: system {} component {}", from.0, from.1);
                }
                *a = Some(from);
            }
            MavMessage::COMMAND_ACK(a) => {
                let _ = ack_tx.try_send((a.command, a.result));
            }
            MavMessage::HIGHRES_IMU(d) => {
                let Some(tx) = imu else { continue };
                let now = monotonic_ns();
                let offset = lock(&shared.timesync).offset_ns();
                let got = ingest.take(&d, offset, now);
                *lock(&shared.imu_mavlink) = Some(ingest.stats());
                if let Ok(s) = got {
                    let s = Stamped {
                        v: s,
                        arrival: Instant::now(),
                        mono_ns: now,
                    };
                    if !forward_imu(tx, s, shared) {
                        break;
                    }
                }
            }
            _ => {}
        }
    }
}

/// Sending: ODOMETRY for each estimate (IMU-rate ones thinned to `odometry_max_hz`), HEARTBEAT,
/// our TIMESYNC requests, and in follow mode the setpoint stream and OFFBOARD requests.
///
/// `live_imu` (`[source] imu = "mavlink"`): estimates are on our clock, so ODOMETRY's
/// `time_usec` is the estimate's own sensor time (not its input's arrival); HIGHRES_IMU is asked
/// for with SET_MESSAGE_INTERVAL until acknowledged; and until the first TIMESYNC answer (no
/// IMU is usable before it) our requests go out at 5 Hz.
#[allow(clippy::too_many_arguments)]
fn link_tx(
    link: &Link,
    shared: &Shared,
    cfg: &Config,
    t_flu_imu: &Isometry3<f64>,
    est_rx: Receiver<Estimate>,
    ack_rx: Receiver<(MavCmd, MavResult)>,
    live_imu: bool,
) {
    let m = &cfg.mavlink;
    let c = &shared.counters;
    let period = |hz: f64| Duration::from_secs_f64(1.0 / hz);
    let ticker = tick(Duration::from_millis(5));
    let start = Instant::now();
    let mut next_hb = start;
    let mut next_ts = start + Duration::from_millis(200);
    let mut next_sp = start;
    let min_gap_ns = (0.95e9 / m.odometry_max_hz) as i64;
    let mut last_sent_t: Option<TimestampNs> = None;
    let mut follow = cfg
        .follow
        .enabled
        .then(|| FollowController::new(cfg.follow.clone()));
    let mut requester = OffboardRequester::new(&cfg.follow);
    let mut interval =
        live_imu.then(|| IntervalRequester::new(HIGHRES_IMU_ID, m.highres_imu_hz, 1.0));
    let mut last_sp_at: Option<Instant> = None;
    // True only when the message went out: on `udpin` nothing does before PX4 is heard, and
    // the OFFBOARD wait must count setpoints PX4 could see.
    let send = |msg: &MavMessage| -> bool {
        match link.send(msg) {
            Ok(sent) => sent,
            Err(e) => {
                tracing::warn!("{e}");
                false
            }
        }
    };
    let target = || lock(&shared.autopilot).unwrap_or((m.system_id, m.autopilot_component_id));
    let mut est_rx = Some(est_rx);
    let none_est = never::<Estimate>();
    while !shared.stopped() {
        let er = est_rx.as_ref().unwrap_or(&none_est);
        select! {
            recv(er) -> e => match e {
                Ok(e) => {
                    let due = e.from_frame
                        || last_sent_t.is_none_or(|t| e.out.t_ns - t >= min_gap_ns || e.out.t_ns < t);
                    if due {
                        let stamp_ns = if live_imu { e.out.t_ns } else { e.arrival_mono_ns };
                        let msg = messages::odometry(&e.out, t_flu_imu, (stamp_ns.max(0) / 1000) as u64);
                        if send(&msg) {
                            Counters::add(&c.odometry_sent, 1);
                            let ms = e.arrival.elapsed().as_secs_f64() * 1e3;
                            if e.from_frame {
                                shared.frame_latency.push(ms);
                            } else {
                                shared.imu_latency.push(ms);
                            }
                        }
                        if !e.from_frame {
                            last_sent_t = Some(e.out.t_ns);
                        }
                    }
                }
                Err(_) => est_rx = None,
            },
            recv(ack_rx) -> a => {
                if let Ok((cmd, res)) = a {
                    tracing::info!("COMMAND_ACK {cmd:?}: {res:?}");
                    let t_s = start.elapsed().as_secs_f64();
                    requester.ack(cmd, res, t_s);
                    if let Some(i) = interval.as_mut() {
                        i.ack(cmd, res, t_s);
                    }
                }
            },
            recv(ticker) -> _ => {}
        }
        let now = Instant::now();
        if now >= next_hb {
            if send(&messages::heartbeat()) {
                Counters::add(&c.heartbeats_sent, 1);
            }
            next_hb = (next_hb + period(m.heartbeat_hz)).max(now);
        }
        if m.timesync_hz > 0.0 && now >= next_ts {
            let ts1 = monotonic_ns();
            let known = {
                let mut ts = lock(&shared.timesync);
                ts.sent(ts1);
                ts.offset_ns().is_some()
            };
            send(&messages::timesync_request(ts1));
            let every = if live_imu && !known {
                period(m.timesync_hz.max(5.0))
            } else {
                period(m.timesync_hz)
            };
            next_ts = (next_ts + every).max(now);
        }
        if let Some(i) = interval.as_mut() {
            let t_s = start.elapsed().as_secs_f64();
            if let Some(confirmation) = i.poll(t_s) {
                let msg = messages::set_message_interval(
                    i.message_id,
                    i.interval_us,
                    target(),
                    confirmation,
                );
                if send(&msg) {
                    tracing::info!(
                        "asked the autopilot for HIGHRES_IMU every {} us (try {})",
                        i.interval_us,
                        confirmation + 1
                    );
                    i.sent(t_s);
                }
            }
        }
        let Some(fc) = follow.as_mut() else { continue };
        if now < next_sp {
            continue;
        }
        next_sp = (next_sp + period(cfg.follow.setpoint_hz)).max(now);
        let Some(e) = *lock(&shared.latest) else {
            continue;
        };
        let t_w_flu = e.out.state.pose() * t_flu_imu.inverse();
        let fwd = t_w_flu.rotation * Vector3::x();
        let vehicle = (t_w_flu.translation.vector, fwd.y.atan2(fwd.x));
        let tracked = lock(&shared.target).state_at(e.out.t_ns).map(|(p, _)| p);
        let dt = last_sp_at.map_or(0.0, |t| now.duration_since(t).as_secs_f64());
        last_sp_at = Some(now);
        let sp = fc.step(dt, vehicle, tracked);
        let (p_ned, yaw_ned) = setpoint_to_ned(&sp);
        let boot_ms = (monotonic_ns() / 1_000_000) as u32;
        if send(&messages::position_target(
            boot_ms,
            &p_ned,
            yaw_ned,
            target(),
        )) {
            Counters::add(&c.setpoints_sent, 1);
            let t_s = start.elapsed().as_secs_f64();
            requester.setpoint_sent(t_s);
            match requester.poll(t_s) {
                Some(Request::SetModeOffboard { confirmation }) => {
                    tracing::info!("requesting OFFBOARD");
                    send(&messages::set_mode_offboard(target(), confirmation));
                }
                Some(Request::Arm { confirmation }) => {
                    tracing::info!("requesting ARM");
                    send(&messages::arm(true, target(), confirmation));
                }
                None => {}
            }
        }
    }
}
