//! The cameras of one run as one stream of stamped grey frames: one capture thread per device
//! (each decodes its own buffers, so two devices convert in parallel), then either the frames
//! as they come (mono, a side-by-side device split in two, a Y8I pair) or two devices' frames
//! paired by time.
//!
//! Resilience: a device that fails (unplugged, an I/O error) or gives no frame for
//! `stall_timeout` is closed, logged and reopened with a doubling back-off while the rig goes
//! on; meanwhile no frames come, which is what the service's health sees. A reopened device
//! must again give the calibrated size.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::{Duration, Instant};

use crossbeam_channel::{Sender, bounded};
use image::GrayImage;

use super::clock::{RawStamp, StampSource, raw_frame_time};
use super::pairing::{Side, StereoPairer};
use super::pixel::{Decoded, Geometry, PixelFormat, split_sbs};
use super::url::{CameraUrl, Layout};
use super::{CameraError, check_resolution};
use crate::calib::CameraCalibration;
use crate::types::TimestampNs;

/// Every wait checks the stop flag at least this often.
const POLL: Duration = Duration::from_millis(100);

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

/// The instant from which a freshly opened device's stall timer runs.
pub(super) fn stall_clock_start(dev: &dyn Device) -> Instant {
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

/// One frame of the rig: cam0, and cam1 when stereo, on our clock.
#[derive(Debug, Clone)]
pub struct LiveFrame {
    pub t_ns: TimestampNs,
    pub cam0: GrayImage,
    pub cam1: Option<GrayImage>,
}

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

fn add(c: &AtomicU64, n: u64) {
    c.fetch_add(n, Ordering::Relaxed);
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Plan {
    Mono,
    /// One device gives both cameras (side by side or Y8I).
    OneDevice,
    TwoDevices,
}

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

/// The size of one camera's image on `dev` (half the width of a side-by-side frame).
fn camera_size(url: &CameraUrl, dev: &dyn Device) -> (u32, u32) {
    let (_, g) = dev.format();
    url.camera_size(g.width, g.height)
}

/// One decoded buffer on its way to the assembler.
struct Captured {
    device: usize,
    layout: Layout,
    t_ns: TimestampNs,
    image: Decoded,
}

/// Turns decoded buffers into rig frames as the plan says.
fn assemble(
    plan: Plan,
    pairer: &mut StereoPairer<GrayImage>,
    c: Captured,
) -> Result<Vec<LiveFrame>, CameraError> {
    let frame = |cam0, cam1| LiveFrame {
        t_ns: c.t_ns,
        cam0,
        cam1,
    };
    Ok(match (plan, c.image) {
        (Plan::Mono, Decoded::One(img)) => vec![frame(img, None)],
        (Plan::OneDevice, Decoded::Pair(l, r)) => vec![frame(l, Some(r))],
        (Plan::OneDevice, Decoded::One(img)) if c.layout == Layout::Sbs => {
            let (l, r) = split_sbs(&img)?;
            vec![frame(l, Some(r))]
        }
        (Plan::TwoDevices, Decoded::One(img)) => {
            let side = if c.device == 0 {
                Side::Left
            } else {
                Side::Right
            };
            pairer
                .push(side, c.t_ns, img)
                .into_iter()
                .map(|(t, l, r)| LiveFrame {
                    t_ns: t,
                    cam0: l,
                    cam1: Some(r),
                })
                .collect()
        }
        (_, Decoded::Pair(..)) => {
            return Err(CameraError::Frame(
                "a Y8I device must be the only camera".into(),
            ));
        }
        (_, Decoded::One(_)) => {
            return Err(CameraError::Frame(
                "a stereo device gave one image (expected layout=sbs or Y8I)".into(),
            ));
        }
    })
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
struct Capture<'a> {
    index: usize,
    url: &'a CameraUrl,
    size: (u32, u32),
    opener: &'a Opener,
    opts: RigOptions,
    stop: &'a AtomicBool,
    tx: Sender<Captured>,
    stats: &'a RigStats,
}

impl Capture<'_> {
    fn stopped(&self) -> bool {
        self.stop.load(Ordering::Relaxed)
    }

    fn run(self, first: Box<dyn Device>) {
        let mut backoff = self.opts.reopen_min;
        // In the future while the device waits for its start (elapsed() is then zero).
        let mut last_frame = stall_clock_start(first.as_ref());
        let mut dev = Some(first);
        let mut source: Option<StampSource> = None;
        let name = self.url.device.display().to_string();
        while !self.stopped() {
            let Some(d) = dev.as_mut() else {
                if !self.sleep(backoff) {
                    return;
                }
                match self.reopen() {
                    Ok(d) => {
                        tracing::warn!("{name}: reopened");
                        add(&self.stats.reopens, 1);
                        backoff = self.opts.reopen_min;
                        last_frame = stall_clock_start(d.as_ref());
                        dev = Some(d);
                    }
                    Err(e) => {
                        backoff = (backoff * 2).min(self.opts.reopen_max);
                        tracing::warn!(
                            "{name}: cannot reopen ({e}); next try in {:.1} s",
                            backoff.as_secs_f64()
                        );
                    }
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

#[cfg(test)]
pub(crate) mod tests {
    use std::collections::VecDeque;
    use std::sync::Mutex;

    use super::*;
    use crate::camera::clock::BufferStamp;
    use crate::camera::tests::calib;
    use crate::link::clock::monotonic_ns;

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
