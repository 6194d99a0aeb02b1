//! `[target]`: detection, localisation and tracking of the target, and the checks of its keys.

use std::path::PathBuf;

use serde::{Deserialize, Serialize};

/// `[target]`: detection, localisation and tracking of the target.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TargetConfig {
    /// YOLOv5 ONNX model; empty = no detector (odometry only).
    pub model: PathBuf,
    /// Class index followed (0 = COCO person).
    pub class: usize,
    /// Lowest detection score used.
    pub min_score: f32,
    /// Detector worker threads (0: all cores).
    pub detector_threads: usize,
    /// Side of the central box region whose valid depth pixels give the range, as a fraction of
    /// the box (0 < f <= 1).
    pub depth_window: f64,
    /// Depth pixels outside [min_depth_m, max_depth_m] are invalid, m.
    pub min_depth_m: f64,
    pub max_depth_m: f64,
    /// Standard deviation of one localised position, m.
    pub measurement_sigma_m: f64,
    /// White acceleration noise of the constant-velocity model, m/s^2 (per sqrt(s)).
    pub accel_noise: f64,
    /// Measurements farther than this many standard deviations (Mahalanobis) are rejected.
    pub gate_sigma: f64,
    /// The track is lost when not updated for this long, s.
    pub lost_after_s: f64,
}

impl Default for TargetConfig {
    fn default() -> Self {
        TargetConfig {
            model: PathBuf::new(),
            class: 0,
            min_score: 0.4,
            detector_threads: 0,
            depth_window: 0.3,
            min_depth_m: 0.2,
            max_depth_m: 30.0,
            measurement_sigma_m: 0.2,
            accel_noise: 1.0,
            gate_sigma: 4.0,
            lost_after_s: 1.5,
        }
    }
}

impl TargetConfig {
    /// The first key with a value localisation or tracking cannot work with, and why.
    pub fn invalid(&self) -> Option<(&'static str, String)> {
        let bad = |key, msg: &str| Some((key, msg.to_string()));
        let pos = |x: f64| x.is_finite() && x > 0.0;
        if !(0.0..=1.0).contains(&self.min_score) {
            return bad("target.min_score", "must be within [0, 1]");
        }
        if !(self.depth_window > 0.0 && self.depth_window <= 1.0) {
            return bad("target.depth_window", "must be in (0, 1]");
        }
        let (lo, hi) = (self.min_depth_m, self.max_depth_m);
        if !(lo >= 0.0 && pos(hi) && lo < hi) {
            return bad(
                "target.min_depth_m",
                "must be >= 0 and below target.max_depth_m",
            );
        }
        if !pos(self.measurement_sigma_m) {
            return bad(
                "target.measurement_sigma_m",
                "must be a positive distance in m",
            );
        }
        if !pos(self.accel_noise) {
            return bad("target.accel_noise", "must be positive");
        }
        if !pos(self.gate_sigma) {
            return bad("target.gate_sigma", "must be positive");
        }
        if !pos(self.lost_after_s) {
            return bad(
                "target.lost_after_s",
                "must be a positive number of seconds",
            );
        }
        None
    }
}
