//! YOLOv5 (v6.0+) neck and Detect head on three feature maps, as `models/yolov5*.yaml` and
//! `models/common.py` define them: SPPF on the stride-32 map, a PANet of C3 blocks, and the
//! exported Detect decoding (sigmoid, grid and anchor offsets) so the graph's output is the
//! `[1, boxes, 5 + classes]` tensor that [`super::yolo`] post-processes.

use super::DetectorError;
use super::graph_builder::{BuildAct, GraphBuilder};

/// Width and depth multiples with YOLOv5's rounding (`parse_model`).
#[derive(Clone, Copy, Debug)]
pub struct Scale {
    pub width: f64,
    pub depth: f64,
}

impl Scale {
    /// `make_divisible(c * width, 8)`.
    pub fn ch(self, c: usize) -> usize {
        ((c as f64 * self.width / 8.0).ceil() as usize * 8).max(8)
    }

    /// `max(round(n * depth), 1)`.
    pub fn n(self, n: usize) -> usize {
        ((n as f64 * self.depth).round() as usize).max(1)
    }
}

/// YOLOv5's `Conv`: convolution + (folded) BatchNorm + SiLU.
fn conv(
    b: &mut GraphBuilder,
    name: &str,
    x: &str,
    cout: usize,
    k: usize,
    s: usize,
) -> Result<String, DetectorError> {
    b.conv(name, x, cout, k, s, 1, BuildAct::Silu)
}

/// `C3(c1, c2, n, shortcut)`: two 1x1 branches of `c2 / 2`, `n` bottlenecks on the first,
/// concatenated and fused by a 1x1 conv.
pub fn c3(
    b: &mut GraphBuilder,
    name: &str,
    x: &str,
    c2: usize,
    n: usize,
    shortcut: bool,
) -> Result<String, DetectorError> {
    let c_ = c2 / 2;
    let mut y = conv(b, &format!("{name}.cv1"), x, c_, 1, 1)?;
    for i in 0..n {
        let m = format!("{name}.m.{i}");
        let t = conv(b, &format!("{m}.cv1"), &y, c_, 1, 1)?;
        let t = conv(b, &format!("{m}.cv2"), &t, c_, 3, 1)?;
        y = if shortcut {
            b.binary(&format!("{m}.add"), "Add", &y, &t)
        } else {
            t
        };
    }
    let z = conv(b, &format!("{name}.cv2"), x, c_, 1, 1)?;
    let cat = b.concat(&format!("{name}.cat"), &[&y, &z], 1);
    conv(b, &format!("{name}.cv3"), &cat, c2, 1, 1)
}

/// `SPPF(c1, c2, 5)`: three chained 5x5 max pools concatenated with their input.
pub fn sppf(b: &mut GraphBuilder, name: &str, x: &str, c2: usize) -> Result<String, DetectorError> {
    let c_ = b.channels(x) / 2;
    let a = conv(b, &format!("{name}.cv1"), x, c_, 1, 1)?;
    let y1 = b.max_pool(&format!("{name}.m1"), &a, 5);
    let y2 = b.max_pool(&format!("{name}.m2"), &y1, 5);
    let y3 = b.max_pool(&format!("{name}.m3"), &y2, 5);
    let cat = b.concat(&format!("{name}.cat"), &[&a, &y1, &y2, &y3], 1);
    conv(b, &format!("{name}.cv2"), &cat, c2, 1, 1)
}

/// The head of `yolov5s.yaml` (layers 9-24) on taps `p3, p4, p5` (strides 8, 16, 32), scaled by
/// `scale`; returns the decoded output `[1, boxes, 5 + classes]`.
pub fn neck_and_head(
    b: &mut GraphBuilder,
    [p3, p4, p5]: [&str; 3],
    scale: Scale,
    classes: usize,
    anchors: &[Vec<f64>; 3],
) -> Result<String, DetectorError> {
    let n3 = scale.n(3);
    let s5 = sppf(b, "neck.sppf", p5, scale.ch(1024))?;
    let h10 = conv(b, "neck.10", &s5, scale.ch(512), 1, 1)?;
    let u = b.upsample("neck.11", &h10, 2);
    let cat = b.concat("neck.12", &[&u, p4], 1);
    let h13 = c3(b, "neck.13", &cat, scale.ch(512), n3, false)?;
    let h14 = conv(b, "neck.14", &h13, scale.ch(256), 1, 1)?;
    let u = b.upsample("neck.15", &h14, 2);
    let cat = b.concat("neck.16", &[&u, p3], 1);
    let out3 = c3(b, "neck.17", &cat, scale.ch(256), n3, false)?;
    let d = conv(b, "neck.18", &out3, scale.ch(256), 3, 2)?;
    let cat = b.concat("neck.19", &[&d, &h14], 1);
    let out4 = c3(b, "neck.20", &cat, scale.ch(512), n3, false)?;
    let d = conv(b, "neck.21", &out4, scale.ch(512), 3, 2)?;
    let cat = b.concat("neck.22", &[&d, &h10], 1);
    let out5 = c3(b, "neck.23", &cat, scale.ch(1024), n3, false)?;
    detect(b, [&out3, &out4, &out5], classes, anchors)
}

/// YOLOv5's exported `Detect`: per scale a 1x1 conv to `na * (5 + classes)`, then
/// `xy = (2 sigmoid + grid - 0.5) * stride`, `wh = (2 sigmoid)^2 * anchor`, concatenated.
pub fn detect(
    b: &mut GraphBuilder,
    feats: [&str; 3],
    classes: usize,
    anchors: &[Vec<f64>; 3],
) -> Result<String, DetectorError> {
    let no = classes + 5;
    let p3 = b.shape(feats[0]).to_vec();
    let mut levels = Vec::new();
    for (i, f) in feats.iter().enumerate() {
        let na = anchors[i].len() / 2;
        let name = format!("detect.m.{i}");
        let y = b.conv(&name, f, na * no, 1, 1, 1, BuildAct::None)?;
        let [_, _, ny, nx] = b.shape(&y)[..] else {
            return Err(DetectorError::Model(format!("{name}: not NCHW")));
        };
        // The stride of this level, from the first level's (stride 8) map size.
        let stride = 8.0 * (p3[2] as f32 / ny as f32);
        let r = b.reshape(&format!("detect.{i}.view"), &y, &[1, na, no, ny, nx]);
        let t = b.transpose(&format!("detect.{i}.permute"), &r, &[0, 1, 3, 4, 2]);
        let s = b.sigmoid(&format!("detect.{i}.sigmoid"), &t);
        let parts = b.split(&format!("detect.{i}.split"), &s, 4, &[2, 2, classes + 1]);
        let mut grid = Vec::with_capacity(na * ny * nx * 2);
        let mut anchor_grid = Vec::with_capacity(na * ny * nx * 2);
        for a in 0..na {
            for gy in 0..ny {
                for gx in 0..nx {
                    grid.extend([gx as f32 - 0.5, gy as f32 - 0.5]);
                    anchor_grid.extend([anchors[i][2 * a] as f32, anchors[i][2 * a + 1] as f32]);
                }
            }
        }
        let dims = [1, na, ny, nx, 2];
        let g = b.constant(&format!("detect.{i}.grid"), &dims, &grid);
        let ag = b.constant(&format!("detect.{i}.anchor_grid"), &dims, &anchor_grid);
        let xy = b.binary_scalar(&format!("detect.{i}.xy2"), "Mul", &parts[0], 2.0);
        let xy = b.binary(&format!("detect.{i}.xyg"), "Add", &xy, &g);
        let xy = b.binary_scalar(&format!("detect.{i}.xys"), "Mul", &xy, stride);
        let wh = b.binary_scalar(&format!("detect.{i}.wh2"), "Mul", &parts[1], 2.0);
        let wh = b.binary_scalar(&format!("detect.{i}.whp"), "Pow", &wh, 2.0);
        let wh = b.binary(&format!("detect.{i}.wha"), "Mul", &wh, &ag);
        let cat = b.concat(&format!("detect.{i}.cat"), &[&xy, &wh, &parts[2]], 4);
        levels.push(b.reshape(&format!("detect.{i}.flat"), &cat, &[1, na * ny * nx, no]));
    }
    let refs: Vec<&str> = levels.iter().map(String::as_str).collect();
    Ok(b.concat("output0", &refs, 1))
}
