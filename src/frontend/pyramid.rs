//! Image pyramids for pyramidal Lucas-Kanade: 8-bit levels built with OpenCV's 5-tap Gaussian
//! `pyrDown` kernel (replicated rather than reflected border). (KLT takes template gradients from its own interpolated patch.)
//!
//! Buffers are allocated on the first frame and reused: [`Pyramid::build`] never allocates once
//! the image size is stable.

/// Border replicated around every level, pixels. Lucas-Kanade windows may then reach past the
/// image edge without per-pixel bounds checks (the inner loop stays contiguous and vectorised).
pub const PAD: usize = 16;

/// One pyramid level: `w x h` pixels stored with a replicated border of [`PAD`] pixels
/// (row stride `w + 2 PAD`).
#[derive(Debug, Clone, Default)]
pub struct Level {
    pub w: usize,
    pub h: usize,
    pub img: Vec<u8>,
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
    /// Rebuilds the pyramid from a `w x h` 8-bit image with `n_levels` levels (>= 1).
    pub fn build(&mut self, img: &[u8], w: usize, h: usize, n_levels: usize) {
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
    }
}

impl Pyramid {
    /// Replaces the levels with padded `w x h` buffers made elsewhere (the GPU twin reads its
    /// levels back into a CPU pyramid this way); each buffer holds at least
    /// `(w + 2 PAD) * (h + 2 PAD)` bytes, extra bytes are ignored.
    pub(crate) fn load_padded<'a>(
        &mut self,
        levels: impl ExactSizeIterator<Item = (usize, usize, &'a [u8])>,
    ) {
        self.levels.resize_with(levels.len(), Level::default);
        for (l, (w, h, bytes)) in self.levels.iter_mut().zip(levels) {
            let n = (w + 2 * PAD) * (h + 2 * PAD);
            l.w = w;
            l.h = h;
            l.img.clear();
            l.img.extend_from_slice(&bytes[..n]);
        }
    }
}

/// `dst` = Gaussian-blurred (1 4 6 4 1)^2 / 256 and decimated `src`, size ((w+1)/2, (h+1)/2).
/// The padded source supplies the border (replicated edge). Per output row: the vertical pass
/// over five contiguous source rows (vectorises), split into even and odd columns, then the
/// horizontal pass on those contiguous halves. Integer sums, so the order of the passes does
/// not change a single value.
fn pyr_down(src: &Level, dst: &mut Level, scratch: &mut Vec<u16>) {
    let (w, h) = (src.w, src.h);
    let (dw, dh) = (w.div_ceil(2), h.div_ceil(2));
    dst.w = dw;
    dst.h = dh;
    dst.img.resize((dw + 2 * PAD) * (dh + 2 * PAD), 0);
    // Source columns -2 .. 2 dw + 2: n vertical sums, then their even and odd halves.
    let n = 2 * dw + 4;
    let half = dw + 2;
    scratch.resize(n + 2 * half, 0);
    let (v, rest) = scratch.split_at_mut(n);
    let (even, odd) = rest.split_at_mut(half);
    let s = src.stride();
    for dy in 0..dh {
        let start = src.index(-2, 2 * dy as isize - 2);
        let r = |k: usize| &src.img[start + k * s..start + k * s + n];
        let (r0, r1, r2, r3, r4) = (r(0), r(1), r(2), r(3), r(4));
        for x in 0..n {
            v[x] = r0[x] as u16
                + 4 * r1[x] as u16
                + 6 * r2[x] as u16
                + 4 * r3[x] as u16
                + r4[x] as u16;
        }
        for (k, pair) in v.chunks_exact(2).enumerate() {
            even[k] = pair[0];
            odd[k] = pair[1];
        }
        let (e0, e1, e2) = (&even[..dw], &even[1..dw + 1], &even[2..dw + 2]);
        let (o0, o1) = (&odd[..dw], &odd[1..dw + 1]);
        let o = dst.index(0, dy as isize);
        let out = &mut dst.img[o..o + dw];
        for x in 0..dw {
            let t = e0[x] as u32
                + 4 * o0[x] as u32
                + 6 * e1[x] as u32
                + 4 * o1[x] as u32
                + e2[x] as u32;
            out[x] = ((t + 128) >> 8) as u8;
        }
    }
    dst.replicate_border();
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pyramid_sizes_and_smoothing() {
        let (w, h) = (37, 20);
        let img: Vec<u8> = (0..w * h).map(|i| ((i * 37) % 251) as u8).collect();
        let mut p = Pyramid::default();
        p.build(&img, w, h, 4);
        let sizes: Vec<_> = p.levels.iter().map(|l| (l.w, l.h)).collect();
        assert_eq!(sizes, vec![(37, 20), (19, 10), (10, 5), (5, 3)]);
        // The border replicates the edge.
        let l0 = &p.levels[0];
        assert_eq!(l0.img[l0.index(-5, 3)], img[3 * w]);
        assert_eq!(
            l0.img[l0.index(w as isize + 3, h as isize + 7)],
            img[w * h - 1]
        );
        assert_eq!(l0.at(4, 2), img[2 * w + 4]);
        // A constant image stays constant at every level.
        p.build(&vec![77u8; w * h], w, h, 3);
        for l in &p.levels {
            assert!(l.img.iter().all(|&v| v == 77));
        }
        // A ramp in x is halved in slope per level (apart from the border).
        let ramp: Vec<u8> = (0..w * h).map(|i| (i % w) as u8 * 4).collect();
        p.build(&ramp, w, h, 2);
        let l1 = &p.levels[1];
        assert_eq!(l1.at(6, 4) as i32 - l1.at(5, 4) as i32, 8);
    }

    /// Every level equals the direct 5x5 formula on the replicated previous level.
    #[test]
    fn pyr_down_matches_the_direct_filter() {
        for (w, h) in [(37usize, 20usize), (64, 48), (753, 481)] {
            let img: Vec<u8> = (0..w * h)
                .map(|i| ((i * 7919 + i / w * 31) % 256) as u8)
                .collect();
            let mut p = Pyramid::default();
            p.build(&img, w, h, 3);
            for l in 1..3 {
                let (s, d) = (&p.levels[l - 1], &p.levels[l]);
                let k = [1u32, 4, 6, 4, 1];
                for y in 0..d.h {
                    for x in 0..d.w {
                        let mut t = 0;
                        for (j, kj) in k.iter().enumerate() {
                            for (i, ki) in k.iter().enumerate() {
                                let (sx, sy) = (
                                    2 * x as isize + i as isize - 2,
                                    2 * y as isize + j as isize - 2,
                                );
                                t += kj * ki * s.img[s.index(sx, sy)] as u32;
                            }
                        }
                        assert_eq!(
                            d.at(x, y) as u32,
                            (t + 128) >> 8,
                            "level {l} ({x}, {y}) of {w}x{h}"
                        );
                    }
                }
            }
        }
    }
}
