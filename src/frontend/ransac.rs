//! Outlier rejection with a fundamental-matrix RANSAC on undistorted, normalised points
//! (the epipolar constraint holds for any rigid motion of a calibrated camera), scored by the
//! Sampson distance converted to pixels with the focal length. Seeded, so runs are repeatable.
//! It stops once an all-inlier sample has been drawn with [`CONFIDENCE`], given the best inlier
//! ratio so far (the standard adaptive bound, as OpenCV's `findFundamentalMat`): the front end's
//! tracks are mostly inliers already (forward-backward checked), so that takes a handful of
//! samples where a fixed count spent 100, each an 8-point solve and a pass over the tracks.

use nalgebra::Matrix3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::geometry::epipolar::eight_point_svd;
pub use crate::geometry::epipolar::sampson_sq;

/// Probability that some sample was all inliers when the adaptive RANSAC stops.
pub const CONFIDENCE: f64 = 0.999;

/// Samples needed to draw an all-inlier sample of 8 with probability [`CONFIDENCE`] when a
/// fraction `w` of the points are inliers.
fn samples_needed(w: f64) -> f64 {
    let all_in = w.powi(8);
    if all_in >= 1.0 {
        return 0.0;
    }
    (1.0 - CONFIDENCE).ln() / (1.0 - all_in).ln()
}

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
/// the Sampson distance in pixels for a camera of focal length `focal_px`; at most
/// `max_iterations` samples are drawn. With fewer than 8 points every point is kept (nothing can
/// be tested). Returns the samples drawn.
pub fn fundamental_inliers(
    p1: &[(f64, f64)],
    p2: &[(f64, f64)],
    threshold_px: f64,
    focal_px: f64,
    max_iterations: usize,
    seed: u64,
    inliers: &mut Vec<bool>,
) -> usize {
    let n = p1.len();
    inliers.clear();
    inliers.resize(n, true);
    if n < 8 {
        return 0;
    }
    let thr = (threshold_px / focal_px).powi(2);
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let (mut best_count, mut best_f) = (0usize, None);
    let (mut s1, mut s2) = ([(0.0, 0.0); 8], [(0.0, 0.0); 8]);
    let mut idx = [0usize; 8];
    let (mut drawn, mut needed) = (0, max_iterations as f64);
    while drawn < max_iterations && (drawn as f64) < needed {
        drawn += 1;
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
            needed = samples_needed(count as f64 / n as f64);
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
    drawn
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
        let drawn = fundamental_inliers(&p1, &p2, 1.0, 460.0, 200, 1, &mut inl);
        for (i, &ok) in inl.iter().enumerate() {
            assert_eq!(ok, i % 10 != 0, "point {i}");
        }
        // 90 % inliers: 12.3 samples give 99.9 % confidence.
        assert!(drawn <= 13, "{drawn} samples drawn");
        assert_eq!(samples_needed(0.9).ceil(), 13.0);
    }

    #[test]
    fn sample_count_follows_the_inlier_ratio() {
        assert_eq!(samples_needed(1.0), 0.0);
        // 1 - (1 - w^8)^N = 0.999.
        for w in [0.5f64, 0.8, 0.95] {
            let n = samples_needed(w);
            let missed = (1.0 - w.powi(8)).powf(n);
            assert!((missed - 1e-3).abs() < 1e-9, "w {w}: {n} samples");
        }
        assert!(samples_needed(0.5) > 1000.0, "capped by max_iterations");
    }
}
