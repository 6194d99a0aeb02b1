//! Trajectory alignment: Umeyama's least-squares similarity (evo's `umeyama_alignment`) and the
//! 4-DoF position + yaw alignment of rpg_trajectory_evaluation (`align_posyaw`), the right one for
//! VIO, whose yaw and position are unobservable but whose roll and pitch are not.

use nalgebra::{Isometry3, Matrix3, Rotation3, UnitQuaternion, Vector3};
use serde::Serialize;

use super::EvalError;

/// Which alignment to apply to the estimate before measuring.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, serde::Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum AlignMode {
    /// No alignment: both trajectories are taken in one world frame.
    None,
    /// Rotation + translation (Umeyama without scale).
    Se3,
    /// Rotation + translation + scale (Umeyama), for monocular estimates.
    Sim3,
    /// Yaw + translation only (4-DoF), keeping the gravity direction.
    Posyaw,
}

impl std::fmt::Display for AlignMode {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            AlignMode::None => "none",
            AlignMode::Se3 => "se3",
            AlignMode::Sim3 => "sim3",
            AlignMode::Posyaw => "posyaw",
        })
    }
}

/// A similarity `x -> s R x + t` taking estimate coordinates into the ground-truth frame.
#[derive(Debug, Clone, Copy)]
pub struct Alignment {
    pub rotation: UnitQuaternion<f64>,
    pub translation: Vector3<f64>,
    pub scale: f64,
}

impl Alignment {
    pub fn identity() -> Self {
        Alignment {
            rotation: UnitQuaternion::identity(),
            translation: Vector3::zeros(),
            scale: 1.0,
        }
    }

    /// Estimates the alignment of `est` onto `gt` (matched pairs, same order) from positions only.
    pub fn estimate(
        mode: AlignMode,
        gt: &[Isometry3<f64>],
        est: &[Isometry3<f64>],
    ) -> Result<Self, EvalError> {
        let needed = match mode {
            AlignMode::None => 1,
            AlignMode::Posyaw => 2,
            AlignMode::Se3 | AlignMode::Sim3 => 3,
        };
        if gt.len() < needed {
            return Err(EvalError::TooFewPairs {
                mode,
                needed,
                got: gt.len(),
            });
        }
        let y: Vec<Vector3<f64>> = gt.iter().map(|p| p.translation.vector).collect();
        let x: Vec<Vector3<f64>> = est.iter().map(|p| p.translation.vector).collect();
        match mode {
            AlignMode::None => Ok(Self::identity()),
            AlignMode::Se3 => umeyama(&x, &y, false).ok_or(EvalError::Degenerate(mode)),
            AlignMode::Sim3 => umeyama(&x, &y, true).ok_or(EvalError::Degenerate(mode)),
            AlignMode::Posyaw => Ok(posyaw(&x, &y)),
        }
    }

    /// Applies the alignment to a pose of the estimate (scale acts on its position only).
    pub fn apply(&self, p: &Isometry3<f64>) -> Isometry3<f64> {
        let t = self.scale * (self.rotation * p.translation.vector) + self.translation;
        Isometry3::from_parts(t.into(), self.rotation * p.rotation)
    }
}

fn mean(v: &[Vector3<f64>]) -> Vector3<f64> {
    v.iter().sum::<Vector3<f64>>() / v.len() as f64
}

/// Umeyama (1991): least-squares `y ~ s R x + t`. Follows evo's arithmetic; returns `None` when the
/// cross-covariance has rank below 2 (as evo raises).
pub fn umeyama(x: &[Vector3<f64>], y: &[Vector3<f64>], with_scale: bool) -> Option<Alignment> {
    let n = x.len() as f64;
    let mx = mean(x);
    let my = mean(y);
    let sigma_x = x.iter().map(|p| (p - mx).norm_squared()).sum::<f64>() / n;
    let mut cov = Matrix3::zeros();
    for (px, py) in x.iter().zip(y) {
        cov += (py - my) * (px - mx).transpose();
    }
    cov /= n;
    let svd = cov.svd(true, true);
    let (u, v_t) = (svd.u?, svd.v_t?);
    let d = svd.singular_values;
    if d.iter().filter(|&&s| s > f64::EPSILON).count() < 2 {
        return None;
    }
    let mut s = Matrix3::identity();
    if u.determinant() * v_t.determinant() < 0.0 {
        s[(2, 2)] = -1.0;
    }
    let r = u * s * v_t;
    let scale = if with_scale {
        (Matrix3::from_diagonal(&d) * s).trace() / sigma_x
    } else {
        1.0
    };
    let rotation = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r));
    let translation = my - scale * (r * mx);
    Some(Alignment {
        rotation,
        translation,
        scale,
    })
}

/// rpg_trajectory_evaluation's 4-DoF alignment with all frames: the yaw `theta` maximising
/// `trace(Rz(theta) C)` for `C = sum (x - mx)(y - my)^T`, then `t = my - Rz mx`.
pub fn posyaw(x: &[Vector3<f64>], y: &[Vector3<f64>]) -> Alignment {
    let mx = mean(x);
    let my = mean(y);
    let mut c = Matrix3::zeros();
    for (px, py) in x.iter().zip(y) {
        c += (px - mx) * (py - my).transpose();
    }
    let a = c[(0, 1)] - c[(1, 0)];
    let b = c[(0, 0)] + c[(1, 1)];
    let theta = std::f64::consts::FRAC_PI_2 - b.atan2(a);
    let rotation = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), theta);
    let translation = my - rotation * mx;
    Alignment {
        rotation,
        translation,
        scale: 1.0,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cloud() -> Vec<Vector3<f64>> {
        (0..40)
            .map(|i| {
                let t = i as f64 * 0.37;
                Vector3::new(
                    t.sin() * 3.0,
                    (0.7 * t).cos() * 2.0,
                    0.1 * t + (1.3 * t).sin(),
                )
            })
            .collect()
    }

    #[test]
    fn umeyama_recovers_a_similarity() {
        let x = cloud();
        let r = UnitQuaternion::from_euler_angles(0.3, -0.2, 1.9);
        let t = Vector3::new(1.0, -2.0, 0.5);
        let y: Vec<_> = x.iter().map(|p| 1.7 * (r * p) + t).collect();
        let a = umeyama(&x, &y, true).unwrap();
        assert!((a.scale - 1.7).abs() < 1e-12);
        assert!(a.rotation.angle_to(&r) < 1e-12);
        assert!((a.translation - t).norm() < 1e-12);
        let a = umeyama(&x, &y, false).unwrap();
        assert_eq!(a.scale, 1.0);
        assert!(a.rotation.angle_to(&r) < 1e-12);
    }

    #[test]
    fn umeyama_rejects_collinear_points() {
        let x: Vec<_> = (0..10).map(|i| Vector3::new(i as f64, 0.0, 0.0)).collect();
        assert!(umeyama(&x, &x, false).is_none());
    }

    #[test]
    fn posyaw_recovers_yaw_and_translation_only() {
        let x = cloud();
        let r = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), -2.4);
        let t = Vector3::new(0.2, 0.3, -1.0);
        let y: Vec<_> = x.iter().map(|p| r * p + t).collect();
        let a = posyaw(&x, &y);
        assert!(a.rotation.angle_to(&r) < 1e-12);
        assert!((a.translation - t).norm() < 1e-12);
        // With roll in the true transform, posyaw still returns a pure yaw.
        let r2 = UnitQuaternion::from_euler_angles(0.2, 0.0, 0.5);
        let y2: Vec<_> = x.iter().map(|p| r2 * p).collect();
        let a2 = posyaw(&x, &y2);
        let axis = a2.rotation.axis().unwrap();
        assert!((axis.z.abs() - 1.0).abs() < 1e-12);
    }
}
