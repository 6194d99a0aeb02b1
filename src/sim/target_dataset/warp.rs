//! Planar geometry of a rendered sample: the homography of a textured rectangle seen by a
//! pinhole camera, its anti-aliased drawing, and the exact visible extent of a convex quad
//! behind a rectangular occluder (the label).
//!
//! Pixel coordinates are continuous with pixel `(i, j)` covering `[i, i + 1] x [j, j + 1]`, so a
//! label computed from projected corners and the drawn pixels describe the same extent.

use image::RgbImage;
use nalgebra::{Matrix3, Rotation3, Vector2, Vector3};

/// An axis-aligned box in pixels, `x0 <= x1`, `y0 <= y1`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PixBox {
    pub x0: f64,
    pub y0: f64,
    pub x1: f64,
    pub y1: f64,
}

impl PixBox {
    pub fn width(&self) -> f64 {
        self.x1 - self.x0
    }

    pub fn height(&self) -> f64 {
        self.y1 - self.y0
    }

    fn union(a: Option<PixBox>, b: PixBox) -> PixBox {
        match a {
            None => b,
            Some(a) => PixBox {
                x0: a.x0.min(b.x0),
                y0: a.y0.min(b.y0),
                x1: a.x1.max(b.x1),
                y1: a.y1.max(b.y1),
            },
        }
    }
}

/// A rectangle of `width x height` (any unit) at `centre` (camera frame, z forward) with
/// orientation `rotation` (its local x right, y down, z into the scene), seen by a pinhole
/// camera with focal length `f` and principal point `c` (pixels).
pub struct Placement {
    pub f: f64,
    pub c: Vector2<f64>,
    pub centre: Vector3<f64>,
    pub rotation: Rotation3<f64>,
    pub width: f64,
    pub height: f64,
}

impl Placement {
    /// The homography from texture coordinates `(u, v, 1)` (both in [0, 1], v down) to
    /// homogeneous pixels; `None` when a corner is behind or too near the camera.
    pub fn homography(&self) -> Option<Matrix3<f64>> {
        let k = Matrix3::new(self.f, 0.0, self.c.x, 0.0, self.f, self.c.y, 0.0, 0.0, 1.0);
        let ex = self.rotation * Vector3::x() * self.width;
        let ey = self.rotation * Vector3::y() * self.height;
        let origin = self.centre - 0.5 * ex - 0.5 * ey;
        let m = Matrix3::from_columns(&[ex, ey, origin]);
        let corners = [(0.0, 0.0), (1.0, 0.0), (1.0, 1.0), (0.0, 1.0)];
        let in_front = corners
            .iter()
            .all(|&(u, v)| (m * Vector3::new(u, v, 1.0)).z > 0.05);
        in_front.then_some(k * m)
    }
}

/// The four projected corners of the unit texture square under `h`, in order.
pub fn corners(h: &Matrix3<f64>) -> [Vector2<f64>; 4] {
    [(0.0, 0.0), (1.0, 0.0), (1.0, 1.0), (0.0, 1.0)].map(|(u, v)| {
        let p = h * Vector3::new(u, v, 1.0);
        Vector2::new(p.x / p.z, p.y / p.z)
    })
}

/// Keeps the part of convex polygon `poly` where `a x + b y + c >= 0` (Sutherland-Hodgman).
fn clip_half_plane(poly: &[Vector2<f64>], a: f64, b: f64, c: f64) -> Vec<Vector2<f64>> {
    let side = |p: &Vector2<f64>| a * p.x + b * p.y + c;
    let mut out = Vec::with_capacity(poly.len() + 1);
    for i in 0..poly.len() {
        let (p, q) = (poly[i], poly[(i + 1) % poly.len()]);
        let (sp, sq) = (side(&p), side(&q));
        if sp >= 0.0 {
            out.push(p);
        }
        if (sp >= 0.0) != (sq >= 0.0) {
            out.push(p + (q - p) * (sp / (sp - sq)));
        }
    }
    out
}

/// Clips to `x0 <= x <= x1`, `y0 <= y <= y1`.
fn clip_box(poly: &[Vector2<f64>], b: &PixBox) -> Vec<Vector2<f64>> {
    let p = clip_half_plane(poly, 1.0, 0.0, -b.x0);
    let p = clip_half_plane(&p, -1.0, 0.0, b.x1);
    let p = clip_half_plane(&p, 0.0, 1.0, -b.y0);
    clip_half_plane(&p, 0.0, -1.0, b.y1)
}

fn area(poly: &[Vector2<f64>]) -> f64 {
    let n = poly.len();
    0.5 * (0..n)
        .map(|i| poly[i].perp(&poly[(i + 1) % n]))
        .sum::<f64>()
        .abs()
}

fn bounds(poly: &[Vector2<f64>]) -> Option<PixBox> {
    if poly.len() < 3 || area(poly) <= 1e-9 {
        return None;
    }
    let mut b = PixBox {
        x0: f64::MAX,
        y0: f64::MAX,
        x1: f64::MIN,
        y1: f64::MIN,
    };
    for p in poly {
        b.x0 = b.x0.min(p.x);
        b.y0 = b.y0.min(p.y);
        b.x1 = b.x1.max(p.x);
        b.y1 = b.y1.max(p.y);
    }
    Some(b)
}

/// The visible part of convex quad `quad` inside `frame` and outside `occluder`: its extent and
/// its area as a fraction of the in-frame area (`None` when nothing is visible).
pub fn visible_extent(
    quad: &[Vector2<f64>; 4],
    frame: &PixBox,
    occluder: Option<&PixBox>,
) -> Option<(PixBox, f64)> {
    let inside = clip_box(quad, frame);
    let full = area(&inside);
    let Some(o) = occluder else {
        return bounds(&inside).map(|b| (b, 1.0));
    };
    // The quad minus the occluder is the union of four convex pieces: left of, right of, above
    // and below it (the last two within its columns).
    let big = 1e9;
    let pieces = [
        PixBox {
            x0: -big,
            y0: -big,
            x1: o.x0,
            y1: big,
        },
        PixBox {
            x0: o.x1,
            y0: -big,
            x1: big,
            y1: big,
        },
        PixBox {
            x0: o.x0,
            y0: -big,
            x1: o.x1,
            y1: o.y0,
        },
        PixBox {
            x0: o.x0,
            y0: o.y1,
            x1: o.x1,
            y1: big,
        },
    ];
    let mut ext = None;
    let mut visible = 0.0;
    for p in &pieces {
        let part = clip_box(&inside, p);
        if let Some(b) = bounds(&part) {
            visible += area(&part);
            ext = Some(PixBox::union(ext, b));
        }
    }
    ext.map(|b| (b, if full > 0.0 { visible / full } else { 0.0 }))
}

/// An RGB texture in linear f32 (0..255) for bilinear lookups.
pub struct Texture {
    pub w: usize,
    pub h: usize,
    data: Vec<[f32; 3]>,
}

impl Texture {
    pub fn from_rgb(img: &RgbImage) -> Texture {
        Texture {
            w: img.width() as usize,
            h: img.height() as usize,
            data: img
                .pixels()
                .map(|p| [p.0[0] as f32, p.0[1] as f32, p.0[2] as f32])
                .collect(),
        }
    }

    /// Bilinear sample at texture coordinates in [0, 1] (clamped at the border).
    fn sample(&self, u: f64, v: f64) -> [f32; 3] {
        let x = (u * self.w as f64 - 0.5).clamp(0.0, (self.w - 1) as f64);
        let y = (v * self.h as f64 - 0.5).clamp(0.0, (self.h - 1) as f64);
        let (x0, y0) = (x as usize, y as usize);
        let (x1, y1) = ((x0 + 1).min(self.w - 1), (y0 + 1).min(self.h - 1));
        let (fx, fy) = ((x - x0 as f64) as f32, (y - y0 as f64) as f32);
        let t = |x: usize, y: usize| self.data[y * self.w + x];
        let mut out = [0.0; 3];
        for (c, o) in out.iter_mut().enumerate() {
            let top = t(x0, y0)[c] + fx * (t(x1, y0)[c] - t(x0, y0)[c]);
            let bot = t(x0, y1)[c] + fx * (t(x1, y1)[c] - t(x0, y1)[c]);
            *o = top + fy * (bot - top);
        }
        out
    }
}

/// Sub-pixel sample offsets (a 2x2 grid): the coverage of edge pixels, so the drawn extent
/// matches the projected one.
const SUBSAMPLES: [(f64, f64); 4] = [(0.25, 0.25), (0.75, 0.25), (0.25, 0.75), (0.75, 0.75)];

/// Draws `tex` through homography `h` into `img` (f32 RGB, `size x size`), each texel
/// value mapped by `gain * v + bias`, blending edge pixels by their covered fraction.
pub fn draw(
    img: &mut [[f32; 3]],
    size: usize,
    tex: &Texture,
    h: &Matrix3<f64>,
    gain: f32,
    bias: f32,
) {
    let Some(hinv) = h.try_inverse() else {
        return;
    };
    let frame = PixBox {
        x0: 0.0,
        y0: 0.0,
        x1: size as f64,
        y1: size as f64,
    };
    let Some((b, _)) = visible_extent(&corners(h), &frame, None) else {
        return;
    };
    let (i0, i1) = (b.x0.floor() as usize, (b.x1.ceil() as usize).min(size));
    let (j0, j1) = (b.y0.floor() as usize, (b.y1.ceil() as usize).min(size));
    for j in j0..j1 {
        for i in i0..i1 {
            let mut acc = [0.0f32; 3];
            let mut n = 0;
            for (dx, dy) in SUBSAMPLES {
                let p = hinv * Vector3::new(i as f64 + dx, j as f64 + dy, 1.0);
                if p.z.abs() < 1e-12 {
                    continue;
                }
                let (u, v) = (p.x / p.z, p.y / p.z);
                if (0.0..=1.0).contains(&u) && (0.0..=1.0).contains(&v) {
                    let s = tex.sample(u, v);
                    for c in 0..3 {
                        acc[c] += gain * s[c] + bias;
                    }
                    n += 1;
                }
            }
            if n > 0 {
                let a = n as f32 / SUBSAMPLES.len() as f32;
                let px = &mut img[j * size + i];
                for c in 0..3 {
                    px[c] = px[c] * (1.0 - a) + acc[c] / SUBSAMPLES.len() as f32;
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn occluded_extent_is_the_visible_part() {
        let quad = [
            Vector2::new(10.0, 10.0),
            Vector2::new(50.0, 10.0),
            Vector2::new(50.0, 90.0),
            Vector2::new(10.0, 90.0),
        ];
        let frame = PixBox {
            x0: 0.0,
            y0: 0.0,
            x1: 100.0,
            y1: 100.0,
        };
        // An occluder covering the right half: the extent ends at its left edge.
        let occ = PixBox {
            x0: 30.0,
            y0: 0.0,
            x1: 70.0,
            y1: 100.0,
        };
        let (b, frac) = visible_extent(&quad, &frame, Some(&occ)).expect("visible");
        assert_eq!((b.x0, b.x1, b.y0, b.y1), (10.0, 30.0, 10.0, 90.0));
        assert!((frac - 0.5).abs() < 1e-9);
        // Covering the middle rows only leaves the full extent.
        let occ = PixBox {
            x0: 0.0,
            y0: 40.0,
            x1: 100.0,
            y1: 60.0,
        };
        let (b, frac) = visible_extent(&quad, &frame, Some(&occ)).expect("visible");
        assert_eq!((b.x0, b.x1, b.y0, b.y1), (10.0, 50.0, 10.0, 90.0));
        assert!((frac - 0.75).abs() < 1e-9);
        // Clipped by the frame.
        let frame = PixBox {
            x0: 0.0,
            y0: 0.0,
            x1: 40.0,
            y1: 40.0,
        };
        let (b, _) = visible_extent(&quad, &frame, None).expect("visible");
        assert_eq!((b.x1, b.y1), (40.0, 40.0));
    }
}
