//! One device's capture thread: buffers decoded where they arrive (two devices convert in
//! parallel) and handed to the rig's assembler; a device that fails (unplugged, an I/O error)
//! or gives no frame for `stall_timeout` is closed, logged and reopened with a doubling
//! back-off, and must again give the calibrated size. [`RigStats`]: what the capture threads
//! and the assembler count.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::{Duration, Instant};

use crossbeam_channel::Sender;

use super::CameraError;
use super::assemble::Captured;
use super::clock::{StampSource, raw_frame_time};
use super::device::{Backoff, Device, Opener, RigOptions, stall_clock_start};
use super::url::CameraUrl;

/// Every wait checks the stop flag at least this often.
pub(super) const POLL: Duration = Duration::from_millis(100);

/// What happened, for the logs and `rpeod record`'s summary.
#[derive(Debug, Default)]
pub struct RigStats {
    /// Frames handed to the sink (pairs count once).
    pub frames: AtomicU64,
    /// Device buffers received, all devices.
    pub buffers: AtomicU64,
    /// Buffers that could not be decoded (skipped).
    pub undecodable: AtomicU64,
    /// Two-device frames dropped without a partner.
    pub unpaired: AtomicU64,
    /// Successful reopenings after a failure or stall.
    pub reopens: AtomicU64,
}

impl RigStats {
    pub fn get(c: &AtomicU64) -> u64 {
        c.load(Ordering::Relaxed)
    }

    /// The counters as they stand (the service's report and status line).
    pub fn counts(&self) -> RigCounts {
        RigCounts {
            frames: Self::get(&self.frames),
            buffers: Self::get(&self.buffers),
            undecodable: Self::get(&self.undecodable),
            unpaired: Self::get(&self.unpaired),
            reopens: Self::get(&self.reopens),
        }
    }
}

/// [`RigStats`] read at one moment.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct RigCounts {
    pub frames: u64,
    pub buffers: u64,
    pub undecodable: u64,
    pub unpaired: u64,
    pub reopens: u64,
}

pub(super) fn add(c: &AtomicU64, n: u64) {
    c.fetch_add(n, Ordering::Relaxed);
}

/// The size of one camera's image on `dev` (half the width of a side-by-side frame).
pub(super) fn camera_size(url: &CameraUrl, dev: &dyn Device) -> (u32, u32) {
    let (_, g) = dev.format();
    url.camera_size(g.width, g.height)
}

/// Closes a device. Closing one that failed may fail too (the `v4l` crate's stream panics on
/// an unexpected STREAMOFF error); the capture thread must survive that to reopen it.
fn close(name: &str, dev: &mut Option<Box<dyn Device>>) {
    if let Some(d) = dev.take() {
        if std::panic::catch_unwind(std::panic::AssertUnwindSafe(move || drop(d))).is_err() {
            tracing::warn!("{name}: closing the failed device panicked; reopening anyway");
        }
    }
}

/// One device's capture thread.
pub(super) struct Capture<'a> {
    pub index: usize,
    pub url: &'a CameraUrl,
    pub size: (u32, u32),
    pub opener: &'a Opener,
    pub opts: RigOptions,
    pub stop: &'a AtomicBool,
    pub tx: Sender<Captured>,
    pub stats: &'a RigStats,
}

impl Capture<'_> {
    fn stopped(&self) -> bool {
        self.stop.load(Ordering::Relaxed)
    }

    pub fn run(self, first: Box<dyn Device>) {
        let mut backoff = Backoff::new(&self.opts);
        // In the future while the device waits for its start (elapsed() is then zero).
        let mut last_frame = stall_clock_start(first.as_ref());
        let mut dev = Some(first);
        let mut source: Option<StampSource> = None;
        let name = self.url.device.display().to_string();
        while !self.stopped() {
            let Some(d) = dev.as_mut() else {
                if !self.sleep(backoff.delay()) {
                    return;
                }
                if let Some(d) = backoff.reopened(&name, self.reopen()) {
                    add(&self.stats.reopens, 1);
                    last_frame = stall_clock_start(d.as_ref());
                    dev = Some(d);
                }
                continue;
            };
            let (format, geom) = d.format();
            let exposure = d.exposure_ns();
            let mut got = None;
            let r = d.next(POLL, &mut |buf| {
                let (t, src) = raw_frame_time(buf.stamp, buf.arrival_ns, exposure);
                got = Some((t, src, format.decode(buf.data, geom)));
            });
            match r {
                Ok(true) => {
                    last_frame = Instant::now();
                    add(&self.stats.buffers, 1);
                    let Some((t_ns, src, decoded)) = got else {
                        continue;
                    };
                    if source != Some(src) {
                        tracing::info!("{name}: frame times from {}", src.describe());
                        source = Some(src);
                    }
                    match decoded {
                        Ok(image) => self.send(Captured {
                            device: self.index,
                            layout: self.url.layout,
                            t_ns,
                            image,
                        }),
                        Err(e) => {
                            add(&self.stats.undecodable, 1);
                            tracing::warn!("{name}: {e}");
                        }
                    }
                }
                Ok(false) => {
                    if last_frame.elapsed() >= self.opts.stall_timeout {
                        tracing::warn!(
                            "{name}: no frame for {:.1} s; reopening",
                            last_frame.elapsed().as_secs_f64()
                        );
                        close(&name, &mut dev);
                    }
                }
                Err(e) => {
                    tracing::warn!("{name}: lost ({e}); reopening");
                    close(&name, &mut dev);
                }
            }
        }
    }

    /// Opens the device again; it must still give the calibrated size.
    fn reopen(&self) -> Result<Box<dyn Device>, CameraError> {
        let d = (self.opener)(self.url)?;
        let size = camera_size(self.url, d.as_ref());
        if size != self.size {
            return Err(CameraError::device(
                &self.url.device,
                format!(
                    "now gives {}x{}, not the calibrated {}x{}",
                    size.0, size.1, self.size.0, self.size.1
                ),
            ));
        }
        Ok(d)
    }

    /// Sleeps `d` in steps of at most [`POLL`]; false when stopped.
    fn sleep(&self, d: Duration) -> bool {
        let end = Instant::now() + d;
        while !self.stopped() {
            let left = end.saturating_duration_since(Instant::now());
            if left.is_zero() {
                return true;
            }
            std::thread::sleep(left.min(POLL));
        }
        false
    }

    /// Hands a frame on; waits (checking the stop) while the assembler is busy.
    fn send(&self, mut c: Captured) {
        loop {
            match self.tx.send_timeout(c, POLL) {
                Ok(()) => return,
                Err(crossbeam_channel::SendTimeoutError::Timeout(back)) if !self.stopped() => {
                    c = back;
                }
                Err(_) => return,
            }
        }
    }
}
