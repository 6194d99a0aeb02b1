//! The real-time pipeline of `rpeod run`.
//!
//! ```text
//!  ingest ──frames (drop-oldest, frame_queue)──► front end ──features (8)──► estimator ──► link tx
//!    │   └─newest frame (drop-oldest, 1)──► detector ──► target track ─────────────────────┘ (follow)
//!    └────────IMU (bounded imu_queue, never dropped)──────────────────────► estimator
//!  link rx ──► TIMESYNC answers; HEARTBEAT, COMMAND_ACK, PARAM_VALUE, position ──► link tx
//!     └──HIGHRES_IMU ([source] imu = "mavlink"; FRD -> FLU, onto our clock)──► the IMU queue
//! ```
//!
//! With `[source] imu = "mavlink"` the camera source replays only frames, stamped on our clock
//! (`looped::LoopedReplay` with live pacing), the IMU comes from PX4's HIGHRES_IMU on the link (asked for with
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
//! stop ([`Control`]: SIGTERM, SIGINT, SIGHUP) ends the process within a second.
//!
//! Here the run is put together: [`startup`](super::startup) opens and checks, each thread
//! lives in its [`stages`](super::stages) module, the [`supervisor`](super::supervisor) runs
//! and stops them, [`report`](super::report) says what happened.

use std::sync::Arc;
use std::time::Instant;

use crossbeam_channel::bounded;

use super::control::Control;
use super::error::ServiceError;
use super::ev_stream::EvStreamParams;
use super::odometry::{Odometry, ground_truth_odometry};
use super::queue::drop_oldest;
use super::report::RunReport;
use super::shared::{Estimate, Shared, Stamped};
use super::stages::{detector, estimator, frontend, ingest, link_rx, link_tx};
use super::startup::{self, Opened};
use super::supervisor::supervise;
use super::vio_odometry::vio_odometry;
use crate::config::{Config, OdometryKind};
use crate::dataset::EurocSequence;
use crate::dataset::player::Frame;
use crate::frontend::FrameFeatures;
use crate::link::autopilot::AutopilotReport;
use crate::types::ImuSample;

/// Runs the service with `cfg` and the estimator `[service] odometry` names until `control`
/// asks for a stop, `[service] duration_s` or the end of the source. Start-up problems are
/// errors; READY=1 goes to systemd once everything is open.
pub fn run(cfg: &Config, control: &Control) -> Result<RunReport, ServiceError> {
    match cfg.service.odometry {
        OdometryKind::Vio => run_with(cfg, control, vio_odometry(cfg)),
        OdometryKind::GroundTruth => run_with(cfg, control, ground_truth_odometry),
    }
}

/// [`run`] with another estimator, made from the opened sequence (its calibration, IMU noise).
pub fn run_with(
    cfg: &Config,
    control: &Control,
    make_odometry: impl FnOnce(&EurocSequence) -> Result<Box<dyn Odometry>, ServiceError>,
) -> Result<RunReport, ServiceError> {
    let start = Instant::now();
    let o: Opened = startup::open(cfg, make_odometry)?;
    let (stereo, live_imu) = (o.stereo, o.live_imu);
    let estimator_name = o.odometry.name();
    // The front end triangulates stereo ranges only when a detector needs them (no depth).
    let detector_wants_stereo = o.detector.as_ref().is_some_and(|(_, d)| d.is_stereo());

    let mut shared = Shared::new(cfg, live_imu);
    shared.cameras = o.rig.as_ref().map(|r| r.stats());
    let shared = Arc::new(shared);
    let (frame_tx, frame_rx) = drop_oldest::<Arc<Stamped<Frame>>>(cfg.source.frame_queue);
    let frames_dropped = frame_tx.drop_counter();
    let (det_tx, det_rx) = drop_oldest::<Arc<Stamped<Frame>>>(1);
    let (imu_tx, imu_rx) = bounded::<Stamped<ImuSample>>(cfg.source.imu_queue);
    let (feat_tx, feat_rx) = bounded::<Stamped<FrameFeatures>>(8);
    let (est_tx, est_rx) = bounded::<Estimate>(256);
    let (report_tx, report_rx) = bounded::<AutopilotReport>(64);
    let mut threads = Vec::new();

    let ev = EvStreamParams::from_config(cfg, live_imu, crate::vio::imu_params(&o.seq).noise);
    // The GPU opens (hundreds of ms) before ingest starts, so no frame waits on it and a
    // failure leaves no thread running.
    let gpu = frontend::gpu(cfg)?;
    let (source, depth_shift) = ingest::source(cfg, o.seq, o.rig, stereo, live_imu);
    let live_imu_tx = live_imu.then(|| imu_tx.clone());
    threads.push(ingest::start(
        shared.clone(),
        source,
        imu_tx,
        frame_tx,
        o.detector.is_some().then_some(det_tx),
    )?);
    let setup = frontend::FrontendSetup {
        stereo,
        cam0: o.cam0.clone(),
        cam1: o.cam1,
        stereo_ranges: detector_wants_stereo,
        gpu,
    };
    threads.push(frontend::start(
        shared.clone(),
        cfg,
        setup,
        frame_rx,
        feat_tx,
    )?);
    threads.push(estimator::start(
        shared.clone(),
        control.clone(),
        o.odometry,
        imu_rx,
        feat_rx,
        o.link.as_ref().map(|_| est_tx),
        live_imu,
    )?);
    if let Some(d) = o.detector {
        threads.push(detector::start(
            shared.clone(),
            cfg,
            d,
            &o.cam0,
            depth_shift,
            det_rx,
        )?);
    }
    if let Some(link) = &o.link {
        threads.push(link_rx::start(
            shared.clone(),
            link.clone(),
            report_tx,
            live_imu_tx,
        )?);
        threads.push(link_tx::start(
            shared.clone(),
            link.clone(),
            cfg,
            control.clone(),
            o.t_flu_imu,
            est_rx,
            report_rx,
            live_imu,
            ev,
        )?);
    }

    let outcome = supervise(
        cfg,
        &shared,
        control,
        threads,
        &frames_dropped,
        &o.root,
        start,
        o.link.is_some(),
    );
    let report = RunReport::collect(
        &shared,
        &outcome,
        estimator_name,
        live_imu,
        frames_dropped.load(std::sync::atomic::Ordering::Relaxed),
    );
    tracing::info!("stopped in {:.3} s", outcome.stop_s);
    Ok(report)
}
