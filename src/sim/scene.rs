//! The simulated world: a textured room (the inside of a box), textured box obstacles, an optional
//! target billboard and optional marker spheres, all traced by rays in the world frame (z up).

use nalgebra::Vector3;

use super::texture::{Texture, fast_log2};

/// How a surface looks: which texture, at what scale and offset, how bright.
#[derive(Debug, Clone, Copy)]
pub struct Material {
    pub texture: usize,
    /// Texels per metre on the surface.
    pub texels_per_m: f64,
    /// Texel offset, so surfaces sharing a texture do not look alike.
    pub offset: (f64, f64),
    /// Brightness multiplier (lighting of the face) and additive level.
    pub gain: f32,
    pub bias: f32,
    /// Surfaces are tiled with square panels of this size (m), each with its own texture,
    /// offset and brightness and a dark seam between them, like posters, mats and wall
    /// boards; `f64::INFINITY` for one uniform surface.
    pub panel_m: f64,
    /// Seeds the per-panel choices.
    pub salt: u64,
}

/// `floor` without a libm call on baseline x86-64; exact for |x| < 2^62.
#[inline]
fn floor_f64(x: f64) -> f64 {
    let t = x as i64 as f64;
    if t > x { t - 1.0 } else { t }
}

/// SplitMix64: a cheap, well-mixed hash of a panel's coordinates.
fn mix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9e37_79b9_7f4a_7c15);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// Width of the dark seam between panels, metres.
const SEAM_M: f64 = 0.02;

/// An axis-aligned box.
#[derive(Debug, Clone, Copy)]
pub struct Aabb {
    pub min: Vector3<f64>,
    pub max: Vector3<f64>,
}

impl Aabb {
    pub fn contains(&self, p: &Vector3<f64>, margin: f64) -> bool {
        (0..3).all(|i| p[i] >= self.min[i] - margin && p[i] <= self.max[i] + margin)
    }
}

/// A vertical textured rectangle standing on the floor that turns to face a point
/// (the target a detector should find).
#[derive(Debug, Clone, Copy)]
pub struct Billboard {
    /// Bottom centre, world frame.
    pub base: Vector3<f64>,
    pub width: f64,
    pub height: f64,
    /// Unit horizontal normal (towards the viewer).
    pub normal: Vector3<f64>,
    pub texture: usize,
}

/// A uniformly bright sphere (geometry test marker).
#[derive(Debug, Clone, Copy)]
pub struct Sphere {
    pub centre: Vector3<f64>,
    pub radius: f64,
    pub value: f32,
}

/// Everything a ray can hit.
pub struct Scene {
    pub room: Aabb,
    /// Materials of the room's faces, indexed by `face_index(axis, positive side)`.
    pub room_faces: [Material; 6],
    pub boxes: Vec<(Aabb, [Material; 6])>,
    pub billboard: Option<Billboard>,
    pub spheres: Vec<Sphere>,
    pub textures: Vec<Texture>,
    /// Panels draw their textures from the first `wall_textures` of `textures`.
    pub wall_textures: usize,
}

/// What a ray hit: distance along the (unit) ray and the shaded grey value.
#[derive(Debug, Clone, Copy)]
pub struct Hit {
    pub t: f64,
    pub value: f32,
}

fn face_index(axis: usize, positive: bool) -> usize {
    2 * axis + positive as usize
}

impl Scene {
    fn shade(
        &self,
        m: &Material,
        p: &Vector3<f64>,
        axis: usize,
        t: f64,
        cos: f64,
        pixel_angle: f64,
    ) -> f32 {
        let (a, b) = match axis {
            0 => (p.y, p.z),
            1 => (p.x, p.z),
            _ => (p.x, p.y),
        };
        // Texels covered by one pixel: distance x angle / obliquity, in texels.
        let footprint_m = t * pixel_angle / cos.max(0.05);
        let lod = fast_log2((footprint_m * m.texels_per_m).max(1e-6) as f32);
        let (mut texture, mut offset, mut gain) = (m.texture, m.offset, m.gain);
        if m.panel_m.is_finite() {
            let (pa, pb) = (floor_f64(a / m.panel_m), floor_f64(b / m.panel_m));
            // Seam: a dark line, widened to a pixel's footprint so it never aliases away.
            let seam = SEAM_M.max(footprint_m);
            if a - pa * m.panel_m < seam || b - pb * m.panel_m < seam {
                return 0.25 * m.gain * 128.0 + m.bias;
            }
            let h = mix(m.salt ^ mix((pa as i64 as u64) ^ mix(pb as i64 as u64)));
            texture = (h % self.wall_textures.max(1) as u64) as usize;
            offset = (((h >> 16) & 0xfff) as f64, ((h >> 28) & 0xfff) as f64);
            gain *= 0.75 + 0.5 * ((h >> 40) & 0xff) as f32 / 255.0;
        }
        let u = (a * m.texels_per_m + offset.0) as f32;
        let v = (b * m.texels_per_m + offset.1) as f32;
        gain * self.textures[texture].sample(u, v, lod) + m.bias
    }

    /// The boxes that can appear in a view cone (apex `o`, unit `axis`, half-angle `half_angle`
    /// rad), by a conservative bounding-sphere test, each with a lower bound on its distance
    /// from `o`; appended to `out`, which is kept sorted nearest first without duplicates
    /// (calls for several poses merge, keeping the smaller bound).
    pub fn boxes_in_cone(
        &self,
        o: &Vector3<f64>,
        axis: &Vector3<f64>,
        half_angle: f64,
        out: &mut Vec<(usize, f64)>,
    ) {
        for (k, (b, _)) in self.boxes.iter().enumerate() {
            let c = 0.5 * (b.min + b.max);
            let r = 0.5 * (b.max - b.min).norm();
            let to = c - o;
            let dist = to.norm();
            let visible = dist <= r || {
                let angle = (to.dot(axis) / dist).clamp(-1.0, 1.0).acos();
                angle <= half_angle + (r / dist).asin()
            };
            if visible {
                let gap = (b.min - o).sup(&(o - b.max)).sup(&Vector3::zeros());
                out.push((k, gap.norm()));
            }
        }
        out.sort_unstable_by(|a, b| a.0.cmp(&b.0).then(a.1.total_cmp(&b.1)));
        out.dedup_by_key(|e| e.0);
        out.sort_unstable_by(|a, b| a.1.total_cmp(&b.1));
    }

    /// Traces a ray from `o` along unit `d` against the room and the boxes listed in `boxes`
    /// (index, lower bound of its distance; nearest first, as [`Scene::boxes_in_cone`] gives
    /// them); `pixel_angle` (rad) selects the mip level. A ray from inside the room always hits
    /// something.
    pub fn trace(
        &self,
        o: &Vector3<f64>,
        d: &Vector3<f64>,
        boxes: &[(usize, f64)],
        pixel_angle: f64,
    ) -> Hit {
        let inv = Vector3::new(1.0 / d.x, 1.0 / d.y, 1.0 / d.z);
        // Room: where the ray leaves the box it starts in.
        let mut best_t = f64::INFINITY;
        let mut best_axis = 2;
        let mut best_pos = false;
        for i in 0..3 {
            if d[i] != 0.0 {
                let pos = d[i] > 0.0;
                let plane = if pos {
                    self.room.max[i]
                } else {
                    self.room.min[i]
                };
                let t = (plane - o[i]) * inv[i];
                if t < best_t {
                    best_t = t;
                    best_axis = i;
                    best_pos = pos;
                }
            }
        }
        enum Kind {
            Room,
            Box(usize, usize, bool),
            Billboard(f64, f64),
            Sphere(f32),
        }
        let mut kind = Kind::Room;
        for &(k, lower_bound) in boxes {
            if lower_bound >= best_t {
                break; // every remaining box is farther than the hit already found
            }
            let b = &self.boxes[k].0;
            // Slab test; the entering face is the axis of the largest near distance.
            let t1 = (b.min - o).component_mul(&inv);
            let t2 = (b.max - o).component_mul(&inv);
            let lo = t1.inf(&t2);
            let hi = t1.sup(&t2);
            let t_near = lo.x.max(lo.y).max(lo.z);
            let t_far = hi.x.min(hi.y).min(hi.z);
            if t_near <= t_far && t_near > 1e-6 && t_near < best_t {
                best_t = t_near;
                let axis = if t_near == lo.x {
                    0
                } else if t_near == lo.y {
                    1
                } else {
                    2
                };
                // Entering through the face whose outward normal opposes the ray.
                kind = Kind::Box(k, axis, d[axis] < 0.0);
            }
        }
        if let Some(bb) = &self.billboard {
            let denom = d.dot(&bb.normal);
            if denom.abs() > 1e-9 {
                let t = (bb.base - o).dot(&bb.normal) / denom;
                if t > 1e-6 && t < best_t {
                    let p = o + d * t;
                    let side = Vector3::new(-bb.normal.y, bb.normal.x, 0.0);
                    let s = (p - bb.base).dot(&side) / bb.width + 0.5;
                    let h = (p.z - bb.base.z) / bb.height;
                    if (0.0..=1.0).contains(&s) && (0.0..=1.0).contains(&h) {
                        best_t = t;
                        kind = Kind::Billboard(s, 1.0 - h);
                    }
                }
            }
        }
        for s in &self.spheres {
            let oc = o - s.centre;
            let b = oc.dot(d);
            let c = oc.norm_squared() - s.radius * s.radius;
            let disc = b * b - c;
            if disc >= 0.0 {
                let t = -b - disc.sqrt();
                if t > 1e-6 && t < best_t {
                    best_t = t;
                    kind = Kind::Sphere(s.value);
                }
            }
        }
        let p = o + d * best_t;
        let value = match kind {
            Kind::Room => {
                let m = &self.room_faces[face_index(best_axis, best_pos)];
                self.shade(m, &p, best_axis, best_t, d[best_axis].abs(), pixel_angle)
            }
            Kind::Box(k, axis, pos) => {
                let m = &self.boxes[k].1[face_index(axis, pos)];
                self.shade(m, &p, axis, best_t, d[axis].abs(), pixel_angle)
            }
            Kind::Billboard(s, v) => {
                let bb = self.billboard.as_ref().expect("hit implies billboard");
                let tex = &self.textures[bb.texture];
                let n = tex.size() as f64;
                let cos = d.dot(&bb.normal).abs();
                let footprint = best_t * pixel_angle / cos.max(0.05) * n / bb.height;
                tex.sample(
                    (s * n) as f32,
                    (v * n) as f32,
                    fast_log2(footprint.max(1e-6) as f32),
                )
            }
            Kind::Sphere(v) => v,
        };
        Hit { t: best_t, value }
    }
}
