//! Keeping the window at `window_size` frames, VINS-style: the keyframe test on the
//! second-newest frame, then either the oldest frame (and the landmarks anchored in it)
//! marginalised into the prior, or the second-newest frame dropped and its IMU factor merged
//! into the next; with the IMU and observation buffers recycled.

use nalgebra::{DMatrix, DVector, Vector2};

use crate::estimator::online_calib::CalibPoint;
use crate::estimator::prior::{LinPoint, Matrix15, Prior, schur_block_into};
use crate::imu::Preintegration;
use crate::types::ImuSample;

use super::assemble::Selection;
use super::landmarks::Landmark;
use super::state::{Frame, information, prior_lin_point};
use super::{EstimatorError, SlidingWindow};

impl SlidingWindow {
    /// VINS's keyframe test on the second-newest frame against the one before it.
    pub(super) fn second_newest_is_keyframe(&self) -> bool {
        let n = self.frames.len();
        let (f2, f3) = (&self.frames[n - 2], &self.frames[n - 3]);
        if (f2.t_ns - f3.t_ns) as f64 * 1e-9 >= self.params.keyframe_max_interval_s {
            return true;
        }
        let position = |l: &Landmark, seq: u64| -> Option<Vector2<f64>> {
            if l.anchor == seq {
                Some(l.bearing.xy())
            } else {
                l.obs
                    .iter()
                    .find(|o| o.frame == seq && o.cam == 0)
                    .map(|o| o.xy)
            }
        };
        let (mut sum, mut count) = (0.0, 0usize);
        for l in &self.landmarks {
            if let (Some(a), Some(b)) = (position(l, f2.seq), position(l, f3.seq)) {
                sum += (a - b).norm();
                count += 1;
            }
        }
        if count < self.params.keyframe_min_common {
            return true;
        }
        sum / count as f64 * self.rig.focal_px >= self.params.keyframe_parallax_px
    }

    pub(super) fn marginalise_oldest(&mut self) {
        self.linearise(Selection::Oldest);
        // Landmarks anchored in the oldest frame go with it: eliminate them, then the frame.
        self.schur(0.0, true);
        // The new prior replaces the old one (which `hs` already holds), reusing its buffers.
        let mut prior = self.prior.take().unwrap_or_else(|| Prior {
            frames: Vec::new(),
            x0: Vec::new(),
            h: DMatrix::zeros(0, 0),
            g0: DVector::zeros(0),
            scratch: Default::default(),
            calib: None,
        });
        schur_block_into(&self.scratch.hs, &self.scratch.gs, 0, &mut prior.scratch);
        std::mem::swap(&mut prior.h, &mut prior.scratch.out_h);
        std::mem::swap(&mut prior.g0, &mut prior.scratch.out_g);
        prior.frames.clear();
        prior.frames.extend(self.frames[1..].iter().map(|f| f.seq));
        prior.x0.clear();
        prior
            .x0
            .extend(self.frames[1..].iter().map(Frame::jacobian_point));
        // The calibration is kept, linearised here like the frames.
        let gdim = self.layout.dim();
        prior.calib = (gdim > 0).then_some(CalibPoint {
            layout: self.layout,
            x0: self.calib,
        });
        if self.frames[1..].iter().any(|f| f.fej.is_some()) {
            // The Schur gradient is the prior's at the current states, `dx` from the fixed
            // points `x0`: the prior's own gradient there is `g0 + H dx`.
            let frames = &self.frames;
            let dx = &mut self.scratch.dx;
            prior.difference(|seq| prior_lin_point(frames, seq), dx);
            prior.calib_difference(&self.calib, dx);
            prior.g0.gemv(-1.0, &prior.h, dx, 1.0);
        }
        if self.params.first_estimate_jacobians {
            for f in &mut self.frames[1..] {
                f.fej.get_or_insert(LinPoint {
                    state: f.state,
                    bias: f.bias,
                });
            }
        }
        self.prior = Some(prior);
        let old = self.frames[0].seq;
        self.reanchor(old);
        let gone = self.frames.remove(0);
        self.recycle(gone.preint);
        let next = self.frames[0].preint.take();
        self.recycle(next);
        self.frames[0].info = Matrix15::zeros();
    }

    pub(super) fn drop_second_newest(&mut self) -> Result<(), EstimatorError> {
        let n = self.frames.len();
        let gone = self.frames[n - 2].seq;
        let (a, b) = (
            self.frames[n - 2].preint.as_ref(),
            self.frames[n - 1].preint.as_ref(),
        );
        let merged = &mut self.scratch.merged;
        merged.clear();
        if let (Some(a), Some(b)) = (a, b) {
            merged.extend_from_slice(a.samples());
            merged.extend_from_slice(&b.samples()[1..]);
        }
        let (t_i, bias) = (self.frames[n - 3].t_ns, self.frames[n - 3].bias);
        let t_j = self.frames[n - 1].t_ns;
        let needed = merged.len() + 2;
        let pre = Preintegration::with_buffer(
            sample_buffer(&mut self.spare_samples, &mut self.max_samples, needed),
            merged,
            t_i,
            t_j,
            bias,
            self.imu_params,
        )?;
        self.frames[n - 1].info = information(&pre);
        let old = self.frames[n - 1].preint.replace(pre);
        self.recycle(old);
        if let Some(p) = &mut self.prior {
            p.marginalise_frame(gone);
        }
        self.reanchor(gone);
        let f = self.frames.remove(n - 2);
        self.recycle(f.preint);
        Ok(())
    }

    fn recycle(&mut self, pre: Option<Preintegration>) {
        if let Some(p) = pre {
            self.spare_samples.push(p.into_buffer());
        }
    }

    /// Keeps the IMU history the window can still need (from the oldest frame).
    pub(super) fn trim_imu(&mut self) {
        let keep_from = self.frames.first().map_or(i64::MIN, |f| {
            f.t_ns - (self.params.init_window_s * 2e9) as i64
        });
        let cut = self.imu.partition_point(|s| s.t_ns < keep_from);
        if cut > 1024 {
            self.imu.drain(..cut - 1);
        }
    }
}

/// A recycled (or new) IMU sample buffer with room for `needed` samples and for the longest
/// preintegration so far.
pub(super) fn sample_buffer(
    spare: &mut Vec<Vec<ImuSample>>,
    max_samples: &mut usize,
    needed: usize,
) -> Vec<ImuSample> {
    *max_samples = (*max_samples).max(needed);
    let mut b = spare.pop().unwrap_or_default();
    b.clear();
    b.reserve(*max_samples);
    b
}
#[cfg(test)]
mod tests {
    use super::*;
    use crate::estimator::window::fixture::fixed_window;

    /// After marginalising with fixed points, the prior sits at those points (`x0`) and its
    /// gradient at the current states is the Schur complement's; a frame entering the prior
    /// for the first time gets its current state fixed.
    #[test]
    fn marginalising_at_fixed_points_keeps_the_current_gradient() {
        let (mut w, _) = fixed_window(true);
        let newest = w.frames.len() - 1;
        w.frames[newest].fej = None;
        let fixed: Vec<LinPoint> = w.frames[1..newest].iter().map(|f| f.fej.unwrap()).collect();
        let current = w.frames[newest].lin_point();
        w.linearise(Selection::Oldest);
        w.schur(0.0, true);
        let mut want = crate::estimator::prior::SchurScratch::default();
        schur_block_into(&w.scratch.hs, &w.scratch.gs, 0, &mut want);
        w.marginalise_oldest();
        let p = w.prior.as_ref().expect("a prior");
        for (x0, f) in p.x0.iter().zip(&fixed) {
            assert_eq!(x0.state.position, f.state.position, "x0 at the fixed point");
        }
        let last = w.frames.last().unwrap();
        assert_eq!(last.fej.unwrap().state.position, current.state.position);
        let frames = &w.frames;
        let mut dx = DVector::zeros(0);
        p.difference(|seq| prior_lin_point(frames, seq), &mut dx);
        assert!(dx.norm() > 1e-5, "the moved frames are away from x0");
        let grad = &p.g0 + &p.h * &dx;
        let err = (&grad - &want.out_g).amax();
        assert!(
            err <= 1e-9 * want.out_g.amax(),
            "prior gradient off by {err:e}"
        );
    }
}
