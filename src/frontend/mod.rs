//! The visual front end: Shi-Tomasi corners tracked by pyramidal Lucas-Kanade, stereo matching,
//! RANSAC outlier rejection, and the feature manager that gives the estimator stable ids.

pub mod affine;
pub mod config;
pub mod gpu_corners;
pub mod gpu_frame;
pub mod gpu_klt;
pub mod gpu_pyramid;
pub mod klt;
pub mod pyramid;
pub mod ransac;
pub mod repeat;
pub mod shi_tomasi;
pub mod stereo_check;
pub mod tracker;

pub use config::{Backend, FrontendConfig};
pub use repeat::RepeatGuard;
pub use tracker::{FrontendError, Tracker, TrackerParams};

/// The front end's output, defined in [`crate::measurement`] (re-exported for the service's
/// stages).
pub use crate::measurement::{FeatureObs, FrameFeatures};
