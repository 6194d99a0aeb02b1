//! What the front end hands the estimator for each frame: the features seen, with stable ids,
//! undistorted coordinates and image velocities. Kept apart from both so that the estimator
//! depends on the data, not on the front end that produces it.

use crate::types::TimestampNs;

/// One observation of a feature.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FeatureObs {
    pub id: u64,
    /// 0 = cam0, 1 = cam1.
    pub cam: u8,
    /// Pixel position (distorted image).
    pub u: f32,
    pub v: f32,
    /// Undistorted normalised coordinates (x/z, y/z in the camera optical frame).
    pub x: f64,
    pub y: f64,
    /// Velocity of (x, y) since the previous frame, 1/s (0 for a new feature).
    pub vx: f64,
    pub vy: f64,
    /// Frames this feature has been tracked in cam0 (1 = new).
    pub track_len: u32,
}

/// The front end's output for one frame.
#[derive(Debug, Clone, Default)]
pub struct FrameFeatures {
    pub t_ns: TimestampNs,
    pub obs: Vec<FeatureObs>,
    /// cam0 features carried over from the previous frame, and how many the previous frame had.
    pub tracked: usize,
    pub previous: usize,
}
