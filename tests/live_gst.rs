//! `gst:` cameras end to end, live: two GStreamer pipelines play a simulated flight's cam0 and
//! cam1 PNGs at 20 Hz in real time (`multifilesrc ! pngdec ! videoconvert ! clocksync`) while
//! `tools/fake_autopilot.py` streams the flight's IMU as HIGHRES_IMU; `rpeod run --camera gst:..
//! --camera gst:..` must track the ground truth as the replayed MAVLink-IMU test does.
//!
//! Needs the cargo feature `gstreamer` (the system's GStreamer with plugins-base and -good),
//! python3 with pymavlink and the shared photos; skips with a reason otherwise, unless
//! `RPEOD_REQUIRE_GSTREAMER` (CI's gstreamer step) or `RPEOD_REQUIRE_SHARED` forbids it.

mod common;

use std::io::Read as _;
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use rpeod::sim::{SimOptions, simulate};

const REPO: &str = env!("CARGO_MANIFEST_DIR");
const REQUIRE_GSTREAMER_ENV: &str = "RPEOD_REQUIRE_GSTREAMER";

fn set(var: &str) -> bool {
    std::env::var_os(var).is_some_and(|v| !v.is_empty() && v != "0")
}

/// Whether the `gst:` cameras are built; prints why not (or panics where skipping is refused).
fn gstreamer_or_skip() -> bool {
    if cfg!(feature = "gstreamer") {
        return true;
    }
    let msg = "rpeod built without the `gstreamer` feature \
               (cargo test --release --features gstreamer --test live_gst)";
    if set(REQUIRE_GSTREAMER_ENV) {
        panic!("{msg}, and {REQUIRE_GSTREAMER_ENV} forbids skipping");
    }
    eprintln!("SKIPPED: {msg}");
    false
}

fn skip_or_panic(msg: &str) {
    if set(common::REQUIRE_SHARED_ENV) || set(REQUIRE_GSTREAMER_ENV) {
        panic!("{msg}, and the RPEOD_REQUIRE_* environment forbids skipping");
    }
    eprintln!("SKIPPED: {msg}");
}

fn f(j: &serde_json::Value, k: &str) -> f64 {
    j[k].as_f64()
        .unwrap_or_else(|| panic!("`{k}` missing in {j}"))
}

/// Times (ns) of a sequence's `mav0/<stream>/data.csv`, in file order.
fn stream_rows(seq: &Path, stream: &str) -> Vec<(i64, String)> {
    std::fs::read_to_string(seq.join("mav0").join(stream).join("data.csv"))
        .unwrap()
        .lines()
        .filter(|l| !l.starts_with('#') && !l.trim().is_empty())
        .map(|l| {
            let (t, name) = l.split_once(',').unwrap();
            (t.trim().parse().unwrap(), name.trim().to_string())
        })
        .collect()
}

/// `multifilesrc` reads numbered files: `dir/<cam>/000000.png ..` linked to the flight's PNGs
/// in time order. Returns the `gst:` URL playing them at `hz` in real time.
fn numbered_pipeline(seq: &Path, cam: &str, dir: &Path, hz: u32) -> String {
    let out = dir.join(cam);
    std::fs::create_dir_all(&out).unwrap();
    let rows = stream_rows(seq, cam);
    for (k, (_, name)) in rows.iter().enumerate() {
        let src = seq.join("mav0").join(cam).join("data").join(name);
        std::os::unix::fs::symlink(src, out.join(format!("{k:06}.png"))).unwrap();
    }
    format!(
        "gst:multifilesrc location={}/%06d.png index=0 stop-index={} \
         caps=image/png,framerate={hz}/1 ! pngdec ! videoconvert ! clocksync",
        out.display(),
        rows.len() - 1
    )
}

fn free_udp_port() -> u16 {
    std::net::UdpSocket::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// The rig's closing line: `cameras: F frames from B buffers, U undecodable, P unpaired, R
/// reopenings`, as numbers.
fn rig_counts(log: &str) -> Option<[u64; 5]> {
    let line = log.lines().rev().find(|l| l.contains("cameras: "))?;
    let rest = &line[line.find("cameras: ")? + 9..];
    let nums: Vec<u64> = rest
        .split(|c: char| !c.is_ascii_digit())
        .filter(|s| !s.is_empty())
        .filter_map(|s| s.parse().ok())
        .collect();
    nums.try_into().ok()
}

#[test]
fn two_gst_pipelines_and_a_fake_autopilot_fly_the_simulated_flight() {
    if !gstreamer_or_skip() {
        return;
    }
    let Some(python) = common::python_with_pymavlink() else {
        skip_or_panic("no python with pymavlink (see .ci/run, or set RPEOD_PYTHON)");
        return;
    };
    let Some(photos) = common::shared("data/images") else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let seconds = 12.0;
    let hz = 20;
    let seq = dir.path().join("seq");
    let opts = SimOptions {
        seconds,
        rate_cam_hz: hz as f64,
        photos: Some(photos),
        ..SimOptions::default()
    };
    simulate(&seq, &opts, &|_, _| {}).unwrap();
    let cam = dir.path().join("cam");
    common::camera_only_copy(&seq, &cam);
    let frames = stream_rows(&seq, "cam0");
    // The pipelines' PTS are k / 20 Hz: the flight's frames must be that evenly spaced.
    let period = 1_000_000_000 / hz as i64;
    for (k, (t, _)) in frames.iter().enumerate() {
        assert_eq!(*t - frames[0].0, k as i64 * period, "frame {k}");
    }
    let url0 = numbered_pipeline(&seq, "cam0", &dir.path().join("numbered"), hz);
    let url1 = numbered_pipeline(&seq, "cam1", &dir.path().join("numbered"), hz);

    // One time origin: the pipelines' base time and the fake's IMU epoch, 4 s from now (rpeod
    // opens, the fake starts and TIMESYNC converges meanwhile).
    let epoch = rpeod::link::clock::monotonic_ns() + 4_000_000_000;
    let cfg = dir.path().join("config.toml");
    std::fs::write(
        &cfg,
        format!(
            "[source]\npath = \"{}\"\nreplay_start_mono_ns = {epoch}\n\
             [service]\nstatus_interval_s = 2.0\n",
            cam.display()
        ),
    )
    .unwrap();
    let port = free_udp_port();
    let log_path = dir.path().join("rpeod.log");
    // Stop before the files end (a pipeline at its end is reopened, as a lost camera is, and
    // would replay the flight from its start).
    let mut rpeod = Command::new(env!("CARGO_BIN_EXE_rpeod"))
        .args(["--config", cfg.to_str().unwrap(), "run"])
        .args(["--camera", &url0, "--camera", &url1])
        .args(["--mavlink", &format!("udpin:127.0.0.1:{port}")])
        .args(["--duration", "14.5"])
        .env_remove("RUST_LOG")
        .env_remove("NOTIFY_SOCKET")
        .stdout(Stdio::piped())
        .stderr(std::fs::File::create(&log_path).unwrap())
        .spawn()
        .unwrap();
    let fake = Command::new(&python)
        .arg(Path::new(REPO).join("tools/fake_autopilot.py"))
        .args(["--port", &port.to_string(), "--duration", "15"])
        .args(["--sequence", seq.to_str().unwrap()])
        .args(["--imu-epoch-mono-ns", &epoch.to_string()])
        .output()
        .unwrap();
    let t = Instant::now();
    let status = loop {
        if let Some(s) = rpeod.try_wait().unwrap() {
            break s;
        }
        if t.elapsed() > Duration::from_secs(10) {
            let _ = rpeod.kill();
            let log = std::fs::read_to_string(&log_path).unwrap_or_default();
            panic!("rpeod did not stop after its --duration:\n{log}");
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    let log = std::fs::read_to_string(&log_path).unwrap_or_default();
    assert!(
        fake.status.success(),
        "fake autopilot failed:\n{}\nrpeod log:\n{log}",
        common::stderr(&fake)
    );
    let mut out = String::new();
    rpeod
        .stdout
        .take()
        .unwrap()
        .read_to_string(&mut out)
        .unwrap();
    assert!(status.success(), "rpeod exit {status:?}:\n{log}");
    assert!(!log.contains("panicked"), "{log}");
    let j: serde_json::Value = serde_json::from_str(common::stdout(&fake).trim())
        .unwrap_or_else(|e| panic!("fake: {e}: {}\nrpeod log:\n{log}", common::stdout(&fake)));
    let r: serde_json::Value = serde_json::from_str(out.trim())
        .unwrap_or_else(|e| panic!("rpeod's report is not JSON ({e}): {out}\n{log}"));
    println!("fake autopilot: {j}");
    println!("rpeod report: {r}");
    for l in log
        .lines()
        .filter(|l| l.contains("status:") || l.contains("WARN") || l.contains("gst:"))
    {
        println!("{l}");
    }
    assert_eq!(r["imu_source"], "mavlink");
    assert_eq!(r["stop_reason"], "duration");
    assert!(
        log.contains("frame times from the buffers' PTS on the pipeline clock"),
        "{log}"
    );

    // Frames: both pipelines delivered, paired by time (same PTS, same base time), and what
    // was dropped on the way is counted.
    let [rig_frames, buffers, undecodable, unpaired, reopens] =
        rig_counts(&log).unwrap_or_else(|| panic!("no rig summary in the log:\n{log}"));
    let dropped = f(&r, "frames_dropped");
    println!(
        "cameras: {rig_frames} stereo frames from {buffers} buffers, {unpaired} unpaired, \
         {undecodable} undecodable, {reopens} reopenings; front end dropped {dropped}"
    );
    assert_eq!(undecodable + reopens, 0, "{log}");
    // 20 Hz from the epoch to the stop, ~10 s: pairs for nearly every frame.
    assert!(rig_frames >= 180, "{rig_frames} stereo frames");
    assert!(
        unpaired as f64 <= 0.05 * buffers as f64,
        "{unpaired} of {buffers} buffers unpaired"
    );
    assert_eq!(f(&r, "frames_in"), rig_frames as f64, "{r}");
    // The front end drops the oldest frame when it falls behind (a loaded machine): counted,
    // and most frames must still be tracked.
    // (Up to a queue's worth in flight when the run stopped.)
    assert!(
        f(&r, "frames_tracked") + dropped >= rig_frames as f64 - 6.0,
        "every frame tracked or counted as dropped: {r}"
    );
    assert!(
        f(&r, "frames_tracked") >= 0.6 * rig_frames as f64,
        "{dropped} of {rig_frames} frames dropped"
    );

    // ODOMETRY: stamped with frame times on the shared timeline, and within the replayed
    // MAVLink-IMU test's bound on the ground truth at those times.
    assert!(f(&j, "odometry_time_matched") > 60.0, "{j}");
    assert!(f(&j, "quality_min") >= 1.0, "quality {}", j["quality_min"]);
    assert!(
        f(&j, "pos_err_time_median") < 0.05 && f(&j, "pos_err_time_max") < 0.15,
        "position error at ODOMETRY's time: median {} m, p90 {} m, max {} m",
        j["pos_err_time_median"],
        j["pos_err_time_p90"],
        j["pos_err_time_max"]
    );
    assert!(
        f(&j, "att_err_time_median_deg") < 2.0,
        "attitude error median {} deg",
        j["att_err_time_median_deg"]
    );
}

/// What a user gets wrong in a pipeline is named: the element that does not exist, a pipeline
/// that does not parse, each with the URL.
#[test]
fn bad_pipelines_are_refused_naming_what_is_wrong() {
    if !gstreamer_or_skip() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    simulate(
        dir.path(),
        &SimOptions {
            seconds: 1.0,
            rate_cam_hz: 5.0,
            photos: None,
            ..SimOptions::default()
        },
        &|_, _| {},
    )
    .unwrap();
    let cfg = dir.path().join("config.toml");
    std::fs::write(
        &cfg,
        format!("[source]\npath = \"{}\"\n", dir.path().display()),
    )
    .unwrap();
    let run = |url: &str| {
        let o = Command::new(env!("CARGO_BIN_EXE_rpeod"))
            .args(["--config", cfg.to_str().unwrap(), "run", "--camera", url])
            .args(["--mavlink", "udpin:127.0.0.1:0"])
            .env_remove("RUST_LOG")
            .output()
            .unwrap();
        assert!(!o.status.success());
        let e = common::stderr(&o);
        assert!(!e.contains("panicked"), "{e}");
        e
    };
    let e = run("gst:nosuchsrc ! videoconvert");
    assert!(e.contains("gst:nosuchsrc ! videoconvert"), "{e}");
    assert!(e.contains("no GStreamer element `nosuchsrc`"), "{e}");
    let e = run("gst:videotestsrc ! ! fakesink");
    assert!(e.contains("does not parse"), "{e}");
}

/// A pipeline that ends is a lost camera: reopened, and its frames resume; frame times are the
/// pipeline clock's (CLOCK_MONOTONIC, within the plausibility window of their arrival), and a
/// pipeline of another size than the calibration is refused naming both.
#[test]
fn an_ended_pipeline_is_reopened_and_stamps_are_on_our_clock() {
    use rpeod::camera::record::nominal_calibration;
    use rpeod::camera::{CameraUrl, Rig, RigOptions, RigStats};
    if !gstreamer_or_skip() {
        return;
    }
    let url = CameraUrl::parse(
        "gst:videotestsrc num-buffers=5 pattern=ball ! \
         video/x-raw,format=GRAY8,width=64,height=48,framerate=50/1 ! clocksync",
    )
    .unwrap();
    let opts = RigOptions {
        stall_timeout: Duration::from_millis(500),
        reopen_min: Duration::from_millis(10),
        reopen_max: Duration::from_millis(50),
        ..RigOptions::default()
    };
    let e = Rig::open(
        std::slice::from_ref(&url),
        &nominal_calibration(752, 480, 50.0),
        None,
        rpeod::camera::opener(None),
        opts,
    )
    .err()
    .expect("a 64x48 pipeline against a 752x480 calibration");
    let e = e.to_string();
    assert!(e.contains("64x48") && e.contains("752x480"), "{e}");
    let rig = Rig::open(
        &[url],
        &nominal_calibration(64, 48, 50.0),
        None,
        rpeod::camera::opener(None),
        opts,
    )
    .unwrap();
    let stats = rig.stats();
    let t0 = Instant::now();
    let mut frames = Vec::new();
    rig.run(&|| t0.elapsed() > Duration::from_secs(20), &mut |f| {
        frames.push((f.t_ns, rpeod::link::clock::monotonic_ns()));
        frames.len() < 8
    });
    assert_eq!(frames.len(), 8, "frames resume after the end of stream");
    assert!(RigStats::get(&stats.reopens) >= 1);
    for (t, seen) in &frames {
        let age = seen - t;
        assert!(
            (0..200_000_000).contains(&age),
            "frame {t} seen {age} ns later"
        );
    }
    // Within one opening, 50 Hz: 20 ms apart.
    let d = frames[1].0 - frames[0].0;
    assert!(
        (19_000_000..=21_000_000).contains(&d),
        "{d} ns between frames"
    );
}
