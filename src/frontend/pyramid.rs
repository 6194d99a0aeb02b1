//! Image pyramids for pyramidal Lucas-Kanade: 8-bit levels built with OpenCV's 5-tap Gaussian
//! `pyrDown` kernel, and per-level Scharr gradients for the template side.
//!
//! Buffers are allocated on the first frame and reused: [`Pyramid::build`] never allocates once
//! the image size is stable.

/// Border replicated around every level, pixels. Lucas-Kanade windows may then reach past the
/// image edge without per-pixel bounds checks (the inner loop stays contiguous and vectorised).
pub const PAD: usize = 16;

/// One pyramid level: `w x h` pixels stored with a replicated border of [`PAD`] pixels
/// (row stride `w + 2 PAD`), and (when asked) its x/y gradients in the same layout.
#[derive(Debug, Clone, Default)]
pub struct Level {
    pub w: usize,
    pub h: usize,
    pub img: Vec<u8>,
    /// Scharr derivatives / 32 (grey levels per pixel), empty if not computed.
    pub gx: Vec<f32>,
    pub gy: Vec<f32>,
}

impl Level {
    /// Row stride of the padded buffers.
    #[inline]
    pub fn stride(&self) -> usize {
        self.w + 2 * PAD
    }

    /// Buffer index of pixel (x, y); valid for -PAD <= x < w + PAD (same for y).
    #[inline]
    pub fn index(&self, x: isize, y: isize) -> usize {
        ((y + PAD as isize) as usize) * self.stride() + (x + PAD as isize) as usize
    }

    #[inline]
    pub fn at(&self, x: usize, y: usize) -> u8 {
        self.img[self.index(x as isize, y as isize)]
    }

    /// Fills the border by replicating the edge pixels.
    fn replicate_border(&mut self) {
        let (w, h, s) = (self.w, self.h, self.stride());
        for y in PAD..PAD + h {
            let row = &mut self.img[y * s..(y + 1) * s];
            let (l, r) = (row[PAD], row[PAD + w - 1]);
            row[..PAD].fill(l);
            row[PAD + w..].fill(r);
        }
        let (top, bottom) = (PAD * s, (PAD + h - 1) * s);
        for y in 0..PAD {
            self.img.copy_within(top..top + s, y * s);
            self.img.copy_within(bottom..bottom + s, (PAD + h + y) * s);
        }
    }
}

/// A Gaussian pyramid; level 0 is the input image.
#[derive(Debug, Clone, Default)]
pub struct Pyramid {
    pub levels: Vec<Level>,
    scratch: Vec<u16>,
}

impl Pyramid {
    /// Rebuilds the pyramid from a `w x h` 8-bit image with `n_levels` levels (>= 1), computing
    /// gradients when `gradients` is set.
    pub fn build(&mut self, img: &[u8], w: usize, h: usize, n_levels: usize, gradients: bool) {
        assert_eq!(img.len(), w * h, "image buffer does not match its size");
        self.levels.resize_with(n_levels.max(1), Level::default);
        let l0 = &mut self.levels[0];
        l0.w = w;
        l0.h = h;
        l0.img.resize((w + 2 * PAD) * (h + 2 * PAD), 0);
        for y in 0..h {
            let i = l0.index(0, y as isize);
            l0.img[i..i + w].copy_from_slice(&img[y * w..(y + 1) * w]);
        }
        l0.replicate_border();
        for l in 1..self.levels.len() {
            let (prev, rest) = self.levels.split_at_mut(l);
            pyr_down(&prev[l - 1], &mut rest[0], &mut self.scratch);
        }
        for level in &mut self.levels {
            if gradients {
                scharr(level);
            } else {
                level.gx.clear();
                level.gy.clear();
            }
        }
    }
}

/// Reflect-101 border index, as OpenCV's default border.
#[inline]
fn reflect(i: isize, n: usize) -> usize {
    let n = n as isize;
    if n == 1 {
        return 0;
    }
    let mut i = i;
    while i < 0 || i >= n {
        i = if i < 0 { -i } else { 2 * n - 2 - i };
    }
    i as usize
}

/// `dst` = Gaussian-blurred (1 4 6 4 1)^2 / 256 and decimated `src`, size ((w+1)/2, (h+1)/2).
fn pyr_down(src: &Level, dst: &mut Level, scratch: &mut Vec<u16>) {
    let (w, h) = (src.w, src.h);
    let (dw, dh) = (w.div_ceil(2), h.div_ceil(2));
    dst.w = dw;
    dst.h = dh;
    dst.img.resize((dw + 2 * PAD) * (dh + 2 * PAD), 0);
    // Horizontal pass at the even columns, kept in 16 bits (max 16 * 255).
    scratch.resize(dw * h, 0);
    for y in 0..h {
        let start = src.index(0, y as isize);
        let row = &src.img[start..start + w];
        let out = &mut scratch[y * dw..(y + 1) * dw];
        for (dx, o) in out.iter_mut().enumerate() {
            let x = 2 * dx as isize;
            let p = |k: isize| row[reflect(x + k, w)] as u16;
            *o = p(-2) + 4 * p(-1) + 6 * p(0) + 4 * p(1) + p(2);
        }
    }
    for dy in 0..dh {
        let y = 2 * dy as isize;
        let r = |k: isize| &scratch[reflect(y + k, h) * dw..][..dw];
        let (a, b, c, d, e) = (r(-2), r(-1), r(0), r(1), r(2));
        let start = dst.index(0, dy as isize);
        let out = &mut dst.img[start..start + dw];
        for x in 0..dw {
            let s = a[x] as u32 + 4 * b[x] as u32 + 6 * c[x] as u32 + 4 * d[x] as u32 + e[x] as u32;
            out[x] = ((s + 128) >> 8) as u8;
        }
    }
    dst.replicate_border();
}

/// Scharr gradients (3 10 3) / 32 over the whole padded buffer (the replicated border makes the
/// gradient vanish across it, as with OpenCV's replicated border); the outermost ring stays 0.
fn scharr(level: &mut Level) {
    let s = level.stride();
    let rows = level.h + 2 * PAD;
    level.gx.resize(s * rows, 0.0);
    level.gy.resize(s * rows, 0.0);
    let img = &level.img;
    for y in 1..rows - 1 {
        let (rm, r0, rp) = (&img[(y - 1) * s..][..s], &img[y * s..][..s], &img[(y + 1) * s..][..s]);
        let (gx, gy) = (&mut level.gx[y * s..][..s], &mut level.gy[y * s..][..s]);
        for x in 1..s - 1 {
            let f = |r: &[u8], i: usize| r[i] as f32;
            let dx = 3.0 * (f(rm, x + 1) - f(rm, x - 1))
                + 10.0 * (f(r0, x + 1) - f(r0, x - 1))
                + 3.0 * (f(rp, x + 1) - f(rp, x - 1));
            let dy = 3.0 * (f(rp, x - 1) - f(rm, x - 1)) + 10.0 * (f(rp, x) - f(rm, x)) + 3.0 * (f(rp, x + 1) - f(rm, x + 1));
            gx[x] = dx * (1.0 / 32.0);
            gy[x] = dy * (1.0 / 32.0);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pyramid_sizes_and_smoothing() {
        let (w, h) = (37, 20);
        let img: Vec<u8> = (0..w * h).map(|i| ((i * 37) % 251) as u8).collect();
        let mut p = Pyramid::default();
        p.build(&img, w, h, 4, true);
        let sizes: Vec<_> = p.levels.iter().map(|l| (l.w, l.h)).collect();
        assert_eq!(sizes, vec![(37, 20), (19, 10), (10, 5), (5, 3)]);
        // The border replicates the edge.
        let l0 = &p.levels[0];
        assert_eq!(l0.img[l0.index(-5, 3)], img[3 * w]);
        assert_eq!(l0.img[l0.index(w as isize + 3, h as isize + 7)], img[w * h - 1]);
        assert_eq!(l0.at(4, 2), img[2 * w + 4]);
        // A constant image stays constant at every level, with zero gradient.
        p.build(&vec![77u8; w * h], w, h, 3, true);
        for l in &p.levels {
            assert!(l.img.iter().all(|&v| v == 77));
            assert!(l.gx.iter().chain(&l.gy).all(|&g| g == 0.0));
        }
        // A ramp in x has gradient 2 grey levels per pixel.
        let ramp: Vec<u8> = (0..w * h).map(|i| (i % w) as u8 * 2).collect();
        p.build(&ramp, w, h, 1, true);
        let l0 = &p.levels[0];
        assert!((l0.gx[l0.index(10, 5)] - 2.0).abs() < 1e-6);
        assert_eq!(l0.gy[l0.index(10, 5)], 0.0);
    }
}
