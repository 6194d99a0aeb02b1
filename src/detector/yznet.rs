//! YZNet (the paper's backbone) and the `yznet-yolov5(-tiny)` detection graphs, built from the
//! [`ArchSpec`] as in-memory ONNX models so the one planner serves exported and built models.
//!
//! The reflection residual module is read as MobileNetV3's inverted residual (see
//! `data/yznet.toml` for the full interpretation): 1x1 expand + h-swish (skipped at expansion
//! 1), depthwise kxk + h-swish, squeeze-and-excitation, 1x1 project, residual when the shapes
//! match. Widths are rounded as torchvision's MobileNetV3 does (`make_divisible(v, 8)`).

use super::DetectorError;
use super::arch_spec::{ArchSpec, ModuleSpec};
use super::graph_builder::{BuildAct, GraphBuilder, Weights};
use super::onnx::ModelProto;
use super::yolov5_neck::{Scale, neck_and_head};

/// The classifier form's name; `--arch` also accepts the spec's detection graphs
/// ([`arch_names`]).
pub const CLASSIFIER: &str = "yznet";

/// A built model and where its parameters are.
pub struct BuiltModel {
    pub model: ModelProto,
    /// Input `[1, 3, size, size]`.
    pub input_shape: Vec<usize>,
    /// Parameters of the YZNet feature extractor (stem, modules, `head_conv`).
    pub backbone_params: usize,
    pub total_params: usize,
    /// Parameters per part (`backbone`, `classifier`, `neck`, `detect`).
    pub parts: Vec<(String, usize)>,
}

/// torchvision's `_make_divisible`: nearest multiple of `d`, never below 90 % of `v`.
pub fn make_divisible(v: f64, d: usize) -> usize {
    let df = d as f64;
    let mut n = (((v + df / 2.0) / df).floor() as usize * d).max(d);
    if (n as f64) < 0.9 * v {
        n += d;
    }
    n
}

/// The architectures `--arch` can build from `spec`.
pub fn arch_names(spec: &ArchSpec) -> Vec<String> {
    std::iter::once(CLASSIFIER.to_string())
        .chain(spec.graphs.keys().cloned())
        .collect()
}

/// Builds `arch` for a square input of `size` (`None`: the classifier's 224, detection 640).
pub fn build(
    spec: &ArchSpec,
    arch: &str,
    size: Option<usize>,
    weights: &mut Weights,
) -> Result<BuiltModel, DetectorError> {
    let graph = spec.graphs.get(arch);
    if arch != CLASSIFIER && graph.is_none() {
        return Err(DetectorError::Model(format!(
            "unknown architecture `{arch}` (known: {})",
            arch_names(spec).join(", ")
        )));
    }
    let size = size.unwrap_or(if graph.is_some() {
        640
    } else {
        spec.backbone.input
    });
    if size == 0 || (graph.is_some() && size % 32 != 0) {
        return Err(DetectorError::Model(format!(
            "{arch}: input size {size} must be a positive multiple of 32"
        )));
    }
    let input_shape = vec![1, 3, size, size];
    let mut b = GraphBuilder::new("images", &input_shape, weights);
    let layers = backbone(&mut b, spec, "images")?;
    let output = match graph {
        None => {
            let c = &spec.classifier;
            // 7x7 average pool at 224 = global average pool (also at other sizes).
            let p = b.global_avg_pool("classifier.pool", &layers[layers.len() - 1].1);
            let f = b.flatten("classifier.flatten", &p);
            let f = b.fully_connected("classifier.fc", &f, c.fc, BuildAct::HardSwish)?;
            b.fully_connected("classifier.logits", &f, c.classes, BuildAct::None)?
        }
        Some(g) => {
            let tap = |name: &str| {
                layers
                    .iter()
                    .find(|(n, _)| n == name)
                    .map(|(_, v)| v.clone())
                    .ok_or_else(|| DetectorError::Model(format!("{arch}: no layer `{name}`")))
            };
            let taps = [tap(&g.taps[0])?, tap(&g.taps[1])?, tap(&g.taps[2])?];
            let scale = Scale {
                width: g.width_multiple,
                depth: g.depth_multiple,
            };
            neck_and_head(
                &mut b,
                [&taps[0], &taps[1], &taps[2]],
                scale,
                g.classes,
                &g.anchors,
            )?
        }
    };
    let parts = b.param_counts().to_vec();
    let backbone_params = parts
        .iter()
        .filter(|(p, _)| p == "backbone")
        .map(|(_, n)| n)
        .sum();
    let total_params = parts.iter().map(|(_, n)| n).sum();
    let model = b.finish(arch, &[&output]);
    Ok(BuiltModel {
        model,
        input_shape,
        backbone_params,
        total_params,
        parts,
    })
}

/// The feature extractor; returns `(layer name, output value)` for `stem`, `m1`.., `head_conv`.
fn backbone(
    b: &mut GraphBuilder,
    spec: &ArchSpec,
    input: &str,
) -> Result<Vec<(String, String)>, DetectorError> {
    let bs = &spec.backbone;
    let mut layers = Vec::new();
    let stem = &bs.stem;
    let mut x = b.conv(
        "backbone.stem",
        input,
        stem.out,
        stem.kernel,
        stem.stride,
        1,
        BuildAct::HardSwish,
    )?;
    layers.push(("stem".to_string(), x.clone()));
    for (i, m) in bs.modules.iter().enumerate() {
        let name = format!("m{}", i + 1);
        x = inverted_residual(b, &format!("backbone.{name}"), &x, m, spec)?;
        layers.push((name, x.clone()));
    }
    x = b.conv(
        "backbone.head_conv",
        &x,
        bs.head_conv,
        1,
        1,
        1,
        BuildAct::HardSwish,
    )?;
    layers.push(("head_conv".to_string(), x));
    Ok(layers)
}

/// One reflection residual module (MobileNetV3 inverted residual with SE, h-swish).
fn inverted_residual(
    b: &mut GraphBuilder,
    name: &str,
    x: &str,
    m: &ModuleSpec,
    spec: &ArchSpec,
) -> Result<String, DetectorError> {
    let d = spec.backbone.channel_divisor;
    let cin = b.channels(x);
    let hidden = make_divisible(cin as f64 * m.expansion, d);
    let mut y = x.to_string();
    if hidden != cin {
        y = b.conv(
            &format!("{name}.expand"),
            &y,
            hidden,
            1,
            1,
            1,
            BuildAct::HardSwish,
        )?;
    }
    y = b.conv(
        &format!("{name}.dw"),
        &y,
        hidden,
        m.kernel,
        m.stride,
        hidden,
        BuildAct::HardSwish,
    )?;
    // Squeeze-and-excitation: pooled channel descriptor -> FC (as 1x1 conv) -> ReLU -> FC ->
    // h-sigmoid -> per-channel gate.
    let squeeze = make_divisible(hidden as f64 / spec.backbone.se_reduction as f64, d);
    let p = b.global_avg_pool(&format!("{name}.se.pool"), &y);
    let s = b.conv(
        &format!("{name}.se.fc1"),
        &p,
        squeeze,
        1,
        1,
        1,
        BuildAct::Relu,
    )?;
    let s = b.conv(
        &format!("{name}.se.fc2"),
        &s,
        hidden,
        1,
        1,
        1,
        BuildAct::HardSigmoid,
    )?;
    y = b.binary(&format!("{name}.se.scale"), "Mul", &y, &s);
    y = b.conv(
        &format!("{name}.project"),
        &y,
        m.out,
        1,
        1,
        1,
        BuildAct::None,
    )?;
    if m.stride == 1 && cin == m.out {
        y = b.binary(&format!("{name}.add"), "Add", x, &y);
    }
    Ok(y)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn make_divisible_as_torchvision() {
        // torchvision: _make_divisible(16 * 4.5) = 72, (24 * 3.7) = 88, (72 / 4) = 24.
        assert_eq!(make_divisible(72.0, 8), 72);
        assert_eq!(make_divisible(88.8, 8), 88);
        assert_eq!(make_divisible(18.0, 8), 24);
        assert_eq!(make_divisible(4.0, 8), 8);
        assert_eq!(make_divisible(10.0, 8), 16); // 8 < 0.9 * 10
    }
}
