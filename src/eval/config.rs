//! `[eval]`: the defaults of `rpeod eval` (its options override them), and the checks of its keys.

use serde::{Deserialize, Serialize};

use super::{AlignMode, RpeUnit};

/// `[eval]`
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EvalConfig {
    /// Alignment before measuring: `none`, `se3`, `sim3` or `posyaw`.
    pub align: AlignMode,
    /// Maximum timestamp difference of an estimate/ground-truth pair, seconds.
    pub max_diff_s: f64,
    /// Added to the estimate's timestamps before association, seconds.
    pub offset_s: f64,
    /// RPE delta (in `rpe_unit`); 0 disables RPE.
    pub rpe_delta: f64,
    /// `frames` (matched poses) or `m` (distance travelled).
    pub rpe_unit: RpeUnit,
    /// With `rpe_unit = "m"`: measure the distance along the ground truth instead of the
    /// estimate (evo's `--pairs_from_reference`).
    pub rpe_pairs_from_reference: bool,
}

impl Default for EvalConfig {
    fn default() -> Self {
        EvalConfig {
            align: AlignMode::Se3,
            max_diff_s: 0.01,
            offset_s: 0.0,
            rpe_delta: 1.0,
            rpe_unit: RpeUnit::Frames,
            rpe_pairs_from_reference: false,
        }
    }
}

impl EvalConfig {
    /// The first key with a value the evaluation cannot use, and why.
    pub fn invalid(&self) -> Option<(&'static str, String)> {
        let bad = |key, msg: &str| Some((key, msg.to_string()));
        if !(self.max_diff_s.is_finite() && self.max_diff_s > 0.0) {
            return bad("eval.max_diff_s", "must be a positive number of seconds");
        }
        if !self.offset_s.is_finite() {
            return bad("eval.offset_s", "must be a finite number of seconds");
        }
        if !(self.rpe_delta.is_finite() && self.rpe_delta >= 0.0) {
            return bad("eval.rpe_delta", "must be >= 0 (0 disables RPE)");
        }
        None
    }
}
