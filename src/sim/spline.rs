//! A C2 smoothing spline through recorded ground truth, so a real trajectory can drive the
//! simulator: uniform cubic B-splines fitted by regularised least squares to the positions and to
//! the (sign-continuous) quaternion components, the rotation being the normalised quaternion.
//!
//! Motion-capture poses jitter by millimetres at 100-200 Hz; differentiating them twice would give
//! accelerations of tens of m/s^2. The knot spacing and the second-difference penalty set how much
//! of that jitter the spline keeps.

use nalgebra::{DMatrix, Quaternion, UnitQuaternion, Vector3};

use super::band::SymmetricBand;
use super::motion::Motion;
use crate::dataset::Trajectory;

/// Uniform cubic B-spline basis weights and their first two derivatives at fraction `s`.
fn basis(s: f64) -> ([f64; 4], [f64; 4], [f64; 4]) {
    let s2 = s * s;
    let s3 = s2 * s;
    let b = [
        (1.0 - s).powi(3) / 6.0,
        (3.0 * s3 - 6.0 * s2 + 4.0) / 6.0,
        (-3.0 * s3 + 3.0 * s2 + 3.0 * s + 1.0) / 6.0,
        s3 / 6.0,
    ];
    let db = [
        -(1.0 - s).powi(2) / 2.0,
        (3.0 * s2 - 4.0 * s) / 2.0,
        (-3.0 * s2 + 2.0 * s + 1.0) / 2.0,
        s2 / 2.0,
    ];
    let ddb = [1.0 - s, 3.0 * s - 2.0, -3.0 * s + 1.0, s];
    (b, db, ddb)
}

/// Half-bandwidth of the normal equations: a sample weighs 4 neighbouring control points.
const BAND: usize = 3;

/// The regularised least-squares system of the fit over `segments` knot intervals: `A^T A`
/// (plus `lambda` times the second-difference penalty) as a band, and `A^T b` for the 7 columns.
fn normal_equations(
    times: &[f64],
    rows: &[[f64; 7]],
    segments: usize,
    knot_s: f64,
    smoothing: f64,
) -> (SymmetricBand, DMatrix<f64>) {
    let m = segments + 3;
    let mut ata = SymmetricBand::zeros(m, BAND);
    let mut atb = DMatrix::<f64>::zeros(m, 7);
    for (t, row) in times.iter().zip(rows) {
        let u = (t / knot_s).min(segments as f64 - 1e-9);
        let i = u.floor() as usize;
        let (b, _, _) = basis(u - i as f64);
        for r in 0..4 {
            for c in 0..=r {
                ata.add_lower(i + r, i + c, b[r] * b[c]);
            }
            for k in 0..7 {
                atb[(i + r, k)] += b[r] * row[k];
            }
        }
    }
    let lambda = smoothing * times.len() as f64 / segments as f64;
    for j in 1..m - 1 {
        let idx = [j - 1, j, j + 1];
        let w = [1.0, -2.0, 1.0];
        for r in 0..3 {
            for c in 0..=r {
                ata.add_lower(idx[r], idx[c], lambda * w[r] * w[c]);
            }
        }
    }
    (ata, atb)
}

/// A fitted trajectory; time 0 is the first pose of the recording.
pub struct SplineMotion {
    knot_s: f64,
    /// Control points: columns x, y, z, qw, qx, qy, qz.
    ctrl: DMatrix<f64>,
    duration_s: f64,
    /// Absolute time of t = 0, ns.
    pub t0_ns: i64,
}

/// Why a recorded trajectory cannot be fitted.
#[derive(Debug, thiserror::Error)]
pub enum SplineError {
    #[error(
        "the trajectory needs at least 8 poses over at least 0.5 s, got {poses} over {span_s:.3} s"
    )]
    TooShort { poses: usize, span_s: f64 },
    #[error("the smoothing spline fit is singular (a gap longer than the knot spacing?)")]
    Singular,
}

impl SplineMotion {
    /// Fits `traj` (optionally cropped to its first `seconds`) with knots every `knot_s` seconds
    /// and second-difference penalty `smoothing` (relative to the data weight per knot interval).
    pub fn fit(
        traj: &Trajectory,
        seconds: Option<f64>,
        knot_s: f64,
        smoothing: f64,
    ) -> Result<Self, SplineError> {
        let t0 = traj.stamps_ns.first().copied().unwrap_or(0);
        let mut times = Vec::new();
        let mut rows: Vec<[f64; 7]> = Vec::new();
        let mut prev: Option<Quaternion<f64>> = None;
        for (t, p) in traj.stamps_ns.iter().zip(&traj.poses) {
            let ts = (t - t0) as f64 * 1e-9;
            if seconds.is_some_and(|s| ts > s) {
                break;
            }
            let mut q = *p.rotation.quaternion();
            if prev.is_some_and(|pq| pq.dot(&q) < 0.0) {
                q = -q;
            }
            prev = Some(q);
            let v = p.translation.vector;
            times.push(ts);
            rows.push([v.x, v.y, v.z, q.w, q.i, q.j, q.k]);
        }
        let span = times.last().copied().unwrap_or(0.0);
        if times.len() < 8 || span < 0.5 {
            return Err(SplineError::TooShort {
                poses: times.len(),
                span_s: span,
            });
        }
        let segments = (span / knot_s).ceil().max(1.0) as usize;
        let (mut ata, mut atb) = normal_equations(&times, &rows, segments, knot_s, smoothing);
        ata.cholesky_solve(&mut atb).ok_or(SplineError::Singular)?;
        Ok(SplineMotion {
            knot_s,
            ctrl: atb,
            duration_s: span,
            t0_ns: t0,
        })
    }

    /// Columns `cols` of value, first and second derivative at `t`.
    fn eval(&self, t: f64, col0: usize, n: usize) -> ([f64; 4], [f64; 4], [f64; 4]) {
        let segments = self.ctrl.nrows() - 3;
        let u = (t.clamp(0.0, self.duration_s) / self.knot_s).min(segments as f64 - 1e-9);
        let i = u.floor() as usize;
        let (b, db, ddb) = basis(u - i as f64);
        let (mut v, mut d, mut dd) = ([0.0; 4], [0.0; 4], [0.0; 4]);
        for k in 0..n {
            for r in 0..4 {
                let c = self.ctrl[(i + r, col0 + k)];
                v[k] += b[r] * c;
                d[k] += db[r] * c / self.knot_s;
                dd[k] += ddb[r] * c / (self.knot_s * self.knot_s);
            }
        }
        (v, d, dd)
    }
}

impl Motion for SplineMotion {
    fn duration(&self) -> f64 {
        self.duration_s
    }

    fn translational(&self, t: f64) -> (Vector3<f64>, Vector3<f64>, Vector3<f64>) {
        let (v, d, dd) = self.eval(t, 0, 3);
        (
            Vector3::new(v[0], v[1], v[2]),
            Vector3::new(d[0], d[1], d[2]),
            Vector3::new(dd[0], dd[1], dd[2]),
        )
    }

    fn rotation(&self, t: f64) -> UnitQuaternion<f64> {
        let (q, _, _) = self.eval(t, 3, 4);
        UnitQuaternion::from_quaternion(Quaternion::new(q[0], q[1], q[2], q[3]))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Isometry3, Translation3};

    #[test]
    fn fits_a_smooth_trajectory_and_its_derivatives() {
        let mut traj = Trajectory::default();
        for k in 0..=400 {
            let t = k as f64 * 0.005;
            let p = Vector3::new(t.sin(), (0.5 * t).cos(), 0.1 * t * t);
            let q = UnitQuaternion::from_euler_angles(0.1 * t, 0.2 * t.sin(), 0.3 * t);
            traj.push(
                (t * 1e9) as i64,
                Isometry3::from_parts(Translation3::from(p), q),
            );
        }
        let s = SplineMotion::fit(&traj, None, 0.1, 1e-6).unwrap();
        assert!((s.duration() - 2.0).abs() < 1e-9);
        for t in [0.3, 1.0, 1.7] {
            let (p, v, a) = s.translational(t);
            assert!((p - Vector3::new(t.sin(), (0.5 * t).cos(), 0.1 * t * t)).norm() < 1e-5);
            assert!((v - Vector3::new(t.cos(), -0.5 * (0.5 * t).sin(), 0.2 * t)).norm() < 1e-3);
            assert!((a - Vector3::new(-t.sin(), -0.25 * (0.5 * t).cos(), 0.2)).norm() < 2e-2);
            let q = UnitQuaternion::from_euler_angles(0.1 * t, 0.2 * t.sin(), 0.3 * t);
            assert!(s.rotation(t).angle_to(&q) < 1e-5);
        }
        let cropped = SplineMotion::fit(&traj, Some(1.0), 0.1, 1e-6).unwrap();
        assert!((cropped.duration() - 1.0).abs() < 1e-9);
    }

    /// Twenty minutes at 100 Hz: the system is a band of 4 numbers per control point (a dense
    /// one would hold 12003^2, over 1 GB), and the fit still follows the path.
    #[test]
    fn a_twenty_minute_recording_fits_in_a_band() {
        let rate = 100.0;
        let n = (20.0 * 60.0 * rate) as usize;
        let path = |t: f64| {
            Vector3::new(
                (0.1 * t).sin(),
                (0.07 * t).cos(),
                1.0 + 0.2 * (0.3 * t).sin(),
            )
        };
        let mut traj = Trajectory::default();
        for k in 0..=n {
            let t = k as f64 / rate;
            let q = UnitQuaternion::from_euler_angles(0.0, 0.0, 0.05 * t);
            traj.push(
                (t * 1e9).round() as i64,
                Isometry3::from_parts(Translation3::from(path(t)), q),
            );
        }
        let times: Vec<f64> = (0..=n).map(|k| k as f64 / rate).collect();
        let rows: Vec<[f64; 7]> = times
            .iter()
            .map(|&t| {
                let p = path(t);
                [p.x, p.y, p.z, 1.0, 0.0, 0.0, 0.0]
            })
            .collect();
        let segments = 12_000;
        let (ata, atb) = normal_equations(&times, &rows, segments, 0.1, 1e-3);
        assert_eq!(ata.n(), segments + 3);
        assert_eq!(ata.storage_len(), (segments + 3) * (BAND + 1));
        assert_eq!(atb.len(), (segments + 3) * 7);
        let s = SplineMotion::fit(&traj, None, 0.1, 1e-3).unwrap();
        assert!((s.duration() - 1200.0).abs() < 1e-9);
        for t in [1.0, 600.0, 1199.0] {
            assert!((s.translational(t).0 - path(t)).norm() < 1e-4, "at {t} s");
        }
    }
}
