//! Drift correction of tracks: every feature keeps its appearance where it was first seen (its
//! anchor patch), and each frame the frame-to-frame KLT position is refined by aligning that
//! patch with an affine warp (inverse compositional, Baker & Matthews), with the intensities of
//! both sides normalised to zero mean and unit variance (exposure changes do not bias it).
//!
//! Why: translation-only KLT from frame to frame lets a feature slide over the surface as its
//! patch deforms with the viewpoint. On the simulator (`examples/track_drift.rs`) the error
//! grows with the track's age; aligning the first appearance by translation alone did not help,
//! so the deformation, not the chaining, causes it. The estimator sees that as inconsistent
//! observations: with the true projections instead (`examples/oracle_vio.rs`), its ATE on the
//! same flight was several times smaller (`BENCHMARKS.md`, track drift).

use nalgebra::{Matrix2, Matrix6, Vector2, Vector6};

use super::pyramid::Level;

/// Half side of the anchor patch, px (the patch is `2 HALF + 1` square).
pub const HALF: usize = 10;
const SIDE: usize = 2 * HALF + 1;
const N: usize = SIDE * SIDE;
/// Floats of one stored anchor: normalised values, six steepest-descent images, the inverse
/// Hessian (row-major 6 x 6).
pub const ANCHOR_LEN: usize = 7 * N + 36;

/// Alignment settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AffineParams {
    /// Gauss-Newton iterations at most.
    pub max_iterations: usize,
    /// Stop when the patch centre moves less than this, px.
    pub epsilon: f32,
    /// Accept only when the normalised patches correlate at least this well (ZNCC).
    pub min_zncc: f32,
    /// Accept only when the warp's singular values stay within [1/max_scale, max_scale].
    pub max_scale: f32,
}

impl Default for AffineParams {
    fn default() -> Self {
        AffineParams {
            max_iterations: 10,
            epsilon: 0.02,
            min_zncc: 0.8,
            max_scale: 1.6,
        }
    }
}

/// Bilinear sample of level `l` at (x, y); `None` outside the image (the replicated border
/// keeps the four taps inside the buffer up to `PAD - 1` px past the edge, which is not used).
#[inline]
fn sample(l: &Level, x: f32, y: f32) -> Option<f32> {
    if !(x >= 0.0 && y >= 0.0 && x <= (l.w - 1) as f32 && y <= (l.h - 1) as f32) {
        return None;
    }
    let (x0, y0) = (x.floor(), y.floor());
    let (fx, fy) = (x - x0, y - y0);
    let i = l.index(x0 as isize, y0 as isize);
    let s = l.stride();
    let img = &l.img;
    let (a, b, c, d) = (
        img[i] as f32,
        img[i + 1] as f32,
        img[i + s] as f32,
        img[i + s + 1] as f32,
    );
    Some(a + fx * (b - a) + fy * (c - a) + fx * fy * (a - b - c + d))
}

/// Dot product in eight independent lanes (vectorises without fast-math).
#[inline(always)]
fn dot(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0.0f32; 8];
    let (ca, cb) = (a.chunks_exact(8), b.chunks_exact(8));
    let tail: f32 = ca
        .remainder()
        .iter()
        .zip(cb.remainder())
        .map(|(x, y)| x * y)
        .sum();
    for (x, y) in ca.zip(cb) {
        for k in 0..8 {
            acc[k] += x[k] * y[k];
        }
    }
    acc.iter().sum::<f32>() + tail
}

/// Normalises `v` in place to zero mean and unit variance; returns the standard deviation.
#[inline(always)]
fn normalise(v: &mut [f32]) -> f32 {
    let n = v.len() as f32;
    let mean = v.iter().sum::<f32>() / n;
    let var = v.iter().map(|x| (x - mean) * (x - mean)).sum::<f32>() / n;
    let sd = var.sqrt().max(1e-6);
    for x in v.iter_mut() {
        *x = (*x - mean) / sd;
    }
    sd
}

/// Stores the anchor of feature `p` of `l` (level 0) into `out` (`ANCHOR_LEN` floats); false
/// when the patch leaves the image or is too weakly textured for an affine fit.
pub fn sample_anchor(l: &Level, p: (f32, f32), out: &mut [f32]) -> bool {
    // Values on a (SIDE + 2)^2 grid; gradients by central differences inside it.
    const S2: usize = SIDE + 2;
    let mut grid = [0.0f32; S2 * S2];
    let h = HALF as f32 + 1.0;
    for r in 0..S2 {
        for c in 0..S2 {
            match sample(l, p.0 - h + c as f32, p.1 - h + r as f32) {
                Some(v) => grid[r * S2 + c] = v,
                None => return false,
            }
        }
    }
    let (t, rest) = out.split_at_mut(N);
    let (sd, hinv) = rest.split_at_mut(6 * N);
    for r in 0..SIDE {
        for c in 0..SIDE {
            t[r * SIDE + c] = grid[(r + 1) * S2 + c + 1];
        }
    }
    let scale = normalise(t);
    if scale < 2.0 {
        return false;
    }
    let mut hess = Matrix6::<f64>::zeros();
    for r in 0..SIDE {
        for c in 0..SIDE {
            let i = r * SIDE + c;
            let g = (r + 1) * S2 + c + 1;
            let gx = 0.5 * (grid[g + 1] - grid[g - 1]) / scale;
            let gy = 0.5 * (grid[g + S2] - grid[g - S2]) / scale;
            let (x, y) = (c as f32 - HALF as f32, r as f32 - HALF as f32);
            let s = [gx * x, gy * x, gx * y, gy * y, gx, gy];
            for (k, v) in s.iter().enumerate() {
                sd[k * N + i] = *v;
            }
            let s = Vector6::from_iterator(s.iter().map(|&v| v as f64));
            hess += s * s.transpose();
        }
    }
    let Some(inv) = hess.cholesky().map(|c| c.inverse()) else {
        return false;
    };
    // A patch whose weakest affine direction is barely constrained would wander.
    if !inv.iter().all(|v| v.is_finite()) || inv.diagonal().max() > 1.0 {
        return false;
    }
    for (k, v) in inv.iter().enumerate() {
        // nalgebra is column-major; the matrix is symmetric, so the order does not matter.
        hinv[k] = *v as f32;
    }
    true
}

/// The result of an alignment: the patch centre in the new image and the warp's linear part.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Aligned {
    pub centre: (f32, f32),
    pub warp: [f32; 4],
    pub zncc: f32,
}

/// Aligns a stored anchor with `l` (level 0), starting from centre `guess` and linear part
/// `warp` (row-major 2 x 2; identity for a new anchor). `None` when the patch leaves the
/// image, the fit diverges, or the result fails the acceptance tests of `params`.
///
/// On x86-64 CPUs with AVX2 and FMA the same code runs compiled for them (chosen at run time,
/// [`crate::simd::level`]).
pub fn align(
    anchor: &[f32],
    l: &Level,
    guess: (f32, f32),
    warp: [f32; 4],
    params: &AffineParams,
) -> Option<Aligned> {
    #[cfg(target_arch = "x86_64")]
    if crate::simd::level().avx2_fma() {
        // SAFETY: the level never exceeds what the CPU runs, and this one has AVX2 and FMA.
        return unsafe { align_avx2(anchor, l, guess, warp, params) };
    }
    align_impl(anchor, l, guess, warp, params)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn align_avx2(
    anchor: &[f32],
    l: &Level,
    guess: (f32, f32),
    warp: [f32; 4],
    params: &AffineParams,
) -> Option<Aligned> {
    align_impl(anchor, l, guess, warp, params)
}

#[inline(always)]
fn align_impl(
    anchor: &[f32],
    l: &Level,
    guess: (f32, f32),
    warp: [f32; 4],
    params: &AffineParams,
) -> Option<Aligned> {
    let (t, rest) = anchor.split_at(N);
    let (sd, hinv) = rest.split_at(6 * N);
    let hinv = Matrix6::<f32>::from_column_slice(hinv);
    let mut a = Matrix2::new(warp[0], warp[1], warp[2], warp[3]);
    let mut c = Vector2::new(guess.0, guess.1);
    let mut img = [0.0f32; N];
    let mut zncc = 0.0;
    let (wmax, hmax) = ((l.w - 1) as f32, (l.h - 1) as f32);
    let (stride, data) = (l.stride(), &l.img[..]);
    for it in 0..params.max_iterations.max(1) {
        // The warped patch is a parallelogram: inside the image when its corners are.
        let h = HALF as f32;
        for (sx, sy) in [(-h, -h), (h, -h), (-h, h), (h, h)] {
            let q = c + a * Vector2::new(sx, sy);
            if !(q.x >= 0.0 && q.y >= 0.0 && q.x < wmax && q.y < hmax) {
                return None;
            }
        }
        let (dx, dy) = (a.column(0).into_owned(), a.column(1).into_owned());
        for r in 0..SIDE {
            let mut q = c + (r as f32 - h) * dy - h * dx;
            let row = &mut img[r * SIDE..(r + 1) * SIDE];
            for v in row.iter_mut() {
                // q >= 0 (checked above): truncation is floor, without a libm call.
                let (x0, y0) = (q.x as i32, q.y as i32);
                let (fx, fy) = (q.x - x0 as f32, q.y - y0 as f32);
                let i = l.index(x0 as isize, y0 as isize);
                debug_assert!(i + stride + 1 < data.len());
                // SAFETY: the corners test above keeps every sample inside the image, so the
                // four taps (x0..=x0+1, y0..=y0+1) are inside the padded buffer.
                let (p00, p01, p10, p11) = unsafe {
                    (
                        *data.get_unchecked(i) as f32,
                        *data.get_unchecked(i + 1) as f32,
                        *data.get_unchecked(i + stride) as f32,
                        *data.get_unchecked(i + stride + 1) as f32,
                    )
                };
                *v = p00 + fx * (p01 - p00) + fy * (p10 - p00) + fx * fy * (p00 - p01 - p10 + p11);
                q += dx;
            }
        }
        normalise(&mut img);
        let mut sse = 0.0f32;
        for (v, &tv) in img.iter_mut().zip(t) {
            *v -= tv;
            sse += *v * *v;
        }
        let mut b = Vector6::<f32>::zeros();
        for k in 0..6 {
            b[k] = dot(&sd[k * N..(k + 1) * N], &img);
        }
        // For unit-variance patches, mean squared difference = 2 (1 - ZNCC).
        zncc = 1.0 - 0.5 * sse / N as f32;
        let dp = hinv * b;
        // Inverse compositional update: W <- W o W(dp)^-1.
        let ad = Matrix2::new(1.0 + dp[0], dp[2], dp[1], 1.0 + dp[3]);
        let ad_inv = ad.try_inverse()?;
        let td = Vector2::new(dp[4], dp[5]);
        let step = a * (ad_inv * td);
        c -= step;
        a *= ad_inv;
        if !(c.x.is_finite() && c.y.is_finite()) {
            return None;
        }
        if step.norm() < params.epsilon && it > 0 {
            break;
        }
    }
    let sv = a.singular_values();
    let (lo, hi) = (sv.min(), sv.max());
    let ok = zncc >= params.min_zncc && hi <= params.max_scale && lo >= 1.0 / params.max_scale;
    ok.then_some(Aligned {
        centre: (c.x, c.y),
        warp: [a[(0, 0)], a[(0, 1)], a[(1, 0)], a[(1, 1)]],
        zncc,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::frontend::pyramid::Pyramid;
    use crate::simd::{SimdLevel, for_each_level};

    const LEVELS: [SimdLevel; 2] = [SimdLevel::Portable, SimdLevel::Avx2Fma];

    /// A smooth texture, rendered through the affine map x_img = m (x_tex) + t.
    fn render(m: Matrix2<f64>, t: Vector2<f64>, gain: f64, bias: f64) -> Pyramid {
        let (w, h) = (160usize, 120usize);
        let inv = m.try_inverse().unwrap();
        let tex = |p: Vector2<f64>| {
            let (x, y) = (p.x, p.y);
            128.0
                + 40.0 * (0.31 * x + 0.17 * y).sin()
                + 30.0 * (0.23 * y - 0.11 * x + 1.0).cos()
                + 20.0 * (0.47 * x * 0.7 + 0.29 * y).sin() * (0.13 * y).cos()
        };
        let mut img = vec![0u8; w * h];
        for y in 0..h {
            for x in 0..w {
                let p = inv * (Vector2::new(x as f64, y as f64) - t);
                img[y * w + x] = (gain * tex(p) + bias).round().clamp(0.0, 255.0) as u8;
            }
        }
        let mut p = Pyramid::default();
        p.build(&img, w, h, 1);
        p
    }

    /// On every SIMD path, which agree to rounding.
    #[test]
    fn recovers_a_known_affine_warp_under_an_exposure_change() {
        let a = render(Matrix2::identity(), Vector2::zeros(), 1.0, 0.0);
        // 8 % zoom, 4 deg rotation, some shear, moved by (3.3, -2.1); darker and offset.
        let (c, s) = (4f64.to_radians().cos(), 4f64.to_radians().sin());
        let m = Matrix2::new(c, -s, s, c) * Matrix2::new(1.08, 0.03, 0.0, 1.05);
        let t = Vector2::new(3.3, -2.1);
        let b = render(m, t, 0.8, 12.0);
        let p0 = Vector2::new(80.0, 60.0);
        let truth = m * p0 + t;
        let mut anchor = vec![0.0f32; ANCHOR_LEN];
        assert!(sample_anchor(&a.levels[0], (80.0, 60.0), &mut anchor));
        // Start half a pixel off with the identity warp, as after frame-to-frame tracking.
        let guess = ((truth.x + 0.4) as f32, (truth.y - 0.3) as f32);
        let mut portable = None;
        for_each_level("affine align", &LEVELS, |level| {
            let r = align(
                &anchor,
                &b.levels[0],
                guess,
                [1.0, 0.0, 0.0, 1.0],
                &AffineParams::default(),
            )
            .expect("aligns");
            let err = ((r.centre.0 as f64 - truth.x).powi(2)
                + (r.centre.1 as f64 - truth.y).powi(2))
            .sqrt();
            assert!(err < 0.03, "{level}: centre off by {err} px: {r:?}");
            for (k, v) in r.warp.iter().enumerate() {
                assert!((*v as f64 - m[(k / 2, k % 2)]).abs() < 0.02, "{r:?} vs {m}");
            }
            assert!(r.zncc > 0.99, "{r:?}");
            match &portable {
                None => portable = Some(r),
                Some(w) => {
                    let d = (r.centre.0 - w.centre.0)
                        .abs()
                        .max((r.centre.1 - w.centre.1).abs());
                    assert!(d < 1e-3, "{level} {r:?} vs portable {w:?}");
                }
            }
        });
    }

    #[test]
    fn refuses_flat_patches_the_image_edge_and_a_wrong_place() {
        let a = render(Matrix2::identity(), Vector2::zeros(), 1.0, 0.0);
        let mut anchor = vec![0.0f32; ANCHOR_LEN];
        assert!(!sample_anchor(&a.levels[0], (3.0, 60.0), &mut anchor));
        let mut flat = Pyramid::default();
        flat.build(&[77u8; 160 * 120], 160, 120, 1);
        assert!(!sample_anchor(&flat.levels[0], (80.0, 60.0), &mut anchor));
        assert!(sample_anchor(&a.levels[0], (80.0, 60.0), &mut anchor));
        let id = [1.0, 0.0, 0.0, 1.0];
        let p = AffineParams::default();
        for_each_level("affine align", &LEVELS, |level| {
            assert!(align(&anchor, &a.levels[0], (150.0, 60.0), id, &p).is_none());
            // Another part of the texture does not correlate well enough to be accepted.
            let elsewhere = align(&anchor, &a.levels[0], (40.0, 30.0), id, &p);
            assert!(
                elsewhere.is_none_or(|r| (r.centre.0 - 80.0).abs() < 0.05),
                "{level}: {elsewhere:?}"
            );
        });
    }
}
