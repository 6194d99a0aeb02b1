//! GPU twins against their CPU originals, on the same real input (lavapipe in CI).

mod common;

use rpeod::dataset::euroc::load_image;
use rpeod::dataset::{CameraStream, EurocSequence, ReadOptions};
use rpeod::frontend::gpu_frame::{GpuFrameInput, GpuFrameOutput, GpuFrontend};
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

/// Number of bytes that differ between two pyramids' padded levels (sizes must match).
fn pyramid_diff(a: &Pyramid, b: &Pyramid) -> (usize, u8) {
    assert_eq!(a.levels.len(), b.levels.len());
    let (mut n, mut worst) = (0, 0u8);
    for (la, lb) in a.levels.iter().zip(&b.levels) {
        assert_eq!((la.w, la.h, la.img.len()), (lb.w, lb.h, lb.img.len()));
        for (&x, &y) in la.img.iter().zip(&lb.img) {
            n += (x != y) as usize;
            worst = worst.max(x.abs_diff(y));
        }
    }
    (n, worst)
}

/// The GPU builds both cameras' pyramids bit-identical to the CPU, at the camera size and at an
/// odd size (unaligned rows, odd halvings); its corners match the CPU detector's.
#[test]
fn gpu_pyramids_and_corners_match_cpu() {
    let Some(dir) = common::shared("data/euroc/V1_01_micro") else {
        return;
    };
    let Some(ctx) = common::gpu() else { return };
    let seq = EurocSequence::open(&dir, &ReadOptions::default()).unwrap();
    let (c0, c1) = (seq.cam0.as_ref().unwrap(), seq.cam1.as_ref().unwrap());
    let params = KltParams::default();
    let dp = DetectParams::default();
    let mut front = GpuFrontend::new(&ctx);
    let mut out = GpuFrameOutput::default();
    let (mut gl, mut gr) = (Pyramid::default(), Pyramid::default());
    let (mut same, mut total) = (0usize, 0usize);
    for (k, f) in [10usize, 40, 70].into_iter().enumerate() {
        let l = load_image(&c0.frames[f].path, Some(&c0.calib)).unwrap();
        let r = load_image(&c1.frames[f].path, Some(&c1.calib)).unwrap();
        let (w, h) = (l.width() as usize, l.height() as usize);
        // The third frame is cropped to an odd size.
        let (cw, ch) = if k == 2 { (333, 211) } else { (w, h) };
        let crop = |img: &[u8]| -> Vec<u8> {
            (0..ch)
                .flat_map(|y| img[y * w..y * w + cw].iter().copied())
                .collect()
        };
        let (li, ri) = (crop(l.as_raw()), crop(r.as_raw()));
        let input = GpuFrameInput {
            left: &li,
            left_size: (cw, ch),
            right: Some((&ri, (cw, ch))),
            track: &[],
            levels: 4,
            detect_border: Some(dp.border),
            read_pyramids: true,
            klt: &params,
            fb_threshold_px: 0.5,
        };
        front
            .frame(&ctx, &input, &mut out, &mut gl, &mut gr)
            .unwrap();
        assert_eq!(out.timing.submits, 1);
        let (mut cl, mut cr) = (Pyramid::default(), Pyramid::default());
        cl.build(&li, cw, ch, 4);
        cr.build(&ri, cw, ch, 4);
        let (dl, wl) = pyramid_diff(&cl, &gl);
        let (dr, wr) = pyramid_diff(&cr, &gr);
        println!(
            "frame {f} ({cw}x{ch}): pyramid bytes differing left {dl} (max {wl}), right {dr} (max {wr}); {} local maxima",
            out.maxima_found
        );
        assert_eq!((dl, dr), (0, 0), "GPU pyramid differs from the CPU's");
        assert_eq!(
            out.maxima_found,
            out.local_maxima.len(),
            "candidate list overflowed"
        );
        // Corners, without and with existing features to keep away from.
        let mut cpu_det = Detector::default();
        let mut gpu_det = Detector::default();
        let mut existing = Vec::new();
        for _ in 0..2 {
            let (mut a, mut b) = (Vec::new(), Vec::new());
            cpu_det.detect(&cl.levels[0], &existing, 150, &dp, &mut a);
            gpu_det.select_from((cw, ch), &out.local_maxima, &existing, 150, &dp, &mut b);
            total += a.len().max(b.len());
            same += a.iter().filter(|p| b.contains(p)).count();
            existing = a.iter().step_by(3).copied().collect();
        }
    }
    println!("GPU vs CPU corners: {same} of {total} identical");
    assert!(total > 300);
    assert!(same as f64 >= 0.99 * total as f64);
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
    use rpeod::frontend::{Tracker, TrackerParams};
    use rpeod::measurement::FrameFeatures;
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
    assert!(same as f64 >= 0.99 * total as f64);
    assert!(close as f64 >= 0.99 * same as f64);
    let t = gpu.last_gpu_timing().expect("GPU backend");
    println!("last frame: {t:?}");
    assert_eq!(t.submits, 1, "one submit per frame");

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
    let j = common::json(&o);
    assert_eq!(j["backend"], "gpu");
    assert_eq!(j["gpu"]["submits_per_frame"], 1.0);
}

/// Wrong image sizes and pyramid depths are typed errors, not panics.
#[test]
fn gpu_frontend_refuses_bad_input() {
    use rpeod::gpu::GpuError;
    let Some(ctx) = common::gpu() else { return };
    let mut front = GpuFrontend::new(&ctx);
    let (mut out, mut a, mut b) = (
        GpuFrameOutput::default(),
        Pyramid::default(),
        Pyramid::default(),
    );
    let img = vec![0u8; 64 * 48];
    let params = KltParams::default();
    let input = |size, levels| GpuFrameInput {
        left: &img,
        left_size: size,
        right: None,
        track: &[],
        levels,
        detect_border: Some(8),
        read_pyramids: false,
        klt: &params,
        fb_threshold_px: 0.5,
    };
    for (size, levels) in [((64, 47), 4), ((0, 0), 4), ((64, 48), 0), ((64, 48), 9)] {
        let r = front.frame(&ctx, &input(size, levels), &mut out, &mut a, &mut b);
        assert!(
            matches!(r, Err(GpuError::Input(_))),
            "{size:?} {levels}: {r:?}"
        );
    }
    // A tiny but valid frame works (levels down to 1x1 px).
    front
        .frame(&ctx, &input((64, 48), 8), &mut out, &mut a, &mut b)
        .unwrap();
}
