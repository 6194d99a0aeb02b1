//! Pyramidal Lucas-Kanade (Bouguet's forward-additive scheme, as OpenCV's
//! `calcOpticalFlowPyrLK`): at each level from coarse to fine, the template window and its
//! gradients are sampled once from the previous image, then Gauss-Newton steps move the window
//! in the next image until the step is below `epsilon`.
//!
//! Template gradients come from a Scharr stencil on the interpolated patch, so pyramids hold
//! only 8-bit images. The whole window shares one sub-pixel offset, so bilinear sampling is four contiguous row
//! reads with fixed weights; rows are processed in lanes of 8 so the compiler vectorises the
//! reductions without fast-math.

use std::cell::RefCell;

use super::pyramid::{Level, PAD, Pyramid};

/// Lucas-Kanade settings (OpenCV's names in brackets).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct KltParams {
    /// Window side in pixels, odd (winSize).
    pub window: usize,
    /// Pyramid levels above the full-resolution image (maxLevel).
    pub levels: usize,
    /// Iterations per level (criteria.maxCount).
    pub max_iterations: usize,
    /// Stop when the step is shorter than this, pixels (criteria.epsilon).
    pub epsilon: f32,
    /// Reject windows whose structure tensor's smaller eigenvalue per pixel is below this
    /// (minEigThreshold), in grey levels^2 per pixel: OpenCV's fixed-point scaling works out
    /// to exactly these units, so its default 1e-4 means the same here.
    pub min_eigen: f32,
}

impl Default for KltParams {
    fn default() -> Self {
        // VINS-Fusion's tracker: 21 x 21, 3 levels, 30 iterations, 0.01 px.
        KltParams {
            window: 21,
            levels: 3,
            max_iterations: 30,
            epsilon: 0.01,
            min_eigen: 1e-4,
        }
    }
}

/// Lane width of the vectorised inner loops.
const LANES: usize = 8;
/// Largest supported window (template buffers are sized for it).
pub const MAX_WINDOW: usize = 31;
const MAX_ROW: usize = MAX_WINDOW.div_ceil(LANES) * LANES;

/// Row length of the sampled patch, padded so lane-wide reads stay inside.
const PATCH_ROW: usize = (MAX_WINDOW + 2).div_ceil(LANES) * LANES + LANES;

/// Per-thread template buffers: values and gradients of the window, rows padded to `LANES`, and
/// the interpolated patch they are computed from.
struct Template {
    val: [f32; MAX_WINDOW * MAX_ROW],
    gx: [f32; MAX_WINDOW * MAX_ROW],
    gy: [f32; MAX_WINDOW * MAX_ROW],
    patch: [f32; MAX_PATCH * PATCH_ROW],
}

thread_local! {
    static TEMPLATE: RefCell<Box<Template>> = RefCell::new(Box::new(Template {
        val: [0.0; MAX_WINDOW * MAX_ROW],
        gx: [0.0; MAX_WINDOW * MAX_ROW],
        gy: [0.0; MAX_WINDOW * MAX_ROW],
        patch: [0.0; MAX_PATCH * PATCH_ROW],
    }));
}

/// Whether a window with top-left integer corner (x0, y0) and side `win` stays inside the padded
/// buffer, counting the lane-rounded row reads and the extra bilinear row and column.
#[inline]
fn window_fits(l: &Level, x0: isize, y0: isize, win: usize) -> bool {
    let p = PAD as isize - 1;
    let read = (win.div_ceil(LANES) * LANES + 1) as isize;
    x0 >= -p && y0 >= -p && x0 + read < l.w as isize + p && y0 + win as isize + 1 < l.h as isize + p
}

/// Top-left integer corner of a `win` window centred on `c` and the bilinear weights
/// (w00, w01, w10, w11) of its sub-pixel offset, shared by every pixel of the window.
#[inline(always)]
fn window_corner(c: (f32, f32), win: usize) -> (isize, isize, [f32; 4]) {
    let half = (win / 2) as f32;
    let (px, py) = (c.0 - half, c.1 - half);
    let (x0, y0) = (px.floor(), py.floor());
    let (fx, fy) = (px - x0, py - y0);
    let w = [
        (1.0 - fx) * (1.0 - fy),
        fx * (1.0 - fy),
        (1.0 - fx) * fy,
        fx * fy,
    ];
    (x0 as isize, y0 as isize, w)
}

/// Bilinear samples of `LANES` consecutive columns starting at `base` between rows `j0` and
/// `j1` (weights `w` = w00, w01, w10, w11). Fixed-size views at each tap offset are plain
/// lane-wide loads without bounds checks, so this vectorises (a shifted index into one array
/// would be scalarised).
#[inline(always)]
fn bilinear_lanes(j0: &[u8], j1: &[u8], base: usize, w: [f32; 4]) -> [f32; LANES] {
    let a: &[u8; LANES] = j0[base..base + LANES].try_into().expect("row slice");
    let b: &[u8; LANES] = j0[base + 1..base + 1 + LANES]
        .try_into()
        .expect("row slice");
    let c: &[u8; LANES] = j1[base..base + LANES].try_into().expect("row slice");
    let d: &[u8; LANES] = j1[base + 1..base + 1 + LANES]
        .try_into()
        .expect("row slice");
    let mut out = [0.0f32; LANES];
    for k in 0..LANES {
        out[k] = w[0] * a[k] as f32 + w[1] * b[k] as f32 + w[2] * c[k] as f32 + w[3] * d[k] as f32;
    }
    out
}

/// Side of the sampled patch: the window plus a one-pixel ring for the gradient stencil.
const MAX_PATCH: usize = MAX_WINDOW + 2;

/// Samples the window of `prev` at level `l` around `c` (level pixels) into `t`, with gradients
/// from a Scharr stencil on the interpolated patch itself (no gradient images are needed);
/// returns the structure tensor (a11, a12, a22), or None if the window leaves the buffer.
#[inline(always)]
fn sample_template(
    l: &Level,
    c: (f32, f32),
    win: usize,
    t: &mut Template,
) -> Option<(f32, f32, f32)> {
    let (x0, y0, [w00, w01, w10, w11]) = window_corner(c, win);
    if !window_fits(l, x0 - 1, y0 - 1, win + 2) {
        return None;
    }
    let stride = l.stride();
    // Interpolated (win + 2)^2 patch, rows of MAX_PATCH.
    let side = win + 2;
    let chunks = side.div_ceil(LANES);
    let patch = &mut t.patch;
    for r in 0..side {
        let i0 = l.index(x0 - 1, y0 - 1 + r as isize);
        let (j0, j1) = (
            &l.img[i0..i0 + chunks * LANES + 1],
            &l.img[i0 + stride..i0 + stride + chunks * LANES + 1],
        );
        for c in 0..chunks {
            let base = c * LANES;
            let o = r * PATCH_ROW + base;
            patch[o..o + LANES].copy_from_slice(&bilinear_lanes(
                j0,
                j1,
                base,
                [w00, w01, w10, w11],
            ));
        }
    }
    let wchunks = win.div_ceil(LANES);
    let (mut a11, mut a12, mut a22) = ([0.0f32; LANES], [0.0f32; LANES], [0.0f32; LANES]);
    for r in 0..win {
        let (pm, p0, pp) = (
            &patch[r * PATCH_ROW..],
            &patch[(r + 1) * PATCH_ROW..],
            &patch[(r + 2) * PATCH_ROW..],
        );
        let o = r * MAX_ROW;
        for c in 0..wchunks {
            let base = c * LANES;
            let tap = |row: &[f32], k: usize| -> [f32; LANES] {
                row[base + k..base + k + LANES]
                    .try_into()
                    .expect("patch row")
            };
            let (m0, m1, m2) = (tap(pm, 0), tap(pm, 1), tap(pm, 2));
            let (c0, c1, c2) = (tap(p0, 0), tap(p0, 1), tap(p0, 2));
            let (q0, q1, q2) = (tap(pp, 0), tap(pp, 1), tap(pp, 2));
            let (mut gx, mut gy) = ([0.0f32; LANES], [0.0f32; LANES]);
            let v = c1;
            for k in 0..LANES {
                // Columns past the window get zero weight, so they add nothing to any sum.
                let m = if base + k < win { 1.0 / 32.0 } else { 0.0 };
                gx[k] =
                    m * (3.0 * (m2[k] - m0[k]) + 10.0 * (c2[k] - c0[k]) + 3.0 * (q2[k] - q0[k]));
                gy[k] =
                    m * (3.0 * (q0[k] - m0[k]) + 10.0 * (q1[k] - m1[k]) + 3.0 * (q2[k] - m2[k]));
                a11[k] += gx[k] * gx[k];
                a12[k] += gx[k] * gy[k];
                a22[k] += gy[k] * gy[k];
            }
            t.val[o + base..o + base + LANES].copy_from_slice(&v);
            t.gx[o + base..o + base + LANES].copy_from_slice(&gx);
            t.gy[o + base..o + base + LANES].copy_from_slice(&gy);
        }
    }
    let sum = |a: [f32; LANES]| a.iter().sum::<f32>();
    Some((sum(a11), sum(a12), sum(a22)))
}

/// One Gauss-Newton right-hand side: b = sum (J - I) grad I over the window at (x, y) of `next`.
#[inline(always)]
fn mismatch(l: &Level, p: (f32, f32), win: usize, t: &Template) -> Option<(f32, f32)> {
    let (x0, y0, [w00, w01, w10, w11]) = window_corner(p, win);
    if !window_fits(l, x0, y0, win) {
        return None;
    }
    let stride = l.stride();
    let chunks = win.div_ceil(LANES);
    #[cfg(target_arch = "x86_64")]
    if crate::simd::level().avx2_fma() {
        let i0 = l.index(x0, y0);
        // SAFETY: AVX2/FMA are present (the level never exceeds what the CPU runs);
        // `window_fits` guarantees that every row read (chunks * LANES + 1 bytes from
        // i0 + r * stride, r <= win) lies inside the buffer.
        return Some(unsafe {
            x86::mismatch_avx2(&l.img, i0, stride, win, chunks, [w00, w01, w10, w11], t)
        });
    }
    Some(mismatch_portable(l, x0, y0, win, [w00, w01, w10, w11], t))
}

/// The portable twin of the AVX2 kernel (also its reference in the tests).
#[inline(always)]
fn mismatch_portable(
    l: &Level,
    x0: isize,
    y0: isize,
    win: usize,
    w: [f32; 4],
    t: &Template,
) -> (f32, f32) {
    let stride = l.stride();
    let chunks = win.div_ceil(LANES);
    let mut b1 = [0.0f32; LANES];
    let mut b2 = [0.0f32; LANES];
    for r in 0..win {
        let i0 = l.index(x0, y0 + r as isize);
        let i1 = i0 + stride;
        // Rows are read LANES at a time; the padded border guarantees the extra columns exist.
        let n = chunks * LANES + 1;
        let (j0, j1) = (&l.img[i0..i0 + n], &l.img[i1..i1 + n]);
        let o = r * MAX_ROW;
        for c in 0..chunks {
            let base = c * LANES;
            let jv = bilinear_lanes(j0, j1, base, w);
            let tv: &[f32; LANES] = t.val[o + base..o + base + LANES]
                .try_into()
                .expect("template");
            let tx: &[f32; LANES] = t.gx[o + base..o + base + LANES]
                .try_into()
                .expect("template");
            let ty: &[f32; LANES] = t.gy[o + base..o + base + LANES]
                .try_into()
                .expect("template");
            for k in 0..LANES {
                let d = jv[k] - tv[k];
                b1[k] += d * tx[k];
                b2[k] += d * ty[k];
            }
        }
    }
    (b1.iter().sum(), b2.iter().sum())
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use std::arch::x86_64::*;

    use super::{LANES, MAX_ROW, Template};

    /// The Gauss-Newton right-hand side with explicit AVX2: eight window columns per step.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn mismatch_avx2(
        img: &[u8],
        i0: usize,
        stride: usize,
        win: usize,
        chunks: usize,
        w: [f32; 4],
        t: &Template,
    ) -> (f32, f32) {
        debug_assert!(i0 + win * stride + chunks * LANES < img.len());
        let (w00, w01, w10, w11) = (
            _mm256_set1_ps(w[0]),
            _mm256_set1_ps(w[1]),
            _mm256_set1_ps(w[2]),
            _mm256_set1_ps(w[3]),
        );
        let (mut b1, mut b2) = (_mm256_setzero_ps(), _mm256_setzero_ps());
        let base = img.as_ptr();
        let load8 = |p: *const u8| -> __m256 {
            // SAFETY: callers pass pointers with 8 readable bytes (see the function's contract).
            unsafe {
                _mm256_cvtepi32_ps(_mm256_cvtepu8_epi32(_mm_loadl_epi64(p as *const __m128i)))
            }
        };
        for r in 0..win {
            let row0 = unsafe { base.add(i0 + r * stride) };
            let row1 = unsafe { row0.add(stride) };
            let o = r * MAX_ROW;
            for c in 0..chunks {
                let q = c * LANES;
                let (a, b) = (
                    load8(unsafe { row0.add(q) }),
                    load8(unsafe { row0.add(q + 1) }),
                );
                let (cc, d) = (
                    load8(unsafe { row1.add(q) }),
                    load8(unsafe { row1.add(q + 1) }),
                );
                let j = _mm256_fmadd_ps(
                    w11,
                    d,
                    _mm256_fmadd_ps(w10, cc, _mm256_fmadd_ps(w01, b, _mm256_mul_ps(w00, a))),
                );
                let tv = unsafe { _mm256_loadu_ps(t.val.as_ptr().add(o + q)) };
                let tx = unsafe { _mm256_loadu_ps(t.gx.as_ptr().add(o + q)) };
                let ty = unsafe { _mm256_loadu_ps(t.gy.as_ptr().add(o + q)) };
                let diff = _mm256_sub_ps(j, tv);
                b1 = _mm256_fmadd_ps(diff, tx, b1);
                b2 = _mm256_fmadd_ps(diff, ty, b2);
            }
        }
        let mut o1 = [0.0f32; 8];
        let mut o2 = [0.0f32; 8];
        unsafe {
            _mm256_storeu_ps(o1.as_mut_ptr(), b1);
            _mm256_storeu_ps(o2.as_mut_ptr(), b2);
        }
        (o1.iter().sum(), o2.iter().sum())
    }
}

/// Tracks `p` (level-0 pixels) from `prev` to `next`, starting from `guess`. Returns the tracked
/// position, or None when the window leaves the image or its texture is too weak.
///
/// On x86-64 CPUs with AVX2 and FMA the same code runs compiled for them (chosen at run time by
/// [`crate::simd::level`], so the binary still runs on older CPUs); results agree to float
/// rounding.
pub fn track(
    prev: &Pyramid,
    next: &Pyramid,
    p: (f32, f32),
    guess: (f32, f32),
    params: &KltParams,
) -> Option<(f32, f32)> {
    TEMPLATE.with(|cell| {
        let t: &mut Template = &mut cell.borrow_mut();
        #[cfg(target_arch = "x86_64")]
        if crate::simd::level().avx2_fma() {
            // SAFETY: the level never exceeds what the CPU runs, and this one has AVX2 and FMA.
            return unsafe { track_avx2(prev, next, p, guess, params, t) };
        }
        track_impl(prev, next, p, guess, params, t)
    })
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn track_avx2(
    prev: &Pyramid,
    next: &Pyramid,
    p: (f32, f32),
    guess: (f32, f32),
    params: &KltParams,
    t: &mut Template,
) -> Option<(f32, f32)> {
    track_impl(prev, next, p, guess, params, t)
}

#[inline(always)]
fn track_impl(
    prev: &Pyramid,
    next: &Pyramid,
    p: (f32, f32),
    guess: (f32, f32),
    params: &KltParams,
    t: &mut Template,
) -> Option<(f32, f32)> {
    let win = params.window.clamp(3, MAX_WINDOW) | 1;
    let top = params
        .levels
        .min(prev.levels.len() - 1)
        .min(next.levels.len() - 1);
    {
        let scale0 = 1.0 / (1u32 << top) as f32;
        let mut q = (guess.0 * scale0, guess.1 * scale0);
        let area = (win * win) as f32;
        for level in (0..=top).rev() {
            let s = 1.0 / (1u32 << level) as f32;
            let c = (p.0 * s, p.1 * s);
            let (lp, ln) = (&prev.levels[level], &next.levels[level]);
            let Some((a11, a12, a22)) = sample_template(lp, c, win, t) else {
                if level == 0 {
                    return None;
                }
                q = (q.0 * 2.0, q.1 * 2.0);
                continue;
            };
            let det = a11 * a22 - a12 * a12;
            let min_eig =
                (a11 + a22 - ((a11 - a22) * (a11 - a22) + 4.0 * a12 * a12).sqrt()) / (2.0 * area);
            if min_eig < params.min_eigen || det < f32::EPSILON {
                if level == 0 {
                    return None;
                }
                q = (q.0 * 2.0, q.1 * 2.0);
                continue;
            }
            let inv_det = 1.0 / det;
            let mut prev_step = (0.0f32, 0.0f32);
            for it in 0..params.max_iterations {
                let Some((b1, b2)) = mismatch(ln, q, win, t) else {
                    if level == 0 {
                        return None;
                    }
                    break;
                };
                let step = (
                    -(a22 * b1 - a12 * b2) * inv_det,
                    -(a11 * b2 - a12 * b1) * inv_det,
                );
                q = (q.0 + step.0, q.1 + step.1);
                if step.0 * step.0 + step.1 * step.1 <= params.epsilon * params.epsilon {
                    break;
                }
                // An oscillating solution is stopped halfway, as OpenCV does.
                if it > 0
                    && (step.0 + prev_step.0).abs() < 0.01
                    && (step.1 + prev_step.1).abs() < 0.01
                {
                    q = (q.0 - 0.5 * step.0, q.1 - 0.5 * step.1);
                    break;
                }
                prev_step = step;
            }
            if level > 0 {
                q = (q.0 * 2.0, q.1 * 2.0);
            }
        }
        let l0 = &next.levels[0];
        let inside =
            q.0 >= 0.0 && q.1 >= 0.0 && q.0 <= (l0.w - 1) as f32 && q.1 <= (l0.h - 1) as f32;
        (inside && q.0.is_finite() && q.1.is_finite()).then_some(q)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::simd::{SimdLevel, for_each_level};

    fn textured(w: usize, h: usize, shift: f32) -> Pyramid {
        let img: Vec<u8> = (0..w * h)
            .map(|i| {
                let (x, y) = ((i % w) as f32 + shift, (i / w) as f32);
                (128.0
                    + 60.0 * (0.21 * x).sin() * (0.17 * y).cos()
                    + 40.0 * (0.05 * (x + 2.0 * y)).sin()) as u8
            })
            .collect();
        let mut p = Pyramid::default();
        p.build(&img, w, h, 4);
        p
    }

    /// The AVX2 right-hand side against its portable twin.
    #[test]
    fn simd_and_portable_kernels_agree() {
        let p = textured(160, 120, 0.0);
        let l = &p.levels[0];
        for_each_level("klt mismatch", &[SimdLevel::Avx2Fma], |_| {
            TEMPLATE.with(|cell| {
                let t: &mut Template = &mut cell.borrow_mut();
                sample_template(l, (60.3, 50.7), 21, t).unwrap();
                for (px, py) in [(61.25f32, 49.5f32), (20.0, 15.0), (140.9, 100.1)] {
                    let (x, y) = (px - 10.0, py - 10.0);
                    let (x0, y0) = (x.floor(), y.floor());
                    let (fx, fy) = (x - x0, y - y0);
                    let w = [
                        (1.0 - fx) * (1.0 - fy),
                        fx * (1.0 - fy),
                        (1.0 - fx) * fy,
                        fx * fy,
                    ];
                    let want = mismatch_portable(l, x0 as isize, y0 as isize, 21, w, t);
                    let got = mismatch(l, (px, py), 21, t).unwrap();
                    let tol = 1e-4 * (1.0 + want.0.abs() + want.1.abs());
                    assert!(
                        (got.0 - want.0).abs() < tol && (got.1 - want.1).abs() < tol,
                        "{got:?} vs {want:?}"
                    );
                }
            });
        });
    }

    /// On every SIMD path: the known shift, and clean failures; the paths agree to rounding.
    #[test]
    fn tracks_a_known_shift_and_fails_cleanly_off_image() {
        let a = textured(200, 150, 0.0);
        let b = textured(200, 150, -3.4); // content moves +3.4 px in x
        let params = KltParams::default();
        let starts = [
            (100.0f32, 75.0f32),
            (40.5, 30.25),
            (160.0, 120.0),
            (70.3, 111.9),
        ];
        let mut portable = Vec::new();
        for_each_level(
            "klt track",
            &[SimdLevel::Portable, SimdLevel::Avx2Fma],
            |level| {
                let q = track(&a, &b, (100.0, 75.0), (100.0, 75.0), &params).unwrap();
                assert!(
                    (q.0 - 103.4).abs() < 0.02 && (q.1 - 75.0).abs() < 0.02,
                    "{level}: {q:?}"
                );
                assert!(track(&a, &b, (199.5, 75.0), (260.0, 75.0), &params).is_none());
                // A flat image has no texture to track.
                let mut flat = Pyramid::default();
                flat.build(&[90u8; 200 * 150], 200, 150, 4);
                assert!(track(&flat, &flat, (100.0, 75.0), (100.0, 75.0), &params).is_none());
                let got: Vec<_> = starts
                    .iter()
                    .map(|&p| track(&a, &b, p, p, &params))
                    .collect();
                if level == SimdLevel::Portable {
                    portable = got;
                    return;
                }
                for (g, w) in got.iter().zip(&portable) {
                    let (g, w) = (g.expect("tracked"), w.expect("tracked"));
                    assert!(
                        (g.0 - w.0).abs() < 1e-3 && (g.1 - w.1).abs() < 1e-3,
                        "{level} {g:?} vs portable {w:?}"
                    );
                }
            },
        );
    }
}
