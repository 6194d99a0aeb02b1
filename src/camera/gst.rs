//! `gst:PIPELINE` cameras (the cargo feature `gstreamer`): a user's `gst-launch-1.0` description
//! with rpeod's own tail appended (`videoconvert`, then an appsink taking GRAY8), behind the
//! same [`Device`](super::device::Device) seam as V4L2, so that stalls, reopening, pairing and the
//! resolution check are the rig's.
//!
//! Time: the pipeline is made to run on GStreamer's system clock of type CLOCK_MONOTONIC, our
//! clock, and a buffer's time is `base_time + running_time(PTS)` (see `camera::clock`). A base
//! time given at open (`[source] replay_start_mono_ns`) replaces the moment the pipeline starts
//! playing: a file pipeline with `clocksync` then delivers frame k at that instant plus its
//! PTS, the timeline a simulated autopilot is given too. Only the first opening of each URL takes
//! it; a reopened pipeline starts its running time from when it plays again.
//!
//! The appsink does not sync (a live camera's frames come as soon as they are captured, not a
//! pipeline latency later); a file pipeline paces itself with `clocksync`. It keeps at most
//! [`SINK_BUFFERS`] buffers and drops the oldest beyond, as a V4L2 queue does.
//!
//! A depth stream (`[source] depth = "gst:..."`: the depth code asks for `Z16`) takes
//! 16-bit grey instead (`GRAY16_LE`, what a `Z16` node gives; `videoconvert` swaps a 16-bit
//! PNG's big-endian samples without changing a value), handed on as `Z16` in device units.

use super::CameraError;

/// Buffers the appsink queues before dropping the oldest.
pub const SINK_BUFFERS: u32 = 4;

/// The name of rpeod's appsink in the pipeline.
const SINK_NAME: &str = "rpeod_sink";

/// The whole description rpeod launches: the user's pipeline, converted to 8-bit grey (16-bit
/// for a depth stream; a no-op when it already is), into rpeod's appsink.
pub fn description(pipeline: &str, depth: bool) -> String {
    let format = if depth { "GRAY16_LE" } else { "GRAY8" };
    format!(
        "{pipeline} ! videoconvert ! appsink name={SINK_NAME} sync=false drop=true \
         max-buffers={SINK_BUFFERS} caps=video/x-raw,format={format}"
    )
}

#[cfg_attr(not(feature = "gstreamer"), allow(dead_code))]
/// Whether `url` is opened as a depth stream: the depth code asks for `Z16` (or `Y16`).
fn wants_depth(url: &super::CameraUrl) -> bool {
    url.format
        .is_some_and(|f| f.is_depth() || f == super::pixel::PixelFormat::Y16)
}

/// The error for a pipeline GStreamer cannot make: a missing element is named with where its
/// plugin would come from; anything else quotes GStreamer's parser on the pipeline.
pub fn parse_error(url: &str, missing: &[String], msg: &str) -> CameraError {
    let msg = match missing {
        [] => format!("the pipeline does not parse: {msg}"),
        names => format!(
            "no GStreamer element {} (its plugin is not installed: `gst-inspect-1.0 {}` says \
             which; Debian ships most in gstreamer1.0-plugins-{{base,good,bad}})",
            names
                .iter()
                .map(|n| format!("`{n}`"))
                .collect::<Vec<_>>()
                .join(", "),
            names[0]
        ),
    };
    CameraError::Url {
        url: url.to_string(),
        msg,
    }
}

#[cfg(feature = "gstreamer")]
pub use device::{GstDevice, open};

#[cfg(not(feature = "gstreamer"))]
pub fn open(
    url: &super::CameraUrl,
    _base_time_ns: Option<crate::types::TimestampNs>,
) -> Result<Box<dyn super::device::Device>, CameraError> {
    Err(CameraError::Url {
        url: url.text.clone(),
        msg: "gst: needs the `gstreamer` cargo feature, not built into this rpeod".into(),
    })
}

#[cfg(feature = "gstreamer")]
mod device {
    use std::time::{Duration, Instant};

    use gstreamer as gst;
    use gstreamer::prelude::*;
    use gstreamer_app as gst_app;
    use gstreamer_video as gst_video;
    use gstreamer_video::prelude::*;

    use super::super::CameraError;
    use super::super::clock::{RawStamp, pipeline_clock_time};
    use super::super::device::{Device, RawBuffer};
    use super::super::pixel::{Geometry, PixelFormat};
    use super::super::url::CameraUrl;
    use super::{SINK_NAME, description, parse_error};
    use crate::types::TimestampNs;

    /// How long opening waits for the pipeline to negotiate its format (a file pipeline given
    /// a base time in the future negotiates before its first frame is due).
    const NEGOTIATE_TIMEOUT: Duration = Duration::from_secs(10);

    /// A playing pipeline ending in rpeod's appsink.
    pub struct GstDevice {
        url: String,
        pipeline: gst::Pipeline,
        sink: gst_app::AppSink,
        bus: gst::Bus,
        info: gst_video::VideoInfo,
        /// The base time rpeod gave the pipeline (its first frame is due then).
        base_time_ns: Option<TimestampNs>,
        /// The caps `info` was read from.
        caps: Option<gst::Caps>,
        /// A 16-bit depth stream (`GRAY16_LE`, handed on as `Z16`), not a grey camera.
        depth: bool,
        geom: Geometry,
        /// Rows of the last frame, packed (GStreamer may pad rows to 4 bytes or hand its
        /// own strides in a video meta); reused per frame.
        packed: Vec<u8>,
    }

    /// Opens `url`'s pipeline and waits until it has negotiated its size.
    pub fn open(
        url: &CameraUrl,
        base_time_ns: Option<TimestampNs>,
    ) -> Result<Box<dyn Device>, CameraError> {
        Ok(Box::new(GstDevice::open(url, base_time_ns)?))
    }

    impl GstDevice {
        pub fn open(
            url: &CameraUrl,
            base_time_ns: Option<TimestampNs>,
        ) -> Result<Self, CameraError> {
            let text = url.text.clone();
            let err = |msg: String| CameraError::Url {
                url: text.clone(),
                msg,
            };
            let pipeline_text = url
                .pipeline
                .as_deref()
                .ok_or_else(|| err("not a gst: URL".into()))?;
            gst::init().map_err(|e| err(format!("GStreamer does not initialise: {e}")))?;
            let depth = super::wants_depth(url);
            let mut ctx = gst::ParseContext::new();
            let element = gst::parse::launch_full(
                &description(pipeline_text, depth),
                Some(&mut ctx),
                gst::ParseFlags::FATAL_ERRORS,
            )
            .map_err(|e| parse_error(&text, &ctx.missing_elements(), e.message()))?;
            let pipeline = element.downcast::<gst::Pipeline>().map_err(|_| {
                err("the pipeline is a single element; give a source before rpeod's sink".into())
            })?;
            let sink = pipeline
                .by_name(SINK_NAME)
                .and_then(|s| s.dynamic_cast::<gst_app::AppSink>().ok())
                .ok_or_else(|| err(format!("no appsink `{SINK_NAME}` in the launched pipeline")))?;
            // Our clock, whatever clock a source would provide.
            let clock = gst::SystemClock::obtain();
            clock.set_property("clock-type", gst::ClockType::Monotonic);
            pipeline.use_clock(Some(&clock));
            let base_time_ns = base_time_ns.filter(|&t| t > 0);
            if let Some(t) = base_time_ns {
                pipeline.set_start_time(gst::ClockTime::NONE);
                pipeline.set_base_time(gst::ClockTime::from_nseconds(t as u64));
            }
            let bus = pipeline
                .bus()
                .ok_or_else(|| err("the pipeline has no bus".into()))?;
            let mut dev = GstDevice {
                url: text.clone(),
                pipeline,
                sink,
                bus,
                info: gst_video::VideoInfo::builder(gst_video::VideoFormat::Gray8, 1, 1)
                    .build()
                    .map_err(|e| err(format!("{e}")))?,
                base_time_ns,
                caps: None,
                depth,
                geom: Geometry {
                    width: 0,
                    height: 0,
                    stride: 0,
                },
                packed: Vec::new(),
            };
            if let Err(e) = dev.pipeline.set_state(gst::State::Playing) {
                return Err(dev
                    .bus_error()
                    .unwrap_or_else(|| err(format!("the pipeline does not start: {e}"))));
            }
            dev.negotiate()?;
            tracing::info!(
                "{text}: {}x{} {}, base time {} ns on CLOCK_MONOTONIC",
                dev.geom.width,
                dev.geom.height,
                if depth { "GRAY16_LE" } else { "GRAY8" },
                dev.pipeline.base_time().map_or(0, |t| t.nseconds())
            );
            Ok(dev)
        }

        /// Waits for the caps on rpeod's sink: the frame size.
        fn negotiate(&mut self) -> Result<(), CameraError> {
            let pad = self
                .sink
                .static_pad("sink")
                .ok_or_else(|| self.error("the appsink has no sink pad".into()))?;
            let t0 = Instant::now();
            loop {
                if let Some(e) = self.bus_error() {
                    return Err(e);
                }
                if let Some(caps) = pad.current_caps() {
                    self.set_caps(&caps)?;
                    return Ok(());
                }
                if self.sink.is_eos() {
                    return Err(self.error("the pipeline ended before its first frame".into()));
                }
                if t0.elapsed() > NEGOTIATE_TIMEOUT {
                    return Err(self.error(format!(
                        "no format negotiated within {} s (is the source producing?)",
                        NEGOTIATE_TIMEOUT.as_secs()
                    )));
                }
                std::thread::sleep(Duration::from_millis(10));
            }
        }

        fn set_caps(&mut self, caps: &gst::CapsRef) -> Result<(), CameraError> {
            let info = gst_video::VideoInfo::from_caps(caps)
                .map_err(|e| self.error(format!("caps {caps}: {e}")))?;
            let size = (info.width(), info.height());
            if self.caps.is_some() && size != (self.geom.width, self.geom.height) {
                // The rig checks a camera's size when it opens it: reopen.
                return Err(self.error(format!(
                    "the pipeline changed its size from {}x{} to {}x{}",
                    self.geom.width, self.geom.height, size.0, size.1
                )));
            }
            self.caps = Some(caps.to_owned());
            self.geom = Geometry {
                width: info.width(),
                height: info.height(),
                stride: 0,
            };
            self.info = info;
            Ok(())
        }

        fn error(&self, msg: String) -> CameraError {
            CameraError::Url {
                url: self.url.clone(),
                msg,
            }
        }

        /// The first error the pipeline posted, naming the element that posted it.
        fn bus_error(&self) -> Option<CameraError> {
            let msg = self.bus.pop_filtered(&[gst::MessageType::Error])?;
            let gst::MessageView::Error(e) = msg.view() else {
                return None;
            };
            let src = msg
                .src()
                .map(|s| s.path_string().to_string())
                .unwrap_or_else(|| "the pipeline".into());
            let debug = e.debug().map(|d| format!(" ({d})")).unwrap_or_default();
            Some(self.error(format!("{src}: {}{debug}", e.error())))
        }
    }

    impl Device for GstDevice {
        fn next(
            &mut self,
            timeout: Duration,
            f: &mut dyn FnMut(RawBuffer<'_>),
        ) -> Result<bool, CameraError> {
            if let Some(e) = self.bus_error() {
                return Err(e);
            }
            let Some(sample) = self
                .sink
                .try_pull_sample(gst::ClockTime::from_nseconds(timeout.as_nanos() as u64))
            else {
                if self.sink.is_eos() {
                    return Err(self.error("end of stream".into()));
                }
                return Ok(false);
            };
            let arrival_ns = crate::link::clock::monotonic_ns();
            if let Some(caps) = sample.caps() {
                if !self
                    .caps
                    .as_ref()
                    .is_some_and(|c| c.as_ref().is_strictly_equal(caps))
                {
                    self.set_caps(caps)?;
                }
            }
            let buffer = sample
                .buffer()
                .ok_or_else(|| self.error("a sample without a buffer".into()))?;
            let running = buffer.pts().and_then(|pts| {
                sample
                    .segment()
                    .and_then(|s| s.downcast_ref::<gst::ClockTime>())
                    .and_then(|s| s.to_running_time(pts))
            });
            let t = pipeline_clock_time(
                self.pipeline.base_time().map(|b| b.nseconds()),
                running.map(|r| r.nseconds()),
            );
            let frame = gst_video::VideoFrameRef::from_buffer_ref_readable(buffer, &self.info)
                .map_err(|e| self.error(format!("an unmappable buffer: {e}")))?;
            let bytes = if self.depth { 2 } else { 1 };
            let (w, h) = (self.geom.width as usize * bytes, self.geom.height as usize);
            let stride = frame.plane_stride()[0] as usize;
            let data = frame
                .plane_data(0)
                .map_err(|e| self.error(format!("an unreadable buffer: {e}")))?;
            self.packed.clear();
            for row in 0..h {
                let start = row * stride;
                let Some(line) = data.get(start..start + w) else {
                    return Err(self.error(format!(
                        "a buffer of {} bytes is too short for {}x{h}",
                        data.len(),
                        self.geom.width
                    )));
                };
                self.packed.extend_from_slice(line);
            }
            f(RawBuffer {
                data: &self.packed,
                stamp: RawStamp::Pipeline(t),
                arrival_ns,
            });
            Ok(true)
        }

        fn format(&self) -> (PixelFormat, Geometry) {
            let format = if self.depth {
                PixelFormat::Z16
            } else {
                PixelFormat::Grey
            };
            (format, self.geom)
        }

        fn exposure_ns(&self) -> Option<TimestampNs> {
            None
        }

        fn first_frame_due_ns(&self) -> Option<TimestampNs> {
            self.base_time_ns
        }
    }

    impl Drop for GstDevice {
        fn drop(&mut self) {
            let _ = self.pipeline.set_state(gst::State::Null);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rpeods_tail_is_appended() {
        let d = description("videotestsrc", false);
        assert!(d.starts_with("videotestsrc ! videoconvert ! appsink name=rpeod_sink"));
        assert!(d.contains("caps=video/x-raw,format=GRAY8"), "{d}");
        assert!(d.contains("sync=false") && d.contains("drop=true"), "{d}");
        let d = description("videotestsrc", true);
        assert!(d.ends_with("caps=video/x-raw,format=GRAY16_LE"), "{d}");
        let mut u = super::super::CameraUrl::parse("v4l2:/dev/video0").unwrap();
        assert!(!wants_depth(&u));
        u.format = Some(super::super::pixel::PixelFormat::Z16);
        assert!(wants_depth(&u));
    }

    #[test]
    fn parse_errors_name_the_pipeline_and_the_element() {
        let e = parse_error(
            "gst:foosrc ! bar",
            &["foosrc".into()],
            "no element \"foosrc\"",
        )
        .to_string();
        assert!(e.contains("gst:foosrc ! bar"), "{e}");
        assert!(e.contains("no GStreamer element `foosrc`"), "{e}");
        assert!(e.contains("gst-inspect-1.0 foosrc"), "{e}");
        let e = parse_error("gst:videotestsrc !", &[], "syntax error").to_string();
        assert!(e.contains("gst:videotestsrc !"), "{e}");
        assert!(e.contains("does not parse: syntax error"), "{e}");
    }
}
