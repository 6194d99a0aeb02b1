//! Error statistics, with the definitions evo uses (population std, numpy median).

use nalgebra::{Isometry3, UnitQuaternion};
use serde::Serialize;

/// Summary of a list of errors.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct Stats {
    pub rmse: f64,
    pub mean: f64,
    pub median: f64,
    pub std: f64,
    pub min: f64,
    pub max: f64,
}

impl Stats {
    /// Statistics of `v`; all zero for an empty list.
    pub fn of(v: &[f64]) -> Stats {
        if v.is_empty() {
            return Stats::default();
        }
        let n = v.len() as f64;
        let mean = v.iter().sum::<f64>() / n;
        let rmse = (v.iter().map(|e| e * e).sum::<f64>() / n).sqrt();
        let std = (v.iter().map(|e| (e - mean) * (e - mean)).sum::<f64>() / n).sqrt();
        let mut s = v.to_vec();
        s.sort_by(f64::total_cmp);
        let m = s.len() / 2;
        let median = if s.len() % 2 == 0 {
            0.5 * (s[m - 1] + s[m])
        } else {
            s[m]
        };
        Stats {
            rmse,
            mean,
            median,
            std,
            min: s[0],
            max: s[s.len() - 1],
        }
    }
}

/// Rotation angle in degrees, computed with atan2 so small angles keep their precision.
pub fn rotation_angle_deg(q: &UnitQuaternion<f64>) -> f64 {
    let v = q.vector().norm();
    (2.0 * v.atan2(q.w.abs())).to_degrees()
}

/// Unit of the RPE delta.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, serde::Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum RpeUnit {
    /// Delta counted in matched poses.
    Frames,
    /// Delta as travelled distance along the ground truth, metres.
    #[value(name = "m")]
    #[serde(rename = "m")]
    Meters,
}

/// Relative pose error over a fixed delta.
#[derive(Debug, Clone, Serialize)]
pub struct RpeReport {
    pub delta: f64,
    pub unit: RpeUnit,
    /// Which path picked the pairs for a delta in metres: `est` (evo's default) or `gt`.
    pub pairs_from: &'static str,
    pub pairs: usize,
    pub trans_rmse_m: f64,
    pub trans_mean_m: f64,
    pub trans_median_m: f64,
    pub trans_max_m: f64,
    pub rot_rmse_deg: f64,
    pub rot_mean_deg: f64,
    pub rot_max_deg: f64,
}

/// Index pairs as evo 1.38's `filter_pairs_by_index` / `filter_pairs_by_path` (non-overlapping,
/// `all_pairs=False`); `path` gives the poses whose travelled distance is measured.
fn rpe_pairs(path: &[Isometry3<f64>], delta: f64, unit: RpeUnit) -> Vec<(usize, usize)> {
    let ids: Vec<usize> = match unit {
        RpeUnit::Frames => {
            let step = (delta.round() as usize).max(1);
            (0..path.len()).step_by(step).collect()
        }
        RpeUnit::Meters => {
            // The first pose always starts a pair (evo >= 1.37.1; older evo dropped that segment).
            let mut ids = vec![0];
            let mut travelled = 0.0;
            for i in 1..path.len() {
                travelled += (path[i].translation.vector - path[i - 1].translation.vector).norm();
                if travelled >= delta {
                    ids.push(i);
                    travelled = 0.0;
                }
            }
            ids
        }
    };
    ids.windows(2).map(|w| (w[0], w[1])).collect()
}

/// RPE: for each pair (i, j), the error `(Q_i^-1 Q_j)^-1 (P_i^-1 P_j)` of the estimate's relative
/// motion P against the ground truth's Q. For a delta in metres the pairs are picked along the
/// estimate's path, as evo does by default, or along the ground truth's with `pairs_from_gt`
/// (evo's `--pairs_from_reference`).
pub fn rpe(
    gt: &[Isometry3<f64>],
    est: &[Isometry3<f64>],
    delta: f64,
    unit: RpeUnit,
    pairs_from_gt: bool,
) -> RpeReport {
    let pairs = rpe_pairs(if pairs_from_gt { gt } else { est }, delta, unit);
    let (mut trans, mut rot) = (
        Vec::with_capacity(pairs.len()),
        Vec::with_capacity(pairs.len()),
    );
    for &(i, j) in &pairs {
        let q = gt[i].inverse() * gt[j];
        let p = est[i].inverse() * est[j];
        let e = q.inverse() * p;
        trans.push(e.translation.vector.norm());
        rot.push(rotation_angle_deg(&e.rotation));
    }
    let t = Stats::of(&trans);
    let r = Stats::of(&rot);
    RpeReport {
        delta,
        unit,
        pairs_from: if pairs_from_gt { "gt" } else { "est" },
        pairs: pairs.len(),
        trans_rmse_m: t.rmse,
        trans_mean_m: t.mean,
        trans_median_m: t.median,
        trans_max_m: t.max,
        rot_rmse_deg: r.rmse,
        rot_mean_deg: r.mean,
        rot_max_deg: r.max,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector3;

    #[test]
    fn stats_match_numpy_definitions() {
        let s = Stats::of(&[3.0, 1.0, 4.0, 2.0]);
        assert_eq!(s.median, 2.5);
        assert_eq!(s.mean, 2.5);
        assert!((s.rmse - (30.0f64 / 4.0).sqrt()).abs() < 1e-15);
        assert!((s.std - 1.25f64.sqrt()).abs() < 1e-15);
        assert_eq!((s.min, s.max), (1.0, 4.0));
        assert_eq!(Stats::of(&[5.0, 1.0, 3.0]).median, 3.0);
    }

    #[test]
    fn small_angles_keep_precision() {
        let q = UnitQuaternion::from_axis_angle(&Vector3::x_axis(), 1e-9);
        assert!((rotation_angle_deg(&q) - 1e-9f64.to_degrees()).abs() < 1e-20);
        let q = UnitQuaternion::from_axis_angle(&Vector3::y_axis(), 3.0);
        assert!((rotation_angle_deg(&q) - 3.0f64.to_degrees()).abs() < 1e-10);
    }

    #[test]
    fn rpe_of_a_drifting_estimate() {
        // Ground truth moves 1 m per frame along x; the estimate moves 1.1 m: 0.1 m error per frame.
        let gt: Vec<_> = (0..11)
            .map(|i| Isometry3::translation(i as f64, 0.0, 0.0))
            .collect();
        let est: Vec<_> = (0..11)
            .map(|i| Isometry3::translation(1.1 * i as f64, 0.0, 0.0))
            .collect();
        let r = rpe(&gt, &est, 2.0, RpeUnit::Frames, false);
        assert_eq!(r.pairs, 5);
        assert!((r.trans_rmse_m - 0.2).abs() < 1e-12);
        // Along the ground truth, marks at 0, 3, 6, 9 m: three pairs of 3 m each, 0.3 m error.
        let r = rpe(&gt, &est, 3.0, RpeUnit::Meters, true);
        assert_eq!(r.pairs, 3);
        assert!((r.trans_mean_m - 0.3).abs() < 1e-12);
        assert_eq!(r.rot_max_deg, 0.0);
        // Along the estimate (1.1 m per frame), marks at frames 0, 3, 6, 9 as well.
        let r = rpe(&gt, &est, 3.0, RpeUnit::Meters, false);
        assert_eq!(r.pairs, 3);
        let r = rpe(&gt, &est, 3.2, RpeUnit::Meters, false);
        // 3.3 m >= 3.2 at frame 3 for the estimate; the ground truth would need frame 4.
        assert_eq!(r.pairs, 3);
        assert!((r.trans_mean_m - 0.3).abs() < 1e-12);
        let r = rpe(&gt, &est, 3.2, RpeUnit::Meters, true);
        assert_eq!(r.pairs, 2);
        assert!((r.trans_mean_m - 0.4).abs() < 1e-12);
    }
}
