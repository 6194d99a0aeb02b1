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
    /// 1 where a new corner may go (outside `min_distance` of existing features).
    free: Vec<u8>,
    per_cell: Vec<usize>,
    col: [Vec<f32>; 3],
}

impl Detector {
    /// Appends up to `wanted` new corners of `img` to `out`, keeping `min_distance` from each other
    /// and from `existing`.
    pub fn detect(
        &mut self,
        img: &Level,
        existing: &[(f32, f32)],
        wanted: usize,
        p: &DetectParams,
        out: &mut Vec<(f32, f32)>,
    ) {
        if wanted == 0 {
            return;
        }
        let (w, h) = (img.w, img.h);
        self.structure_tensor(img);
        self.min_eigen(w, h);
        let b = p.border.max(2);
        // As OpenCV with a mask: the quality threshold is relative to the best response where
        // new corners may go, so strong corners already tracked do not suppress the rest.
        self.free_mask(w, h, existing, p.min_distance);
        let max = self
            .response
            .iter()
            .zip(&self.free)
            .map(|(&r, &f)| if f != 0 { r } else { 0.0 })
            .fold(0.0f32, f32::max);
        if max <= 0.0 {
            return;
        }
        let thresh = p.quality_level * max;
        self.candidates.clear();
        let r = &self.response;
        for y in b..h.saturating_sub(b) {
            for x in b..w.saturating_sub(b) {
                let v = r[y * w + x];
                if v <= thresh || self.free[y * w + x] == 0 {
                    continue;
                }
                let is_max =
                    (y - 1..=y + 1).all(|yy| (x - 1..=x + 1).all(|xx| r[yy * w + xx] <= v));
                if is_max {
                    self.candidates.push((v, x as u32, y as u32));
                }
            }
        }
        self.select(w, h, existing, wanted, p, out);
    }

    /// The same detection from precomputed 3x3 local maxima `(response, x, y)` inside the
    /// border, in any order (the GPU's NMS survivors): the mask around `existing`, the quality
    /// threshold and the grid-balanced selection run here. One difference from
    /// [`Detector::detect`]: the threshold is relative to the best *local maximum* that is free,
    /// not the best free pixel. They differ only when the best free pixel sits on the mask's
    /// edge below a stronger masked neighbour; the threshold is then a little lower and may
    /// admit a few of the weakest candidates.
    pub fn select_from(
        &mut self,
        (w, h): (usize, usize),
        local_maxima: &[(f32, u32, u32)],
        existing: &[(f32, f32)],
        wanted: usize,
        p: &DetectParams,
        out: &mut Vec<(f32, f32)>,
    ) {
        if wanted == 0 || w == 0 || h == 0 {
            return;
        }
        self.free_mask(w, h, existing, p.min_distance);
        let free = &self.free;
        let is_free = |x: u32, y: u32| {
            (x as usize) < w && (y as usize) < h && free[y as usize * w + x as usize] != 0
        };
        let max = local_maxima
            .iter()
            .filter(|c| is_free(c.1, c.2))
            .fold(0.0f32, |m, c| m.max(c.0));
        if max <= 0.0 {
            return;
        }
        let thresh = p.quality_level * max;
        self.candidates.clear();
        self.candidates.extend(
            local_maxima
                .iter()
                .filter(|c| c.0 > thresh && is_free(c.1, c.2)),
        );
        self.select(w, h, existing, wanted, p, out);
    }

    /// Takes candidates strongest first, as many as `wanted`, keeping `min_distance` from each
    /// other and from `existing`, the first pass with a per-cell quota.
    fn select(
        &mut self,
        w: usize,
        h: usize,
        existing: &[(f32, f32)],
        wanted: usize,
        p: &DetectParams,
        out: &mut Vec<(f32, f32)>,
    ) {
        // Strongest first; ties broken by position for determinism.
        self.candidates
            .sort_unstable_by(|a, b| b.0.total_cmp(&a.0).then(a.2.cmp(&b.2)).then(a.1.cmp(&b.1)));

        // Occupancy grid with cells of min_distance for the distance test.
        let md = p.min_distance.max(1.0);
        let (gw, gh) = (
            (w as f32 / md).ceil() as usize + 1,
            (h as f32 / md).ceil() as usize + 1,
        );
        self.occupancy.resize_with(gw * gh, Vec::new);
        self.occupancy.iter_mut().for_each(Vec::clear);
        let cell =
            |x: f32, y: f32| ((x / md) as usize).min(gw - 1) + ((y / md) as usize).min(gh - 1) * gw;
        for &(x, y) in existing {
            if x >= 0.0 && y >= 0.0 {
                self.occupancy[cell(x, y)].push((x, y));
            }
        }
        let (gx, gy) = (p.grid.0.max(1), p.grid.1.max(1));
        let quota = wanted.div_ceil(gx * gy);
        let per_cell = &mut self.per_cell;
        per_cell.clear();
        per_cell.resize(gx * gy, 0);
        let balance_cell = |x: u32, y: u32| {
            ((x as usize * gx) / w).min(gx - 1) + ((y as usize * gy) / h).min(gy - 1) * gx
        };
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

    /// Marks the pixels farther than `radius` from every existing feature.
    fn free_mask(&mut self, w: usize, h: usize, existing: &[(f32, f32)], radius: f32) {
        self.free.clear();
        self.free.resize(w * h, 1);
        let r = radius.max(0.0);
        for &(x, y) in existing {
            let (y0, y1) = (
                (y - r).floor().max(0.0) as usize,
                ((y + r).ceil() as usize).min(h.saturating_sub(1)),
            );
            for yy in y0..=y1 {
                let dy = yy as f32 - y;
                let half = (r * r - dy * dy).max(0.0).sqrt();
                let (x0, x1) = (
                    (x - half).ceil().max(0.0) as usize,
                    ((x + half).floor().max(0.0) as usize).min(w - 1),
                );
                if x0 <= x1 {
                    self.free[yy * w + x0..=yy * w + x1].fill(0);
                }
            }
        }
    }

    /// Sobel gradients and their products (the padded border acts as a replicated edge).
    fn structure_tensor(&mut self, img: &Level) {
        let (w, h) = (img.w, img.h);
        self.ixx.resize(w * h, 0.0);
        self.ixy.resize(w * h, 0.0);
        self.iyy.resize(w * h, 0.0);
        let s = img.stride();
        for y in 0..h {
            let r0 = img.index(-1, y as isize - 1);
            let (rm, rc, rp) = (
                &img.img[r0..r0 + w + 2],
                &img.img[r0 + s..r0 + s + w + 2],
                &img.img[r0 + 2 * s..r0 + 2 * s + w + 2],
            );
            // Equal-length views let the compiler drop bounds checks and vectorise.
            let (rm0, rm1, rm2) = (&rm[..w], &rm[1..w + 1], &rm[2..w + 2]);
            let (rc0, rc2) = (&rc[..w], &rc[2..w + 2]);
            let (rp0, rp1, rp2) = (&rp[..w], &rp[1..w + 1], &rp[2..w + 2]);
            let (xx, xy, yy) = (
                &mut self.ixx[y * w..(y + 1) * w],
                &mut self.ixy[y * w..(y + 1) * w],
                &mut self.iyy[y * w..(y + 1) * w],
            );
            for x in 0..w {
                let dx = (rm2[x] as f32 - rm0[x] as f32)
                    + 2.0 * (rc2[x] as f32 - rc0[x] as f32)
                    + (rp2[x] as f32 - rp0[x] as f32);
                let dy = (rp0[x] as f32 - rm0[x] as f32)
                    + 2.0 * (rp1[x] as f32 - rm1[x] as f32)
                    + (rp2[x] as f32 - rm2[x] as f32);
                xx[x] = dx * dx;
                xy[x] = dx * dy;
                yy[x] = dy * dy;
            }
        }
    }

    /// Smaller eigenvalue of the 3x3 box sum of the tensor (border pixels: 0), with the box
    /// sum split into a vertical then a horizontal pass.
    fn min_eigen(&mut self, w: usize, h: usize) {
        self.response.clear();
        self.response.resize(w * h, 0.0);
        let col = &mut self.col;
        for c in col.iter_mut() {
            c.resize(w, 0.0);
        }
        for y in 1..h.saturating_sub(1) {
            for (k, src) in [&self.ixx, &self.ixy, &self.iyy].into_iter().enumerate() {
                let (a, b, c) = (
                    &src[(y - 1) * w..y * w],
                    &src[y * w..(y + 1) * w],
                    &src[(y + 1) * w..(y + 2) * w],
                );
                let out = &mut col[k];
                for x in 0..w {
                    out[x] = a[x] + b[x] + c[x];
                }
            }
            let row = &mut self.response[y * w..(y + 1) * w];
            let (sa, sb, sc) = (&col[0], &col[1], &col[2]);
            for x in 1..w - 1 {
                let a = 0.5 * (sa[x - 1] + sa[x] + sa[x + 1]);
                let b = sb[x - 1] + sb[x] + sb[x + 1];
                let c = 0.5 * (sc[x - 1] + sc[x] + sc[x + 1]);
                row[x] = a + c - ((a - c) * (a - c) + b * b).sqrt();
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::frontend::pyramid::Pyramid;

    /// Selecting from the 3x3 local maxima (what the GPU hands over) gives the corners
    /// `detect` finds, with and without features to keep away from.
    #[test]
    fn select_from_local_maxima_matches_detect() {
        let (w, h) = (160, 120);
        let img: Vec<u8> = (0..w * h)
            .map(|i| {
                let (x, y) = ((i % w) as u32, (i / w) as u32);
                (((x * 7) ^ (y * 13)).wrapping_mul(2654435761) >> 24) as u8 / 2
                    + ((x / 9 + y / 7) % 2 * 100) as u8
            })
            .collect();
        let mut p = Pyramid::default();
        p.build(&img, w, h, 1);
        let dp = DetectParams {
            min_distance: 10.0,
            ..Default::default()
        };
        let mut existing = Vec::new();
        for _ in 0..2 {
            let mut cpu = Detector::default();
            let mut a = Vec::new();
            cpu.detect(&p.levels[0], &existing, 60, &dp, &mut a);
            let r = &cpu.response;
            let b = dp.border.max(2);
            let mut maxima = Vec::new();
            for y in b..h - b {
                for x in b..w - b {
                    let v = r[y * w + x];
                    let is_max =
                        (y - 1..=y + 1).all(|yy| (x - 1..=x + 1).all(|xx| r[yy * w + xx] <= v));
                    if v > 0.0 && is_max {
                        maxima.push((v, x as u32, y as u32));
                    }
                }
            }
            maxima.reverse(); // order must not matter
            let mut out = Vec::new();
            Detector::default().select_from((w, h), &maxima, &existing, 60, &dp, &mut out);
            assert!(a.len() > 20, "{} corners", a.len());
            assert_eq!(a, out);
            existing = a.iter().step_by(2).copied().collect();
        }
    }
}
