//! Whether the estimator's reported position uncertainty matches its errors. The variances are
//! what PX4 receives in ODOMETRY's covariance and weighs the vision fusion by, so an
//! overconfident estimator makes EKF2 trust drift it cannot see.
//!
//! Position and yaw are unobservable to visual-inertial odometry. The estimator fixes them at its
//! first frame (the gauge), so the ground truth is moved onto the first estimate's position and
//! yaw, and nothing else is aligned: both worlds are gravity-aligned, and what drifts after the
//! first frame is error the variances must cover. The statistic is the NEES with the diagonal
//! variances the estimator exports, `sum_i e_i^2 / var_i`. For a consistent estimator its mean is
//! 3; a larger mean is overconfidence.

use nalgebra::{Isometry3, Rotation3, Vector3};
use serde::Serialize;

use super::associate::associate;
use crate::dataset::Trajectory;
use crate::types::TimestampNs;

/// One optimised estimate: its stamp, `T_w_b` and world-frame position variances (m^2).
pub type EstimateWithVariance = (TimestampNs, Isometry3<f64>, Vector3<f64>);

#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct PositionConsistency {
    /// Estimates paired with the ground truth (within 10 ms) with finite, positive variances.
    pub frames: usize,
    pub nees_mean: f64,
    pub nees_median: f64,
    /// Fraction of per-axis errors within three standard deviations (0.997 if consistent).
    pub within_3_sigma: f64,
}

/// The yaw-and-position transform taking `gt` onto `est` at one instant: the z-rotation closest
/// to `R_est R_gt^T`, then the translation that makes the positions coincide.
fn gauge(gt: &Isometry3<f64>, est: &Isometry3<f64>) -> (Rotation3<f64>, Vector3<f64>) {
    let d = (est.rotation * gt.rotation.inverse()).to_rotation_matrix();
    let m = d.matrix();
    let yaw = (m[(1, 0)] - m[(0, 1)]).atan2(m[(0, 0)] + m[(1, 1)]);
    let rz = Rotation3::from_axis_angle(&Vector3::z_axis(), yaw);
    let t = est.translation.vector - rz * gt.translation.vector;
    (rz, t)
}

/// `None` when no estimate pairs with the ground truth.
pub fn position_consistency(
    gt: &Trajectory,
    est: &[EstimateWithVariance],
) -> Option<PositionConsistency> {
    let stamps: Vec<TimestampNs> = est.iter().map(|e| e.0).collect();
    let pairs = associate(&gt.stamps_ns, &stamps, 10_000_000, 0);
    let &(g0, e0) = pairs.first()?;
    let (rz, t) = gauge(&gt.poses[g0], &est[e0].1);
    let mut nees = Vec::with_capacity(pairs.len());
    let (mut axes, mut inside) = (0usize, 0usize);
    for &(g, e) in &pairs {
        let var = est[e].2;
        if !var.iter().all(|v| v.is_finite() && *v > 0.0) {
            continue;
        }
        let err = est[e].1.translation.vector - (rz * gt.poses[g].translation.vector + t);
        let z2 = err.component_mul(&err).component_div(&var);
        nees.push(z2.sum());
        axes += 3;
        inside += z2.iter().filter(|&&z| z <= 9.0).count();
    }
    if nees.is_empty() {
        return None;
    }
    let mean = nees.iter().sum::<f64>() / nees.len() as f64;
    nees.sort_by(f64::total_cmp);
    Some(PositionConsistency {
        frames: nees.len(),
        nees_mean: mean,
        nees_median: nees[nees.len() / 2],
        within_3_sigma: inside as f64 / axes as f64,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Translation3, UnitQuaternion};
    use rand::SeedableRng;
    use rand_distr::{Distribution, Normal};

    /// A ground truth, and estimates in a world yawed and shifted from it whose errors are
    /// drawn with standard deviations `true_sigma` while `sigma` is reported.
    fn case(true_sigma: f64, sigma: f64) -> PositionConsistency {
        let mut gt = Trajectory::default();
        let mut est = Vec::new();
        let world = Isometry3::from_parts(
            Translation3::new(3.0, -1.0, 0.5),
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), 0.7),
        );
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let noise = Normal::new(0.0, true_sigma).unwrap();
        for k in 0..2000 {
            let t = k as TimestampNs * 50_000_000;
            let s = k as f64 * 0.05;
            let pose = Isometry3::from_parts(
                Translation3::new(s.sin(), 0.3 * s, (0.5 * s).cos()),
                UnitQuaternion::from_euler_angles(0.1 * s.sin(), 0.05, 0.2 * s),
            );
            gt.push(t, pose);
            let mut e = world * pose;
            if k > 0 {
                e.translation.vector += Vector3::from_fn(|_, _| noise.sample(&mut rng));
            }
            est.push((t, e, Vector3::repeat(sigma * sigma)));
        }
        position_consistency(&gt, &est).unwrap()
    }

    #[test]
    fn consistent_errors_give_three() {
        let c = case(0.02, 0.02);
        assert_eq!(c.frames, 2000);
        assert!((c.nees_mean - 3.0).abs() < 0.2, "{c:?}");
        assert!((c.within_3_sigma - 0.997).abs() < 0.003, "{c:?}");
    }

    #[test]
    fn overconfidence_shows() {
        // Reporting half the true sigma: four times the NEES.
        let c = case(0.02, 0.01);
        assert!((c.nees_mean - 12.0).abs() < 0.8, "{c:?}");
        assert!(c.within_3_sigma < 0.9, "{c:?}");
    }
}
