//! The marginalisation prior: what the window forgot, kept as a quadratic in the error states
//! of the frames it still constrains, linearised once (at marginalisation) and never again.
//!
//! `E(x) = g0^T dx + dx^T H dx / 2` with `dx = x [-] x0` per frame, in the frame order
//! `[dtheta, dp, dv, dbg, dba]` (`dtheta = Log(R0^T R)`, the rest differences): its Hessian
//! `H` is fixed, so the prior keeps the first-estimate Jacobians it was built with (the
//! consistency that FEJ is about, applied to the prior; the window's other factors are
//! relinearised every iteration, as VINS-Fusion does). The derivative of `dx` by the window's
//! update is taken as the identity: exact at `x0` for every block, and for the rotation block off
//! by `Jr^-1(dtheta) - I = O(|dtheta|)`, a fraction of a percent for the few milliradians a
//! frame moves while it stays in the window (VINS-Fusion makes the same approximation).
//!
//! With online calibration (`estimator::online_calib`) the prior also holds the global block
//! `[td, dtheta_bc, dt_bc]` after the frames, with its own linearisation point: kept through
//! every marginalisation, never marginalised itself.

use nalgebra::{DMatrix, DVector, SMatrix, SVector, SymmetricEigen};

use super::online_calib::CalibPoint;
use crate::geometry::so3;
use crate::imu::{ImuBias, NavState};

pub const FRAME_DOF: usize = 15;
pub type Vector15 = SVector<f64, FRAME_DOF>;
pub type Matrix15 = SMatrix<f64, FRAME_DOF, FRAME_DOF>;

/// A frame's state as the prior remembers it.
#[derive(Debug, Clone, Copy)]
pub struct LinPoint {
    pub state: NavState,
    pub bias: ImuBias,
}

/// `x [-] x0`.
pub fn state_difference(x: &LinPoint, x0: &LinPoint) -> Vector15 {
    let mut d = Vector15::zeros();
    let dth = so3::log(&(x0.state.rotation.inverse() * x.state.rotation));
    d.fixed_rows_mut::<3>(0).copy_from(&dth);
    d.fixed_rows_mut::<3>(3)
        .copy_from(&(x.state.position - x0.state.position));
    d.fixed_rows_mut::<3>(6)
        .copy_from(&(x.state.velocity - x0.state.velocity));
    d.fixed_rows_mut::<3>(9)
        .copy_from(&(x.bias.gyro - x0.bias.gyro));
    d.fixed_rows_mut::<3>(12)
        .copy_from(&(x.bias.accel - x0.bias.accel));
    d
}

#[derive(Debug, Clone)]
pub struct Prior {
    /// Frame ids (window sequence numbers) in block order.
    pub frames: Vec<u64>,
    pub x0: Vec<LinPoint>,
    pub h: DMatrix<f64>,
    pub g0: DVector<f64>,
    /// The global calibration block after the frames' blocks, when the prior holds one.
    pub calib: Option<CalibPoint>,
}

impl Prior {
    /// A prior on one frame with a diagonal information (per error-state component) plus an
    /// optional dense rotation block (world-frame roll/pitch/yaw weights mapped to the body).
    pub fn on_frame(frame: u64, x0: LinPoint, info: Matrix15) -> Prior {
        let h = DMatrix::from_fn(FRAME_DOF, FRAME_DOF, |i, j| info[(i, j)]);
        Prior {
            frames: vec![frame],
            x0: vec![x0],
            h,
            g0: DVector::zeros(FRAME_DOF),
            calib: None,
        }
    }

    pub fn dim(&self) -> usize {
        self.frames.len() * FRAME_DOF + self.calib_dim()
    }

    /// Size of the global calibration block (0 without one).
    pub fn calib_dim(&self) -> usize {
        self.calib.map_or(0, |c| c.layout.dim())
    }

    /// Fills the calibration block of `out` (sized by [`Prior::difference`]) with
    /// `x [-] x0` at the current calibration.
    pub fn calib_difference(&self, x: &super::online_calib::CalibState, out: &mut DVector<f64>) {
        if let Some(c) = &self.calib {
            let k = self.frames.len() * FRAME_DOF;
            x.difference(&c.x0, &c.layout, &mut out.as_mut_slice()[k..]);
        }
    }

    pub fn block_of(&self, frame: u64) -> Option<usize> {
        self.frames.iter().position(|&f| f == frame)
    }

    /// Stacked `dx` at the given points (same order as `frames`), into `out`.
    pub fn difference(&self, points: impl Fn(u64) -> LinPoint, out: &mut DVector<f64>) {
        out.resize_vertically_mut(self.dim(), 0.0);
        for (k, (&f, x0)) in self.frames.iter().zip(&self.x0).enumerate() {
            out.fixed_rows_mut::<FRAME_DOF>(k * FRAME_DOF)
                .copy_from(&state_difference(&points(f), x0));
        }
    }

    /// The prior's energy at `dx` (up to a constant).
    pub fn energy(&self, dx: &DVector<f64>) -> f64 {
        self.g0.dot(dx) + 0.5 * dx.dot(&(&self.h * dx))
    }

    /// Eliminates `frame` from the prior (Schur complement); a no-op if it is not in it.
    pub fn marginalise_frame(&mut self, frame: u64) {
        let Some(k) = self.block_of(frame) else {
            return;
        };
        let keep: Vec<usize> = (0..self.frames.len()).filter(|&b| b != k).collect();
        let (h, g) = schur_blocks_tail(&self.h, &self.g0, &[k], &keep, self.calib_dim());
        self.h = h;
        self.g0 = g;
        self.frames.remove(k);
        self.x0.remove(k);
    }
}

/// The pseudo-inverse of a small symmetric matrix (eigenvalues below `1e-8 * max` dropped):
/// marginalised blocks can be rank-deficient (a frame whose landmarks all went with it).
pub fn pseudo_inverse(m: &DMatrix<f64>) -> DMatrix<f64> {
    let sym = (m + m.transpose()) * 0.5;
    let e = SymmetricEigen::new(sym);
    let max = e.eigenvalues.iter().fold(0.0f64, |a, &b| a.max(b));
    let tol = max * 1e-8;
    let inv = e.eigenvalues.map(|l| if l > tol { 1.0 / l } else { 0.0 });
    &e.eigenvectors * DMatrix::from_diagonal(&inv) * e.eigenvectors.transpose()
}

/// Schur complement of `(h, g)` eliminating the 15-dof blocks `gone`, keeping `keep` (in order).
pub fn schur_blocks(
    h: &DMatrix<f64>,
    g: &DVector<f64>,
    gone: &[usize],
    keep: &[usize],
) -> (DMatrix<f64>, DVector<f64>) {
    schur_blocks_tail(h, g, gone, keep, 0)
}

/// [`schur_blocks`] that also keeps the last `tail` rows (the global calibration block, after
/// the kept frames).
pub fn schur_blocks_tail(
    h: &DMatrix<f64>,
    g: &DVector<f64>,
    gone: &[usize],
    keep: &[usize],
    tail: usize,
) -> (DMatrix<f64>, DVector<f64>) {
    let idx = |blocks: &[usize]| -> Vec<usize> {
        blocks
            .iter()
            .flat_map(|&b| b * FRAME_DOF..(b + 1) * FRAME_DOF)
            .collect()
    };
    let m = idx(gone);
    let mut r = idx(keep);
    r.extend(h.nrows() - tail..h.nrows());
    let hmm = h.select_rows(&m).select_columns(&m);
    let hrm = h.select_rows(&r).select_columns(&m);
    let hrr = h.select_rows(&r).select_columns(&r);
    let gm = g.select_rows(&m);
    let gr = g.select_rows(&r);
    let inv = pseudo_inverse(&hmm);
    let k = &hrm * inv;
    let mut hs = hrr - &k * hrm.transpose();
    hs = (&hs + hs.transpose()) * 0.5;
    let gs = gr - k * gm;
    (hs, gs)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn schur_matches_the_inverse_of_the_kept_block() {
        // The marginal covariance of the kept variables is the kept block of H^-1.
        let n = 2 * FRAME_DOF;
        let m =
            DMatrix::<f64>::from_fn(n, n, |i, j| (((i * 31 + j * 17) % 23) as f64 - 11.0) * 0.1);
        let h = &m * m.transpose() + DMatrix::identity(n, n);
        let g = DVector::<f64>::from_fn(n, |i, _| i as f64 * 0.01);
        let (hs, gs) = schur_blocks(&h, &g, &[0], &[1]);
        let cov = h.clone().try_inverse().unwrap();
        let kept = cov
            .view((FRAME_DOF, FRAME_DOF), (FRAME_DOF, FRAME_DOF))
            .into_owned();
        let hs_inv = hs.try_inverse().unwrap();
        assert!((hs_inv - kept).abs().max() < 1e-9);
        // Minimisers agree: x = -H^-1 g restricted to the kept block.
        let x = -(cov * &g);
        let xs = -(hs_inv_of(&schur_blocks(&h, &g, &[0], &[1]).0) * gs);
        for i in 0..FRAME_DOF {
            assert!((x[FRAME_DOF + i] - xs[i]).abs() < 1e-9);
        }
    }

    #[test]
    fn schur_keeps_the_calibration_tail() {
        // Two frames and a 7-dof global tail: eliminating frame 0 keeps frame 1 and the tail,
        // and their marginal covariance is the kept block of H^-1.
        let n = 2 * FRAME_DOF + 7;
        let m = DMatrix::<f64>::from_fn(n, n, |i, j| (((i * 13 + j * 29) % 19) as f64 - 9.0) * 0.1);
        let h = &m * m.transpose() + DMatrix::identity(n, n);
        let g = DVector::<f64>::from_fn(n, |i, _| (i as f64 * 0.37).sin());
        let (hs, gs) = schur_blocks_tail(&h, &g, &[0], &[1], 7);
        assert_eq!(hs.nrows(), FRAME_DOF + 7);
        let cov = h.clone().try_inverse().unwrap();
        let kept = cov.view((FRAME_DOF, FRAME_DOF), (FRAME_DOF + 7, FRAME_DOF + 7));
        assert!((hs.clone().try_inverse().unwrap() - kept).abs().max() < 1e-9);
        let x = -(cov * &g);
        let xs = -(hs.try_inverse().unwrap() * gs);
        for i in 0..FRAME_DOF + 7 {
            assert!((x[FRAME_DOF + i] - xs[i]).abs() < 1e-9);
        }
        // Without a tail it is the plain block Schur complement.
        let (a, b) = schur_blocks(&h, &g, &[0], &[1]);
        let (c, d) = schur_blocks_tail(&h, &g, &[0], &[1], 0);
        assert_eq!((a, b), (c, d));
    }

    fn hs_inv_of(h: &DMatrix<f64>) -> DMatrix<f64> {
        h.clone().try_inverse().unwrap()
    }
}
