//! The front-end thread: KLT tracking of each frame from the drop-oldest queue (a stale frame
//! is worth less than the newest), features on to the estimator; when the detector needs
//! stereo ranges (no depth0 stream), the frame's stereo-triangulated features into a short
//! history it reads.

use std::sync::Arc;
use std::time::Instant;

use crossbeam_channel::{Receiver, RecvTimeoutError, Sender};
use nalgebra::Isometry3;

use super::{Stage, spawn};
use crate::calib::CameraCalibration;
use crate::config::{Backend, Config};
use crate::dataset::player::Frame;
use crate::frontend::{FrameFeatures, RepeatGuard, Tracker};
use crate::gpu::GpuContext;
use crate::service::error::ServiceError;
use crate::service::shared::{POLL, Shared, Stamped, lock};
use crate::service::stats::Counters;
use crate::target::StereoDepths;

/// Frames of stereo points kept for the detector.
const STEREO_HISTORY: usize = 8;

/// The GPU `[frontend] backend` names: never a silent CPU fallback for `gpu` (an error), `auto`
/// says which it took.
pub(in crate::service) fn gpu(cfg: &Config) -> Result<Option<GpuContext>, ServiceError> {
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
    Ok(gpu)
}

/// What the front end tracks with.
pub(in crate::service) struct FrontendSetup {
    pub stereo: bool,
    pub cam0: CameraCalibration,
    pub cam1: Option<CameraCalibration>,
    /// Triangulate stereo ranges for the detector (it has no depth0 stream).
    pub stereo_ranges: bool,
    pub gpu: Option<GpuContext>,
}

/// Starts the front-end thread with `[frontend]`: frames from `frame_rx`, features to `feat_tx`
/// (waiting while the estimator's queue is full).
pub(in crate::service) fn start(
    shared: Arc<Shared>,
    cfg: &Config,
    setup: FrontendSetup,
    frame_rx: Receiver<Arc<Stamped<Frame>>>,
    feat_tx: Sender<Stamped<FrameFeatures>>,
) -> Result<Stage, ServiceError> {
    let FrontendSetup {
        stereo,
        cam0,
        cam1,
        stereo_ranges,
        gpu,
    } = setup;
    let mut params = cfg.frontend.tracker_params();
    params.stereo = stereo;
    // cam1 -> cam0, for the stereo ranges of the target.
    let t_c0_c1: Option<Isometry3<f64>> = cam1
        .as_ref()
        .map(|c1| cam0.t_b_s.inverse() * c1.t_b_s)
        .filter(|_| stereo_ranges);
    spawn("frontend", move || {
        let mut tracker = Tracker::new(params, &cam0, cam1.as_ref());
        let mut stereo_depths = StereoDepths::default();
        if let Some(g) = gpu {
            tracker = tracker.with_gpu(g);
        }
        let mut out = FrameFeatures::default();
        let mut repeat = RepeatGuard::default();
        let focal_px = 0.5 * (cam0.intrinsics.fx + cam0.intrinsics.fy);
        loop {
            crate::service::heartbeat::beat();
            let m = match frame_rx.recv_timeout(POLL) {
                Ok(m) => m,
                Err(RecvTimeoutError::Timeout) if !shared.stopped() => continue,
                Err(_) => break,
            };
            let f = &m.v;
            if repeat.is_frozen(f.cam0.as_raw(), &out, focal_px) {
                if Counters::get(&shared.counters.frames_repeated) == 0 {
                    tracing::warn!(
                        "camera: frame at {} ns repeats the previous, moving image byte for \
                         byte (a stalled driver?): skipped, as every such repeat will be \
                         (frames_repeated)",
                        f.t_ns
                    );
                }
                Counters::add(&shared.counters.frames_repeated, 1);
                continue;
            }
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
                        let mut buf = if q.len() >= STEREO_HISTORY {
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
                    if !shared.send_or_stop(&feat_tx, s) {
                        break;
                    }
                }
                Err(e) => {
                    Counters::add(&shared.counters.frontend_errors, 1);
                    tracing::warn!("front end skipped the frame at {} ns: {e}", f.t_ns);
                }
            }
        }
    })
}
