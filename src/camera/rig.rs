//! The cameras of one run as one stream of stamped grey frames: one capture thread per device
//! (`capture`: decoding, reopening a device that disappears or stalls), then the frames
//! assembled as the rig's plan says (`assemble`: mono, a side-by-side device split in two, a
//! Y8I pair, or two devices' frames paired by time).
//!
//! Resilience: a failed or stalled device is reopened with back-off while the rig goes on;
//! meanwhile no frames come, which is what the service's health sees. A reopened device must
//! again give the calibrated size.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use crossbeam_channel::bounded;

use super::assemble::{Captured, Plan, assemble};
use super::capture::{Capture, POLL, add, camera_size};
use super::pairing::StereoPairer;
use super::url::CameraUrl;
use super::{CameraError, check_resolution};
use crate::calib::CameraCalibration;

pub use super::assemble::LiveFrame;
pub use super::capture::{RigCounts, RigStats};
pub use super::device::{Device, Opener, RawBuffer, RigOptions};

/// The opened cameras of a run.
pub struct Rig {
    urls: Vec<CameraUrl>,
    devices: Vec<Box<dyn Device>>,
    /// Each device's expected camera size (the calibration's).
    sizes: Vec<(u32, u32)>,
    plan: Plan,
    opener: Opener,
    opts: RigOptions,
    stats: Arc<RigStats>,
}

impl Rig {
    /// Opens `urls` (one device: mono, or stereo with `layout=sbs` / `format=Y8I`; two devices:
    /// cam0 and cam1) and checks each camera's size against its calibration. Stereo needs
    /// `cam1`'s calibration.
    pub fn open(
        urls: &[CameraUrl],
        cam0: &CameraCalibration,
        cam1: Option<&CameraCalibration>,
        opener: Opener,
        opts: RigOptions,
    ) -> Result<Self, CameraError> {
        Self::open_checked(urls, Some((cam0, cam1)), opener, opts)
    }

    /// [`Rig::open`] without a calibration to check against (recording a calibration
    /// sequence): the devices' sizes are taken as they are.
    pub fn open_uncalibrated(
        urls: &[CameraUrl],
        opener: Opener,
        opts: RigOptions,
    ) -> Result<Self, CameraError> {
        Self::open_checked(urls, None, opener, opts)
    }

    fn open_checked(
        urls: &[CameraUrl],
        calib: Option<(&CameraCalibration, Option<&CameraCalibration>)>,
        opener: Opener,
        opts: RigOptions,
    ) -> Result<Self, CameraError> {
        if let Some(u) = urls.iter().find(|u| u.format.is_some_and(|f| f.is_depth())) {
            return Err(CameraError::Rig(format!(
                "{}: Z16 is a depth stream, not a camera: give it as the depth URL (--depth)",
                u.text
            )));
        }
        let plan = match urls {
            [u] if u.is_stereo() => Plan::OneDevice,
            [_] => Plan::Mono,
            [a, b] => {
                if let Some(u) = [a, b].into_iter().find(|u| u.is_stereo()) {
                    return Err(CameraError::Rig(format!(
                        "{}: a stereo device (layout=sbs or Y8I) must be the only camera",
                        u.text
                    )));
                }
                Plan::TwoDevices
            }
            [] => return Err(CameraError::Rig("no camera configured".into())),
            _ => {
                return Err(CameraError::Rig(format!(
                    "{} cameras configured; rpeod takes one (mono or one stereo device) or two",
                    urls.len()
                )));
            }
        };
        let stereo = plan != Plan::Mono;
        if let Some((_, None)) = calib.filter(|_| stereo) {
            return Err(CameraError::Rig(
                "a stereo rig needs cam1's calibration (a camchain with cam1)".into(),
            ));
        }
        let mut devices = Vec::new();
        let mut sizes = Vec::new();
        for (k, url) in urls.iter().enumerate() {
            let dev = opener(url)?;
            let size = camera_size(url, dev.as_ref());
            if let Some((cam0, cam1)) = calib {
                // (camera, calibration) pairs this device gives.
                let checks = match (plan, k) {
                    (Plan::TwoDevices, 1) => vec![("cam1", cam1)],
                    (Plan::OneDevice, _) => vec![("cam0", Some(cam0)), ("cam1", cam1)],
                    _ => vec![("cam0", Some(cam0))],
                };
                for (name, c) in checks {
                    if let Some(c) = c {
                        check_resolution(name, url, size, c)?;
                    }
                }
            }
            devices.push(dev);
            sizes.push(size);
        }
        if plan == Plan::TwoDevices && sizes[0] != sizes[1] && calib.is_none() {
            return Err(CameraError::Rig(format!(
                "the two cameras differ in size ({}x{} and {}x{})",
                sizes[0].0, sizes[0].1, sizes[1].0, sizes[1].1
            )));
        }
        Ok(Rig {
            urls: urls.to_vec(),
            devices,
            sizes,
            plan,
            opener,
            opts,
            stats: Arc::new(RigStats::default()),
        })
    }

    /// Each camera's image size: cam0, then cam1 when stereo.
    pub fn camera_sizes(&self) -> Vec<(u32, u32)> {
        match self.plan {
            Plan::OneDevice => vec![self.sizes[0], self.sizes[0]],
            _ => self.sizes.clone(),
        }
    }

    /// The URLs' frame rates (cam0's first), where given.
    pub fn fps(&self) -> Option<f64> {
        self.urls.iter().find_map(|u| u.fps)
    }

    /// Whether the rig gives cam1 too.
    pub fn stereo(&self) -> bool {
        self.plan != Plan::Mono
    }

    pub fn stats(&self) -> Arc<RigStats> {
        self.stats.clone()
    }

    /// For logs: each device with its negotiated format.
    pub fn describe(&self) -> String {
        let devs: Vec<String> = self
            .urls
            .iter()
            .zip(&self.devices)
            .map(|(u, d)| {
                let (f, g) = d.format();
                format!("{} ({f:?} {}x{})", u.device.display(), g.width, g.height)
            })
            .collect();
        let what = match self.plan {
            Plan::Mono => "mono camera",
            Plan::OneDevice => "stereo camera (one device)",
            Plan::TwoDevices => "stereo pair of devices (paired by timestamp)",
        };
        format!("live {what}: {}", devs.join(" + "))
    }

    /// Delivers frames to `sink` until `stopped()` or `sink` returns false. Devices that fail
    /// are reopened; the run itself never ends on a device error.
    pub fn run(self, stopped: &dyn Fn() -> bool, sink: &mut dyn FnMut(LiveFrame) -> bool) {
        let stop = AtomicBool::new(false);
        let (tx, rx) = bounded::<Captured>(16);
        let stats = self.stats.clone();
        let mut pairer = StereoPairer::new(self.opts.stereo_tolerance_ns);
        std::thread::scope(|s| {
            for (k, dev) in self.devices.into_iter().enumerate() {
                let capture = Capture {
                    index: k,
                    url: &self.urls[k],
                    size: self.sizes[k],
                    opener: &self.opener,
                    opts: self.opts,
                    stop: &stop,
                    tx: tx.clone(),
                    stats: &stats,
                };
                s.spawn(move || capture.run(dev));
            }
            drop(tx);
            while !stopped() {
                let c = match rx.recv_timeout(POLL) {
                    Ok(c) => c,
                    Err(crossbeam_channel::RecvTimeoutError::Timeout) => continue,
                    Err(crossbeam_channel::RecvTimeoutError::Disconnected) => break,
                };
                let frames = match assemble(self.plan, &mut pairer, c) {
                    Ok(f) => f,
                    Err(e) => {
                        add(&stats.undecodable, 1);
                        tracing::warn!("{e}");
                        continue;
                    }
                };
                stats
                    .unpaired
                    .store(pairer.unpaired_total(), Ordering::Relaxed);
                let mut more = true;
                for f in frames {
                    add(&stats.frames, 1);
                    more = more && sink(f);
                }
                if !more {
                    break;
                }
            }
            stop.store(true, Ordering::Relaxed);
        });
        tracing::info!(
            "cameras: {} frames from {} buffers, {} undecodable, {} unpaired, {} reopenings",
            RigStats::get(&stats.frames),
            RigStats::get(&stats.buffers),
            RigStats::get(&stats.undecodable),
            RigStats::get(&stats.unpaired),
            RigStats::get(&stats.reopens)
        );
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use std::collections::VecDeque;
    use std::sync::Mutex;

    use std::sync::atomic::AtomicU64;
    use std::time::{Duration, Instant};

    use super::*;
    use crate::camera::clock::{BufferStamp, RawStamp};
    use crate::camera::pixel::{Geometry, PixelFormat};
    use crate::camera::tests::calib;
    use crate::link::clock::monotonic_ns;
    use crate::types::TimestampNs;

    /// What a recorded device does next; after the last step it stays quiet (no buffers).
    pub(crate) enum Step {
        /// A buffer stamped `age_ns` before its arrival, on CLOCK_MONOTONIC.
        Frame { age_ns: TimestampNs, data: Vec<u8> },
        /// The device disappears (ENODEV).
        Gone,
    }

    /// A device replaying recorded buffers.
    pub(crate) struct Recorded {
        pub format: PixelFormat,
        pub geom: Geometry,
        pub steps: VecDeque<Step>,
    }

    impl Device for Recorded {
        fn next(
            &mut self,
            timeout: Duration,
            f: &mut dyn FnMut(RawBuffer<'_>),
        ) -> Result<bool, CameraError> {
            match self.steps.pop_front() {
                Some(Step::Frame { age_ns, data }) => {
                    // Frames come a millisecond apart, so that microsecond stamps increase.
                    std::thread::sleep(Duration::from_millis(1));
                    let now = monotonic_ns();
                    let t = now - age_ns;
                    f(RawBuffer {
                        data: &data,
                        stamp: RawStamp::V4l2(BufferStamp {
                            sec: t / 1_000_000_000,
                            usec: (t % 1_000_000_000) / 1000,
                            flags: 0x2000,
                        }),
                        arrival_ns: now,
                    });
                    Ok(true)
                }
                None => {
                    std::thread::sleep(timeout.min(Duration::from_millis(5)));
                    Ok(false)
                }
                Some(Step::Gone) => Err(CameraError::device("/dev/fake", "No such device")),
            }
        }

        fn format(&self) -> (PixelFormat, Geometry) {
            (self.format, self.geom)
        }

        fn exposure_ns(&self) -> Option<TimestampNs> {
            None
        }
    }

    pub(crate) fn grey(w: u32, h: u32, steps: Vec<Step>) -> Box<dyn Device> {
        Box::new(Recorded {
            format: PixelFormat::Grey,
            geom: Geometry {
                width: w,
                height: h,
                stride: 0,
            },
            steps: steps.into(),
        })
    }

    pub(crate) fn frame(value: u8, w: u32, h: u32) -> Step {
        Step::Frame {
            age_ns: 3_000_000,
            data: vec![value; (w * h) as usize],
        }
    }

    /// An opener that hands out the given devices in turn per URL device path, then fails.
    pub(crate) fn opener(devices: Vec<(&str, Box<dyn Device>)>) -> (Opener, Arc<AtomicU64>) {
        let calls = Arc::new(AtomicU64::new(0));
        let pool = Mutex::new(
            devices
                .into_iter()
                .map(|(p, d)| (p.to_string(), d))
                .collect::<Vec<_>>(),
        );
        let c = calls.clone();
        let open: Opener = Arc::new(move |url: &CameraUrl| {
            c.fetch_add(1, Ordering::Relaxed);
            let mut pool = pool.lock().unwrap();
            let path = url.device.display().to_string();
            match pool.iter().position(|(p, _)| *p == path) {
                Some(k) => Ok(pool.remove(k).1),
                None => Err(CameraError::device(
                    &url.device,
                    "No such file or directory",
                )),
            }
        });
        (open, calls)
    }

    fn fast() -> RigOptions {
        RigOptions {
            stereo_tolerance_ns: 1_000_000,
            stall_timeout: Duration::from_millis(30),
            reopen_min: Duration::from_millis(1),
            reopen_max: Duration::from_millis(4),
        }
    }

    /// Runs `rig` until `n` frames came (or 5 s passed, a failure).
    fn collect(rig: Rig, n: usize) -> Vec<LiveFrame> {
        let t0 = Instant::now();
        let mut out = Vec::new();
        rig.run(&|| t0.elapsed() > Duration::from_secs(5), &mut |f| {
            out.push(f);
            out.len() < n
        });
        out
    }

    fn url(s: &str) -> CameraUrl {
        CameraUrl::parse(s).unwrap()
    }

    #[test]
    fn mono_frames_arrive_decoded_and_stamped() {
        let steps = (1..=5).map(|v| frame(v, 4, 2)).collect();
        let (open, _) = opener(vec![("/dev/video0", grey(4, 2, steps))]);
        let before = monotonic_ns();
        let rig = Rig::open(&[url("v4l2:/dev/video0")], &calib(4, 2), None, open, fast()).unwrap();
        assert!(!rig.stereo());
        let frames = collect(rig, 5);
        assert_eq!(frames.len(), 5);
        for (k, f) in frames.iter().enumerate() {
            assert_eq!(f.cam0.as_raw(), &vec![k as u8 + 1; 8]);
            assert!(f.cam1.is_none());
            // The driver's stamp (3 ms before arrival), not the arrival.
            assert!(f.t_ns >= before - 3_000_000 && f.t_ns <= monotonic_ns() - 2_999_000);
        }
        assert!(frames.windows(2).all(|w| w[0].t_ns < w[1].t_ns));
    }

    #[test]
    fn two_devices_pair_by_time() {
        // The pairing by time itself is tested on exact stamps in `pairing`; here the two
        // capture threads run at their own pace, so with a wide tolerance every left frame
        // must pair with the right frame of the same rank.
        let left = (1..=6).map(|v| frame(v, 4, 2)).collect();
        let right = (1..=6).map(|v| frame(100 + v, 4, 2)).collect();
        let (open, _) = opener(vec![
            ("/dev/video0", grey(4, 2, left)),
            ("/dev/video1", grey(4, 2, right)),
        ]);
        let urls = [url("v4l2:/dev/video0"), url("v4l2:/dev/video1")];
        let opts = RigOptions {
            stereo_tolerance_ns: 1_000_000_000,
            ..fast()
        };
        let rig = Rig::open(&urls, &calib(4, 2), Some(&calib(4, 2)), open, opts).unwrap();
        assert!(rig.stereo());
        let stats = rig.stats();
        let frames = collect(rig, 6);
        let pairs: Vec<(u8, u8)> = frames
            .iter()
            .map(|f| (f.cam0.as_raw()[0], f.cam1.as_ref().unwrap().as_raw()[0]))
            .collect();
        assert_eq!(pairs, (1..=6).map(|v| (v, 100 + v)).collect::<Vec<_>>());
        assert_eq!(RigStats::get(&stats.unpaired), 0);
    }

    /// The first frame of a one-device stereo rig at `url` over `dev`, cameras `size`.
    fn one_stereo_frame(text: &str, dev: Box<dyn Device>, size: (u32, u32)) -> LiveFrame {
        let u = url(text);
        let path = u.device.display().to_string();
        let (open, _) = opener(vec![(path.as_str(), dev)]);
        let c = calib(size.0, size.1);
        let rig = Rig::open(&[u], &c, Some(&c), open, fast()).unwrap();
        collect(rig, 1).remove(0)
    }

    #[test]
    fn side_by_side_and_y8i_give_pairs() {
        let sbs = vec![Step::Frame {
            age_ns: 1_000_000,
            data: vec![1, 1, 2, 2, 1, 1, 2, 2],
        }];
        let f = &one_stereo_frame("v4l2:/dev/video0?layout=sbs", grey(4, 2, sbs), (2, 2));
        assert_eq!(f.cam0.as_raw(), &[1, 1, 1, 1]);
        assert_eq!(f.cam1.as_ref().unwrap().as_raw(), &[2, 2, 2, 2]);

        let y8i = Box::new(Recorded {
            format: PixelFormat::Y8i,
            geom: Geometry {
                width: 2,
                height: 1,
                stride: 0,
            },
            steps: vec![Step::Frame {
                age_ns: 1_000_000,
                data: vec![5, 50, 6, 60],
            }]
            .into(),
        });
        let f = &one_stereo_frame("v4l2:/dev/video4?format=Y8I", y8i, (2, 1));
        assert_eq!(f.cam0.as_raw(), &[5, 6]);
        assert_eq!(f.cam1.as_ref().unwrap().as_raw(), &[50, 60]);
    }

    #[test]
    fn a_lost_device_is_reopened_and_frames_resume() {
        let first = grey(4, 2, vec![frame(1, 4, 2), Step::Gone]);
        let (open, calls) = opener(vec![("/dev/video0", first)]);
        // The first reopening fails (nothing in the pool), then the device is back.
        let pool_later = grey(4, 2, vec![frame(2, 4, 2), frame(3, 4, 2)]);
        let later = Mutex::new(Some(pool_later));
        let tries = calls.clone();
        let inner = open.clone();
        let open: Opener = Arc::new(move |u: &CameraUrl| {
            if tries.load(Ordering::Relaxed) >= 2 {
                if let Some(d) = later.lock().unwrap().take() {
                    return Ok(d);
                }
            }
            inner(u)
        });
        let rig = Rig::open(&[url("v4l2:/dev/video0")], &calib(4, 2), None, open, fast()).unwrap();
        let stats = rig.stats();
        let frames = collect(rig, 3);
        let values: Vec<u8> = frames.iter().map(|f| f.cam0.as_raw()[0]).collect();
        assert_eq!(values, [1, 2, 3]);
        assert_eq!(RigStats::get(&stats.reopens), 1);
        assert!(calls.load(Ordering::Relaxed) >= 2);
    }

    #[test]
    fn a_stalled_device_is_reopened() {
        let first = grey(4, 2, vec![frame(1, 4, 2)]);
        let second = grey(4, 2, vec![frame(2, 4, 2)]);
        let (open, _) = opener(vec![("/dev/video0", first), ("/dev/video0", second)]);
        let rig = Rig::open(&[url("v4l2:/dev/video0")], &calib(4, 2), None, open, fast()).unwrap();
        let stats = rig.stats();
        let values: Vec<u8> = collect(rig, 2).iter().map(|f| f.cam0.as_raw()[0]).collect();
        assert_eq!(values, [1, 2]);
        assert_eq!(RigStats::get(&stats.reopens), 1);
    }

    #[test]
    fn wrong_sizes_and_rigs_are_refused_at_open() {
        let (open, _) = opener(vec![("/dev/video0", grey(640, 480, vec![]))]);
        let e = Rig::open(
            &[url("v4l2:/dev/video0")],
            &calib(752, 480),
            None,
            open,
            fast(),
        )
        .err()
        .unwrap()
        .to_string();
        assert!(
            e.contains("640x480") && e.contains("752x480") && e.contains("cam0"),
            "{e}"
        );
        let (open, _) = opener(vec![]);
        let e = Rig::open(&[url("v4l2:/dev/video9")], &calib(4, 2), None, open, fast())
            .err()
            .unwrap()
            .to_string();
        assert!(e.contains("/dev/video9"), "{e}");
        let (open, _) = opener(vec![("/dev/video0", grey(4, 2, vec![]))]);
        let e = Rig::open(
            &[url("v4l2:/dev/video0?layout=sbs")],
            &calib(2, 2),
            None,
            open.clone(),
            fast(),
        )
        .err()
        .unwrap()
        .to_string();
        assert!(e.contains("cam1's calibration"), "{e}");
        let e = Rig::open(&[], &calib(2, 2), None, open, fast())
            .err()
            .unwrap()
            .to_string();
        assert!(e.contains("no camera"), "{e}");
    }
}
