//! Where the target's range comes from in `rpeod run`: the front end's stereo matches, a
//! replayed folder's `depth0/`, or a live depth stream (`[source] depth`, [`LiveDepth`]).
//!
//! Live depth frames are paired with the detector's cam0 frame by time: the depth frame nearest
//! the cam0 stamp, if within `[source] depth_tolerance_ns`. A depth camera synchronised with
//! cam0 (a RealSense's IR and depth, two `gst:` pipelines on one base time) gives equal stamps
//! or within a millisecond; an unsynchronised one at 30 Hz always has a frame within 16.7 ms,
//! under the 20 ms default. A detection without a depth frame in tolerance is not ranged and
//! is counted (`unpaired`). Depth frames arrive on their own thread (`camera::depth`, reopened
//! with back-off when lost); the newest [`HISTORY`] are kept here for the pairing.

use std::collections::VecDeque;
use std::time::{Duration, Instant};

use super::error::ServiceError;
use crate::calib::CameraCalibration;
use crate::camera::depth::{DepthCapture, DepthStats};
use crate::camera::rig::Opener;
use crate::config::Config;
use crate::geometry::Camera;
use crate::target::depth::{DepthCamera, DepthImage};
use crate::target::{BoxPx, DepthStream, median_depth};
use crate::types::TimestampNs;

/// Depth frames kept for pairing: at 30 Hz a third of a second, more than a detector's latency
/// between its frame's arrival and the lookup.
pub const HISTORY: usize = 8;

/// How long a detection waits for a depth frame that may still be on its way (its stamp
/// could be up to the tolerance after cam0's; the device and decoding take some time too).
const PAIR_WAIT: Duration = Duration::from_millis(100);

/// The target's range source of a run.
pub(super) enum TargetDepth {
    /// The front end's stereo matches in the box (no depth stream).
    Stereo,
    /// The replayed folder's depth0 stream.
    Folder(DepthStream),
    /// `[source] depth`, live (boxed: the device thread's handle and the report are large).
    Live(Box<LiveDepth>),
}

impl TargetDepth {
    pub fn is_stereo(&self) -> bool {
        matches!(self, TargetDepth::Stereo)
    }
}

/// What the live depth stream did (the run report's `depth`, the status line).
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize)]
pub struct DepthReport {
    pub url: String,
    /// Registered to cam0 (no `[source] depth_calibration` of its own, or one equal to cam0's).
    pub registered: bool,
    pub tolerance_ns: TimestampNs,
    /// The device thread's counters: frames, undecodable, dropped (the detector behind),
    /// lost (failed or stalled) and reopened.
    #[serde(flatten)]
    pub device: DepthStats,
    /// Detections ranged with a depth frame within the tolerance, and those without one.
    pub paired: u64,
    pub unpaired: u64,
    /// The largest |depth stamp - cam0 stamp| of a pair, ns.
    pub pair_dt_max_ns: TimestampNs,
}

/// A cam0 frame's depth frame: |its stamp - cam0's| and the image (millimetres).
#[derive(Debug)]
pub struct Paired {
    pub dt_ns: TimestampNs,
    pub image: DepthImage,
}

/// The newest depth frames, looked up by time.
#[derive(Debug, Default)]
pub struct DepthHistory {
    frames: VecDeque<(TimestampNs, DepthImage)>,
}

impl DepthHistory {
    /// Adds a frame, forgetting the oldest beyond [`HISTORY`].
    pub fn push(&mut self, t_ns: TimestampNs, img: DepthImage) {
        if self.frames.len() == HISTORY {
            self.frames.pop_front();
        }
        self.frames.push_back((t_ns, img));
    }

    /// The frame nearest `t_ns` within `tolerance_ns`, with its |dt|.
    pub fn nearest(
        &self,
        t_ns: TimestampNs,
        tolerance_ns: TimestampNs,
    ) -> Option<(TimestampNs, &DepthImage)> {
        self.frames
            .iter()
            .map(|(t, img)| ((t - t_ns).abs(), img))
            .filter(|(dt, _)| *dt <= tolerance_ns)
            .min_by_key(|(dt, _)| *dt)
    }

    /// [`Self::nearest`], taken out of the history.
    pub fn take_nearest(&mut self, t_ns: TimestampNs, tolerance_ns: TimestampNs) -> Option<Paired> {
        let (k, dt_ns) = self
            .frames
            .iter()
            .enumerate()
            .map(|(k, (t, _))| (k, (t - t_ns).abs()))
            .filter(|(_, dt)| *dt <= tolerance_ns)
            .min_by_key(|(_, dt)| *dt)?;
        let (_, image) = self.frames.remove(k)?;
        Some(Paired { dt_ns, image })
    }

    /// Whether a frame still to come could be nearer `t_ns` than those kept: none kept is at
    /// or past it (frames come in time order).
    pub fn waits_for(&self, t_ns: TimestampNs) -> bool {
        self.frames.back().is_none_or(|(t, _)| *t < t_ns)
    }
}

/// `[source] depth` opened for the target: the device thread, the depth camera's geometry
/// against cam0 and the pairing.
pub(super) struct LiveDepth {
    capture: DepthCapture,
    /// None: registered to cam0 (the image is read at cam0's pixels).
    camera: Option<DepthCamera>,
    history: DepthHistory,
    report: DepthReport,
}

impl LiveDepth {
    /// Opens `[source] depth` with `opener` (the cameras' own, so a `gst:` pipeline shares
    /// their base time) and checks its size against its calibration: `[source]
    /// depth_calibration`, else cam0's.
    pub fn open(
        cfg: &Config,
        cam0: &CameraCalibration,
        opener: Opener,
    ) -> Result<LiveDepth, ServiceError> {
        let src = &cfg.source;
        let url = crate::camera::CameraUrl::parse(&src.depth)?;
        let capture = DepthCapture::open(&url, src.depth_scale, opener, src.rig_options())?;
        let camera = depth_camera(cfg, cam0, &url.text, capture.size())?;
        tracing::info!(
            "depth: {} ({}x{}, {} m per unit), {}, paired with cam0 within {:.1} ms",
            url.text,
            capture.size().0,
            capture.size().1,
            src.depth_scale,
            if camera.is_some() {
                "its own camera, reprojected into cam0"
            } else {
                "registered to cam0"
            },
            src.depth_tolerance_ns as f64 * 1e-6
        );
        Ok(LiveDepth {
            capture,
            history: DepthHistory::default(),
            report: DepthReport {
                url: url.text.clone(),
                registered: camera.is_none(),
                tolerance_ns: src.depth_tolerance_ns,
                ..DepthReport::default()
            },
            camera,
        })
    }

    /// Takes what the device thread delivered into the history (called every detector loop,
    /// so the device's queue never fills while no target is seen).
    pub fn drain(&mut self) {
        while let Ok((t, img)) = self.capture.frames().try_recv() {
            self.history.push(t, img);
        }
    }

    /// The depth frame paired with the cam0 frame at `t_ns`, taken out of the history before
    /// the detector runs on that frame (however long the detector takes, the device's queue
    /// cannot then push it out). Queued frames are taken one by one only until one at or past
    /// `t_ns`, waiting up to [`PAIR_WAIT`] for one still on its way. Counted by [`Self::range`]
    /// when a detection uses it.
    pub fn pair(&mut self, t_ns: TimestampNs) -> Option<Paired> {
        let end = Instant::now() + PAIR_WAIT;
        let rx = self.capture.frames();
        while self.history.waits_for(t_ns) {
            let next = rx.try_recv().ok().or_else(|| {
                rx.recv_timeout(end.saturating_duration_since(Instant::now()))
                    .ok()
            });
            match next {
                Some((t, img)) => self.history.push(t, img),
                None => break,
            }
        }
        self.history.take_nearest(t_ns, self.report.tolerance_ns)
    }

    /// The range (cam0 z, m) of a detection's cam0 box `b` from its frame's paired depth frame
    /// ([`Self::pair`]; none is counted unpaired): the median of the box's central `window`
    /// (registered) or of the depth pixels reprojected into it ([`DepthCamera`]).
    pub fn range(
        &mut self,
        paired: Option<&Paired>,
        cam0: &Camera,
        b: &BoxPx,
        window: f64,
        (min_m, max_m): (f64, f64),
    ) -> Option<f64> {
        let Some(p) = paired else {
            self.report.unpaired += 1;
            return None;
        };
        self.report.paired += 1;
        self.report.pair_dt_max_ns = self.report.pair_dt_max_ns.max(p.dt_ns);
        match &self.camera {
            Some(c) => c.median_depth(&p.image, cam0, b, window, min_m, max_m),
            None => median_depth(&p.image, b, window, min_m, max_m),
        }
    }

    pub fn report(&self) -> DepthReport {
        DepthReport {
            device: self.capture.stats(),
            ..self.report.clone()
        }
    }
}

/// The depth camera's geometry against cam0: None when registered to it (no `[source]
/// depth_calibration`, or one equal to cam0's); its calibration must be the device's size.
fn depth_camera(
    cfg: &Config,
    cam0: &CameraCalibration,
    url: &str,
    size: (u32, u32),
) -> Result<Option<DepthCamera>, ServiceError> {
    let path = &cfg.source.depth_calibration;
    let (cal, name) = if path.as_os_str().is_empty() {
        (
            cam0.clone(),
            "cam0's (no [source] depth_calibration)".to_string(),
        )
    } else {
        let cal = crate::dataset::sensor_yaml::SensorYaml::read(path)?.camera()?;
        (cal, path.display().to_string())
    };
    if (cal.width, cal.height) != size {
        return Err(ServiceError::DepthSize {
            url: url.to_string(),
            got: size,
            calibration: name,
            want: (cal.width, cal.height),
        });
    }
    Ok((!DepthCamera::is_registered(&cal, cam0)).then(|| DepthCamera::new(&cal, cam0)))
}

#[cfg(test)]
mod tests {
    use super::*;
    use image::Luma;

    fn img(v: u16) -> DepthImage {
        DepthImage::from_pixel(2, 2, Luma([v]))
    }

    #[test]
    fn the_nearest_frame_within_the_tolerance_pairs() {
        let mut h = DepthHistory::default();
        assert!(h.nearest(100, 10).is_none());
        assert!(h.waits_for(100));
        for k in 0..12 {
            h.push(k * 50, img(k as u16));
        }
        // Only the newest HISTORY are kept: 200 .. 550.
        assert!(h.nearest(0, 10).is_none());
        let (dt, i) = h.nearest(298, 10).unwrap();
        assert_eq!((dt, i.get_pixel(0, 0).0[0]), (2, 6));
        let (dt, i) = h.nearest(326, 30).unwrap();
        assert_eq!((dt, i.get_pixel(0, 0).0[0]), (24, 7));
        // Halfway between two frames, outside a tight tolerance: no pair.
        assert!(h.nearest(325, 20).is_none());
        // Taken: the next lookup finds the neighbour.
        let p = h.take_nearest(298, 10).unwrap();
        assert_eq!((p.dt_ns, p.image.get_pixel(0, 0).0[0]), (2, 6));
        assert_eq!(h.nearest(298, 60).unwrap().0, 48);
        // 550 is the newest: a nearer frame may still come for 560, not for 550 or 530.
        assert!(h.waits_for(560));
        assert!(!h.waits_for(550) && !h.waits_for(530));
    }

    #[test]
    fn a_depth_calibration_of_another_size_is_refused_naming_both() {
        let cam0 = crate::camera::record::nominal_calibration(64, 48, 20.0);
        let cfg = Config::default();
        assert!(
            depth_camera(&cfg, &cam0, "gst:x", (64, 48))
                .unwrap()
                .is_none()
        );
        let e = depth_camera(&cfg, &cam0, "gst:x", (32, 24))
            .err()
            .unwrap()
            .to_string();
        assert!(
            e.contains("gst:x") && e.contains("32x24") && e.contains("64x48"),
            "{e}"
        );
        assert!(e.contains("depth_calibration"), "{e}");
        // Its own calibration, 5 cm to the side: reprojected.
        let dir = tempfile::tempdir().unwrap();
        let mut other = crate::camera::record::nominal_calibration(32, 24, 20.0);
        other.t_b_s = cam0.t_b_s * nalgebra::Isometry3::translation(0.05, 0.0, 0.0);
        let yaml = dir.path().join("sensor.yaml");
        std::fs::write(
            &yaml,
            crate::dataset::sensor_yaml::camera_yaml("depth", &other),
        )
        .unwrap();
        let mut cfg = Config::default();
        cfg.source.depth_calibration = yaml;
        assert!(
            depth_camera(&cfg, &cam0, "gst:x", (32, 24))
                .unwrap()
                .is_some()
        );
    }
}
