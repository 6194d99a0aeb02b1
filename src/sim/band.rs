//! Symmetric positive definite band matrices and their Cholesky solve, for the spline's normal
//! equations: a cubic B-spline couples only 4 neighbouring control points, so its least-squares
//! system has half-bandwidth 3 and needs `O(n)` storage and time instead of a dense `n x n`
//! matrix. Neither nalgebra nor faer has a band solver; a general sparse Cholesky would order
//! the arithmetic differently, and with it the last bits of every simulated trajectory.

use nalgebra::DMatrix;

/// A symmetric matrix whose entries vanish farther than `w` from the diagonal; only the lower
/// band is stored, row by row: row `i` holds `A[i][i - w ..= i]` (the first rows' entries left
/// of column 0 are unused zeros).
#[derive(Debug, Clone, PartialEq)]
pub struct SymmetricBand {
    n: usize,
    w: usize,
    data: Vec<f64>,
}

impl SymmetricBand {
    /// The `n x n` zero matrix of half-bandwidth `w`.
    pub fn zeros(n: usize, w: usize) -> Self {
        SymmetricBand {
            n,
            w,
            data: vec![0.0; n * (w + 1)],
        }
    }

    /// Order of the matrix.
    pub fn n(&self) -> usize {
        self.n
    }

    /// Numbers stored: `n * (w + 1)`.
    pub fn storage_len(&self) -> usize {
        self.data.len()
    }

    /// Index of the lower-band entry `(i, k)`, `k <= i <= k + w`.
    fn index(&self, i: usize, k: usize) -> usize {
        debug_assert!(k <= i && i - k <= self.w && i < self.n);
        i * (self.w + 1) + self.w + k - i
    }

    /// Entry `(i, k)` of the lower band.
    fn at(&self, i: usize, k: usize) -> f64 {
        self.data[self.index(i, k)]
    }

    /// Adds `v` to the entry `(i, k)` of the lower band (and so to its mirror `(k, i)`).
    pub fn add_lower(&mut self, i: usize, k: usize, v: f64) {
        let at = self.index(i, k);
        self.data[at] += v;
    }

    /// Solves `A x = b` for every column of `rhs` in place, by a Cholesky factorisation
    /// `A = L L^T` that overwrites the band with `L`. None when `A` is not positive definite.
    pub fn cholesky_solve(&mut self, rhs: &mut DMatrix<f64>) -> Option<()> {
        let (n, w) = (self.n, self.w);
        for j in 0..n {
            let lo = j.saturating_sub(w);
            let mut d = self.at(j, j);
            for k in lo..j {
                d -= self.at(j, k) * self.at(j, k);
            }
            if d <= 0.0 {
                return None;
            }
            let d = d.sqrt();
            let jj = self.index(j, j);
            self.data[jj] = d;
            for i in j + 1..(j + w + 1).min(n) {
                let mut s = self.at(i, j);
                for k in i.saturating_sub(w).max(lo)..j {
                    s -= self.at(i, k) * self.at(j, k);
                }
                let ij = self.index(i, j);
                self.data[ij] = s / d;
            }
        }
        for c in 0..rhs.ncols() {
            for i in 0..n {
                let mut s = rhs[(i, c)];
                for k in i.saturating_sub(w)..i {
                    s -= self.at(i, k) * rhs[(k, c)];
                }
                rhs[(i, c)] = s / self.at(i, i);
            }
            for i in (0..n).rev() {
                let mut s = rhs[(i, c)];
                for k in i + 1..(i + w + 1).min(n) {
                    s -= self.at(k, i) * rhs[(k, c)];
                }
                rhs[(i, c)] = s / self.at(i, i);
            }
        }
        Some(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn solves_like_the_dense_cholesky() {
        let (n, w) = (12, 3);
        let mut dense = DMatrix::<f64>::zeros(n, n);
        let mut band = SymmetricBand::zeros(n, w);
        for i in 0..n {
            dense[(i, i)] = 4.0 + i as f64 * 0.1;
            band.add_lower(i, i, dense[(i, i)]);
            for k in 1..=w {
                if i + k < n {
                    let v = 0.3 / k as f64;
                    dense[(i, i + k)] = v;
                    dense[(i + k, i)] = v;
                    band.add_lower(i + k, i, v);
                }
            }
        }
        assert_eq!(band.storage_len(), n * (w + 1));
        let b = DMatrix::from_fn(n, 2, |i, j| (i + 3 * j) as f64 - 5.0);
        let want = dense.cholesky().unwrap().solve(&b);
        let mut x = b.clone();
        band.cholesky_solve(&mut x).unwrap();
        assert!((x - want).abs().max() < 1e-12);
    }

    #[test]
    fn refuses_a_matrix_that_is_not_positive_definite() {
        let mut band = SymmetricBand::zeros(3, 1);
        band.add_lower(0, 0, 1.0);
        band.add_lower(1, 0, 2.0);
        band.add_lower(1, 1, 1.0);
        band.add_lower(2, 2, 1.0);
        let mut x = DMatrix::<f64>::from_element(3, 1, 1.0);
        assert!(band.cholesky_solve(&mut x).is_none());
    }
}
