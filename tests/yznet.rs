//! YZNet and the yznet-yolov5(-tiny) graphs built from `data/yznet.toml`: the planner ops they
//! add (Gemm, MatMul, GlobalAveragePool, HardSwish, HardSigmoid, channel-broadcast Mul) against
//! naive references, the whole classifier against a naive re-implementation of the module,
//! shapes and parameter counts, safetensors weights, spec errors and the CLI.

mod common;

use std::collections::HashMap;

use common::{assert_clean_failure, rpeod};
use rpeod::detector::arch_spec::ArchSpec;
use rpeod::detector::graph_builder::Weights;
use rpeod::detector::ir::{Bcast, Op};
use rpeod::detector::onnx::{
    AttributeProto, Dimension, GraphProto, ModelProto, NodeProto, OperatorSetIdProto, TensorProto,
    TensorShapeProto, TypeProto, TypeProtoTensor, ValueInfoProto,
};
use rpeod::detector::plan::Plan;
use rpeod::detector::tensor::from_proto;
use rpeod::detector::yznet::{self, make_divisible};
use rpeod::detector::{DetectorError, Engine, PlanOptions};

fn vi(name: &str, dims: &[i64]) -> ValueInfoProto {
    ValueInfoProto {
        name: Some(name.into()),
        r#type: Some(TypeProto {
            tensor_type: Some(TypeProtoTensor {
                elem_type: Some(1),
                shape: Some(TensorShapeProto {
                    dim: dims
                        .iter()
                        .map(|&d| Dimension {
                            dim_value: Some(d),
                            dim_param: None,
                        })
                        .collect(),
                }),
            }),
        }),
    }
}

fn f32_tensor(name: &str, dims: &[i64], v: &[f32]) -> TensorProto {
    TensorProto {
        dims: dims.to_vec(),
        data_type: Some(1),
        name: Some(name.into()),
        float_data: v.to_vec(),
        ..Default::default()
    }
}

fn attr(name: &str, i: Option<i64>, f: Option<f32>) -> AttributeProto {
    AttributeProto {
        name: Some(name.into()),
        i,
        f,
        r#type: Some(if i.is_some() { 2 } else { 1 }),
        ..Default::default()
    }
}

fn run_graph(
    nodes: Vec<NodeProto>,
    init: Vec<TensorProto>,
    x_dims: &[i64],
    x: &[f32],
) -> (Vec<f32>, Vec<usize>) {
    let m = ModelProto {
        ir_version: Some(8),
        producer_name: None,
        producer_version: None,
        graph: Some(GraphProto {
            node: nodes,
            name: Some("g".into()),
            initializer: init,
            input: vec![vi("x", x_dims)],
            output: vec![vi("y", &[])],
            value_info: vec![],
        }),
        opset_import: vec![OperatorSetIdProto {
            domain: Some(String::new()),
            version: Some(17),
        }],
    };
    let mut e = Engine::new(Plan::new(&m, &PlanOptions::default()).unwrap(), 2).unwrap();
    e.input_mut().copy_from_slice(x);
    e.run();
    let (y, s) = e.output(0).unwrap();
    (y.to_vec(), s.to_vec())
}

fn node(op: &str, inputs: &[&str], out: &str, attrs: Vec<AttributeProto>) -> NodeProto {
    NodeProto {
        input: inputs.iter().map(|s| s.to_string()).collect(),
        output: vec![out.into()],
        name: Some(format!("{op}_node")),
        op_type: Some(op.into()),
        attribute: attrs,
        domain: None,
    }
}

fn close(a: &[f32], b: &[f32], tol: f32) {
    assert_eq!(a.len(), b.len());
    for (i, (x, y)) in a.iter().zip(b).enumerate() {
        assert!(
            (x - y).abs() <= tol * y.abs().max(1.0),
            "at {i}: {x} vs {y}"
        );
    }
}

#[test]
fn gemm_and_matmul_match_naive() {
    let (m, k, n) = (3usize, 5usize, 4usize);
    let a: Vec<f32> = (0..m * k).map(|i| (i as f32 * 0.7).sin()).collect();
    let bw: Vec<f32> = (0..k * n).map(|i| (i as f32 * 0.3).cos()).collect();
    let c: Vec<f32> = (0..n).map(|i| i as f32 * 0.5 - 1.0).collect();
    let (alpha, beta) = (0.5f32, 2.0f32);
    // Gemm with transB = 0 (B is [k, n]) and with transB = 1 (B^T stored as [n, k]).
    let bt: Vec<f32> = (0..n * k).map(|i| bw[(i % k) * n + i / k]).collect();
    let mut want = vec![0.0f32; m * n];
    for r in 0..m {
        for j in 0..n {
            let s: f32 = (0..k).map(|q| a[r * k + q] * bw[q * n + j]).sum();
            want[r * n + j] = alpha * s + beta * c[j];
        }
    }
    for (trans_b, b) in [(0, &bw), (1, &bt)] {
        let dims: [i64; 2] = if trans_b == 0 {
            [k as i64, n as i64]
        } else {
            [n as i64, k as i64]
        };
        let (y, s) = run_graph(
            vec![node(
                "Gemm",
                &["x", "b", "c"],
                "y",
                vec![
                    attr("transB", Some(trans_b), None),
                    attr("alpha", None, Some(alpha)),
                    attr("beta", None, Some(beta)),
                ],
            )],
            vec![f32_tensor("b", &dims, b), f32_tensor("c", &[n as i64], &c)],
            &[m as i64, k as i64],
            &a,
        );
        assert_eq!(s, [m, n]);
        close(&y, &want, 1e-5);
    }
    // MatMul on [1, m, k] with a constant [k, n]: no alpha/beta/bias.
    let (y, s) = run_graph(
        vec![node("MatMul", &["x", "b"], "y", vec![])],
        vec![f32_tensor("b", &[k as i64, n as i64], &bw)],
        &[1, m as i64, k as i64],
        &a,
    );
    assert_eq!(s, [1, m, n]);
    let want: Vec<f32> = want
        .iter()
        .enumerate()
        .map(|(i, &v)| (v - beta * c[i % n]) / alpha)
        .collect();
    close(&y, &want, 1e-5);
}

#[test]
fn pooling_gates_and_hard_activations_match_naive() {
    // x -> GlobalAveragePool -> HardSigmoid(alpha 0.3, beta 0.4) -> Mul(x, gate) -> HardSwish.
    let (c, h, w) = (6usize, 5usize, 7usize);
    let x: Vec<f32> = (0..c * h * w)
        .map(|i| ((i * 37 % 53) as f32 - 26.0) * 0.3)
        .collect();
    let (y, s) = run_graph(
        vec![
            node("GlobalAveragePool", &["x"], "p", vec![]),
            node(
                "HardSigmoid",
                &["p"],
                "g",
                vec![
                    attr("alpha", None, Some(0.3)),
                    attr("beta", None, Some(0.4)),
                ],
            ),
            node("Mul", &["x", "g"], "m", vec![]),
            node("HardSwish", &["m"], "y", vec![]),
        ],
        vec![],
        &[1, c as i64, h as i64, w as i64],
        &x,
    );
    assert_eq!(s, [1, c, h, w]);
    let mut want = vec![0.0f32; x.len()];
    for ch in 0..c {
        let plane = &x[ch * h * w..(ch + 1) * h * w];
        let mean = plane.iter().sum::<f32>() / (h * w) as f32;
        let g = (0.3 * mean + 0.4).clamp(0.0, 1.0);
        for (i, &v) in plane.iter().enumerate() {
            let m = v * g;
            want[ch * h * w + i] = m * (m + 3.0).clamp(0.0, 6.0) / 6.0;
        }
    }
    close(&y, &want, 1e-5);
}

// ---- a naive YZNet, straight from the initializers ----------------------------------------

struct Naive {
    w: HashMap<String, Vec<f32>>,
}

/// `[c, h, w]` feature map.
#[derive(Clone)]
struct Map {
    c: usize,
    h: usize,
    w: usize,
    v: Vec<f32>,
}

fn hswish(x: f32) -> f32 {
    x * (x + 3.0).clamp(0.0, 6.0) / 6.0
}

impl Naive {
    fn new(m: &ModelProto) -> Naive {
        let w = m
            .graph
            .as_ref()
            .unwrap()
            .initializer
            .iter()
            .map(|t| {
                let n = t.name.clone().unwrap();
                let c = from_proto(t, &n).unwrap();
                (n, c.to_f32())
            })
            .collect();
        Naive { w }
    }

    /// "Same"-padded convolution with `groups` groups; weights `{name}.weight`, `{name}.bias`.
    fn conv(&self, name: &str, x: &Map, cout: usize, k: usize, s: usize, groups: usize) -> Map {
        let wt = &self.w[&format!("{name}.weight")];
        let b = &self.w[&format!("{name}.bias")];
        let p = k / 2;
        let (oh, ow) = ((x.h + 2 * p - k) / s + 1, (x.w + 2 * p - k) / s + 1);
        let (cig, cog) = (x.c / groups, cout / groups);
        let mut v = vec![0.0; cout * oh * ow];
        for co in 0..cout {
            let g = co / cog;
            for oy in 0..oh {
                for ox in 0..ow {
                    let mut acc = b[co] as f64;
                    for ci in 0..cig {
                        for ky in 0..k {
                            for kx in 0..k {
                                let iy = (oy * s + ky) as isize - p as isize;
                                let ix = (ox * s + kx) as isize - p as isize;
                                if iy < 0 || ix < 0 || iy >= x.h as isize || ix >= x.w as isize {
                                    continue;
                                }
                                let xv =
                                    x.v[((g * cig + ci) * x.h + iy as usize) * x.w + ix as usize];
                                acc += (xv * wt[((co * cig + ci) * k + ky) * k + kx]) as f64;
                            }
                        }
                    }
                    v[(co * oh + oy) * ow + ox] = acc as f32;
                }
            }
        }
        Map {
            c: cout,
            h: oh,
            w: ow,
            v,
        }
    }

    fn map(mut x: Map, f: impl Fn(f32) -> f32) -> Map {
        x.v.iter_mut().for_each(|v| *v = f(*v));
        x
    }

    fn pool(x: &Map) -> Vec<f32> {
        x.v.chunks(x.h * x.w)
            .map(|p| p.iter().map(|&v| v as f64).sum::<f64>() as f32 / (x.h * x.w) as f32)
            .collect()
    }

    fn fc(&self, name: &str, x: &[f32], cout: usize) -> Vec<f32> {
        let wt = &self.w[&format!("{name}.weight")];
        let b = &self.w[&format!("{name}.bias")];
        (0..cout)
            .map(|o| {
                b[o] + x
                    .iter()
                    .enumerate()
                    .map(|(i, &v)| v * wt[o * x.len() + i])
                    .sum::<f32>()
            })
            .collect()
    }

    fn classifier(&self, spec: &ArchSpec, x: Map) -> Vec<f32> {
        let bs = &spec.backbone;
        let mut x = Naive::map(
            self.conv(
                "backbone.stem",
                &x,
                bs.stem.out,
                bs.stem.kernel,
                bs.stem.stride,
                1,
            ),
            hswish,
        );
        for (i, m) in bs.modules.iter().enumerate() {
            let name = format!("backbone.m{}", i + 1);
            let hidden = make_divisible(x.c as f64 * m.expansion, 8);
            let mut y = x.clone();
            if hidden != x.c {
                y = Naive::map(
                    self.conv(&format!("{name}.expand"), &y, hidden, 1, 1, 1),
                    hswish,
                );
            }
            y = Naive::map(
                self.conv(
                    &format!("{name}.dw"),
                    &y,
                    hidden,
                    m.kernel,
                    m.stride,
                    hidden,
                ),
                hswish,
            );
            let squeeze = make_divisible(hidden as f64 / 4.0, 8);
            let s = self.fc(&format!("{name}.se.fc1"), &Naive::pool(&y), squeeze);
            let s: Vec<f32> = s.iter().map(|v| v.max(0.0)).collect();
            let s = self.fc(&format!("{name}.se.fc2"), &s, hidden);
            let hw = y.h * y.w;
            for (c, g) in s.iter().enumerate() {
                let g = (g / 6.0 + 0.5).clamp(0.0, 1.0);
                y.v[c * hw..(c + 1) * hw].iter_mut().for_each(|v| *v *= g);
            }
            y = self.conv(&format!("{name}.project"), &y, m.out, 1, 1, 1);
            if m.stride == 1 && x.c == m.out {
                y.v.iter_mut().zip(&x.v).for_each(|(a, b)| *a += b);
            }
            x = y;
        }
        let x = Naive::map(
            self.conv("backbone.head_conv", &x, bs.head_conv, 1, 1, 1),
            hswish,
        );
        let f: Vec<f32> = self
            .fc("classifier.fc", &Naive::pool(&x), spec.classifier.fc)
            .into_iter()
            .map(hswish)
            .collect();
        self.fc("classifier.logits", &f, spec.classifier.classes)
    }
}

#[test]
fn classifier_matches_naive_yznet() {
    let spec = ArchSpec::builtin();
    let size = 64;
    let built = yznet::build(&spec, "yznet", Some(size), &mut Weights::random(7)).unwrap();
    let plan = Plan::new(&built.model, &PlanOptions::default()).unwrap();
    // The SE gate is the cheap per-channel broadcast, and every conv activation is fused.
    assert!(plan.steps.iter().any(|s| matches!(
        s.op,
        Op::Binary {
            bcast: Bcast::RepeatB(_),
            ..
        }
    )));
    let kinds: Vec<String> = plan.steps.iter().map(|s| s.op.kind()).collect();
    assert!(kinds.iter().any(|k| k == "Conv+hardsigmoid"), "{kinds:?}");
    assert!(!kinds.iter().any(|k| k == "hardswish"), "{kinds:?}");
    let x: Vec<f32> = (0..3 * size * size)
        .map(|i| ((i * 7919) % 256) as f32 / 255.0)
        .collect();
    let want = Naive::new(&built.model).classifier(
        &spec,
        Map {
            c: 3,
            h: size,
            w: size,
            v: x.clone(),
        },
    );
    for threads in [1, 2] {
        let mut e = Engine::new(plan.clone(), threads).unwrap();
        e.input_mut().copy_from_slice(&x);
        e.run();
        let (y, s) = e.output(0).unwrap();
        assert_eq!(s, [1, 20]);
        let scale = want.iter().fold(0.0f32, |m, v| m.max(v.abs()));
        assert!(scale > 1e-3, "degenerate logits {want:?}");
        let err = y
            .iter()
            .zip(&want)
            .fold(0.0f32, |m, (a, b)| m.max((a - b).abs()));
        assert!(
            err <= 1e-4 * scale,
            "max error {err} (scale {scale}), {threads} threads"
        );
    }
}

/// Parameters of YZNet from the table alone (conv weights + biases, BN folded).
fn expected_backbone_params(spec: &ArchSpec) -> usize {
    let conv = |cin: usize, cout: usize, k: usize, groups: usize| cout * (cin / groups * k * k + 1);
    let bs = &spec.backbone;
    let mut n = conv(3, bs.stem.out, bs.stem.kernel, 1);
    let mut c = bs.stem.out;
    for m in &bs.modules {
        let hidden = make_divisible(c as f64 * m.expansion, 8);
        let sq = make_divisible(hidden as f64 / 4.0, 8);
        if hidden != c {
            n += conv(c, hidden, 1, 1);
        }
        n += conv(hidden, hidden, m.kernel, hidden);
        n += conv(hidden, sq, 1, 1) + conv(sq, hidden, 1, 1);
        n += conv(hidden, m.out, 1, 1);
        c = m.out;
    }
    n + conv(c, bs.head_conv, 1, 1)
}

#[test]
fn shapes_and_parameter_counts() {
    let spec = ArchSpec::builtin();
    let built = yznet::build(&spec, "yznet", None, &mut Weights::random(0)).unwrap();
    assert_eq!(built.input_shape, [1, 3, 224, 224]);
    assert_eq!(built.backbone_params, expected_backbone_params(&spec));
    let head = 600 * 1200 + 1200 + 1200 * 20 + 20;
    assert_eq!(built.total_params, built.backbone_params + head);
    let plan = Plan::new(&built.model, &PlanOptions::default()).unwrap();
    // The depthwise conv of each module halves the map where the table says.
    let sizes: Vec<usize> = (1..=11)
        .map(|i| {
            let s = plan
                .steps
                .iter()
                .find(|s| s.name == format!("backbone.m{i}.dw"))
                .unwrap();
            plan.values[s.outputs[0]].shape[2]
        })
        .collect();
    assert_eq!(sizes, [56, 28, 28, 28, 14, 14, 14, 14, 14, 7, 7]);

    // Detection graphs: same backbone, YOLOv5s / YOLOv5n necks, 3 scales of 3 anchors.
    let mut totals = Vec::new();
    for arch in ["yznet-yolov5", "yznet-yolov5-tiny"] {
        let b = yznet::build(&spec, arch, Some(128), &mut Weights::random(0)).unwrap();
        assert_eq!(b.backbone_params, expected_backbone_params(&spec), "{arch}");
        let plan = Plan::new(&b.model, &PlanOptions::default()).unwrap();
        let out = &plan.values[plan.outputs[0].1].shape;
        assert_eq!(out, &[1, 3 * (16 * 16 + 8 * 8 + 4 * 4), 85], "{arch}");
        totals.push(b.total_params);
    }
    assert!(
        totals[0] > 2 * totals[1] - built.backbone_params,
        "{totals:?}"
    );
}

#[test]
fn detection_graph_runs_and_decodes() {
    let spec = ArchSpec::builtin();
    let b = yznet::build(
        &spec,
        "yznet-yolov5-tiny",
        Some(64),
        &mut Weights::random(3),
    )
    .unwrap();
    let plan = Plan::new(&b.model, &PlanOptions::default()).unwrap();
    let mut outs = Vec::new();
    for threads in [1, 2] {
        let mut e = Engine::new(plan.clone(), threads).unwrap();
        for (i, v) in e.input_mut().iter_mut().enumerate() {
            *v = ((i * 31) % 255) as f32 / 255.0;
        }
        e.run();
        let (y, s) = e.output(0).unwrap();
        assert_eq!(s, [1, 3 * (64 + 16 + 4), 85]);
        assert!(y.iter().all(|v| v.is_finite()));
        // Decoded boxes: centres within a cell of the image, scores in [0, 1].
        for row in y.chunks(85) {
            assert!(row[0] > -40.0 && row[0] < 104.0 && row[1] > -40.0 && row[1] < 104.0);
            assert!(row[2] >= 0.0 && row[3] >= 0.0);
            assert!(row[4..].iter().all(|&p| (0.0..=1.0).contains(&p)));
        }
        outs.push(y.to_vec());
    }
    close(&outs[0], &outs[1], 1e-5);
}

#[test]
fn safetensors_weights_load_and_are_checked() {
    let spec = ArchSpec::builtin();
    let built = yznet::build(&spec, "yznet", Some(32), &mut Weights::random(11)).unwrap();
    // The parameters (not the graph's constants) as a safetensors file.
    let params: Vec<(String, Vec<usize>, Vec<u8>)> = built
        .model
        .graph
        .as_ref()
        .unwrap()
        .initializer
        .iter()
        .filter(|t| {
            let n = t.name.as_deref().unwrap_or("");
            n.ends_with(".weight") || n.ends_with(".bias")
        })
        .map(|t| {
            let c = from_proto(t, "").unwrap();
            let bytes = c.to_f32().iter().flat_map(|v| v.to_le_bytes()).collect();
            (t.name.clone().unwrap(), c.shape, bytes)
        })
        .collect();
    let write = |items: &[(String, Vec<usize>, Vec<u8>)]| -> tempfile::TempPath {
        let views: Vec<(String, safetensors::tensor::TensorView)> = items
            .iter()
            .map(|(n, s, b)| {
                (
                    n.clone(),
                    safetensors::tensor::TensorView::new(safetensors::Dtype::F32, s.clone(), b)
                        .unwrap(),
                )
            })
            .collect();
        let bytes = safetensors::tensor::serialize(views, None).unwrap();
        let f = tempfile::NamedTempFile::new().unwrap();
        std::fs::write(f.path(), bytes).unwrap();
        f.into_temp_path()
    };
    let run = |m: &ModelProto| -> Vec<f32> {
        let mut e = Engine::new(Plan::new(m, &PlanOptions::default()).unwrap(), 1).unwrap();
        for (i, v) in e.input_mut().iter_mut().enumerate() {
            *v = (i % 7) as f32 * 0.1;
        }
        e.run();
        e.output(0).unwrap().0.to_vec()
    };
    let file = write(&params);
    let mut w = Weights::from_safetensors(&file).unwrap();
    let loaded = yznet::build(&spec, "yznet", Some(32), &mut w).unwrap();
    w.check_all_used().unwrap();
    assert_eq!(run(&loaded.model), run(&built.model));

    // A missing tensor, a wrong shape, an extra tensor, not a file of tensors: named errors.
    let missing = write(&params[1..]);
    let err = yznet::build(
        &spec,
        "yznet",
        Some(32),
        &mut Weights::from_safetensors(&missing).unwrap(),
    )
    .err()
    .unwrap();
    assert!(matches!(err, DetectorError::Weights { .. }), "{err}");
    assert!(err.to_string().contains(&params[0].0), "{err}");
    let mut bad = params.clone();
    bad[0].1 = vec![bad[0].1.iter().product()];
    let err = yznet::build(
        &spec,
        "yznet",
        Some(32),
        &mut Weights::from_safetensors(&write(&bad)).unwrap(),
    )
    .err()
    .unwrap();
    assert!(err.to_string().contains("has shape"), "{err}");
    let mut extra = params.clone();
    extra.push(("stale.weight".into(), vec![1], vec![0; 4]));
    let mut w = Weights::from_safetensors(&write(&extra)).unwrap();
    yznet::build(&spec, "yznet", Some(32), &mut w).unwrap();
    let err = w.check_all_used().err().unwrap();
    assert!(err.to_string().contains("stale.weight"), "{err}");
    let junk = tempfile::NamedTempFile::new().unwrap();
    std::fs::write(junk.path(), b"not safetensors at all").unwrap();
    assert!(Weights::from_safetensors(junk.path()).is_err());
}

#[test]
fn bad_specs_are_named_errors() {
    let good = rpeod::detector::arch_spec::DEFAULT_SPEC;
    for (edit, needle) in [
        (
            good.replace("head_conv = 600", "head_conv = 600\nwidth = 2"),
            "width",
        ),
        (
            good.replace("taps = [\"m4\", \"m9\"", "taps = [\"m5\", \"m9\""),
            "stride 16, expected 8",
        ),
        (
            good.replace("taps = [\"m4\", \"m9\"", "taps = [\"m44\", \"m9\""),
            "m44",
        ),
        (
            good.replace("kernel = 5, expansion = 5.0", "kernel = 4, expansion = 5.0"),
            "m5",
        ),
        (
            good.replace("out = 16, kernel = 3", "out = -16, kernel = 3"),
            "stem",
        ),
    ] {
        let err = ArchSpec::parse(&edit, "edited.toml").err().unwrap();
        assert!(matches!(err, DetectorError::Spec { .. }), "{err}");
        let msg = err.to_string();
        assert!(msg.contains("edited.toml") && msg.contains(needle), "{msg}");
    }
    let err = yznet::build(
        &ArchSpec::builtin(),
        "resnet",
        None,
        &mut Weights::random(0),
    )
    .err()
    .unwrap();
    assert!(err.to_string().contains("yznet-yolov5-tiny"), "{err}");
}

#[test]
fn model_info_and_bench_cli() {
    let o = rpeod(&["model-info", "--arch", "yznet", "--json"]);
    let v = common::json(&o);
    let spec = ArchSpec::builtin();
    assert_eq!(v["backbone_parameters"], expected_backbone_params(&spec));
    assert_eq!(v["outputs"][0]["shape"], serde_json::json!([1, 20]));
    let o = rpeod(&["model-info", "--arch", "yznet-yolov5-tiny", "--size", "320"]);
    let text = common::stdout(&o);
    assert!(text.contains("backbone"), "{text}");
    assert!(text.contains("[1, 6300, 85]"), "{text}");
    let o = rpeod(&[
        "detect-bench",
        "--arch",
        "yznet-yolov5-tiny",
        "--size",
        "64",
        "--iters",
        "2",
        "--threads",
        "1",
        "--json",
    ]);
    let v = common::json(&o);
    assert_eq!(v["model"], "yznet-yolov5-tiny");
    assert!(v["ms_median"].as_f64().unwrap() > 0.0);
    let o = rpeod(&["model-info", "--arch", "nope"]);
    assert_clean_failure(&o, &["unknown architecture `nope`", "yznet-yolov5"]);
    let o = rpeod(&[
        "detect-bench",
        "--arch",
        "yznet",
        "--weights",
        "/nonexistent.safetensors",
    ]);
    assert_clean_failure(&o, &["/nonexistent.safetensors"]);
}
