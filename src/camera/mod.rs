//! Live cameras (ingest, beside `dataset`): what turns a device's buffers into stamped grey
//! frames for the service's source seam and for `rpeod record`.
//!
//! - [`url`]: the `v4l2:` and `gst:` URLs users write;
//! - [`pixel`]: pixel formats (GREY/Y8, Y16, Y8I, YUYV, MJPG) to 8-bit grey, side-by-side split;
//! - [`clock`]: a buffer's timestamp onto our clock (CLOCK_MONOTONIC), or its arrival time;
//! - [`pairing`]: stereo from two devices, paired by time within a tolerance;
//! - [`device`]: the [`device::Device`] seam (a V4L2 node, a `gst:` pipeline, recorded buffers
//!   in tests, so that everything above the ioctls is tested without hardware), the `Opener`
//!   and the rig's timing options;
//! - [`rig`]: the cameras of a run as one stream of frames: `capture` (one thread per device,
//!   decoding, reopening a device that disappears or stalls) and `assemble` (mono, side by
//!   side, Y8I, or two devices paired by time);
//! - [`v4l2`]: that seam on a V4L2 node (the `v4l` crate, memory-mapped streaming; the cargo
//!   feature `v4l2`, on by default) and the device listing of `rpeod devices`;
//! - [`gst`]: that seam on a GStreamer pipeline ending in an appsink (the cargo feature
//!   `gstreamer`, off by default: it needs the system's GStreamer libraries);
//! - [`depth`]: the 16-bit depth stream (`Z16`) on its own thread, in millimetres;
//! - [`record`]: a live rig written as an EuRoC ASL folder (with `imu0/`, `depth0/`);
//! - [`session`]: one `rpeod record` run (rig, PX4's IMU, depth) into that folder.

mod assemble;
mod capture;
pub mod clock;
pub mod depth;
pub mod device;
pub mod gst;
pub mod pairing;
pub mod pixel;
pub mod record;
pub mod rig;
pub mod session;
pub mod url;
pub mod v4l2;

use std::collections::HashSet;
use std::path::PathBuf;
use std::sync::{Arc, Mutex};

use crate::calib::CameraCalibration;
use crate::types::TimestampNs;

pub use rig::{LiveFrame, Rig, RigCounts, RigOptions, RigStats};
pub use url::{CameraUrl, Layout};

/// Everything that can go wrong with a live camera; each names the URL or device at fault.
#[derive(Debug, thiserror::Error)]
pub enum CameraError {
    #[error("camera URL `{url}`: {msg}")]
    Url { url: String, msg: String },
    #[error("{}: {msg}", device.display())]
    Device { device: PathBuf, msg: String },
    #[error(
        "{camera} ({device}) gives {got_w}x{got_h} images but its calibration is {cal_w}x{cal_h}: \
         set width/height in the camera URL or use a calibration made at this resolution"
    )]
    Resolution {
        camera: String,
        device: String,
        got_w: u32,
        got_h: u32,
        cal_w: u32,
        cal_h: u32,
    },
    #[error("frame skipped: {0}")]
    Frame(String),
    #[error("{0}")]
    Rig(String),
}

impl CameraError {
    pub(crate) fn device(device: impl Into<PathBuf>, msg: impl Into<String>) -> Self {
        CameraError::Device {
            device: device.into(),
            msg: msg.into(),
        }
    }
}

/// Opens each URL with the backend its scheme names. `gst_base_time_ns` (a CLOCK_MONOTONIC
/// instant, e.g. `[source] replay_start_mono_ns`) is the running-time origin of each `gst:`
/// pipeline's first opening only: a pipeline reopened after a failure starts when it plays
/// again, not back in the past.
pub fn opener(gst_base_time_ns: Option<TimestampNs>) -> device::Opener {
    let opened: Mutex<HashSet<String>> = Mutex::new(HashSet::new());
    Arc::new(move |url: &CameraUrl| {
        if url.pipeline.is_none() {
            return v4l2::open(url);
        }
        let first = opened
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .insert(url.text.clone());
        gst::open(url, gst_base_time_ns.filter(|_| first))
    })
}

/// Refuses a camera whose images are not the size its calibration was made at (the intrinsics
/// would be wrong everywhere): both sizes named.
pub fn check_resolution(
    camera: &str,
    url: &CameraUrl,
    size: (u32, u32),
    calib: &CameraCalibration,
) -> Result<(), CameraError> {
    if size == (calib.width, calib.height) {
        return Ok(());
    }
    Err(CameraError::Resolution {
        camera: camera.to_string(),
        device: url.text.clone(),
        got_w: size.0,
        got_h: size.1,
        cal_w: calib.width,
        cal_h: calib.height,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    pub(crate) fn calib(width: u32, height: u32) -> CameraCalibration {
        super::record::nominal_calibration(width, height, 20.0)
    }

    #[test]
    fn resolution_check_names_both_sizes() {
        let url = CameraUrl::parse("v4l2:/dev/video0?width=640&height=480").unwrap();
        assert!(check_resolution("cam0", &url, (752, 480), &calib(752, 480)).is_ok());
        let e = check_resolution("cam1", &url, (640, 480), &calib(752, 480))
            .unwrap_err()
            .to_string();
        assert!(e.contains("cam1"), "{e}");
        assert!(e.contains("/dev/video0"), "{e}");
        assert!(e.contains("640x480") && e.contains("752x480"), "{e}");
    }
}
