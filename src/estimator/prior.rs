//! The marginalisation prior: what the window forgot, kept as a quadratic in the error states
//! of the frames it still constrains, linearised once (at marginalisation) and never again.
//!
//! `E(x) = g0^T dx + dx^T H dx / 2` with `dx = x [-] x0` per frame, in the frame order
//! `[dtheta, dp, dv, dbg, dba]` (`dtheta = Log(R0^T R)`, the rest differences): its Hessian
//! `H` is fixed, so the prior keeps the first-estimate Jacobians it was built with (the
//! consistency that FEJ is about, applied to the prior; by default the window's other factors
//! are relinearised every iteration, as VINS-Fusion does, and with `first_estimate_jacobians`
//! they too are linearised at `x0`, as Basalt does). The derivative of `dx` by the window's
//! update is taken as the identity: exact at `x0` for every block, and for the rotation block off
//! by `Jr^-1(dtheta) - I = O(|dtheta|)`, a fraction of a percent for the few milliradians a
//! frame moves while it stays in the window (VINS-Fusion makes the same approximation).
//!
//! With online calibration (`estimator::online_calib`) the prior also holds the global block
//! `[td, dtheta_bc, dt_bc]` after the frames, with its own linearisation point: kept through
//! every marginalisation, never marginalised itself.

use nalgebra::{DMatrix, DVector, SMatrix, SVector};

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
    /// Buffers for marginalising a frame out of the prior.
    pub scratch: SchurScratch,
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
            scratch: SchurScratch::default(),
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
        ensure_len(out, self.dim());
        for (k, (&f, x0)) in self.frames.iter().zip(&self.x0).enumerate() {
            out.fixed_rows_mut::<FRAME_DOF>(k * FRAME_DOF)
                .copy_from(&state_difference(&points(f), x0));
        }
    }

    /// The prior's energy at `dx` (up to a constant).
    pub fn energy(&self, dx: &DVector<f64>) -> f64 {
        let quad: f64 = (0..dx.len())
            .map(|j| dx[j] * self.h.column(j).dot(dx))
            .sum();
        self.g0.dot(dx) + 0.5 * quad
    }

    /// Eliminates `frame` from the prior (Schur complement); a no-op if it is not in it.
    pub fn marginalise_frame(&mut self, frame: u64) {
        let Some(k) = self.block_of(frame) else {
            return;
        };
        let mut s = std::mem::take(&mut self.scratch);
        schur_block_into(&self.h, &self.g0, k, &mut s);
        std::mem::swap(&mut self.h, &mut s.out_h);
        std::mem::swap(&mut self.g0, &mut s.out_g);
        self.scratch = s;
        self.frames.remove(k);
        self.x0.remove(k);
    }
}

/// Buffers of [`schur_block_into`], reused across marginalisations: the result is in
/// `out_h`, `out_g`; nothing is allocated while the sizes repeat.
#[derive(Debug, Clone, Default)]
pub struct SchurScratch {
    pub out_h: DMatrix<f64>,
    pub out_g: DVector<f64>,
    /// `H` rows of the eliminated block, kept columns; then `H_mm^+ H_mr`.
    h_mr: DMatrix<f64>,
    k: DMatrix<f64>,
}

/// Makes `m` an `r x c` matrix, keeping its contents only if it already was one. A new shape
/// reuses the old allocation when it fits: the prior's size alternates between the window's
/// two frame counts, and a fresh `DMatrix::zeros` each time was most of the estimator's
/// remaining per-frame allocations.
pub(super) fn ensure(m: &mut DMatrix<f64>, r: usize, c: usize) {
    if m.shape() != (r, c) {
        let mut v: Vec<f64> = std::mem::replace(m, DMatrix::zeros(0, 0)).data.into();
        v.clear();
        v.resize(r * c, 0.0);
        *m = DMatrix::from_vec(r, c, v);
    }
}

/// [`ensure`] for a vector.
pub(super) fn ensure_len(x: &mut DVector<f64>, n: usize) {
    if x.len() != n {
        let mut v: Vec<f64> = std::mem::replace(x, DVector::zeros(0)).data.into();
        v.clear();
        v.resize(n, 0.0);
        *x = DVector::from_vec(v);
    }
}

/// Pseudo-inverse of a symmetric 15x15 block (eigenvalues below 1e-8 of the largest dropped):
/// the eliminated frame may be unobservable in some direction (yaw, position) without a prior.
fn pseudo_inverse(m: &Matrix15) -> Matrix15 {
    let sym = (m + m.transpose()) * 0.5;
    let e = nalgebra::SymmetricEigen::new(sym);
    let max = e.eigenvalues.iter().fold(0.0f64, |a, &b| a.max(b));
    let tol = max * 1e-8;
    let inv = e.eigenvalues.map(|l| if l > tol { 1.0 / l } else { 0.0 });
    e.eigenvectors * Matrix15::from_diagonal(&inv) * e.eigenvectors.transpose()
}

/// Schur complement of `(h, g)` eliminating the 15-dof block `gone`, keeping the other blocks
/// in order, into `s.out_h`, `s.out_g`.
pub fn schur_block_into(h: &DMatrix<f64>, g: &DVector<f64>, gone: usize, s: &mut SchurScratch) {
    let n = h.nrows();
    let m0 = gone * FRAME_DOF;
    let r = n - FRAME_DOF;
    let (lo, hi) = (m0, r - m0);
    let h_mm = Matrix15::from_fn(|i, j| h[(m0 + i, m0 + j)]);
    let inv = pseudo_inverse(&h_mm);
    // The kept part of H and g: the blocks before and after the eliminated one.
    ensure(&mut s.out_h, r, r);
    s.out_h
        .view_mut((0, 0), (lo, lo))
        .copy_from(&h.view((0, 0), (lo, lo)));
    s.out_h
        .view_mut((0, lo), (lo, hi))
        .copy_from(&h.view((0, m0 + FRAME_DOF), (lo, hi)));
    s.out_h
        .view_mut((lo, 0), (hi, lo))
        .copy_from(&h.view((m0 + FRAME_DOF, 0), (hi, lo)));
    s.out_h
        .view_mut((lo, lo), (hi, hi))
        .copy_from(&h.view((m0 + FRAME_DOF, m0 + FRAME_DOF), (hi, hi)));
    ensure_len(&mut s.out_g, r);
    s.out_g.rows_mut(0, lo).copy_from(&g.rows(0, lo));
    s.out_g
        .rows_mut(lo, hi)
        .copy_from(&g.rows(m0 + FRAME_DOF, hi));
    ensure(&mut s.h_mr, FRAME_DOF, r);
    s.h_mr
        .columns_mut(0, lo)
        .copy_from(&h.view((m0, 0), (FRAME_DOF, lo)));
    s.h_mr
        .columns_mut(lo, hi)
        .copy_from(&h.view((m0, m0 + FRAME_DOF), (FRAME_DOF, hi)));
    // K = H_mm^+ H_mr;  H_rr - H_rm K;  g_r - K^T g_m. By 15-vectors, not a general GEMM:
    // matrixmultiply allocates its packing buffers on every call, and this runs every frame.
    ensure(&mut s.k, FRAME_DOF, r);
    for c in 0..r {
        let k_c: Vector15 = inv * s.h_mr.fixed_view::<FRAME_DOF, 1>(0, c);
        s.k.fixed_view_mut::<FRAME_DOF, 1>(0, c).copy_from(&k_c);
    }
    let g_m = g.fixed_rows::<FRAME_DOF>(m0);
    s.out_g.gemv_tr(-1.0, &s.k, &g_m, 1.0);
    // The lower triangle, mirrored: the result is symmetric by construction.
    let (h_mr, k) = (s.h_mr.as_slice(), s.k.as_slice());
    let out = s.out_h.as_mut_slice();
    for j in 0..r {
        let k_j = &k[j * FRAME_DOF..(j + 1) * FRAME_DOF];
        for i in j..r {
            let h_i = &h_mr[i * FRAME_DOF..(i + 1) * FRAME_DOF];
            let dot: f64 = h_i.iter().zip(k_j).map(|(a, b)| a * b).sum();
            out[j * r + i] -= dot;
        }
    }
    for j in 0..r {
        for i in j + 1..r {
            out[i * r + j] = out[j * r + i];
        }
    }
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
        let mut s = SchurScratch::default();
        schur_block_into(&h, &g, 0, &mut s);
        let (hs, gs) = (s.out_h.clone(), s.out_g.clone());
        let cov = h.clone().try_inverse().unwrap();
        let kept = cov
            .view((FRAME_DOF, FRAME_DOF), (FRAME_DOF, FRAME_DOF))
            .into_owned();
        let hs_inv = hs.clone().try_inverse().unwrap();
        assert!((hs_inv - kept).abs().max() < 1e-9);
        // Minimisers agree: x = -H^-1 g restricted to the kept block.
        let x = -(cov * &g);
        let xs = -(hs_inv_of(&hs) * gs);
        for i in 0..FRAME_DOF {
            assert!((x[FRAME_DOF + i] - xs[i]).abs() < 1e-9);
        }
    }

    #[test]
    fn eliminating_a_middle_block_keeps_the_marginal_of_the_others() {
        let n = 3 * FRAME_DOF;
        let m = DMatrix::<f64>::from_fn(n, n, |i, j| (((i * 13 + j * 7) % 19) as f64 - 9.0) * 0.1);
        let h = &m * m.transpose() + DMatrix::identity(n, n);
        let g = DVector::<f64>::from_fn(n, |i, _| (i as f64).sin());
        let mut s = SchurScratch::default();
        schur_block_into(&h, &g, 1, &mut s);
        let cov = h.clone().try_inverse().unwrap();
        let keep: Vec<usize> = (0..FRAME_DOF).chain(2 * FRAME_DOF..n).collect();
        let kept = cov.select_rows(&keep).select_columns(&keep);
        assert!((hs_inv_of(&s.out_h) - &kept).abs().max() < 1e-9);
        let x = -(cov * &g);
        let xs = -(hs_inv_of(&s.out_h) * &s.out_g);
        for (i, &k) in keep.iter().enumerate() {
            assert!((x[k] - xs[i]).abs() < 1e-9);
        }
        // Buffers are reused: a second call at the same size keeps the same allocation.
        let ptr = s.out_h.as_ptr();
        schur_block_into(&h, &g, 0, &mut s);
        assert_eq!(ptr, s.out_h.as_ptr());
    }

    #[test]
    fn schur_keeps_the_calibration_tail() {
        // Two frames and a 7-dof global tail: eliminating frame 0 keeps frame 1 and the tail,
        // and their marginal covariance is the kept block of H^-1.
        let n = 2 * FRAME_DOF + 7;
        let m = DMatrix::<f64>::from_fn(n, n, |i, j| (((i * 13 + j * 29) % 19) as f64 - 9.0) * 0.1);
        let h = &m * m.transpose() + DMatrix::identity(n, n);
        let g = DVector::<f64>::from_fn(n, |i, _| (i as f64 * 0.37).sin());
        let mut s = SchurScratch::default();
        schur_block_into(&h, &g, 0, &mut s);
        let (hs, gs) = (s.out_h.clone(), s.out_g.clone());
        assert_eq!(hs.nrows(), FRAME_DOF + 7);
        let cov = h.clone().try_inverse().unwrap();
        let kept = cov.view((FRAME_DOF, FRAME_DOF), (FRAME_DOF + 7, FRAME_DOF + 7));
        assert!((hs.clone().try_inverse().unwrap() - kept).abs().max() < 1e-9);
        let x = -(cov * &g);
        let xs = -(hs.try_inverse().unwrap() * gs);
        for i in 0..FRAME_DOF + 7 {
            assert!((x[FRAME_DOF + i] - xs[i]).abs() < 1e-9);
        }
    }

    fn hs_inv_of(h: &DMatrix<f64>) -> DMatrix<f64> {
        h.clone().try_inverse().unwrap()
    }
}
