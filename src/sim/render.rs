//! Per-pixel ray tracing of the scene through a calibrated camera.
//!
//! Each output pixel's ray is the camera model's unprojection of that pixel, so the lens
//! distortion in the image is exactly the one the written calibration states. Rays are computed
//! once per camera; a frame only rotates them into the world.

use image::GrayImage;
use nalgebra::{Isometry3, Vector2, Vector3};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use rayon::prelude::*;

use super::scene::Scene;
use crate::calib::CameraCalibration;
use crate::geometry::Camera;

/// Image effects (all off = a clean rendering).
#[derive(Debug, Clone, Copy, Default)]
pub struct Effects {
    /// Gaussian read noise, grey levels (sigma).
    pub noise_sigma: f32,
    /// Brightness loss at the image corner (0 = none, 0.3 = corners 30% darker).
    pub vignetting: f32,
    /// Exposure gain for this frame (1 = nominal).
    pub gain: f32,
}

/// A camera ready to render: its rays and its mounting on the body.
pub struct CameraRig {
    pub camera: Camera,
    /// `T_b_c`.
    pub t_b_c: Isometry3<f64>,
    rays: Vec<Vector3<f64>>,
    vignette: Vec<f32>,
    pixel_angle: f64,
    /// Largest angle between a pixel's ray and the optical axis, rad.
    half_fov: f64,
}

impl CameraRig {
    pub fn new(calib: &CameraCalibration) -> Self {
        let camera = Camera::from_calibration(calib);
        let (w, h) = (calib.width as usize, calib.height as usize);
        let mut rays = Vec::with_capacity(w * h);
        let mut vignette = Vec::with_capacity(w * h);
        let centre = Vector2::new(calib.intrinsics.cx, calib.intrinsics.cy);
        let corner = centre
            .norm()
            .max((Vector2::new(w as f64, h as f64) - centre).norm());
        for v in 0..h {
            for u in 0..w {
                let uv = Vector2::new(u as f64, v as f64);
                // Pixels outside a fisheye's valid circle look straight ahead (they stay black
                // on a real fisheye too; here they just repeat the centre ray's scene).
                rays.push(camera.unproject(&uv).unwrap_or_else(Vector3::z));
                let r = ((uv - centre).norm() / corner) as f32;
                vignette.push(r * r);
            }
        }
        let pixel_angle = 1.0 / calib.intrinsics.fx.max(calib.intrinsics.fy);
        let half_fov = rays
            .iter()
            .map(|r| r.z.clamp(-1.0, 1.0).acos())
            .fold(0.0, f64::max);
        CameraRig {
            camera,
            t_b_c: calib.t_b_s,
            rays,
            vignette,
            pixel_angle,
            half_fov,
        }
    }

    /// Renders the view from body poses `t_w_b` (several = motion blur: their average), returning
    /// the image and, if asked, the depth (camera z, metres) of the first pose.
    pub fn render(
        &self,
        scene: &Scene,
        t_w_b: &[Isometry3<f64>],
        fx: &Effects,
        seed: u64,
        want_depth: bool,
    ) -> (GrayImage, Option<Vec<f32>>) {
        let (w, h) = (self.camera.width as usize, self.camera.height as usize);
        let poses: Vec<Isometry3<f64>> = t_w_b.iter().map(|p| p * self.t_b_c).collect();
        let mut boxes = Vec::new();
        for p in &poses {
            let axis = p.rotation * Vector3::z();
            scene.boxes_in_cone(
                &p.translation.vector,
                &axis,
                self.half_fov + 1e-3,
                &mut boxes,
            );
        }
        let mut img = vec![0u8; w * h];
        let mut depth = if want_depth {
            vec![0.0f32; w * h]
        } else {
            Vec::new()
        };
        let noise = Normal::new(0.0f32, fx.noise_sigma.max(0.0)).expect("finite sigma");
        let inv_n = 1.0 / poses.len() as f32;
        let gain = if fx.gain > 0.0 { fx.gain } else { 1.0 };
        let rows = img.par_chunks_mut(w).enumerate();
        let render_row = |(v, row): (usize, &mut [u8]), depth_row: Option<&mut [f32]>| {
            let mut rng =
                ChaCha8Rng::seed_from_u64(seed.wrapping_mul(0x9e37_79b9_7f4a_7c15) ^ v as u64);
            let mut drow = depth_row;
            for (u, px) in row.iter_mut().enumerate() {
                let i = v * w + u;
                let ray_c = self.rays[i];
                let mut acc = 0.0f32;
                for (k, pose) in poses.iter().enumerate() {
                    let d = pose.rotation * ray_c;
                    let hit = scene.trace(&pose.translation.vector, &d, &boxes, self.pixel_angle);
                    acc += hit.value;
                    if k == 0
                        && let Some(dr) = drow.as_deref_mut()
                    {
                        dr[u] = (hit.t * ray_c.z) as f32;
                    }
                }
                let mut val = acc * inv_n * gain * (1.0 - fx.vignetting * self.vignette[i]);
                if fx.noise_sigma > 0.0 {
                    val += noise.sample(&mut rng);
                }
                *px = (val + 0.5).clamp(0.0, 255.0) as u8;
            }
        };
        if want_depth {
            rows.zip(depth.par_chunks_mut(w))
                .for_each(|(r, d)| render_row(r, Some(d)));
        } else {
            rows.for_each(|r| render_row(r, None));
        }
        let image = GrayImage::from_raw(w as u32, h as u32, img).expect("sized buffer");
        (image, want_depth.then_some(depth))
    }
}
