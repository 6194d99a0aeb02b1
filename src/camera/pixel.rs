//! Pixel formats a live camera delivers, converted to the 8-bit grey the front end tracks on.
//! Each conversion reads the driver's buffer as the V4L2 spec lays it out (rows `stride` bytes
//! apart, padding ignored) and refuses a buffer too short for its geometry rather than reading
//! past it: a truncated frame is skipped, never a panic.

use image::GrayImage;

use super::CameraError;
use crate::target::depth::DepthImage;

/// The formats rpeod reads. Colour formats give their luma only.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PixelFormat {
    /// `GREY` (also written `Y8`): 8-bit grey.
    Grey,
    /// `Y16`: 16-bit grey, little endian; the high byte is kept.
    Y16,
    /// `Y8I`: two 8-bit grey images interleaved per pixel (left, right), as RealSense IR nodes
    /// give a stereo pair.
    Y8i,
    /// `YUYV` (4:2:2): the Y bytes.
    Yuyv,
    /// `MJPG`: a JPEG per frame, decoded and converted to grey.
    Mjpeg,
    /// `Z16`: 16-bit depth, little endian, in the device's depth units (a depth stream only,
    /// through [`PixelFormat::decode_depth`]; never a camera's grey image).
    Z16,
}

/// One decoded device frame: one camera, or both of a Y8I stereo node.
#[derive(Debug, Clone, PartialEq)]
pub enum Decoded {
    One(GrayImage),
    Pair(GrayImage, GrayImage),
}

/// Where the pixels lie in a buffer.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Geometry {
    pub width: u32,
    pub height: u32,
    /// Bytes from one row to the next (V4L2's `bytesperline`); 0 = packed rows.
    pub stride: usize,
}

impl PixelFormat {
    /// The names the URL's `format=` accepts, for messages.
    pub const NAMES: &'static str = "GREY, Y8, Y16, Y8I, YUYV, MJPG, Z16 (depth)";

    /// In the order rpeod prefers them when a URL names none: no conversion first, JPEG last.
    pub const PREFERRED: [PixelFormat; 5] = [
        PixelFormat::Grey,
        PixelFormat::Y16,
        PixelFormat::Yuyv,
        PixelFormat::Mjpeg,
        PixelFormat::Y8i,
    ];

    pub fn from_name(name: &str) -> Option<Self> {
        match name.to_ascii_uppercase().as_str() {
            "GREY" | "Y8" | "Y800" => Some(PixelFormat::Grey),
            "Y16" | "Y16 " => Some(PixelFormat::Y16),
            "Y8I" | "Y8I " => Some(PixelFormat::Y8i),
            "YUYV" | "YUY2" => Some(PixelFormat::Yuyv),
            "MJPG" | "MJPEG" => Some(PixelFormat::Mjpeg),
            "Z16" | "Z16 " => Some(PixelFormat::Z16),
            _ => None,
        }
    }

    /// The V4L2 FourCC code.
    pub fn fourcc(self) -> [u8; 4] {
        match self {
            PixelFormat::Grey => *b"GREY",
            PixelFormat::Y16 => *b"Y16 ",
            PixelFormat::Y8i => *b"Y8I ",
            PixelFormat::Yuyv => *b"YUYV",
            PixelFormat::Mjpeg => *b"MJPG",
            PixelFormat::Z16 => *b"Z16 ",
        }
    }

    pub fn from_fourcc(code: [u8; 4]) -> Option<Self> {
        Self::PREFERRED
            .into_iter()
            .chain([PixelFormat::Z16])
            .find(|f| f.fourcc() == code)
    }

    /// Whether it is a depth format (the `--depth` stream's, not a camera's).
    pub fn is_depth(self) -> bool {
        self == PixelFormat::Z16
    }

    /// Bytes per pixel of the raw formats (None for JPEG).
    fn bytes_per_pixel(self) -> Option<usize> {
        match self {
            PixelFormat::Grey => Some(1),
            PixelFormat::Y16 | PixelFormat::Y8i | PixelFormat::Yuyv | PixelFormat::Z16 => Some(2),
            PixelFormat::Mjpeg => None,
        }
    }

    /// The bytes of each row's pixels (`stride` apart) after checking that `data` holds them.
    fn row_span(self, data: &[u8], g: Geometry, bpp: usize) -> Result<(usize, usize), CameraError> {
        let (w, h) = (g.width as usize, g.height as usize);
        let row_bytes = w * bpp;
        let stride = if g.stride == 0 { row_bytes } else { g.stride };
        if stride < row_bytes {
            return Err(CameraError::Frame(format!(
                "{self:?}: bytesperline {stride} is shorter than a {w}-pixel row ({row_bytes} bytes)"
            )));
        }
        let need = if h == 0 {
            0
        } else {
            stride * (h - 1) + row_bytes
        };
        if data.len() < need {
            return Err(CameraError::Frame(format!(
                "{self:?} {w}x{h}: buffer of {} bytes, needs {need}",
                data.len()
            )));
        }
        Ok((row_bytes, stride))
    }

    /// Converts one 16-bit depth buffer (`Z16`, or `Y16` from a device that labels its depth
    /// so) to millimetres: `raw * scale_m` metres, rounded, saturating at 65.535 m; 0 (no
    /// return) stays 0.
    pub fn decode_depth(
        self,
        data: &[u8],
        g: Geometry,
        scale_m: f64,
    ) -> Result<DepthImage, CameraError> {
        if !matches!(self, PixelFormat::Z16 | PixelFormat::Y16) {
            return Err(CameraError::Frame(format!(
                "{self:?} is not a 16-bit depth format (Z16 or Y16)"
            )));
        }
        let (row_bytes, stride) = self.row_span(data, g, 2)?;
        let (w, h) = (g.width as usize, g.height as usize);
        let k = scale_m * 1000.0;
        let mut out = Vec::with_capacity(w * h);
        for y in 0..h {
            let row = &data[y * stride..y * stride + row_bytes];
            if k == 1.0 {
                out.extend(
                    row.chunks_exact(2)
                        .map(|p| u16::from_le_bytes([p[0], p[1]])),
                );
            } else {
                out.extend(row.chunks_exact(2).map(|p| {
                    let raw = u16::from_le_bytes([p[0], p[1]]) as f64;
                    (raw * k).round().min(65535.0) as u16
                }));
            }
        }
        Ok(DepthImage::from_raw(g.width, g.height, out).expect("sized above"))
    }

    /// Converts one device buffer (`data`: the bytes the driver used) to grey.
    pub fn decode(self, data: &[u8], g: Geometry) -> Result<Decoded, CameraError> {
        if self.is_depth() {
            return Err(CameraError::Frame(
                "Z16 is a depth format: give that device as the depth stream (--depth)".into(),
            ));
        }
        let Some(bpp) = self.bytes_per_pixel() else {
            return decode_jpeg(data, g).map(Decoded::One);
        };
        let (w, h) = (g.width as usize, g.height as usize);
        let (row_bytes, stride) = self.row_span(data, g, bpp)?;
        let rows = || (0..h).map(|y| &data[y * stride..y * stride + row_bytes]);
        let image = |px: Vec<u8>| GrayImage::from_raw(g.width, g.height, px).expect("sized above");
        // Byte `k` of every two-byte pixel (a static closure: the per-pixel pick inlines).
        let byte_of_two = |k: usize| {
            let mut out = Vec::with_capacity(w * h);
            for row in rows() {
                out.extend(row.chunks_exact(2).map(|p| p[k]));
            }
            image(out)
        };
        Ok(match self {
            PixelFormat::Grey => {
                let mut out = Vec::with_capacity(w * h);
                rows().for_each(|r| out.extend_from_slice(r));
                Decoded::One(image(out))
            }
            // Little endian: the high byte is the second.
            PixelFormat::Y16 => Decoded::One(byte_of_two(1)),
            PixelFormat::Yuyv => Decoded::One(byte_of_two(0)),
            // Two vectorised passes beat one pass pushing to two buffers (benches/ingest).
            PixelFormat::Y8i => Decoded::Pair(byte_of_two(0), byte_of_two(1)),
            PixelFormat::Mjpeg | PixelFormat::Z16 => unreachable!("handled above"),
        })
    }
}

fn decode_jpeg(data: &[u8], g: Geometry) -> Result<GrayImage, CameraError> {
    let img = image::load_from_memory_with_format(data, image::ImageFormat::Jpeg)
        .map_err(|e| CameraError::Frame(format!("MJPG: cannot decode the frame: {e}")))?
        .to_luma8();
    if img.dimensions() != (g.width, g.height) {
        return Err(CameraError::Frame(format!(
            "MJPG: the frame is {}x{}, the device said {}x{}",
            img.width(),
            img.height(),
            g.width,
            g.height
        )));
    }
    Ok(img)
}

/// Splits a side-by-side frame into its left (cam0) and right (cam1) halves.
pub fn split_sbs(img: &GrayImage) -> Result<(GrayImage, GrayImage), CameraError> {
    let (w, h) = img.dimensions();
    if w % 2 != 0 {
        return Err(CameraError::Frame(format!(
            "layout=sbs: a frame {w} pixels wide has no two equal halves"
        )));
    }
    let half = w / 2;
    let crop = |x0: u32| image::imageops::crop_imm(img, x0, 0, half, h).to_image();
    Ok((crop(0), crop(half)))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn geom(width: u32, height: u32, stride: usize) -> Geometry {
        Geometry {
            width,
            height,
            stride,
        }
    }

    fn one(d: Decoded) -> GrayImage {
        match d {
            Decoded::One(i) => i,
            Decoded::Pair(..) => panic!("expected one image"),
        }
    }

    #[test]
    fn grey_skips_row_padding() {
        // 3x2 with 5-byte rows: the two padding bytes per row must not appear.
        let data = [1, 2, 3, 99, 99, 4, 5, 6, 99, 99];
        let img = one(PixelFormat::Grey.decode(&data, geom(3, 2, 5)).unwrap());
        assert_eq!(img.as_raw(), &[1, 2, 3, 4, 5, 6]);
        // The last row needs no padding after it.
        let img = one(PixelFormat::Grey.decode(&data[..8], geom(3, 2, 5)).unwrap());
        assert_eq!(img.as_raw(), &[1, 2, 3, 4, 5, 6]);
    }

    #[test]
    fn y16_keeps_the_high_byte() {
        let px: [u16; 4] = [0x0000, 0x01ff, 0x8000, 0xffff];
        let data: Vec<u8> = px.iter().flat_map(|v| v.to_le_bytes()).collect();
        let img = one(PixelFormat::Y16.decode(&data, geom(2, 2, 0)).unwrap());
        assert_eq!(img.as_raw(), &[0x00, 0x01, 0x80, 0xff]);
    }

    #[test]
    fn yuyv_gives_the_luma() {
        // Y0 U Y1 V per pixel pair.
        let data = [10, 128, 20, 130, 30, 1, 40, 2];
        let img = one(PixelFormat::Yuyv.decode(&data, geom(4, 1, 0)).unwrap());
        assert_eq!(img.as_raw(), &[10, 20, 30, 40]);
    }

    #[test]
    fn y8i_splits_left_and_right() {
        let data = [1, 101, 2, 102, 3, 103, 4, 104];
        match PixelFormat::Y8i.decode(&data, geom(2, 2, 0)).unwrap() {
            Decoded::Pair(l, r) => {
                assert_eq!(l.as_raw(), &[1, 2, 3, 4]);
                assert_eq!(r.as_raw(), &[101, 102, 103, 104]);
            }
            Decoded::One(_) => panic!("Y8I is a pair"),
        }
    }

    #[test]
    fn mjpeg_decodes_to_grey() {
        let src = GrayImage::from_fn(16, 8, |x, _| image::Luma([if x < 8 { 30 } else { 220 }]));
        let mut jpg = Vec::new();
        image::DynamicImage::ImageLuma8(src.clone())
            .write_to(
                &mut std::io::Cursor::new(&mut jpg),
                image::ImageFormat::Jpeg,
            )
            .unwrap();
        let img = one(PixelFormat::Mjpeg.decode(&jpg, geom(16, 8, 0)).unwrap());
        assert_eq!(img.dimensions(), (16, 8));
        for (a, b) in img.pixels().zip(src.pixels()) {
            assert!((a.0[0] as i32 - b.0[0] as i32).abs() <= 8, "{a:?} vs {b:?}");
        }
        let e = PixelFormat::Mjpeg.decode(&jpg, geom(8, 8, 0)).unwrap_err();
        assert!(e.to_string().contains("16x8"), "{e}");
        let e = PixelFormat::Mjpeg
            .decode(&jpg[..20], geom(16, 8, 0))
            .unwrap_err();
        assert!(e.to_string().contains("cannot decode"), "{e}");
    }

    #[test]
    fn short_buffers_are_refused() {
        for f in [
            PixelFormat::Grey,
            PixelFormat::Y16,
            PixelFormat::Yuyv,
            PixelFormat::Y8i,
        ] {
            // 2x2 needs 4 bytes of GREY, 8 of the two-byte formats.
            let e = f.decode(&[0; 3], geom(2, 2, 0)).unwrap_err().to_string();
            assert!(e.contains("needs"), "{f:?}: {e}");
        }
        let e = PixelFormat::Yuyv
            .decode(&[0; 64], geom(4, 2, 6))
            .unwrap_err();
        assert!(e.to_string().contains("bytesperline 6"), "{e}");
    }

    #[test]
    fn names_and_fourccs_round_trip() {
        for f in PixelFormat::PREFERRED {
            assert_eq!(PixelFormat::from_fourcc(f.fourcc()), Some(f));
            let name = String::from_utf8(f.fourcc().to_vec()).unwrap();
            assert_eq!(PixelFormat::from_name(name.trim()), Some(f));
        }
        assert_eq!(PixelFormat::from_name("y8"), Some(PixelFormat::Grey));
        assert_eq!(PixelFormat::from_fourcc(*b"RGB3"), None);
    }

    #[test]
    fn z16_gives_millimetres_through_the_depth_scale() {
        // 3x2 with a 2-byte pad per row: the pads (0xffff) must not appear.
        let px: [u16; 6] = [0, 1, 1234, 65535, 500, 7];
        let mut data = Vec::new();
        for row in px.chunks(3) {
            for v in row {
                data.extend_from_slice(&v.to_le_bytes());
            }
            data.extend_from_slice(&[0xff, 0xff]);
        }
        // RealSense's default unit: 1 mm.
        let mm = PixelFormat::Z16
            .decode_depth(&data, geom(3, 2, 8), 0.001)
            .unwrap();
        assert_eq!(mm.as_raw(), &px);
        // 0.1 mm units (D405-style): a tenth, rounded; 0 stays 0.
        let mm = PixelFormat::Z16
            .decode_depth(&data, geom(3, 2, 8), 0.0001)
            .unwrap();
        assert_eq!(mm.as_raw(), &[0, 0, 123, 6554, 50, 1]);
        // 2 mm units saturate past 65.535 m.
        let mm = PixelFormat::Z16
            .decode_depth(&data, geom(3, 2, 8), 0.002)
            .unwrap();
        assert_eq!(mm.as_raw(), &[0, 2, 2468, 65535, 1000, 14]);
        // Short buffers and non-depth formats are refused; Z16 is no camera format.
        let e = PixelFormat::Z16.decode_depth(&data[..10], geom(3, 2, 8), 0.001);
        assert!(e.unwrap_err().to_string().contains("needs"));
        assert!(
            PixelFormat::Grey
                .decode_depth(&data, geom(3, 2, 8), 0.001)
                .is_err()
        );
        let e = PixelFormat::Z16.decode(&data, geom(3, 2, 8)).unwrap_err();
        assert!(e.to_string().contains("--depth"), "{e}");
        assert_eq!(PixelFormat::from_fourcc(*b"Z16 "), Some(PixelFormat::Z16));
        assert_eq!(PixelFormat::from_name("z16"), Some(PixelFormat::Z16));
    }

    #[test]
    fn sbs_halves() {
        let img = GrayImage::from_fn(4, 2, |x, y| image::Luma([(10 * y + x) as u8]));
        let (l, r) = split_sbs(&img).unwrap();
        assert_eq!(l.as_raw(), &[0, 1, 10, 11]);
        assert_eq!(r.as_raw(), &[2, 3, 12, 13]);
        assert!(split_sbs(&GrayImage::new(5, 2)).is_err());
    }
}
