//! The target's range without a depth camera: the front end's stereo matches inside the box,
//! triangulated with the calibrated cam0 -> cam1 extrinsics, and their median depth.
//!
//! Frames: both bearings are undistorted normalised coordinates of their camera's optical frame;
//! depths are cam0 z, metres.

use std::collections::HashMap;

use nalgebra::{Isometry3, Vector3};

use super::BoxPx;
use crate::geometry::rays::closest_point_scales;
use crate::measurement::FrameFeatures;

/// One stereo-triangulated feature: cam0 pixel and cam0 depth.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StereoPoint {
    pub u: f32,
    pub v: f32,
    pub z: f64,
}

/// Depth in cam0 of the point nearest to the cam0 ray through `(x0, y0)` and the cam1 ray
/// through `(x1, y1)`; `t_c0_c1` maps cam1 into cam0. `None` when the rays are parallel or the
/// point lies behind either camera.
pub fn triangulate(x0: f64, y0: f64, x1: f64, y1: f64, t_c0_c1: &Isometry3<f64>) -> Option<f64> {
    closest_point_scales(
        &Vector3::zeros(),
        &Vector3::new(x0, y0, 1.0),
        &t_c0_c1.translation.vector,
        &(t_c0_c1.rotation * Vector3::new(x1, y1, 1.0)),
    )
    .map(|(s, _)| s)
}

/// Reused state: the cam1 matches of a frame by feature id.
#[derive(Default)]
pub struct StereoDepths {
    right: HashMap<u64, (f64, f64)>,
}

impl StereoDepths {
    /// The frame's stereo points (features seen by both cameras) into `out`.
    pub fn compute(
        &mut self,
        ff: &FrameFeatures,
        t_c0_c1: &Isometry3<f64>,
        out: &mut Vec<StereoPoint>,
    ) {
        out.clear();
        self.right.clear();
        for o in ff.obs.iter().filter(|o| o.cam == 1) {
            self.right.insert(o.id, (o.x, o.y));
        }
        for o in ff.obs.iter().filter(|o| o.cam == 0) {
            if let Some(&(x1, y1)) = self.right.get(&o.id)
                && let Some(z) = triangulate(o.x, o.y, x1, y1, t_c0_c1)
            {
                out.push(StereoPoint { u: o.u, v: o.v, z });
            }
        }
    }
}

/// Median depth of the stereo points inside the central `window` fraction of the box, within
/// `[min_m, max_m]`; `None` when fewer than `min_points` qualify.
pub fn median_stereo_depth(
    points: &[StereoPoint],
    b: &BoxPx,
    window: f64,
    min_m: f64,
    max_m: f64,
    min_points: usize,
) -> Option<f64> {
    let (cx, cy) = b.centre();
    let hw = 0.5 * window * (b.x2 - b.x1).abs();
    let hh = 0.5 * window * (b.y2 - b.y1).abs();
    let mut z: Vec<f64> = points
        .iter()
        .filter(|p| {
            (p.u as f64 - cx).abs() <= hw
                && (p.v as f64 - cy).abs() <= hh
                && p.z >= min_m
                && p.z <= max_m
        })
        .map(|p| p.z)
        .collect();
    if z.len() < min_points.max(1) {
        return None;
    }
    z.sort_by(f64::total_cmp);
    Some(z[z.len() / 2])
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::measurement::FeatureObs;
    use nalgebra::{Point3, Translation3, UnitQuaternion};

    #[test]
    fn triangulates_known_points_and_takes_the_box_median() {
        // cam1 0.11 m to the right of cam0, slightly rotated.
        let t_c0_c1 = Isometry3::from_parts(
            Translation3::new(0.11, 0.001, -0.002),
            UnitQuaternion::from_euler_angles(0.002, -0.003, 0.001),
        );
        let mut ff = FrameFeatures::default();
        let pts = [
            Point3::new(0.2, -0.1, 3.0),
            Point3::new(0.25, 0.05, 3.2),
            Point3::new(0.18, 0.0, 2.9),
            Point3::new(-1.5, 0.4, 8.0), // outside the box
        ];
        for (id, p) in pts.iter().enumerate() {
            let p1 = t_c0_c1.inverse_transform_point(p);
            let (x0, y0) = (p.x / p.z, p.y / p.z);
            let obs = |cam, x: f64, y: f64| FeatureObs {
                id: id as u64,
                cam,
                u: (460.0 * x + 376.0) as f32,
                v: (460.0 * y + 240.0) as f32,
                x,
                y,
                vx: 0.0,
                vy: 0.0,
                track_len: 1,
            };
            ff.obs.push(obs(0, x0, y0));
            ff.obs.push(obs(1, p1.x / p1.z, p1.y / p1.z));
            let z = triangulate(x0, y0, p1.x / p1.z, p1.y / p1.z, &t_c0_c1).unwrap();
            assert!((z - p.z).abs() < 1e-9, "{z} vs {}", p.z);
        }
        let mut sd = StereoDepths::default();
        let mut out = Vec::new();
        sd.compute(&ff, &t_c0_c1, &mut out);
        assert_eq!(out.len(), 4);
        let b = BoxPx {
            x1: 376.0 + 460.0 * 0.0,
            y1: 240.0 - 460.0 * 0.1,
            x2: 376.0 + 460.0 * 0.15,
            y2: 240.0 + 460.0 * 0.05,
        };
        // The three near points fall in the whole box; their median is 3.0 m.
        let z = median_stereo_depth(&out, &b, 2.0, 0.3, 30.0, 3).unwrap();
        assert!((z - 3.0).abs() < 1e-9, "{z}");
        assert!(median_stereo_depth(&out, &b, 2.0, 0.3, 30.0, 4).is_none());
        // A point behind the rig is refused.
        assert!(triangulate(0.0, 0.0, 0.5, 0.0, &t_c0_c1).is_none());
    }
}
