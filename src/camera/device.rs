//! The device seam of the live cameras: what one opened, streaming device gives ([`Device`]:
//! the V4L2 layer implements it over ioctls, `gst:` over an appsink, the tests over recorded
//! buffers), how one is opened again ([`Opener`]), and the timing options of the rig and the
//! depth stream ([`RigOptions`]).

use std::sync::Arc;
use std::time::{Duration, Instant};

use super::CameraError;
use super::clock::RawStamp;
use super::pixel::{Geometry, PixelFormat};
use super::url::CameraUrl;
use crate::types::TimestampNs;

/// One filled buffer, as a device hands it over.
pub struct RawBuffer<'a> {
    /// The bytes the driver used.
    pub data: &'a [u8],
    pub stamp: RawStamp,
    /// CLOCK_MONOTONIC when it was dequeued, ns.
    pub arrival_ns: TimestampNs,
}

/// An opened, streaming device as the rig sees it: the V4L2 layer implements it over ioctls,
/// the tests over recorded buffers.
pub trait Device: Send {
    /// Waits up to `timeout` for the next filled buffer and hands it to `f`. `Ok(false)`: none
    /// came in time; an error: the device failed (it is then reopened).
    fn next(
        &mut self,
        timeout: Duration,
        f: &mut dyn FnMut(RawBuffer<'_>),
    ) -> Result<bool, CameraError>;
    /// The negotiated format and buffer geometry.
    fn format(&self) -> (PixelFormat, Geometry);
    /// Exposure time when the driver reports it (moves stamps to mid-exposure).
    fn exposure_ns(&self) -> Option<TimestampNs>;
    /// When (CLOCK_MONOTONIC) the first frame is due, if the device was told to start later
    /// (a `gst:` pipeline given a base time): the stall timer starts then, not at opening.
    fn first_frame_due_ns(&self) -> Option<TimestampNs> {
        None
    }
}

/// The wait between tries to reopen a lost device: `reopen_min` after a success, doubled per
/// failed try up to `reopen_max`; shared by the cameras' and the depth stream's threads.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Backoff {
    now: Duration,
    min: Duration,
    max: Duration,
}

impl Backoff {
    pub(crate) fn new(opts: &RigOptions) -> Self {
        Backoff {
            now: opts.reopen_min,
            min: opts.reopen_min,
            max: opts.reopen_max,
        }
    }

    /// How long to wait before the next try.
    pub(crate) fn delay(&self) -> Duration {
        self.now
    }

    /// Takes a try's outcome, logged under `name`: the device when it reopened.
    pub(crate) fn reopened<E: std::fmt::Display>(
        &mut self,
        name: &str,
        tried: Result<Box<dyn Device>, E>,
    ) -> Option<Box<dyn Device>> {
        match tried {
            Ok(d) => {
                tracing::warn!("{name}: reopened");
                self.now = self.min;
                Some(d)
            }
            Err(e) => {
                self.now = (self.now * 2).min(self.max);
                tracing::warn!(
                    "{name}: cannot reopen ({e}); next try in {:.1} s",
                    self.now.as_secs_f64()
                );
                None
            }
        }
    }
}

/// The instant from which a freshly opened device's stall timer runs.
pub(crate) fn stall_clock_start(dev: &dyn Device) -> Instant {
    let now = Instant::now();
    let wait = dev
        .first_frame_due_ns()
        .map_or(0, |t| t - crate::link::clock::monotonic_ns());
    match u64::try_from(wait) {
        Ok(ns) if ns > 0 => now + Duration::from_nanos(ns),
        _ => now,
    }
}

/// Opens a device for a URL (and again after a failure).
pub type Opener = Arc<dyn Fn(&CameraUrl) -> Result<Box<dyn Device>, CameraError> + Send + Sync>;

/// `[source]`'s live-camera keys.
#[derive(Debug, Clone, Copy)]
pub struct RigOptions {
    /// Two devices' frames closer than this pair up, ns.
    pub stereo_tolerance_ns: TimestampNs,
    /// A device without a frame for this long is reopened.
    pub stall_timeout: Duration,
    /// Back-off before the first reopening try; it doubles per failed try up to `reopen_max`.
    pub reopen_min: Duration,
    pub reopen_max: Duration,
}

impl Default for RigOptions {
    fn default() -> Self {
        RigOptions {
            stereo_tolerance_ns: 1_000_000,
            stall_timeout: Duration::from_secs(2),
            reopen_min: Duration::from_millis(250),
            reopen_max: Duration::from_secs(5),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn backoff_doubles_per_failed_try_up_to_the_max() {
        let mut b = Backoff::new(&RigOptions::default());
        assert_eq!(b.delay(), Duration::from_millis(250));
        let fail = || Err::<Box<dyn Device>, _>("gone");
        let waits: Vec<u64> = (0..6)
            .map(|_| {
                assert!(b.reopened("cam", fail()).is_none());
                b.delay().as_millis() as u64
            })
            .collect();
        assert_eq!(waits, [500, 1000, 2000, 4000, 5000, 5000]);
    }
}
