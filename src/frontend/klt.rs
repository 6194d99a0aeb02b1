//! Pyramidal Lucas-Kanade (Bouguet's forward-additive scheme, as OpenCV's
//! `calcOpticalFlowPyrLK`): at each level from coarse to fine, the template window and its
//! gradients are sampled once from the previous image, then Gauss-Newton steps move the window
//! in the next image until the step is below `epsilon`.
//!
//! The whole window shares one sub-pixel offset, so bilinear sampling is four contiguous row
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

/// Per-thread template buffers: values and gradients of the window, rows padded to `LANES`.
struct Template {
    val: [f32; MAX_WINDOW * MAX_ROW],
    gx: [f32; MAX_WINDOW * MAX_ROW],
    gy: [f32; MAX_WINDOW * MAX_ROW],
}

thread_local! {
    static TEMPLATE: RefCell<Box<Template>> = RefCell::new(Box::new(Template {
        val: [0.0; MAX_WINDOW * MAX_ROW],
        gx: [0.0; MAX_WINDOW * MAX_ROW],
        gy: [0.0; MAX_WINDOW * MAX_ROW],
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

/// Samples the window of `prev` at level `l` around `c` (level pixels) into `t`; returns the
/// structure tensor (a11, a12, a22), or None if the window leaves the buffer.
fn sample_template(l: &Level, c: (f32, f32), win: usize, t: &mut Template) -> Option<(f32, f32, f32)> {
    let half = (win / 2) as f32;
    let (px, py) = (c.0 - half, c.1 - half);
    let (x0, y0) = (px.floor(), py.floor());
    let (fx, fy) = (px - x0, py - y0);
    let (x0, y0) = (x0 as isize, y0 as isize);
    if !window_fits(l, x0, y0, win) {
        return None;
    }
    let (w00, w01, w10, w11) = ((1.0 - fx) * (1.0 - fy), fx * (1.0 - fy), (1.0 - fx) * fy, fx * fy);
    let stride = l.stride();
    let row_len = win.div_ceil(LANES) * LANES;
    let (mut a11, mut a12, mut a22) = (0.0f32, 0.0f32, 0.0f32);
    for r in 0..win {
        let i0 = l.index(x0, y0 + r as isize);
        let i1 = i0 + stride;
        let (v0, v1) = (&l.img[i0..i0 + win + 1], &l.img[i1..i1 + win + 1]);
        let (gx0, gx1) = (&l.gx[i0..i0 + win + 1], &l.gx[i1..i1 + win + 1]);
        let (gy0, gy1) = (&l.gy[i0..i0 + win + 1], &l.gy[i1..i1 + win + 1]);
        let o = r * MAX_ROW;
        for k in 0..row_len {
            if k < win {
                let v = w00 * v0[k] as f32 + w01 * v0[k + 1] as f32 + w10 * v1[k] as f32 + w11 * v1[k + 1] as f32;
                let gx = w00 * gx0[k] + w01 * gx0[k + 1] + w10 * gx1[k] + w11 * gx1[k + 1];
                let gy = w00 * gy0[k] + w01 * gy0[k + 1] + w10 * gy1[k] + w11 * gy1[k + 1];
                t.val[o + k] = v;
                t.gx[o + k] = gx;
                t.gy[o + k] = gy;
                a11 += gx * gx;
                a12 += gx * gy;
                a22 += gy * gy;
            } else {
                // Padding columns contribute nothing to the sums.
                t.val[o + k] = 0.0;
                t.gx[o + k] = 0.0;
                t.gy[o + k] = 0.0;
            }
        }
    }
    Some((a11, a12, a22))
}

/// One Gauss-Newton right-hand side: b = sum (J - I) grad I over the window at (x, y) of `next`.
#[inline]
fn mismatch(l: &Level, p: (f32, f32), win: usize, t: &Template) -> Option<(f32, f32)> {
    let half = (win / 2) as f32;
    let (px, py) = (p.0 - half, p.1 - half);
    let (x0, y0) = (px.floor(), py.floor());
    let (fx, fy) = (px - x0, py - y0);
    let (x0, y0) = (x0 as isize, y0 as isize);
    if !window_fits(l, x0, y0, win) {
        return None;
    }
    let (w00, w01, w10, w11) = ((1.0 - fx) * (1.0 - fy), fx * (1.0 - fy), (1.0 - fx) * fy, fx * fy);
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
            let tv = &t.val[o + base..o + base + LANES];
            let tx = &t.gx[o + base..o + base + LANES];
            let ty = &t.gy[o + base..o + base + LANES];
            for k in 0..LANES {
                let q = base + k;
                let j = w00 * j0[q] as f32 + w01 * j0[q + 1] as f32 + w10 * j1[q] as f32 + w11 * j1[q + 1] as f32;
                let d = j - tv[k];
                b1[k] += d * tx[k];
                b2[k] += d * ty[k];
            }
        }
    }
    Some((b1.iter().sum(), b2.iter().sum()))
}

/// Tracks `p` (level-0 pixels) from `prev` to `next`, starting from `guess`. Returns the tracked
/// position, or None when the window leaves the image or its texture is too weak.
pub fn track(prev: &Pyramid, next: &Pyramid, p: (f32, f32), guess: (f32, f32), params: &KltParams) -> Option<(f32, f32)> {
    let win = params.window.clamp(3, MAX_WINDOW) | 1;
    let top = params.levels.min(prev.levels.len() - 1).min(next.levels.len() - 1);
    TEMPLATE.with(|cell| {
        let mut t = cell.borrow_mut();
        let scale0 = 1.0 / (1u32 << top) as f32;
        let mut q = (guess.0 * scale0, guess.1 * scale0);
        let area = (win * win) as f32;
        for level in (0..=top).rev() {
            let s = 1.0 / (1u32 << level) as f32;
            let c = (p.0 * s, p.1 * s);
            let (lp, ln) = (&prev.levels[level], &next.levels[level]);
            let Some((a11, a12, a22)) = sample_template(lp, c, win, &mut t) else {
                if level == 0 {
                    return None;
                }
                q = (q.0 * 2.0, q.1 * 2.0);
                continue;
            };
            let det = a11 * a22 - a12 * a12;
            let min_eig = (a11 + a22 - ((a11 - a22) * (a11 - a22) + 4.0 * a12 * a12).sqrt()) / (2.0 * area);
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
                let Some((b1, b2)) = mismatch(ln, q, win, &t) else {
                    if level == 0 {
                        return None;
                    }
                    break;
                };
                let step = (-(a22 * b1 - a12 * b2) * inv_det, -(a11 * b2 - a12 * b1) * inv_det);
                q = (q.0 + step.0, q.1 + step.1);
                if step.0 * step.0 + step.1 * step.1 <= params.epsilon * params.epsilon {
                    break;
                }
                // An oscillating solution is stopped halfway, as OpenCV does.
                if it > 0 && (step.0 + prev_step.0).abs() < 0.01 && (step.1 + prev_step.1).abs() < 0.01 {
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
        let inside = q.0 >= 0.0 && q.1 >= 0.0 && q.0 <= (l0.w - 1) as f32 && q.1 <= (l0.h - 1) as f32;
        (inside && q.0.is_finite() && q.1.is_finite()).then_some(q)
    })
}
