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

/// Column block of the activity masks: the response is computed only in blocks of `BLOCK`
/// pixels of a row that hold a free pixel (or neighbour one), so the masked-out area around
/// tracked features, most of the image once tracking runs, costs almost nothing.
const BLOCK: usize = 16;

/// Reused buffers.
#[derive(Debug, Default)]
pub struct Detector {
    response: Vec<f32>,
    /// Structure tensor rows `[ixx, ixy, iyy]`, a ring of three image rows each.
    ring: [Vec<f32>; 3],
    candidates: Vec<(f32, u32, u32)>,
    occupancy: Vec<Vec<(f32, f32)>>,
    /// 1 where a new corner may go (outside `min_distance` of existing features).
    free: Vec<u8>,
    /// Per row, one bit per `BLOCK` columns: the block holds a free pixel (`act_free`), needs
    /// the response (`act_resp`: a free pixel in the block or a row above or below, for the
    /// 3x3 NMS), needs the structure tensor (`act_tensor`: the response's rows +-1).
    act_free: Vec<u64>,
    act_resp: Vec<u64>,
    act_tensor: Vec<u64>,
    per_cell: Vec<usize>,
    col: [Vec<f32>; 3],
}

/// Runs of consecutive set bits of a row's block mask, as block ranges `[b0, b1)` (an
/// iterator rather than a callback, so the loop bodies stay in the caller and are compiled with
/// its target features).
struct BlockRuns<'a> {
    words: &'a [u64],
    b: usize,
}

fn block_runs(words: &[u64]) -> BlockRuns<'_> {
    BlockRuns { words, b: 0 }
}

impl Iterator for BlockRuns<'_> {
    type Item = (usize, usize);

    #[inline(always)]
    fn next(&mut self) -> Option<(usize, usize)> {
        let n = self.words.len() * 64;
        while self.b < n {
            let word = self.words[self.b / 64] >> (self.b % 64);
            if word == 0 {
                self.b = (self.b / 64 + 1) * 64;
                continue;
            }
            self.b += word.trailing_zeros() as usize;
            let b0 = self.b;
            // Count the ones from b0, possibly across words.
            loop {
                let word = self.words[self.b / 64] >> (self.b % 64);
                let ones = (!word).trailing_zeros() as usize;
                let left = 64 - self.b % 64;
                if ones < left {
                    self.b += ones;
                    break;
                }
                self.b += left;
                if self.b >= n {
                    break;
                }
            }
            return Some((b0, self.b));
        }
        None
    }
}

impl Detector {
    /// Appends up to `wanted` new corners of `img` to `out`, keeping `min_distance` from each other
    /// and from `existing`.
    ///
    /// Only free pixels (farther than `min_distance` from `existing`) can become corners or set
    /// the quality threshold, so the response is computed only where a free pixel's value or
    /// 3x3 neighbourhood needs it; the corners are exactly those of a full-image response.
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
        if w < 3 || h < 3 {
            return; // no pixel has a full 3x3 neighbourhood: every response is 0
        }
        // As OpenCV with a mask: the quality threshold is relative to the best response where
        // new corners may go, so strong corners already tracked do not suppress the rest.
        self.free_mask(w, h, existing, p.min_distance);
        self.activity(w, h);
        let max = self.masked_response(img);
        if max <= 0.0 {
            return;
        }
        let thresh = p.quality_level * max;
        let b = p.border.max(2);
        self.candidates.clear();
        let (r, free) = (&self.response, &self.free);
        let nw = w.div_ceil(BLOCK).div_ceil(64);
        let (x_lo, x_hi) = (b, w.saturating_sub(b));
        for y in b..h.saturating_sub(b) {
            for (b0, b1) in block_runs(&self.act_free[y * nw..(y + 1) * nw]) {
                for x in (b0 * BLOCK).max(x_lo)..(b1 * BLOCK).min(x_hi) {
                    let v = r[y * w + x];
                    if v <= thresh || free[y * w + x] == 0 {
                        continue;
                    }
                    let is_max =
                        (y - 1..=y + 1).all(|yy| (x - 1..=x + 1).all(|xx| r[yy * w + xx] <= v));
                    if is_max {
                        self.candidates.push((v, x as u32, y as u32));
                    }
                }
            }
        }
        self.select(w, h, existing, wanted, p, out);
    }

    /// Fills the three block masks from `free` (see the fields).
    fn activity(&mut self, w: usize, h: usize) {
        let nb = w.div_ceil(BLOCK);
        let nw = nb.div_ceil(64);
        for m in [&mut self.act_free, &mut self.act_resp, &mut self.act_tensor] {
            m.clear();
            m.resize(h * nw, 0);
        }
        for y in 0..h {
            let row = &self.free[y * w..(y + 1) * w];
            for (k, chunk) in row.chunks(BLOCK).enumerate() {
                if chunk.iter().fold(0u8, |a, &f| a | f) != 0 {
                    self.act_free[y * nw + k / 64] |= 1 << (k % 64);
                }
            }
        }
        // Response rows are 1..h-1 (the image border's response is 0).
        for y in 1..h - 1 {
            for k in 0..nw {
                self.act_resp[y * nw + k] = self.act_free[(y - 1) * nw + k]
                    | self.act_free[y * nw + k]
                    | self.act_free[(y + 1) * nw + k];
            }
        }
        for y in 0..h {
            for k in 0..nw {
                let mut m = self.act_resp[y * nw + k];
                if y > 0 {
                    m |= self.act_resp[(y - 1) * nw + k];
                }
                if y + 1 < h {
                    m |= self.act_resp[(y + 1) * nw + k];
                }
                self.act_tensor[y * nw + k] = m;
            }
        }
    }

    /// The min-eigenvalue response where `act_resp` asks for it; returns the best response
    /// over the free pixels (0 if none is positive). On x86-64 with AVX2 the same code runs
    /// compiled for it (chosen at run time, [`crate::simd::level`]); the arithmetic is the same IEEE operations in the
    /// same order either way, so the values are bit-identical.
    fn masked_response(&mut self, img: &Level) -> f32 {
        #[cfg(target_arch = "x86_64")]
        if crate::simd::level().avx2_fma() {
            // SAFETY: the level never exceeds what the CPU runs, and this one has AVX2.
            return unsafe { self.masked_response_avx2(img) };
        }
        self.masked_response_impl(img)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn masked_response_avx2(&mut self, img: &Level) -> f32 {
        self.masked_response_impl(img)
    }

    /// Row by row: Sobel tensor rows into a three-row ring (only the blocks `act_tensor` marks,
    /// two columns wider each side), then the 3x3 box sum and the smaller eigenvalue (blocks of
    /// `act_resp`, one column wider each side for the NMS neighbours).
    #[inline(always)]
    fn masked_response_impl(&mut self, img: &Level) -> f32 {
        let (w, h) = (img.w, img.h);
        let nw = w.div_ceil(BLOCK).div_ceil(64);
        self.response.resize(w * h, 0.0);
        for r in self.ring.iter_mut().chain(self.col.iter_mut()) {
            r.resize(3 * w, 0.0);
        }
        let mut max = 0.0f32;
        for y in 0..h {
            // Tensor row y.
            let [rxx, rxy, ryy] = &mut self.ring;
            let slot = (y % 3) * w;
            for (b0, b1) in block_runs(&self.act_tensor[y * nw..(y + 1) * nw]) {
                let (x0, x1) = ((b0 * BLOCK).saturating_sub(2), (b1 * BLOCK + 2).min(w));
                tensor_row(
                    img,
                    y,
                    x0,
                    x1,
                    &mut rxx[slot..slot + w],
                    &mut rxy[slot..slot + w],
                    &mut ryy[slot..slot + w],
                );
            }
            // Response row y - 1 (its tensor rows y - 2 ..= y are now in the ring).
            if y < 2 {
                continue;
            }
            let yr = y - 1;
            let (sa, sb, sc) = ((yr - 1) % 3 * w, yr % 3 * w, (yr + 1) % 3 * w);
            let ring = &self.ring;
            let [ca, cb, cc] = &mut self.col;
            let row = &mut self.response[yr * w..(yr + 1) * w];
            let free = &self.free[yr * w..(yr + 1) * w];
            for (b0, b1) in block_runs(&self.act_resp[yr * nw..(yr + 1) * nw]) {
                let (x0, x1) = ((b0 * BLOCK).max(2) - 1, (b1 * BLOCK + 1).min(w - 1));
                if x0 >= x1 {
                    continue;
                }
                // Vertical sums over columns x0 - 1 ..= x1.
                let n = x1 - x0 + 2;
                for (k, out) in [&mut *ca, &mut *cb, &mut *cc].into_iter().enumerate() {
                    let src = &ring[k];
                    let (a, b, c) = (
                        &src[sa + x0 - 1..sa + x0 - 1 + n],
                        &src[sb + x0 - 1..sb + x0 - 1 + n],
                        &src[sc + x0 - 1..sc + x0 - 1 + n],
                    );
                    let out = &mut out[..n];
                    for i in 0..n {
                        out[i] = a[i] + b[i] + c[i];
                    }
                }
                let m = x1 - x0;
                let (a0, a1, a2) = (&ca[..m], &ca[1..m + 1], &ca[2..m + 2]);
                let (b0_, b1_, b2_) = (&cb[..m], &cb[1..m + 1], &cb[2..m + 2]);
                let (c0, c1, c2) = (&cc[..m], &cc[1..m + 1], &cc[2..m + 2]);
                let out = &mut row[x0..x1];
                for i in 0..m {
                    let a = 0.5 * (a0[i] + a1[i] + a2[i]);
                    let b = b0_[i] + b1_[i] + b2_[i];
                    let c = 0.5 * (c0[i] + c1[i] + c2[i]);
                    out[i] = a + c - ((a - c) * (a - c) + b * b).sqrt();
                }
                let f = &free[x0..x1];
                let mut lane = [0.0f32; 8];
                let (oc, fc) = (out.chunks_exact(8), f.chunks_exact(8));
                let (orem, frem) = (oc.remainder(), fc.remainder());
                for (o, f) in oc.zip(fc) {
                    for k in 0..8 {
                        let v = if f[k] != 0 { o[k] } else { 0.0 };
                        lane[k] = if v > lane[k] { v } else { lane[k] };
                    }
                }
                for (&o, &f) in orem.iter().zip(frem) {
                    if f != 0 && o > max {
                        max = o;
                    }
                }
                for v in lane {
                    if v > max {
                        max = v;
                    }
                }
            }
        }
        max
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
}

/// Sobel gradient products of row `y`, columns `x0..x1`, into `xx`, `xy`, `yy` (full-width
/// rows; the padded border acts as a replicated edge).
#[inline(always)]
fn tensor_row(
    img: &Level,
    y: usize,
    x0: usize,
    x1: usize,
    xx: &mut [f32],
    xy: &mut [f32],
    yy: &mut [f32],
) {
    let n = x1 - x0;
    let s = img.stride();
    let r0 = img.index(x0 as isize - 1, y as isize - 1);
    let (rm, rc, rp) = (
        &img.img[r0..r0 + n + 2],
        &img.img[r0 + s..r0 + s + n + 2],
        &img.img[r0 + 2 * s..r0 + 2 * s + n + 2],
    );
    // Equal-length views let the compiler drop bounds checks and vectorise.
    let (rm0, rm1, rm2) = (&rm[..n], &rm[1..n + 1], &rm[2..n + 2]);
    let (rc0, rc2) = (&rc[..n], &rc[2..n + 2]);
    let (rp0, rp1, rp2) = (&rp[..n], &rp[1..n + 1], &rp[2..n + 2]);
    let (xx, xy, yy) = (&mut xx[x0..x1], &mut xy[x0..x1], &mut yy[x0..x1]);
    for x in 0..n {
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::frontend::pyramid::Pyramid;
    use crate::simd::{SimdLevel, for_each_level};

    #[test]
    fn block_runs_cross_words() {
        let words = [0b1011u64 | 1 << 63, 0b1 | 1 << 5, u64::MAX];
        let runs: Vec<_> = block_runs(&words).collect();
        assert_eq!(runs, vec![(0, 2), (3, 4), (63, 65), (69, 70), (128, 192)]);
        assert_eq!(block_runs(&[0, 0]).count(), 0);
    }

    /// The full-image response as the detector computed it before masking: Sobel tensor
    /// images, then the 3x3 box sum and the smaller eigenvalue (border pixels 0).
    fn full_response(img: &Level) -> Vec<f32> {
        let (w, h) = (img.w, img.h);
        let mut t = [vec![0.0f32; w * h], vec![0.0; w * h], vec![0.0; w * h]];
        let mut r = vec![0.0f32; w * h];
        for y in 0..h {
            let [xx, xy, yy] = &mut t;
            let (a, b, c) = (
                &mut xx[y * w..(y + 1) * w],
                &mut xy[y * w..(y + 1) * w],
                &mut yy[y * w..(y + 1) * w],
            );
            for x in 0..w {
                let p = |dx: isize, dy: isize| {
                    img.img[img.index(x as isize + dx, y as isize + dy)] as f32
                };
                let gx = (p(1, -1) - p(-1, -1)) + 2.0 * (p(1, 0) - p(-1, 0)) + (p(1, 1) - p(-1, 1));
                let gy = (p(-1, 1) - p(-1, -1)) + 2.0 * (p(0, 1) - p(0, -1)) + (p(1, 1) - p(1, -1));
                a[x] = gx * gx;
                b[x] = gx * gy;
                c[x] = gy * gy;
            }
        }
        for y in 1..h - 1 {
            let col = |k: usize, x: usize| {
                t[k][(y - 1) * w + x] + t[k][y * w + x] + t[k][(y + 1) * w + x]
            };
            for x in 1..w - 1 {
                let a = 0.5 * (col(0, x - 1) + col(0, x) + col(0, x + 1));
                let b = col(1, x - 1) + col(1, x) + col(1, x + 1);
                let c = 0.5 * (col(2, x - 1) + col(2, x) + col(2, x + 1));
                r[y * w + x] = a + c - ((a - c) * (a - c) + b * b).sqrt();
            }
        }
        r
    }

    /// Corners from the full-image response: the threshold over the free pixels, 3x3 NMS, the
    /// same selection.
    fn reference_detect(
        img: &Level,
        existing: &[(f32, f32)],
        wanted: usize,
        p: &DetectParams,
    ) -> Vec<(f32, f32)> {
        let (w, h) = (img.w, img.h);
        let r = full_response(img);
        let mut d = Detector::default();
        d.free_mask(w, h, existing, p.min_distance);
        let max = r
            .iter()
            .zip(&d.free)
            .map(|(&r, &f)| if f != 0 { r } else { 0.0 })
            .fold(0.0f32, f32::max);
        let mut out = Vec::new();
        if max <= 0.0 {
            return out;
        }
        let thresh = p.quality_level * max;
        let b = p.border.max(2);
        for y in b..h - b {
            for x in b..w - b {
                let v = r[y * w + x];
                if v > thresh
                    && d.free[y * w + x] != 0
                    && (y - 1..=y + 1).all(|yy| (x - 1..=x + 1).all(|xx| r[yy * w + xx] <= v))
                {
                    d.candidates.push((v, x as u32, y as u32));
                }
            }
        }
        d.select(w, h, existing, wanted, p, &mut out);
        out
    }

    /// The masked response gives exactly the corners of the full-image response, with no, few
    /// and many existing features (most of the image masked), on sizes that are not a multiple
    /// of the block width, and the response agrees bit for bit at every free pixel; on every
    /// SIMD path.
    #[test]
    fn masked_detection_equals_full_response() {
        let levels = [SimdLevel::Portable, SimdLevel::Avx2Fma];
        for_each_level("shi-tomasi response", &levels, |_| {
            masked_detection_equals_full_response_here()
        });
    }

    fn masked_detection_equals_full_response_here() {
        for (w, h, seed) in [
            (160usize, 120usize, 1u32),
            (203, 97, 2),
            (752, 480, 3),
            (17, 9, 4),
        ] {
            let img: Vec<u8> = (0..w * h)
                .map(|i| {
                    let (x, y) = ((i % w) as u32, (i / w) as u32);
                    ((((x * 7) ^ (y * 13)).wrapping_mul(2654435761u32.wrapping_add(seed)) >> 24)
                        as u8
                        / 2)
                    .wrapping_add(((x / 9 + y / 7) % 2 * 100) as u8)
                })
                .collect();
            let mut p = Pyramid::default();
            p.build(&img, w, h, 1);
            let l = &p.levels[0];
            let full = full_response(l);
            let mut det = Detector::default();
            for (n_existing, md) in [
                (0usize, 10.0f32),
                (5, 10.0),
                (40, 12.0),
                (150, 30.0),
                (400, 30.0),
            ] {
                let existing: Vec<(f32, f32)> = (0..n_existing)
                    .map(|k| {
                        let k = k as u32 * 2654435761u32.wrapping_add(seed);
                        (
                            (k % w as u32) as f32 + 0.25,
                            ((k >> 11) % h as u32) as f32 + 0.5,
                        )
                    })
                    .collect();
                let dp = DetectParams {
                    min_distance: md,
                    ..Default::default()
                };
                let mut got = Vec::new();
                det.detect(l, &existing, 60, &dp, &mut got);
                assert_eq!(
                    got,
                    reference_detect(l, &existing, 60, &dp),
                    "{w}x{h}, {n_existing} existing"
                );
                for y in 1..h - 1 {
                    for x in 1..w - 1 {
                        if det.free[y * w + x] != 0 {
                            assert_eq!(
                                det.response[y * w + x].to_bits(),
                                full[y * w + x].to_bits()
                            );
                        }
                    }
                }
            }
        }
    }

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
