//! Dense Cholesky (faer) for the window's reduced camera system, with buffers that are
//! allocated once and reused every solve.
//!
//! The system after eliminating the landmarks is `15 n x 15 n` for `n` frames (150 for the
//! default window): dense is the right tool at that size, and faer's blocked left-looking
//! factorisation is faster than a hand-written one.

use faer::dyn_stack::{MemBuffer, MemStack};
use faer::linalg::cholesky::llt::{factor, solve};
use faer::{Conj, Mat, Par};
use nalgebra::DMatrix;

pub struct DenseCholesky {
    l: Mat<f64>,
    rhs: Mat<f64>,
    scratch: MemBuffer,
    dim: usize,
}

/// The matrix is not (numerically) positive definite.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("the normal equations are not positive definite")]
pub struct NotPositiveDefinite;

impl Default for DenseCholesky {
    fn default() -> Self {
        DenseCholesky {
            l: Mat::zeros(0, 0),
            rhs: Mat::zeros(0, 1),
            scratch: MemBuffer::new(factor::cholesky_in_place_scratch::<f64>(
                0,
                Par::Seq,
                Default::default(),
            )),
            dim: 0,
        }
    }
}

impl DenseCholesky {
    fn reserve(&mut self, n: usize) {
        if self.l.nrows() < n {
            self.l = Mat::zeros(n, n);
            self.rhs = Mat::zeros(n, 1);
            self.scratch = MemBuffer::new(factor::cholesky_in_place_scratch::<f64>(
                n,
                Par::Seq,
                Default::default(),
            ));
        }
    }

    /// Factors the leading `n x n` block of `a` (only its lower triangle is read).
    pub fn factor(&mut self, a: &DMatrix<f64>, n: usize) -> Result<(), NotPositiveDefinite> {
        self.reserve(n);
        self.dim = n;
        let src = a.as_slice();
        let rows = a.nrows();
        for j in 0..n {
            let col = &mut self.l.col_as_slice_mut(j)[..n];
            col[..j].fill(0.0);
            col[j..].copy_from_slice(&src[j * rows + j..j * rows + n]);
        }
        let l = self.l.as_mut().submatrix_mut(0, 0, n, n);
        factor::cholesky_in_place(
            l,
            Default::default(),
            Par::Seq,
            MemStack::new(&mut self.scratch),
            Default::default(),
        )
        .map(|_| ())
        .map_err(|_| NotPositiveDefinite)
    }

    /// The diagonal of the trailing `k x k` block of `A^-1` for the last factored `A = L L^T`
    /// (`k <= K`; entries past `k` are 1): `L^-1` is lower triangular, so that block is
    /// `(L22 L22^T)^-1` with `L22` the trailing block of `L`, and no full solve is needed.
    pub fn trailing_inverse_diagonal<const K: usize>(&self, k: usize) -> [f64; K] {
        let n = self.dim;
        debug_assert!(k <= K && k <= n);
        let o = n - k;
        // L22 padded with the identity to K x K: the padding inverts to itself.
        let l22 = nalgebra::SMatrix::<f64, K, K>::from_fn(|i, j| match (i < k, j < k) {
            (true, true) if i >= j => self.l[(o + i, o + j)],
            (false, false) if i == j => 1.0,
            _ => 0.0,
        });
        let mut x = nalgebra::SMatrix::<f64, K, K>::identity();
        let mut out = [f64::NAN; K];
        if l22.solve_lower_triangular_mut(&mut x) {
            // (L22 L22^T)^-1 = X^T X with X = L22^-1.
            for (i, d) in out.iter_mut().enumerate() {
                *d = x.column(i).norm_squared();
            }
        }
        out
    }

    /// Solves `A x = b` in place for the last factored `A`.
    pub fn solve_in_place(&mut self, b: &mut [f64]) {
        let n = self.dim;
        debug_assert_eq!(b.len(), n);
        for (i, v) in b.iter().enumerate() {
            self.rhs[(i, 0)] = *v;
        }
        let l = self.l.as_ref().submatrix(0, 0, n, n);
        let rhs = self.rhs.as_mut().submatrix_mut(0, 0, n, 1);
        solve::solve_in_place_with_conj(
            l,
            Conj::No,
            rhs,
            Par::Seq,
            MemStack::new(&mut MemBuffer::new(faer::dyn_stack::StackReq::EMPTY)),
        );
        for (i, v) in b.iter_mut().enumerate() {
            *v = self.rhs[(i, 0)];
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn trailing_inverse_diagonal_matches_the_inverse() {
        let n = 9;
        let b = DMatrix::from_fn(n, n, |i, j| ((i * 7 + j * 3) % 11) as f64 / 11.0 - 0.4);
        let a = &b * b.transpose() + DMatrix::identity(n, n);
        let mut c = DenseCholesky::default();
        c.factor(&a, n).unwrap();
        let d6: [f64; 6] = c.trailing_inverse_diagonal(4);
        let d = &d6[..4];
        let inv = a.clone().try_inverse().unwrap();
        for (i, v) in d.iter().enumerate() {
            let want = inv[(n - 4 + i, n - 4 + i)];
            assert!(
                (v - want).abs() < 1e-12 * want.abs().max(1.0),
                "{i}: {v} vs {want}"
            );
        }
    }

    #[test]
    fn solves_a_spd_system_and_refuses_an_indefinite_one() {
        let n = 40;
        let m = DMatrix::<f64>::from_fn(n, n, |i, j| ((i * 7 + j * 13) % 11) as f64 - 5.0);
        let a = &m * m.transpose() + DMatrix::identity(n, n);
        let x = nalgebra::DVector::<f64>::from_fn(n, |i, _| i as f64 * 0.1 - 1.0);
        let b = &a * &x;
        let mut c = DenseCholesky::default();
        c.factor(&a, n).unwrap();
        let mut sol: Vec<f64> = b.iter().copied().collect();
        c.solve_in_place(&mut sol);
        for i in 0..n {
            assert!((sol[i] - x[i]).abs() < 1e-8, "{i}: {} vs {}", sol[i], x[i]);
        }
        let mut bad = a.clone();
        bad[(3, 3)] = -1.0;
        assert!(c.factor(&bad, n).is_err());
    }
}
