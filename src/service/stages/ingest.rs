//! The ingest thread: runs the [`Source`] and hands its events on. Frames go to the front end's
//! drop-oldest queue and, with a detector, to the detector's one-slot queue (ingest never waits
//! on either); replayed IMU goes to the estimator's bounded queue, never dropped.

use std::sync::Arc;
use std::time::Instant;

use crossbeam_channel::Sender;

use super::{Stage, spawn};
use crate::camera::Rig;
use crate::config::Config;
use crate::dataset::player::Frame;
use crate::dataset::{EurocSequence, Event};
use crate::link::clock::monotonic_ns;
use crate::service::error::ServiceError;
use crate::service::looped::{LoopPacing, LoopedReplay};
use crate::service::queue::DropOldestSender;
use crate::service::shared::{Shared, Stamped, lock};
use crate::service::source::{EurocReplay, LiveCameras, Source};
use crate::service::stats::Counters;
use crate::types::{ImuSample, TimestampNs};

/// The source `cfg` asks for over `seq` (or the opened live cameras `rig`), and the shift from
/// its frames' times back onto the recording's (for the depth0 stream): with the MAVLink IMU
/// the frames replay live on our clock, else the folder replays on its own clock (shift 0).
pub(in crate::service) fn source(
    cfg: &Config,
    seq: EurocSequence,
    rig: Option<Rig>,
    stereo: bool,
    live_imu: bool,
) -> (Box<dyn Source>, TimestampNs) {
    let start = || match cfg.source.replay_start_mono_ns {
        0 => monotonic_ns(),
        t => t,
    };
    let (source, depth_shift): (Box<dyn Source>, TimestampNs) = if let Some(rig) = rig {
        (Box::new(LiveCameras { rig, stereo }), 0)
    } else if cfg.source.loops > 1 || live_imu {
        // With the MAVLink IMU the folder's frames replay live on our clock (once, or looped).
        let pacing = if live_imu {
            LoopPacing::Live { start_ns: start() }
        } else {
            LoopPacing::Recording {
                speed: cfg.source.speed,
            }
        };
        let looped = LoopedReplay::new(seq, stereo, cfg.source.loops, pacing);
        let shift = looped.shift_ns();
        (Box::new(looped), shift)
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
    (source, depth_shift)
}

/// Starts the ingest thread. It records in `shared.ingest_s` how long the whole source took,
/// when it was delivered to its end.
pub(in crate::service) fn start(
    shared: Arc<Shared>,
    source: Box<dyn Source>,
    imu_tx: Sender<Stamped<ImuSample>>,
    frame_tx: DropOldestSender<Arc<Stamped<Frame>>>,
    det_tx: Option<DropOldestSender<Arc<Stamped<Frame>>>>,
) -> Result<Stage, ServiceError> {
    spawn("ingest", move || {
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
                    if !shared.forward_imu(&imu_tx, Stamped::now(s)) {
                        complete = false;
                        return false;
                    }
                }
                Event::Frame(f) => {
                    Counters::add(&shared.counters.frames_in, 1);
                    let m = Arc::new(Stamped::now(f));
                    if let Some(det_tx) = &det_tx {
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
    })
}
