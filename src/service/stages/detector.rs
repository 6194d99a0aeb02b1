//! The detector thread: YOLO on the newest frame only (a one-slot drop-oldest queue), the best
//! box of `[target] class` ranged from the live depth stream (`[source] depth`, paired by time,
//! `service::depth`), the folder's depth0 stream or, without either, the front end's stereo
//! matches inside it, localised with the estimated pose at the frame's time, into the target
//! track the follow mode steers by.

use std::sync::Arc;
use std::time::Instant;

use crossbeam_channel::{Receiver, RecvTimeoutError};

use super::{Stage, spawn};
use crate::calib::CameraCalibration;
use crate::config::Config;
use crate::dataset::player::Frame;
use crate::detector::Detector;
use crate::geometry::Camera;
use crate::service::depth::TargetDepth;
use crate::service::error::ServiceError;
use crate::service::shared::{POLL, Shared, Stamped, lock};
use crate::service::stats::Counters;
use crate::target::BoxPx;
use crate::target::track::UpdateOutcome;
use crate::types::TimestampNs;

/// Starts the detector thread on cam0's frames from `det_rx`. `depth_shift` maps a frame's
/// time back onto the recording's, for the depth0 stream.
pub(in crate::service) fn start(
    shared: Arc<Shared>,
    cfg: &Config,
    (mut det, mut depth): (Detector, TargetDepth),
    cam0: &CameraCalibration,
    depth_shift: TimestampNs,
    det_rx: Receiver<Arc<Stamped<Frame>>>,
) -> Result<Stage, ServiceError> {
    let tc = cfg.target.clone();
    let camera = Camera::from_calibration(cam0);
    let t_b_c = cam0.t_b_s;
    spawn("detector", move || {
        let mut warned_pose = false;
        loop {
            crate::service::heartbeat::beat();
            if let TargetDepth::Live(live) = &mut depth {
                live.drain();
                *lock(&shared.depth) = Some(live.report());
            }
            let m = match det_rx.recv_timeout(POLL) {
                Ok(m) => m,
                Err(RecvTimeoutError::Timeout) if !shared.stopped() => continue,
                Err(_) => break,
            };
            let t = m.v.t_ns;
            // This frame's depth, before the detector's run lets the device's queue overflow.
            let paired = match &mut depth {
                TargetDepth::Live(live) => live.pair(t),
                _ => None,
            };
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
            let z = match &mut depth {
                TargetDepth::Stereo => lock(&shared.stereo_points)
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
                TargetDepth::Folder(d) => match d.load(t - depth_shift, 2_000_000) {
                    Ok(Some(img)) => d.range(
                        &img,
                        &camera,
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
                TargetDepth::Live(live) => {
                    let z = live.range(
                        paired.as_ref(),
                        &camera,
                        &b,
                        tc.depth_window,
                        (tc.min_depth_m, tc.max_depth_m),
                    );
                    *lock(&shared.depth) = Some(live.report());
                    z
                }
            };
            let Some(z) = z else { continue };
            tracing::debug!(
                "target: frame {t} ns box [{},{},{},{}] range {z} m",
                b.x1,
                b.y1,
                b.x2,
                b.y2
            );
            let Some(t_w_b) = shared.pose_at(t) else {
                if !warned_pose {
                    tracing::warn!("no pose near the detection's frame time yet");
                    warned_pose = true;
                }
                continue;
            };
            if let Some(p) = crate::target::localise(&camera, &b, z, &t_w_b, &t_b_c) {
                let outcome = lock(&shared.target).update(t, &p);
                tracing::debug!(
                    "target at frame {t} ns: world [{:.3},{:.3},{:.3}] ({outcome:?})",
                    p.x,
                    p.y,
                    p.z
                );
                if matches!(outcome, UpdateOutcome::Accepted | UpdateOutcome::Started) {
                    Counters::add(&shared.counters.target_updates, 1);
                }
            }
        }
    })
}
