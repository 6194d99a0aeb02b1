//! Depth images: the simulator's `mav0/depth0` (a `data.csv` of `timestamp,filename` rows and
//! 16-bit PNGs of camera z in millimetres, 0 = no return), registered to cam0, or a recorded
//! depth camera's (a RealSense depth node is its own camera: `depth0/sensor.yaml` then holds
//! its intrinsics and extrinsics, and its pixels are reprojected into cam0, [`DepthCamera`]).

use std::path::{Path, PathBuf};

use image::{ImageBuffer, Luma};
use nalgebra::{Isometry3, Vector2, Vector3};

use super::TargetError;
use super::locate::BoxPx;
use crate::calib::CameraCalibration;
use crate::geometry::Camera;
use crate::types::TimestampNs;

/// A 16-bit depth image, millimetres.
pub type DepthImage = ImageBuffer<Luma<u16>, Vec<u16>>;

/// The `depth0` stream of an ASL folder, indexed by timestamp; images are read on demand.
#[derive(Debug, Clone)]
pub struct DepthStream {
    dir: PathBuf,
    rows: Vec<(TimestampNs, String)>,
    /// Set when the depth camera is not cam0 ([`DepthStream::for_cam0`]).
    camera: Option<std::sync::Arc<DepthCamera>>,
}

/// A depth camera that is not cam0: its calibration and where it sits relative to cam0, with
/// every pixel's ray precomputed once (undistortion is iterative; a lookup then costs one
/// transform and one projection per pixel).
#[derive(Debug, Clone)]
pub struct DepthCamera {
    width: u32,
    height: u32,
    /// `T_c0_d`: depth camera optical frame into cam0's.
    t_c0_d: Isometry3<f64>,
    /// Per pixel (row-major): the ray at depth z = 1, or NaN where the model cannot unproject.
    rays: Vec<Vector3<f32>>,
}

impl DepthCamera {
    /// The depth camera `depth` seen from `cam0` (both `T_B_S` in the same body).
    pub fn new(depth: &CameraCalibration, cam0: &CameraCalibration) -> Self {
        let cam = Camera::from_calibration(depth);
        let mut rays = Vec::with_capacity((depth.width * depth.height) as usize);
        for v in 0..depth.height {
            for u in 0..depth.width {
                let r = cam
                    .unproject(&Vector2::new(u as f64, v as f64))
                    .filter(|r| r.z > 1e-6)
                    .map(|r| r / r.z);
                rays.push(r.map_or(Vector3::repeat(f32::NAN), |r| r.cast::<f32>()));
            }
        }
        DepthCamera {
            width: depth.width,
            height: depth.height,
            t_c0_d: cam0.t_b_s.inverse() * depth.t_b_s,
            rays,
        }
    }

    /// Whether `depth` is cam0 itself (same size, intrinsics, distortion, and pose within
    /// 1 µm / 1 µrad: a sensor.yaml round trip): a registered depth image needs no reprojection.
    pub fn is_registered(depth: &CameraCalibration, cam0: &CameraCalibration) -> bool {
        let d = cam0.t_b_s.inverse() * depth.t_b_s;
        (depth.width, depth.height) == (cam0.width, cam0.height)
            && depth.intrinsics == cam0.intrinsics
            && depth.distortion == cam0.distortion
            && d.translation.vector.norm() < 1e-6
            && d.rotation.angle() < 1e-6
    }

    /// Range (cam0 z, m) of a cam0 box from this camera's depth image: every valid depth pixel
    /// (within `[min_m, max_m]` along the depth camera's z) is moved into cam0 and projected;
    /// the median cam0 z of those landing in the box's central `window` fraction. `None` when
    /// none does (or the image is not this camera's size).
    pub fn median_depth(
        &self,
        depth: &DepthImage,
        cam0: &Camera,
        b: &BoxPx,
        window: f64,
        min_m: f64,
        max_m: f64,
    ) -> Option<f64> {
        if depth.dimensions() != (self.width, self.height) {
            return None;
        }
        let (cx, cy) = b.centre();
        let half_w = 0.5 * window * (b.x2 - b.x1).abs();
        let half_h = 0.5 * window * (b.y2 - b.y1).abs();
        let (u0, u1, v0, v1) = (cx - half_w, cx + half_w, cy - half_h, cy + half_h);
        let mut zs: Vec<f64> = Vec::new();
        for (ray, px) in self.rays.iter().zip(depth.as_raw()) {
            let z = *px as f64 * 1e-3;
            if *px == 0 || z < min_m || z > max_m || ray.x.is_nan() {
                continue;
            }
            let p = self.t_c0_d * nalgebra::Point3::from(ray.cast::<f64>() * z);
            let Some(uv) = cam0.project(&p.coords) else {
                continue;
            };
            if uv.x >= u0 && uv.x <= u1 && uv.y >= v0 && uv.y <= v1 {
                zs.push(p.z);
            }
        }
        if zs.is_empty() {
            return None;
        }
        let mid = zs.len() / 2;
        let (_, m, _) = zs.select_nth_unstable_by(mid, f64::total_cmp);
        Some(*m)
    }
}

impl DepthStream {
    /// Opens `ROOT/mav0/depth0` (or `ROOT/depth0` when `root` is the `mav0` folder); `None` when
    /// the sequence has no depth stream.
    pub fn open(root: &Path) -> Result<Option<DepthStream>, TargetError> {
        let dir = [root.join("mav0/depth0"), root.join("depth0")]
            .into_iter()
            .find(|d| d.join("data.csv").is_file());
        let Some(dir) = dir else {
            return Ok(None);
        };
        let csv = dir.join("data.csv");
        let text = std::fs::read_to_string(&csv).map_err(|e| TargetError::Depth {
            path: csv.clone(),
            msg: e.to_string(),
        })?;
        let mut rows = Vec::new();
        for (i, line) in text.lines().enumerate() {
            let line = line.trim();
            if line.is_empty() || line.starts_with('#') {
                continue;
            }
            let bad = |msg: &str| TargetError::Depth {
                path: csv.clone(),
                msg: format!("line {}: {msg}", i + 1),
            };
            let (t, name) = line
                .split_once(',')
                .ok_or_else(|| bad("expected `timestamp,filename`"))?;
            let t: TimestampNs = t.trim().parse().map_err(|_| bad("bad timestamp"))?;
            rows.push((t, name.trim().to_string()));
        }
        rows.sort_by_key(|r| r.0);
        Ok(Some(DepthStream {
            dir: dir.join("data"),
            rows,
            camera: None,
        }))
    }

    /// Reads the stream's own calibration (`depth0/sensor.yaml`, when there is one) against
    /// `cam0`'s: a depth camera that is not cam0 is reprojected by [`DepthStream::range`]. No
    /// sensor.yaml: registered to cam0 (the simulator's).
    pub fn for_cam0(mut self, cam0: &CameraCalibration) -> Result<Self, TargetError> {
        let yaml = self.dir.with_file_name("sensor.yaml");
        if !yaml.is_file() {
            return Ok(self);
        }
        let bad = |msg: String| TargetError::Depth {
            path: yaml.clone(),
            msg,
        };
        let cal = crate::dataset::sensor_yaml::SensorYaml::read(&yaml)
            .and_then(|y| y.camera())
            .map_err(|e| bad(e.to_string()))?;
        if !DepthCamera::is_registered(&cal, cam0) {
            tracing::info!(
                "{}: a depth camera of its own ({}x{}); its pixels are reprojected into cam0",
                yaml.display(),
                cal.width,
                cal.height
            );
            self.camera = Some(std::sync::Arc::new(DepthCamera::new(&cal, cam0)));
        }
        Ok(self)
    }

    /// The range (cam0 z, m) of a cam0 box in `depth`, one of this stream's images: the
    /// registered median ([`median_depth`]) or the reprojected one ([`DepthCamera`]).
    pub fn range(
        &self,
        depth: &DepthImage,
        cam0: &Camera,
        b: &BoxPx,
        window: f64,
        min_m: f64,
        max_m: f64,
    ) -> Option<f64> {
        match &self.camera {
            Some(c) => c.median_depth(depth, cam0, b, window, min_m, max_m),
            None => median_depth(depth, b, window, min_m, max_m),
        }
    }

    pub fn len(&self) -> usize {
        self.rows.len()
    }

    pub fn is_empty(&self) -> bool {
        self.rows.is_empty()
    }

    /// The depth image within `max_dt_ns` of `t_ns` (nearest), if any.
    pub fn load(
        &self,
        t_ns: TimestampNs,
        max_dt_ns: i64,
    ) -> Result<Option<DepthImage>, TargetError> {
        let k = self.rows.partition_point(|r| r.0 < t_ns);
        let best = [k.checked_sub(1), Some(k)]
            .into_iter()
            .flatten()
            .filter_map(|i| self.rows.get(i))
            .min_by_key(|r| (r.0 - t_ns).abs());
        let Some((t, name)) = best.filter(|r| (r.0 - t_ns).abs() <= max_dt_ns) else {
            return Ok(None);
        };
        let _ = t;
        let path = self.dir.join(name);
        let img = image::open(&path).map_err(|e| TargetError::Depth {
            path: path.clone(),
            msg: e.to_string(),
        })?;
        match img {
            image::DynamicImage::ImageLuma16(d) => Ok(Some(d)),
            other => Err(TargetError::Depth {
                path,
                msg: format!("expected a 16-bit grey PNG, found {:?}", other.color()),
            }),
        }
    }
}

/// Range (camera z, m) of a box: the median of the valid pixels (within `[min_m, max_m]`) in
/// the central `window` fraction of the box. The median ignores the background showing
/// through the box's corners and holes. `None` when no pixel is valid.
pub fn median_depth(
    depth: &DepthImage,
    b: &BoxPx,
    window: f64,
    min_m: f64,
    max_m: f64,
) -> Option<f64> {
    let (w, h) = (depth.width() as f64, depth.height() as f64);
    let (cx, cy) = b.centre();
    let half_w = 0.5 * window * (b.x2 - b.x1).abs();
    let half_h = 0.5 * window * (b.y2 - b.y1).abs();
    let x0 = (cx - half_w).floor().clamp(0.0, w - 1.0) as u32;
    let x1 = (cx + half_w).ceil().clamp(0.0, w - 1.0) as u32;
    let y0 = (cy - half_h).floor().clamp(0.0, h - 1.0) as u32;
    let y1 = (cy + half_h).ceil().clamp(0.0, h - 1.0) as u32;
    if !(cx.is_finite() && cy.is_finite()) || w < 1.0 || h < 1.0 {
        return None;
    }
    let mut vals: Vec<u16> = Vec::new();
    for y in y0..=y1 {
        for x in x0..=x1 {
            let mm = depth.get_pixel(x, y).0[0];
            let m = mm as f64 * 1e-3;
            if mm > 0 && m >= min_m && m <= max_m {
                vals.push(mm);
            }
        }
    }
    if vals.is_empty() {
        return None;
    }
    let mid = vals.len() / 2;
    let (_, m, _) = vals.select_nth_unstable(mid);
    Some(*m as f64 * 1e-3)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn median_ignores_background_and_invalid_pixels() {
        let mut d = DepthImage::from_pixel(100, 80, Luma([9000]));
        // The target covers most of the box centre at 3.2 m; some holes (0) and a far corner.
        for y in 30..50 {
            for x in 40..60 {
                d.put_pixel(x, y, Luma([if (x + y) % 7 == 0 { 0 } else { 3200 }]));
            }
        }
        let b = BoxPx {
            x1: 38.0,
            y1: 28.0,
            x2: 62.0,
            y2: 52.0,
        };
        let z = median_depth(&d, &b, 0.5, 0.2, 30.0).unwrap();
        assert!((z - 3.2).abs() < 1e-9, "{z}");
        // Everything out of range: no depth.
        assert_eq!(median_depth(&d, &b, 0.5, 0.2, 1.0), None);
        // A box partly outside the image is clamped, not a panic.
        let edge = BoxPx {
            x1: -50.0,
            y1: -50.0,
            x2: 5.0,
            y2: 5.0,
        };
        assert!(median_depth(&d, &edge, 1.0, 0.2, 30.0).is_some());
    }

    /// A RealSense-like rig: the depth camera 5 cm to the right of cam0, turned 3 degrees
    /// about y, with its own intrinsics and size. The scene is a wall at cam0 z = 2.5 m with a
    /// box-sized panel at z = 1.8 m; the depth image is rendered by casting the depth camera's
    /// rays. The box's reprojected range and the localised point match the truth within 1 mm.
    #[test]
    fn unregistered_depth_is_reprojected_into_cam0() {
        use crate::calib::{Distortion, Intrinsics};
        use nalgebra::{Translation3, UnitQuaternion};
        use std::f64::consts::FRAC_PI_2;
        let cam0 = crate::camera::record::nominal_calibration(640, 480, 30.0);
        let mut cam0 = cam0;
        cam0.intrinsics = Intrinsics {
            fx: 380.0,
            fy: 380.0,
            cx: 320.0,
            cy: 240.0,
        };
        cam0.t_b_s = Isometry3::from_parts(
            Translation3::new(0.1, 0.0, 0.02),
            UnitQuaternion::from_euler_angles(-FRAC_PI_2, 0.0, -FRAC_PI_2),
        );
        let t_c0_d = Isometry3::from_parts(
            Translation3::new(0.05, 0.0, 0.0),
            UnitQuaternion::from_euler_angles(0.0, 3f64.to_radians(), 0.0),
        );
        let depth_cal = CameraCalibration {
            width: 424,
            height: 240,
            rate_hz: 30.0,
            intrinsics: Intrinsics {
                fx: 210.0,
                fy: 211.0,
                cx: 212.5,
                cy: 119.0,
            },
            distortion: Distortion::RadialTangential {
                k1: 0.0,
                k2: 0.0,
                p1: 0.0,
                p2: 0.0,
            },
            t_b_s: cam0.t_b_s * t_c0_d,
        };
        assert!(!DepthCamera::is_registered(&depth_cal, &cam0));
        assert!(DepthCamera::is_registered(&cam0, &cam0));
        let cam0_model = Camera::from_calibration(&cam0);
        // The panel: cam0 x in [-0.3, 0.3], y in [-0.4, 0.4] at z = 1.8; the wall behind.
        let scene_z = |p_c0_dir: Vector3<f64>, origin: Vector3<f64>| -> f64 {
            // Ray origin + s * dir in cam0: first hit of z = 1.8 within the panel, else 2.5.
            let s = (1.8 - origin.z) / p_c0_dir.z;
            let hit = origin + p_c0_dir * s;
            if hit.x.abs() <= 0.3 && hit.y.abs() <= 0.4 {
                s
            } else {
                (2.5 - origin.z) / p_c0_dir.z
            }
        };
        let dc = Camera::from_calibration(&depth_cal);
        let origin = t_c0_d.translation.vector;
        let img = DepthImage::from_fn(424, 240, |u, v| {
            let ray = dc.unproject(&Vector2::new(u as f64, v as f64)).unwrap();
            let ray = ray / ray.z; // depth-camera z = 1
            let dir = t_c0_d.rotation * ray;
            let s = scene_z(dir, origin);
            // s is the depth camera's z (its ray has z = 1); millimetres, rounded.
            Luma([(s * 1000.0).round() as u16])
        });
        // The panel's box in cam0.
        let corner = |x: f64, y: f64| cam0_model.project(&Vector3::new(x, y, 1.8)).unwrap();
        let (a, c) = (corner(-0.3, -0.4), corner(0.3, 0.4));
        let b = BoxPx {
            x1: a.x,
            y1: a.y,
            x2: c.x,
            y2: c.y,
        };
        let camera = DepthCamera::new(&depth_cal, &cam0);
        let z = camera
            .median_depth(&img, &cam0_model, &b, 0.5, 0.2, 30.0)
            .unwrap();
        assert!((z - 1.8).abs() < 1e-3, "range {z}");
        // The localised 3-D point (box centre ray at that range) against the panel's centre.
        let t_w_b = Isometry3::translation(1.0, 2.0, 0.5);
        let p = super::super::localise(&cam0_model, &b, z, &t_w_b, &cam0.t_b_s).unwrap();
        let truth = t_w_b * cam0.t_b_s * nalgebra::Point3::new(0.0, 0.0, 1.8);
        assert!((p - truth.coords).norm() < 1e-3, "{p:?} vs {truth:?}");
        // Read as if registered, the same image gives the wrong range: the reprojection matters.
        let naive = median_depth(&img, &b, 0.5, 0.2, 30.0);
        assert!(naive.is_none_or(|n| (n - 1.8).abs() > 1e-3), "{naive:?}");
        // A wrong-sized image is no lookup, not a panic.
        assert!(
            camera
                .median_depth(&DepthImage::new(10, 10), &cam0_model, &b, 0.5, 0.2, 30.0)
                .is_none()
        );
    }

    #[test]
    fn stream_index_and_nearest_lookup() {
        let dir = tempfile::tempdir().unwrap();
        let d0 = dir.path().join("mav0/depth0/data");
        std::fs::create_dir_all(&d0).unwrap();
        std::fs::write(
            dir.path().join("mav0/depth0/data.csv"),
            "#timestamp [ns],filename\n100,100.png\n200,200.png\n",
        )
        .unwrap();
        DepthImage::from_pixel(4, 3, Luma([1500]))
            .save(d0.join("100.png"))
            .unwrap();
        let s = DepthStream::open(dir.path()).unwrap().unwrap();
        assert_eq!(s.len(), 2);
        let img = s.load(120, 30).unwrap().unwrap();
        assert_eq!(img.get_pixel(1, 1).0[0], 1500);
        assert!(s.load(150, 10).unwrap().is_none());
        // 200.png is listed but missing: an error naming the file.
        let e = s.load(200, 0).unwrap_err().to_string();
        assert!(e.contains("200.png"), "{e}");
        assert!(
            DepthStream::open(&dir.path().join("nothing"))
                .unwrap()
                .is_none()
        );
    }
}
