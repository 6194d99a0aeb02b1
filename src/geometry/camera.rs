//! Camera projection models: pinhole with radial-tangential distortion and Kannala-Brandt
//! equidistant fisheye, built from a [`CameraCalibration`].
//!
//! Points are in the camera optical frame (x right, y down, z forward), pixels have their origin
//! at the centre of the top-left pixel (OpenCV's and Kalibr's convention). Unprojection inverts
//! the distortion by Newton's method to 1e-10 in normalised coordinates.

use nalgebra::{Matrix2, Matrix2x3, Vector2, Vector3};

use crate::calib::{CameraCalibration, Distortion, Intrinsics};

/// Newton iterations allowed when inverting the distortion; real lenses converge in 3-6.
const MAX_NEWTON: usize = 30;
/// Convergence threshold in normalised image coordinates (the issue asks for 1e-10).
const NEWTON_TOL: f64 = 1e-12;

/// A camera model with its image size.
#[derive(Debug, Clone, PartialEq)]
pub struct Camera {
    pub width: u32,
    pub height: u32,
    pub k: Intrinsics,
    pub distortion: Distortion,
}

impl Camera {
    pub fn from_calibration(c: &CameraCalibration) -> Self {
        Camera {
            width: c.width,
            height: c.height,
            k: c.intrinsics,
            distortion: c.distortion,
        }
    }

    /// Whether a pixel lies inside the image (with `margin` pixels kept clear of the border).
    pub fn in_image(&self, uv: &Vector2<f64>, margin: f64) -> bool {
        uv.x >= margin
            && uv.y >= margin
            && uv.x <= self.width as f64 - 1.0 - margin
            && uv.y <= self.height as f64 - 1.0 - margin
    }

    /// Projects a camera-frame point to pixels; `None` when the model cannot see it (behind a
    /// pinhole camera, or beyond the fisheye model's valid field of view).
    pub fn project(&self, p: &Vector3<f64>) -> Option<Vector2<f64>> {
        self.project_with_jacobian(p).map(|(uv, _)| uv)
    }

    /// Projection and its Jacobian d(u, v) / d(x, y, z).
    pub fn project_with_jacobian(
        &self,
        p: &Vector3<f64>,
    ) -> Option<(Vector2<f64>, Matrix2x3<f64>)> {
        let k = &self.k;
        let f = Matrix2::new(k.fx, 0.0, 0.0, k.fy);
        let c = Vector2::new(k.cx, k.cy);
        match self.distortion {
            Distortion::RadialTangential { .. } => {
                if p.z <= 1e-9 {
                    return None;
                }
                let iz = 1.0 / p.z;
                let m = Vector2::new(p.x * iz, p.y * iz);
                let (d, jd) = self.distort_radtan(&m);
                // dm/dp for m = (x/z, y/z).
                let jm = Matrix2x3::new(iz, 0.0, -p.x * iz * iz, 0.0, iz, -p.y * iz * iz);
                Some((f * d + c, f * jd * jm))
            }
            Distortion::Equidistant { k1, k2, k3, k4 } => {
                let r2 = p.x * p.x + p.y * p.y;
                let r = r2.sqrt();
                let theta = r.atan2(p.z);
                let t2 = theta * theta;
                let poly = 1.0 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4)));
                let theta_d = theta * poly;
                let dthetad_dtheta =
                    1.0 + t2 * (3.0 * k1 + t2 * (5.0 * k2 + t2 * (7.0 * k3 + t2 * 9.0 * k4)));
                // Where the polynomial stops increasing the model folds back on itself: no
                // longer a valid lens, so points there are not visible.
                if dthetad_dtheta <= 0.0 {
                    return None;
                }
                if r < 1e-12 {
                    // On the axis: theta_d / r -> 1 / z.
                    if p.z <= 0.0 {
                        return None;
                    }
                    let s = 1.0 / p.z;
                    let uv = Vector2::new(k.fx * p.x * s + k.cx, k.fy * p.y * s + k.cy);
                    let j = Matrix2x3::new(k.fx * s, 0.0, 0.0, 0.0, k.fy * s, 0.0);
                    return Some((uv, j));
                }
                let s = theta_d / r;
                let m = Vector2::new(p.x * s, p.y * s);
                // d theta / d p and d r / d p.
                let n2 = r2 + p.z * p.z;
                let dtheta = Vector3::new(p.z * p.x / (r * n2), p.z * p.y / (r * n2), -r / n2);
                let dr = Vector3::new(p.x / r, p.y / r, 0.0);
                // s = theta_d(theta) / r  =>  ds = (theta_d' dtheta) / r - theta_d / r^2 dr.
                let ds = dtheta * (dthetad_dtheta / r) - dr * (theta_d / r2);
                let mut jm = Matrix2x3::new(s, 0.0, 0.0, 0.0, s, 0.0);
                for c in 0..3 {
                    jm[(0, c)] += p.x * ds[c];
                    jm[(1, c)] += p.y * ds[c];
                }
                Some((f * m + c, f * jm))
            }
        }
    }

    /// Radial-tangential distortion of normalised coordinates and its 2x2 Jacobian.
    fn distort_radtan(&self, m: &Vector2<f64>) -> (Vector2<f64>, Matrix2<f64>) {
        let Distortion::RadialTangential { k1, k2, p1, p2 } = self.distortion else {
            unreachable!("called for radial-tangential only")
        };
        let (x, y) = (m.x, m.y);
        let r2 = x * x + y * y;
        let radial = 1.0 + r2 * (k1 + k2 * r2);
        let d = Vector2::new(
            x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x),
            y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y,
        );
        let dradial = 2.0 * k1 + 4.0 * k2 * r2; // d radial / d r2 * 2
        let j = Matrix2::new(
            radial + x * x * dradial + 2.0 * p1 * y + 6.0 * p2 * x,
            x * y * dradial + 2.0 * p1 * x + 2.0 * p2 * y,
            x * y * dradial + 2.0 * p1 * x + 2.0 * p2 * y,
            radial + y * y * dradial + 6.0 * p1 * y + 2.0 * p2 * x,
        );
        (d, j)
    }

    /// Undistorted normalised coordinates (x/z, y/z) of a pixel: what epipolar geometry and the
    /// estimator use. `None` if the inversion does not converge or the ray points backwards.
    pub fn undistort_normalized(&self, uv: &Vector2<f64>) -> Option<Vector2<f64>> {
        let b = self.unproject(uv)?;
        (b.z > 1e-9).then(|| Vector2::new(b.x / b.z, b.y / b.z))
    }

    /// The viewing ray of a pixel as a unit vector in the camera frame.
    pub fn unproject(&self, uv: &Vector2<f64>) -> Option<Vector3<f64>> {
        let k = &self.k;
        let md = Vector2::new((uv.x - k.cx) / k.fx, (uv.y - k.cy) / k.fy);
        if !(md.x.is_finite() && md.y.is_finite()) {
            return None;
        }
        match self.distortion {
            Distortion::RadialTangential { .. } => {
                // Newton on distort(m) = md, starting from the distorted point.
                let mut m = md;
                for _ in 0..MAX_NEWTON {
                    let (d, j) = self.distort_radtan(&m);
                    let step = j.try_inverse()? * (d - md);
                    m -= step;
                    if step.norm() < NEWTON_TOL {
                        return Some(Vector3::new(m.x, m.y, 1.0).normalize());
                    }
                }
                None
            }
            Distortion::Equidistant { k1, k2, k3, k4 } => {
                let theta_d = md.norm();
                if theta_d < 1e-15 {
                    return Some(Vector3::z());
                }
                let mut theta = theta_d;
                for _ in 0..MAX_NEWTON {
                    let t2 = theta * theta;
                    let f = theta * (1.0 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4)))) - theta_d;
                    let df =
                        1.0 + t2 * (3.0 * k1 + t2 * (5.0 * k2 + t2 * (7.0 * k3 + t2 * 9.0 * k4)));
                    if df <= 0.0 {
                        return None;
                    }
                    let step = f / df;
                    theta -= step;
                    if step.abs() < NEWTON_TOL {
                        if !(0.0..std::f64::consts::PI).contains(&theta) {
                            return None;
                        }
                        let (s, c) = theta.sin_cos();
                        let dir = md / theta_d;
                        return Some(Vector3::new(s * dir.x, s * dir.y, c));
                    }
                }
                None
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn euroc_cam0() -> Camera {
        Camera {
            width: 752,
            height: 480,
            k: Intrinsics {
                fx: 458.654,
                fy: 457.296,
                cx: 367.215,
                cy: 248.375,
            },
            distortion: Distortion::RadialTangential {
                k1: -0.28340811,
                k2: 0.07395907,
                p1: 0.00019359,
                p2: 1.76187114e-05,
            },
        }
    }

    /// A T265-like fisheye (Kalibr equidistant figures of that class of lens).
    fn fisheye() -> Camera {
        Camera {
            width: 848,
            height: 800,
            k: Intrinsics {
                fx: 286.18,
                fy: 286.39,
                cx: 416.94,
                cy: 403.75,
            },
            distortion: Distortion::Equidistant {
                k1: -0.0111,
                k2: 0.0476,
                k3: -0.0450,
                k4: 0.0085,
            },
        }
    }

    fn points() -> Vec<Vector3<f64>> {
        let mut v = Vec::new();
        for i in -4i32..=4 {
            for j in -3..=3 {
                v.push(Vector3::new(
                    0.2 * i as f64,
                    0.2 * j as f64 + 0.01,
                    1.0 + 0.1 * (i + j).abs() as f64,
                ));
            }
        }
        v
    }

    #[test]
    fn unproject_inverts_project() {
        for cam in [euroc_cam0(), fisheye()] {
            for p in points() {
                let uv = cam.project(&p).unwrap();
                let b = cam.unproject(&uv).unwrap();
                let err = (b - p.normalize()).norm();
                assert!(err < 1e-10, "{:?} {p:?}: {err}", cam.distortion);
                let back = cam.project(&b).unwrap();
                assert!((back - uv).norm() < 1e-8);
            }
            // Every pixel of the image unprojects and reprojects onto itself.
            for v in (0..cam.height).step_by(37) {
                for u in (0..cam.width).step_by(41) {
                    let uv = Vector2::new(u as f64, v as f64);
                    let b = cam.unproject(&uv).unwrap();
                    assert!(
                        (cam.project(&b).unwrap() - uv).norm() < 1e-8,
                        "pixel {uv:?}"
                    );
                }
            }
        }
    }

    #[test]
    fn fisheye_sees_beyond_90_degrees() {
        let cam = fisheye();
        let p = Vector3::new(1.0, 0.3, -0.1); // slightly behind the image plane
        let uv = cam.project(&p).unwrap();
        assert!((cam.unproject(&uv).unwrap() - p.normalize()).norm() < 1e-10);
        assert!(euroc_cam0().project(&p).is_none());
    }

    #[test]
    fn projection_jacobian_matches_finite_differences() {
        for cam in [euroc_cam0(), fisheye()] {
            let mut pts = points();
            pts.push(Vector3::new(0.0, 0.0, 2.0)); // on the optical axis
            pts.push(Vector3::new(1e-7, -2e-7, 1.5));
            for p in pts {
                let (_, j) = cam.project_with_jacobian(&p).unwrap();
                let h = 1e-6;
                for c in 0..3 {
                    let mut dp = Vector3::zeros();
                    dp[c] = h;
                    let num = (cam.project(&(p + dp)).unwrap() - cam.project(&(p - dp)).unwrap())
                        / (2.0 * h);
                    let err = (num - j.column(c)).norm();
                    assert!(
                        err < 1e-5 * (1.0 + num.norm()),
                        "{:?} {p:?} col {c}: {err}",
                        cam.distortion
                    );
                }
            }
        }
    }

    #[test]
    fn undistort_of_the_principal_point_is_the_axis() {
        let cam = euroc_cam0();
        let m = cam
            .undistort_normalized(&Vector2::new(cam.k.cx, cam.k.cy))
            .unwrap();
        assert!(m.norm() < 1e-9);
        assert!(cam.project(&Vector3::new(0.0, 0.0, -1.0)).is_none());
    }
}
