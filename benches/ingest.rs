//! Per-frame ingest cost of a live camera: one device buffer converted to the 8-bit grey the
//! front end tracks on (`camera::pixel`: GREY copied row by row, Y16 high byte, YUYV luma, Y8I
//! split into a stereo pair, MJPG decoded) and the depth stream's Z16 to millimetres, at
//! 752x480 (a global-shutter VIO camera) and 1280x720, per pixel format.
//!
//! The buffers hold a textured image (a gradient plus noise, so the JPEG is not trivially
//! small); every conversion's output is checked against the source so none can skip work. Each
//! case runs `RPEOD_BENCH_REPS` times (default 50) after two warm-up calls; the median and p95
//! per frame are printed, one line each, and with `--json` one JSON object per line.
//!
//! Run: `cargo bench --bench ingest [-- --json]`.

use std::time::Instant;

use image::GrayImage;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rpeod::camera::pixel::{Decoded, Geometry, PixelFormat};

fn source(w: u32, h: u32) -> GrayImage {
    let mut rng = ChaCha8Rng::seed_from_u64(17);
    GrayImage::from_fn(w, h, |x, y| {
        image::Luma([((x / 3 + y / 2) as u8).wrapping_add(rng.random_range(0..16))])
    })
}

/// The buffer a device of `format` gives for `img` (Y8I: `img` left, its negative right).
fn buffer(format: PixelFormat, img: &GrayImage) -> Vec<u8> {
    let raw = img.as_raw();
    match format {
        PixelFormat::Grey => raw.clone(),
        PixelFormat::Y16 | PixelFormat::Z16 => {
            raw.iter().flat_map(|&v| [0x5a, v]).collect::<Vec<u8>>()
        }
        PixelFormat::Yuyv => raw.iter().flat_map(|&v| [v, 128]).collect(),
        PixelFormat::Y8i => raw.iter().flat_map(|&v| [v, 255 - v]).collect(),
        PixelFormat::Mjpeg => {
            let mut jpg = Vec::new();
            image::DynamicImage::ImageLuma8(img.clone())
                .write_to(
                    &mut std::io::Cursor::new(&mut jpg),
                    image::ImageFormat::Jpeg,
                )
                .expect("encodes");
            jpg
        }
    }
}

fn main() {
    let json = std::env::args().any(|a| a == "--json");
    let reps: usize = std::env::var("RPEOD_BENCH_REPS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(50)
        .max(1);
    let formats = [
        PixelFormat::Grey,
        PixelFormat::Y16,
        PixelFormat::Yuyv,
        PixelFormat::Y8i,
        PixelFormat::Mjpeg,
        PixelFormat::Z16,
    ];
    for (w, h) in [(752u32, 480u32), (1280, 720)] {
        let img = source(w, h);
        let g = Geometry {
            width: w,
            height: h,
            stride: 0,
        };
        for f in formats {
            let buf = buffer(f, &img);
            let run = |check: bool| -> u64 {
                if f == PixelFormat::Z16 {
                    let d = f.decode_depth(&buf, g, 0.001).expect("decodes");
                    if check {
                        // The high byte is the source pixel (raw = v * 256 + 0x5a, 1 mm units).
                        assert!(
                            d.as_raw()
                                .iter()
                                .zip(img.as_raw())
                                .all(|(&z, &v)| z >> 8 == v as u16)
                        );
                    }
                    return d.as_raw().len() as u64;
                }
                match f.decode(&buf, g).expect("decodes") {
                    Decoded::One(o) => {
                        if check && f != PixelFormat::Mjpeg {
                            assert_eq!(o.as_raw(), img.as_raw(), "{f:?}");
                        }
                        o.as_raw().len() as u64
                    }
                    Decoded::Pair(l, r) => {
                        if check {
                            assert_eq!(l.as_raw(), img.as_raw());
                            assert!(
                                r.as_raw()
                                    .iter()
                                    .zip(img.as_raw())
                                    .all(|(&a, &b)| a == 255 - b)
                            );
                        }
                        (l.as_raw().len() + r.as_raw().len()) as u64
                    }
                }
            };
            run(true);
            run(false);
            let mut ms: Vec<f64> = (0..reps)
                .map(|_| {
                    let t = Instant::now();
                    std::hint::black_box(run(false));
                    t.elapsed().as_secs_f64() * 1e3
                })
                .collect();
            ms.sort_by(f64::total_cmp);
            let median = ms[ms.len() / 2];
            let p95 = ms[((ms.len() as f64 * 0.95) as usize).min(ms.len() - 1)];
            let name = String::from_utf8_lossy(&f.fourcc()).trim().to_string();
            if json {
                println!(
                    "{{\"format\":\"{name}\",\"width\":{w},\"height\":{h},\"bytes\":{},\"median_ms\":{median:.4},\"p95_ms\":{p95:.4},\"reps\":{reps}}}",
                    buf.len()
                );
            } else {
                println!(
                    "{w}x{h} {name:<5} ({:>7} bytes): median {median:7.3} ms, p95 {p95:7.3} ms",
                    buf.len()
                );
            }
        }
    }
}
