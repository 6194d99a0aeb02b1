//! V4L2 nodes: the thin layer over the ioctls (the `v4l` crate, memory-mapped streaming) that
//! implements [`Device`], and the listing `rpeod devices` prints. Everything above the ioctls
//! (conversion, stamps, pairing, reopening) lives in the modules that the tests exercise on
//! recorded buffers; this file is what needs a real device.
//!
//! Opening negotiates the URL's format and size (`VIDIOC_S_FMT`) and rate (`VIDIOC_S_PARM`); a
//! format the device does not offer is refused listing what it does, and a size the driver
//! changed is refused naming both. The exposure (`V4L2_CID_EXPOSURE_ABSOLUTE`, 100 µs units) is
//! read once, for the mid-exposure stamp.

use std::path::{Path, PathBuf};

use super::CameraError;
#[cfg(feature = "v4l2")]
use super::device::{Device, RawBuffer};
#[cfg(feature = "v4l2")]
use super::pixel::{Geometry, PixelFormat};
use super::url::CameraUrl;

/// One frame size a format offers, with its frame rates.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct SizeInfo {
    pub width: u32,
    pub height: u32,
    /// Discrete rates, Hz; empty when the driver gives a range or nothing.
    pub fps: Vec<f64>,
}

/// One pixel format a node offers.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct FormatInfo {
    /// FourCC, e.g. `YUYV`.
    pub fourcc: String,
    pub description: String,
    /// Whether rpeod converts it (a URL may name it).
    pub supported: bool,
    pub sizes: Vec<SizeInfo>,
}

/// One `/dev/video*` node.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct DeviceInfo {
    pub path: PathBuf,
    pub card: String,
    pub driver: String,
    pub bus: String,
    /// Whether it captures video (UVC cameras also expose metadata-only nodes).
    pub capture: bool,
    pub formats: Vec<FormatInfo>,
    /// Why it could not be queried (permissions, busy), when it could not.
    pub error: Option<String>,
}

/// The `video*` nodes in `dir` (normally `/dev`), in numeric order.
pub fn video_nodes(dir: &Path) -> Vec<PathBuf> {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return Vec::new();
    };
    let mut nodes: Vec<(u32, PathBuf)> = entries
        .filter_map(|e| e.ok())
        .filter_map(|e| {
            let name = e.file_name().to_string_lossy().to_string();
            let n = name.strip_prefix("video")?.parse::<u32>().ok()?;
            Some((n, e.path()))
        })
        .collect();
    nodes.sort();
    nodes.into_iter().map(|(_, p)| p).collect()
}

/// Every video node in `dir`, queried.
pub fn list_devices(dir: &Path) -> Vec<DeviceInfo> {
    video_nodes(dir).iter().map(|p| query(p)).collect()
}

/// What `rpeod devices` prints: each capture node with the URL keys a user needs.
pub fn render(dir: &Path, devices: &[DeviceInfo]) -> String {
    if devices.is_empty() {
        return format!(
            "no V4L2 devices: {} has no video* nodes (is the camera plugged in and its driver \
             loaded? `ls /dev/video*`)\n",
            dir.display()
        );
    }
    let mut out = String::new();
    for d in devices {
        if let Some(e) = &d.error {
            out += &format!("{}: cannot query: {e}\n", d.path.display());
            continue;
        }
        let kind = if d.capture {
            "capture"
        } else {
            "no video capture (metadata or output node)"
        };
        out += &format!(
            "{}: {} ({}, {}) {kind}\n",
            d.path.display(),
            d.card,
            d.driver,
            d.bus
        );
        for f in &d.formats {
            let note = if f.supported {
                ""
            } else {
                " (not read by rpeod)"
            };
            out += &format!("  format={} {}{note}\n", f.fourcc, f.description);
            for s in &f.sizes {
                let fps: Vec<String> = s.fps.iter().map(|r| format!("{r:.4}")).collect();
                let fps: Vec<&str> = fps
                    .iter()
                    .map(|r| r.trim_end_matches('0').trim_end_matches('.'))
                    .collect();
                out += &format!("    width={}&height={}", s.width, s.height);
                if !fps.is_empty() {
                    out += &format!(" fps {}", fps.join(", "));
                }
                out += "\n";
            }
        }
    }
    out
}

impl DeviceInfo {
    /// A node not queried yet.
    fn blank(path: &Path) -> Self {
        DeviceInfo {
            path: path.to_path_buf(),
            card: String::new(),
            driver: String::new(),
            bus: String::new(),
            capture: false,
            formats: Vec::new(),
            error: None,
        }
    }
}

#[cfg(not(feature = "v4l2"))]
fn query(path: &Path) -> DeviceInfo {
    DeviceInfo {
        error: Some(NOT_BUILT.into()),
        ..DeviceInfo::blank(path)
    }
}

#[cfg(not(feature = "v4l2"))]
const NOT_BUILT: &str = "this rpeod was built without the `v4l2` cargo feature";

/// Opens the URL's device for streaming.
#[cfg(not(feature = "v4l2"))]
pub fn open(url: &CameraUrl) -> Result<Box<dyn super::device::Device>, CameraError> {
    Err(CameraError::device(&url.device, NOT_BUILT))
}

#[cfg(feature = "v4l2")]
use v4l::video::Capture as _;

#[cfg(feature = "v4l2")]
fn query(path: &Path) -> DeviceInfo {
    let mut info = DeviceInfo::blank(path);
    let dev = match v4l::Device::with_path(path) {
        Ok(d) => d,
        Err(e) => {
            info.error = Some(e.to_string());
            return info;
        }
    };
    match dev.query_caps() {
        Ok(c) => {
            info.card = c.card;
            info.driver = c.driver;
            info.bus = c.bus;
            info.capture = c
                .capabilities
                .contains(v4l::capability::Flags::VIDEO_CAPTURE);
        }
        Err(e) => info.error = Some(format!("VIDIOC_QUERYCAP: {e}")),
    }
    if info.capture {
        info.formats = formats(&dev);
    }
    info
}

#[cfg(feature = "v4l2")]
fn fourcc_text(f: &v4l::FourCC) -> String {
    String::from_utf8_lossy(&f.repr).trim().to_string()
}

#[cfg(feature = "v4l2")]
fn formats(dev: &v4l::Device) -> Vec<FormatInfo> {
    use v4l::frameinterval::FrameIntervalEnum;
    let mut out = Vec::new();
    for d in dev.enum_formats().unwrap_or_default() {
        let mut sizes = Vec::new();
        for s in dev.enum_framesizes(d.fourcc).unwrap_or_default() {
            for dz in s.size.to_discrete() {
                let fps = dev
                    .enum_frameintervals(d.fourcc, dz.width, dz.height)
                    .unwrap_or_default()
                    .into_iter()
                    .filter_map(|i| match i.interval {
                        FrameIntervalEnum::Discrete(f) if f.numerator > 0 => {
                            Some(f.denominator as f64 / f.numerator as f64)
                        }
                        _ => None,
                    })
                    .collect();
                sizes.push(SizeInfo {
                    width: dz.width,
                    height: dz.height,
                    fps,
                });
            }
        }
        out.push(FormatInfo {
            fourcc: fourcc_text(&d.fourcc),
            description: d.description,
            supported: PixelFormat::from_fourcc(d.fourcc.repr).is_some(),
            sizes,
        });
    }
    out
}

/// Buffers in the driver's queue: enough to ride out a slow front end without old frames.
#[cfg(feature = "v4l2")]
const BUFFERS: u32 = 4;
#[cfg(feature = "v4l2")]
const V4L2_CID_EXPOSURE_ABSOLUTE: u32 = 0x009a_0902;

/// A streaming V4L2 capture node.
#[cfg(feature = "v4l2")]
pub struct V4l2Device {
    path: PathBuf,
    /// Holds the file open for the stream's handle.
    _dev: v4l::Device,
    stream: v4l::io::mmap::Stream<'static>,
    format: PixelFormat,
    geom: Geometry,
    exposure_ns: Option<i64>,
}

/// Opens the URL's device for streaming.
#[cfg(feature = "v4l2")]
pub fn open(url: &CameraUrl) -> Result<Box<dyn Device>, CameraError> {
    Ok(Box::new(V4l2Device::open(url)?))
}

#[cfg(feature = "v4l2")]
impl V4l2Device {
    pub fn open(url: &CameraUrl) -> Result<Self, CameraError> {
        let path = &url.device;
        let err = |msg: String| CameraError::device(path, msg);
        let dev = v4l::Device::with_path(path).map_err(|e| {
            let hint = if e.kind() == std::io::ErrorKind::PermissionDenied {
                " (add the user to the `video` group)"
            } else {
                ""
            };
            err(format!("cannot open: {e}{hint}"))
        })?;
        let caps = dev
            .query_caps()
            .map_err(|e| err(format!("VIDIOC_QUERYCAP: {e}")))?;
        if !caps
            .capabilities
            .contains(v4l::capability::Flags::VIDEO_CAPTURE)
        {
            return Err(err(format!(
                "{} is not a video capture node (see `rpeod devices`)",
                caps.card
            )));
        }
        let offered = formats(&dev);
        let names = || {
            offered
                .iter()
                .map(|f| f.fourcc.clone())
                .collect::<Vec<_>>()
                .join(", ")
        };
        let format = match url.format {
            Some(f) => {
                let code = fourcc_text(&v4l::FourCC::new(&f.fourcc()));
                if !offered.iter().any(|o| o.fourcc == code) {
                    return Err(err(format!(
                        "does not offer format {code}; it offers: {}",
                        names()
                    )));
                }
                f
            }
            None => PixelFormat::PREFERRED
                .into_iter()
                .find(|f| {
                    let code = fourcc_text(&v4l::FourCC::new(&f.fourcc()));
                    offered.iter().any(|o| o.fourcc == code)
                })
                .ok_or_else(|| {
                    err(format!(
                        "offers no format rpeod reads ({}); it offers: {}",
                        PixelFormat::NAMES,
                        names()
                    ))
                })?,
        };
        let current = dev
            .format()
            .map_err(|e| err(format!("VIDIOC_G_FMT: {e}")))?;
        let (w, h) = match (url.width, url.height) {
            (Some(w), Some(h)) => (w, h),
            _ => (current.width, current.height),
        };
        let fourcc = v4l::FourCC::new(&format.fourcc());
        let set = dev
            .set_format(&v4l::Format::new(w, h, fourcc))
            .map_err(|e| err(format!("VIDIOC_S_FMT {w}x{h} {format:?}: {e}")))?;
        if (set.width, set.height) != (w, h) || set.fourcc != fourcc {
            return Err(err(format!(
                "asked for {w}x{h} {}, the driver gave {}x{} {}",
                fourcc_text(&fourcc),
                set.width,
                set.height,
                fourcc_text(&set.fourcc)
            )));
        }
        if let Some(fps) = url.fps {
            // A rate as a fraction of 1/1000 s steps (29.97 Hz -> 1000/29970).
            let interval = v4l::Fraction::new(1000, (fps * 1000.0).round() as u32);
            match dev.set_params(&v4l::video::capture::Parameters::new(interval)) {
                Ok(p) if p.interval.numerator > 0 => {
                    let got = p.interval.denominator as f64 / p.interval.numerator as f64;
                    if (got - fps).abs() > 0.01 * fps {
                        tracing::warn!(
                            "{}: asked for {fps} fps, the driver runs at {got:.3}",
                            path.display()
                        );
                    }
                }
                Ok(_) => {}
                Err(e) => tracing::warn!("{}: cannot set {fps} fps: {e}", path.display()),
            }
        }
        let exposure_ns = match dev.control(V4L2_CID_EXPOSURE_ABSOLUTE) {
            Ok(v4l::control::Control {
                value: v4l::control::Value::Integer(v),
                ..
            }) if v > 0 => Some(v * 100_000),
            _ => None,
        };
        let stream =
            v4l::io::mmap::Stream::with_buffers(&dev, v4l::buffer::Type::VideoCapture, BUFFERS)
                .map_err(|e| err(format!("cannot map buffers: {e}")))?;
        Ok(V4l2Device {
            path: path.clone(),
            _dev: dev,
            stream,
            format,
            geom: Geometry {
                width: set.width,
                height: set.height,
                stride: set.stride as usize,
            },
            exposure_ns,
        })
    }
}

#[cfg(feature = "v4l2")]
impl Device for V4l2Device {
    fn next(
        &mut self,
        timeout: std::time::Duration,
        f: &mut dyn FnMut(RawBuffer<'_>),
    ) -> Result<bool, CameraError> {
        use v4l::io::traits::CaptureStream as _;
        self.stream.set_timeout(timeout);
        match self.stream.next() {
            Ok((data, meta)) => {
                let arrival_ns = crate::link::clock::monotonic_ns();
                let used = (meta.bytesused as usize).min(data.len());
                f(RawBuffer {
                    data: &data[..used],
                    stamp: super::clock::RawStamp::V4l2(super::clock::BufferStamp {
                        sec: meta.timestamp.sec,
                        usec: meta.timestamp.usec,
                        flags: meta.flags.bits(),
                    }),
                    arrival_ns,
                });
                Ok(true)
            }
            Err(e) if e.kind() == std::io::ErrorKind::TimedOut => Ok(false),
            Err(e) => Err(CameraError::device(
                &self.path,
                format!("VIDIOC_DQBUF: {e}"),
            )),
        }
    }

    fn format(&self) -> (PixelFormat, Geometry) {
        (self.format, self.geom)
    }

    fn exposure_ns(&self) -> Option<i64> {
        self.exposure_ns
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn no_devices_gives_a_clean_message() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join("null"), b"").unwrap();
        std::fs::write(dir.path().join("videoX"), b"").unwrap();
        let devices = list_devices(dir.path());
        assert!(devices.is_empty());
        let text = render(dir.path(), &devices);
        assert!(text.starts_with("no V4L2 devices"), "{text}");
        assert!(text.contains(&dir.path().display().to_string()), "{text}");
        // A missing folder is "no devices" too, not an error.
        assert!(list_devices(&dir.path().join("absent")).is_empty());
    }

    #[test]
    fn nodes_sort_numerically_and_render_the_url_keys() {
        let dir = tempfile::tempdir().unwrap();
        for n in ["video10", "video2", "video0", "vbi0"] {
            std::fs::write(dir.path().join(n), b"").unwrap();
        }
        let names: Vec<String> = video_nodes(dir.path())
            .iter()
            .map(|p| p.file_name().unwrap().to_string_lossy().to_string())
            .collect();
        assert_eq!(names, ["video0", "video2", "video10"]);
        let dev = DeviceInfo {
            path: "/dev/video0".into(),
            card: "Stereo Cam".into(),
            driver: "uvcvideo".into(),
            bus: "usb-0000:00:14.0-1".into(),
            capture: true,
            formats: vec![FormatInfo {
                fourcc: "YUYV".into(),
                description: "YUYV 4:2:2".into(),
                supported: true,
                sizes: vec![SizeInfo {
                    width: 1280,
                    height: 480,
                    fps: vec![30.0, 29.97, 15.0],
                }],
            }],
            error: None,
        };
        let text = render(Path::new("/dev"), &[dev]);
        assert!(text.contains("/dev/video0: Stereo Cam (uvcvideo"), "{text}");
        assert!(text.contains("format=YUYV"), "{text}");
        assert!(
            text.contains("width=1280&height=480 fps 30, 29.97, 15"),
            "{text}"
        );
    }

    /// A node that is not a device (a plain file here) is reported with why, not skipped.
    #[test]
    fn an_unqueryable_node_says_why() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join("video0"), b"").unwrap();
        let devices = list_devices(dir.path());
        assert_eq!(devices.len(), 1);
        assert!(devices[0].error.is_some() || !devices[0].capture);
        let url =
            CameraUrl::parse(&format!("v4l2:{}", dir.path().join("video0").display())).unwrap();
        let e = open(&url).err().unwrap().to_string();
        assert!(e.contains("video0"), "{e}");
    }
}
