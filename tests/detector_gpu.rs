//! The detector's GPU engine against the CPU engine on the same plans: the shared YOLOv5n on the
//! golden input (raw `output0`: boxes within 1e-2 px, objectness and class scores within 1e-4,
//! each judged on its own) and the built YZNet
//! graphs (depthwise, squeeze-and-excitation, pooling, fully connected). Skips with a printed
//! reason without a wgpu adapter unless `RPEOD_REQUIRE_GPU` is set (CI runs lavapipe).

mod common;

use common::shared;
use rpeod::detector::arch_spec::ArchSpec;
use rpeod::detector::gpu_engine::GpuEngine;
use rpeod::detector::graph_builder::Weights;
use rpeod::detector::plan::Plan;
use rpeod::detector::{Engine, PlanOptions, yznet};

/// Runs `plan` on both engines with the golden input (`runs` times on the GPU); returns
/// (max abs error, scale) per output.
fn compare(ctx: &rpeod::gpu::GpuContext, plan: Plan, runs: usize) -> Vec<(f32, f32)> {
    outputs(ctx, plan, runs)
        .iter()
        .map(|(c, g)| {
            let scale = c.iter().fold(0.0f32, |m, v| m.max(v.abs()));
            let err = c
                .iter()
                .zip(g)
                .fold(0.0f32, |m, (a, b)| m.max((a - b).abs()));
            (err, scale)
        })
        .collect()
}

/// Both engines' outputs (CPU, GPU) on the golden input, the GPU run `runs` times.
fn outputs(ctx: &rpeod::gpu::GpuContext, plan: Plan, runs: usize) -> Vec<(Vec<f32>, Vec<f32>)> {
    let mut cpu = Engine::new(plan.clone(), 2).unwrap();
    let input: Vec<f32> = (0..cpu.input_mut().len())
        .map(|i| ((i as u64 * 7919) % 256) as f32 / 255.0)
        .collect();
    cpu.input_mut().copy_from_slice(&input);
    cpu.run();
    let mut gpu = GpuEngine::new(ctx, plan).unwrap();
    let submits = ctx.submits();
    // With runs > 1, later runs must not depend on what earlier ones left in the buffers.
    for _ in 0..runs {
        gpu.run(ctx, &input).unwrap();
    }
    assert_eq!(ctx.submits() - submits, runs as u64, "one submit per run");
    (0..gpu.plan().outputs.len())
        .map(|i| {
            let (c, cs) = cpu.output(i).unwrap();
            let (g, gs) = gpu.output(i).unwrap();
            assert_eq!(cs, gs);
            (c.to_vec(), g.to_vec())
        })
        .collect()
}

#[test]
fn yolov5n_gpu_matches_cpu_on_the_golden_input() {
    let Some(m) = shared("models/yolov5n/yolov5n.onnx") else {
        return;
    };
    let Some(ctx) = common::gpu() else { return };
    let model = rpeod::detector::onnx::load_model(&m).unwrap();
    let plan = Plan::new(&model, &PlanOptions::default()).unwrap();
    let t = std::time::Instant::now();
    // One run: YOLOv5n takes tens of seconds on lavapipe with two loaded cores.
    let res = outputs(&ctx, plan, 1);
    let (c, g) = &res[0];
    let wide = |v: &[f32]| v.iter().map(|&x| x as f64).collect::<Vec<_>>();
    // output0 rows: x, y, w, h in input pixels, then objectness and 80 class scores in [0, 1].
    // Judged apart: one relative bound lets a score be off by most of its range. Lavapipe reads
    // 2.7e-3 px and 2.7e-6 (the GPU's float order and FMA differ from the CPU's).
    let (boxes, scores) = common::box_score_errors(&wide(c), &wide(g), 85);
    eprintln!(
        "yolov5n on {}: boxes {boxes:e} px, scores {scores:e} ({:.1} s)",
        ctx.info.name,
        t.elapsed().as_secs_f64()
    );
    assert!(boxes <= 1e-2, "output0 boxes: max abs error {boxes} px");
    assert!(scores <= 1e-4, "output0 scores: max abs error {scores}");
}

#[test]
fn yznet_graphs_gpu_match_cpu() {
    let Some(ctx) = common::gpu() else { return };
    let spec = ArchSpec::builtin();
    for arch in ["yznet", "yznet-yolov5-tiny"] {
        let b = yznet::build(&spec, arch, Some(64), &mut Weights::random(5)).unwrap();
        let plan = Plan::new(&b.model, &PlanOptions::default()).unwrap();
        let (err, scale) = compare(&ctx, plan, 2)[0];
        eprintln!("{arch}: max abs error {err}, scale {scale}");
        assert!(
            err <= 1e-3 * scale.max(1.0),
            "{arch}: max abs error {err}, scale {scale}"
        );
    }
}

#[test]
fn backend_gpu_cli() {
    let bench = [
        "detect-bench",
        "--arch",
        "yznet-yolov5-tiny",
        "--size",
        "64",
        "--iters",
        "2",
        "--backend",
        "gpu",
        "--json",
    ];
    let Some(_ctx) = common::gpu() else {
        // Without an adapter the CLI says so instead of falling back to the CPU.
        let o = common::rpeod(&bench);
        common::assert_clean_failure(&o, &["--backend gpu needs a GPU adapter"]);
        return;
    };
    let o = common::rpeod(&bench);
    let v = common::json(&o);
    assert_eq!(v["backend"], "gpu");
    assert!(v["ms_median"].as_f64().unwrap() > 0.0);
    // detect on a real photo through the GPU: same detections as the CPU (random weights give
    // none reliably, so the shared YOLOv5n at its own size; one image keeps it to a few runs).
    let (Some(m), Some(img)) = (
        shared("models/yolov5n/yolov5n.onnx"),
        shared("data/images/astronaut.png"),
    ) else {
        return;
    };
    let run = |backend: &str| {
        let o = common::rpeod(&[
            "detect",
            "--model",
            m.to_str().unwrap(),
            "--backend",
            backend,
            "--json",
            img.to_str().unwrap(),
        ]);
        common::json(&o)
    };
    let (c, g) = (run("cpu"), run("gpu"));
    let (dc, dg) = (
        c["detections"].as_array().unwrap(),
        g["detections"].as_array().unwrap(),
    );
    assert!(!dc.is_empty());
    assert_eq!(dc.len(), dg.len(), "{c} vs {g}");
    for (a, b) in dc.iter().zip(dg) {
        for k in 0..6 {
            let (x, y) = (a[k].as_f64().unwrap(), b[k].as_f64().unwrap());
            assert!((x - y).abs() <= 0.05 * x.abs().max(1.0), "{a} vs {b}");
        }
    }
}
