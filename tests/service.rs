//! `rpeod run` end to end against a real MAVLink peer: `tools/fake_autopilot.py` (pymavlink)
//! plays PX4 over UDP while rpeod replays a simulated sequence with a walking target.
//!
//! Needs python3 with pymavlink (CI installs it into `target/ci-venv`; `RPEOD_PYTHON` names
//! another interpreter) and the shared YOLOv5n model; skips with a reason otherwise, unless
//! `RPEOD_REQUIRE_SHARED` is set.

mod common;

use common::python_with_pymavlink;

use std::io::Read as _;
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use rpeod::sim::{SimOptions, simulate};

const REPO: &str = env!("CARGO_MANIFEST_DIR");

/// The timing-sensitive tests run one at a time (2-core CI machines).
static SERIAL: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn serial() -> std::sync::MutexGuard<'static, ()> {
    SERIAL.lock().unwrap_or_else(|e| e.into_inner())
}

fn skip_or_panic(msg: &str) {
    if std::env::var_os(common::REQUIRE_SHARED_ENV).is_some_and(|v| !v.is_empty() && v != "0") {
        panic!("{msg}, and {} forbids skipping", common::REQUIRE_SHARED_ENV);
    }
    eprintln!("SKIPPED: {msg}");
}

fn free_udp_port() -> u16 {
    std::net::UdpSocket::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

fn f(j: &serde_json::Value, k: &str) -> f64 {
    j[k].as_f64()
        .unwrap_or_else(|| panic!("`{k}` missing in {j}"))
}

/// The whole service, once: odometry, heartbeat, timesync, follow setpoints, OFFBOARD/arm
/// requests, a forced reset, malformed input, and SIGTERM.
#[test]
fn service_against_a_fake_autopilot() {
    let _serial = serial();
    let Some(python) = python_with_pymavlink() else {
        skip_or_panic("no python with pymavlink (see .ci/run, or set RPEOD_PYTHON)");
        return;
    };
    let Some(model) = common::shared("models/yolov5n/yolov5n.onnx") else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let seq = dir.path().join("seq");
    let t = Instant::now();
    simulate(
        &seq,
        &SimOptions {
            seconds: 14.0,
            target: true,
            depth: true,
            rate_cam_hz: 10.0,
            photos: common::shared("data/images"),
            ..SimOptions::default()
        },
        &|_, _| {},
    )
    .unwrap();
    eprintln!("simulated in {:.1} s", t.elapsed().as_secs_f64());

    let (standoff, height) = (2.5, 1.0);
    let cfg = dir.path().join("config.toml");
    std::fs::write(
        &cfg,
        format!(
            "[follow]\nstandoff_m = {standoff}\nheight_m = {height}\nrequest_offboard = true\nrequest_arm = true\n\
             [service]\nstatus_interval_s = 2.0\n"
        ),
    )
    .unwrap();
    let port = free_udp_port();
    let log = std::fs::File::create(dir.path().join("rpeod.log")).unwrap();
    let mut rpeod = Command::new(env!("CARGO_BIN_EXE_rpeod"))
        .args(["--config", cfg.to_str().unwrap(), "run"])
        .args(["--source", &format!("euroc:{}", seq.display())])
        .args([
            "--speed",
            "1",
            "--mavlink",
            &format!("udpin:127.0.0.1:{port}"),
        ])
        .args(["--follow", "--model", model.to_str().unwrap()])
        .env_remove("RUST_LOG")
        .env_remove("NOTIFY_SOCKET")
        .stdout(Stdio::piped())
        .stderr(log)
        .spawn()
        .unwrap();
    let pid = nix::unistd::Pid::from_raw(rpeod.id() as i32);
    let fake = Command::new(&python)
        .arg(Path::new(REPO).join("tools/fake_autopilot.py"))
        .args(["--port", &port.to_string(), "--duration", "10"])
        .args(["--sequence", seq.to_str().unwrap()])
        .args([
            "--standoff",
            &standoff.to_string(),
            "--height",
            &height.to_string(),
        ])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // A forced estimator reset half way through.
    std::thread::sleep(Duration::from_secs(5));
    nix::sys::signal::kill(pid, nix::sys::signal::Signal::SIGUSR1).unwrap();
    let fake = fake.wait_with_output().unwrap();
    let stderr_log = || std::fs::read_to_string(dir.path().join("rpeod.log")).unwrap_or_default();
    assert!(
        fake.status.success(),
        "fake autopilot failed:\n{}\nrpeod log:\n{}",
        common::stderr(&fake),
        stderr_log()
    );
    assert!(
        rpeod.try_wait().unwrap().is_none(),
        "rpeod exited early:\n{}",
        stderr_log()
    );
    // SIGTERM: exit 0 within 1 s.
    let t = Instant::now();
    nix::sys::signal::kill(pid, nix::sys::signal::Signal::SIGTERM).unwrap();
    let status = loop {
        if let Some(s) = rpeod.try_wait().unwrap() {
            break s;
        }
        assert!(
            t.elapsed() < Duration::from_secs(3),
            "rpeod ignores SIGTERM"
        );
        std::thread::sleep(Duration::from_millis(10));
    };
    let stop_s = t.elapsed().as_secs_f64();
    let mut out = String::new();
    rpeod
        .stdout
        .take()
        .unwrap()
        .read_to_string(&mut out)
        .unwrap();
    let log = stderr_log();
    assert!(status.success(), "rpeod exit {status:?}:\n{log}");
    assert!(!log.contains("panicked"), "{log}");
    assert!(stop_s < 1.0, "stopped in {stop_s:.2} s");

    let j: serde_json::Value = serde_json::from_str(common::stdout(&fake).trim()).unwrap();
    let r: serde_json::Value = serde_json::from_str(out.trim()).unwrap_or_else(|e| {
        panic!("rpeod's report is not JSON ({e}): {out}\n{log}");
    });
    println!("fake autopilot: {j}");
    println!("rpeod report: {r}");
    for l in log
        .lines()
        .filter(|l| l.contains("status:") || l.contains("WARN"))
    {
        println!("{l}");
    }
    // Identity and HEARTBEAT.
    assert_eq!(
        j["header_ok"], true,
        "every message from (1, 197): {}",
        j["sysid_compid"]
    );
    let hb = j["heartbeats"].as_array().unwrap();
    assert!(
        (8..=12).contains(&hb.len()),
        "{} heartbeats in 10 s",
        hb.len()
    );
    assert!((f(&j, "heartbeat_hz") - 1.0).abs() < 0.1);
    assert!(hb.iter().all(|h| h["type"] == 18 && h["autopilot"] == 8));
    // ODOMETRY: rate, quaternions, frames, estimator, ground truth in NED/FRD.
    assert!(
        f(&j, "odometry_hz") >= 30.0,
        "ODOMETRY at {} Hz",
        j["odometry_hz"]
    );
    assert!(f(&j, "quat_norm_err_max") < 1e-6);
    assert_eq!(j["bad_frames"], 0);
    assert_eq!(j["bad_estimator_type"], 0);
    assert!(f(&j, "pos_err_samples") > 250.0);
    // The sliding-window VIO against the simulator's ground truth (after PX4's initial
    // alignment, in the fake), through a forced reset half way.
    assert!(
        f(&j, "pos_err_median") < 0.05 && f(&j, "pos_err_max") < 0.15,
        "position error median {} m, max {} m",
        j["pos_err_median"],
        j["pos_err_max"]
    );
    // Attitudes are compared with the ground-truth sample nearest in *space* (the fake cannot
    // match times), which on a hovering start or a crossing picks a differently tilted sample.
    assert!(
        f(&j, "att_err_median_deg") < 2.0 && f(&j, "att_err_max_deg") < 10.0,
        "attitude error median {} deg, max {} deg",
        j["att_err_median_deg"],
        j["att_err_max_deg"]
    );
    assert!(
        f(&j, "gt_progress") > 200.0,
        "ODOMETRY must move along the trajectory"
    );
    assert!(f(&j, "quality_min") >= 1.0, "quality {}", j["quality_min"]);
    // The SIGUSR1 reset: reset_counter went 0 -> 1.
    assert_eq!(j["reset_counter_values"], serde_json::json!([0, 1]));
    // TIMESYNC both ways: our requests answered on CLOCK_MONOTONIC; rpeod measured our 5 s offset.
    assert!(f(&j, "timesync_replies") >= 0.8 * f(&j, "timesync_requests_sent"));
    assert_eq!(j["timesync_bad_replies"], 0);
    assert!(f(&j, "timesync_requests_from_rpeod") >= 5.0);
    let offset = f(&r, "timesync_offset_ns");
    // README: within 1 ms of the truth on loopback (0.3 ms measured with the machine loaded).
    assert!((offset - 5e9).abs() < 1e6, "offset {offset} ns");
    // Malformed bytes (garbage, a truncated frame, a bad checksum) were sent three times and
    // rpeod kept answering and streaming after the last of them.
    assert_eq!(j["garbage_sent"], 3);
    assert!(f(&j, "replies_after_garbage") >= 1.0);
    assert!(f(&j, "odometry_after_garbage") >= 30.0);
    // Follow: position + yaw setpoints at >= 10 Hz in LOCAL_NED, at the standoff from the
    // target's ground truth while it is tracked.
    assert!(
        f(&j, "setpoint_hz") >= 10.0,
        "setpoints at {} Hz",
        j["setpoint_hz"]
    );
    assert_eq!(j["setpoint_bad"], 0);
    assert!(
        f(&j, "setpoint_following") >= 20.0,
        "only {} setpoints at the standoff (detections {}, target updates {})",
        j["setpoint_following"],
        r["detections"],
        r["target_updates"]
    );
    assert!(f(&j, "setpoint_yaw_err_max_deg") < 15.0);
    // The target walks out of view in this flight: the setpoint then holds still.
    assert!(
        f(&j, "holds_after_following") >= 10.0,
        "a lost target should produce a hold"
    );
    // OFFBOARD then ARM, after >= 1 s of setpoints, each acknowledged.
    let cmds = j["commands"].as_array().unwrap();
    let first_sp = f(&j, "first_setpoint_t");
    let mode = cmds
        .iter()
        .find(|c| c["command"] == 176)
        .expect("DO_SET_MODE");
    assert_eq!(
        (mode["param1"].as_f64(), mode["param2"].as_f64()),
        (Some(1.0), Some(6.0))
    );
    assert!(
        f(mode, "t") - first_sp >= 0.9,
        "OFFBOARD asked {} s after the stream began",
        f(mode, "t") - first_sp
    );
    let arm = cmds.iter().find(|c| c["command"] == 400).expect("ARM");
    assert_eq!(arm["param1"].as_f64(), Some(1.0));
    assert!(f(arm, "t") >= f(mode, "t"));
    assert_eq!(cmds.len(), 2, "each command once (acknowledged): {cmds:?}");
    // rpeod's own view.
    assert!(f(&r, "frames_in") >= 80.0);
    assert_eq!(r["estimator"], "sliding-window VIO");
}

/// `--follow` without a model fails at start, naming the fix.
#[test]
fn follow_without_a_model_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let o = common::rpeod(&[
        "run",
        "--source",
        &format!("euroc:{}", dir.path().display()),
        "--mavlink",
        "udpin:127.0.0.1:0",
        "--follow",
    ]);
    common::assert_clean_failure(&o, &["--model"]);
}

/// `--duration` stops cleanly with a report, without any link.
#[test]
fn duration_stops_cleanly() {
    let _serial = serial();
    let dir = tempfile::tempdir().unwrap();
    simulate(
        dir.path(),
        &SimOptions {
            seconds: 3.0,
            rate_cam_hz: 5.0,
            photos: None,
            ..SimOptions::default()
        },
        &|_, _| {},
    )
    .unwrap();
    // systemd's side: a notify socket and a watchdog of 0.5 s (pings every 0.25 s).
    let sock_path = dir.path().join("notify.sock");
    let sock = std::os::unix::net::UnixDatagram::bind(&sock_path).unwrap();
    sock.set_nonblocking(true).unwrap();
    let t = Instant::now();
    let o = Command::new(env!("CARGO_BIN_EXE_rpeod"))
        .args(["-q", "run", "--duration", "1.5"])
        .args(["--source", &format!("euroc:{}", dir.path().display())])
        .env_remove("RUST_LOG")
        .env_remove("WATCHDOG_PID")
        .env("NOTIFY_SOCKET", &sock_path)
        .env("WATCHDOG_USEC", "500000")
        .output()
        .unwrap();
    let r = common::json(&o);
    assert_eq!(r["stop_reason"], "duration");
    let mut got = Vec::new();
    let mut buf = [0u8; 512];
    while let Ok(n) = sock.recv(&mut buf) {
        got.push(String::from_utf8_lossy(&buf[..n]).into_owned());
    }
    assert_eq!(got.first().map(String::as_str), Some("READY=1"), "{got:?}");
    assert_eq!(
        got.last().map(String::as_str),
        Some("STOPPING=1"),
        "{got:?}"
    );
    let pings = got.iter().filter(|m| *m == "WATCHDOG=1").count();
    assert!(pings >= 4, "{pings} watchdog pings in 1.5 s: {got:?}");
    assert!(t.elapsed() < Duration::from_secs(10));
    assert!(f(&r, "imu_in") > 150.0 && f(&r, "estimates") > 150.0, "{r}");
    assert!(f(&r, "stop_s") < 1.0);
}

/// An estimator far slower than the camera: records what it was fed, in order.
struct SlowOdometry {
    log: std::sync::Arc<std::sync::Mutex<Vec<(bool, i64)>>>,
}

impl rpeod::service::Odometry for SlowOdometry {
    fn imu(&mut self, s: &rpeod::types::ImuSample) -> Option<rpeod::estimator::EstimatorOutput> {
        self.log.lock().unwrap().push((false, s.t_ns));
        None
    }

    fn frame(
        &mut self,
        f: &rpeod::measurement::FrameFeatures,
    ) -> Option<rpeod::estimator::EstimatorOutput> {
        self.log.lock().unwrap().push((true, f.t_ns));
        std::thread::sleep(Duration::from_millis(250));
        None
    }

    fn name(&self) -> &'static str {
        "slow test estimator"
    }
}

/// Back-pressure: a slow estimator never slows ingest, frames are dropped oldest-first and
/// counted, IMU is never dropped, and every frame reaches the estimator after all IMU up to its
/// time.
#[test]
fn a_slow_estimator_drops_frames_never_imu_and_never_blocks_ingest() {
    let _serial = serial();
    let dir = tempfile::tempdir().unwrap();
    simulate(
        dir.path(),
        &SimOptions {
            seconds: 3.0,
            rate_cam_hz: 20.0,
            photos: None,
            ..SimOptions::default()
        },
        &|_, _| {},
    )
    .unwrap();
    let mut cfg = rpeod::config::Config::default();
    cfg.source.path = dir.path().to_path_buf();
    cfg.source.speed = 2.0;
    cfg.source.frame_queue = 2;
    let log = std::sync::Arc::new(std::sync::Mutex::new(Vec::new()));
    let l = log.clone();
    let r = rpeod::service::run_with(&cfg, &rpeod::service::Control::new(), move |_| {
        Ok(Box::new(SlowOdometry { log: l }))
    })
    .unwrap();
    println!("{r:?}");
    assert_eq!(r.stop_reason, "end of source");
    let ingest_s = r.ingest_s.expect("ingest reached the end");
    assert!(ingest_s < 3.0 / 2.0 + 0.5, "ingest took {ingest_s:.2} s");
    assert_eq!(r.frames_in, 61);
    assert_eq!(r.imu_in, 601);
    assert!(r.frames_dropped > 20, "dropped {}", r.frames_dropped);
    let log = log.lock().unwrap();
    let imu: Vec<i64> = log.iter().filter(|e| !e.0).map(|e| e.1).collect();
    let frames: Vec<i64> = log.iter().filter(|e| e.0).map(|e| e.1).collect();
    assert_eq!(imu.len(), 601, "every IMU sample reached the estimator");
    assert!(imu.windows(2).all(|w| w[0] < w[1]));
    assert_eq!(frames.len() as u64 + r.frames_dropped, 61);
    assert!(frames.windows(2).all(|w| w[0] < w[1]));
    // Time order across the two streams: no IMU sample after a frame is older than it, and
    // every IMU sample up to a frame's time came before the frame.
    let mut newest_frame = i64::MIN;
    for &(is_frame, t) in log.iter() {
        if is_frame {
            newest_frame = t;
        } else {
            assert!(t > newest_frame, "IMU {t} after frame {newest_frame}");
        }
    }
}

/// A camera-only copy of `seq` for `rpeod run --imu mavlink`: cam0/cam1 with their extrinsics
/// re-expressed in the FLU body the MAVLink IMU gives the estimator (`T_flu_c = T_flu_imu *
/// T_imu_c`, the simulator's IMU being EuRoC's x up, y right, z forward), the images linked,
/// and imu0/sensor.yaml (the noise model) without imu0/data.csv.
fn camera_only_copy(seq: &Path, out: &Path) {
    use rpeod::dataset::sensor_yaml::{SensorYaml, camera_yaml};
    let t_flu_imu = rpeod::config::Config::default().mounting().unwrap();
    for cam in ["cam0", "cam1"] {
        let (src, dst) = (seq.join("mav0").join(cam), out.join("mav0").join(cam));
        std::fs::create_dir_all(&dst).unwrap();
        std::os::unix::fs::symlink(src.join("data"), dst.join("data")).unwrap();
        std::fs::copy(src.join("data.csv"), dst.join("data.csv")).unwrap();
        let mut c = SensorYaml::read(&src.join("sensor.yaml"))
            .unwrap()
            .camera()
            .unwrap();
        c.t_b_s = t_flu_imu * c.t_b_s;
        std::fs::write(
            dst.join("sensor.yaml"),
            camera_yaml(
                "extrinsics in the FLU body (PX4's IMU after FRD -> FLU)",
                &c,
            ),
        )
        .unwrap();
    }
    let imu = out.join("mav0/imu0");
    std::fs::create_dir_all(&imu).unwrap();
    std::fs::copy(seq.join("mav0/imu0/sensor.yaml"), imu.join("sensor.yaml")).unwrap();
}

/// The MAVLink IMU source end to end: the fake autopilot streams the simulated sequence's IMU
/// as HIGHRES_IMU (FRD, on its own clock 5 s ahead of ours) once rpeod asks with
/// SET_MESSAGE_INTERVAL (the first request goes unanswered: rpeod must retry), and injects three
/// NaN samples; rpeod replays only the camera of the same sequence, live on CLOCK_MONOTONIC,
/// maps the IMU onto its clock through TIMESYNC and must still track the ground truth, compared
/// at ODOMETRY's own timestamps.
#[test]
fn mavlink_imu_against_a_fake_autopilot() {
    let _serial = serial();
    let Some(python) = python_with_pymavlink() else {
        skip_or_panic("no python with pymavlink (see .ci/run, or set RPEOD_PYTHON)");
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let seq = dir.path().join("seq");
    let seconds = 12.0;
    simulate(
        &seq,
        &SimOptions {
            seconds,
            rate_cam_hz: 10.0,
            photos: common::shared("data/images"),
            ..SimOptions::default()
        },
        &|_, _| {},
    )
    .unwrap();
    let cam = dir.path().join("cam");
    camera_only_copy(&seq, &cam);
    assert!(!cam.join("mav0/imu0/data.csv").exists());

    // One timeline for both sensors: the first frame is due 4 s from now on CLOCK_MONOTONIC
    // (rpeod opens, the fake starts and TIMESYNC converges meanwhile).
    let epoch = rpeod::link::clock::monotonic_ns() + 4_000_000_000;
    let cfg = dir.path().join("config.toml");
    std::fs::write(
        &cfg,
        format!(
            "[source]\nimu = \"mavlink\"\nreplay_start_mono_ns = {epoch}\n\
             [service]\nstatus_interval_s = 2.0\n"
        ),
    )
    .unwrap();
    let port = free_udp_port();
    let log_path = dir.path().join("rpeod.log");
    let mut rpeod = Command::new(env!("CARGO_BIN_EXE_rpeod"))
        .args(["--config", cfg.to_str().unwrap(), "run"])
        .args(["--source", &format!("euroc:{}", cam.display())])
        .args(["--mavlink", &format!("udpin:127.0.0.1:{port}")])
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
        .args(["--ignore-interval-requests", "1", "--nan-imu", "3"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let fake = fake.wait_with_output().unwrap();
    let log = || std::fs::read_to_string(&log_path).unwrap_or_default();
    assert!(
        fake.status.success(),
        "fake autopilot failed:\n{}\nrpeod log:\n{}",
        common::stderr(&fake),
        log()
    );
    // rpeod ends by itself with the camera (12 s after the epoch).
    let t = Instant::now();
    let status = loop {
        if let Some(s) = rpeod.try_wait().unwrap() {
            break s;
        }
        if t.elapsed() > Duration::from_secs(10) {
            let _ = rpeod.kill();
            panic!("rpeod did not end with its camera:\n{}", log());
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    let mut out = String::new();
    rpeod
        .stdout
        .take()
        .unwrap()
        .read_to_string(&mut out)
        .unwrap();
    let log = log();
    assert!(status.success(), "rpeod exit {status:?}:\n{log}");
    assert!(!log.contains("panicked"), "{log}");
    let j: serde_json::Value = serde_json::from_str(common::stdout(&fake).trim()).unwrap();
    let r: serde_json::Value = serde_json::from_str(out.trim())
        .unwrap_or_else(|e| panic!("rpeod's report is not JSON ({e}): {out}\n{log}"));
    println!("fake autopilot: {j}");
    println!("rpeod report: {r}");
    for l in log
        .lines()
        .filter(|l| l.contains("status:") || l.contains("WARN") || l.contains("HIGHRES"))
    {
        println!("{l}");
    }
    assert_eq!(r["imu_source"], "mavlink");
    assert_eq!(r["stop_reason"], "end of source");

    // SET_MESSAGE_INTERVAL: HIGHRES_IMU (105) every 5000 us, resent once the first got no ACK.
    let req = j["interval_requests"].as_array().unwrap();
    assert!(req.len() >= 2, "retried after the lost request: {req:?}");
    for (k, q) in req.iter().enumerate() {
        assert_eq!((f(q, "param1"), f(q, "param2")), (105.0, 5000.0), "{q}");
        assert_eq!(f(q, "confirmation"), k as f64, "{q}");
    }
    assert_eq!(req.len(), 2, "no resend after the ACK: {req:?}");
    assert!(f(&req[1], "t") - f(&req[0], "t") >= 0.9);
    assert_eq!(j["imu_stride"], 1, "200 Hz asked of a 200 Hz IMU");
    assert!(log.contains("accepted message 105"), "{log}");

    // Ingest: every NaN sample skipped and counted; the rest used, none out of order.
    let m = &r["imu_mavlink"];
    let sent = f(&j, "imu_sent");
    assert_eq!(f(&j, "imu_nan_sent"), 3.0);
    assert_eq!(f(m, "non_finite"), 3.0, "{m}");
    assert_eq!(
        f(m, "not_updated") + f(m, "out_of_order") + f(m, "bad_time"),
        0.0,
        "{m}"
    );
    assert!(
        sent > 0.9 * 200.0 * (seconds - 1.5),
        "{sent} HIGHRES_IMU sent"
    );
    // All but what was in flight when rpeod stopped and what came before its first TIMESYNC
    // answer (none here: the stream starts after the request, which follows TIMESYNC).
    assert!(
        f(m, "used") >= sent - f(m, "before_timesync") - 20.0,
        "{m} of {sent}"
    );
    assert_eq!(f(m, "used"), f(&r, "imu_in"), "one IMU path: {r}");
    let offset = f(m, "offset_ns");
    println!(
        "TIMESYNC offset in use {offset} ns: {:.3} ms from the fake's 5 s",
        (offset - 5e9) * 1e-6
    );
    // README: within 1 ms of the truth on loopback (0.3 ms measured with the machine loaded).
    assert!((offset - 5e9).abs() < 1e6, "offset {offset} ns");
    assert!(f(&r, "frames_in") >= 115.0, "{r}");

    // ODOMETRY against the ground truth at ODOMETRY's own time (after EKF2's initial yaw and
    // position alignment in the fake).
    assert!(f(&j, "odometry_time_matched") > 300.0, "{j}");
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
    assert!(f(&j, "gt_progress") > 200.0);
}

/// Configurations the MAVLink IMU cannot run with are refused at start, naming the key.
#[test]
fn mavlink_imu_combinations_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let src = format!("euroc:{}", dir.path().display());
    let o = common::rpeod(&["run", "--source", &src, "--imu", "mavlink"]);
    common::assert_clean_failure(&o, &["[mavlink] url", "--mavlink"]);
    let o = common::rpeod(&[
        "run",
        "--source",
        &src,
        "--imu",
        "mavlink",
        "--mavlink",
        "udpin:127.0.0.1:0",
        "--speed",
        "2",
    ]);
    common::assert_clean_failure(&o, &["speed must be 1.0"]);
    let o = common::rpeod(&["run", "--source", &src, "--imu", "serial"]);
    common::assert_clean_failure(&o, &["--imu serial"]);
}
