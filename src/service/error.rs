//! Why the service could not start: every start-up refusal names the key to set or the fix.
//! Once running, problems are logged, not fatal.

use std::path::PathBuf;

use crate::dataset::DatasetError;
use crate::detector::DetectorError;
use crate::link::LinkError;
use crate::target::TargetError;

/// Why the service could not start (once running, problems are logged, not fatal).
#[derive(Debug, thiserror::Error)]
pub enum ServiceError {
    #[error("no source: set [source] path or pass --source euroc:DIR (or --camera URL)")]
    NoSource,
    #[error(transparent)]
    Camera(#[from] crate::camera::CameraError),
    #[error(
        "[source] kind = \"camera\" takes its IMU from PX4: set [source] imu = \"mavlink\" (or pass --imu mavlink) and [mavlink] url"
    )]
    CameraWithoutMavlinkImu,
    #[error(transparent)]
    Dataset(#[from] DatasetError),
    #[error(
        "{0}: no ground truth (state_groundtruth_estimate0), which [service] odometry = \"ground-truth\" replays"
    )]
    NoGroundTruth(PathBuf),
    #[error("{0}: no {1} stream")]
    MissingStream(PathBuf, &'static str),
    #[error(
        "follow mode needs the detector: set [target] model or pass --model FILE (e.g. ../shared/models/yolov5n/yolov5n.onnx)"
    )]
    FollowWithoutModel,
    #[error("follow mode needs a MAVLink link: set [mavlink] url or pass --mavlink URL")]
    FollowWithoutLink,
    #[error(
        "[source] imu = \"mavlink\" reads PX4's HIGHRES_IMU from the autopilot link: set [mavlink] url or pass --mavlink URL"
    )]
    MavlinkImuWithoutLink,
    #[error(
        "[source] imu = \"mavlink\" is live: [source] speed must be 1.0 (got {0}); replay faster only with imu = \"euroc\""
    )]
    LiveSpeed(f64),
    #[error(
        "[service] odometry = \"ground-truth\" replays the recording's clock and cannot run with [source] imu = \"mavlink\" (our clock)"
    )]
    LiveGroundTruth,
    #[error("cannot load the detector model {}: {err}", path.display())]
    Detector { path: PathBuf, err: DetectorError },
    #[error(transparent)]
    Link(#[from] LinkError),
    #[error(transparent)]
    Target(#[from] TargetError),
    #[error(
        "[source] depth {url} gives {}x{} images but its calibration ({calibration}) is {}x{}: \
         set [source] depth_calibration to the depth camera's own sensor.yaml",
        got.0, got.1, want.0, want.1
    )]
    DepthSize {
        url: String,
        got: (u32, u32),
        calibration: String,
        want: (u32, u32),
    },
    #[error(
        "[source] depth is a live stream on our clock: its frames pair only with live frames \
         ([source] kind = \"camera\" or imu = \"mavlink\"), not a replay on the recording's clock"
    )]
    DepthWithoutLiveFrames,
    #[error("[frontend] backend = \"gpu\": {0}")]
    Gpu(crate::gpu::GpuError),
    #[error("cannot start the {0} thread: {1}")]
    Spawn(&'static str, std::io::Error),
}
