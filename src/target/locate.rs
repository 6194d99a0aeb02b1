//! Box + range -> world point.

use nalgebra::{Isometry3, Point3, Vector2, Vector3};

use crate::geometry::Camera;

/// A box in pixels (distorted image), corners `(x1, y1)` top-left and `(x2, y2)` bottom-right.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BoxPx {
    pub x1: f64,
    pub y1: f64,
    pub x2: f64,
    pub y2: f64,
}

impl BoxPx {
    pub fn centre(&self) -> (f64, f64) {
        (0.5 * (self.x1 + self.x2), 0.5 * (self.y1 + self.y2))
    }
}

impl From<&crate::detector::Detection> for BoxPx {
    fn from(d: &crate::detector::Detection) -> Self {
        BoxPx {
            x1: d.x1 as f64,
            y1: d.y1 as f64,
            x2: d.x2 as f64,
            y2: d.y2 as f64,
        }
    }
}

/// The world position of a box centre at camera depth `z_m` (camera z, not range along the
/// ray, as the depth stream stores it): the pixel's ray from [`Camera::unproject`], scaled to
/// `z = z_m` in the camera optical frame, then `T_w_b * T_b_c`. `None` when the pixel does not
/// unproject or its ray does not point forward.
pub fn localise(
    camera: &Camera,
    b: &BoxPx,
    z_m: f64,
    t_w_b: &Isometry3<f64>,
    t_b_c: &Isometry3<f64>,
) -> Option<Vector3<f64>> {
    let (u, v) = b.centre();
    let ray = camera.unproject(&Vector2::new(u, v))?;
    if ray.z <= 1e-6 || !(z_m.is_finite() && z_m > 0.0) {
        return None;
    }
    let p_c = ray * (z_m / ray.z);
    Some((t_w_b * t_b_c * Point3::from(p_c)).coords)
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::UnitQuaternion;

    #[test]
    fn round_trip_through_the_euroc_camera() {
        let [cam0, _] = crate::sim::euroc_stereo();
        let camera = Camera::from_calibration(&cam0);
        let t_b_c = cam0.t_b_s;
        let t_w_b = Isometry3::from_parts(
            Vector3::new(1.0, -2.0, 1.5).into(),
            UnitQuaternion::from_euler_angles(0.1, -1.4, 0.7),
        );
        let t_w_c = t_w_b * t_b_c;
        for p_c in [
            Vector3::new(0.0, 0.0, 3.0),
            Vector3::new(0.8, -0.4, 4.5),
            Vector3::new(-1.0, 0.6, 2.0),
        ] {
            let uv = camera.project(&p_c).unwrap();
            let b = BoxPx {
                x1: uv.x - 20.0,
                y1: uv.y - 40.0,
                x2: uv.x + 20.0,
                y2: uv.y + 40.0,
            };
            let p_w = localise(&camera, &b, p_c.z, &t_w_b, &t_b_c).unwrap();
            let want = (t_w_c * Point3::from(p_c)).coords;
            assert!((p_w - want).norm() < 1e-6, "{p_w} vs {want}");
        }
        let b = BoxPx {
            x1: 0.0,
            y1: 0.0,
            x2: 10.0,
            y2: 10.0,
        };
        assert!(localise(&camera, &b, -1.0, &t_w_b, &t_b_c).is_none());
    }
}
