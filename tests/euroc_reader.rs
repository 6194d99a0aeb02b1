//! Reading real EuRoC data (`shared/data/euroc/V1_01_micro`, `shared/data/imu/V1_02_40s`) and
//! round-tripping our own writer through the reader and the player.

mod common;

use common::{json, rpeod, shared, stderr};
use rpeod::calib::Distortion;
use rpeod::dataset::fixture::{FixtureSpec, write_fixture};
use rpeod::dataset::{EurocSequence, Event, Player, PlayerOptions, ReadOptions};

#[test]
fn v1_01_micro_library() {
    let Some(dir) = shared("data/euroc/V1_01_micro") else {
        return;
    };
    let seq = EurocSequence::open(&dir, &ReadOptions::default()).unwrap();
    let cam0 = seq.cam0.as_ref().unwrap();
    let cam1 = seq.cam1.as_ref().unwrap();
    assert_eq!(cam0.frames.len(), 95);
    assert_eq!(
        (cam1.listed_rows, cam1.frames.len(), cam1.missing_files),
        (99, 95, 4)
    );
    assert_eq!(seq.stereo_pairs.len(), 95);
    assert!(
        seq.stereo_pairs
            .iter()
            .all(|p| cam0.frames[p.left].t_ns == cam1.frames[p.right].t_ns)
    );
    assert_eq!(seq.warnings.len(), 1, "{:?}", seq.warnings);
    assert!(seq.warnings[0].contains("cam1/data.csv") && seq.warnings[0].contains("4 of 99"));

    // Calibration exactly as in the YAML files.
    let c = &cam0.calib;
    assert_eq!((c.width, c.height, c.rate_hz), (752, 480, 20.0));
    assert_eq!(
        (
            c.intrinsics.fx,
            c.intrinsics.fy,
            c.intrinsics.cx,
            c.intrinsics.cy
        ),
        (458.654, 457.296, 367.215, 248.375)
    );
    assert_eq!(
        c.distortion,
        Distortion::RadialTangential {
            k1: -0.28340811,
            k2: 0.07395907,
            p1: 0.00019359,
            p2: 1.76187114e-05
        }
    );
    let t = c.t_b_s.translation.vector;
    assert!(
        (t - nalgebra::Vector3::new(-0.0216401454975, -0.064676986768, 0.00981073058949)).norm()
            < 1e-12
    );
    // The stereo baseline between the two cameras is EuRoC's ~0.11 m.
    let baseline = (cam1.calib.t_b_s.translation.vector - t).norm();
    assert!((baseline - 0.110).abs() < 0.002, "{baseline}");
    assert_eq!(cam1.calib.intrinsics.fx, 457.587);

    let imu = seq.imu.as_ref().unwrap();
    let ic = imu.calib.as_ref().unwrap();
    assert_eq!(ic.rate_hz, 200.0);
    assert_eq!(
        (
            ic.gyro_noise_density,
            ic.gyro_random_walk,
            ic.accel_noise_density,
            ic.accel_random_walk
        ),
        (1.6968e-04, 1.9393e-05, 2.0e-3, 3.0e-3)
    );
    let s = seq.summary();
    assert!((s.imu_rate_hz - 200.0).abs() < 0.5, "{}", s.imu_rate_hz);
    assert!((s.duration_s - 4.7).abs() < 1e-6);
    assert_eq!(s.groundtruth_rows, 999);
    assert!(s.has_groundtruth && s.groundtruth_has_biases);
    assert_eq!(s.body.as_deref(), Some("Asctec Firefly MAV"));

    // The first frame decodes at the calibrated size.
    let img = rpeod::dataset::euroc::load_image(&cam0.frames[0].path, Some(c)).unwrap();
    assert_eq!(img.dimensions(), (752, 480));
}

#[test]
fn v1_01_micro_cli_info() {
    let Some(dir) = shared("data/euroc/V1_01_micro") else {
        return;
    };
    let o = rpeod(&["info", dir.to_str().unwrap(), "--json"]);
    let j = json(&o);
    assert_eq!(j["cam0_frames"], 95);
    assert_eq!(j["stereo_pairs"], 95);
    assert_eq!(j["imu_samples"], 29120);
    assert!((j["imu_rate_hz"].as_f64().unwrap() - 200.0).abs() < 0.5);
    assert!((j["duration_s"].as_f64().unwrap() - 4.7).abs() < 1e-6);
    assert_eq!(j["has_groundtruth"], true);
    assert_eq!(j["calibration"]["cam0"]["intrinsics"]["fx"], 458.654);
    assert_eq!(
        j["calibration"]["cam0"]["distortion"]["model"],
        "radial-tangential"
    );
    assert_eq!(j["calibration"]["imu"]["accel_random_walk"], 3.0e-3);
    assert_eq!(
        j["calibration"]["cam1"]["t_b_s"].as_array().unwrap().len(),
        16
    );
    // The orphan cam1 rows are warned about exactly once.
    let err = stderr(&o);
    assert_eq!(err.matches("WARN").count(), 1, "{err}");
    assert!(err.contains("4 of 99 rows"), "{err}");

    // Text output, and the mav0 folder itself is accepted too; --verify decodes all 190 images.
    let o = rpeod(&["info", dir.join("mav0").to_str().unwrap(), "--verify"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let out = common::stdout(&o);
    assert!(
        out.contains("95 pairs") && out.contains("200.0 Hz"),
        "{out}"
    );
}

#[test]
fn imu_only_sequence() {
    let Some(dir) = shared("data/imu/V1_02_40s") else {
        return;
    };
    let j = json(&rpeod(&["info", dir.to_str().unwrap(), "--json"]));
    assert_eq!(j["cam0_frames"], 0);
    assert!((j["imu_rate_hz"].as_f64().unwrap() - 200.0).abs() < 1.0);
    assert!((j["duration_s"].as_f64().unwrap() - 40.0).abs() < 0.1);
    assert_eq!(j["has_groundtruth"], true);
}

#[test]
fn writer_reader_player_round_trip() {
    let dir = tempfile::tempdir().unwrap();
    let spec = FixtureSpec {
        seconds: 1.0,
        ..Default::default()
    };
    let counts = write_fixture(dir.path(), &spec).unwrap();
    assert_eq!((counts.frames, counts.imu_samples), (21, 201));
    let seq = EurocSequence::open(dir.path(), &ReadOptions::default()).unwrap();
    assert!(seq.warnings.is_empty());
    assert_eq!(seq.stereo_pairs.len(), 21);
    let cam = &seq.cam0.as_ref().unwrap().calib;
    assert_eq!((cam.width, cam.height), (spec.width, spec.height));
    let gt = seq.groundtruth.as_ref().unwrap();
    assert_eq!(gt.len(), 201);
    // Written values survive the text round trip exactly ({:?} prints shortest round-trip floats).
    let (pose, vel, _, _) = rpeod::dataset::fixture::helix(0.5);
    let mid = &gt[100];
    assert_eq!(mid.t_ns, spec.t0_ns + 500_000_000);
    assert!((mid.pose.translation.vector - pose.translation.vector).norm() < 1e-15);
    assert!((mid.velocity.unwrap() - vel).norm() < 1e-15);

    // An optional leica0 stream is read when present.
    let leica = dir.path().join("mav0/leica0");
    std::fs::create_dir_all(&leica).unwrap();
    std::fs::write(
        leica.join("data.csv"),
        "#timestamp [ns],p_RS_R_x [m],p_RS_R_y [m],p_RS_R_z [m]\n1000000000000,1.0,2.0,3.0\n1000050000000,1.1,2.0,3.0\n",
    )
    .unwrap();
    let with_leica = EurocSequence::open(dir.path(), &ReadOptions::default()).unwrap();
    assert_eq!(with_leica.summary().leica_rows, 2);
    assert_eq!(with_leica.leica.as_ref().unwrap()[1].1.x, 1.1);

    // The player merges by time, IMU before a frame of the same timestamp.
    let events: Vec<Event> = Player::new(&seq, PlayerOptions::default())
        .map(Result::unwrap)
        .collect();
    assert_eq!(events.len(), 21 + 201);
    assert!(events.windows(2).all(|w| w[0].t_ns() <= w[1].t_ns()));
    assert!(matches!(events[0], Event::Imu(_)) && matches!(events[1], Event::Frame(_)));
    let Event::Frame(f) = &events[1] else {
        unreachable!()
    };
    assert_eq!(f.t_ns, events[0].t_ns());
    assert_eq!(f.cam0.dimensions(), (spec.width, spec.height));
    assert!(f.cam1.is_some());

    // Real-time pacing: 0.5 s of data at 1x takes at least ~0.5 s; at 4x about a quarter.
    let short = FixtureSpec {
        seconds: 0.5,
        ..Default::default()
    };
    let dir2 = tempfile::tempdir().unwrap();
    write_fixture(dir2.path(), &short).unwrap();
    let seq2 = EurocSequence::open(dir2.path(), &ReadOptions::default()).unwrap();
    for (speed, min_s) in [(1.0, 0.49), (4.0, 0.12)] {
        let opts = PlayerOptions {
            speed,
            load_images: false,
            ..Default::default()
        };
        let start = std::time::Instant::now();
        assert_eq!(Player::new(&seq2, opts).count(), 11 + 101);
        let el = start.elapsed().as_secs_f64();
        assert!(
            el >= min_s,
            "speed {speed}: replay took {el} s, expected at least {min_s}"
        );
    }
}

#[test]
fn demo_runs() {
    let o = rpeod(&[]);
    assert!(o.status.success(), "{}", stderr(&o));
    let out = common::stdout(&o);
    assert!(out.contains("time-ordered: true"), "{out}");
    assert!(out.contains("stereo VIO: initialised"), "{out}");
}
