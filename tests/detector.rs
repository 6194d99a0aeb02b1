//! The detector: parity with onnxruntime on the real YOLOv5n, detections on real photos, clean
//! errors on bad models and images, and the planner on tiny hand-built ONNX graphs.

mod common;

use std::path::{Path, PathBuf};

use common::{assert_clean_failure, rpeod, shared, stderr, stdout};
use prost::Message;
use rpeod::detector::ir::Op;
use rpeod::detector::onnx::{
    AttributeProto, Dimension, GraphProto, ModelProto, NodeProto, OperatorSetIdProto, TensorProto,
    TensorShapeProto, TypeProto, TypeProtoTensor, ValueInfoProto, decode_model,
};
use rpeod::detector::plan::Plan;
use rpeod::detector::{Detector, DetectorError, DetectorOptions, Engine, PlanOptions};

/// The first golden row against onnxruntime: box columns in pixels, score columns absolute.
/// Measured with the AVX-512 micro-kernel: 2.9e-6 px and 6.0e-8; the margins leave room for the
/// `gemm` crate's AVX2 path (another summation order) on CPUs without AVX-512.
const BOX_TOL_PX: f64 = 1e-3;
const SCORE_TOL: f64 = 1e-4;

fn model() -> Option<PathBuf> {
    shared("models/yolov5n/yolov5n.onnx")
}

fn reference() -> Option<serde_json::Value> {
    let p = shared("models/yolov5n/reference.json")?;
    Some(serde_json::from_str(&std::fs::read_to_string(p).unwrap()).unwrap())
}

#[test]
fn golden_output_matches_onnxruntime() {
    let (Some(m), Some(r)) = (model(), reference()) else {
        return;
    };
    let mut e = Engine::from_file(&m, &PlanOptions::default(), 0).unwrap();
    assert_eq!(e.input_shape(), &[1, 3, 640, 640]);
    for (i, x) in e.input_mut().iter_mut().enumerate() {
        *x = ((i as u64 * 7919) % 256) as f32 / 255.0;
    }
    // Twice: the second run reuses every buffer and must give the same numbers.
    e.run();
    let once: Vec<f32> = e.output(0).unwrap().0[..1000].to_vec();
    e.run();
    let (out, shape) = e.output(0).unwrap();
    assert_eq!(shape, &[1, 25200, 85]);
    assert_eq!(&out[..1000], &once[..]);
    let first: Vec<f64> = r["golden_output0_first12"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap())
        .collect();
    // Box columns are pixels (up to 640), scores 0..1: each part against its own absolute
    // tolerance, so a score error cannot hide behind the box scale.
    let got: Vec<f64> = out[..first.len()].iter().map(|&v| v as f64).collect();
    let (box_err, score_err) = common::box_score_errors(&first, &got, 85);
    let sum: f64 = out.iter().map(|&v| v as f64).sum();
    let abs_sum: f64 = out.iter().map(|&v| (v as f64).abs()).sum();
    let want_sum = r["golden_output0_sum"].as_f64().unwrap();
    let want_abs = r["golden_output0_abs_sum"].as_f64().unwrap();
    eprintln!(
        "golden: max abs error boxes {box_err:.3e} px, scores {score_err:.3e}, sum {sum} vs \
         {want_sum}, abs_sum {abs_sum} vs {want_abs}"
    );
    assert!(box_err <= BOX_TOL_PX, "first-row box error {box_err} px");
    assert!(score_err <= SCORE_TOL, "first-row score error {score_err}");
    assert!(common::rel(sum, want_sum) < 1e-5, "sum {sum} vs {want_sum}");
    assert!(
        common::rel(abs_sum, want_abs) < 1e-5,
        "abs_sum {abs_sum} vs {want_abs}"
    );
    // The planner folded the Resize-size chains and fused every Conv + SiLU.
    let st = &e.plan().stats;
    assert!(st.fused_activations >= 57, "{st:?}");
    assert!(
        !e.plan().steps.iter().any(|s| s.name.contains("Shape")),
        "Shape chains must fold"
    );
    assert_eq!(st.parameters, 1_867_405);
}

#[test]
fn astronaut_is_a_person() {
    let (Some(m), Some(img)) = (model(), shared("data/images/astronaut.png")) else {
        return;
    };
    let mut det = Detector::from_file(&m, DetectorOptions::default()).unwrap();
    let photo = rpeod::detector::yolo::load_image(&img).unwrap();
    let dets = det.detect(&photo).unwrap();
    let person = dets
        .iter()
        .find(|d| d.class == 0)
        .expect("a person in astronaut.png");
    // Eileen Collins fills most of the 512x512 frame.
    assert!(
        person.x2 - person.x1 > 250.0 && person.y2 - person.y1 > 350.0,
        "{person:?}"
    );
    assert!(person.x1 >= 0.0 && person.y2 <= 512.0);
    // Deterministic: the same image twice gives the same boxes.
    assert_eq!(det.detect(&photo).unwrap(), dets);
}

#[test]
fn detect_cli_json_and_annotated_output() {
    let (Some(m), Some(dir)) = (model(), shared("data/images")) else {
        return;
    };
    let out = tempfile::tempdir().unwrap();
    let cat = dir.join("chelsea.png");
    let o = rpeod(&[
        "detect",
        "--model",
        m.to_str().unwrap(),
        "--json",
        "--out",
        out.path().to_str().unwrap(),
        cat.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let lines: Vec<serde_json::Value> = stdout(&o)
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(lines.len(), 1);
    assert!(lines[0]["image"].as_str().unwrap().ends_with("chelsea.png"));
    let dets = lines[0]["detections"].as_array().unwrap();
    // COCO class 15 is "cat".
    assert!(dets.iter().any(|d| d[5].as_f64() == Some(15.0)), "{dets:?}");
    assert!(dets.iter().all(|d| d.as_array().unwrap().len() == 6));
    assert!(out.path().join("chelsea.png").is_file());
}

#[test]
fn bench_and_model_info_cli() {
    let Some(m) = model() else { return };
    let o = rpeod(&["model-info", "--model", m.to_str().unwrap(), "--json"]);
    let v = common::json(&o);
    assert_eq!(v["parameters"], 1_867_405);
    assert_eq!(v["outputs"][0]["shape"], serde_json::json!([1, 25200, 85]));
    assert!(v["layers"].as_array().unwrap().len() > 60);
    let o = rpeod(&[
        "detect-bench",
        "--model",
        m.to_str().unwrap(),
        "--iters",
        "2",
        "--threads",
        "1",
        "--json",
    ]);
    let v = common::json(&o);
    assert!(v["ms_median"].as_f64().unwrap() > 0.0);
    assert!(v["ms_p95"].as_f64().unwrap() >= v["ms_median"].as_f64().unwrap());
    // `--backend gpu` is tested in tests/detector_gpu.rs (YOLOv5n takes seconds per run on
    // lavapipe).
}

#[test]
fn truncated_and_garbage_models_fail_cleanly() {
    let Some(m) = model() else { return };
    let bytes = std::fs::read(&m).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let cut = dir.path().join("cut.onnx");
    std::fs::write(&cut, &bytes[..bytes.len() / 3]).unwrap();
    let err = Engine::from_file(&cut, &PlanOptions::default(), 1)
        .err()
        .unwrap();
    assert!(err.to_string().contains("cut.onnx"), "{err}");
    let img = shared("data/images/astronaut.png").unwrap();
    let o = rpeod(&[
        "detect",
        "--model",
        cut.to_str().unwrap(),
        img.to_str().unwrap(),
    ]);
    assert_clean_failure(&o, &["cut.onnx"]);
    let junk = dir.path().join("junk.onnx");
    std::fs::write(&junk, b"this is not a protobuf at all").unwrap();
    let o = rpeod(&["model-info", "--model", junk.to_str().unwrap()]);
    assert_clean_failure(&o, &["junk.onnx"]);
    let o = rpeod(&["model-info", "--model", "/nonexistent/model.onnx"]);
    assert_clean_failure(&o, &["/nonexistent/model.onnx"]);
    assert!(decode_model(&[], "empty").is_err());
}

#[test]
fn bad_and_unusual_images() {
    let Some(m) = model() else { return };
    let dir = tempfile::tempdir().unwrap();
    let corrupt = dir.path().join("corrupt.png");
    std::fs::write(&corrupt, b"\x89PNG\r\n\x1a\nnot really").unwrap();
    let o = rpeod(&[
        "detect",
        "--model",
        m.to_str().unwrap(),
        corrupt.to_str().unwrap(),
    ]);
    assert_clean_failure(&o, &["corrupt.png"]);
    // Grey and 16-bit RGB images are converted to 8-bit RGB and detected on.
    let grey = dir.path().join("grey.png");
    image::GrayImage::from_fn(300, 200, |x, y| image::Luma([((x * 3 + y) % 256) as u8]))
        .save(&grey)
        .unwrap();
    let deep = dir.path().join("deep.png");
    image::ImageBuffer::<image::Rgb<u16>, Vec<u16>>::from_fn(120, 90, |x, y| {
        image::Rgb([(x * 500) as u16, (y * 700) as u16, 30000])
    })
    .save(&deep)
    .unwrap();
    let o = rpeod(&[
        "detect",
        "--model",
        m.to_str().unwrap(),
        "--json",
        grey.to_str().unwrap(),
        deep.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(stdout(&o).lines().count(), 2);
    // `--backend gpu` (and its error without an adapter): tests/detector_gpu.rs.
    let o = rpeod(&[
        "detect",
        "--model",
        m.to_str().unwrap(),
        "/nonexistent/x.jpg",
    ]);
    assert_clean_failure(&o, &["/nonexistent/x.jpg"]);
}

// ---- tiny hand-built graphs -------------------------------------------------------------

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

fn node(
    name: &str,
    op: &str,
    inputs: &[&str],
    outputs: &[&str],
    attrs: Vec<AttributeProto>,
) -> NodeProto {
    NodeProto {
        input: inputs.iter().map(|s| s.to_string()).collect(),
        output: outputs.iter().map(|s| s.to_string()).collect(),
        name: Some(name.into()),
        op_type: Some(op.into()),
        attribute: attrs,
        domain: None,
    }
}

fn ints(name: &str, v: &[i64]) -> AttributeProto {
    AttributeProto {
        name: Some(name.into()),
        ints: v.to_vec(),
        r#type: Some(7),
        ..Default::default()
    }
}

fn f32_tensor(name: &str, dims: &[i64], v: &[f32]) -> TensorProto {
    TensorProto {
        dims: dims.to_vec(),
        data_type: Some(1),
        name: Some(name.into()),
        raw_data: Some(v.iter().flat_map(|x| x.to_le_bytes()).collect()),
        ..Default::default()
    }
}

fn i64_tensor(name: &str, v: &[i64]) -> TensorProto {
    TensorProto {
        dims: vec![v.len() as i64],
        data_type: Some(7),
        name: Some(name.into()),
        int64_data: v.to_vec(),
        ..Default::default()
    }
}

fn model_of(
    nodes: Vec<NodeProto>,
    init: Vec<TensorProto>,
    input: ValueInfoProto,
    outputs: &[&str],
) -> ModelProto {
    ModelProto {
        ir_version: Some(7),
        producer_name: Some("rpeod-test".into()),
        producer_version: None,
        graph: Some(GraphProto {
            node: nodes,
            name: Some("g".into()),
            initializer: init,
            input: vec![input],
            output: outputs.iter().map(|o| vi(o, &[])).collect(),
            value_info: vec![],
        }),
        opset_import: vec![OperatorSetIdProto {
            domain: Some(String::new()),
            version: Some(12),
        }],
    }
}

fn write(dir: &Path, name: &str, m: &ModelProto) -> PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, m.encode_to_vec()).unwrap();
    p
}

#[test]
fn unsupported_op_is_named() {
    let m = model_of(
        vec![
            node("first", "Relu", &["x"], &["a"], vec![]),
            node("the_culprit", "LSTM", &["a"], &["y"], vec![]),
        ],
        vec![],
        vi("x", &[1, 3, 4, 4]),
        &["y"],
    );
    let bytes = m.encode_to_vec();
    let err = Plan::new(
        &decode_model(&bytes, "mem").unwrap(),
        &PlanOptions::default(),
    )
    .err()
    .unwrap();
    assert!(matches!(err, DetectorError::UnsupportedOp { .. }), "{err}");
    assert!(err.to_string().contains("the_culprit (LSTM)"), "{err}");
    let dir = tempfile::tempdir().unwrap();
    let p = write(dir.path(), "lstm.onnx", &m);
    let o = rpeod(&["model-info", "--model", p.to_str().unwrap()]);
    assert_clean_failure(&o, &["the_culprit (LSTM)", "unsupported"]);
}

#[test]
fn conv_silu_fuses_and_shape_chain_folds() {
    // x[1,2,4,4] -> Conv 3x3 pad 1 (2->3) -> Sigmoid, Mul (SiLU) -> Resize to the size computed
    // from Shape/Slice/Cast/Concat (x2) -> Reshape to [1, 3, -1] -> y.
    let w: Vec<f32> = (0..3 * 2 * 9)
        .map(|i| ((i % 7) as f32 - 3.0) * 0.1)
        .collect();
    let b = [0.1f32, -0.2, 0.3];
    let nodes = vec![
        node(
            "conv",
            "Conv",
            &["x", "w", "b"],
            &["c"],
            vec![ints("pads", &[1, 1, 1, 1]), ints("kernel_shape", &[3, 3])],
        ),
        node("sig", "Sigmoid", &["c"], &["s"], vec![]),
        node("mul", "Mul", &["c", "s"], &["m"], vec![]),
        node("shape", "Shape", &["m"], &["sh"], vec![]),
        node("slice", "Slice", &["sh", "st", "en"], &["hw"], vec![]),
        node(
            "cast",
            "Cast",
            &["hw"],
            &["hwf"],
            vec![AttributeProto {
                name: Some("to".into()),
                i: Some(1),
                r#type: Some(2),
                ..Default::default()
            }],
        ),
        node("twice", "Mul", &["hwf", "two"], &["hw2f"], vec![]),
        node("floor", "Floor", &["hw2f"], &["hw2fl"], vec![]),
        node(
            "cast2",
            "Cast",
            &["hw2fl"],
            &["hw2"],
            vec![AttributeProto {
                name: Some("to".into()),
                i: Some(7),
                r#type: Some(2),
                ..Default::default()
            }],
        ),
        node("nc", "Slice", &["sh", "zero", "st"], &["ncs"], vec![]),
        node(
            "cat",
            "Concat",
            &["ncs", "hw2"],
            &["size"],
            vec![AttributeProto {
                name: Some("axis".into()),
                i: Some(0),
                r#type: Some(2),
                ..Default::default()
            }],
        ),
        node(
            "resize",
            "Resize",
            &["m", "", "", "size"],
            &["r"],
            vec![
                AttributeProto {
                    name: Some("mode".into()),
                    s: Some(b"nearest".to_vec()),
                    r#type: Some(3),
                    ..Default::default()
                },
                AttributeProto {
                    name: Some("coordinate_transformation_mode".into()),
                    s: Some(b"asymmetric".to_vec()),
                    r#type: Some(3),
                    ..Default::default()
                },
                AttributeProto {
                    name: Some("nearest_mode".into()),
                    s: Some(b"floor".to_vec()),
                    r#type: Some(3),
                    ..Default::default()
                },
            ],
        ),
        node("reshape", "Reshape", &["r", "target"], &["y"], vec![]),
    ];
    let init = vec![
        f32_tensor("w", &[3, 2, 3, 3], &w),
        f32_tensor("b", &[3], &b),
        i64_tensor("st", &[2]),
        i64_tensor("en", &[4]),
        i64_tensor("zero", &[0]),
        f32_tensor("two", &[1], &[2.0]),
        i64_tensor("target", &[1, 3, -1]),
    ];
    let m = model_of(nodes, init, vi("x", &[1, 2, 4, 4]), &["y"]);
    let plan = Plan::new(&m, &PlanOptions::default()).unwrap();
    let kinds: Vec<String> = plan.steps.iter().map(|s| s.op.kind()).collect();
    assert_eq!(kinds, ["Conv+silu", "Resize", "Copy"], "{kinds:?}");
    assert!(matches!(plan.steps[0].op, Op::Conv(_)));
    let mut e = Engine::new(plan, 1).unwrap();
    let x: Vec<f32> = (0..32).map(|i| (i as f32 * 0.37).sin()).collect();
    e.input_mut().copy_from_slice(&x);
    e.run();
    let (y, shape) = e.output(0).unwrap();
    assert_eq!(shape, &[1, 3, 64]);
    // Reference: direct convolution + SiLU, then nearest x2.
    for co in 0..3 {
        for oy in 0..8 {
            for ox in 0..8 {
                let (cy, cx) = (oy / 2, ox / 2);
                let mut s = b[co];
                for ci in 0..2 {
                    for ky in 0..3 {
                        for kx in 0..3 {
                            let (iy, ix) = (cy as isize + ky - 1, cx as isize + kx - 1);
                            if (0..4).contains(&iy) && (0..4).contains(&ix) {
                                s += x[ci * 16 + iy as usize * 4 + ix as usize]
                                    * w[((co * 2 + ci) * 3 + ky as usize) * 3 + kx as usize];
                            }
                        }
                    }
                }
                let want = s / (1.0 + (-s).exp());
                let got = y[co * 64 + oy * 8 + ox];
                assert!(
                    (got - want).abs() < 1e-5,
                    "({co},{oy},{ox}): {got} vs {want}"
                );
            }
        }
    }
}

#[test]
fn shape_errors_name_the_node() {
    let m = model_of(
        vec![node("bad_add", "Add", &["x", "k"], &["y"], vec![])],
        vec![f32_tensor("k", &[3], &[1.0, 2.0, 3.0])],
        vi("x", &[1, 2, 4, 4]),
        &["y"],
    );
    let err = Plan::new(&m, &PlanOptions::default()).err().unwrap();
    assert!(err.to_string().contains("bad_add (Add)"), "{err}");
    assert!(err.to_string().contains("broadcast"), "{err}");
}

#[test]
fn every_truncation_fails_cleanly() {
    // Cut points across the whole file: headers, initializers, the node list. Each either fails
    // to decode or plans into a clear error (or, for a complete prefix, a valid plan); no panic.
    let Some(m) = model() else { return };
    let bytes = std::fs::read(&m).unwrap();
    for i in 1..24 {
        let cut = bytes.len() * i / 24 + i * 7;
        let r = decode_model(&bytes[..cut.min(bytes.len() - 1)], "cut")
            .and_then(|mp| Plan::new(&mp, &PlanOptions::default()));
        if let Err(e) = r {
            assert!(!e.to_string().is_empty());
        }
    }
}
