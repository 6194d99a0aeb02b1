//! The robust loss and outliers: which loss a solve uses and at what scale (widened to the
//! measured noise when `adaptive_robust_scale` is on), and the pass that drops observations that
//! reproject far off and measures the window's reprojection noise.

use crate::estimator::params::EstimatorParams;
use crate::estimator::reprojection::{AnchoredPoint, CameraExtrinsics, RobustLoss};

use super::health::time_shift_explained;
use super::landmarks::{bearing_at_stamp, obs_at_stamp};
use super::refit::{RefitPoint, refit_inliers};
use super::state::transposed_rotations;
use super::{Rig, SlidingWindow};

/// The robust losses' scales for 95 % asymptotic efficiency under Gaussian noise, in sigmas
/// (`adaptive_robust_scale`).
const CAUCHY_K: f64 = 2.385;
const HUBER_K: f64 = 1.345;

/// Median radius of a 2-d standard Gaussian, `sqrt(2 ln 2)`.
const RAYLEIGH_MEDIAN: f64 = 1.177_410_022_515_474_8;

/// The standard deviation per axis of 2-d residuals from their norms (reordered): the median
/// norm over [`RAYLEIGH_MEDIAN`], which a minority of outliers hardly moves. NaN when empty.
fn noise_sigma(norms: &mut [f64]) -> f64 {
    if norms.is_empty() {
        return f64::NAN;
    }
    let mid = norms.len() / 2;
    let (_, m, _) = norms.select_nth_unstable_by(mid, f64::total_cmp);
    *m / RAYLEIGH_MEDIAN
}

pub(super) fn residual_scale(p: &EstimatorParams, rig: &Rig) -> f64 {
    rig.focal_px / p.pixel_sigma
}

impl SlidingWindow {
    /// The reprojection loss of this solve: the configured one, except that Cauchy waits for a
    /// full window. Right after a (re)initialisation the states are rough and many residuals
    /// are large for that reason alone; a redescending loss would discount exactly the
    /// observations that have to pull the states in (a reset mid-flight in `tests/service.rs`
    /// left large errors with Cauchy from the first frame, none with Huber until full).
    pub(super) fn loss(&self) -> (RobustLoss, f64) {
        let (loss, scale) = match self.params.loss() {
            (RobustLoss::Cauchy, _) if self.frames.len() <= self.params.window_size => {
                (RobustLoss::Huber, self.params.huber_delta)
            }
            l => l,
        };
        // Never below the configured scale; above it when the tracks are noisier than that
        // scale was tuned for (0.1-0.4 px): the 95 %-efficiency constants times the noise.
        let sigma = self.timing.residual_sigma_px / self.params.pixel_sigma;
        if self.params.adaptive_robust_scale && sigma.is_finite() {
            let k = if loss == RobustLoss::Cauchy {
                CAUCHY_K
            } else {
                HUBER_K
            };
            return (loss, scale.max(k * sigma));
        }
        (loss, scale)
    }

    /// Drops observations that reproject far from where they were seen, and landmarks that
    /// lost their depth.
    pub(super) fn remove_outliers(&mut self) {
        // Compared on the residual's scale (normalised plane times `scale`).
        let scale = residual_scale(&self.params, &self.rig);
        let max = self.params.outlier_px / self.rig.focal_px * scale;
        let frames = &self.frames;
        let td = self.td_shift();
        let rot_t = &mut self.scratch.rot_t;
        transposed_rotations(frames, rot_t);
        let cam0 = CameraExtrinsics::new(&self.rig.t_b_c0);
        let cam1 = CameraExtrinsics::new(&self.rig.t_b_c(1));
        let norms = &mut self.scratch.residual_norms;
        norms.clear();
        let motion = &mut self.scratch.newest_motion;
        motion.clear();
        let points = &mut self.scratch.newest_points;
        points.clear();
        let newest = frames.last().map_or(u64::MAX, |f| f.seq);
        let (mut kept_newest, mut seen_newest) = (0usize, 0usize);
        for l in &mut self.landmarks {
            if !l.rho.is_finite() {
                continue;
            }
            let Ok(a) = frames.binary_search_by_key(&l.anchor, |f| f.seq) else {
                continue;
            };
            let fa = &frames[a];
            let bearing = bearing_at_stamp(l, td.map(|t| t - fa.td()));
            let ra = rot_t[a].transpose();
            let point = AnchoredPoint::new(&bearing, l.rho, &ra, &fa.state.position, &cam0);
            l.obs.retain(|o| {
                let Ok(j) = frames.binary_search_by_key(&o.frame, |f| f.seq) else {
                    return true;
                };
                let target = (j != a).then(|| (&rot_t[j], &frames[j].state.position));
                let cam = if o.cam == 0 { &cam0 } else { &cam1 };
                let xy = obs_at_stamp(o, td.map(|t| t - frames[j].td()));
                let Some(r) = point.residual(&xy, target, cam, scale) else {
                    return false;
                };
                let n = r.norm();
                let keep = n <= max;
                if keep {
                    norms.push(n);
                }
                if o.frame == newest {
                    seen_newest += 1;
                    kept_newest += usize::from(keep);
                    motion.push((r, o.vel * scale));
                    if j != a {
                        points.push(RefitPoint {
                            p_w: point.world(),
                            xy,
                            cam: o.cam,
                        });
                    }
                }
                keep
            });
            let depth = 1.0 / l.rho;
            if depth < self.params.min_depth_m * 0.5 || depth > self.params.max_depth_m * 2.0 {
                l.rho = f64::NAN;
            }
        }
        self.timing.residual_sigma_px = noise_sigma(norms) * self.params.pixel_sigma;
        self.newest_inliers = (kept_newest, seen_newest);
        self.newest_shifted = time_shift_explained(motion, max, &mut self.scratch.shifts);
        // Only where the gate dropped many: the refit costs a few Gauss-Newton passes.
        self.newest_refit = if (kept_newest as f64) < 0.9 * seen_newest as f64 {
            match self.frames.last() {
                Some(f) => refit_inliers(
                    points,
                    f.state.rotation.to_rotation_matrix().matrix(),
                    &f.state.position,
                    &[cam0, cam1],
                    scale,
                    max,
                ),
                None => 0,
            }
        } else {
            kept_newest
        };
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector2;

    use crate::estimator::window::fixture::window_with;

    /// Cauchy waits for a full window; until then the solve uses Huber.
    #[test]
    fn cauchy_starts_with_a_full_window() {
        let mut w = window_with(RobustLoss::Cauchy);
        assert_eq!(w.loss().0, RobustLoss::Cauchy);
        w.params.window_size = w.frames.len();
        assert_eq!(w.loss(), (RobustLoss::Huber, w.params.huber_delta));
    }

    #[test]
    fn noise_sigma_recovers_a_gaussian_through_outliers() {
        use rand::SeedableRng;
        use rand_distr::{Distribution, Normal};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let n = Normal::new(0.0, 0.4).unwrap();
        let mut norms: Vec<f64> = (0..4000)
            .map(|_| Vector2::new(n.sample(&mut rng), n.sample(&mut rng)).norm())
            .collect();
        // 10 % gross outliers move the median little.
        norms.extend((0..400).map(|k| 5.0 + k as f64 * 0.01));
        let s = noise_sigma(&mut norms);
        assert!((s - 0.4).abs() < 0.04, "{s}");
        assert!(noise_sigma(&mut []).is_nan());
    }

    /// The adaptive scale follows the measured noise upwards only, and only when enabled.
    #[test]
    fn adaptive_robust_scale_rises_with_the_noise() {
        let mut w = window_with(RobustLoss::Cauchy);
        w.params.cauchy_scale = 0.7;
        w.params.pixel_sigma = 0.5;
        let full = w.frames.len() > w.params.window_size;
        assert!(full, "the fixture's window is full (Cauchy applies)");
        w.timing.residual_sigma_px = 1.0; // 2 sigmas of `pixel_sigma`
        w.params.adaptive_robust_scale = false;
        assert_eq!(w.loss(), (RobustLoss::Cauchy, 0.7));
        w.params.adaptive_robust_scale = true;
        let (loss, scale) = w.loss();
        assert_eq!(loss, RobustLoss::Cauchy);
        assert!((scale - CAUCHY_K * 2.0).abs() < 1e-12, "{scale}");
        w.timing.residual_sigma_px = 0.05;
        assert_eq!(w.loss(), (RobustLoss::Cauchy, 0.7));
        w.timing.residual_sigma_px = f64::NAN;
        assert_eq!(w.loss(), (RobustLoss::Cauchy, 0.7));
        w.params.robust_loss = RobustLoss::Huber;
        w.params.huber_delta = 1.0;
        w.timing.residual_sigma_px = 1.0;
        let (loss, scale) = w.loss();
        assert_eq!(loss, RobustLoss::Huber);
        assert!((scale - HUBER_K * 2.0).abs() < 1e-12, "{scale}");
    }
}
