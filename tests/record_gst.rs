//! `rpeod record` from live `gst:` sources, 5 s: two pipelines play a simulated flight's cam0
//! and cam1 PNGs at 20 Hz in real time on one base time (`[source] replay_start_mono_ns`), while
//! `tools/fake_autopilot.py` streams the flight's IMU as HIGHRES_IMU from the same instant. The
//! folder must pass `rpeod info --verify`, hold 100 frames within 3 %, pair >= 95 % of the
//! frames within 1 ms (`[source] stereo_tolerance_ns`), and its IMU must run within 1 % of
//! 200 Hz (every sample comes after the first TIMESYNC answer: before it they are dropped).
//!
//! Needs the cargo feature `gstreamer` and python3 with pymavlink; skips with a reason
//! otherwise, unless `RPEOD_REQUIRE_GSTREAMER` (CI's gstreamer step) or `RPEOD_REQUIRE_SHARED`
//! forbids it. No shared data: the flight is untextured.

mod common;
#[path = "common/live.rs"]
mod live;

use std::path::Path;
use std::process::Command;

use live::{f, free_udp_port, gstreamer_or_skip, numbered_pipeline, skip_or_panic};
use rpeod::sim::{SimOptions, simulate};

const REPO: &str = env!("CARGO_MANIFEST_DIR");

/// Rows of `csv` after its header, split on commas; the file must end on a whole row.
fn rows(csv: &Path) -> Vec<Vec<String>> {
    let text = std::fs::read_to_string(csv).unwrap();
    assert!(text.ends_with('\n'), "{} ends mid-row", csv.display());
    text.lines()
        .filter(|l| !l.starts_with('#'))
        .map(|l| l.split(',').map(str::to_string).collect())
        .collect()
}

#[test]
fn record_two_gst_pipelines_and_the_mavlink_imu_for_5_s() {
    if !gstreamer_or_skip() {
        return;
    }
    let Some(python) = common::python_with_pymavlink() else {
        skip_or_panic("no python with pymavlink (see .ci/run, or set RPEOD_PYTHON)");
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let hz = 20;
    let seq = dir.path().join("seq");
    simulate(
        &seq,
        &SimOptions {
            seconds: 10.0,
            rate_cam_hz: hz as f64,
            photos: None,
            ..SimOptions::default()
        },
        &|_, _| {},
    )
    .unwrap();
    live::even_frames(&seq, hz);
    let numbered = dir.path().join("numbered");
    let url0 = numbered_pipeline(&seq, "cam0", &numbered, hz);
    let url1 = numbered_pipeline(&seq, "cam1", &numbered, hz);

    // One time origin, 3 s from now: the pipelines' base time and the fake's IMU epoch (rpeod
    // opens the pipelines and the link, TIMESYNC converges meanwhile).
    let epoch = rpeod::link::clock::monotonic_ns() + 3_000_000_000;
    let cfg = dir.path().join("config.toml");
    std::fs::write(&cfg, format!("[source]\nreplay_start_mono_ns = {epoch}\n")).unwrap();
    let port = free_udp_port();
    let out = dir.path().join("rec");
    let rpeod = Command::new(env!("CARGO_BIN_EXE_rpeod"))
        .args(["--config", cfg.to_str().unwrap(), "record"])
        .args(["--camera", &url0, "--camera", &url1])
        .args(["--imu", "mavlink"])
        .args(["--mavlink", &format!("udpin:127.0.0.1:{port}")])
        .args(["--out", out.to_str().unwrap(), "--duration", "5"])
        .env_remove("RUST_LOG")
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let fake = Command::new(&python)
        .arg(Path::new(REPO).join("tools/fake_autopilot.py"))
        .args(["--port", &port.to_string(), "--duration", "10"])
        .args(["--sequence", seq.to_str().unwrap()])
        .args(["--imu-epoch-mono-ns", &epoch.to_string()])
        .output()
        .unwrap();
    let o = rpeod.wait_with_output().unwrap();
    let log = common::stderr(&o);
    assert!(
        fake.status.success(),
        "fake autopilot failed:\n{}\nrpeod:\n{log}",
        common::stderr(&fake)
    );
    assert!(o.status.success(), "rpeod record failed:\n{log}");
    assert!(!log.contains("panicked"), "{log}");
    let r: serde_json::Value = serde_json::from_str(common::stdout(&o).trim())
        .unwrap_or_else(|e| panic!("not JSON ({e}): {}\n{log}", common::stdout(&o)));
    println!("rpeod record: {r}");

    // rpeod's own reader accepts the folder.
    let info = common::rpeod(&["info", "--verify", out.to_str().unwrap()]);
    assert!(
        info.status.success(),
        "rpeod info --verify:\n{}{}",
        common::stdout(&info),
        common::stderr(&info)
    );

    // 5 s of 20 Hz stereo: 100 pairs within 3 %.
    let mav0 = out.join("mav0");
    let cam0 = rows(&mav0.join("cam0/data.csv"));
    let cam1 = rows(&mav0.join("cam1/data.csv"));
    let frames = cam0.len() as f64;
    assert!(
        (frames - 100.0).abs() <= 3.0,
        "{frames} frames in 5 s at 20 Hz"
    );
    assert_eq!(f(&r, "frames"), frames);
    // Pairs: cam1 is written only with its partner (the pair's time), and what did not pair
    // within the 1 ms tolerance is counted by side; both count against the 95 %.
    assert_eq!(
        cam0.iter().map(|r| &r[0]).collect::<Vec<_>>(),
        cam1.iter().map(|r| &r[0]).collect::<Vec<_>>()
    );
    let paired = frames + f(&r, "frames_before_imu");
    let unpaired = f(&r, "unpaired");
    let share = paired / (paired + unpaired);
    println!("stereo: {paired} pairs, {unpaired} frames without a partner ({share:.3})");
    assert!(share >= 0.95, "{paired} pairs, {unpaired} unpaired");
    assert_eq!(f(&r, "undecodable") + f(&r, "reopens"), 0.0, "{r}");

    // The IMU: 200 Hz within 1 % over the recording (every sample after the first TIMESYNC).
    let imu = rows(&mav0.join("imu0/data.csv"));
    let t: Vec<i64> = imu.iter().map(|r| r[0].parse().unwrap()).collect();
    assert!(t.windows(2).all(|w| w[0] < w[1]));
    let span = (t[t.len() - 1] - t[0]) as f64 * 1e-9;
    let rate = (t.len() - 1) as f64 / span;
    println!("IMU: {} samples over {span:.3} s = {rate:.2} Hz", t.len());
    assert!(span >= 4.5, "{span} s of IMU");
    assert!((rate - 200.0).abs() <= 2.0, "IMU at {rate} Hz");
    let first_timesync = f(&r["imu"], "first_timesync_mono_ns");
    assert!(first_timesync < t[0] as f64, "TIMESYNC before the IMU: {r}");
    // The camera stamps: the pipelines' PTS on their base time, 50 ms apart, within the IMU.
    let c: Vec<i64> = cam0.iter().map(|r| r[0].parse().unwrap()).collect();
    assert!(
        c.iter().all(|t| (t - epoch) % 50_000_000 == 0),
        "{:?}",
        &c[..3]
    );
    // (The first IMU stamp carries the TIMESYNC offset's error, well under 5 ms.)
    assert!(c[0] >= t[0] - 5_000_000 && c[c.len() - 1] <= t[t.len() - 1] + 50_000_000);
}
