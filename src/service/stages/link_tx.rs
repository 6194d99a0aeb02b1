//! The MAVLink send thread: ODOMETRY as [`EvStream`] decides (camera-frame states; while
//! vision is degraded IMU-propagated ones thinned to `odometry_max_hz`), HEARTBEAT, our
//! TIMESYNC requests, SET_MESSAGE_INTERVAL for PX4's IMU, and in follow mode (its own module,
//! [`super::follow_tx`]) the setpoint stream, the OFFBOARD/ARM requests and the failsafe, which
//! also runs on the stop path before the thread ends.

use std::sync::Arc;
use std::time::{Duration, Instant};

use crossbeam_channel::{Receiver, never, select, tick};
use mavlink::dialects::common::MavMessage;
use nalgebra::Isometry3;

use super::follow_tx::FollowLink;
use super::{Stage, spawn};
use crate::config::Config;
use crate::link::autopilot::AutopilotReport;
use crate::link::clock::monotonic_ns;
use crate::link::highres_imu::HIGHRES_IMU_ID;
use crate::link::message_interval::IntervalRequester;
use crate::link::{Link, messages};
use crate::service::control::Control;
use crate::service::error::ServiceError;
use crate::service::ev_stream::{EvStream, EvStreamParams};
use crate::service::shared::{Estimate, Shared, lock};
use crate::service::stats::Counters;

/// Starts the send thread on `link` with `[mavlink]` and `[follow]`: estimates from `est_rx`,
/// the autopilot's reports from `report_rx` (the receive thread's); `control` for follow's
/// re-enable.
#[allow(clippy::too_many_arguments)]
pub(in crate::service) fn start(
    shared: Arc<Shared>,
    link: Arc<Link>,
    cfg: &Config,
    control: Control,
    t_flu_imu: Isometry3<f64>,
    est_rx: Receiver<Estimate>,
    report_rx: Receiver<AutopilotReport>,
    live_imu: bool,
    ev: EvStreamParams,
) -> Result<Stage, ServiceError> {
    let cfg = cfg.clone();
    spawn("mavlink-tx", move || {
        // Set however the thread ends (a panic too): the receive thread waits for it.
        struct Done<'a>(&'a Shared);
        impl Drop for Done<'_> {
            fn drop(&mut self) {
                self.0
                    .link_tx_done
                    .store(true, std::sync::atomic::Ordering::Release);
            }
        }
        let _done = Done(&shared);
        let ev = EvStream::new(ev);
        transmit(
            &link, &shared, &cfg, &control, &t_flu_imu, est_rx, report_rx, live_imu, ev,
        );
    })
}

/// Sending: ODOMETRY as `ev` decides (its `time_usec` the state's measurement time on our
/// clock), HEARTBEAT, our TIMESYNC requests, and in follow mode the setpoint stream and
/// OFFBOARD requests.
///
/// `live_imu` (`[source] imu = "mavlink"`): HIGHRES_IMU is asked for with SET_MESSAGE_INTERVAL
/// until acknowledged, and until the first TIMESYNC answer (no IMU is usable before it) our
/// requests go out at 5 Hz.
#[allow(clippy::too_many_arguments)]
fn transmit(
    link: &Link,
    shared: &Shared,
    cfg: &Config,
    control: &Control,
    t_flu_imu: &Isometry3<f64>,
    est_rx: Receiver<Estimate>,
    report_rx: Receiver<AutopilotReport>,
    live_imu: bool,
    mut ev: EvStream,
) {
    let m = &cfg.mavlink;
    let c = &shared.counters;
    let period = |hz: f64| Duration::from_secs_f64(1.0 / hz);
    let ticker = tick(Duration::from_millis(5));
    let start = Instant::now();
    let mut next_hb = start;
    let mut next_ts = start + Duration::from_millis(200);
    let mut next_sp = start;
    let mut follow = cfg.follow.enabled.then(|| FollowLink::new(cfg));
    let mut interval =
        live_imu.then(|| IntervalRequester::new(HIGHRES_IMU_ID, m.highres_imu_hz, 1.0));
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
                Ok(e) => match ev.offer(&e.out, e.out.optimised, e.arrival_mono_ns, shared.vision.get()) {
                    Ok(s) => {
                        let msg = messages::odometry(&s.out, t_flu_imu, (s.stamp_ns.max(0) / 1000) as u64);
                        if send(&msg) {
                            Counters::add(&c.odometry_sent, 1);
                            if !s.from_frame {
                                Counters::add(&c.odometry_degraded, 1);
                            }
                            shared.stamp_age.push((monotonic_ns() - s.stamp_ns) as f64 * 1e-6);
                            // A frame's estimate may come out with the IMU sample closing it.
                            let ms = e.arrival.elapsed().as_secs_f64() * 1e3;
                            if s.from_frame {
                                shared.frame_latency.push(ms);
                            } else {
                                shared.imu_latency.push(ms);
                            }
                            let mut shift = lock(&shared.odometry_shift_ns);
                            if shift.is_none() {
                                *shift = ev.shift_ns();
                            }
                        }
                    }
                    Err(_) => Counters::add(&c.odometry_withheld, 1),
                },
                Err(_) => est_rx = None,
            },
            recv(report_rx) -> a => {
                if let Ok(a) = a {
                    let t_s = start.elapsed().as_secs_f64();
                    if let AutopilotReport::Ack(cmd, res) = a {
                        tracing::info!("COMMAND_ACK {cmd:?}: {res:?}");
                        if let Some(i) = interval.as_mut() {
                            i.ack(cmd, res, t_s);
                        }
                    }
                    if let Some(f) = follow.as_mut() {
                        f.report(&a, t_s);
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
            // Fast while no offset is known or a clock jump (a reboot) is being confirmed: the
            // MAVLink IMU is unusable meanwhile.
            let fast = {
                let mut ts = lock(&shared.timesync);
                ts.sent(ts1);
                ts.offset_ns().is_none() || ts.confirming_jump()
            };
            send(&messages::timesync_request(ts1));
            let every = if live_imu && fast {
                period(m.timesync_hz.max(5.0))
            } else {
                period(m.timesync_hz)
            };
            next_ts = (next_ts + every).max(now);
        }
        if let Some(i) = interval.as_mut() {
            let t_s = start.elapsed().as_secs_f64();
            i.stream(lock(&shared.imu_mavlink).map_or(0, |s| s.received), t_s);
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
        let Some(f) = follow.as_mut() else { continue };
        if now < next_sp {
            continue;
        }
        next_sp = (next_sp + period(cfg.follow.setpoint_hz)).max(now);
        let t_s = start.elapsed().as_secs_f64();
        f.tick(now, t_s, shared, control, t_flu_imu, target(), &send);
    }
    if let Some(f) = follow.as_mut() {
        f.stop(start, &report_rx, target(), &send);
        *lock(&shared.follow) = Some(f.summary());
    }
}
