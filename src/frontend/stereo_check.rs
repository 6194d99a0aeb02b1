//! Rejection of ambiguous stereo matches: on a periodic surface (tiles, grilles, brick) a cam1
//! patch one period along the epipolar line looks exactly like the true match, so KLT may
//! converge on the wrong copy, and neither the back-check (the wrong copy tracks back to the
//! right cam0 point) nor the epipolar gate (the copy lies on the line) can tell. A wrong copy is
//! a wrong depth, which hurts more than a missing match, so a match whose patch has a rival
//! along the epipolar line is dropped: the feature stays a mono observation.
//!
//! The test compares the cam0 patch with cam1 patches at every pixel step along the epipolar
//! line through the match (zero-mean normalised cross-correlation, so the two sensors' gains do
//! not matter). Both images are sampled once on a grid aligned with the line, so each offset's
//! patch is a slice of one strip and the whole test costs a few thousand multiply-adds.

use super::pyramid::{Level, PAD};

/// Half-size of the compared patches, px (9 x 9, about the KLT window).
pub const PATCH_RADIUS: usize = 4;
/// How far either side of the match along the epipolar line a rival is looked for, px: two
/// periods of the finest patterns worth resolving, and more than KLT's basin of convergence.
pub const SEARCH_PX: usize = 32;
/// Offsets closer than this to the match belong to its own correlation peak, px.
pub const OWN_PEAK_PX: usize = 3;
/// A local correlation maximum elsewhere on the line is a rival when its score is within this of
/// the match's (ZNCC, 1 = identical): the true match of a distinctive patch scores 0.9-1 and
/// other places on the line well under 0.7, while copies of a periodic motif score as high as
/// the match.
pub const RIVAL_MARGIN: f32 = 0.1;
/// Patches flatter than this (standard deviation, grey levels) have no usable correlation.
const MIN_STD: f32 = 1.0;

const SIDE: usize = 2 * PATCH_RADIUS + 1;
const STRIP: usize = 2 * (SEARCH_PX + PATCH_RADIUS) + 1;

/// Bilinear sample of a padded level, or None outside the padded buffer.
#[inline]
fn sample(l: &Level, x: f32, y: f32) -> Option<f32> {
    let lim = PAD as f32 - 1.0;
    if !(x > -lim && y > -lim && x < (l.w as f32 + lim - 1.0) && y < (l.h as f32 + lim - 1.0)) {
        return None;
    }
    // x + PAD > 1 here, so truncation is floor (without the libm call).
    let (xf, yf) = (
        (x + PAD as f32) as i32 as f32 - PAD as f32,
        (y + PAD as f32) as i32 as f32 - PAD as f32,
    );
    let (fx, fy) = (x - xf, y - yf);
    let i = l.index(xf as isize, yf as isize);
    let s = l.stride();
    let p = |k: usize| l.img[k] as f32;
    let top = p(i) + fx * (p(i + 1) - p(i));
    let bot = p(i + s) + fx * (p(i + s + 1) - p(i + s));
    Some(top + fy * (bot - top))
}

/// Zero-mean normalised cross-correlation of the template (already zero-mean, unit norm) with
/// the strip's window starting at column `c0`; None when the window is flat.
fn zncc(tmpl: &[f32; SIDE * SIDE], strip: &[f32; STRIP * SIDE], c0: usize) -> Option<f32> {
    let n = (SIDE * SIDE) as f32;
    let (mut s, mut s2, mut st) = (0.0f32, 0.0f32, 0.0f32);
    for r in 0..SIDE {
        let row = &strip[r * STRIP + c0..r * STRIP + c0 + SIDE];
        for (c, &v) in row.iter().enumerate() {
            s += v;
            s2 += v * v;
            st += v * tmpl[r * SIDE + c];
        }
    }
    let var = s2 - s * s / n;
    if var <= MIN_STD * MIN_STD * n {
        return None;
    }
    // The template sums to zero, so the window's mean drops out of the cross term.
    Some(st / var.sqrt())
}

/// Whether the stereo match `q` (cam1 level 0) of `p` (cam0 level 0) is ambiguous: another
/// place within [`SEARCH_PX`] along the epipolar direction `dir` (unit, cam1 pixels) correlates
/// within [`RIVAL_MARGIN`] as well as the match itself. A match whose patches cannot be compared
/// (flat, or too near the border) is kept: the other checks decided on it.
pub fn is_ambiguous(
    left: &Level,
    right: &Level,
    p: (f32, f32),
    q: (f32, f32),
    dir: (f32, f32),
) -> bool {
    let perp = (-dir.1, dir.0);
    let r = PATCH_RADIUS as f32;
    let mut tmpl = [0.0f32; SIDE * SIDE];
    for b in 0..SIDE {
        for a in 0..SIDE {
            let (da, db) = (a as f32 - r, b as f32 - r);
            let x = p.0 + da * dir.0 + db * perp.0;
            let y = p.1 + da * dir.1 + db * perp.1;
            match sample(left, x, y) {
                Some(v) => tmpl[b * SIDE + a] = v,
                None => return false,
            }
        }
    }
    let mean = tmpl.iter().sum::<f32>() / (SIDE * SIDE) as f32;
    let mut norm = 0.0f32;
    for v in &mut tmpl {
        *v -= mean;
        norm += *v * *v;
    }
    if norm <= MIN_STD * MIN_STD * (SIDE * SIDE) as f32 {
        return false;
    }
    let inv = 1.0 / norm.sqrt();
    tmpl.iter_mut().for_each(|v| *v *= inv);

    // The strip: columns along the line (offset -SEARCH_PX - r ..= SEARCH_PX + r), rows across.
    // Samples off the image are NaN and poison the windows that reach them.
    let half = (SEARCH_PX + PATCH_RADIUS) as f32;
    let mut strip = [0.0f32; STRIP * SIDE];
    for b in 0..SIDE {
        for a in 0..STRIP {
            let (da, db) = (a as f32 - half, b as f32 - r);
            let x = q.0 + da * dir.0 + db * perp.0;
            let y = q.1 + da * dir.1 + db * perp.1;
            strip[b * STRIP + a] = sample(right, x, y).unwrap_or(f32::NAN);
        }
    }
    // scores[k] is the window centred at offset k - SEARCH_PX.
    let mut scores = [f32::NAN; 2 * SEARCH_PX + 1];
    for (k, s) in scores.iter_mut().enumerate() {
        if let Some(z) = zncc(&tmpl, &strip, k) {
            *s = z;
        }
    }
    let own = scores[SEARCH_PX];
    if own.is_nan() {
        return false;
    }
    (1..scores.len() - 1).any(|k| {
        let s = scores[k];
        k.abs_diff(SEARCH_PX) >= OWN_PEAK_PX
            && s >= own - RIVAL_MARGIN
            && s >= scores[k - 1]
            && s >= scores[k + 1]
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::frontend::pyramid::Pyramid;

    /// A level from a function of the pixel.
    fn level(w: usize, h: usize, f: impl Fn(usize, usize) -> u8) -> Level {
        let img: Vec<u8> = (0..w * h).map(|i| f(i % w, i / w)).collect();
        let mut p = Pyramid::default();
        p.build(&img, w, h, 1);
        p.levels[0].clone()
    }

    /// Seeded value noise (hash of the pixel), smoothed a little by averaging.
    fn noise(x: usize, y: usize, salt: u64) -> u8 {
        let h = |x: usize, y: usize| {
            let mut z = (x as u64) << 32 ^ y as u64 ^ salt;
            z = z.wrapping_mul(0x9e37_79b9_7f4a_7c15);
            z ^= z >> 29;
            z = z.wrapping_mul(0xbf58_476d_1ce4_e5b9);
            (z >> 56) as u32
        };
        ((h(x / 2, y / 2) + h(x / 2 + 1, y / 2) + h(x / 2, y / 2 + 1)) / 3) as u8
    }

    #[test]
    fn a_periodic_pattern_is_ambiguous_and_a_random_one_is_not() {
        let (w, h) = (160, 80);
        let shift = 7; // the true disparity
        let random_l = level(w, h, |x, y| noise(x, y, 1));
        let random_r = level(w, h, |x, y| noise(x + shift, y, 1));
        let period = 12;
        let periodic_l = level(w, h, |x, y| noise(x % period, y, 2));
        let periodic_r = level(w, h, |x, y| noise((x + shift) % period, y, 2));
        let p = (80.0, 40.0);
        let q = (80.0 - shift as f32, 40.0);
        assert!(!is_ambiguous(&random_l, &random_r, p, q, (1.0, 0.0)));
        assert!(is_ambiguous(&periodic_l, &periodic_r, p, q, (1.0, 0.0)));
        // A period along the line, not across it: vertical repetition is harmless.
        let rows_l = level(w, h, |x, y| noise(x, y % period, 3));
        let rows_r = level(w, h, |x, y| noise(x + shift, y % period, 3));
        assert!(!is_ambiguous(&rows_l, &rows_r, p, q, (1.0, 0.0)));
        // Off the image or flat: no verdict, the match is kept.
        let flat = level(w, h, |_, _| 90);
        assert!(!is_ambiguous(&flat, &flat, p, q, (1.0, 0.0)));
        assert!(!is_ambiguous(
            &periodic_l,
            &periodic_r,
            (-30.0, 40.0),
            (-37.0, 40.0),
            (1.0, 0.0)
        ));
    }
}
