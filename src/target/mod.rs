//! Target localisation: a detection box plus depth -> a 3-D point -> a tracked world position.
//!
//! - [`depth`]: the depth image aligned with cam0 (the simulator's `depth0` stream, 16-bit
//!   millimetres of camera z) and the robust range of a box (median of the valid pixels in its
//!   central region);
//! - [`locate`]: box centre + range -> camera optical frame (through [`crate::geometry::Camera`])
//!   -> world through `T_w_b * T_b_c`;
//! - [`stereo`]: without a depth stream, the median depth of the front end's stereo matches
//!   inside the box (triangulated with the calibrated extrinsics);
//! - [`track`]: a constant-velocity Kalman filter in the world frame with gating and a lost
//!   timeout;
//! - [`config`]: the `[target]` config section and the checks of its keys.
//!
//! Frames: camera optical (x right, y down, z forward); world z-up (rpeod's world).

pub mod config;
pub mod depth;
pub mod locate;
pub mod stereo;
pub mod track;

pub use config::TargetConfig;
pub use depth::{DepthStream, median_depth};
pub use locate::{BoxPx, localise};
pub use stereo::{StereoDepths, StereoPoint, median_stereo_depth};
pub use track::{TargetTrack, TrackParams};

/// Why a target input could not be read.
#[derive(Debug, thiserror::Error)]
pub enum TargetError {
    #[error("{}: {msg}", path.display())]
    Depth {
        path: std::path::PathBuf,
        msg: String,
    },
}
