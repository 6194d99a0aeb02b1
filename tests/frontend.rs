//! Front end accuracy on real images with known motion, stereo on simulated geometry, and the
//! `rpeod track` command.

mod common;

use rpeod::dataset::euroc::load_image;
use rpeod::dataset::{EurocSequence, ReadOptions};
use rpeod::frontend::klt::{self, KltParams};
use rpeod::frontend::pyramid::Pyramid;
use rpeod::frontend::shi_tomasi::{DetectParams, Detector};

/// Catmull-Rom bicubic sample of an 8-bit image (clamped border), for test-generated warps.
fn bicubic(img: &image::GrayImage, x: f64, y: f64) -> f64 {
    let (w, h) = (img.width() as i64, img.height() as i64);
    let (x0, y0) = (x.floor() as i64, y.floor() as i64);
    let (fx, fy) = (x - x0 as f64, y - y0 as f64);
    let k = |t: f64| {
        let t2 = t * t;
        let t3 = t2 * t;
        [
            -0.5 * t3 + t2 - 0.5 * t,
            1.5 * t3 - 2.5 * t2 + 1.0,
            -1.5 * t3 + 2.0 * t2 + 0.5 * t,
            0.5 * t3 - 0.5 * t2,
        ]
    };
    let (wx, wy) = (k(fx), k(fy));
    let mut s = 0.0;
    for (j, wyj) in wy.iter().enumerate() {
        for (i, wxi) in wx.iter().enumerate() {
            let xx = (x0 - 1 + i as i64).clamp(0, w - 1) as u32;
            let yy = (y0 - 1 + j as i64).clamp(0, h - 1) as u32;
            s += wxi * wyj * img.get_pixel(xx, yy).0[0] as f64;
        }
    }
    s
}

/// Tracks Shi-Tomasi corners of 20 real frames into test-generated warps of themselves
/// (sub-pixel shift up to ~2 px and a rotation up to `max_rot_deg` about the centre) and returns
/// the sorted position errors against the known warp.
fn warp_check(seq: &EurocSequence, max_rot_deg: f64) -> Vec<f64> {
    let cam0 = seq.cam0.as_ref().unwrap();
    let params = KltParams::default();
    let mut errors = Vec::new();
    let (mut prev, mut next) = (Pyramid::default(), Pyramid::default());
    let mut detector = Detector::default();
    for f in 0..20 {
        let img = load_image(&cam0.frames[f * 4].path, Some(&cam0.calib)).unwrap();
        let (w, h) = (img.width() as usize, img.height() as usize);
        // A known warp: rotation by up to 1 deg about the image centre plus a sub-pixel shift.
        let angle = (f as f64 * 0.37).sin() * max_rot_deg.to_radians();
        let (tx, ty) = (
            1.7 * (f as f64 * 0.91).cos() + 0.31,
            -1.3 * (f as f64 * 1.3).sin() + 0.17,
        );
        let (c, s) = (angle.cos(), angle.sin());
        let (cx, cy) = (w as f64 / 2.0, h as f64 / 2.0);
        let fwd = |x: f64, y: f64| {
            (
                c * (x - cx) - s * (y - cy) + cx + tx,
                s * (x - cx) + c * (y - cy) + cy + ty,
            )
        };
        let warped = image::GrayImage::from_fn(w as u32, h as u32, |u, v| {
            // Inverse map: where in the source does output pixel (u, v) come from.
            let (x, y) = (u as f64 - cx - tx, v as f64 - cy - ty);
            let (sx, sy) = (c * x + s * y + cx, -s * x + c * y + cy);
            image::Luma([bicubic(&img, sx, sy).round().clamp(0.0, 255.0) as u8])
        });
        prev.build(img.as_raw(), w, h, params.levels + 1);
        next.build(warped.as_raw(), w, h, params.levels + 1);
        let mut pts = Vec::new();
        // This room has a checkerboard whose corners dwarf everything else: a lower quality level
        // gives the test corners all over the image.
        let dp = DetectParams {
            quality_level: 0.001,
            min_distance: 20.0,
            ..Default::default()
        };
        detector.detect(&prev.levels[0], &[], 150, &dp, &mut pts);
        assert!(pts.len() > 100, "frame {f}: only {} corners", pts.len());
        for &p in &pts {
            let want = fwd(p.0 as f64, p.1 as f64);
            // Skip points whose window would sample the clamped border of the warp.
            if want.0 < 15.0
                || want.1 < 15.0
                || want.0 > w as f64 - 16.0
                || want.1 > h as f64 - 16.0
            {
                continue;
            }
            if let Some(q) = klt::track(&prev, &next, p, p, &params) {
                errors.push(((q.0 as f64 - want.0).powi(2) + (q.1 as f64 - want.1).powi(2)).sqrt());
            }
        }
    }
    errors.sort_by(f64::total_cmp);
    errors
}

#[test]
fn klt_recovers_known_subpixel_motion_on_real_frames() {
    let Some(dir) = common::shared("data/euroc/V1_01_micro") else {
        return;
    };
    let seq = EurocSequence::open(&dir, &ReadOptions::default()).unwrap();
    // The bound sits near OpenCV's median error on exactly these warped frames (same warp, same
    // settings: tools/klt_warp_opencv.py; both medians in BENCHMARKS.md, KLT accuracy).
    for (rot, bound) in [(0.5, 0.03), (1.0, 0.03)] {
        let e = warp_check(&seq, rot);
        let (median, p90) = (e[e.len() / 2], e[e.len() * 9 / 10]);
        println!(
            "KLT, rotations up to {rot} deg: {} tracks, median {median:.4} px, p90 {p90:.4} px",
            e.len()
        );
        assert!(e.len() > 1500, "too few tracks: {}", e.len());
        assert!(
            median <= bound,
            "rotation {rot}: median error {median} px > {bound}"
        );
    }
}

/// Tracks on a rendered sequence agree with the true geometry: a feature's first observation,
/// back-projected with the rendered depth and the ground-truth pose, reprojects onto its later
/// tracked positions (cam0) and onto its stereo match (cam1).
#[test]
fn tracks_follow_the_simulated_geometry() {
    use nalgebra::{Point3, Vector2};
    use rpeod::frontend::{Tracker, TrackerParams};
    use rpeod::geometry::Camera;
    use rpeod::measurement::FrameFeatures;
    use rpeod::sim::{SimOptions, simulate};
    let dir = tempfile::tempdir().unwrap();
    let opts = SimOptions {
        seconds: 3.0,
        noise: false,
        depth: true,
        ..Default::default()
    };
    simulate(dir.path(), &opts, &|_, _| {}).unwrap();
    let seq = EurocSequence::open(dir.path(), &ReadOptions::default()).unwrap();
    let (c0, c1) = (seq.cam0.as_ref().unwrap(), seq.cam1.as_ref().unwrap());
    let gt = seq.groundtruth.as_ref().unwrap();
    let pose_at = |t: i64| gt[gt.binary_search_by_key(&t, |s| s.t_ns).unwrap()].pose;
    let (cam0, cam1) = (
        Camera::from_calibration(&c0.calib),
        Camera::from_calibration(&c1.calib),
    );
    let mut tracker = Tracker::new(TrackerParams::default(), &c0.calib, Some(&c1.calib));
    let mut ff = FrameFeatures::default();
    let mut anchors = std::collections::HashMap::new();
    let (mut temporal, mut stereo) = (Vec::new(), Vec::new());
    for p in &seq.stereo_pairs {
        let (l, r) = (&c0.frames[p.left], &c1.frames[p.right]);
        let left = load_image(&l.path, Some(&c0.calib)).unwrap();
        let right = load_image(&r.path, Some(&c1.calib)).unwrap();
        tracker
            .process(l.t_ns, left.as_raw(), Some(right.as_raw()), &mut ff)
            .unwrap();
        if l.t_ns == c0.frames[0].t_ns {
            // Bad input is refused, not a panic: wrong size, repeated time.
            assert!(
                tracker
                    .process(
                        l.t_ns + 1,
                        &left.as_raw()[..100],
                        None,
                        &mut FrameFeatures::default()
                    )
                    .is_err()
            );
            assert!(
                tracker
                    .process(l.t_ns, left.as_raw(), None, &mut FrameFeatures::default())
                    .is_err()
            );
        }
        let t_w_b = pose_at(l.t_ns);
        let (t_w_c0, t_w_c1) = (t_w_b * c0.calib.t_b_s, t_w_b * c1.calib.t_b_s);
        let depth = image::open(dir.path().join(format!("mav0/depth0/data/{}.png", l.t_ns)))
            .unwrap()
            .into_luma16();
        for o in &ff.obs {
            if o.cam == 0 && o.track_len == 1 {
                let z = depth.get_pixel(o.u.round() as u32, o.v.round() as u32).0[0] as f64 * 1e-3;
                let ray = cam0
                    .unproject(&Vector2::new(o.u as f64, o.v as f64))
                    .unwrap();
                anchors.insert(o.id, t_w_c0 * Point3::from(ray * (z / ray.z)));
            }
            let Some(pw) = anchors.get(&o.id) else {
                continue;
            };
            let (cam, t_w_c, errs) = if o.cam == 0 {
                (&cam0, t_w_c0, &mut temporal)
            } else {
                (&cam1, t_w_c1, &mut stereo)
            };
            if let Some(uv) = cam.project(&(t_w_c.inverse() * pw).coords) {
                errs.push((uv - Vector2::new(o.u as f64, o.v as f64)).norm());
            }
        }
    }
    for (name, e) in [("temporal", &mut temporal), ("stereo", &mut stereo)] {
        e.sort_by(f64::total_cmp);
        let median = e[e.len() / 2];
        println!(
            "{name}: {} observations, median reprojection error {median:.3} px, p90 {:.3} px",
            e.len(),
            e[e.len() * 9 / 10]
        );
        assert!(e.len() > 2000, "{name}: too few observations");
        assert!(median < 0.3, "{name}: median error {median} px");
    }
}

#[test]
fn cli_track_reports_and_writes_tracks() {
    let Some(dir) = common::shared("data/euroc/V1_01_micro") else {
        return;
    };
    let out_dir = tempfile::tempdir().unwrap();
    let csv = out_dir.path().join("tracks.csv");
    let o = common::rpeod(&[
        "track",
        dir.to_str().unwrap(),
        "--max-frames",
        "20",
        "--out",
        csv.to_str().unwrap(),
        "--json",
    ]);
    let j = common::json(&o);
    assert_eq!(j["frames"], 20);
    let feats = j["features_mean"].as_f64().unwrap();
    assert!(feats > 140.0 && feats <= 150.0, "features_mean {feats}");
    // The vehicle is still: nearly every feature survives from frame to frame.
    assert!(j["tracked_ratio_mean"].as_f64().unwrap() > 0.95);
    for k in ["ms_per_frame_median", "ms_per_frame_p95"] {
        assert!(j[k].as_f64().unwrap() > 0.0, "{k}");
    }
    let text = std::fs::read_to_string(&csv).unwrap();
    let mut lines = text.lines();
    assert_eq!(lines.next(), Some("timestamp_ns,cam,id,u,v"));
    let rows: Vec<Vec<&str>> = lines.map(|l| l.split(',').collect()).collect();
    assert!(rows.len() > 20 * 140);
    assert!(
        rows.iter()
            .all(|r| r.len() == 5 && (r[1] == "0" || r[1] == "1"))
    );
    // The camera barely moves (the whole image shifts by under a pixel, the same for every
    // feature): after removing the common shift, 95% of features stay within 0.5 px of where
    // they started over the 20 frames.
    let mut first: std::collections::HashMap<&str, (f64, f64)> = std::collections::HashMap::new();
    let mut by_frame: std::collections::BTreeMap<&str, Vec<(f64, f64)>> = Default::default();
    for r in rows.iter().filter(|r| r[1] == "0") {
        let (u, v): (f64, f64) = (r[3].parse().unwrap(), r[4].parse().unwrap());
        let (u0, v0) = *first.entry(r[2]).or_insert((u, v));
        by_frame.entry(r[0]).or_default().push((u - u0, v - v0));
    }
    let median = |mut x: Vec<f64>| {
        x.sort_by(f64::total_cmp);
        x[x.len() / 2]
    };
    let (mut near, mut total) = (0, 0);
    for d in by_frame.values() {
        let (mu, mv) = (
            median(d.iter().map(|p| p.0).collect()),
            median(d.iter().map(|p| p.1).collect()),
        );
        for p in d {
            total += 1;
            near += (((p.0 - mu).powi(2) + (p.1 - mv).powi(2)).sqrt() < 0.5) as usize;
        }
    }
    assert!(
        near as f64 > 0.95 * total as f64,
        "{near} of {total} observations follow the common motion"
    );

    let o = common::rpeod(&["track", out_dir.path().to_str().unwrap()]);
    common::assert_clean_failure(&o, &["no `mav0` folder"]);
}
