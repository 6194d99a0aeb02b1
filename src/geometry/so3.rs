//! SO(3) helpers for IMU preintegration and the estimator: `Exp`/`Log`, `skew` and the right
//! Jacobian with its inverse.
//!
//! Conventions: Hamilton quaternions (`nalgebra::UnitQuaternion`); rotation vectors `phi` in
//! radians (axis times angle); perturbations are on the right, `R Exp(dphi)`. The right Jacobian
//! `Jr(phi)` is the one for which `Exp(phi + d) ~= Exp(phi) Exp(Jr(phi) d)` to first order, and
//! `Log(Exp(phi) Exp(d)) ~= phi + Jr^-1(phi) d` (Forster et al., T-RO 2017, eqs. 7-9).
//!
//! Every closed form has a Taylor branch below [`SMALL_ANGLE`]: the closed forms divide
//! differences of nearly equal numbers by powers of the angle and lose digits near zero, and the
//! estimator evaluates them at zero all the time (a vehicle at rest, a converged residual).

use nalgebra::{Matrix3, Quaternion, UnitQuaternion, Vector3};

/// Below this angle (rad) the Taylor series replace the closed forms. Three terms are kept, so
/// the truncation error is below `SMALL_ANGLE^6 / 5040 ~ 2e-16` relative.
pub const SMALL_ANGLE: f64 = 1e-2;

/// `Log`'s Taylor branch threshold on `|q.imag|` (`atan2(n, w) / n` itself loses nothing
/// until `n` is zero, so a tiny threshold suffices).
const LOG_SMALL: f64 = 1e-4;

/// The skew-symmetric matrix `[v]x` with `[v]x w = v x w`.
pub fn skew(v: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -v.z, v.y, v.z, 0.0, -v.x, -v.y, v.x, 0.0)
}

/// `Exp(phi)`: the rotation by `|phi|` radians about `phi / |phi|`.
pub fn exp(phi: &Vector3<f64>) -> UnitQuaternion<f64> {
    let theta2 = phi.norm_squared();
    let theta = theta2.sqrt();
    // q = (cos(theta/2), sin(theta/2)/theta * phi)
    let (w, k) = if theta < SMALL_ANGLE {
        (
            1.0 - theta2 / 8.0 + theta2 * theta2 / 384.0,
            0.5 - theta2 / 48.0 + theta2 * theta2 / 3840.0,
        )
    } else {
        let (s, c) = (0.5 * theta).sin_cos();
        (c, s / theta)
    };
    UnitQuaternion::new_normalize(Quaternion::new(w, k * phi.x, k * phi.y, k * phi.z))
}

/// `Log(q)`: the rotation vector of `q` with angle in `[0, pi]` (the shorter of `q` and `-q`).
pub fn log(q: &UnitQuaternion<f64>) -> Vector3<f64> {
    let (mut w, mut v) = (q.w, q.imag());
    if w < 0.0 {
        w = -w;
        v = -v;
    }
    let n = v.norm();
    if n < LOG_SMALL {
        // theta = 2 atan(n / w); theta / n = 2/w (1 - n^2/(3 w^2) + n^4/(5 w^4)).
        let r2 = (n / w).powi(2);
        v * (2.0 / w * (1.0 - r2 / 3.0 + r2 * r2 / 5.0))
    } else {
        v * (2.0 * n.atan2(w) / n)
    }
}

/// `Jr(phi) = I - (1 - cos t)/t^2 [phi]x + (t - sin t)/t^3 [phi]x^2`, `t = |phi|`.
pub fn right_jacobian(phi: &Vector3<f64>) -> Matrix3<f64> {
    let t2 = phi.norm_squared();
    let t = t2.sqrt();
    let (a, b) = if t < SMALL_ANGLE {
        (
            0.5 - t2 / 24.0 + t2 * t2 / 720.0,
            1.0 / 6.0 - t2 / 120.0 + t2 * t2 / 5040.0,
        )
    } else {
        ((1.0 - t.cos()) / t2, (t - t.sin()) / (t2 * t))
    };
    let k = skew(phi);
    Matrix3::identity() - k * a + k * k * b
}

/// `Jr^-1(phi) = I + [phi]x / 2 + (1/t^2 - (1 + cos t) / (2 t sin t)) [phi]x^2`.
///
/// Singular at `t = 2 pi` only; residual rotations stay far below that.
pub fn right_jacobian_inv(phi: &Vector3<f64>) -> Matrix3<f64> {
    let t2 = phi.norm_squared();
    let t = t2.sqrt();
    let c = if t < SMALL_ANGLE {
        1.0 / 12.0 + t2 / 720.0 + t2 * t2 / 30240.0
    } else {
        1.0 / t2 - (1.0 + t.cos()) / (2.0 * t * t.sin())
    };
    let k = skew(phi);
    Matrix3::identity() + k * 0.5 + k * k * c
}

#[cfg(test)]
mod tests {
    use super::*;

    fn vectors() -> Vec<Vector3<f64>> {
        let mut out = vec![
            Vector3::zeros(),
            Vector3::new(1e-12, -2e-12, 3e-13),
            Vector3::new(1e-6, 2e-7, -3e-6),
            Vector3::new(3e-3, -4e-3, 5e-3),
            Vector3::new(SMALL_ANGLE * 0.999, 0.0, 0.0),
            Vector3::new(0.0, SMALL_ANGLE * 1.001, 0.0),
            Vector3::new(0.3, -0.2, 0.1),
            Vector3::new(1.0, 2.0, -0.5),
            Vector3::new(0.0, 0.0, 3.1),
        ];
        out.push(Vector3::new(-2.0, 0.5, 1.2).normalize() * 2.5);
        out
    }

    #[test]
    fn skew_is_the_cross_product() {
        let a = Vector3::new(0.3, -1.2, 2.0);
        let b = Vector3::new(-0.7, 0.4, 0.9);
        assert!((skew(&a) * b - a.cross(&b)).norm() < 1e-15);
        assert!((skew(&a) + skew(&a).transpose()).norm() == 0.0);
    }

    #[test]
    fn exp_matches_nalgebra_and_log_inverts_it() {
        for phi in vectors() {
            let q = exp(&phi);
            let reference = UnitQuaternion::from_scaled_axis(phi);
            assert!((q.coords - reference.coords).norm() < 1e-15, "{phi:?}");
            let back = log(&q);
            assert!(
                (back - phi).norm() <= 1e-14 * phi.norm().max(1e-300) + 1e-300,
                "{phi:?} -> {back:?}"
            );
            // log picks the short way round for -q too.
            let neg = UnitQuaternion::new_unchecked(-q.into_inner());
            assert!((log(&neg) - phi).norm() <= 1e-14 * phi.norm() + 1e-300);
        }
    }

    #[test]
    fn small_angle_branches_are_continuous() {
        let axis = Vector3::new(0.48, -0.6, 0.64);
        let lo = axis * (SMALL_ANGLE * (1.0 - 1e-9));
        let hi = axis * (SMALL_ANGLE * (1.0 + 1e-9));
        // Just below the threshold the Taylor series must agree with the closed forms.
        let t = lo.norm();
        let k = skew(&lo);
        let jr_closed = Matrix3::identity() - k * ((1.0 - t.cos()) / (t * t))
            + k * k * ((t - t.sin()) / t.powi(3));
        let jinv_closed = Matrix3::identity()
            + k * 0.5
            + k * k * (1.0 / (t * t) - (1.0 + t.cos()) / (2.0 * t * t.sin()));
        assert!((right_jacobian(&lo) - jr_closed).norm() < 1e-13);
        assert!((right_jacobian_inv(&lo) - jinv_closed).norm() < 1e-13);
        let (s, c) = (0.5 * t).sin_cos();
        let q_closed = Quaternion::new(c, s / t * lo.x, s / t * lo.y, s / t * lo.z);
        assert!((exp(&lo).into_inner() - q_closed).norm() < 1e-16);
        let (ql, qh) = (exp(&lo), exp(&hi));
        assert!((log(&ql) - lo).norm() < 1e-15 && (log(&qh) - hi).norm() < 1e-15);
        assert!((ql.coords - qh.coords).norm() < 1e-10);
        // Log's own branch point.
        let t = 2.0 * LOG_SMALL;
        for phi in [axis * (t * (1.0 - 1e-9)), axis * (t * (1.0 + 1e-9))] {
            assert!((log(&exp(&phi)) - phi).norm() < 1e-18);
        }
    }

    #[test]
    fn right_jacobian_matches_finite_differences() {
        let h = 1e-6;
        for phi in vectors() {
            let jr = right_jacobian(&phi);
            let q = exp(&phi);
            let mut num = Matrix3::zeros();
            for k in 0..3 {
                let mut d = Vector3::zeros();
                d[k] = h;
                let plus = log(&(q.inverse() * exp(&(phi + d))));
                let minus = log(&(q.inverse() * exp(&(phi - d))));
                num.set_column(k, &((plus - minus) / (2.0 * h)));
            }
            assert!((num - jr).norm() < 1e-8, "{phi:?}: {num} vs {jr}");
        }
    }

    #[test]
    fn inverse_right_jacobian_inverts_and_linearises_log() {
        let h = 1e-6;
        for phi in vectors() {
            let jinv = right_jacobian_inv(&phi);
            assert!((jinv * right_jacobian(&phi) - Matrix3::identity()).norm() < 1e-12);
            let q = exp(&phi);
            let mut num = Matrix3::zeros();
            for k in 0..3 {
                let mut d = Vector3::zeros();
                d[k] = h;
                let plus = log(&(q * exp(&d)));
                let minus = log(&(q * exp(&-d)));
                num.set_column(k, &((plus - minus) / (2.0 * h)));
            }
            assert!((num - jinv).norm() < 1e-7, "{phi:?}: {num} vs {jinv}");
        }
    }

    #[test]
    fn exp_of_zero_is_exactly_identity() {
        let q = exp(&Vector3::zeros());
        assert_eq!(q.into_inner(), Quaternion::identity());
        assert_eq!(log(&q), Vector3::zeros());
        assert_eq!(right_jacobian(&Vector3::zeros()), Matrix3::identity());
        assert_eq!(right_jacobian_inv(&Vector3::zeros()), Matrix3::identity());
    }
}
