//! YOLOv5 around the engine: letterbox in, boxes out.
//!
//! Everything follows `shared/tools/detector_ref.py` (and so YOLOv5's val.py) so that mAP can be
//! compared with the onnxruntime reference: a centred letterbox padded with 114 whose resized
//! size is `int(round(side * r))` (Python rounds half to even) and whose resize reproduces
//! OpenCV's `INTER_LINEAR` fixed-point arithmetic, RGB / 255 in NCHW, confidence = objectness x
//! class score with every class above the threshold kept (multi-label), class-aware greedy NMS,
//! at most `max_det` boxes, then boxes mapped back to the original pixels and clipped.

use std::path::Path;

use image::RgbImage;

use super::DetectorError;
use super::engine::Engine;
use super::plan::PlanOptions;

/// Post-processing settings.
#[derive(Clone, Debug)]
pub struct DetectorOptions {
    /// Minimum confidence (objectness x class score); strictly greater is kept.
    pub conf: f32,
    /// NMS IoU threshold: a box overlapping a better one of its class by more is dropped.
    pub iou: f32,
    pub max_det: usize,
    /// Square network input size (pixels).
    pub size: usize,
    /// Worker threads (0: all cores).
    pub threads: usize,
}

impl Default for DetectorOptions {
    fn default() -> Self {
        DetectorOptions {
            conf: 0.25,
            iou: 0.45,
            max_det: 300,
            size: 640,
            threads: 0,
        }
    }
}

/// One detected box in original image pixels.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Detection {
    pub x1: f32,
    pub y1: f32,
    pub x2: f32,
    pub y2: f32,
    pub score: f32,
    pub class: usize,
}

/// Where the image went inside the letterbox.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Letterbox {
    /// Scale applied to the image.
    pub r: f64,
    pub left: usize,
    pub top: usize,
    pub new_w: usize,
    pub new_h: usize,
}

/// Python 3's `int(round(x))` (ties to even).
fn py_round(x: f64) -> usize {
    x.round_ties_even().max(0.0) as usize
}

/// Geometry of the letterbox of a `w` x `h` image into `size` x `size`.
pub fn letterbox_geometry(w: usize, h: usize, size: usize) -> Letterbox {
    let r = (size as f64 / h as f64).min(size as f64 / w as f64);
    let new_h = py_round(h as f64 * r).clamp(1, size);
    let new_w = py_round(w as f64 * r).clamp(1, size);
    Letterbox {
        r,
        left: (size - new_w) / 2,
        top: (size - new_h) / 2,
        new_w,
        new_h,
    }
}

/// OpenCV's per-destination-index source offset and 11-bit weights for INTER_LINEAR.
fn linear_taps(src: usize, dst: usize) -> Vec<(usize, [i32; 2])> {
    let scale = 1.0 / (dst as f64 / src as f64);
    (0..dst)
        .map(|d| {
            let f = ((d as f64 + 0.5) * scale - 0.5) as f32;
            let mut s = f.floor() as i64;
            let mut f = f - s as f32;
            if s < 0 {
                s = 0;
                f = 0.0;
            }
            if s >= src as i64 - 1 {
                s = src as i64 - 1;
                f = 0.0;
            }
            let w0 = ((1.0 - f) * 2048.0).round_ties_even() as i32;
            let w1 = (f * 2048.0).round_ties_even() as i32;
            (s as usize, [w0, w1])
        })
        .collect()
}

/// `cv2.resize(src, (w, h), interpolation=INTER_LINEAR)` for 8-bit RGB, bit for bit with
/// OpenCV 4's fixed-point path (horizontal pass in 11-bit weights, vertical pass as its SIMD
/// kernel: `((a >> 4) * b0 >> 16) + ((c >> 4) * b1 >> 16) + 2 >> 2`), and its switch to area
/// averaging for an exact halving.
pub fn resize_linear(src: &RgbImage, w: usize, h: usize) -> RgbImage {
    let (sw, sh) = (src.width() as usize, src.height() as usize);
    let s = src.as_raw();
    let mut out = vec![0u8; w * h * 3];
    if sw == 2 * w && sh == 2 * h {
        for y in 0..h {
            for x in 0..w {
                for c in 0..3 {
                    let p = |yy: usize, xx: usize| s[(yy * sw + xx) * 3 + c] as u32;
                    let v = p(2 * y, 2 * x)
                        + p(2 * y, 2 * x + 1)
                        + p(2 * y + 1, 2 * x)
                        + p(2 * y + 1, 2 * x + 1);
                    out[(y * w + x) * 3 + c] = ((v + 2) >> 2) as u8;
                }
            }
        }
        return RgbImage::from_raw(w as u32, h as u32, out).expect("sized buffer");
    }
    let xt = linear_taps(sw, w);
    let yt = linear_taps(sh, h);
    let hrow = |y: usize, buf: &mut Vec<i32>| {
        buf.clear();
        let row = &s[y * sw * 3..(y + 1) * sw * 3];
        for &(sx, [a0, a1]) in &xt {
            let nx = (sx + 1).min(sw - 1);
            for c in 0..3 {
                buf.push(row[sx * 3 + c] as i32 * a0 + row[nx * 3 + c] as i32 * a1);
            }
        }
    };
    let (mut r0, mut r1) = (Vec::with_capacity(w * 3), Vec::with_capacity(w * 3));
    let width = w * 3;
    let simd_end = width - width % 16;
    for (y, &(sy, [b0, b1])) in yt.iter().enumerate() {
        hrow(sy, &mut r0);
        hrow((sy + 1).min(sh - 1), &mut r1);
        let o = &mut out[y * width..(y + 1) * width];
        for x in 0..width {
            let v = if x < simd_end {
                let p0 = ((r0[x] >> 4).clamp(-32768, 32767) * b0) >> 16;
                let p1 = ((r1[x] >> 4).clamp(-32768, 32767) * b1) >> 16;
                (p0 + p1 + 2) >> 2
            } else {
                (r0[x] * b0 + r1[x] * b1 + (1 << 21)) >> 22
            };
            o[x] = v.clamp(0, 255) as u8;
        }
    }
    RgbImage::from_raw(w as u32, h as u32, out).expect("sized buffer")
}

/// Letterboxes `img` into a `size` x `size` RGB image padded with 114.
pub fn letterbox(img: &RgbImage, size: usize) -> (RgbImage, Letterbox) {
    let (w, h) = (img.width() as usize, img.height() as usize);
    let g = letterbox_geometry(w, h, size);
    let resized;
    let src = if (g.new_w, g.new_h) != (w, h) {
        resized = resize_linear(img, g.new_w, g.new_h);
        &resized
    } else {
        img
    };
    let mut out = RgbImage::from_pixel(size as u32, size as u32, image::Rgb([114, 114, 114]));
    for y in 0..g.new_h {
        let s = &src.as_raw()[y * g.new_w * 3..(y + 1) * g.new_w * 3];
        let start = ((y + g.top) * size + g.left) * 3;
        let raw: &mut [u8] = &mut out;
        raw[start..start + g.new_w * 3].copy_from_slice(s);
    }
    (out, g)
}

/// Writes a letterboxed RGB image as NCHW floats / 255.
pub fn to_nchw(img: &RgbImage, dst: &mut [f32]) {
    let n = (img.width() * img.height()) as usize;
    let (r, rest) = dst.split_at_mut(n);
    let (g, b) = rest.split_at_mut(n);
    for (i, p) in img.as_raw().chunks_exact(3).enumerate() {
        r[i] = p[0] as f32 / 255.0;
        g[i] = p[1] as f32 / 255.0;
        b[i] = p[2] as f32 / 255.0;
    }
}

/// Intersection over union of two `[x1, y1, x2, y2]` boxes (as detector_ref.py, with its 1e-9).
pub fn iou(a: [f64; 4], b: [f64; 4]) -> f64 {
    let iw = (a[2].min(b[2]) - a[0].max(b[0])).max(0.0);
    let ih = (a[3].min(b[3]) - a[1].max(b[1])).max(0.0);
    let inter = iw * ih;
    let aa = (a[2] - a[0]) * (a[3] - a[1]);
    let ab = (b[2] - b[0]) * (b[3] - b[1]);
    inter / (aa + ab - inter + 1e-9)
}

/// Class-aware greedy NMS: within each class, best score first, drop boxes overlapping a kept
/// one by more than `iou_t`; then the best `max_det` over all classes. Returns indices into
/// `dets`, best first.
pub fn nms(dets: &[Detection], iou_t: f32, max_det: usize) -> Vec<usize> {
    let mut order: Vec<usize> = (0..dets.len()).collect();
    // By class, then score descending (ties: earlier candidate first).
    order.sort_by(|&a, &b| {
        dets[a]
            .class
            .cmp(&dets[b].class)
            .then(dets[b].score.total_cmp(&dets[a].score))
            .then(a.cmp(&b))
    });
    let bx = |d: &Detection| [d.x1 as f64, d.y1 as f64, d.x2 as f64, d.y2 as f64];
    let mut keep = Vec::new();
    let mut start = 0;
    while start < order.len() {
        let class = dets[order[start]].class;
        let end = order[start..]
            .iter()
            .position(|&i| dets[i].class != class)
            .map_or(order.len(), |p| start + p);
        let group = &order[start..end];
        let mut kept: Vec<usize> = Vec::new();
        for &i in group {
            let b = bx(&dets[i]);
            if kept.iter().all(|&k| iou(bx(&dets[k]), b) <= iou_t as f64) {
                kept.push(i);
            }
        }
        keep.extend(kept);
        start = end;
    }
    keep.sort_by(|&a, &b| dets[b].score.total_cmp(&dets[a].score).then(a.cmp(&b)));
    keep.truncate(max_det);
    keep
}

/// Candidates from a raw `[n, 5 + classes]` head output (xywh, objectness, class scores) in
/// letterbox pixels.
pub fn candidates(pred: &[f32], stride: usize, conf: f32) -> Vec<Detection> {
    let mut out = Vec::new();
    for row in pred.chunks_exact(stride) {
        let obj = row[4];
        // Every class score is <= 1, so a low objectness rules the whole row out.
        if obj.is_nan() || obj <= conf {
            continue;
        }
        let (cx, cy, w, h) = (row[0], row[1], row[2], row[3]);
        for (c, &s) in row[5..].iter().enumerate() {
            let score = s * obj;
            if score > conf {
                out.push(Detection {
                    x1: cx - w / 2.0,
                    y1: cy - h / 2.0,
                    x2: cx + w / 2.0,
                    y2: cy + h / 2.0,
                    score,
                    class: c,
                });
            }
        }
    }
    out
}

/// Maps letterbox boxes back to the original `w` x `h` image and clips them.
pub fn unletterbox(d: &mut Detection, g: &Letterbox, w: usize, h: usize) {
    let r = g.r as f32;
    let (l, t) = (g.left as f32, g.top as f32);
    d.x1 = ((d.x1 - l) / r).clamp(0.0, w as f32);
    d.x2 = ((d.x2 - l) / r).clamp(0.0, w as f32);
    d.y1 = ((d.y1 - t) / r).clamp(0.0, h as f32);
    d.y2 = ((d.y2 - t) / r).clamp(0.0, h as f32);
}

/// Reads an image file as 8-bit RGB (grey, alpha and 16-bit images are converted).
pub fn load_image(path: &Path) -> Result<RgbImage, DetectorError> {
    let img = image::ImageReader::open(path)
        .map_err(|e| DetectorError::Image {
            path: path.display().to_string(),
            reason: e.to_string(),
        })?
        .with_guessed_format()
        .map_err(|e| DetectorError::Image {
            path: path.display().to_string(),
            reason: e.to_string(),
        })?
        .decode()
        .map_err(|e| DetectorError::Image {
            path: path.display().to_string(),
            reason: format!("cannot decode: {e}"),
        })?;
    if img.width() == 0 || img.height() == 0 {
        return Err(DetectorError::Image {
            path: path.display().to_string(),
            reason: "the image is empty".into(),
        });
    }
    Ok(img.to_rgb8())
}

/// A YOLOv5 detector: the planned engine plus pre- and post-processing.
pub struct Detector {
    engine: Engine,
    /// When set, inference runs here; the CPU engine's input buffer stages the letterboxed image.
    gpu: Option<(crate::gpu::GpuContext, super::gpu_engine::GpuEngine)>,
    opts: DetectorOptions,
    /// Values per head row (5 + classes).
    stride: usize,
}

impl Detector {
    /// Loads an ONNX YOLOv5 export planned for `opts.size`.
    pub fn from_file(model: &Path, opts: DetectorOptions) -> Result<Detector, DetectorError> {
        let plan_opts = PlanOptions {
            input_hw: Some((opts.size, opts.size)),
        };
        let engine = Engine::from_file(model, &plan_opts, opts.threads)?;
        // A model that plans but is no YOLOv5 head: the error names the file.
        Detector::new(engine, opts).map_err(|e| match e {
            DetectorError::Model(reason) => DetectorError::Onnx {
                path: model.display().to_string(),
                reason,
            },
            other => other,
        })
    }

    /// Wraps a planned engine; its first output must be `[1, n, 5 + classes]`.
    pub fn new(engine: Engine, opts: DetectorOptions) -> Result<Detector, DetectorError> {
        let shape = engine.input_shape();
        if shape.len() != 4 || shape[0] != 1 || shape[1] != 3 || shape[2] != shape[3] {
            return Err(DetectorError::Model(format!(
                "expected a square 1x3xSxS image input, the model has {shape:?}"
            )));
        }
        let (_, out) = engine
            .output(0)
            .ok_or_else(|| DetectorError::Model("the model has no output".into()))?;
        let stride = match out {
            [1, _, c] if *c > 5 => *c,
            _ => {
                return Err(DetectorError::Model(format!(
                    "expected a YOLOv5 head output [1, n, 5 + classes], the model gives {out:?}"
                )));
            }
        };
        let opts = DetectorOptions {
            size: shape[2],
            ..opts
        };
        Ok(Detector {
            engine,
            gpu: None,
            opts,
            stride,
        })
    }

    /// Runs inference on `ctx`'s GPU from now on (the same plan, uploaded once).
    pub fn use_gpu(&mut self, ctx: crate::gpu::GpuContext) -> Result<(), DetectorError> {
        let g = super::gpu_engine::GpuEngine::new(&ctx, self.engine.plan().clone())?;
        self.gpu = Some((ctx, g));
        Ok(())
    }

    /// The GPU adapter's name when inference runs on one.
    pub fn gpu_name(&self) -> Option<&str> {
        self.gpu.as_ref().map(|(c, _)| c.info.name.as_str())
    }

    pub fn engine(&self) -> &Engine {
        &self.engine
    }

    pub fn options(&self) -> &DetectorOptions {
        &self.opts
    }

    pub fn classes(&self) -> usize {
        self.stride - 5
    }

    /// Detects objects in an RGB image (errors only from a GPU that fails).
    pub fn detect(&mut self, img: &RgbImage) -> Result<Vec<Detection>, DetectorError> {
        let (lb, g) = letterbox(img, self.opts.size);
        to_nchw(&lb, self.engine.input_mut());
        let pred = match &mut self.gpu {
            Some((ctx, gpu)) => {
                gpu.run(ctx, self.engine.input_mut())?;
                gpu.output(0)
            }
            None => {
                self.engine.run();
                self.engine.output(0)
            }
        };
        let (pred, _) =
            pred.ok_or_else(|| DetectorError::Model("the model has no output".into()))?;
        let cands = candidates(pred, self.stride, self.opts.conf);
        let keep = nms(&cands, self.opts.iou, self.opts.max_det);
        let (w, h) = (img.width() as usize, img.height() as usize);
        Ok(keep
            .into_iter()
            .map(|i| {
                let mut d = cands[i];
                unletterbox(&mut d, &g, w, h);
                d
            })
            .collect())
    }
}

/// Draws 2-pixel box outlines, one colour per class.
pub fn draw_detections(img: &mut RgbImage, dets: &[Detection]) {
    let (w, h) = (img.width() as i64, img.height() as i64);
    for d in dets {
        let hue = (d.class as u32).wrapping_mul(2_654_435_761);
        let colour = image::Rgb([
            (hue >> 24) as u8 | 0x40,
            (hue >> 16) as u8 | 0x40,
            (hue >> 8) as u8 | 0x40,
        ]);
        let (x1, y1) = (d.x1.floor() as i64, d.y1.floor() as i64);
        let (x2, y2) = (d.x2.ceil() as i64, d.y2.ceil() as i64);
        let mut put = |x: i64, y: i64| {
            if (0..w).contains(&x) && (0..h).contains(&y) {
                img.put_pixel(x as u32, y as u32, colour);
            }
        };
        for t in 0..2 {
            for x in x1..=x2 {
                put(x, y1 + t);
                put(x, y2 - t);
            }
            for y in y1..=y2 {
                put(x1 + t, y);
                put(x2 - t, y);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn det(x1: f32, y1: f32, x2: f32, y2: f32, score: f32, class: usize) -> Detection {
        Detection {
            x1,
            y1,
            x2,
            y2,
            score,
            class,
        }
    }

    #[test]
    fn nms_is_class_aware_and_greedy() {
        let d = vec![
            det(0.0, 0.0, 10.0, 10.0, 0.9, 0),
            det(1.0, 1.0, 11.0, 11.0, 0.8, 0), // IoU 0.68 with the first: dropped
            det(1.0, 1.0, 11.0, 11.0, 0.7, 1), // other class: kept
            det(20.0, 20.0, 30.0, 30.0, 0.6, 0),
        ];
        assert_eq!(nms(&d, 0.45, 300), vec![0, 2, 3]);
        assert_eq!(nms(&d, 0.7, 300), vec![0, 1, 2, 3]);
        assert_eq!(nms(&d, 0.45, 2), vec![0, 2]);
        assert!(nms(&[], 0.5, 10).is_empty());
    }

    #[test]
    fn letterbox_matches_reference_geometry() {
        // 810x1080 (portrait): r = 640/1080, new size (480, 640), centred horizontally.
        let g = letterbox_geometry(810, 1080, 640);
        assert_eq!((g.new_w, g.new_h, g.left, g.top), (480, 640, 80, 0));
        // Python's round(2.5) is 2: a 16x5 image halved into 8x8 is 8x2, not 8x3.
        let g = letterbox_geometry(16, 5, 8);
        assert_eq!((g.new_w, g.new_h, g.top), (8, 2, 3));
        let img = RgbImage::from_pixel(4, 2, image::Rgb([10, 20, 30]));
        let (lb, g) = letterbox(&img, 8);
        assert_eq!((g.new_w, g.new_h, g.top, g.left), (8, 4, 2, 0));
        assert_eq!(lb.get_pixel(0, 0).0, [114, 114, 114]);
        assert_eq!(lb.get_pixel(3, 3).0, [10, 20, 30]);
        let mut d = det(0.0, 2.0, 8.0, 6.0, 1.0, 0);
        unletterbox(&mut d, &g, 4, 2);
        assert_eq!((d.x1, d.y1, d.x2, d.y2), (0.0, 0.0, 4.0, 2.0));
    }

    #[test]
    fn resize_constant_stays_constant() {
        let img = RgbImage::from_pixel(7, 5, image::Rgb([200, 3, 77]));
        for (w, h) in [(11, 9), (3, 2), (14, 10)] {
            let r = resize_linear(&img, w, h);
            assert!(r.pixels().all(|p| p.0 == [200, 3, 77]), "{w}x{h}");
        }
    }

    #[test]
    fn candidates_multiply_objectness() {
        // One row: box 10x20 at (50, 60), objectness 0.5, classes 0.9 and 0.4.
        let row = [50.0, 60.0, 10.0, 20.0, 0.5, 0.9, 0.4];
        let c = candidates(&row, 7, 0.25);
        assert_eq!(c.len(), 1);
        assert_eq!(c[0], det(45.0, 50.0, 55.0, 70.0, 0.45, 0));
    }
}
