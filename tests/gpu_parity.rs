//! GPU twins against their CPU originals, on the same real input (lavapipe in CI).

mod common;

use rpeod::dataset::euroc::load_image;
use rpeod::dataset::{CameraStream, EurocSequence, ReadOptions, StereoPair};
use rpeod::frontend::gpu_frame::{GpuFrameInput, GpuFrameOutput, GpuFrontend};
use rpeod::frontend::klt::{self, KltParams};
use rpeod::frontend::pyramid::Pyramid;
use rpeod::frontend::shi_tomasi::{DetectParams, Detector};
use rpeod::frontend::{FeatureObs, FrameFeatures, Tracker, TrackerParams};
use rpeod::sim::SimOptions;

/// A camera image as the front end takes it.
struct Image {
    raw: Vec<u8>,
    size: (usize, usize),
}

impl Image {
    fn pyramid(&self, levels: usize) -> Pyramid {
        let mut p = Pyramid::default();
        p.build(&self.raw, self.size.0, self.size.1, levels);
        p
    }
}

fn image(cam: &CameraStream, i: usize) -> Image {
    let img = load_image(&cam.frames[i].path, Some(&cam.calib)).unwrap();
    let size = (img.width() as usize, img.height() as usize);
    Image {
        raw: img.into_raw(),
        size,
    }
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

/// The front end's GPU KLT against the CPU's on real frames: temporal tracks from frame f to
/// f + 5 with their back-checks, and their stereo matches into the right image (started on the
/// GPU from its own back-checked temporal result) with theirs; the CPU tracks the same starts.
#[test]
fn gpu_klt_matches_cpu_klt_on_real_frames() {
    let Some(dir) = common::shared("data/euroc/V1_01_micro") else {
        return;
    };
    let Some(ctx) = common::gpu() else { return };
    let seq = EurocSequence::open(&dir, &ReadOptions::default()).unwrap();
    let (c0, c1) = (seq.cam0.as_ref().unwrap(), seq.cam1.as_ref().unwrap());
    let params = KltParams::default();
    let fb = 0.5f32;
    let f = 30;
    let (la, ra) = (image(c0, f), image(c1, f));
    let (lb, rb) = (image(c0, f + 5), image(c1, f + 5));
    let (a, b, r) = (la.pyramid(4), lb.pyramid(4), rb.pyramid(4));
    let mut pts = Vec::new();
    // lavapipe runs this shader slowly (private arrays per invocation): 80 corners.
    let dp = DetectParams {
        quality_level: 0.001,
        min_distance: 35.0,
        ..Default::default()
    };
    Detector::default().detect(&a.levels[0], &[], 80, &dp, &mut pts);
    let mut front = GpuFrontend::new(&ctx);
    let mut out = GpuFrameOutput::default();
    let (mut gl, mut gr) = (Pyramid::default(), Pyramid::default());
    // Frame f (nothing to track yet: its pyramid stays resident), then frame f + 5.
    for (l, right, track) in [(&la, &ra, &[][..]), (&lb, &rb, &pts[..])] {
        let input = GpuFrameInput {
            left: &l.raw,
            left_size: l.size,
            right: Some((&right.raw, right.size)),
            track,
            levels: 4,
            detect_border: None,
            read_pyramids: false,
            klt: &params,
            fb_threshold_px: fb,
        };
        front
            .frame(&ctx, &input, &mut out, &mut gl, &mut gr)
            .unwrap();
        assert_eq!(out.timing.submits, 1, "one submit per frame");
    }
    assert_eq!(
        (out.temporal.len(), out.stereo.len()),
        (pts.len(), pts.len())
    );
    let checked = |from: (f32, f32), fwd: Option<(f32, f32)>, back: Option<(f32, f32)>| {
        fwd.filter(|_| {
            back.is_some_and(|b| (b.0 - from.0).powi(2) + (b.1 - from.1).powi(2) <= fb * fb)
        })
    };
    let (mut agree, mut total) = (0usize, 0usize);
    let mut diffs = Vec::new();
    let mut compare = |c: Option<(f32, f32)>, g: Option<(f32, f32)>| {
        total += 1;
        agree += (c.is_some() == g.is_some()) as usize;
        if let (Some(c), Some(g)) = (c, g) {
            diffs.push(((c.0 - g.0).powi(2) + (c.1 - g.1).powi(2)).sqrt());
        }
    };
    for (i, &p) in pts.iter().enumerate() {
        let (t, s) = (out.temporal[i], out.stereo[i]);
        let c = klt::track(&a, &b, p, p, &params);
        // The back-check's twin: the forward result tracked back, starting at the origin.
        let cb = c.and_then(|c| klt::track(&b, &a, c, p, &params));
        compare(c, t.fwd);
        compare(cb, t.back);
        match checked(p, t.fwd, t.back) {
            Some(q) => {
                let cs = klt::track(&b, &r, q, q, &params);
                compare(cs, s.fwd);
                compare(cs.and_then(|c| klt::track(&r, &b, c, q, &params)), s.back);
            }
            None => assert_eq!(s.fwd, None, "a stereo job ran without a checked start"),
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
    // coarse level (CPU: explicit FMA; GPU: whatever the driver emits), and a stereo job then
    // starts from it too: allow 3 % of such (lavapipe: 4 of 275).
    assert!(close as f64 >= 0.97 * diffs.len() as f64);
}

/// The GPU and CPU trackers' features on the same frames, matched by id and camera.
#[derive(Debug, Default)]
struct TrackerParity {
    /// CPU observations, and those the GPU tracker has too.
    total: usize,
    same: usize,
    /// Per shared observation, GPU to CPU, px; sorted.
    dist_px: Vec<f32>,
    /// Per frame after the first: the median cam0 feature motion since the previous frame, px.
    motion_px: Vec<f32>,
}

/// Runs a CPU and a GPU tracker over `pairs` of `seq`; every GPU frame must take one submit.
fn compare_trackers(
    ctx: rpeod::gpu::GpuContext,
    seq: &EurocSequence,
    pairs: &[StereoPair],
) -> TrackerParity {
    let (c0, c1) = (seq.cam0.as_ref().unwrap(), seq.cam1.as_ref().unwrap());
    let mut cpu = Tracker::new(TrackerParams::default(), &c0.calib, Some(&c1.calib));
    let mut gpu = Tracker::new(TrackerParams::default(), &c0.calib, Some(&c1.calib)).with_gpu(ctx);
    assert!(gpu.uses_gpu() && !cpu.uses_gpu());
    let (mut fc, mut fg) = (FrameFeatures::default(), FrameFeatures::default());
    let mut r = TrackerParity::default();
    let mut prev: Vec<FeatureObs> = Vec::new();
    for p in pairs {
        let l = load_image(&c0.frames[p.left].path, Some(&c0.calib)).unwrap();
        let rt = load_image(&c1.frames[p.right].path, Some(&c1.calib)).unwrap();
        let t = c0.frames[p.left].t_ns;
        cpu.process(t, l.as_raw(), Some(rt.as_raw()), &mut fc)
            .unwrap();
        gpu.process(t, l.as_raw(), Some(rt.as_raw()), &mut fg)
            .unwrap();
        let timing = gpu.last_gpu_timing().expect("GPU backend");
        assert_eq!(timing.submits, 1, "one submit per frame: {timing:?}");
        for o in &fc.obs {
            r.total += 1;
            if let Some(g) = fg.obs.iter().find(|g| g.id == o.id && g.cam == o.cam) {
                r.same += 1;
                r.dist_px
                    .push(((o.u - g.u).powi(2) + (o.v - g.v).powi(2)).sqrt());
            }
        }
        let mut moved: Vec<f32> = fc
            .obs
            .iter()
            .filter(|o| o.cam == 0)
            .filter_map(|o| {
                let q = prev.iter().find(|q| q.cam == 0 && q.id == o.id)?;
                Some(((o.u - q.u).powi(2) + (o.v - q.v).powi(2)).sqrt())
            })
            .collect();
        if !moved.is_empty() {
            moved.sort_by(f32::total_cmp);
            r.motion_px.push(moved[moved.len() / 2]);
        }
        prev.clone_from(&fc.obs);
    }
    r.dist_px.sort_by(f32::total_cmp);
    r
}

impl TrackerParity {
    /// Shared observations within `px` of the CPU's.
    fn within(&self, px: f32) -> usize {
        self.dist_px.partition_point(|&d| d <= px)
    }

    /// The `q` quantile of the GPU-CPU distances, px.
    fn quantile(&self, q: f64) -> f32 {
        let n = self.dist_px.len();
        self.dist_px[((q * n as f64) as usize).min(n - 1)]
    }
}

/// The whole tracker with its KLT on the GPU gives the CPU tracker's features.
#[test]
fn gpu_tracker_matches_cpu_tracker() {
    let Some(dir) = common::shared("data/euroc/V1_01_micro") else {
        return;
    };
    let Some(ctx) = common::gpu() else { return };
    let seq = EurocSequence::open(&dir, &ReadOptions::default()).unwrap();
    let r = compare_trackers(ctx, &seq, &seq.stereo_pairs[..6]);
    let close = r.within(0.02);
    println!(
        "GPU vs CPU tracker: {} of {} observations shared, {close} within 0.02 px",
        r.same, r.total
    );
    assert!(r.total > 500);
    assert!(r.same as f64 >= 0.99 * r.total as f64);
    assert!(close as f64 >= 0.99 * r.same as f64);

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

/// The same on a moving simulated flight (the V1_01 frames above barely move): vicon-easy
/// after its second at rest, at 10 Hz so that features move pixels per frame; the median motion
/// is asserted, so the flight cannot go still unnoticed.
///
/// Tolerances: in motion each KLT stops within its 0.01 px step criterion of where the other
/// stops, a rounding-level difference can cost one an iteration, and tracks carry such
/// differences from frame to frame, so positions are compared by quantile: the median must be
/// identical to 1e-3 px, 85 % within 0.02 px, 95 % within 0.05 px, 98 % within 0.1 px and none
/// beyond 1 px (lavapipe gave 91 %, 97 %, 99.5 % and at most 0.40 px on this flight), with 99 %
/// of the CPU's observations shared.
#[test]
fn gpu_tracker_matches_cpu_tracker_in_flight() {
    let Some(ctx) = common::gpu() else { return };
    let Some((_dir, seq)) = common::simulated_flight(SimOptions {
        seconds: 2.6,
        rate_cam_hz: 10.0,
        ..SimOptions::default()
    }) else {
        return;
    };
    let t0 = seq.stereo_pairs[0].t_ns;
    let moving: Vec<StereoPair> = seq
        .stereo_pairs
        .iter()
        .filter(|p| p.t_ns - t0 >= 1_100_000_000)
        .copied()
        .collect();
    assert!(moving.len() >= 10, "{} frames in flight", moving.len());
    let r = compare_trackers(ctx, &seq, &moving);
    let mut motion = r.motion_px.clone();
    motion.sort_by(f32::total_cmp);
    println!(
        "GPU vs CPU tracker in flight: {} frames, median motion per frame {:.2?} px; {} of {} observations shared; distance quantiles 50 % {:.2e}, 90 % {:.2e}, 95 % {:.2e}, 99 % {:.2e}, max {:.3} px; within 0.02 px {}, 0.05 px {}, 0.1 px {}",
        moving.len(),
        r.motion_px,
        r.same,
        r.total,
        r.quantile(0.5),
        r.quantile(0.9),
        r.quantile(0.95),
        r.quantile(0.99),
        r.quantile(1.0),
        r.within(0.02),
        r.within(0.05),
        r.within(0.1),
    );
    assert!(motion[motion.len() / 2] >= 2.0, "the flight barely moves");
    assert!(r.total > 1000);
    assert!(r.same as f64 >= 0.99 * r.total as f64);
    let share = |px: f32| r.within(px) as f64 / r.same as f64;
    assert!(r.quantile(0.5) <= 1e-3, "median {} px", r.quantile(0.5));
    for (px, min) in [(0.02, 0.85), (0.05, 0.95), (0.1, 0.98), (1.0, 1.0)] {
        assert!(
            share(px) >= min,
            "{:.1} % within {px} px",
            100.0 * share(px)
        );
    }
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
