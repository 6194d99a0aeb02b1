//! `gst:` cameras end to end, live: two GStreamer pipelines play a simulated flight's cam0 and
//! cam1 PNGs at 20 Hz in real time (`multifilesrc ! pngdec ! videoconvert ! clocksync`) while
//! `tools/fake_autopilot.py` streams the flight's IMU as HIGHRES_IMU; `rpeod run --camera gst:..
//! --camera gst:..` must track the ground truth as the replayed MAVLink-IMU test does.
//!
//! Needs the cargo feature `gstreamer` (the system's GStreamer with plugins-base and -good),
//! python3 with pymavlink and the shared photos; skips with a reason otherwise, unless
//! `RPEOD_REQUIRE_GSTREAMER` (CI's gstreamer step) or `RPEOD_REQUIRE_SHARED` forbids it.

mod common;
#[path = "common/live.rs"]
mod live;

use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use live::{f, free_udp_port, gstreamer_or_skip, numbered_pipeline, rig_counts, skip_or_panic};
use rpeod::sim::{SimOptions, simulate};

const REPO: &str = env!("CARGO_MANIFEST_DIR");

#[test]
fn two_gst_pipelines_and_a_fake_autopilot_fly_the_simulated_flight() {
    if !gstreamer_or_skip() {
        return;
    }
    let _serial = live::serial();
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
    // The pipelines' PTS are k / 20 Hz: the flight's frames must be that evenly spaced.
    live::even_frames(&seq, hz);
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
    let (log, out) = live::finish(&mut rpeod, &fake, &log_path);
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
    // The report and the status line carry the rig's counters (those the closing line logs).
    let c = &r["cameras"];
    assert_eq!(
        ["frames", "buffers", "undecodable", "unpaired", "reopens"].map(|k| f(c, k) as u64),
        [rig_frames, buffers, undecodable, unpaired, reopens],
        "{r}"
    );
    assert!(
        log.lines()
            .any(|l| l.contains("status:") && l.contains("; cameras ") && l.contains(" unpaired ")),
        "{log}"
    );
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

/// One `target: frame T ns box [x1,y1,x2,y2] range Z m` line of the detector's debug log.
struct Ranged {
    t_ns: i64,
    b: rpeod::target::BoxPx,
    z: f64,
}

fn ranged(log: &str) -> Vec<Ranged> {
    log.lines()
        .filter_map(|l| {
            let rest = &l[l.find("target: frame ")? + 14..];
            let (t, rest) = rest.split_once(" ns box [")?;
            let (b, rest) = rest.split_once("] range ")?;
            let (z, _) = rest.split_once(" m")?;
            let b: Vec<f64> = b.split(',').map(|x| x.parse().unwrap()).collect();
            Some(Ranged {
                t_ns: t.parse().unwrap(),
                b: rpeod::target::BoxPx {
                    x1: b[0],
                    y1: b[1],
                    x2: b[2],
                    y2: b[3],
                },
                z: z.parse().unwrap(),
            })
        })
        .collect()
}

/// Live depth in `rpeod run` (`[source] depth = "gst:..."`): a third pipeline plays the
/// simulated flight's 16-bit depth0 PNGs (millimetres) beside cam0 and cam1 on the same base
/// time, the detector (YOLOv5n) finds the walking target, and each detection is ranged with
/// the depth frame paired to its cam0 frame by time. Every range must equal, within 1 mm, the
/// range the replayed depth0 stream gives the same box at the same frame (what `rpeod run` on
/// the folder computes: `DepthStream::load` + `range`); a depth frame one frame off (50 ms: the
/// target walks and the vehicle flies) or a lossy 16-bit path would not. The camera-frame
/// point is the box centre's ray at that range, so it agrees too; the world point then differs
/// only by the live VIO's pose, which the test above bounds. Every detection pairs (same PTS,
/// dt 0), nothing is lost, and the report and status line count it. (Ranges are logged at
/// debug level by the detector stage, pose or not.)
#[test]
fn live_gst_depth_ranges_the_target_as_the_replayed_depth0_does() {
    if !gstreamer_or_skip() {
        return;
    }
    let _serial = live::serial();
    let Some(python) = common::python_with_pymavlink() else {
        skip_or_panic("no python with pymavlink (see .ci/run, or set RPEOD_PYTHON)");
        return;
    };
    let (Some(photos), Some(model)) = (
        common::shared("data/images"),
        common::shared("models/yolov5n/yolov5n.onnx"),
    ) else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let hz = 20;
    let seq = dir.path().join("seq");
    let opts = SimOptions {
        seconds: 10.0,
        rate_cam_hz: hz as f64,
        photos: Some(photos),
        target: true,
        depth: true,
        ..SimOptions::default()
    };
    simulate(&seq, &opts, &|_, _| {}).unwrap();
    let cam = dir.path().join("cam");
    // cam0, cam1 and the IMU model only: depth comes from the pipeline, not a depth0 folder.
    common::camera_only_copy(&seq, &cam);
    assert!(!cam.join("mav0/depth0").exists());
    let frames = live::even_frames(&seq, hz);
    let depth_rows = live::stream_rows(&seq, "depth0");
    assert_eq!(
        depth_rows.iter().map(|r| r.0).collect::<Vec<_>>(),
        frames,
        "depth0 at cam0's times"
    );
    let numbered = dir.path().join("numbered");
    let url0 = numbered_pipeline(&seq, "cam0", &numbered, hz);
    let url1 = numbered_pipeline(&seq, "cam1", &numbered, hz);
    let depth_url = numbered_pipeline(&seq, "depth0", &numbered, hz);

    let epoch = rpeod::link::clock::monotonic_ns() + 4_000_000_000;
    let cfg = dir.path().join("config.toml");
    std::fs::write(
        &cfg,
        format!(
            "[source]\npath = \"{}\"\nreplay_start_mono_ns = {epoch}\ndepth = \"{depth_url}\"\n\
             depth_scale = 0.001\n[service]\nstatus_interval_s = 2.0\n",
            cam.display()
        ),
    )
    .unwrap();
    let port = free_udp_port();
    let log_path = dir.path().join("rpeod.log");
    let mut rpeod = Command::new(env!("CARGO_BIN_EXE_rpeod"))
        .args(["--config", cfg.to_str().unwrap(), "run"])
        .args(["--camera", &url0, "--camera", &url1])
        .args(["--mavlink", &format!("udpin:127.0.0.1:{port}")])
        .args(["--model", model.to_str().unwrap()])
        .args(["--duration", "12.5"])
        .env("RUST_LOG", "info,rpeod::service::stages::detector=debug")
        .env_remove("NOTIFY_SOCKET")
        .stdout(Stdio::piped())
        .stderr(std::fs::File::create(&log_path).unwrap())
        .spawn()
        .unwrap();
    let fake = Command::new(&python)
        .arg(Path::new(REPO).join("tools/fake_autopilot.py"))
        .args(["--port", &port.to_string(), "--duration", "13"])
        .args(["--sequence", seq.to_str().unwrap()])
        .args(["--imu-epoch-mono-ns", &epoch.to_string()])
        .output()
        .unwrap();
    let (log, out) = live::finish(&mut rpeod, &fake, &log_path);
    let r: serde_json::Value = serde_json::from_str(out.trim())
        .unwrap_or_else(|e| panic!("rpeod's report is not JSON ({e}): {out}\n{log}"));
    for l in log.lines().filter(|l| {
        l.contains("depth") || l.contains("WARN") || (l.contains("status:") && l.contains("depth"))
    }) {
        println!("{l}");
    }
    let d = &r["depth"];
    println!("depth report: {d}");
    assert!(log.contains("registered to cam0"), "{log}");
    assert!(
        log.contains("status:") && log.contains("; depth frames "),
        "the status line counts depth:\n{log}"
    );
    assert_eq!(d["url"], depth_url.as_str());
    assert_eq!(d["registered"], true);
    assert_eq!(f(d, "tolerance_ns"), 20e6);
    // ~8.5 s of 20 Hz depth from the epoch to the stop.
    assert!(f(d, "frames") >= 150.0, "{d}");
    assert_eq!(
        f(d, "undecodable") + f(d, "lost") + f(d, "reopens"),
        0.0,
        "{d}"
    );
    assert_eq!(f(d, "pair_dt_max_ns"), 0.0, "one base time, one PTS: {d}");
    // A detection whose depth frame the queue dropped (the detector is slow on a loaded
    // machine) is allowed, but counted, and rare.
    let (paired, unpaired) = (f(d, "paired"), f(d, "unpaired"));
    assert!(
        unpaired <= 0.1 * (paired + unpaired),
        "{unpaired} unpaired of {} detections",
        paired + unpaired
    );

    // Each live range against the replayed depth0 at the same frame.
    let ranged = ranged(&log);
    // The target is in view for the flight's first seconds only; a loaded machine's detector
    // (seconds per run at load 8) may range only a few of its frames.
    assert!(
        ranged.len() >= 2,
        "{} ranged detections (detections {}, target updates {}):\n{log}",
        ranged.len(),
        r["detections"],
        r["target_updates"]
    );
    // The replay reads the flight's own folder (depth0/sensor.yaml and cam0 in one body).
    let cam0 = rpeod::dataset::sensor_yaml::SensorYaml::read(&seq.join("mav0/cam0/sensor.yaml"))
        .unwrap()
        .camera()
        .unwrap();
    let camera = rpeod::geometry::Camera::from_calibration(&cam0);
    let depth0 = rpeod::target::DepthStream::open(&seq)
        .unwrap()
        .unwrap()
        .for_cam0(&cam0)
        .unwrap();
    let tc = rpeod::target::TargetConfig::default();
    let period = 1_000_000_000 / hz as i64;
    let mut worst = 0.0f64;
    for x in &ranged {
        let dt = x.t_ns - epoch;
        assert_eq!(
            dt % period,
            0,
            "frame {} ns is not on the pipelines' grid",
            x.t_ns
        );
        let k = (dt / period) as usize;
        let img = depth0.load(frames[k], 0).unwrap().unwrap();
        let z = depth0
            .range(
                &img,
                &camera,
                &x.b,
                tc.depth_window,
                tc.min_depth_m,
                tc.max_depth_m,
            )
            .unwrap_or_else(|| panic!("frame {k}: no depth0 range for box {:?}", x.b));
        worst = worst.max((x.z - z).abs());
        assert!(
            (x.z - z).abs() < 1e-3,
            "frame {k}: live range {} m, replayed depth0 {z} m",
            x.z
        );
    }
    println!(
        "{} ranged detections, live - replayed depth0 range at most {:.1e} m",
        ranged.len(),
        worst
    );
}
