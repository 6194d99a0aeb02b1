//! PX4's IMU without the rest of the service: one thread on a [`Link`] that keeps TIMESYNC
//! running (answering the autopilot's requests, sending ours), asks for HIGHRES_IMU with
//! SET_MESSAGE_INTERVAL and hands out the samples on our clock, for `rpeod record --imu
//! mavlink`.
//!
//! The pieces are the service's own ([`TimeSync`], [`HighresImuIngest`], [`IntervalRequester`],
//! the message builders): a recording's IMU is mapped exactly as a flight's. Samples go out
//! through an unbounded channel: a recorder that falls behind delays them, it never loses them.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use crossbeam_channel::{Receiver, Sender, unbounded};
use mavlink::dialects::common::MavMessage;

use super::autopilot::AutopilotReport;
use super::clock::monotonic_ns;
use super::connection::LinkCounters;
use super::highres_imu::{HIGHRES_IMU_ID, HighresImuIngest, MavlinkImuStats};
use super::message_interval::IntervalRequester;
use super::timesync::{TimeSync, TimesyncKind, classify};
use super::{Link, MavlinkConfig, messages};
use crate::types::ImuSample;

/// What the capture has seen so far.
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize)]
pub struct ImuCaptureStats {
    pub imu: MavlinkImuStats,
    /// TIMESYNC answers used and rejected (round trip too long).
    pub timesync_used: u64,
    pub timesync_rejected: u64,
    /// When the first TIMESYNC offset became known, CLOCK_MONOTONIC ns.
    pub first_timesync_mono_ns: Option<i64>,
    pub link: LinkCounters,
}

/// A running capture; dropping it (or [`ImuCapture::stop`]) ends the thread.
pub struct ImuCapture {
    samples: Receiver<ImuSample>,
    stats: Arc<Mutex<ImuCaptureStats>>,
    stop: Arc<AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl ImuCapture {
    /// Starts on `link` with `[mavlink]`'s rates (`timesync_hz`, `heartbeat_hz`,
    /// `highres_imu_hz`, the autopilot's component).
    pub fn start(link: Link, cfg: &MavlinkConfig) -> std::io::Result<ImuCapture> {
        let (tx, rx) = unbounded();
        let stats = Arc::new(Mutex::new(ImuCaptureStats::default()));
        let stop = Arc::new(AtomicBool::new(false));
        let loop_ = Loop {
            link,
            cfg: cfg.clone(),
            tx,
            stats: stats.clone(),
            stop: stop.clone(),
        };
        let thread = std::thread::Builder::new()
            .name("mavlink-imu".into())
            .spawn(move || loop_.run())?;
        Ok(ImuCapture {
            samples: rx,
            stats,
            stop,
            thread: Some(thread),
        })
    }

    /// The samples, in time order on CLOCK_MONOTONIC (FLU body, see `highres_imu`).
    pub fn samples(&self) -> &Receiver<ImuSample> {
        &self.samples
    }

    pub fn stats(&self) -> ImuCaptureStats {
        *self.stats.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Ends the thread; samples already received stay in [`ImuCapture::samples`].
    pub fn stop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

impl Drop for ImuCapture {
    fn drop(&mut self) {
        self.stop();
    }
}

struct Loop {
    link: Link,
    cfg: MavlinkConfig,
    tx: Sender<ImuSample>,
    stats: Arc<Mutex<ImuCaptureStats>>,
    stop: Arc<AtomicBool>,
}

impl Loop {
    fn run(self) {
        let m = &self.cfg;
        let period = |hz: f64| Duration::from_secs_f64(1.0 / hz);
        let start = Instant::now();
        let mut next_hb = start;
        let mut next_ts = start;
        let mut sync = TimeSync::new();
        let mut ingest = HighresImuIngest::new();
        let mut interval = IntervalRequester::new(HIGHRES_IMU_ID, m.highres_imu_hz, 1.0);
        let mut counters = LinkCounters::default();
        let mut first_sync = None;
        let send = |msg: &MavMessage| match self.link.send(msg) {
            Ok(sent) => sent,
            Err(e) => {
                tracing::warn!("{e}");
                false
            }
        };
        while !self.stop.load(Ordering::Relaxed) {
            // The receive returns within RECV_TIMEOUT (100 ms), at once while IMU streams.
            if let Some((h, msg)) = self.link.recv(&mut counters) {
                let from = (h.system_id.min(255) as u8, h.component_id);
                match msg {
                    MavMessage::TIMESYNC(t) => match classify(t.tc1, t.ts1) {
                        TimesyncKind::Request { ts1 } => {
                            send(&messages::timesync_reply(ts1, monotonic_ns(), from));
                        }
                        TimesyncKind::Response { tc1, ts1 } => {
                            sync.response(tc1, ts1, monotonic_ns());
                            if first_sync.is_none() && sync.offset_ns().is_some() {
                                first_sync = Some(monotonic_ns());
                                tracing::info!(
                                    "TIMESYNC: the autopilot's clock is {:.3} s ahead of ours",
                                    sync.offset_ns().unwrap_or(0) as f64 * 1e-9
                                );
                            }
                        }
                    },
                    MavMessage::HIGHRES_IMU(d) => {
                        if let Ok(s) = ingest.take(&d, sync.offset_ns(), monotonic_ns()) {
                            // The receiver gone means the recording ended: nothing to keep.
                            let _ = self.tx.send(s);
                        }
                    }
                    ref other => {
                        if let Some(AutopilotReport::Ack(cmd, res)) =
                            AutopilotReport::from_message(other)
                        {
                            interval.ack(cmd, res, start.elapsed().as_secs_f64());
                        }
                    }
                }
            }
            let now = Instant::now();
            if now >= next_hb {
                send(&messages::heartbeat());
                next_hb = (next_hb + period(m.heartbeat_hz)).max(now);
            }
            if m.timesync_hz > 0.0 && now >= next_ts {
                let ts1 = monotonic_ns();
                sync.sent(ts1);
                send(&messages::timesync_request(ts1));
                // Fast until the first answer: no sample is usable before it.
                let hz = if sync.offset_ns().is_some() {
                    m.timesync_hz
                } else {
                    m.timesync_hz.max(5.0)
                };
                next_ts = (next_ts + period(hz)).max(now);
            }
            let t_s = start.elapsed().as_secs_f64();
            interval.stream(ingest.stats().received, t_s);
            if let Some(confirmation) = interval.poll(t_s) {
                let target = self
                    .link
                    .autopilot()
                    .unwrap_or((m.system_id, m.autopilot_component_id));
                let msg = messages::set_message_interval(
                    interval.message_id,
                    interval.interval_us,
                    target,
                    confirmation,
                );
                if send(&msg) {
                    interval.sent(t_s);
                }
            }
            let (used, rejected) = sync.counts();
            *self.stats.lock().unwrap_or_else(|e| e.into_inner()) = ImuCaptureStats {
                imu: ingest.stats(),
                timesync_used: used,
                timesync_rejected: rejected,
                first_timesync_mono_ns: first_sync,
                link: counters,
            };
        }
    }
}
