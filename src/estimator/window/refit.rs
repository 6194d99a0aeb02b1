//! The newest frame's pose refitted to its own observations alone: whether they agree on a
//! pose the window does not have. A window that follows a wrong IMU (or a wrong state) drops,
//! at its outlier gate, the observations that disagree with it; those still agree with each
//! other, on the true pose. A scene whose tracks are often wrong (repeated textures) loses as
//! many observations with a good state, but its outliers agree on nothing: the refit keeps no
//! more than the window did. The health check (`health`) reads the difference.

use nalgebra::{Matrix3, Matrix6, Vector2, Vector3, Vector6};

use crate::estimator::reprojection::CameraExtrinsics;
use crate::geometry::so3;

/// One observation of the newest frame: the landmark's world position (from its anchor in
/// the window), the normalised image point, and the camera (0 or 1).
#[derive(Debug, Clone, Copy)]
pub(super) struct RefitPoint {
    pub(super) p_w: Vector3<f64>,
    pub(super) xy: Vector2<f64>,
    pub(super) cam: u8,
}

/// Gauss-Newton iterations of the refit: it starts at the window's pose, which a divergence
/// caught within a second has moved by centimetres, a few pixels of parallax.
const REFIT_ITERATIONS: usize = 6;

/// The residual (on the residual's `scale`) of `p` seen from body pose `(r_wb, p_wb)`.
fn residual(
    p: &RefitPoint,
    r_wb: &Matrix3<f64>,
    p_wb: &Vector3<f64>,
    cams: &[CameraExtrinsics; 2],
    scale: f64,
) -> Option<Vector2<f64>> {
    let cam = &cams[usize::from(p.cam.min(1))];
    let p_c = cam.r_c_b * (r_wb.transpose() * (p.p_w - p_wb) - cam.t_b_c);
    if p_c.z < 1e-3 {
        return None;
    }
    let r = scale * Vector2::new(p_c.x / p_c.z - p.xy.x, p_c.y / p_c.z - p.xy.y);
    r.iter().all(|v| v.is_finite()).then_some(r)
}

/// How many of `points` are within `gate` (on the residual's `scale`) of the pose that best
/// explains them, refitted from `(r_wb, p_wb)` by Gauss-Newton under a Huber loss at a third
/// of the gate (numeric Jacobians of the body pose: rotation on the right, position in the
/// world). No allocation.
pub(super) fn refit_inliers(
    points: &[RefitPoint],
    r_wb: &Matrix3<f64>,
    p_wb: &Vector3<f64>,
    cams: &[CameraExtrinsics; 2],
    scale: f64,
    gate: f64,
) -> usize {
    let (mut r_wb, mut p_wb) = (*r_wb, *p_wb);
    let huber = gate / 3.0;
    let h = 1e-6;
    for _ in 0..REFIT_ITERATIONS {
        let mut a = Matrix6::<f64>::zeros();
        let mut b = Vector6::<f64>::zeros();
        let mut used = 0;
        for p in points {
            let Some(r0) = residual(p, &r_wb, &p_wb, cams, scale) else {
                continue;
            };
            let mut jac = nalgebra::Matrix2x6::<f64>::zeros();
            let mut ok = true;
            for k in 0..6 {
                let mut d = Vector3::zeros();
                d[k % 3] = h;
                let rk = if k < 3 {
                    residual(
                        p,
                        &(r_wb * so3::exp(&d).to_rotation_matrix().into_inner()),
                        &p_wb,
                        cams,
                        scale,
                    )
                } else {
                    residual(p, &r_wb, &(p_wb + d), cams, scale)
                };
                match rk {
                    Some(rk) => jac.set_column(k, &((rk - r0) / h)),
                    None => ok = false,
                }
            }
            if !ok {
                continue;
            }
            let n = r0.norm();
            let w = if n <= huber { 1.0 } else { huber / n };
            a += w * jac.transpose() * jac;
            b += w * jac.transpose() * r0;
            used += 1;
        }
        if used < 6 {
            break;
        }
        let Some(chol) = (a + Matrix6::identity() * 1e-9).cholesky() else {
            break;
        };
        let d = -chol.solve(&b);
        if !d.iter().all(|v| v.is_finite()) {
            break;
        }
        r_wb *= so3::exp(&Vector3::new(d[0], d[1], d[2]))
            .to_rotation_matrix()
            .into_inner();
        p_wb += Vector3::new(d[3], d[4], d[5]);
        if d.norm() < 1e-9 {
            break;
        }
    }
    points
        .iter()
        .filter(|p| residual(p, &r_wb, &p_wb, cams, scale).is_some_and(|r| r.norm() <= gate))
        .count()
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Isometry3;

    fn cams() -> [CameraExtrinsics; 2] {
        // A forward camera (optical z along body x) and its stereo partner 11 cm to the side.
        let r = nalgebra::UnitQuaternion::from_rotation_matrix(
            &nalgebra::Rotation3::from_matrix_unchecked(Matrix3::new(
                0.0, 0.0, 1.0, -1.0, 0.0, 0.0, 0.0, -1.0, 0.0,
            )),
        );
        let c0 = Isometry3::from_parts(Vector3::zeros().into(), r);
        let c1 = Isometry3::from_parts(Vector3::new(0.0, -0.11, 0.0).into(), r);
        [CameraExtrinsics::new(&c0), CameraExtrinsics::new(&c1)]
    }

    /// Points 2-6 m ahead, seen from the true pose; `wrong` of them replaced by a wrong image
    /// point (a repeated texture's next period).
    fn scene(n: usize, wrong: usize, cams: &[CameraExtrinsics; 2]) -> Vec<RefitPoint> {
        let (r, p) = (Matrix3::identity(), Vector3::zeros());
        (0..n)
            .map(|k| {
                let p_w = Vector3::new(
                    2.0 + (k * 7 % 11) as f64 * 0.4,
                    (k % 9) as f64 * 0.3 - 1.2,
                    (k % 5) as f64 * 0.3 - 0.6,
                );
                let cam = (k % 2) as u8;
                let c = &cams[cam as usize];
                let p_c = c.r_c_b * (r.transpose() * (p_w - p) - c.t_b_c);
                let mut xy = Vector2::new(p_c.x / p_c.z, p_c.y / p_c.z);
                if k < wrong {
                    xy.x += 0.02 + 0.01 * (k % 3) as f64; // 9-18 px
                }
                RefitPoint { p_w, xy, cam }
            })
            .collect()
    }

    #[test]
    fn a_wrong_pose_is_refitted_and_wrong_tracks_are_not_explained() {
        let cams = cams();
        let (scale, gate) = (458.0, 3.0);
        let truth = (Matrix3::identity(), Vector3::zeros());
        // 10 cm and 0.5 deg off: most observations fail the gate there, all pass once refitted.
        let pts = scene(80, 0, &cams);
        let off_r = so3::exp(&Vector3::new(0.0, 0.0, 0.5f64.to_radians()))
            .to_rotation_matrix()
            .into_inner();
        let off_p = Vector3::new(0.0, 0.1, 0.02);
        let at_window = pts
            .iter()
            .filter(|p| residual(p, &off_r, &off_p, &cams, scale).is_some_and(|r| r.norm() <= gate))
            .count();
        assert!(at_window < 40, "{at_window}");
        assert_eq!(refit_inliers(&pts, &off_r, &off_p, &cams, scale, gate), 80);
        // Half the tracks wrong, the pose right: the refit keeps the same half.
        let pts = scene(80, 40, &cams);
        let kept = refit_inliers(&pts, &truth.0, &truth.1, &cams, scale, gate);
        assert_eq!(kept, 40);
    }
}
