//! The estimator thread: drives the [`Odometry`] with IMU samples and front-end features in
//! time order (every IMU sample up to a frame's time before the frame; the samples through the
//! [`ImuGuard`], which reports breaks, each a reset, and replaces lone spikes), publishes each estimate
//! (the newest for the status line and follow, the pose history for the detector, the link's
//! queue, which never blocks it), and passes reset requests from the [`Control`] on.

use std::sync::Arc;
use std::time::Instant;

use crossbeam_channel::{Receiver, Sender, never, select};

use super::{Stage, spawn};
use crate::estimator::EstimatorOutput;
use crate::frontend::FrameFeatures;
use crate::service::control::Control;
use crate::service::error::ServiceError;
use crate::service::imu_guard::ImuGuard;
use crate::service::odometry::Odometry;
use crate::service::shared::{Estimate, POLL, POSE_HISTORY_NS, Shared, Stamped, lock};
use crate::service::stats::Counters;
use crate::types::ImuSample;

/// Counts the estimate, makes it the newest, adds its pose to the history and offers it to
/// the link (`est_tx`; counted as dropped when the link's queue is full).
fn publish(
    shared: &Shared,
    est_tx: Option<&Sender<Estimate>>,
    e: Option<EstimatorOutput>,
    arrival: Instant,
    mono: i64,
) {
    let Some(out) = e else { return };
    Counters::add(&shared.counters.estimates, 1);
    let est = Estimate {
        out,
        arrival,
        arrival_mono_ns: mono,
    };
    *lock(&shared.latest) = Some(est);
    // A frame's estimate may come out with the IMU sample that closes it: `optimised` tells.
    if out.optimised {
        shared.frame_estimate(&out);
    }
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
    if let Some(tx) = est_tx {
        if tx.try_send(est).is_err() {
            Counters::add(&shared.counters.estimates_dropped, 1);
        }
    }
}

/// Passes `s` through the guard, and what the guard lets go on to the odometry (a break after
/// it: the odometry told, after the last sample before the break).
fn feed_imu(
    shared: &Shared,
    est_tx: Option<&Sender<Estimate>>,
    odometry: &mut dyn Odometry,
    guard: &mut ImuGuard<Stamped<ImuSample>>,
    s: Stamped<ImuSample>,
) {
    let p = guard.push(s);
    if let Some(s) = p.sample {
        if p.despiked {
            Counters::add(&shared.counters.imu_spikes, 1);
            tracing::warn!(
                "IMU: a lone spike at {} ns replaced by its neighbours' mean ({} so far)",
                s.v.t_ns,
                guard.spikes()
            );
        }
        let e = odometry.imu(&s.v);
        publish(shared, est_tx, e, s.arrival, s.mono_ns);
    }
    if let Some(g) = p.gap {
        Counters::add(&shared.counters.imu_gaps, 1);
        tracing::warn!(
            "IMU: no sample for {:.2} s (from {} ns to {} ns): the estimator resets rather than \
             integrate across the break",
            (g.next_ns - g.last_ns) as f64 * 1e-9,
            g.last_ns,
            g.next_ns
        );
        odometry.imu_gap(g.last_ns, g.next_ns);
    }
}

/// Starts the estimator thread. It ends when the features end and, with a replayed IMU
/// (`live_imu` false), the IMU too: a live IMU never ends, the run ends with the frames.
pub(in crate::service) fn start(
    shared: Arc<Shared>,
    control: Control,
    mut odometry: Box<dyn Odometry>,
    imu_rx: Receiver<Stamped<ImuSample>>,
    feat_rx: Receiver<Stamped<FrameFeatures>>,
    est_tx: Option<Sender<Estimate>>,
    live_imu: bool,
) -> Result<Stage, ServiceError> {
    spawn("estimator", move || {
        let est_tx = est_tx.as_ref();
        let mut stash: Option<Stamped<ImuSample>> = None;
        let mut guard = ImuGuard::new();
        let (mut imu_open, mut feat_open) = (true, true);
        let none_imu = never::<Stamped<ImuSample>>();
        let none_feat = never::<Stamped<FrameFeatures>>();
        while (feat_open || (imu_open && !live_imu)) && !shared.stopped() {
            if control.take_reset() {
                tracing::warn!("SIGUSR1: estimator reset requested");
                odometry.request_reset();
            }
            let imu_r = if imu_open { &imu_rx } else { &none_imu };
            let feat_r = if feat_open { &feat_rx } else { &none_feat };
            select! {
                recv(imu_r) -> m => match m {
                    Ok(m) => {
                        for s in stash.take().into_iter().chain(std::iter::once(m)) {
                            feed_imu(&shared, est_tx, odometry.as_mut(), &mut guard, s);
                        }
                    }
                    Err(_) => {
                        imu_open = false;
                        if let Some(s) = stash.take() {
                            feed_imu(&shared, est_tx, odometry.as_mut(), &mut guard, s);
                        }
                        // The last sample: no next one to judge it by.
                        if let Some(s) = guard.flush() {
                            let e = odometry.imu(&s.v);
                            publish(&shared, est_tx, e, s.arrival, s.mono_ns);
                        }
                    }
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
                            feed_imu(&shared, est_tx, odometry.as_mut(), &mut guard, s);
                        }
                        // The guard's held sample is up to the frame's time: judged by the next
                        // one if it is here, else let go unjudged (never after the frame).
                        if guard.held_ns().is_some_and(|t| t <= f.v.t_ns) {
                            match stash.take() {
                                Some(s) => feed_imu(&shared, est_tx, odometry.as_mut(), &mut guard, s),
                                None => {
                                    if let Some(s) = guard.flush() {
                                        let e = odometry.imu(&s.v);
                                        publish(&shared, est_tx, e, s.arrival, s.mono_ns);
                                    }
                                }
                            }
                        }
                        let t0 = Instant::now();
                        let e = odometry.frame(&f.v);
                        shared.estimator_work.push(t0.elapsed().as_secs_f64() * 1e3);
                        publish(&shared, est_tx, e, f.arrival, f.mono_ns);
                    }
                    Err(_) => feat_open = false,
                },
                default(POLL) => {}
            }
        }
        tracing::debug!("estimator finished");
    })
}
