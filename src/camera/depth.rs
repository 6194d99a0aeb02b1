//! The depth stream (`--depth URL`, `[source] depth`): a 16-bit device (V4L2 `Z16`, a RealSense
//! depth node) read on its own thread into millimetre images on our clock.
//!
//! A depth camera is its own camera: its own intrinsics and extrinsics (`[source]
//! depth_calibration`), because a RealSense depth image is not registered to the IR camera
//! that cam0 is; the target code reprojects its pixels (`target::depth::DepthCamera`). Its
//! units are the device's (`[source] depth_scale`, metres per unit: RealSense 0.001).
//!
//! A device that fails is reopened with the rig's back-off, as a camera is; its frames are
//! stamped like a camera's ([`super::clock::raw_frame_time`]).

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use crossbeam_channel::{Receiver, Sender, bounded};

use super::CameraError;
use super::clock::raw_frame_time;
use super::rig::{Device, Opener, RigOptions};
use super::url::CameraUrl;
use crate::target::depth::DepthImage;
use crate::types::TimestampNs;

/// Every wait checks the stop flag at least this often.
const POLL: Duration = Duration::from_millis(100);

/// What the depth thread saw.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct DepthStats {
    pub frames: u64,
    /// Buffers that could not be converted (short, wrong format).
    pub undecodable: u64,
    /// Frames dropped because the consumer was behind (the queue holds a few).
    pub dropped: u64,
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
        let (tx, rx) = bounded(4);
        let stats = Arc::new(Mutex::new(DepthStats::default()));
        let stop = Arc::new(AtomicBool::new(false));
        let reader = Reader {
            url: url.clone(),
            scale_m,
            opener,
            opts,
            tx,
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
    stats: Arc<Mutex<DepthStats>>,
    stop: Arc<AtomicBool>,
}

impl Reader {
    fn bump(&self, f: impl FnOnce(&mut DepthStats)) {
        f(&mut self.stats.lock().unwrap_or_else(|e| e.into_inner()));
    }

    fn run(self, first: Box<dyn Device>) {
        let name = self.url.device.display().to_string();
        let mut dev: Option<Box<dyn Device>> = Some(first);
        let mut backoff = self.opts.reopen_min;
        let mut quiet = Duration::ZERO;
        while !self.stop.load(Ordering::Relaxed) {
            let Some(d) = dev.as_mut() else {
                std::thread::sleep(backoff.min(POLL));
                quiet += backoff.min(POLL);
                if quiet < backoff {
                    continue;
                }
                quiet = Duration::ZERO;
                match (self.opener)(&self.url) {
                    Ok(d) => {
                        tracing::warn!("{name} (depth): reopened");
                        self.bump(|s| s.reopens += 1);
                        backoff = self.opts.reopen_min;
                        dev = Some(d);
                    }
                    Err(e) => {
                        backoff = (backoff * 2).min(self.opts.reopen_max);
                        tracing::warn!("{name} (depth): cannot reopen ({e})");
                    }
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
            match r {
                Ok(_) => {
                    quiet = if got.is_some() {
                        Duration::ZERO
                    } else {
                        quiet + POLL
                    };
                    match got {
                        Some((t, Ok(img))) => {
                            self.bump(|s| s.frames += 1);
                            if self.tx.try_send((t, img)).is_err() {
                                self.bump(|s| s.dropped += 1);
                            }
                        }
                        Some((_, Err(e))) => {
                            self.bump(|s| s.undecodable += 1);
                            tracing::warn!("{name} (depth): {e}");
                        }
                        None if quiet >= self.opts.stall_timeout => {
                            tracing::warn!("{name} (depth): no frame for {quiet:?}; reopening");
                            dev = None;
                            quiet = Duration::ZERO;
                        }
                        None => {}
                    }
                }
                Err(e) => {
                    tracing::warn!("{name} (depth): {e}; reopening");
                    dev = None;
                    quiet = Duration::ZERO;
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::camera::clock::{BufferStamp, RawStamp};
    use crate::camera::pixel::{Geometry, PixelFormat};
    use crate::camera::rig::RawBuffer;
    use crate::link::clock::monotonic_ns;

    /// A Z16 device giving `n` frames of one raw value.
    struct Fake {
        left: u32,
    }

    impl Device for Fake {
        fn next(
            &mut self,
            _timeout: Duration,
            f: &mut dyn FnMut(RawBuffer<'_>),
        ) -> Result<bool, CameraError> {
            std::thread::sleep(Duration::from_millis(2));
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
        let opener: Opener =
            Arc::new(|_: &CameraUrl| Ok(Box::new(Fake { left: 3 }) as Box<dyn Device>));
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
}
