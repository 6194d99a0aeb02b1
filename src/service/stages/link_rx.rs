//! The MAVLink receive thread: answers TIMESYNC requests at once (the answer's `tc1` should be
//! as fresh as possible), takes answers to ours, notes the autopilot and forwards what it
//! reports (COMMAND_ACK, its HEARTBEAT's mode, EXTENDED_SYS_STATE, PARAM_VALUE,
//! LOCAL_POSITION_NED) to the send thread, running until the send thread has ended; with the MAVLink IMU source (`[source] imu = "mavlink"`) turns
//! HIGHRES_IMU into samples on our clock with the current TIMESYNC offset and queues them like
//! the replayed IMU (never dropped).

use std::sync::Arc;
use std::time::Instant;

use crossbeam_channel::Sender;
use mavlink::dialects::common::{MavAutopilot, MavMessage};

use super::{Stage, spawn};
use crate::link::autopilot::AutopilotReport;
use crate::link::clock::monotonic_ns;
use crate::link::connection::LinkCounters;
use crate::link::highres_imu::HighresImuIngest;
use crate::link::timesync::{TimesyncKind, classify};
use crate::link::{Link, messages};
use crate::service::error::ServiceError;
use crate::service::shared::{Shared, Stamped, lock};
use crate::service::stats::Counters;
use crate::types::ImuSample;

/// Starts the receive thread on `link`; `imu` is the estimator's IMU queue when the IMU is
/// PX4's.
pub(in crate::service) fn start(
    shared: Arc<Shared>,
    link: Arc<Link>,
    report_tx: Sender<AutopilotReport>,
    imu: Option<Sender<Stamped<ImuSample>>>,
) -> Result<Stage, ServiceError> {
    spawn("mavlink-rx", move || {
        receive(&link, &shared, &report_tx, imu.as_ref());
    })
}

fn receive(
    link: &Link,
    shared: &Shared,
    report_tx: &Sender<AutopilotReport>,
    imu: Option<&Sender<Stamped<ImuSample>>>,
) {
    let mut imu = imu;
    let mut ingest = HighresImuIngest::new();
    let mut counters = LinkCounters::default();
    let report = |m: &MavMessage| {
        if let Some(r) = AutopilotReport::from_message(m) {
            let _ = report_tx.try_send(r);
        }
    };
    while !(shared.stopped()
        && shared
            .link_tx_done
            .load(std::sync::atomic::Ordering::Acquire))
    {
        let got = link.recv(&mut counters);
        let c = &shared.counters;
        *lock(&shared.link) = counters;
        // Only the autopilot's messages come out of the link (see link::peer).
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
            MavMessage::HEARTBEAT(ref hb)
                if hb.autopilot != MavAutopilot::MAV_AUTOPILOT_INVALID =>
            {
                shared.heard_autopilot();
                {
                    let mut a = lock(&shared.autopilot);
                    if a.is_none() {
                        tracing::info!("autopilot heard: system {} component {}", from.0, from.1);
                    }
                    *a = Some(from);
                }
                report(&m);
            }
            MavMessage::COMMAND_ACK(_)
            | MavMessage::EXTENDED_SYS_STATE(_)
            | MavMessage::PARAM_VALUE(_)
            | MavMessage::LOCAL_POSITION_NED(_) => report(&m),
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
                    if !shared.forward_imu(tx, s) {
                        // Stopping: the estimator takes no more IMU (the link still runs for
                        // the send thread's stop path).
                        imu = None;
                    }
                }
            }
            _ => {}
        }
    }
}
