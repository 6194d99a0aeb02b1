//! Shi-Tomasi corners (OpenCV's `goodFeaturesToTrack`): the smaller eigenvalue of the 3x3-summed
//! structure tensor of Sobel gradients, kept where it is a 3x3 local maximum above
//! `quality_level` x the image's best response, then taken strongest first while no accepted or
//! already tracked feature is closer than `min_distance`. A per-cell quota over a coarse grid
//! spreads the features over the image before the remaining slots go to the strongest leftovers.

use super::pyramid::Level;

/// Detection settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DetectParams {
    /// Quality level relative to the strongest response (qualityLevel).
    pub quality_level: f32,
    /// Minimum distance between features, pixels (minDistance).
    pub min_distance: f32,
    /// Features are not taken within this many pixels of the border.
    pub border: usize,
    /// Grid for balanced selection (columns, rows); (1, 1) disables balancing.
    pub grid: (usize, usize),
}

impl Default for DetectParams {
    fn default() -> Self {
        DetectParams {
            quality_level: 0.01,
            min_distance: 30.0,
            border: 8,
            grid: (8, 5),
        }
    }
}

/// Reused buffers.
#[derive(Debug, Default)]
pub struct Detector {
    response: Vec<f32>,
    ixx: Vec<f32>,
    ixy: Vec<f32>,
    iyy: Vec<f32>,
    candidates: Vec<(f32, u32, u32)>,
    occupancy: Vec<Vec<(f32, f32)>>,
}

impl Detector {
    /// Appends up to `wanted` new corners of `img` to `out`, keeping `min_distance` from each other
    /// and from `existing`.
    pub fn detect(&mut self, img: &Level, existing: &[(f32, f32)], wanted: usize, p: &DetectParams, out: &mut Vec<(f32, f32)>) {
        if wanted == 0 {
            return;
        }
        let (w, h) = (img.w, img.h);
        self.structure_tensor(img);
        self.min_eigen(w, h);
        let b = p.border.max(2);
        let max = self.response.iter().cloned().fold(0.0f32, f32::max);
        if max <= 0.0 {
            return;
        }
        let thresh = p.quality_level * max;
        self.candidates.clear();
        let r = &self.response;
        for y in b..h.saturating_sub(b) {
            for x in b..w.saturating_sub(b) {
                let v = r[y * w + x];
                if v <= thresh {
                    continue;
                }
                let is_max = (y - 1..=y + 1).all(|yy| (x - 1..=x + 1).all(|xx| r[yy * w + xx] <= v));
                if is_max {
                    self.candidates.push((v, x as u32, y as u32));
                }
            }
        }
        // Strongest first; ties broken by position for determinism.
        self.candidates.sort_unstable_by(|a, b| b.0.total_cmp(&a.0).then(a.2.cmp(&b.2)).then(a.1.cmp(&b.1)));

        // Occupancy grid with cells of min_distance for the distance test.
        let md = p.min_distance.max(1.0);
        let (gw, gh) = ((w as f32 / md).ceil() as usize + 1, (h as f32 / md).ceil() as usize + 1);
        self.occupancy.resize_with(gw * gh, Vec::new);
        self.occupancy.iter_mut().for_each(Vec::clear);
        let cell = |x: f32, y: f32| ((x / md) as usize).min(gw - 1) + ((y / md) as usize).min(gh - 1) * gw;
        for &(x, y) in existing {
            if x >= 0.0 && y >= 0.0 {
                self.occupancy[cell(x, y)].push((x, y));
            }
        }
        let (gx, gy) = (p.grid.0.max(1), p.grid.1.max(1));
        let quota = wanted.div_ceil(gx * gy);
        let mut per_cell = vec![0usize; gx * gy];
        let balance_cell = |x: u32, y: u32| ((x as usize * gx) / w).min(gx - 1) + ((y as usize * gy) / h).min(gy - 1) * gx;
        let mut taken = 0;
        for pass in 0..2 {
            for k in 0..self.candidates.len() {
                if taken >= wanted {
                    return;
                }
                let (v, x, y) = self.candidates[k];
                if v < 0.0 {
                    continue; // taken in the first pass
                }
                let bc = balance_cell(x, y);
                if pass == 0 && per_cell[bc] >= quota {
                    continue;
                }
                let (fx, fy) = (x as f32, y as f32);
                let (cx, cy) = ((fx / md) as isize, (fy / md) as isize);
                let mut free = true;
                'search: for ny in (cy - 1).max(0)..=(cy + 1).min(gh as isize - 1) {
                    for nx in (cx - 1).max(0)..=(cx + 1).min(gw as isize - 1) {
                        for &(ex, ey) in &self.occupancy[ny as usize * gw + nx as usize] {
                            if (ex - fx) * (ex - fx) + (ey - fy) * (ey - fy) < md * md {
                                free = false;
                                break 'search;
                            }
                        }
                    }
                }
                if !free {
                    continue;
                }
                self.occupancy[cell(fx, fy)].push((fx, fy));
                per_cell[bc] += 1;
                self.candidates[k].0 = -1.0;
                out.push((fx, fy));
                taken += 1;
            }
        }
    }

    /// Sobel gradients and their products.
    fn structure_tensor(&mut self, img: &Level) {
        let (w, h) = (img.w, img.h);
        self.ixx.resize(w * h, 0.0);
        self.ixy.resize(w * h, 0.0);
        self.iyy.resize(w * h, 0.0);
        let s = img.stride();
        for y in 0..h {
            let r0 = img.index(-1, y as isize - 1);
            let (rm, rc, rp) = (&img.img[r0..r0 + w + 2], &img.img[r0 + s..r0 + s + w + 2], &img.img[r0 + 2 * s..r0 + 2 * s + w + 2]);
            for x in 0..w {
                let f = |r: &[u8], i: usize| r[i] as f32;
                let dx = (f(rm, x + 2) - f(rm, x)) + 2.0 * (f(rc, x + 2) - f(rc, x)) + (f(rp, x + 2) - f(rp, x));
                let dy = (f(rp, x) - f(rm, x)) + 2.0 * (f(rp, x + 1) - f(rm, x + 1)) + (f(rp, x + 2) - f(rm, x + 2));
                let i = y * w + x;
                self.ixx[i] = dx * dx;
                self.ixy[i] = dx * dy;
                self.iyy[i] = dy * dy;
            }
        }
    }

    /// Smaller eigenvalue of the 3x3 box sum of the tensor (borders: 0).
    fn min_eigen(&mut self, w: usize, h: usize) {
        self.response.clear();
        self.response.resize(w * h, 0.0);
        for y in 1..h.saturating_sub(1) {
            for x in 1..w - 1 {
                let (mut a, mut b, mut c) = (0.0f32, 0.0f32, 0.0f32);
                for yy in y - 1..=y + 1 {
                    let i = yy * w + x;
                    a += self.ixx[i - 1] + self.ixx[i] + self.ixx[i + 1];
                    b += self.ixy[i - 1] + self.ixy[i] + self.ixy[i + 1];
                    c += self.iyy[i - 1] + self.iyy[i] + self.iyy[i + 1];
                }
                let (a, c) = (0.5 * a, 0.5 * c);
                self.response[y * w + x] = a + c - ((a - c) * (a - c) + b * b).sqrt();
            }
        }
    }
}
