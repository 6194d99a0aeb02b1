//! The detector: parity with onnxruntime on the real YOLOv5n, detections on real photos, and
//! clean errors on bad models and images.

mod common;

use std::path::PathBuf;

use common::shared;
use rpeod::detector::{Engine, PlanOptions};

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
    e.run();
    let (out, shape) = e.output(0).unwrap();
    assert_eq!(shape, &[1, 25200, 85]);
    let first: Vec<f64> = r["golden_output0_first12"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap())
        .collect();
    // Errors relative to the value scale: box coordinates are pixels (up to 640), scores 0..1.
    let scale = first.iter().fold(1.0f64, |m, v| m.max(v.abs()));
    let max_err = first
        .iter()
        .zip(out)
        .map(|(w, g)| (w - *g as f64).abs())
        .fold(0.0, f64::max);
    let sum: f64 = out.iter().map(|&v| v as f64).sum();
    let abs_sum: f64 = out.iter().map(|&v| (v as f64).abs()).sum();
    let want_sum = r["golden_output0_sum"].as_f64().unwrap();
    let want_abs = r["golden_output0_abs_sum"].as_f64().unwrap();
    eprintln!(
        "golden: max abs error {max_err:.3e} (scale {scale}), sum {sum} vs {want_sum}, abs_sum {abs_sum} vs {want_abs}"
    );
    assert!(max_err <= 1e-3 * scale, "first-12 max error {max_err}");
    assert!(common::rel(sum, want_sum) < 1e-5, "sum {sum} vs {want_sum}");
    assert!(
        common::rel(abs_sum, want_abs) < 1e-5,
        "abs_sum {abs_sum} vs {want_abs}"
    );
}
