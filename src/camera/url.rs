//! Camera URLs, the one way a user names a live camera (CLI `--camera`, `[source] cameras`):
//! `v4l2:/dev/videoN?width=..&height=..&fps=..&format=GREY|Y8|Y16|Y8I|YUYV|MJPG&layout=mono|sbs`.
//! Every query key is optional: without a size or format the device's current one is kept, and
//! the resolution check against the calibration still applies.
//!
//! `gst:PIPELINE` (the cargo feature `gstreamer`) takes everything after `gst:` as a
//! `gst-launch-1.0` description, unparsed here: a pipeline holds `?`, `&` and `=` of its own
//! (RTSP locations, caps), so it has no query keys; rpeod appends the sink (see `camera::gst`).

use std::path::PathBuf;

use super::CameraError;
use super::pixel::PixelFormat;

#[cfg(feature = "gstreamer")]
const SCHEMES: &str = "supported: v4l2, gst";
#[cfg(not(feature = "gstreamer"))]
const SCHEMES: &str = "supported: v4l2; gst: needs the gstreamer feature, not built";

/// How one device's image maps onto the rig's cameras.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Layout {
    /// One camera per device.
    #[default]
    Mono,
    /// Side by side: the left half is cam0, the right half cam1 (one device, one timestamp).
    Sbs,
}

/// A parsed camera URL.
#[derive(Debug, Clone, PartialEq)]
pub struct CameraUrl {
    /// The URL as written, for messages.
    pub text: String,
    /// The V4L2 node; for a `gst:` URL the URL itself (what messages name).
    pub device: PathBuf,
    /// A `gst:` URL's pipeline description; None for V4L2.
    pub pipeline: Option<String>,
    pub width: Option<u32>,
    pub height: Option<u32>,
    pub fps: Option<f64>,
    pub format: Option<PixelFormat>,
    pub layout: Layout,
}

impl CameraUrl {
    pub fn parse(text: &str) -> Result<Self, CameraError> {
        let bad = |msg: String| CameraError::Url {
            url: text.to_string(),
            msg,
        };
        let (scheme, rest) = text
            .split_once(':')
            .ok_or_else(|| bad("expected v4l2:/dev/videoN[?key=value&...]".into()))?;
        if scheme == "gst" {
            return Self::gst(text, rest);
        }
        if scheme != "v4l2" {
            return Err(bad(format!("unknown scheme `{scheme}` ({SCHEMES})")));
        }
        let (device, query) = rest.split_once('?').unwrap_or((rest, ""));
        if device.is_empty() {
            return Err(bad("no device path (e.g. v4l2:/dev/video0)".into()));
        }
        let mut url = CameraUrl {
            text: text.to_string(),
            device: PathBuf::from(device),
            pipeline: None,
            width: None,
            height: None,
            fps: None,
            format: None,
            layout: Layout::Mono,
        };
        for pair in query.split('&').filter(|p| !p.is_empty()) {
            let (key, value) = pair
                .split_once('=')
                .ok_or_else(|| bad(format!("`{pair}`: expected key=value")))?;
            let positive = |v: &str| -> Result<u32, CameraError> {
                v.parse::<u32>()
                    .ok()
                    .filter(|&n| n > 0)
                    .ok_or_else(|| bad(format!("{key}={v}: expected a positive integer")))
            };
            match key {
                "width" => url.width = Some(positive(value)?),
                "height" => url.height = Some(positive(value)?),
                "fps" => {
                    let fps = value
                        .parse::<f64>()
                        .ok()
                        .filter(|f| f.is_finite() && *f > 0.0)
                        .ok_or_else(|| bad(format!("fps={value}: expected a positive number")))?;
                    url.fps = Some(fps);
                }
                "format" => {
                    url.format = Some(PixelFormat::from_name(value).ok_or_else(|| {
                        bad(format!(
                            "format={value}: expected one of {}",
                            PixelFormat::NAMES
                        ))
                    })?)
                }
                "layout" => {
                    url.layout = match value {
                        "mono" => Layout::Mono,
                        "sbs" => Layout::Sbs,
                        _ => return Err(bad(format!("layout={value}: expected mono or sbs"))),
                    }
                }
                _ => {
                    return Err(bad(format!(
                        "unknown key `{key}` (keys: width, height, fps, format, layout)"
                    )));
                }
            }
        }
        if url.width.is_some() != url.height.is_some() {
            return Err(bad("give width and height together".into()));
        }
        if url.layout == Layout::Sbs && url.format == Some(PixelFormat::Y8i) {
            return Err(bad(
                "layout=sbs with format=Y8I: Y8I already holds a stereo pair".into(),
            ));
        }
        Ok(url)
    }

    /// A `gst:` URL: the pipeline as written (only its emptiness is checked here; GStreamer
    /// parses it when the camera opens, and names what it cannot make).
    fn gst(text: &str, pipeline: &str) -> Result<Self, CameraError> {
        let bad = |msg: &str| CameraError::Url {
            url: text.to_string(),
            msg: msg.to_string(),
        };
        if !cfg!(feature = "gstreamer") {
            return Err(bad(
                "gst: needs the `gstreamer` cargo feature, not built into this rpeod \
                 (cargo build --release --features gstreamer)",
            ));
        }
        let pipeline = pipeline.trim().trim_end_matches('!').trim_end();
        if pipeline.is_empty() {
            return Err(bad(
                "no pipeline (e.g. gst:videotestsrc ! video/x-raw,width=752,height=480)",
            ));
        }
        Ok(CameraUrl {
            text: text.to_string(),
            device: PathBuf::from(text),
            pipeline: Some(pipeline.to_string()),
            width: None,
            height: None,
            fps: None,
            format: None,
            layout: Layout::Mono,
        })
    }

    /// Whether this one device gives both cameras of a stereo rig.
    pub fn is_stereo(&self) -> bool {
        self.layout == Layout::Sbs || self.format == Some(PixelFormat::Y8i)
    }

    /// The size of one camera's image for a device frame of `width` x `height`.
    pub fn camera_size(&self, width: u32, height: u32) -> (u32, u32) {
        match self.layout {
            Layout::Sbs => (width / 2, height),
            Layout::Mono => (width, height),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_every_key() {
        let u = CameraUrl::parse(
            "v4l2:/dev/video2?width=1280&height=480&fps=30&format=YUYV&layout=sbs",
        )
        .unwrap();
        assert_eq!(u.device, PathBuf::from("/dev/video2"));
        assert_eq!((u.width, u.height), (Some(1280), Some(480)));
        assert_eq!(u.fps, Some(30.0));
        assert_eq!(u.format, Some(PixelFormat::Yuyv));
        assert_eq!(u.layout, Layout::Sbs);
        assert!(u.is_stereo());
        assert_eq!(u.camera_size(1280, 480), (640, 480));
        let plain = CameraUrl::parse("v4l2:/dev/video0").unwrap();
        assert_eq!(plain.format, None);
        assert!(!plain.is_stereo());
        assert!(
            CameraUrl::parse("v4l2:/dev/video4?format=Y8I")
                .unwrap()
                .is_stereo()
        );
    }

    #[test]
    fn refusals_name_the_key() {
        let e = |s: &str| CameraUrl::parse(s).unwrap_err().to_string();
        assert!(e("/dev/video0").contains("expected v4l2:"));
        assert!(e("usb:/dev/video0").contains("unknown scheme `usb`"));
        assert!(e("v4l2:").contains("no device path"));
        assert!(e("v4l2:/dev/video0?width=0&height=480").contains("width=0"));
        assert!(e("v4l2:/dev/video0?width=640").contains("together"));
        assert!(e("v4l2:/dev/video0?fps=-3").contains("fps=-3"));
        assert!(e("v4l2:/dev/video0?format=RGB3").contains("format=RGB3"));
        assert!(e("v4l2:/dev/video0?layout=tb").contains("layout=tb"));
        assert!(e("v4l2:/dev/video0?exposure=3").contains("unknown key `exposure`"));
        assert!(e("v4l2:/dev/video0?format=Y8I&layout=sbs").contains("Y8I"));
        if cfg!(feature = "gstreamer") {
            assert!(e("gst: ! ").contains("no pipeline"));
        } else {
            assert!(e("gst:videotestsrc").contains("`gstreamer` cargo feature"));
        }
    }

    #[cfg(feature = "gstreamer")]
    #[test]
    fn gst_urls_keep_the_pipeline_whole() {
        let text = "gst:rtspsrc location=rtsp://cam/stream?x=1&y=2 ! decodebin ! ";
        let u = CameraUrl::parse(text).unwrap();
        assert_eq!(
            u.pipeline.as_deref(),
            Some("rtspsrc location=rtsp://cam/stream?x=1&y=2 ! decodebin")
        );
        assert_eq!(u.device, PathBuf::from(text));
        assert!(!u.is_stereo());
    }
}
