//! The pipeline's threads, one module each: [`ingest`] (the source: frames and, replayed, the
//! IMU), [`frontend`] (KLT tracking, stereo ranges for the target), [`estimator`] (IMU and
//! features in time order, estimates out, the reset hook), [`detector`] (newest frame ->
//! target track), [`link_rx`] (TIMESYNC, HEARTBEAT, what the autopilot reports, PX4's IMU) and
//! [`link_tx`] (ODOMETRY, HEARTBEAT, TIMESYNC requests, and through [`follow_tx`] follow's
//! setpoints, OFFBOARD/ARM requests and failsafe).
//!
//! Each module's `spawn` takes what its thread owns (channel ends, its state) and the
//! [`Shared`](super::shared::Shared) state, and returns the named handle the supervisor joins.

pub(super) mod detector;
pub(super) mod estimator;
pub(super) mod follow_tx;
pub(super) mod frontend;
pub(super) mod ingest;
pub(super) mod link_rx;
pub(super) mod link_tx;

use std::sync::Arc;
use std::sync::atomic::AtomicU64;
use std::thread::JoinHandle;

use super::error::ServiceError;

/// A running stage: its thread's name (for the supervisor and the logs), handle, and
/// heartbeat (counts the thread's loop turns: [`super::heartbeat::beat`]).
pub(super) struct Stage {
    pub name: &'static str,
    pub handle: JoinHandle<()>,
    pub beats: Arc<AtomicU64>,
}

/// Starts thread `name` running `f`.
fn spawn<F: FnOnce() + Send + 'static>(name: &'static str, f: F) -> Result<Stage, ServiceError> {
    let beats = Arc::new(AtomicU64::new(0));
    let mine = beats.clone();
    std::thread::Builder::new()
        .name(name.into())
        .spawn(move || {
            super::heartbeat::install(mine);
            f()
        })
        .map(|handle| Stage {
            name,
            handle,
            beats,
        })
        .map_err(|e| ServiceError::Spawn(name, e))
}
