//! The simulator's sequences must be physically and geometrically consistent, deterministic, and
//! readable as EuRoC.

mod common;

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector2, Vector3};
use rpeod::dataset::{EurocSequence, ReadOptions};
use rpeod::geometry::Camera;
use rpeod::sim::render::{CameraRig, Effects};
use rpeod::sim::scenarios::Scenario;
use rpeod::sim::scene::{Aabb, Material, Scene, Sphere};
use rpeod::sim::texture::Texture;
use rpeod::sim::{CameraKind, MotionSource, SimOptions, euroc_stereo, fisheye_stereo, simulate};

fn sim(dir: &std::path::Path, opts: SimOptions) -> EurocSequence {
    simulate(dir, &opts, &|_, _| {}).unwrap();
    EurocSequence::open(dir, &ReadOptions::default()).unwrap()
}

/// Integrates bias-corrected IMU readings (midpoint rule on SO(3), trapezoid on velocity) from
/// ground-truth state `a` to sample `b` and returns the position error against ground truth.
fn integration_error(seq: &EurocSequence, a: usize, b: usize) -> f64 {
    let imu = &seq.imu.as_ref().unwrap().samples;
    let gt = seq.groundtruth.as_ref().unwrap();
    assert_eq!(imu[a].t_ns, gt[a].t_ns);
    let g = Vector3::new(0.0, 0.0, -rpeod::types::GRAVITY);
    let mut r = gt[a].pose.rotation;
    let mut v = gt[a].velocity.unwrap();
    let mut p = gt[a].pose.translation.vector;
    for k in a..b {
        let dt = (imu[k + 1].t_ns - imu[k].t_ns) as f64 * 1e-9;
        let (bg, ba) = (gt[k].gyro_bias.unwrap(), gt[k].accel_bias.unwrap());
        let w = 0.5 * (imu[k].gyro + imu[k + 1].gyro) - bg;
        let r1 = r * UnitQuaternion::from_scaled_axis(w * dt);
        let a0 = r * (imu[k].accel - ba) + g;
        let a1 = r1 * (imu[k + 1].accel - ba) + g;
        p += v * dt + (2.0 * a0 + a1) / 6.0 * dt * dt;
        v += 0.5 * (a0 + a1) * dt;
        r = r1;
    }
    (p - gt[b].pose.translation.vector).norm()
}

#[test]
fn imu_integrates_to_the_ground_truth() {
    for scenario in [Scenario::ViconEasy, Scenario::ViconFast, Scenario::HallHard] {
        let dir = tempfile::tempdir().unwrap();
        let seq = sim(
            dir.path(),
            SimOptions {
                motion: MotionSource::Scenario(scenario),
                seconds: 8.0,
                noise: false,
                rate_cam_hz: 1.0,
                ..Default::default()
            },
        );
        // 1 s windows: at rest, across the start and end of the ramp (1 s, 4 s), in full flight.
        for start in [0, 200, 300, 600, 800, 1300] {
            let e = integration_error(&seq, start, start + 200);
            assert!(
                e < 1e-3,
                "{}: 1 s from sample {start}: {e} m",
                scenario.name()
            );
        }
    }
}

#[test]
fn noisy_imu_has_the_stated_noise_and_written_biases() {
    let dir = tempfile::tempdir().unwrap();
    let seq = sim(
        dir.path(),
        SimOptions {
            seconds: 4.0,
            rate_cam_hz: 1.0,
            ..Default::default()
        },
    );
    let imu = &seq.imu.as_ref().unwrap().samples;
    let gt = seq.groundtruth.as_ref().unwrap();
    // During the 1 s hover the gyro reads bias + white noise: its spread is sigma_c / sqrt(dt).
    let n = 180;
    let res: Vec<f64> = (0..n)
        .map(|k| imu[k].gyro.x - gt[k].gyro_bias.unwrap().x)
        .collect();
    let mean = res.iter().sum::<f64>() / n as f64;
    let sd = (res.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n as f64).sqrt();
    let want = 1.6968e-4 * 200f64.sqrt();
    assert!((sd / want - 1.0).abs() < 0.25, "gyro noise {sd} vs {want}");
    assert!(mean.abs() < 4.0 * want / (n as f64).sqrt());
    assert!(gt[0].gyro_bias.unwrap().norm() > 0.0);
    // Integration with the written biases stays within a few cm over 1 s despite the noise.
    assert!(integration_error(&seq, 300, 500) < 0.05);
}

fn marker_scene(marker: Vector3<f64>) -> Scene {
    let dark = Material {
        texture: 0,
        texels_per_m: 1.0,
        offset: (0.0, 0.0),
        gain: 0.0,
        bias: 20.0,
        panel_m: f64::INFINITY,
        salt: 0,
    };
    Scene {
        room: Aabb {
            min: Vector3::new(-10.0, -10.0, -10.0),
            max: Vector3::new(10.0, 10.0, 10.0),
        },
        room_faces: [dark; 6],
        boxes: Vec::new(),
        billboard: None,
        spheres: vec![Sphere {
            centre: marker,
            radius: 0.02,
            value: 220.0,
        }],
        textures: vec![Texture::procedural(1, 64)],
        wall_textures: 1,
    }
}

#[test]
fn markers_land_where_the_written_calibration_projects_them() {
    for (kind, cams) in [
        (CameraKind::Pinhole, euroc_stereo()),
        (CameraKind::Fisheye, fisheye_stereo()),
    ] {
        // The calibration as written to sensor.yaml and read back by the reader.
        let dir = tempfile::tempdir().unwrap();
        let seq = sim(
            dir.path(),
            SimOptions {
                seconds: 0.2,
                camera: kind,
                rate_cam_hz: 5.0,
                ..Default::default()
            },
        );
        let written = &seq.cam0.as_ref().unwrap().calib;
        let cam = Camera::from_calibration(written);
        let rig = CameraRig::new(&cams[0]);
        let body = Isometry3::from_parts(
            Translation3::new(0.3, -0.2, 1.0),
            UnitQuaternion::from_euler_angles(0.1, -0.2, 0.7),
        );
        let t_w_c = body * written.t_b_s;
        for (u, v, depth) in [
            (376.0, 240.0, 2.0),
            (60.0, 50.0, 2.5),
            (700.0, 430.0, 1.8),
            (200.0, 400.0, 3.0),
        ] {
            let ray = cam.unproject(&Vector2::new(u, v)).unwrap();
            let marker = t_w_c * nalgebra::Point3::from(ray * depth);
            let (img, _) = rig.render(
                &marker_scene(marker.coords),
                &[body],
                &Effects::default(),
                0,
                false,
            );
            let want = cam.project(&(t_w_c.inverse() * marker).coords).unwrap();
            // Intensity-weighted centroid of the marker's pixels.
            let (mut sw, mut su, mut sv) = (0.0, 0.0, 0.0);
            for (x, y, p) in img.enumerate_pixels() {
                let w = (p.0[0] as f64 - 20.0).max(0.0);
                sw += w;
                su += w * x as f64;
                sv += w * y as f64;
            }
            assert!(sw > 0.0, "{kind:?}: marker not drawn at {want:?}");
            let got = Vector2::new(su / sw, sv / sw);
            let err = (got - want).norm();
            assert!(
                err < 0.3,
                "{kind:?}: marker at {got:?}, calibration says {want:?} ({err} px)"
            );
        }
    }
}

#[test]
fn deterministic_readable_and_complete() {
    let run = |seed| {
        let dir = tempfile::tempdir().unwrap();
        let seq = sim(
            dir.path(),
            SimOptions {
                seconds: 0.5,
                seed,
                target: true,
                depth: true,
                photos: common::shared("data/images"),
                ..Default::default()
            },
        );
        let img = std::fs::read(&seq.cam0.as_ref().unwrap().frames[3].path).unwrap();
        let imu = std::fs::read_to_string(dir.path().join("mav0/imu0/data.csv")).unwrap();
        (dir, seq, img, imu)
    };
    if common::shared("data/images").is_none() {
        return;
    }
    let (dir, seq, img_a, imu_a) = run(5);
    let (_d2, _, img_b, imu_b) = run(5);
    let (_d3, _, img_c, imu_c) = run(6);
    assert!(
        img_a == img_b && imu_a == imu_b,
        "same seed must give the same sequence"
    );
    assert!(
        img_a != img_c && imu_a != imu_c,
        "another seed must give another sequence"
    );
    let s = seq.summary();
    assert_eq!((s.cam0_frames, s.stereo_pairs), (11, 11));
    assert_eq!(s.imu_samples, 101);
    assert!(s.groundtruth_has_biases && s.warnings.is_empty());
    // Target track and depth stream.
    let target = std::fs::read_to_string(dir.path().join("mav0/target0/data.csv")).unwrap();
    assert_eq!(target.lines().count(), 12);
    let depth_csv = std::fs::read_to_string(dir.path().join("mav0/depth0/data.csv")).unwrap();
    let first = depth_csv
        .lines()
        .nth(1)
        .unwrap()
        .split(',')
        .nth(1)
        .unwrap()
        .to_string();
    let depth = image::open(dir.path().join("mav0/depth0/data").join(first)).unwrap();
    let depth = depth.as_luma16().expect("16-bit depth");
    let centre = depth.get_pixel(376, 240).0[0];
    assert!((200..12000).contains(&centre), "depth {centre} mm");
    // The grey frames look like a textured room: real contrast, not flat.
    let img = image::load_from_memory(&img_a).unwrap().to_luma8();
    let mean = img.pixels().map(|p| p.0[0] as f64).sum::<f64>() / (752.0 * 480.0);
    let sd = (img
        .pixels()
        .map(|p| (p.0[0] as f64 - mean).powi(2))
        .sum::<f64>()
        / (752.0 * 480.0))
        .sqrt();
    assert!(
        sd > 15.0 && (40.0..220.0).contains(&mean),
        "mean {mean} sd {sd}"
    );
}

#[test]
fn recorded_trajectories_and_real_imu() {
    let Some(tum) = common::shared("data/imu/V1_01_full/groundtruth.tum") else {
        return;
    };
    let Some(v102) = common::shared("data/imu/V1_02_40s") else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let seq = sim(
        dir.path(),
        SimOptions {
            motion: MotionSource::Trajectory(tum.clone()),
            seconds: 6.0,
            rate_cam_hz: 1.0,
            ..Default::default()
        },
    );
    let recorded = rpeod::dataset::trajectory::read_tum(&tum).unwrap();
    let gt = seq.groundtruth.as_ref().unwrap();
    assert_eq!(gt[0].t_ns, recorded.stamps_ns[0]);
    // The smoothing spline follows the motion-capture poses to millimetres...
    for k in (0..1000).step_by(97) {
        let j = recorded
            .stamps_ns
            .binary_search(&gt[k].t_ns)
            .unwrap_or_else(|j| j);
        let d = (gt[k].pose.translation.vector - recorded.poses[j].translation.vector).norm();
        assert!(d < 0.01, "sample {k}: {d} m from the recording");
    }
    // ...while its accelerations stay physical (the IMU saw at most ~1 g of motion here).
    let imu = &seq.imu.as_ref().unwrap().samples;
    let max_f = imu.iter().map(|s| s.accel.norm()).fold(0.0, f64::max);
    assert!(max_f < 25.0, "specific force {max_f} m/s^2");

    // Real IMU copied sample for sample, cameras rendered along the real V1_02 ground truth.
    let gt_csv = v102.join("mav0/state_groundtruth_estimate0/data.csv");
    let dir = tempfile::tempdir().unwrap();
    let seq = sim(
        dir.path(),
        SimOptions {
            motion: MotionSource::Trajectory(gt_csv),
            imu_from: Some(v102.clone()),
            seconds: 3.0,
            rate_cam_hz: 2.0,
            ..Default::default()
        },
    );
    let real = EurocSequence::open(&v102, &ReadOptions::default()).unwrap();
    let copied = &seq.imu.as_ref().unwrap().samples;
    let start = real
        .imu
        .as_ref()
        .unwrap()
        .samples
        .iter()
        .position(|s| s.t_ns == copied[0].t_ns)
        .unwrap();
    assert_eq!(
        &real.imu.as_ref().unwrap().samples[start..start + copied.len()],
        &copied[..]
    );
    assert!(seq.groundtruth.as_ref().unwrap()[10].accel_bias.is_some());
    assert!(seq.cam0.as_ref().unwrap().frames.last().unwrap().t_ns <= copied.last().unwrap().t_ns);
    // An IMU from another recording does not cover the trajectory: refused, naming both spans.
    let dir = tempfile::tempdir().unwrap();
    let e = simulate(
        dir.path(),
        &SimOptions {
            motion: MotionSource::Trajectory(tum),
            imu_from: Some(v102),
            seconds: 2.0,
            rate_cam_hz: 1.0,
            ..Default::default()
        },
        &|_, _| {},
    )
    .unwrap_err()
    .to_string();
    assert!(
        e.contains("does not cover the start of the trajectory"),
        "{e}"
    );
}

#[test]
fn cli_simulate_writes_a_sequence_info_can_read() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("seq");
    let o = common::rpeod(&[
        "simulate",
        "--out",
        out.to_str().unwrap(),
        "--seconds",
        "0.3",
        "--scenario",
        "hall-hard",
        "--json",
    ]);
    let j = common::json(&o);
    assert_eq!(j["frames"], 7);
    let j = common::json(&common::rpeod(&["info", out.to_str().unwrap(), "--json"]));
    assert_eq!(j["stereo_pairs"], 7);
    assert_eq!(j["calibration"]["cam0"]["intrinsics"]["fx"], 458.654);
    let o = common::rpeod(&["simulate", "--out", out.to_str().unwrap(), "--seconds", "0"]);
    common::assert_clean_failure(&o, &["--seconds"]);
}

/// The target billboard is what it is for: the shared COCO YOLOv5n finds a person where the
/// target's ground truth projects into cam0.
#[test]
fn yolov5n_finds_the_simulated_target() {
    let Some(model) = common::shared("models/yolov5n/yolov5n.onnx") else {
        return;
    };
    let Some(photos) = common::shared("data/images") else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let opts = SimOptions {
        seconds: 2.0,
        target: true,
        rate_cam_hz: 2.0,
        photos: Some(photos),
        ..Default::default()
    };
    let seq = sim(dir.path(), opts);
    let cam = Camera::from_calibration(&seq.cam0.as_ref().unwrap().calib);
    let t_b_c = seq.cam0.as_ref().unwrap().calib.t_b_s;
    let gt = seq.groundtruth.as_ref().unwrap();
    let target: Vec<(i64, Vector3<f64>)> =
        std::fs::read_to_string(dir.path().join("mav0/target0/data.csv"))
            .unwrap()
            .lines()
            .skip(1)
            .map(|l| {
                let f: Vec<f64> = l.split(',').map(|x| x.parse().unwrap()).collect();
                (f[0] as i64, Vector3::new(f[1], f[2], f[3]))
            })
            .collect();
    let o = common::rpeod(&[
        "-q",
        "detect",
        "--model",
        model.to_str().unwrap(),
        "--json",
        dir.path().join("mav0/cam0/data").to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", common::stderr(&o));
    let (mut visible, mut found) = (0, 0);
    for line in common::stdout(&o).lines() {
        let j: serde_json::Value = serde_json::from_str(line).unwrap();
        let name = std::path::Path::new(j["image"].as_str().unwrap())
            .file_stem()
            .unwrap()
            .to_str()
            .unwrap()
            .to_string();
        let t: i64 = name.parse().unwrap();
        let p_w = target.iter().find(|(tt, _)| *tt == t).unwrap().1;
        let t_w_c = gt.iter().find(|s| s.t_ns == t).unwrap().pose * t_b_c;
        let Some(uv) = cam.project(&(t_w_c.inverse() * nalgebra::Point3::from(p_w)).coords) else {
            continue;
        };
        if !cam.in_image(&uv, 20.0) {
            continue;
        }
        visible += 1;
        let hit = j["detections"].as_array().unwrap().iter().any(|d| {
            let d: Vec<f64> = d
                .as_array()
                .unwrap()
                .iter()
                .map(|v| v.as_f64().unwrap())
                .collect();
            d[5] == 0.0
                && d[4] > 0.4
                && d[0] <= uv.x
                && uv.x <= d[2]
                && d[1] <= uv.y
                && uv.y <= d[3]
        });
        found += hit as usize;
    }
    println!("target visible in {visible} frames, a person detected on it in {found}");
    assert!(visible >= 3, "the target should be in view at the start");
    assert!(
        found * 10 >= visible * 8,
        "person found in {found} of {visible} frames"
    );
}

/// cam0 image of frame `k`.
fn cam0_image(seq: &EurocSequence, k: usize) -> image::GrayImage {
    let cam0 = seq.cam0.as_ref().unwrap();
    rpeod::dataset::euroc::load_image(&cam0.frames[k].path, Some(&cam0.calib)).unwrap()
}

/// Mean squared horizontal gradient (sharpness) and mean level of an image.
fn sharpness_and_level(img: &image::GrayImage) -> (f64, f64) {
    let (w, h) = img.dimensions();
    let (mut g, mut m) = (0.0, 0.0);
    for y in 0..h {
        for x in 0..w - 1 {
            let (a, b) = (
                img.get_pixel(x, y).0[0] as f64,
                img.get_pixel(x + 1, y).0[0] as f64,
            );
            g += (b - a).powi(2);
            m += a;
        }
    }
    let n = (h * (w - 1)) as f64;
    (g / n, m / n)
}

#[test]
fn dropped_frames_and_blackout_are_seeded_and_skip_both_cameras() {
    use rpeod::sim::{Blackout, Faults};
    let opts = |seed| SimOptions {
        seconds: 4.0,
        seed,
        rate_cam_hz: 10.0,
        faults: Faults {
            drop_frames: 0.3,
            blackout: Some(Blackout {
                start_s: 1.0,
                seconds: 1.0,
            }),
            ..Faults::default()
        },
        ..Default::default()
    };
    let stamps =
        |seq: &EurocSequence| -> Vec<i64> { seq.stereo_pairs.iter().map(|p| p.t_ns).collect() };
    let (d1, d2, d3) = (
        tempfile::tempdir().unwrap(),
        tempfile::tempdir().unwrap(),
        tempfile::tempdir().unwrap(),
    );
    let (a, b, c) = (
        sim(d1.path(), opts(5)),
        sim(d2.path(), opts(5)),
        sim(d3.path(), opts(6)),
    );
    let t0 = rpeod::sim::SIM_T0_NS;
    let sa = stamps(&a);
    // 41 frame times, 10 blacked out, about 30 % of the other 31 dropped.
    assert!((14..=28).contains(&sa.len()), "{} frames kept", sa.len());
    assert!(
        sa.iter()
            .all(|t| !(t0 + 1_000_000_000..t0 + 2_000_000_000).contains(t))
    );
    // Both cameras lose the same frames: every cam0 frame has its cam1 partner.
    assert_eq!(a.cam0.as_ref().unwrap().frames.len(), sa.len());
    assert_eq!(a.cam1.as_ref().unwrap().frames.len(), sa.len());
    assert_eq!(sa, stamps(&b), "same seed, same drops");
    assert_ne!(sa, stamps(&c), "another seed, other drops");
    assert_eq!(cam0_image(&a, 3), cam0_image(&b, 3));
    // Invalid requests are refused before anything is written.
    let mut bad = opts(1);
    bad.faults.drop_frames = 1.0;
    assert!(simulate(tempfile::tempdir().unwrap().path(), &bad, &|_, _| {}).is_err());
    assert!("3".parse::<Blackout>().is_err());
    assert!("3:-1".parse::<Blackout>().is_err());
    assert_eq!(
        "2.5:1".parse::<Blackout>().unwrap(),
        Blackout {
            start_s: 2.5,
            seconds: 1.0
        }
    );
}

#[test]
fn exposure_blurs_and_gain_drift_changes_the_brightness() {
    use rpeod::sim::Faults;
    let opts = |faults| SimOptions {
        motion: MotionSource::Scenario(Scenario::ViconFast),
        seconds: 6.0,
        noise: false,
        rate_cam_hz: 1.0,
        faults,
        ..Default::default()
    };
    let dirs: Vec<_> = (0..3).map(|_| tempfile::tempdir().unwrap()).collect();
    let clean = sim(dirs[0].path(), opts(Faults::default()));
    let blurred = sim(
        dirs[1].path(),
        opts(Faults {
            exposure_ms: 10.0,
            ..Faults::default()
        }),
    );
    let gained = sim(
        dirs[2].path(),
        opts(Faults {
            gain_drift: 0.3,
            ..Faults::default()
        }),
    );
    // In full flight (frames 3..6) the blur removes detail; the level stays.
    let mut ratios = Vec::new();
    for k in 3..7 {
        let (s0, m0) = sharpness_and_level(&cam0_image(&clean, k));
        let (s1, m1) = sharpness_and_level(&cam0_image(&blurred, k));
        assert!(s1 < 0.9 * s0, "frame {k}: sharpness {s1} vs {s0} unblurred");
        assert!(
            (m1 / m0 - 1.0).abs() < 0.03,
            "frame {k}: level {m1} vs {m0}"
        );
        let (_, mg) = sharpness_and_level(&cam0_image(&gained, k));
        ratios.push(mg / m0);
    }
    // The gain wanders within +-30 % (clipping aside) and is not a constant.
    assert!(
        ratios.iter().all(|r| (0.65..1.35).contains(r)),
        "{ratios:?}"
    );
    let spread = ratios.iter().cloned().fold(f64::MIN, f64::max)
        - ratios.iter().cloned().fold(f64::MAX, f64::min);
    assert!(spread > 0.03, "gain barely changes: {ratios:?}");
}
