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
