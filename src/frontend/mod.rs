//! The visual front end: Shi-Tomasi corners tracked by pyramidal Lucas-Kanade, stereo matching,
//! RANSAC outlier rejection, and the feature manager that gives the estimator stable ids.

pub mod gpu_klt;
pub mod klt;
pub mod pyramid;
pub mod ransac;
pub mod shi_tomasi;
pub mod tracker;

pub use tracker::{FeatureObs, FrameFeatures, FrontendError, Tracker, TrackerParams};
