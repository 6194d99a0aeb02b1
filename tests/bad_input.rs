//! Bad input must end in a clear error naming the file (and line), exit code 2, never a panic;
//! or, where a live system must go on, a logged skip.

mod common;

use std::path::{Path, PathBuf};

use common::{assert_clean_failure, rpeod, stderr};
use rpeod::dataset::fixture::{FixtureSpec, write_fixture};
use rpeod::dataset::{EurocSequence, Player, PlayerOptions, ReadOptions};

fn fixture() -> (tempfile::TempDir, PathBuf) {
    let dir = tempfile::tempdir().unwrap();
    let seq = dir.path().join("seq");
    write_fixture(
        &seq,
        &FixtureSpec {
            seconds: 0.5,
            ..Default::default()
        },
    )
    .unwrap();
    (dir, seq)
}

/// Replaces line `line` (1-based) of a file.
fn set_line(path: &Path, line: usize, text: &str) {
    let content = std::fs::read_to_string(path).unwrap();
    let mut lines: Vec<String> = content.lines().map(str::to_string).collect();
    lines[line - 1] = text.to_string();
    std::fs::write(path, lines.join("\n") + "\n").unwrap();
}

fn line_of(path: &Path, line: usize) -> String {
    std::fs::read_to_string(path)
        .unwrap()
        .lines()
        .nth(line - 1)
        .unwrap()
        .to_string()
}

fn info(seq: &Path) -> std::process::Output {
    rpeod(&["info", seq.to_str().unwrap()])
}

#[test]
fn missing_folder_and_missing_mav0() {
    let dir = tempfile::tempdir().unwrap();
    let o = info(&dir.path().join("nope"));
    assert_clean_failure(&o, &["nope", "no such file"]);
    let o = info(dir.path());
    assert_clean_failure(&o, &["no `mav0` folder"]);
    std::fs::create_dir(dir.path().join("mav0")).unwrap();
    assert_clean_failure(&info(dir.path()), &["holds none of"]);
}

#[test]
fn truncated_csv_row() {
    let (_d, seq) = fixture();
    let csv = seq.join("mav0/imu0/data.csv");
    set_line(&csv, 7, "1000030000000,0.1,0.2");
    assert_clean_failure(
        &info(&seq),
        &[
            "imu0/data.csv:7",
            "expected 7 comma-separated fields, found 3",
        ],
    );
}

#[test]
fn non_numeric_values() {
    let (_d, seq) = fixture();
    let csv = seq.join("mav0/imu0/data.csv");
    let row = line_of(&csv, 12).replacen(",", ",abc,", 1);
    let fields: Vec<&str> = row.split(',').take(7).collect();
    set_line(&csv, 12, &fields.join(","));
    assert_clean_failure(&info(&seq), &["imu0/data.csv:12", "`abc` is not a number"]);

    let (_d, seq) = fixture();
    let csv = seq.join("mav0/cam0/data.csv");
    set_line(&csv, 3, "12x45,foo.png");
    assert_clean_failure(
        &info(&seq),
        &["cam0/data.csv:3", "not an integer timestamp"],
    );

    let (_d, seq) = fixture();
    let csv = seq.join("mav0/state_groundtruth_estimate0/data.csv");
    let row = line_of(&csv, 5).replacen(",", ",,", 1);
    set_line(&csv, 5, &row);
    assert_clean_failure(&info(&seq), &["state_groundtruth_estimate0/data.csv:5"]);
}

#[test]
fn non_increasing_timestamps() {
    let (_d, seq) = fixture();
    let csv = seq.join("mav0/imu0/data.csv");
    let (a, b) = (line_of(&csv, 20), line_of(&csv, 21));
    set_line(&csv, 20, &b);
    set_line(&csv, 21, &a);
    assert_clean_failure(&info(&seq), &["imu0/data.csv:21", "strictly increase"]);

    let (_d, seq) = fixture();
    let csv = seq.join("mav0/cam1/data.csv");
    let a = line_of(&csv, 2);
    set_line(&csv, 3, &a);
    assert_clean_failure(&info(&seq), &["cam1/data.csv:3", "strictly increase"]);
}

#[test]
fn nan_imu_is_an_error_or_a_logged_skip() {
    let (d, seq) = fixture();
    let csv = seq.join("mav0/imu0/data.csv");
    let t = line_of(&csv, 9).split(',').next().unwrap().to_string();
    set_line(&csv, 9, &format!("{t},0.1,NaN,0.0,0.1,0.2,9.8"));
    assert_clean_failure(&info(&seq), &["imu0/data.csv:9", "not a finite number"]);

    let cfg = d.path().join("skip.toml");
    std::fs::write(&cfg, "[dataset]\nskip_invalid_imu = true\n").unwrap();
    let o = rpeod(&[
        "--config",
        cfg.to_str().unwrap(),
        "info",
        seq.to_str().unwrap(),
        "--json",
    ]);
    let j = common::json(&o);
    assert_eq!(j["imu_samples"], 100);
    assert_eq!(j["imu_rows_skipped"], 1);
    assert!(stderr(&o).contains("1 rows with non-finite values skipped (first: line 9)"));
}

#[test]
fn unreadable_png() {
    let (_d, seq) = fixture();
    let cam0 = EurocSequence::open(&seq, &ReadOptions::default()).unwrap();
    let victim = cam0.cam0.as_ref().unwrap().frames[3].path.clone();
    std::fs::write(&victim, b"\x89PNG\r\n\x1a\n this is not a png").unwrap();
    // `info` indexes without decoding; `--verify` decodes and names the file.
    assert!(info(&seq).status.success());
    let o = rpeod(&["info", seq.to_str().unwrap(), "--verify"]);
    let name = victim.file_name().unwrap().to_str().unwrap();
    assert_clean_failure(&o, &[name, "cannot decode image"]);

    // The player reports the bad frame and goes on with the rest.
    let seq = EurocSequence::open(&seq, &ReadOptions::default()).unwrap();
    let items: Vec<_> = Player::new(&seq, PlayerOptions::default()).collect();
    let errors: Vec<_> = items.iter().filter_map(|r| r.as_ref().err()).collect();
    assert_eq!(errors.len(), 1);
    assert!(errors[0].to_string().contains(name));
    assert_eq!(items.len(), 11 + 101);

    // A PNG of the wrong size is refused with both sizes named.
    image::GrayImage::new(10, 10).save(&victim).unwrap();
    let o = rpeod(&["info", seq.root.to_str().unwrap(), "--verify"]);
    assert_clean_failure(&o, &[name, "10x10", "376x240"]);
}

#[test]
fn bad_sensor_yaml_names_the_key() {
    let (_d, seq) = fixture();
    let yaml = seq.join("mav0/cam0/sensor.yaml");
    let text = std::fs::read_to_string(&yaml).unwrap();
    let text: String = text
        .lines()
        .filter(|l| !l.starts_with("intrinsics"))
        .map(|l| format!("{l}\n"))
        .collect();
    std::fs::write(&yaml, text).unwrap();
    assert_clean_failure(
        &info(&seq),
        &["cam0/sensor.yaml", "`intrinsics`", "missing"],
    );
    std::fs::remove_file(&yaml).unwrap();
    assert_clean_failure(&info(&seq), &["cam0/sensor.yaml", "missing"]);
}

#[test]
fn bad_config() {
    let (d, seq) = fixture();
    let cfg = d.path().join("bad.toml");
    std::fs::write(&cfg, "[source]\nspeed = 1.0\nsped = 2.0\n").unwrap();
    let o = rpeod(&[
        "--config",
        cfg.to_str().unwrap(),
        "info",
        seq.to_str().unwrap(),
    ]);
    assert_clean_failure(&o, &["bad.toml", "sped", "line 3"]);
    std::fs::write(&cfg, "[eval]\nmax_diff_s = -1.0\n").unwrap();
    let o = rpeod(&[
        "--config",
        cfg.to_str().unwrap(),
        "info",
        seq.to_str().unwrap(),
    ]);
    assert_clean_failure(&o, &["bad.toml", "eval.max_diff_s"]);
    // The online calibration's keys are validated too.
    for (toml, key) in [
        ("time_offset_s = 2.0", "estimator.time_offset_s"),
        ("extrinsic_prior_deg = 0.0", "estimator.extrinsic_prior_deg"),
        (
            "time_offset_prior_s = -1.0",
            "estimator.time_offset_prior_s",
        ),
    ] {
        std::fs::write(&cfg, format!("[estimator]\n{toml}\n")).unwrap();
        let o = rpeod(&[
            "--config",
            cfg.to_str().unwrap(),
            "info",
            seq.to_str().unwrap(),
        ]);
        assert_clean_failure(&o, &["bad.toml", key]);
    }
    let o = rpeod(&[
        "--config",
        d.path().join("none.toml").to_str().unwrap(),
        "info",
        seq.to_str().unwrap(),
    ]);
    assert_clean_failure(&o, &["none.toml"]);
    // The shipped config is accepted by every subcommand.
    let shipped = concat!(env!("CARGO_MANIFEST_DIR"), "/config.toml");
    assert!(
        rpeod(&["--config", shipped, "info", seq.to_str().unwrap()])
            .status
            .success()
    );
}

#[test]
fn bad_trajectories() {
    let (d, seq) = fixture();
    let gt = seq.join("mav0/state_groundtruth_estimate0/data.csv");
    let est = d.path().join("est.tum");
    std::fs::write(&est, "1000.0 0 0 0 0 0 0 1\n1000.1 0 0 0 0 0 zero 1\n").unwrap();
    let o = rpeod(&[
        "eval",
        "--gt",
        gt.to_str().unwrap(),
        "--est",
        est.to_str().unwrap(),
    ]);
    assert_clean_failure(&o, &["est.tum:2", "`zero`"]);
    // Nothing within the tolerance: say so, with both time ranges.
    std::fs::write(
        &est,
        "5.0 0 0 0 0 0 0 1\n5.1 1 0 0 0 0 0 1\n5.2 1 1 0 0 0 0 1\n",
    )
    .unwrap();
    let o = rpeod(&[
        "eval",
        "--gt",
        gt.to_str().unwrap(),
        "--est",
        est.to_str().unwrap(),
    ]);
    assert_clean_failure(&o, &["no timestamps", "time offset"]);
    std::fs::write(&est, "").unwrap();
    let o = rpeod(&[
        "eval",
        "--gt",
        gt.to_str().unwrap(),
        "--est",
        est.to_str().unwrap(),
    ]);
    assert_clean_failure(&o, &["est.tum", "empty"]);
    // A sequence folder is accepted as ground truth and evaluated against its own ground truth.
    let o = rpeod(&[
        "eval",
        "--gt",
        seq.to_str().unwrap(),
        "--est",
        gt.to_str().unwrap(),
        "--json",
    ]);
    assert!(common::json(&o)["ate_rmse_m"].as_f64().unwrap() < 1e-12);
}

/// Live cameras without a camera (no CI machine has one): every path that can be taken without
/// a device ends in a clean message naming the URL, device or file.
#[test]
fn live_cameras_without_a_device() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path().to_str().unwrap();
    let o = rpeod(&["devices", "--dir", d]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(
        common::stdout(&o).starts_with("no V4L2 devices"),
        "{}",
        common::stdout(&o)
    );
    let o = rpeod(&["devices", "--dir", d, "--json"]);
    assert_eq!(common::stdout(&o).trim(), "[]");

    let mav = ["--mavlink", "udpout:127.0.0.1:9"];
    let o = rpeod(
        &[
            &["run", "--camera", "v4l2:/dev/video0?format=RGB3"][..],
            &mav,
        ]
        .concat(),
    );
    assert_clean_failure(&o, &["format=RGB3", "GREY"]);
    // A calibration is needed before any device is touched.
    let o = rpeod(&[&["run", "--camera", "v4l2:/dev/video0"][..], &mav].concat());
    assert_clean_failure(&o, &["--camchain"]);

    let chain = dir.path().join("camchain.yaml");
    std::fs::write(
        &chain,
        "cam0:\n  T_cam_imu: [[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]\n  camera_model: pinhole\n  \
         distortion_coeffs: [0, 0, 0, 0]\n  distortion_model: radtan\n  \
         intrinsics: [400, 400, 320, 240]\n  resolution: [640, 480]\n  timeshift_cam_imu: 0.0\n",
    )
    .unwrap();
    let imu = dir.path().join("imu.yaml");
    std::fs::write(
        &imu,
        "accelerometer_noise_density: 0.002\naccelerometer_random_walk: 0.0004\n\
         gyroscope_noise_density: 0.0002\ngyroscope_random_walk: 0.00003\nupdate_rate: 200.0\n",
    )
    .unwrap();
    let absent = dir.path().join("video7");
    let url = format!("v4l2:{}", absent.display());
    let cal = [
        "--camchain",
        chain.to_str().unwrap(),
        "--imu-yaml",
        imu.to_str().unwrap(),
    ];
    let o = rpeod(&[&cal[..], &["run", "--camera", &url], &mav].concat());
    assert_clean_failure(&o, &["video7", "cannot open"]);
    let out = dir.path().join("rec");
    let o = rpeod(&[
        "record",
        "--camera",
        &url,
        "--out",
        out.to_str().unwrap(),
        "--duration",
        "1",
    ]);
    assert_clean_failure(&o, &["video7", "cannot open"]);
    assert!(!out.join("mav0").exists());
}

/// A live depth stream (`[source] depth`) pairs with frames on our clock only: with a replay on
/// the recording's clock it is refused at start naming the keys, before any device is opened;
/// a bad depth tolerance names its key.
#[test]
fn live_depth_with_a_replay_on_the_recording_clock_is_refused() {
    let (dir, seq) = fixture();
    let cfg = dir.path().join("config.toml");
    std::fs::write(
        &cfg,
        "[source]\ndepth = \"v4l2:/dev/video8?format=Z16\"\n[service]\nodometry = \"ground-truth\"\n",
    )
    .unwrap();
    let source = format!("euroc:{}", seq.display());
    let o = rpeod(&[
        "--config",
        cfg.to_str().unwrap(),
        "run",
        "--source",
        &source,
        "--duration",
        "1",
    ]);
    assert_clean_failure(
        &o,
        &["[source] depth", "kind = \"camera\"", "imu = \"mavlink\""],
    );
    std::fs::write(&cfg, "[source]\ndepth_tolerance_ns = -1\n").unwrap();
    let o = rpeod(&[
        "--config",
        cfg.to_str().unwrap(),
        "run",
        "--source",
        &source,
    ]);
    assert_clean_failure(&o, &["source.depth_tolerance_ns", ">= 0"]);
}
