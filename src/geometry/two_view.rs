//! Structure from motion up to scale, for the monocular initialisation: the essential matrix
//! (eight-point in RANSAC) and the relative pose it holds, multi-view triangulation, and a
//! pose-only refinement (the "PnP" of a frame whose points are known, started from its
//! neighbour's pose as VINS-Mono does).
//!
//! Everything works on undistorted normalised coordinates `(x/z, y/z)` of the camera optical
//! frame, and poses are `T_c_w` (world into camera): `X_c = R X_w + t`.

use nalgebra::{
    Isometry3, Matrix2x3, Matrix3, Matrix4, Matrix6, SMatrix, SymmetricEigen, Translation3,
    UnitQuaternion, Vector2, Vector3, Vector6,
};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::epipolar::{self, eight_point_svd};
use super::so3;

/// Linear eight-point estimate of `E` (`x2^T E x1 = 0`) from normalised correspondences,
/// projected onto the essential manifold (singular values `(1, 1, 0)`).
fn eight_point<'a>(
    pairs: impl Iterator<Item = (&'a Vector2<f64>, &'a Vector2<f64>)>,
) -> Option<Matrix3<f64>> {
    let (u, _, v_t) = eight_point_svd(pairs.map(|(a, b)| ((a.x, a.y), (b.x, b.y))))?;
    Some(u * Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, 0.0)) * v_t)
}

/// Squared Sampson distance of a correspondence under `E` (normalised units).
pub fn sampson_sq(e: &Matrix3<f64>, a: &Vector2<f64>, b: &Vector2<f64>) -> f64 {
    epipolar::sampson_sq(e, (a.x, a.y), (b.x, b.y))
}

/// RANSAC over eight-point samples, refit on the inliers. `threshold` is the Sampson distance in
/// normalised units (pixels / focal). Returns `E` and the inlier mask, or `None` with fewer than
/// eight points or no model. Seeded, so runs repeat.
pub fn essential_ransac(
    p1: &[Vector2<f64>],
    p2: &[Vector2<f64>],
    threshold: f64,
    iterations: usize,
    seed: u64,
) -> Option<(Matrix3<f64>, Vec<bool>)> {
    let n = p1.len();
    if n < 8 || p2.len() != n {
        return None;
    }
    let thr = threshold * threshold;
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut idx = [0usize; 8];
    let (mut best_count, mut best) = (0usize, None);
    for _ in 0..iterations {
        for k in 0..8 {
            loop {
                let i = rng.random_range(0..n);
                if !idx[..k].contains(&i) {
                    idx[k] = i;
                    break;
                }
            }
        }
        let Some(e) = eight_point(idx.iter().map(|&i| (&p1[i], &p2[i]))) else {
            continue;
        };
        let count = (0..n)
            .filter(|&i| sampson_sq(&e, &p1[i], &p2[i]) < thr)
            .count();
        if count > best_count {
            (best_count, best) = (count, Some(e));
        }
    }
    let e = best?;
    let mask: Vec<bool> = (0..n)
        .map(|i| sampson_sq(&e, &p1[i], &p2[i]) < thr)
        .collect();
    let e = eight_point(
        p1.iter()
            .zip(p2)
            .zip(&mask)
            .filter(|(_, m)| **m)
            .map(|(p, _)| p),
    )
    .unwrap_or(e);
    let mask = (0..n)
        .map(|i| sampson_sq(&e, &p1[i], &p2[i]) < thr)
        .collect();
    Some((e, mask))
}

/// The relative pose `T_c2_c1` (translation of unit norm) in `E` that puts the most inlier
/// points in front of both cameras, and how many it puts there.
pub fn recover_pose(
    e: &Matrix3<f64>,
    p1: &[Vector2<f64>],
    p2: &[Vector2<f64>],
    mask: &[bool],
) -> Option<(Isometry3<f64>, usize)> {
    let svd = e.svd(true, true);
    let (mut u, mut v_t) = (svd.u?, svd.v_t?);
    // The smallest singular value's vectors; nalgebra does not promise an order.
    let k = svd.singular_values.imin();
    if u.determinant() < 0.0 {
        u = -u;
    }
    if v_t.determinant() < 0.0 {
        v_t = -v_t;
    }
    let w = Matrix3::new(0.0, -1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0);
    // With a permuted SVD, move the null column to the third slot first.
    let perm = match k {
        0 => Matrix3::new(0.0, 0.0, 1.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0),
        1 => Matrix3::new(0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 1.0, 0.0, 0.0),
        _ => Matrix3::identity(),
    };
    let (u, v_t) = (u * perm, perm.transpose() * v_t);
    let t = u.column(2).into_owned();
    let mut best: Option<(Isometry3<f64>, usize)> = None;
    for r in [u * w * v_t, u * w.transpose() * v_t] {
        let rot = UnitQuaternion::from_matrix(&r);
        for sign in [1.0, -1.0] {
            let pose = Isometry3::from_parts(Translation3::from(t * sign), rot);
            let id = Isometry3::identity();
            let count = (0..p1.len())
                .filter(|&i| mask[i])
                .filter(|&i| {
                    triangulate(&[id, pose], &[p1[i], p2[i]])
                        .is_some_and(|x| x.z > 0.0 && (pose * nalgebra::Point3::from(x)).z > 0.0)
                })
                .count();
            if best.as_ref().is_none_or(|b| count > b.1) {
                best = Some((pose, count));
            }
        }
    }
    best
}

/// Linear (DLT) triangulation of one point seen at `obs[k]` from camera `poses[k]` (`T_c_w`):
/// the null vector of the stacked `x P3 - P1`, `y P3 - P2` rows. `None` for fewer than two
/// views, a point at infinity, or a non-finite result.
pub fn triangulate(poses: &[Isometry3<f64>], obs: &[Vector2<f64>]) -> Option<Vector3<f64>> {
    if poses.len() < 2 || poses.len() != obs.len() {
        return None;
    }
    let mut ata = Matrix4::zeros();
    for (t, x) in poses.iter().zip(obs) {
        let p = t.to_homogeneous();
        for row in [p.row(0) - x.x * p.row(2), p.row(1) - x.y * p.row(2)] {
            ata += row.transpose() * row;
        }
    }
    let eig = SymmetricEigen::new(ata);
    let k = eig.eigenvalues.imin();
    let h = eig.eigenvectors.column(k);
    if h[3].abs() < 1e-12 {
        return None;
    }
    let x = Vector3::new(h[0], h[1], h[2]) / h[3];
    x.iter().all(|v| v.is_finite()).then_some(x)
}

/// Residual `pi(X_c) - x` of one observation and its Jacobian with respect to the pose
/// perturbation `[dtheta, dt]` applied on the left: `X_c = Exp(dtheta) (R X + t) + dt`.
/// `None` when the point is not in front of the camera.
pub fn reprojection_jacobian(
    pose: &Isometry3<f64>,
    point: &Vector3<f64>,
    obs: &Vector2<f64>,
) -> Option<(Vector2<f64>, SMatrix<f64, 2, 6>)> {
    let pc = pose.rotation * point + pose.translation.vector;
    if pc.z <= 1e-6 {
        return None;
    }
    let iz = 1.0 / pc.z;
    let r = Vector2::new(pc.x * iz, pc.y * iz) - obs;
    let dpi = Matrix2x3::new(iz, 0.0, -pc.x * iz * iz, 0.0, iz, -pc.y * iz * iz);
    let mut j = SMatrix::<f64, 2, 6>::zeros();
    j.fixed_view_mut::<2, 3>(0, 0)
        .copy_from(&(dpi * -so3::skew(&pc)));
    j.fixed_view_mut::<2, 3>(0, 3).copy_from(&dpi);
    Some((r, j))
}

/// Applies the left perturbation `[dtheta, dt]` of [`reprojection_jacobian`] to `T_c_w`.
pub fn perturb(pose: &Isometry3<f64>, d: &Vector6<f64>) -> Isometry3<f64> {
    let dr = so3::exp(&d.fixed_rows::<3>(0).into_owned());
    Isometry3::from_parts(
        Translation3::from(dr * pose.translation.vector + d.fixed_rows::<3>(3)),
        dr * pose.rotation,
    )
}

/// Refines `T_c_w` against known points by Gauss-Newton with a Huber loss (`huber` in normalised
/// units). Returns the pose and the RMS residual (normalised units) of the points in front, or
/// `None` with fewer than six usable points or a singular system.
pub fn refine_pose(
    init: &Isometry3<f64>,
    points: &[Vector3<f64>],
    obs: &[Vector2<f64>],
    huber: f64,
    iterations: usize,
) -> Option<(Isometry3<f64>, f64)> {
    let mut pose = *init;
    let mut rms = f64::INFINITY;
    for _ in 0..iterations {
        let (mut h, mut g) = (Matrix6::zeros(), Vector6::zeros());
        let (mut sq, mut n) = (0.0, 0usize);
        for (x, o) in points.iter().zip(obs) {
            let Some((r, j)) = reprojection_jacobian(&pose, x, o) else {
                continue;
            };
            let e = r.norm();
            let w = if e <= huber { 1.0 } else { huber / e };
            h += w * j.transpose() * j;
            g += w * j.transpose() * r;
            sq += e * e;
            n += 1;
        }
        if n < 6 {
            return None;
        }
        rms = (sq / n as f64).sqrt();
        let d = h.cholesky()?.solve(&-g);
        pose = perturb(&pose, &d);
        if d.norm() < 1e-10 {
            break;
        }
    }
    rms.is_finite().then_some((pose, rms))
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Point3;

    fn scene(n: usize, seed: u64) -> Vec<Vector3<f64>> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        (0..n)
            .map(|_| {
                Vector3::new(
                    rng.random_range(-2.0..2.0),
                    rng.random_range(-1.5..1.5),
                    rng.random_range(3.0..8.0),
                )
            })
            .collect()
    }

    fn project(t: &Isometry3<f64>, x: &Vector3<f64>) -> Vector2<f64> {
        let p = t * Point3::from(*x);
        Vector2::new(p.x / p.z, p.y / p.z)
    }

    #[test]
    fn essential_recovers_the_relative_pose_despite_outliers() {
        let pts = scene(150, 1);
        let t21 = Isometry3::new(
            Vector3::new(0.4, -0.1, 0.15),
            Vector3::new(0.03, -0.08, 0.02),
        );
        let p1: Vec<_> = pts
            .iter()
            .map(|x| project(&Isometry3::identity(), x))
            .collect();
        let mut p2: Vec<_> = pts.iter().map(|x| project(&t21, x)).collect();
        for p in p2.iter_mut().step_by(10) {
            *p += Vector2::new(0.05, -0.03);
        }
        let (e, mask) = essential_ransac(&p1, &p2, 1.0 / 460.0, 200, 7).unwrap();
        assert_eq!(mask.iter().filter(|m| !**m).count(), 15);
        let (pose, front) = recover_pose(&e, &p1, &p2, &mask).unwrap();
        assert_eq!(front, 135);
        assert!(pose.rotation.angle_to(&t21.rotation) < 1e-6);
        let dir = t21.translation.vector.normalize();
        assert!((pose.translation.vector - dir).norm() < 1e-6);
    }

    #[test]
    fn triangulates_and_refuses_one_view() {
        let x = Vector3::new(0.3, -0.2, 5.0);
        let poses = [
            Isometry3::identity(),
            Isometry3::translation(-0.3, 0.0, 0.0),
            Isometry3::new(Vector3::new(0.1, 0.2, -0.1), Vector3::new(0.0, 0.1, 0.0)),
        ];
        let obs: Vec<_> = poses.iter().map(|t| project(t, &x)).collect();
        assert!((triangulate(&poses, &obs).unwrap() - x).norm() < 1e-9);
        assert!(triangulate(&poses[..1], &obs[..1]).is_none());
    }

    #[test]
    fn reprojection_jacobian_matches_finite_differences() {
        let pose = Isometry3::new(Vector3::new(0.1, -0.2, 0.3), Vector3::new(0.2, 0.1, -0.3));
        let x = Vector3::new(0.5, 0.4, 4.0);
        let o = Vector2::new(0.01, -0.02);
        let (r0, j) = reprojection_jacobian(&pose, &x, &o).unwrap();
        let h = 1e-6;
        for k in 0..6 {
            let mut d = Vector6::zeros();
            d[k] = h;
            let (rp, _) = reprojection_jacobian(&perturb(&pose, &d), &x, &o).unwrap();
            let (rm, _) = reprojection_jacobian(&perturb(&pose, &-d), &x, &o).unwrap();
            let fd = (rp - rm) / (2.0 * h);
            assert!(
                (fd - j.column(k)).norm() < 1e-7,
                "column {k}: {fd} vs {}",
                j.column(k)
            );
            assert!((r0 - (rp + rm) * 0.5).norm() < 1e-9);
        }
    }

    #[test]
    fn refines_a_perturbed_pose() {
        let pts = scene(60, 2);
        let truth = Isometry3::new(Vector3::new(0.2, 0.1, -0.1), Vector3::new(-0.05, 0.1, 0.02));
        let obs: Vec<_> = pts.iter().map(|x| project(&truth, x)).collect();
        let init = perturb(&truth, &Vector6::new(0.02, -0.03, 0.01, 0.05, -0.05, 0.1));
        let (pose, rms) = refine_pose(&init, &pts, &obs, 0.01, 10).unwrap();
        assert!(rms < 1e-9);
        assert!((pose.translation.vector - truth.translation.vector).norm() < 1e-9);
        assert!(refine_pose(&init, &pts[..5], &obs[..5], 0.01, 10).is_none());
    }
}
