//! A detector training set for the simulator's target: the target photo (the person billboard
//! `rpeod simulate --target` renders, or any `--target-image`) seen by a pinhole camera at
//! random distances and poses in front of photo backdrops, with partial occlusion, lighting,
//! exposure, blur, noise and grey frames, and YOLO labels computed from the projection.
//!
//! The target is that one object: other people in the backdrops (COCO images) and other photos
//! pasted as distractors are unlabelled, and negative frames have no target at all, so a model
//! trained here learns the target rather than its class. A plane seen by a pinhole camera is a
//! homography of its texture, so each sample is drawn exactly (2x2 supersampled edges) and its
//! label is the visible extent of the projected quad. Each frame is drawn from its own random
//! stream of the seed: the output is byte-identical for a seed, whatever the thread count.

pub mod warp;

use std::io::Write as _;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};

use image::{RgbImage, imageops::FilterType};
use nalgebra::{Rotation3, Vector2, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use rayon::prelude::*;

use warp::{PixBox, Placement, Texture};

/// Why a dataset could not be made.
#[derive(Debug, thiserror::Error)]
pub enum TargetDatasetError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: {msg}")]
    Image { path: PathBuf, msg: String },
    #[error("{0}")]
    Invalid(String),
}

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> TargetDatasetError + '_ {
    move |source| TargetDatasetError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// What a dataset is drawn from.
pub struct Sources {
    /// The target's appearance (the whole image is the target).
    pub target: RgbImage,
    /// Backdrop photos (none: plain backgrounds, and no distractors or textured occluders).
    pub backdrops: Vec<RgbImage>,
}

impl Sources {
    /// Reads the target image and the backdrop files.
    pub fn load(target: &Path, backdrops: &[PathBuf]) -> Result<Sources, TargetDatasetError> {
        let read = |p: &Path| {
            image::open(p)
                .map(|i| i.to_rgb8())
                .map_err(|e| TargetDatasetError::Image {
                    path: p.to_path_buf(),
                    msg: format!("cannot read the image ({e})"),
                })
        };
        let target = read(target)?;
        let backdrops = backdrops
            .par_iter()
            .map(|p| read(p))
            .collect::<Result<Vec<_>, _>>()?;
        Ok(Sources { target, backdrops })
    }
}

/// Which backdrop files a dataset uses: every fifth file (sorted by name) is held out, so a
/// test set can be rendered on backdrops no training image has shown.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum BackdropSplit {
    Train,
    Holdout,
    All,
}

impl BackdropSplit {
    pub fn select(self, mut files: Vec<PathBuf>) -> Vec<PathBuf> {
        files.sort();
        files
            .into_iter()
            .enumerate()
            .filter(|(i, _)| match self {
                BackdropSplit::Train => i % 5 != 4,
                BackdropSplit::Holdout => i % 5 == 4,
                BackdropSplit::All => true,
            })
            .map(|(_, f)| f)
            .collect()
    }
}

/// Settings of `rpeod dataset`.
#[derive(Clone, Debug)]
pub struct DatasetOptions {
    pub frames: usize,
    pub seed: u64,
    /// Square image side, pixels.
    pub size: u32,
    /// Fraction of frames without the target.
    pub negatives: f64,
    /// Every `val_every`-th frame goes to the validation list.
    pub val_every: usize,
    /// Occlusion, distractors, lighting, exposure, blur, noise and grey frames (off: the target
    /// alone, as drawn, on the backdrop; for checking labels).
    pub effects: bool,
}

impl Default for DatasetOptions {
    fn default() -> Self {
        DatasetOptions {
            frames: 1000,
            seed: 0,
            size: 640,
            negatives: 0.15,
            val_every: 10,
            effects: true,
        }
    }
}

/// One rendered frame.
pub struct Frame {
    pub image: RgbImage,
    /// The target's visible extent in pixels (`None`: a negative).
    pub label: Option<PixBox>,
}

/// Smallest visible target side, pixels: below it a label would teach noise.
const MIN_SIDE_PX: f64 = 6.0;

/// The frame's own random stream: independent of the others, so frames render in any order.
fn frame_rng(seed: u64, index: usize) -> ChaCha8Rng {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    rng.set_stream(index as u64);
    rng
}

/// A square crop of a random backdrop, flipped or not, resized to `size` (f32 RGB).
fn backdrop(rng: &mut ChaCha8Rng, src: &Sources, size: u32) -> Vec<[f32; 3]> {
    let n = (size * size) as usize;
    if src.backdrops.is_empty() {
        let v = if rng.random_bool(0.5) { 40.0 } else { 215.0 };
        return vec![[v; 3]; n];
    }
    let pick = rng.random_range(0..src.backdrops.len());
    let img = crop(rng, &src.backdrops[pick], size, size);
    img.pixels()
        .map(|p| [p.0[0] as f32, p.0[1] as f32, p.0[2] as f32])
        .collect()
}

/// A random crop of `img` with aspect `w:h`, resized to `w x h`, mirrored half the time.
fn crop(rng: &mut ChaCha8Rng, img: &RgbImage, w: u32, h: u32) -> RgbImage {
    let (iw, ih) = (img.width() as f64, img.height() as f64);
    let aspect = w as f64 / h as f64;
    let max_h = ih.min(iw / aspect);
    let ch = (max_h * rng.random_range(0.4..1.0)).max(2.0);
    let cw = (ch * aspect).max(2.0);
    let x = rng.random_range(0.0..=(iw - cw).max(0.0)) as u32;
    let y = rng.random_range(0.0..=(ih - ch).max(0.0)) as u32;
    let view = image::imageops::crop_imm(img, x, y, cw as u32, ch as u32).to_image();
    let mut out = image::imageops::resize(&view, w.max(1), h.max(1), FilterType::Triangle);
    if rng.random_bool(0.5) {
        image::imageops::flip_horizontal_in_place(&mut out);
    }
    out
}

/// A random placement of a `aspect` (height / width) rectangle whose projected height is about
/// `px` pixels, centred near `centre`.
fn place(rng: &mut ChaCha8Rng, size: f64, aspect: f64, px: f64, centre: Vector2<f64>) -> Placement {
    let f = size * rng.random_range(0.7..1.4);
    let c = Vector2::new(size / 2.0, size / 2.0);
    let height = 1.0;
    let z = f * height / px;
    let ray = Vector3::new((centre.x - c.x) / f, (centre.y - c.y) / f, 1.0);
    // Yaw about the target's vertical axis (the billboard turned away), pitch (the camera
    // above or below it) and roll (a banking drone).
    let yaw = rng.random_range(-55.0f64..55.0).to_radians();
    let pitch = rng.random_range(-30.0f64..30.0).to_radians();
    let roll = rng.random_range(-15.0f64..15.0).to_radians();
    let rotation = Rotation3::from_axis_angle(&Vector3::z_axis(), roll)
        * Rotation3::from_axis_angle(&Vector3::x_axis(), pitch)
        * Rotation3::from_axis_angle(&Vector3::y_axis(), yaw);
    Placement {
        f,
        c,
        centre: ray * z,
        rotation,
        width: height / aspect,
        height,
    }
}

/// The target's texture resized near its drawn size (twice the projected side), so distant
/// targets do not alias.
fn scaled_texture(img: &RgbImage, side_px: f64) -> Texture {
    let s = (2.0 * side_px / img.height() as f64).min(1.0);
    if s >= 1.0 {
        return Texture::from_rgb(img);
    }
    let (w, h) = (
        ((img.width() as f64 * s).round() as u32).max(2),
        ((img.height() as f64 * s).round() as u32).max(2),
    );
    Texture::from_rgb(&image::imageops::resize(img, w, h, FilterType::Triangle))
}

/// Renders frame `index` of a dataset.
pub fn render_frame(src: &Sources, opts: &DatasetOptions, index: usize) -> Frame {
    let mut rng = frame_rng(opts.seed, index);
    let size = opts.size as usize;
    let sf = size as f64;
    let frame_box = PixBox {
        x0: 0.0,
        y0: 0.0,
        x1: sf,
        y1: sf,
    };
    let mut img = backdrop(&mut rng, src, opts.size);
    let fx = opts.effects;
    // Distractors: other photos as planes in the scene (never the target).
    if fx && !src.backdrops.is_empty() {
        for _ in 0..rng.random_range(0..3) {
            let px = sf * rng.random_range(0.1..0.6);
            let centre = Vector2::new(rng.random_range(0.0..sf), rng.random_range(0.0..sf));
            let aspect = rng.random_range(0.6..1.6);
            let p = place(&mut rng, sf, aspect, px, centre);
            let (w, h) = ((px / aspect).max(4.0) as u32, px.max(4.0) as u32);
            let b = &src.backdrops[rng.random_range(0..src.backdrops.len())];
            let tex = Texture::from_rgb(&crop(&mut rng, b, w, h));
            if let Some(hm) = p.homography() {
                warp::draw(&mut img, size, &tex, &hm, 1.0, 0.0);
            }
        }
    }
    let negative = rng.random_bool(opts.negatives.clamp(0.0, 1.0));
    let mut label = None;
    if !negative {
        let aspect = src.target.height() as f64 / src.target.width() as f64;
        // Log-uniform projected height: as many far targets as near ones.
        for _attempt in 0..20 {
            let px = (rng.random_range((16.0f64).ln()..(0.8 * sf).ln())).exp();
            let margin = if fx { -0.1 * px } else { 0.5 * px };
            let lo = margin.min(sf / 2.0);
            let centre = Vector2::new(rng.random_range(lo..sf - lo), rng.random_range(lo..sf - lo));
            let p = place(&mut rng, sf, aspect, px, centre);
            let Some(hm) = p.homography() else { continue };
            let quad = warp::corners(&hm);
            let Some((full, _)) = warp::visible_extent(&quad, &frame_box, None) else {
                continue;
            };
            if full.width() < MIN_SIDE_PX || full.height() < MIN_SIDE_PX {
                continue;
            }
            let occluder = (fx && rng.random_bool(0.35)).then(|| occluder(&mut rng, &full));
            let Some((ext, frac)) = warp::visible_extent(&quad, &frame_box, occluder.as_ref())
            else {
                continue;
            };
            if frac < 0.55 || ext.width() < MIN_SIDE_PX || ext.height() < MIN_SIDE_PX {
                continue;
            }
            let (gain, bias) = if fx {
                (rng.random_range(0.55..1.35), rng.random_range(-25.0..25.0))
            } else {
                (1.0, 0.0)
            };
            let unclipped = PixBox {
                x0: quad.iter().map(|p| p.x).fold(f64::MAX, f64::min),
                y0: quad.iter().map(|p| p.y).fold(f64::MAX, f64::min),
                x1: quad.iter().map(|p| p.x).fold(f64::MIN, f64::max),
                y1: quad.iter().map(|p| p.y).fold(f64::MIN, f64::max),
            };
            let tex = scaled_texture(&src.target, unclipped.height().max(unclipped.width()));
            warp::draw(&mut img, size, &tex, &hm, gain, bias);
            if let Some(o) = &occluder {
                fill_occluder(&mut rng, &mut img, size, src, o);
            }
            label = Some(ext);
            break;
        }
    }
    if fx {
        photometric(&mut rng, &mut img, size);
    }
    let bytes: Vec<u8> = img
        .iter()
        .flat_map(|p| p.map(|v| (v + 0.5).clamp(0.0, 255.0) as u8))
        .collect();
    Frame {
        image: RgbImage::from_raw(opts.size, opts.size, bytes).expect("sized buffer"),
        label,
    }
}

/// A rectangle covering one side of the target's box (15-45 % of it) or a band across it.
fn occluder(rng: &mut ChaCha8Rng, b: &PixBox) -> PixBox {
    let t = rng.random_range(0.15..0.45);
    let (w, h) = (b.width(), b.height());
    let out = 0.3 * w.max(h);
    match rng.random_range(0..5) {
        0 => PixBox {
            x0: b.x0 - out,
            x1: b.x0 + t * w,
            ..*b
        },
        1 => PixBox {
            x0: b.x1 - t * w,
            x1: b.x1 + out,
            ..*b
        },
        2 => PixBox {
            y0: b.y0 - out,
            y1: b.y0 + t * h,
            ..*b
        },
        3 => PixBox {
            y0: b.y1 - t * h,
            y1: b.y1 + out,
            ..*b
        },
        _ => {
            let y = rng.random_range(b.y0 + 0.2 * h..b.y1 - (0.2 + t) * h);
            PixBox {
                x0: b.x0 - out,
                x1: b.x1 + out,
                y0: y,
                y1: y + t * h,
            }
        }
    }
}

/// Paints the occluder: a backdrop crop, or a flat colour without backdrops. Its edges are
/// whole pixels only where the box is, so it is drawn with coverage like the target.
fn fill_occluder(
    rng: &mut ChaCha8Rng,
    img: &mut [[f32; 3]],
    size: usize,
    src: &Sources,
    o: &PixBox,
) {
    let clip = |v: f64| v.clamp(0.0, size as f64);
    let (x0, x1, y0, y1) = (clip(o.x0), clip(o.x1), clip(o.y0), clip(o.y1));
    if x1 <= x0 || y1 <= y0 {
        return;
    }
    let (i0, i1) = (x0.floor() as usize, (x1.ceil() as usize).min(size));
    let (j0, j1) = (y0.floor() as usize, (y1.ceil() as usize).min(size));
    let (w, h) = ((i1 - i0) as u32, (j1 - j0) as u32);
    let patch = if src.backdrops.is_empty() {
        let v = rng.random_range(0..=255u8);
        RgbImage::from_pixel(w, h, image::Rgb([v, v, v]))
    } else {
        let b = &src.backdrops[rng.random_range(0..src.backdrops.len())];
        crop(rng, b, w, h)
    };
    for j in j0..j1 {
        let cy = (y1.min(j as f64 + 1.0) - y0.max(j as f64)).clamp(0.0, 1.0);
        for i in i0..i1 {
            let cx = (x1.min(i as f64 + 1.0) - x0.max(i as f64)).clamp(0.0, 1.0);
            let a = (cx * cy) as f32;
            let q = patch.get_pixel((i - i0) as u32, (j - j0) as u32).0;
            let px = &mut img[j * size + i];
            for c in 0..3 {
                px[c] = px[c] * (1.0 - a) + q[c] as f32 * a;
            }
        }
    }
}

/// Exposure and gamma, defocus or motion blur, read noise and grey frames (the simulator and
/// many onboard cameras are monochrome).
fn photometric(rng: &mut ChaCha8Rng, img: &mut Vec<[f32; 3]>, size: usize) {
    let gain = rng.random_range(0.6..1.4f32);
    let gamma = rng.random_range(0.7..1.4f32);
    let tint: [f32; 3] = std::array::from_fn(|_| rng.random_range(0.9..1.1));
    for p in img.iter_mut() {
        for c in 0..3 {
            let v = (p[c].max(0.0) / 255.0).powf(gamma) * 255.0;
            p[c] = v * gain * tint[c];
        }
    }
    match rng.random_range(0..10) {
        0..=1 => box_blur(img, size, rng.random_range(1..=2), (1, 1)),
        2..=3 => {
            let dir = [(1, 0), (0, 1), (1, 1), (1, -1)][rng.random_range(0..4)];
            box_blur(img, size, rng.random_range(2..=5), dir)
        }
        _ => {}
    }
    let sigma = rng.random_range(0.0..6.0f32);
    let noise = Normal::new(0.0f32, sigma).expect("finite sigma");
    let grey = rng.random_bool(0.3);
    for p in img.iter_mut() {
        if grey {
            let y = 0.299 * p[0] + 0.587 * p[1] + 0.114 * p[2];
            *p = [y; 3];
        }
        let n = noise.sample(rng);
        for v in p.iter_mut() {
            *v += n;
        }
    }
}

/// Averages `2 r + 1` pixels along `dir` (`(1, 1)`: a square `2 r + 1` box, defocus).
fn box_blur(img: &mut Vec<[f32; 3]>, size: usize, r: i64, dir: (i64, i64)) {
    let s = size as i64;
    let at =
        |v: &Vec<[f32; 3]>, x: i64, y: i64| v[(y.clamp(0, s - 1) * s + x.clamp(0, s - 1)) as usize];
    let pass = |src: &Vec<[f32; 3]>, d: (i64, i64)| -> Vec<[f32; 3]> {
        let n = (2 * r + 1) as f32;
        (0..s * s)
            .map(|k| {
                let (x, y) = (k % s, k / s);
                let mut acc = [0.0f32; 3];
                for t in -r..=r {
                    let q = at(src, x + t * d.0, y + t * d.1);
                    for c in 0..3 {
                        acc[c] += q[c];
                    }
                }
                acc.map(|a| a / n)
            })
            .collect()
    };
    *img = if dir == (1, 1) {
        pass(&pass(img, (1, 0)), (0, 1))
    } else {
        pass(img, dir)
    };
}

/// What `generate` wrote.
#[derive(Debug, Clone, serde::Serialize)]
pub struct DatasetReport {
    pub out: String,
    pub frames: usize,
    pub positives: usize,
    pub negatives: usize,
    pub train: usize,
    pub val: usize,
    pub size: u32,
    pub seed: u64,
    pub elapsed_s: f64,
}

/// The YOLO label line of a box (class 0, normalised centre and size).
pub fn label_line(b: &PixBox, size: u32) -> String {
    let s = size as f64;
    format!(
        "0 {:.6} {:.6} {:.6} {:.6}\n",
        0.5 * (b.x0 + b.x1) / s,
        0.5 * (b.y0 + b.y1) / s,
        b.width() / s,
        b.height() / s
    )
}

/// Writes `images/NNNNNN.png`, `labels/NNNNNN.txt`, `train.txt`, `val.txt` and `data.yaml` to
/// `out`; `progress` is called with the number of frames done.
pub fn generate(
    out: &Path,
    src: &Sources,
    opts: &DatasetOptions,
    progress: &(dyn Fn(usize) + Sync),
) -> Result<DatasetReport, TargetDatasetError> {
    let start = std::time::Instant::now();
    if opts.frames == 0 {
        return Err(TargetDatasetError::Invalid(
            "--frames must be positive".into(),
        ));
    }
    if !matches!(opts.size, 320 | 416 | 640) {
        return Err(TargetDatasetError::Invalid(format!(
            "--size {} must be 320, 416 or 640",
            opts.size
        )));
    }
    if opts.val_every < 2 {
        return Err(TargetDatasetError::Invalid(
            "the validation interval must be at least 2".into(),
        ));
    }
    let (images, labels) = (out.join("images"), out.join("labels"));
    for d in [&images, &labels] {
        std::fs::create_dir_all(d).map_err(io_err(d))?;
    }
    let done = AtomicUsize::new(0);
    let positive = (0..opts.frames)
        .into_par_iter()
        .map(|i| {
            let f = render_frame(src, opts, i);
            let png = images.join(format!("{i:06}.png"));
            f.image.save(&png).map_err(|e| TargetDatasetError::Image {
                path: png.clone(),
                msg: e.to_string(),
            })?;
            let txt = labels.join(format!("{i:06}.txt"));
            let line = f
                .label
                .map(|b| label_line(&b, opts.size))
                .unwrap_or_default();
            std::fs::write(&txt, line).map_err(io_err(&txt))?;
            progress(done.fetch_add(1, Ordering::Relaxed) + 1);
            Ok(f.label.is_some())
        })
        .collect::<Result<Vec<bool>, TargetDatasetError>>()?;
    let is_val = |i: usize| i % opts.val_every == opts.val_every - 1;
    for (name, val) in [("train.txt", false), ("val.txt", true)] {
        let p = out.join(name);
        let mut f = std::fs::File::create(&p).map_err(io_err(&p))?;
        for i in (0..opts.frames).filter(|&i| is_val(i) == val) {
            writeln!(f, "images/{i:06}.png").map_err(io_err(&p))?;
        }
    }
    let yaml = out.join("data.yaml");
    std::fs::write(
        &yaml,
        format!(
            "# rpeod dataset: the target at {s}x{s}, seed {}, {} frames\npath: .\ntrain: train.txt\nval: val.txt\nnc: 1\nnames: ['target']\n",
            opts.seed,
            opts.frames,
            s = opts.size
        ),
    )
    .map_err(io_err(&yaml))?;
    let positives = positive.iter().filter(|&&p| p).count();
    let val = (0..opts.frames).filter(|&i| is_val(i)).count();
    Ok(DatasetReport {
        out: out.display().to_string(),
        frames: opts.frames,
        positives,
        negatives: opts.frames - positives,
        train: opts.frames - val,
        val,
        size: opts.size,
        seed: opts.seed,
        elapsed_s: start.elapsed().as_secs_f64(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sources(backdrops: bool) -> Sources {
        let target = RgbImage::from_fn(64, 96, |x, y| {
            image::Rgb([200 + (x % 7) as u8, 128, 180 + (y % 5) as u8])
        });
        let backdrops = if backdrops {
            (0..3)
                .map(|k| {
                    RgbImage::from_fn(120, 90, move |x, y| {
                        image::Rgb([(x * 2 + k * 40) as u8, (y * 3) as u8, ((x + y) % 256) as u8])
                    })
                })
                .collect()
        } else {
            Vec::new()
        };
        Sources { target, backdrops }
    }

    #[test]
    fn same_seed_same_bytes_other_seed_differs() {
        let src = sources(true);
        let opts = DatasetOptions {
            frames: 6,
            seed: 3,
            size: 320,
            ..DatasetOptions::default()
        };
        let (a, b, c) = (
            tempfile::tempdir().unwrap(),
            tempfile::tempdir().unwrap(),
            tempfile::tempdir().unwrap(),
        );
        generate(a.path(), &src, &opts, &|_| {}).unwrap();
        generate(b.path(), &src, &opts, &|_| {}).unwrap();
        let other = DatasetOptions {
            seed: 4,
            ..opts.clone()
        };
        generate(c.path(), &src, &other, &|_| {}).unwrap();
        let read = |d: &Path, f: &str| std::fs::read(d.join(f)).unwrap();
        let mut differs = false;
        for i in 0..6 {
            for f in [format!("images/{i:06}.png"), format!("labels/{i:06}.txt")] {
                assert_eq!(read(a.path(), &f), read(b.path(), &f), "{f}");
                differs |= read(a.path(), &f) != read(c.path(), &f);
            }
        }
        assert!(differs, "another seed drew the same frames");
        assert_eq!(read(a.path(), "data.yaml"), read(b.path(), "data.yaml"));
        let val = String::from_utf8(read(a.path(), "val.txt")).unwrap();
        assert_eq!(val, "");
    }

    #[test]
    fn labels_match_the_drawn_extent_on_a_plain_background() {
        let src = sources(false);
        let opts = DatasetOptions {
            size: 320,
            seed: 11,
            negatives: 0.0,
            effects: false,
            ..DatasetOptions::default()
        };
        let mut checked = 0;
        for i in 0..40 {
            let f = render_frame(&src, &opts, i);
            let b = f.label.expect("no negatives asked");
            let bg = f.image.get_pixel(0, 0).0[1] as i32;
            let (mut x0, mut y0, mut x1, mut y1) = (u32::MAX, u32::MAX, 0, 0);
            for (x, y, p) in f.image.enumerate_pixels() {
                if (p.0[1] as i32 - bg).abs() > 8 {
                    x0 = x0.min(x);
                    y0 = y0.min(y);
                    x1 = x1.max(x + 1);
                    y1 = y1.max(y + 1);
                }
            }
            for (drawn, label) in [(x0, b.x0), (y0, b.y0), (x1, b.x1), (y1, b.y1)] {
                assert!(
                    (drawn as f64 - label).abs() <= 1.0,
                    "frame {i}: drawn {drawn} vs label {label:.2} ({b:?})"
                );
            }
            checked += 1;
        }
        assert_eq!(checked, 40);
    }
}
