//! GPU twins against their CPU originals, on the same real input (lavapipe in CI).

mod common;

use rpeod::dataset::euroc::load_image;
use rpeod::dataset::{CameraStream, EurocSequence, ReadOptions};
use rpeod::frontend::gpu_klt::{GpuKlt, KltJob};
use rpeod::frontend::klt::{self, KltParams};
use rpeod::frontend::pyramid::Pyramid;
use rpeod::frontend::shi_tomasi::{DetectParams, Detector};

fn pyramid(cam: &CameraStream, i: usize, levels: usize) -> Pyramid {
    let img = load_image(&cam.frames[i].path, Some(&cam.calib)).unwrap();
    let mut p = Pyramid::default();
    p.build(
        img.as_raw(),
        img.width() as usize,
        img.height() as usize,
        levels,
    );
    p
}

#[test]
fn gpu_klt_matches_cpu_klt_on_real_frames() {
    let Some(dir) = common::shared("data/euroc/V1_01_micro") else {
        return;
    };
    let Some(ctx) = common::gpu() else { return };
    let seq = EurocSequence::open(&dir, &ReadOptions::default()).unwrap();
    let (c0, c1) = (seq.cam0.as_ref().unwrap(), seq.cam1.as_ref().unwrap());
    let params = KltParams::default();
    let mut gpu = GpuKlt::new(&ctx);
    // Previous left, current left, current right: temporal and stereo jobs with back-checks.
    let f = 30;
    let (a, b, r) = (
        pyramid(c0, f, 4),
        pyramid(c0, f + 5, 4),
        pyramid(c1, f + 5, 4),
    );
    let mut pts = Vec::new();
    // lavapipe runs this shader slowly (private arrays per invocation): 60 corners.
    let dp = DetectParams {
        quality_level: 0.001,
        min_distance: 40.0,
        ..Default::default()
    };
    Detector::default().detect(&a.levels[0], &[], 60, &dp, &mut pts);
    let pyramids = [&a, &b, &r];
    let mut jobs = Vec::new();
    for &p in &pts {
        jobs.push(KltJob {
            src: 0,
            dst: 1,
            p,
            guess: p,
            back: true,
        });
        jobs.push(KltJob {
            src: 1,
            dst: 2,
            p,
            guess: p,
            back: true,
        });
        jobs.push(KltJob {
            src: 2,
            dst: 1,
            p,
            guess: (p.0 + 3.0, p.1),
            back: false,
        });
    }
    let mut out = Vec::new();
    gpu.track(&ctx, &pyramids, &jobs, &params, &mut out)
        .unwrap();
    assert_eq!(out.len(), jobs.len());
    let (mut agree, mut total) = (0usize, 0usize);
    let mut diffs = Vec::new();
    for (j, g) in jobs.iter().zip(&out) {
        let c = klt::track(pyramids[j.src], pyramids[j.dst], j.p, j.guess, &params);
        // The back-check's twin: the forward result tracked back, starting at the origin.
        let cb = if j.back {
            c.and_then(|c| klt::track(pyramids[j.dst], pyramids[j.src], c, j.p, &params))
        } else {
            None
        };
        for (c, g) in [(c, g.fwd), (cb, g.back)] {
            total += 1;
            agree += (c.is_some() == g.is_some()) as usize;
            if let (Some(c), Some(g)) = (c, g) {
                diffs.push(((c.0 - g.0).powi(2) + (c.1 - g.1).powi(2)).sqrt());
            }
        }
    }
    diffs.sort_by(f32::total_cmp);
    let close = diffs.iter().filter(|&&d| d <= 0.02).count();
    let (median, worst) = (diffs[diffs.len() / 2], diffs[diffs.len() - 1]);
    println!(
        "GPU vs CPU KLT: {total} results, status agrees on {agree}, {close} of {} within 0.02 px (median {median:.2e} px, worst {worst:.4} px)",
        diffs.len()
    );
    assert!(diffs.len() > 200, "only {} results to compare", diffs.len());
    assert!(agree as f64 >= 0.99 * total as f64);
    assert!(median < 1e-3, "median difference {median} px");
    // A corner in weak texture can converge elsewhere after a rounding-level difference at a
    // coarse level (CPU: explicit FMA; GPU: whatever the driver emits): allow 2% of such.
    assert!(close as f64 >= 0.98 * diffs.len() as f64);
}

/// The whole tracker with its KLT on the GPU gives the CPU tracker's features.
#[test]
fn gpu_tracker_matches_cpu_tracker() {
    use rpeod::frontend::{FrameFeatures, Tracker, TrackerParams};
    let Some(dir) = common::shared("data/euroc/V1_01_micro") else {
        return;
    };
    let Some(ctx) = common::gpu() else { return };
    let seq = EurocSequence::open(&dir, &ReadOptions::default()).unwrap();
    let (c0, c1) = (seq.cam0.as_ref().unwrap(), seq.cam1.as_ref().unwrap());
    let mut cpu = Tracker::new(TrackerParams::default(), &c0.calib, Some(&c1.calib));
    let mut gpu = Tracker::new(TrackerParams::default(), &c0.calib, Some(&c1.calib)).with_gpu(ctx);
    assert!(gpu.uses_gpu() && !cpu.uses_gpu());
    let (mut fc, mut fg) = (FrameFeatures::default(), FrameFeatures::default());
    let (mut same, mut total, mut close) = (0usize, 0usize, 0usize);
    for p in seq.stereo_pairs.iter().take(6) {
        let l = load_image(&c0.frames[p.left].path, Some(&c0.calib)).unwrap();
        let r = load_image(&c1.frames[p.right].path, Some(&c1.calib)).unwrap();
        cpu.process(
            c0.frames[p.left].t_ns,
            l.as_raw(),
            Some(r.as_raw()),
            &mut fc,
        )
        .unwrap();
        gpu.process(
            c0.frames[p.left].t_ns,
            l.as_raw(),
            Some(r.as_raw()),
            &mut fg,
        )
        .unwrap();
        for o in &fc.obs {
            total += 1;
            if let Some(g) = fg.obs.iter().find(|g| g.id == o.id && g.cam == o.cam) {
                same += 1;
                close += (((o.u - g.u).powi(2) + (o.v - g.v).powi(2)).sqrt() <= 0.02) as usize;
            }
        }
    }
    println!("GPU vs CPU tracker: {same} of {total} observations shared, {close} within 0.02 px");
    assert!(total > 500);
    assert!(same as f64 >= 0.98 * total as f64);
    assert!(close as f64 >= 0.98 * same as f64);

    // The CLI's `--backend gpu` runs the same tracker.
    let o = common::rpeod(&[
        "-q",
        "track",
        dir.to_str().unwrap(),
        "--backend",
        "gpu",
        "--max-frames",
        "3",
        "--json",
    ]);
    assert_eq!(common::json(&o)["backend"], "gpu");
}
