//! Outlier rejection with a fundamental-matrix RANSAC on undistorted, normalised points
//! (the epipolar constraint holds for any rigid motion of a calibrated camera), scored by the
//! Sampson distance converted to pixels with the focal length. Seeded, so runs are repeatable.

use nalgebra::Matrix3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::geometry::epipolar::eight_point_svd;
pub use crate::geometry::epipolar::sampson_sq;

/// Eight-point estimate of F (x2^T F x1 = 0) from normalised correspondences, rank 2 enforced.
fn eight_point(p1: &[(f64, f64)], p2: &[(f64, f64)]) -> Option<Matrix3<f64>> {
    eight_point_iter(p1.iter().zip(p2))
}

/// The same over the pairs whose `mask` entry is set (the refit; no temporary lists).
fn eight_point_masked(p1: &[(f64, f64)], p2: &[(f64, f64)], mask: &[bool]) -> Option<Matrix3<f64>> {
    eight_point_iter(
        p1.iter()
            .zip(p2)
            .zip(mask)
            .filter(|(_, m)| **m)
            .map(|(p, _)| p),
    )
}

fn eight_point_iter<'a>(
    pairs: impl Iterator<Item = (&'a (f64, f64), &'a (f64, f64))>,
) -> Option<Matrix3<f64>> {
    let (u, mut s, v_t) = eight_point_svd(pairs.map(|(a, b)| (*a, *b)))?;
    s[2] = 0.0;
    Some(u * Matrix3::from_diagonal(&s) * v_t)
}

/// Marks inliers of the best model in `inliers` (same length as the points). `threshold_px` is
/// the Sampson distance in pixels for a camera of focal length `focal_px`. With fewer than 8
/// points every point is kept (nothing can be tested).
pub fn fundamental_inliers(
    p1: &[(f64, f64)],
    p2: &[(f64, f64)],
    threshold_px: f64,
    focal_px: f64,
    iterations: usize,
    seed: u64,
    inliers: &mut Vec<bool>,
) {
    let n = p1.len();
    inliers.clear();
    inliers.resize(n, true);
    if n < 8 {
        return;
    }
    let thr = (threshold_px / focal_px).powi(2);
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let (mut best_count, mut best_f) = (0usize, None);
    let (mut s1, mut s2) = ([(0.0, 0.0); 8], [(0.0, 0.0); 8]);
    let mut idx = [0usize; 8];
    for _ in 0..iterations {
        for k in 0..8 {
            loop {
                let i = rng.random_range(0..n);
                if !idx[..k].contains(&i) {
                    idx[k] = i;
                    break;
                }
            }
            s1[k] = p1[idx[k]];
            s2[k] = p2[idx[k]];
        }
        let Some(f) = eight_point(&s1, &s2) else {
            continue;
        };
        let count = (0..n)
            .filter(|&i| sampson_sq(&f, p1[i], p2[i]) < thr)
            .count();
        if count > best_count {
            best_count = count;
            best_f = Some(f);
        }
    }
    // Refit on all inliers of the best sample, then classify with the refined model.
    if let Some(f) = best_f {
        for i in 0..n {
            inliers[i] = sampson_sq(&f, p1[i], p2[i]) < thr;
        }
        let f = eight_point_masked(p1, p2, inliers).unwrap_or(f);
        for i in 0..n {
            inliers[i] = sampson_sq(&f, p1[i], p2[i]) < thr;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Isometry3, Point3, Vector3};

    #[test]
    fn finds_outliers_of_a_rigid_motion() {
        let motion = Isometry3::new(
            Vector3::new(0.2, -0.05, 0.1),
            Vector3::new(0.02, -0.05, 0.01),
        );
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let (mut p1, mut p2) = (Vec::new(), Vec::new());
        for i in 0..120 {
            let p = Point3::new(
                rng.random_range(-2.0..2.0),
                rng.random_range(-1.5..1.5),
                rng.random_range(2.0..8.0),
            );
            let q = motion * p;
            p1.push((p.x / p.z, p.y / p.z));
            let mut b = (q.x / q.z, q.y / q.z);
            if i % 10 == 0 {
                b.0 += 0.03; // ~23 px off for a 460 px focal length
                b.1 -= 0.04;
            }
            p2.push(b);
        }
        let mut inl = Vec::new();
        fundamental_inliers(&p1, &p2, 1.0, 460.0, 200, 1, &mut inl);
        for (i, &ok) in inl.iter().enumerate() {
            assert_eq!(ok, i % 10 != 0, "point {i}");
        }
    }
}
