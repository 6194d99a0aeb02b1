//! The epipolar constraint `x2^T M x1 = 0` on undistorted normalised coordinates, shared by the
//! front end's fundamental-matrix RANSAC and the monocular initialisation's essential matrix.

use nalgebra::{Matrix3, SMatrix, SymmetricEigen, Vector3};

/// Linear eight-point estimate from correspondences `(x1, x2)`, before any constraint: the SVD
/// `(U, singular values, V^T)` of the least-squares `M`, so each caller projects it onto its own
/// manifold (rank 2 for F, singular values (1, 1, 0) for E). `None` with fewer than eight pairs.
pub fn eight_point_svd(
    pairs: impl Iterator<Item = ((f64, f64), (f64, f64))>,
) -> Option<(Matrix3<f64>, Vector3<f64>, Matrix3<f64>)> {
    let mut ata = SMatrix::<f64, 9, 9>::zeros();
    let mut n = 0;
    for (a, b) in pairs {
        let r = nalgebra::SVector::<f64, 9>::from([
            b.0 * a.0,
            b.0 * a.1,
            b.0,
            b.1 * a.0,
            b.1 * a.1,
            b.1,
            a.0,
            a.1,
            1.0,
        ]);
        ata += r * r.transpose();
        n += 1;
    }
    if n < 8 {
        return None;
    }
    let eig = SymmetricEigen::new(ata);
    let (k, _) = eig
        .eigenvalues
        .iter()
        .enumerate()
        .min_by(|a, b| a.1.total_cmp(b.1))?;
    let m = eig.eigenvectors.column(k);
    let m = Matrix3::new(m[0], m[1], m[2], m[3], m[4], m[5], m[6], m[7], m[8]);
    let svd = m.svd(true, true);
    Some((svd.u?, svd.singular_values, svd.v_t?))
}

/// Squared Sampson distance of a correspondence under `m` (normalised units).
pub fn sampson_sq(m: &Matrix3<f64>, a: (f64, f64), b: (f64, f64)) -> f64 {
    let x1 = Vector3::new(a.0, a.1, 1.0);
    let x2 = Vector3::new(b.0, b.1, 1.0);
    let mx1 = m * x1;
    let mtx2 = m.transpose() * x2;
    let e = x2.dot(&mx1);
    e * e / (mx1.x * mx1.x + mx1.y * mx1.y + mtx2.x * mtx2.x + mtx2.y * mtx2.y).max(1e-30)
}
