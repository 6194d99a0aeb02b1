//! GPU twins against their CPU originals, on the same real input (lavapipe in CI).

mod common;

use rpeod::dataset::euroc::load_image;
use rpeod::dataset::{EurocSequence, ReadOptions};
use rpeod::frontend::gpu_klt::{GpuKlt, KltJob};
use rpeod::frontend::klt::{self, KltParams};
use rpeod::frontend::pyramid::Pyramid;
use rpeod::frontend::shi_tomasi::{DetectParams, Detector};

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
    let mut detector = Detector::default();
    let (mut compared, mut agree_status, mut close, mut total, mut worst) =
        (0usize, 0usize, 0usize, 0usize, 0f32);
    // lavapipe runs this shader slowly (private arrays per invocation): one frame set, 60 corners.
    for f in [30usize] {
        let load = |cam: &rpeod::dataset::CameraStream, i: usize| {
            let img = load_image(&cam.frames[i].path, Some(&cam.calib)).unwrap();
            let mut p = Pyramid::default();
            p.build(
                img.as_raw(),
                img.width() as usize,
                img.height() as usize,
                params.levels + 1,
            );
            p
        };
        // Previous left, current left, current right: temporal and stereo jobs, both directions.
        let (a, b, r) = (load(c0, f), load(c0, f + 5), load(c1, f + 5));
        let mut pts = Vec::new();
        let dp = DetectParams {
            quality_level: 0.001,
            min_distance: 40.0,
            ..Default::default()
        };
        detector.detect(&a.levels[0], &[], 60, &dp, &mut pts);
        let pyramids = [&a, &b, &r];
        let mut jobs = Vec::new();
        for &p in &pts {
            jobs.push(KltJob {
                src: 0,
                dst: 1,
                p,
                guess: p,
            });
            jobs.push(KltJob {
                src: 1,
                dst: 0,
                p,
                guess: p,
            });
            jobs.push(KltJob {
                src: 1,
                dst: 2,
                p,
                guess: p,
            });
            jobs.push(KltJob {
                src: 2,
                dst: 1,
                p,
                guess: (p.0 + 3.0, p.1),
            });
        }
        let mut out = Vec::new();
        gpu.track(&ctx, &pyramids, &jobs, &params, &mut out)
            .unwrap();
        assert_eq!(out.len(), jobs.len());
        for (j, g) in jobs.iter().zip(&out) {
            let c = klt::track(pyramids[j.src], pyramids[j.dst], j.p, j.guess, &params);
            total += 1;
            agree_status += (c.is_some() == g.is_some()) as usize;
            if let (Some(c), Some(g)) = (c, g) {
                compared += 1;
                let d = ((c.0 - g.0).powi(2) + (c.1 - g.1).powi(2)).sqrt();
                worst = worst.max(d);
                close += (d <= 0.02) as usize;
            }
        }
    }
    println!(
        "GPU vs CPU KLT: {total} jobs, status agrees on {agree_status}, {close} of {compared} within 0.02 px (worst {worst:.4} px)"
    );
    assert!(compared > 150, "only {compared} jobs to compare");
    assert!(agree_status as f64 >= 0.99 * total as f64);
    assert!(close as f64 >= 0.99 * compared as f64);
}
