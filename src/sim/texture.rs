//! Mip-mapped grey textures with trilinear, mirrored-repeat lookup.
//!
//! Mirrored repeat makes any photograph tile without seams; mip levels keep distant surfaces from
//! aliasing into shimmering high-frequency noise that no real lens produces.

use image::GrayImage;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

struct Level {
    size: usize,
    data: Vec<f32>,
}

/// A square power-of-two texture with its mip chain, values in grey levels (0..255).
pub struct Texture {
    levels: Vec<Level>,
}

impl Texture {
    /// Builds a texture from a grey image resized to `size` x `size` (`size` a power of two).
    pub fn from_image(img: &GrayImage, size: u32) -> Self {
        let resized =
            image::imageops::resize(img, size, size, image::imageops::FilterType::Triangle);
        let data = resized.pixels().map(|p| p.0[0] as f32).collect();
        Self::from_level0(size as usize, data)
    }

    /// A procedural texture: fractal value noise plus a few hard-edged blobs, so it has both
    /// smooth gradients and Shi-Tomasi corners, like a cluttered real surface.
    pub fn procedural(seed: u64, size: usize) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut data = vec![0.0f32; size * size];
        let mut amp = 60.0f32;
        let mut cells = 4usize;
        while cells <= size / 2 {
            let grid: Vec<f32> = (0..cells * cells)
                .map(|_| rng.random::<f32>() * 2.0 - 1.0)
                .collect();
            let step = size as f32 / cells as f32;
            for y in 0..size {
                let gy = y as f32 / step;
                let (y0, fy) = (gy.floor() as usize % cells, gy.fract());
                let y1 = (y0 + 1) % cells;
                let sy = fy * fy * (3.0 - 2.0 * fy);
                for x in 0..size {
                    let gx = x as f32 / step;
                    let (x0, fx) = (gx.floor() as usize % cells, gx.fract());
                    let x1 = (x0 + 1) % cells;
                    let sx = fx * fx * (3.0 - 2.0 * fx);
                    let a = grid[y0 * cells + x0]
                        + sx * (grid[y0 * cells + x1] - grid[y0 * cells + x0]);
                    let b = grid[y1 * cells + x0]
                        + sx * (grid[y1 * cells + x1] - grid[y1 * cells + x0]);
                    data[y * size + x] += amp * (a + sy * (b - a));
                }
            }
            amp *= 0.55;
            cells *= 2;
        }
        for _ in 0..(size * size / 4096) {
            let (cx, cy) = (rng.random_range(0..size), rng.random_range(0..size));
            let (w, h) = (
                rng.random_range(4..size / 12),
                rng.random_range(4..size / 12),
            );
            let v = rng.random_range(-70.0..70.0f32);
            for y in cy..(cy + h).min(size) {
                for x in cx..(cx + w).min(size) {
                    data[y * size + x] += v;
                }
            }
        }
        for v in &mut data {
            *v = (*v + 128.0).clamp(0.0, 255.0);
        }
        Self::from_level0(size, data)
    }

    /// A texture that repeats a `tile` x `tile` texel motif (`tile` a power of two dividing
    /// `size`): value noise with a few hard-edged squares, so every period holds Shi-Tomasi
    /// corners that look exactly like their neighbours one period away (tiles, grilles, brick:
    /// the surfaces where a stereo matcher can lock onto the wrong copy).
    pub fn periodic(seed: u64, size: usize, tile: usize) -> Self {
        assert!(
            tile.is_power_of_two() && tile >= 8 && size % tile == 0,
            "tile must be a power of two >= 8 dividing the size"
        );
        // The value noise's grid wraps, so a procedural texture of the tile's size tiles.
        let motif = Self::procedural(seed, tile);
        let mut m = motif.levels[0].data.clone();
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x7e9e);
        for _ in 0..3 {
            let (cx, cy) = (rng.random_range(0..tile), rng.random_range(0..tile));
            let side = rng.random_range(tile / 8..tile / 3);
            let v = if rng.random::<bool>() { 80.0 } else { -80.0 };
            for y in cy..cy + side {
                for x in cx..cx + side {
                    let i = (y % tile) * tile + x % tile;
                    m[i] = (m[i] + v).clamp(0.0, 255.0);
                }
            }
        }
        let data = (0..size * size)
            .map(|i| m[(i / size % tile) * tile + i % size % tile])
            .collect();
        Self::from_level0(size, data)
    }

    fn from_level0(size: usize, data: Vec<f32>) -> Self {
        assert!(
            size.is_power_of_two(),
            "texture size must be a power of two"
        );
        let mut levels = vec![Level { size, data }];
        while levels.last().is_some_and(|l| l.size > 1) {
            let prev = levels.last().expect("non-empty");
            let n = prev.size / 2;
            let mut d = vec![0.0; n * n];
            for y in 0..n {
                for x in 0..n {
                    let p = |dx: usize, dy: usize| prev.data[(2 * y + dy) * prev.size + 2 * x + dx];
                    d[y * n + x] = 0.25 * (p(0, 0) + p(1, 0) + p(0, 1) + p(1, 1));
                }
            }
            levels.push(Level { size: n, data: d });
        }
        Texture { levels }
    }

    /// Side of level 0 in texels.
    pub fn size(&self) -> usize {
        self.levels[0].size
    }

    /// Trilinear sample at level-0 texel coordinates (u, v); `lod` = log2 of texels per pixel.
    pub fn sample(&self, u: f32, v: f32, lod: f32) -> f32 {
        let max = (self.levels.len() - 1) as f32;
        let lod = lod.clamp(0.0, max);
        let l0 = lod as usize; // lod >= 0 here, so truncation is floor
        let f = lod - l0 as f32;
        let a = self.bilinear(l0, u, v);
        if f < 1e-3 || l0 + 1 >= self.levels.len() {
            return a;
        }
        a + f * (self.bilinear(l0 + 1, u, v) - a)
    }

    fn bilinear(&self, level: usize, u: f32, v: f32) -> f32 {
        let l = &self.levels[level];
        let scale = 1.0 / (1u32 << level) as f32;
        let x = u * scale - 0.5;
        let y = v * scale - 0.5;
        let (xf, yf) = (fast_floor(x), fast_floor(y));
        let (fx, fy) = (x - xf, y - yf);
        // Sizes are powers of two, so the mirrored period 2n wraps with a mask (also for i < 0).
        let n = l.size as i64;
        let mirror = |i: i64| {
            let m = i & (2 * n - 1);
            (if m < n { m } else { 2 * n - 1 - m }) as usize
        };
        let (x0, x1) = (mirror(xf as i64), mirror(xf as i64 + 1));
        let (y0, y1) = (mirror(yf as i64), mirror(yf as i64 + 1));
        let t = |x: usize, y: usize| l.data[y * l.size + x];
        let top = t(x0, y0) + fx * (t(x1, y0) - t(x0, y0));
        let bot = t(x0, y1) + fx * (t(x1, y1) - t(x0, y1));
        top + fy * (bot - top)
    }
}

/// `floor` without the libm call that `f32::floor` becomes on baseline x86-64 (no SSE4.1);
/// exact for |x| < 2^31.
#[inline]
fn fast_floor(x: f32) -> f32 {
    let t = x as i32 as f32;
    if t > x { t - 1.0 } else { t }
}

/// log2 to about 0.09 (exponent plus a linear mantissa): mip selection needs no more.
#[inline]
pub fn fast_log2(x: f32) -> f32 {
    let bits = x.to_bits();
    let exp = ((bits >> 23) & 0xff) as f32 - 127.0;
    let mant = f32::from_bits((bits & 0x007f_ffff) | 0x3f80_0000); // in [1, 2)
    exp + mant - 1.0
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mip_levels_average_and_lookup_is_continuous() {
        let img = GrayImage::from_fn(8, 8, |x, _| image::Luma([if x % 2 == 0 { 0 } else { 200 }]));
        let t = Texture::from_image(&img, 8);
        assert_eq!(t.size(), 8);
        // At level 1 the alternating columns average to 100.
        assert!((t.sample(4.0, 4.0, 1.0) - 100.0).abs() < 1e-3);
        // Texel centres return texel values; mirrored repeat continues across the edge.
        assert!((t.sample(0.5, 0.5, 0.0) - t.sample(-0.5, 0.5, 0.0)).abs() < 1e-3);
        for x in [-3.5f32, -3.0, -0.2, 0.0, 0.7, 5.0] {
            assert_eq!(fast_floor(x), x.floor());
        }
        for x in [0.01f32, 0.5, 1.0, 3.0, 1000.0] {
            assert!((fast_log2(x) - x.log2()).abs() < 0.1);
        }
        let p = Texture::procedural(7, 256);
        let v: Vec<f32> = (0..100)
            .map(|i| p.sample(i as f32 * 2.3, 17.0, 0.0))
            .collect();
        let spread =
            v.iter().cloned().fold(f32::MIN, f32::max) - v.iter().cloned().fold(f32::MAX, f32::min);
        assert!(spread > 30.0, "procedural texture too flat: {spread}");
    }

    #[test]
    fn periodic_texture_repeats_its_tile_and_has_contrast() {
        let t = Texture::periodic(5, 256, 32);
        let l = &t.levels[0];
        for (x, y) in [(3usize, 7usize), (31, 0), (17, 29)] {
            let v = l.data[y * 256 + x];
            assert_eq!(v, l.data[(y + 32) * 256 + x + 64]);
            assert_eq!(v, l.data[(y + 96) * 256 + x + 32]);
        }
        let tile: Vec<f32> = (0..32).map(|x| l.data[5 * 256 + x]).collect();
        let spread = tile.iter().cloned().fold(f32::MIN, f32::max)
            - tile.iter().cloned().fold(f32::MAX, f32::min);
        assert!(spread > 30.0, "periodic texture too flat: {spread}");
        // Another seed, another motif.
        let u = Texture::periodic(6, 256, 32);
        assert!((0..32).any(|x| (u.levels[0].data[5 * 256 + x] - tile[x]).abs() > 5.0));
    }
}
