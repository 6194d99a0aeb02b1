//! The depth stream (`--depth URL`, `[source] depth`): a 16-bit device (V4L2 `Z16`, a RealSense
//! depth node) read on its own thread into millimetre images on our clock.
//!
//! A depth camera is its own camera: its own intrinsics and extrinsics (`[source]
//! depth_calibration`), because a RealSense depth image is not registered to the IR camera
//! that cam0 is; the target code reprojects its pixels (`target::depth::DepthCamera`). Its
//! units are the device's (`[source] depth_scale`, metres per unit: RealSense 0.001).
//!
//! A device that fails or stalls is reopened with the rig's back-off, as a camera is (counted:
//! `lost`, `reopens`); its frames are stamped like a camera's ([`super::clock::raw_frame_time`]).
//! The queue to the consumer keeps the newest images: a slow consumer loses the oldest.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use crossbeam_channel::{Receiver, Sender, TrySendError, bounded};

use super::CameraError;
use super::clock::raw_frame_time;
use super::device::{Backoff, Device, Opener, RigOptions, stall_clock_start};
use super::url::CameraUrl;
use crate::target::depth::DepthImage;
use crate::types::TimestampNs;

/// Every wait checks the stop flag at least this often.
const POLL: Duration = Duration::from_millis(100);

/// Images queued for the consumer (the newest; 0.27 s at 30 Hz, more than a detector run).
pub const QUEUE: usize = 8;

/// What the depth thread saw.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct DepthStats {
    pub frames: u64,
    /// Buffers that could not be converted (short, wrong format).
    pub undecodable: u64,
    /// Frames dropped because the consumer was behind (the queue holds the newest few).
    pub dropped: u64,
    /// Times the device failed or stalled (each then reopened with back-off).
    pub lost: u64,
    /// Successful reopenings.
    pub reopens: u64,
}

/// A running depth stream; dropping it (or [`DepthCapture::stop`]) ends the thread.
pub struct DepthCapture {
    rx: Receiver<(TimestampNs, DepthImage)>,
    stats: Arc<Mutex<DepthStats>>,
    stop: Arc<AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
    size: (u32, u32),
}

impl DepthCapture {
    /// Opens `url` (`Z16` unless it names `Y16`) and starts reading; `scale_m` is metres per
    /// device unit.
    pub fn open(
        url: &CameraUrl,
        scale_m: f64,
        opener: Opener,
        opts: RigOptions,
    ) -> Result<DepthCapture, CameraError> {
        if !(scale_m.is_finite() && scale_m > 0.0) {
            return Err(CameraError::Url {
                url: url.text.clone(),
                msg: format!("depth scale {scale_m}: must be a positive number of m per unit"),
            });
        }
        if url.is_stereo() {
            return Err(CameraError::Url {
                url: url.text.clone(),
                msg: "a depth stream is one image (no layout=sbs or Y8I)".into(),
            });
        }
        let mut url = url.clone();
        url.format.get_or_insert(super::pixel::PixelFormat::Z16);
        let url = &url;
        let dev = opener(url)?;
        let (format, g) = dev.format();
        if !(format.is_depth() || format == super::pixel::PixelFormat::Y16) {
            return Err(CameraError::Url {
                url: url.text.clone(),
                msg: format!("the depth stream gives {format:?}; expected Z16 (or Y16)"),
            });
        }
        let (tx, rx) = bounded(QUEUE);
        let stats = Arc::new(Mutex::new(DepthStats::default()));
        let stop = Arc::new(AtomicBool::new(false));
        let reader = Reader {
            url: url.clone(),
            scale_m,
            opener,
            opts,
            tx,
            rx: rx.clone(),
            stats: stats.clone(),
            stop: stop.clone(),
        };
        let thread = std::thread::Builder::new()
            .name("depth".into())
            .spawn(move || reader.run(dev))
            .map_err(|e| CameraError::device(&url.device, format!("cannot start: {e}")))?;
        Ok(DepthCapture {
            rx,
            stats,
            stop,
            thread: Some(thread),
            size: (g.width, g.height),
        })
    }

    /// Depth images (millimetres) with their stamps on our clock.
    pub fn frames(&self) -> &Receiver<(TimestampNs, DepthImage)> {
        &self.rx
    }

    /// The device's image size.
    pub fn size(&self) -> (u32, u32) {
        self.size
    }

    pub fn stats(&self) -> DepthStats {
        *self.stats.lock().unwrap_or_else(|e| e.into_inner())
    }

    pub fn stop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

impl Drop for DepthCapture {
    fn drop(&mut self) {
        self.stop();
    }
}

struct Reader {
    url: CameraUrl,
    scale_m: f64,
    opener: Opener,
    opts: RigOptions,
    tx: Sender<(TimestampNs, DepthImage)>,
    /// The queue's own receiver: a full queue gives up its oldest image for the newest.
    rx: Receiver<(TimestampNs, DepthImage)>,
    stats: Arc<Mutex<DepthStats>>,
    stop: Arc<AtomicBool>,
}

impl Reader {
    fn bump(&self, f: impl FnOnce(&mut DepthStats)) {
        f(&mut self.stats.lock().unwrap_or_else(|e| e.into_inner()));
    }

    fn stopped(&self) -> bool {
        self.stop.load(Ordering::Relaxed)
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

    /// Queues an image; when the consumer is behind, the oldest queued image is dropped (and
    /// counted) so that the newest depth is always there to pair with the newest frame.
    fn send(&self, mut item: (TimestampNs, DepthImage)) {
        loop {
            match self.tx.try_send(item) {
                Ok(()) => return,
                Err(TrySendError::Full(back)) => {
                    item = back;
                    if self.rx.try_recv().is_ok() {
                        self.bump(|s| s.dropped += 1);
                    }
                }
                Err(TrySendError::Disconnected(_)) => return,
            }
        }
    }

    fn run(self, first: Box<dyn Device>) {
        let name = self.url.device.display().to_string();
        // A pipeline given a base time in the future stalls only from then on.
        let mut last_frame = stall_clock_start(first.as_ref());
        let mut dev: Option<Box<dyn Device>> = Some(first);
        let mut backoff = Backoff::new(&self.opts);
        let label = format!("{name} (depth)");
        while !self.stopped() {
            let Some(d) = dev.as_mut() else {
                if !self.sleep(backoff.delay()) {
                    return;
                }
                if let Some(d) = backoff.reopened(&label, (self.opener)(&self.url)) {
                    self.bump(|s| s.reopens += 1);
                    last_frame = stall_clock_start(d.as_ref());
                    dev = Some(d);
                }
                continue;
            };
            let (format, geom) = d.format();
            let exposure = d.exposure_ns();
            let mut got = None;
            let r = d.next(POLL, &mut |buf| {
                let (t, _) = raw_frame_time(buf.stamp, buf.arrival_ns, exposure);
                got = Some((t, format.decode_depth(buf.data, geom, self.scale_m)));
            });
            match (r, got) {
                (Ok(_), Some((t, Ok(img)))) => {
                    last_frame = Instant::now();
                    self.bump(|s| s.frames += 1);
                    self.send((t, img));
                }
                (Ok(_), Some((_, Err(e)))) => {
                    last_frame = Instant::now();
                    self.bump(|s| s.undecodable += 1);
                    tracing::warn!("{name} (depth): {e}");
                }
                (Ok(_), None) => {
                    if last_frame.elapsed() >= self.opts.stall_timeout {
                        tracing::warn!(
                            "{name} (depth): no frame for {:.1} s; reopening",
                            last_frame.elapsed().as_secs_f64()
                        );
                        self.bump(|s| s.lost += 1);
                        dev = None;
                    }
                }
                (Err(e), _) => {
                    tracing::warn!("{name} (depth): lost ({e}); reopening");
                    self.bump(|s| s.lost += 1);
                    dev = None;
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::camera::clock::{BufferStamp, RawStamp};
    use crate::camera::device::RawBuffer;
    use crate::camera::pixel::{Geometry, PixelFormat};
    use crate::link::clock::monotonic_ns;

    /// A Z16 device giving `left` frames of one raw value, then nothing (or, `fails`, an
    /// error: the device is gone).
    struct Fake {
        left: u32,
        fails: bool,
    }

    impl Device for Fake {
        fn next(
            &mut self,
            _timeout: Duration,
            f: &mut dyn FnMut(RawBuffer<'_>),
        ) -> Result<bool, CameraError> {
            std::thread::sleep(Duration::from_millis(2));
            if self.left == 0 && self.fails {
                return Err(CameraError::device("/dev/video9", "No such device"));
            }
            if self.left == 0 {
                return Ok(false);
            }
            self.left -= 1;
            let data: Vec<u8> = std::iter::repeat_n(2500u16.to_le_bytes(), 12)
                .flatten()
                .collect();
            let now = monotonic_ns();
            f(RawBuffer {
                data: &data,
                stamp: RawStamp::V4l2(BufferStamp {
                    sec: now / 1_000_000_000,
                    usec: (now % 1_000_000_000) / 1000,
                    flags: 0x2000,
                }),
                arrival_ns: now,
            });
            Ok(true)
        }

        fn format(&self) -> (PixelFormat, Geometry) {
            (
                PixelFormat::Z16,
                Geometry {
                    width: 4,
                    height: 3,
                    stride: 0,
                },
            )
        }

        fn exposure_ns(&self) -> Option<TimestampNs> {
            None
        }
    }

    #[test]
    fn frames_come_out_in_millimetres_in_time_order() {
        let opener: Opener = Arc::new(|_: &CameraUrl| {
            Ok(Box::new(Fake {
                left: 3,
                fails: false,
            }) as Box<dyn Device>)
        });
        let url = CameraUrl::parse("v4l2:/dev/video9?format=Z16").unwrap();
        let mut d =
            DepthCapture::open(&url, 0.0001, opener.clone(), RigOptions::default()).unwrap();
        assert_eq!(d.size(), (4, 3));
        let mut got = Vec::new();
        while got.len() < 3 {
            got.push(d.frames().recv_timeout(Duration::from_secs(5)).unwrap());
        }
        d.stop();
        assert!(got.windows(2).all(|w| w[0].0 < w[1].0));
        assert!(
            got.iter()
                .all(|(_, i)| i.as_raw().iter().all(|&v| v == 250))
        );
        assert_eq!(d.stats().frames, 3);
        let sbs = CameraUrl::parse("v4l2:/dev/video9?layout=sbs").unwrap();
        let e = DepthCapture::open(&sbs, 0.001, opener.clone(), RigOptions::default())
            .err()
            .unwrap();
        assert!(e.to_string().contains("one image"), "{e}");
        let e = DepthCapture::open(&url, 0.0, opener, RigOptions::default())
            .err()
            .unwrap();
        assert!(e.to_string().contains("depth scale"), "{e}");
    }

    /// A depth device that disappears is reopened with back-off, the loss and the reopening
    /// counted, and its frames resume; a stalled one too.
    #[test]
    fn a_lost_or_stalled_depth_device_is_reopened() {
        for fails in [true, false] {
            let opens = Arc::new(std::sync::atomic::AtomicU32::new(0));
            let n = opens.clone();
            let opener: Opener = Arc::new(move |_: &CameraUrl| {
                n.fetch_add(1, Ordering::Relaxed);
                Ok(Box::new(Fake { left: 2, fails }) as Box<dyn Device>)
            });
            let url = CameraUrl::parse("v4l2:/dev/video9?format=Z16").unwrap();
            let opts = RigOptions {
                stall_timeout: Duration::from_millis(50),
                reopen_min: Duration::from_millis(1),
                reopen_max: Duration::from_millis(4),
                ..RigOptions::default()
            };
            let mut d = DepthCapture::open(&url, 0.001, opener, opts).unwrap();
            for _ in 0..5 {
                d.frames().recv_timeout(Duration::from_secs(5)).unwrap();
            }
            d.stop();
            let s = d.stats();
            assert!(s.lost >= 2 && s.reopens >= 2, "{s:?}");
            assert!(opens.load(Ordering::Relaxed) >= 3);
        }
    }
}
