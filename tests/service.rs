//! `rpeod run` end to end against a real MAVLink peer: `tools/fake_autopilot.py` (pymavlink)
//! plays PX4 over UDP while rpeod replays a simulated sequence with a walking target.
//!
//! Needs python3 with pymavlink (CI installs it into `target/ci-venv`; `RPEOD_PYTHON` names
//! another interpreter) and the shared YOLOv5n model; skips with a reason otherwise, unless
//! `RPEOD_REQUIRE_SHARED` is set.

mod common;

use common::python_with_pymavlink;

use std::io::Read as _;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Output, Stdio};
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

/// A python with pymavlink, or None once the skip is reported.
fn pymavlink_or_skip() -> Option<PathBuf> {
    let python = python_with_pymavlink();
    if python.is_none() {
        skip_or_panic("no python with pymavlink (see .ci/run, or set RPEOD_PYTHON)");
    }
    python
}

/// `seconds` of the simulator's flight (10 Hz cameras, the shared photos) in `dir/seq`.
fn simulated(dir: &Path, seconds: f64) -> PathBuf {
    let seq = dir.join("seq");
    let opts = SimOptions {
        seconds,
        rate_cam_hz: 10.0,
        photos: common::shared("data/images"),
        ..SimOptions::default()
    };
    simulate(&seq, &opts, &|_, _| {}).unwrap();
    seq
}

/// `rpeod --config CFG run --source euroc:SOURCE --mavlink udpin:127.0.0.1:PORT EXTRA..`, its
/// log in `log`.
fn spawn_rpeod(cfg: &Path, source: &Path, port: u16, extra: &[&str], log: &Path) -> Child {
    Command::new(env!("CARGO_BIN_EXE_rpeod"))
        .args(["--config", cfg.to_str().unwrap(), "run"])
        .args(["--source", &format!("euroc:{}", source.display())])
        .args(["--mavlink", &format!("udpin:127.0.0.1:{port}")])
        .args(extra)
        .env_remove("RUST_LOG")
        .env_remove("NOTIFY_SOCKET")
        .stdout(Stdio::piped())
        .stderr(std::fs::File::create(log).unwrap())
        .spawn()
        .unwrap()
}

/// `tools/fake_autopilot.py` on PORT for `duration_s` with SEQ's ground truth and `extra`
/// options (stdout and stderr piped).
fn fake_command(python: &Path, port: u16, duration_s: f64, seq: &Path, extra: &[&str]) -> Command {
    let mut c = Command::new(python);
    c.arg(Path::new(REPO).join("tools/fake_autopilot.py"))
        .args([
            "--port",
            &port.to_string(),
            "--duration",
            &duration_s.to_string(),
        ])
        .args(["--sequence", seq.to_str().unwrap()])
        .args(extra)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped());
    c
}

/// [`fake_command`] run to its end.
fn run_fake(python: &Path, port: u16, duration_s: f64, seq: &Path, extra: &[&str]) -> Output {
    fake_command(python, port, duration_s, seq, extra)
        .output()
        .unwrap()
}

/// Stops rpeod with SIGTERM unless it already ended, and waits for its exit.
fn stop(rpeod: &mut Child) -> ExitStatus {
    if rpeod.try_wait().unwrap().is_none() {
        let pid = nix::unistd::Pid::from_raw(rpeod.id() as i32);
        nix::sys::signal::kill(pid, nix::sys::signal::Signal::SIGTERM).unwrap();
    }
    rpeod.wait().unwrap()
}

fn assert_fake_ok(fake: &Output, log: &Path) {
    assert!(
        fake.status.success(),
        "fake autopilot failed:\n{}\nrpeod log:\n{}",
        common::stderr(fake),
        std::fs::read_to_string(log).unwrap_or_default()
    );
}

/// The fake's JSON, rpeod's report and its log, once rpeod exited with `status`; both must
/// have ended well. The two reports are printed for the test's output.
fn reports(
    fake: &Output,
    rpeod: &mut Child,
    status: ExitStatus,
    log_path: &Path,
) -> (serde_json::Value, serde_json::Value, String) {
    assert_fake_ok(fake, log_path);
    let log = std::fs::read_to_string(log_path).unwrap_or_default();
    let mut out = String::new();
    let mut stdout = rpeod.stdout.take().unwrap();
    stdout.read_to_string(&mut out).unwrap();
    assert!(status.success(), "rpeod exit {status:?}:\n{log}");
    assert!(!log.contains("panicked"), "{log}");
    let j: serde_json::Value = serde_json::from_str(common::stdout(fake).trim()).unwrap();
    let r: serde_json::Value = serde_json::from_str(out.trim())
        .unwrap_or_else(|e| panic!("rpeod's report is not JSON ({e}): {out}\n{log}"));
    println!("fake autopilot: {j}");
    println!("rpeod report: {r}");
    (j, r, log)
}

/// Times (ns) of a sequence's `mav0/<stream>/data.csv`.
fn stream_times(seq: &Path, stream: &str) -> Vec<i64> {
    std::fs::read_to_string(seq.join("mav0").join(stream).join("data.csv"))
        .unwrap()
        .lines()
        .filter(|l| !l.starts_with('#') && !l.trim().is_empty())
        .map(|l| l.split(',').next().unwrap().trim().parse().unwrap())
        .collect()
}

/// One ODOMETRY as the fake autopilot logged it.
#[derive(Debug, Clone, Copy)]
struct Odo {
    rx_ns: i64,
    stamp_ns: i64,
    quality: i64,
    pose_var: f64,
}

fn odometry_log(j: &serde_json::Value) -> Vec<Odo> {
    j["odometry_log"]
        .as_array()
        .unwrap()
        .iter()
        .map(|e| Odo {
            rx_ns: e[0].as_i64().unwrap(),
            stamp_ns: e[1].as_i64().unwrap() * 1000,
            quality: e[2].as_i64().unwrap(),
            pose_var: e[3].as_f64().unwrap_or(f64::NAN),
        })
        .collect()
}

/// How far (ms) `stamp` is from the nearest of `times` moved onto our clock by `shift`.
fn stamp_err_ms(stamp: i64, times: &[i64], shift: i64) -> f64 {
    let t = stamp - shift;
    let k = times.partition_point(|&x| x < t);
    [k.checked_sub(1), Some(k)]
        .into_iter()
        .flatten()
        .filter_map(|i| times.get(i))
        .map(|&x| (x - t).abs() as f64 * 1e-6)
        .fold(f64::INFINITY, f64::min)
}

/// EKF2's view of the whole stream: nothing refused by its acceptance rule, no unknown
/// covariance or failed quality, `time_usec` strictly increasing.
fn assert_ekf2_accepts_all(j: &serde_json::Value) {
    for k in [
        "time_usec_non_increasing",
        "ev_rejected_not_newer",
        "ev_rejected_too_close",
        "ev_quality_rejected",
        "ev_nan_covariance",
    ] {
        assert_eq!(f(j, k), 0.0, "{k}: {j}");
    }
    assert_eq!(f(j, "ev_accepted"), f(j, "odometry"));
}

/// Every ODOMETRY's stamp (its state's measurement time on our clock) precedes its receipt by
/// the autopilot (same machine, same CLOCK_MONOTONIC): a stamp from the future would be a
/// wrong clock anchor.
fn assert_measured_before_received(j: &serde_json::Value) {
    let log = odometry_log(j);
    let ahead = log.iter().filter(|o| o.stamp_ns > o.rx_ns).count();
    let lag: Vec<f64> = log
        .iter()
        .map(|o| (o.rx_ns - o.stamp_ns) as f64 * 1e-6)
        .collect();
    println!(
        "stamp -> received, ms: min {:.1} max {:.1}",
        lag.iter().copied().fold(f64::INFINITY, f64::min),
        lag.iter().copied().fold(f64::NEG_INFINITY, f64::max)
    );
    assert_eq!(
        ahead,
        0,
        "{ahead} of {} stamped after their receipt",
        log.len()
    );
}

/// One `rpeod run --follow` against the fake autopilot.
struct FollowRun<'a> {
    /// The simulated flight has a walking target.
    target: bool,
    /// Extra `[follow]` keys.
    follow: &'a str,
    fake_args: &'a [&'a str],
    /// How long the fake autopilot runs, s.
    fake_s: f64,
    /// SIGUSR1 (an estimator reset) this long after the start, s.
    reset_at_s: Option<f64>,
    /// SIGTERM this long after the start, s (the fake still running); None: after the fake ends.
    sigterm_at_s: Option<f64>,
}

/// What a [`FollowRun`] gave: the fake's measurements, rpeod's report and log, and how long
/// rpeod took to stop after SIGTERM (s).
struct FollowOutcome {
    fake: serde_json::Value,
    report: serde_json::Value,
    log: String,
    stop_s: f64,
}

const STANDOFF_M: f64 = 2.5;
const HEIGHT_M: f64 = 1.0;

/// Runs `run`; None (after saying why) when python with pymavlink or the model is missing.
fn run_follow(run: &FollowRun) -> Option<FollowOutcome> {
    let Some(python) = python_with_pymavlink() else {
        skip_or_panic("no python with pymavlink (see .ci/run, or set RPEOD_PYTHON)");
        return None;
    };
    let model = common::shared("models/yolov5n/yolov5n.onnx")?;
    let dir = tempfile::tempdir().unwrap();
    let seq = dir.path().join("seq");
    let t = Instant::now();
    simulate(
        &seq,
        &SimOptions {
            seconds: 14.0,
            target: run.target,
            depth: true,
            rate_cam_hz: 10.0,
            photos: common::shared("data/images"),
            ..SimOptions::default()
        },
        &|_, _| {},
    )
    .unwrap();
    eprintln!("simulated in {:.1} s", t.elapsed().as_secs_f64());
    let cfg = dir.path().join("config.toml");
    std::fs::write(
        &cfg,
        format!(
            "[follow]\nstandoff_m = {STANDOFF_M}\nheight_m = {HEIGHT_M}\nrequest_offboard = true\nrequest_arm = true\n{}\n\
             [service]\nstatus_interval_s = 2.0\n",
            run.follow
        ),
    )
    .unwrap();
    let port = free_udp_port();
    let ready = dir.path().join("fake.ready");
    let (standoff, height) = (STANDOFF_M.to_string(), HEIGHT_M.to_string());
    let mut fake = fake_command(&python, port, run.fake_s, &seq, run.fake_args)
        .args(["--standoff", &standoff, "--height", &height])
        .args(["--ready-file", ready.to_str().unwrap()])
        .spawn()
        .unwrap();
    let log_path = dir.path().join("rpeod.log");
    let t = Instant::now();
    let mut rpeod = spawn_rpeod(
        &cfg,
        &seq,
        port,
        &[
            "--speed",
            "1",
            "--follow",
            "--model",
            model.to_str().unwrap(),
        ],
        &log_path,
    );
    let pid = nix::unistd::Pid::from_raw(rpeod.id() as i32);
    let log = || std::fs::read_to_string(&log_path).unwrap_or_default();
    // The schedule below counts from the fake's first message from rpeod, whatever rpeod's
    // and python's start-up took on a loaded machine.
    while !ready.exists() {
        if let Some(s) = fake.try_wait().unwrap() {
            panic!("the fake autopilot ended at start ({s:?})");
        }
        assert!(
            rpeod.try_wait().unwrap().is_none() && t.elapsed() < Duration::from_secs(120),
            "rpeod did not start talking:\n{}",
            log()
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    let start = Instant::now();
    let sleep_until = |s: f64| {
        let left = s - start.elapsed().as_secs_f64();
        if left > 0.0 {
            std::thread::sleep(Duration::from_secs_f64(left));
        }
    };
    if let Some(at) = run.reset_at_s {
        sleep_until(at);
        nix::sys::signal::kill(pid, nix::sys::signal::Signal::SIGUSR1).unwrap();
    }
    let fake_done = |fake: std::process::Child, log: &str| {
        let o = fake.wait_with_output().unwrap();
        assert!(
            o.status.success(),
            "fake autopilot failed:\n{}\nrpeod log:\n{log}",
            common::stderr(&o)
        );
        o
    };
    let mut fake = Some(fake);
    let mut fake_out = None;
    match run.sigterm_at_s {
        Some(at) => sleep_until(at),
        None => fake_out = Some(fake_done(fake.take().unwrap(), &log())),
    }
    assert!(
        rpeod.try_wait().unwrap().is_none(),
        "rpeod exited early:\n{}",
        log()
    );
    // SIGTERM: a clean exit, quickly.
    let t = Instant::now();
    nix::sys::signal::kill(pid, nix::sys::signal::Signal::SIGTERM).unwrap();
    let status = loop {
        if let Some(s) = rpeod.try_wait().unwrap() {
            break s;
        }
        assert!(
            t.elapsed() < Duration::from_secs(5),
            "rpeod ignores SIGTERM"
        );
        std::thread::sleep(Duration::from_millis(10));
    };
    let stop_s = t.elapsed().as_secs_f64();
    let fake_out = fake_out.unwrap_or_else(|| fake_done(fake.take().unwrap(), &log()));
    let (fake, report, log) = reports(&fake_out, &mut rpeod, status, &log_path);
    for l in log.lines().filter(|l| {
        l.contains("status:") || l.contains("WARN") || l.contains("follow") || l.contains("PX4")
    }) {
        println!("{l}");
    }
    Some(FollowOutcome {
        fake,
        report,
        log,
        stop_s,
    })
}

/// The commands the fake autopilot received with `command` (and, when given, `param2`).
fn commands(j: &serde_json::Value, command: u32, param2: Option<f64>) -> Vec<serde_json::Value> {
    j["commands"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|c| c["command"] == command && param2.is_none_or(|p| c["param2"] == p))
        .cloned()
        .collect()
}

/// The whole service, once: odometry, heartbeat, timesync, follow setpoints, OFFBOARD/arm
/// requests once the target is tracked, a forced reset, malformed input, and SIGTERM while PX4
/// flies OFFBOARD: the failsafe (AUTO.LOITER; `hold` on a lost target) acknowledged and seen.
#[test]
fn service_against_a_fake_autopilot() {
    let _serial = serial();
    let Some(o) = run_follow(&FollowRun {
        target: true,
        follow: "failsafe = \"hold\"\ntrack_before_request_s = 1.0",
        // A ground station and random datagrams from another port throughout the flight.
        fake_args: &["--foreign"],
        fake_s: 12.0,
        reset_at_s: Some(5.0),
        sigterm_at_s: Some(10.5),
    }) else {
        return;
    };
    let (j, r, log) = (&o.fake, &o.report, &o.log);
    // Within a second, plus the failsafe's round trip to the autopilot.
    assert!(o.stop_s < 1.5, "stopped in {:.2} s", o.stop_s);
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
    assert!((f(j, "heartbeat_hz") - 1.0).abs() < 0.1);
    assert!(hb.iter().all(|h| h["type"] == 18 && h["autopilot"] == 8));
    // ODOMETRY: one per camera frame (10 Hz), each stamped with its frame's capture time on
    // our clock, all accepted by EKF2's rule; quaternions, frames, estimator, ground truth.
    assert!(
        f(j, "odometry_hz") >= 9.0,
        "ODOMETRY at {} Hz",
        j["odometry_hz"]
    );
    assert_ekf2_accepts_all(j);
    assert_measured_before_received(j);
    assert!(f(j, "quat_norm_err_max") < 1e-6);
    assert_eq!(j["bad_frames"], 0);
    assert_eq!(j["bad_estimator_type"], 0);
    assert!(f(j, "pos_err_samples") > 60.0);
    // The sliding-window VIO against the simulator's ground truth (after PX4's initial
    // alignment, in the fake), through a forced reset half way.
    assert!(
        f(j, "pos_err_median") < 0.05 && f(j, "pos_err_max") < 0.15,
        "position error median {} m, max {} m",
        j["pos_err_median"],
        j["pos_err_max"]
    );
    // Attitudes are compared with the ground-truth sample nearest in *space* (the fake cannot
    // match times), which on a hovering start or a crossing picks a differently tilted sample.
    assert!(
        f(j, "att_err_median_deg") < 2.0 && f(j, "att_err_max_deg") < 10.0,
        "attitude error median {} deg, max {} deg",
        j["att_err_median_deg"],
        j["att_err_max_deg"]
    );
    assert!(
        f(j, "gt_progress") > 50.0,
        "ODOMETRY must move along the trajectory"
    );
    assert!(f(j, "quality_min") >= 1.0, "quality {}", j["quality_min"]);
    // The SIGUSR1 reset: reset_counter went 0 -> 1.
    assert_eq!(j["reset_counter_values"], serde_json::json!([0, 1]));
    // TIMESYNC both ways: our requests answered on CLOCK_MONOTONIC; rpeod measured our 5 s offset.
    assert!(f(j, "timesync_replies") >= 0.8 * f(j, "timesync_requests_sent"));
    assert_eq!(j["timesync_bad_replies"], 0);
    assert!(f(j, "timesync_requests_from_rpeod") >= 5.0);
    let offset = f(r, "timesync_offset_ns");
    // README: within 1 ms of the truth on loopback (0.3 ms measured with the machine loaded).
    assert!((offset - 5e9).abs() < 1e6, "offset {offset} ns");
    // Malformed bytes (garbage, a truncated frame, a bad checksum) were sent three times and
    // rpeod kept answering and streaming after the last of them.
    assert_eq!(j["garbage_sent"], 3);
    assert!(f(j, "replies_after_garbage") >= 1.0);
    assert!(f(j, "odometry_after_garbage") >= 10.0);
    // The foreign sender (system 42 and random datagrams from its own port) got nothing from
    // rpeod while the autopilot kept its rates (above and below), and all of it was counted.
    assert!(f(j, "foreign_sent") >= 80.0 && f(j, "foreign_garbage_sent") >= 80.0);
    assert_eq!(
        j["foreign_received"], 0,
        "rpeod answered the foreign sender"
    );
    let link = &r["link"];
    // (Counted from when rpeod was first heard: its socket was open by then.)
    assert!(
        f(link, "foreign") + f(link, "before_lock") >= f(j, "foreign_sent_heard"),
        "foreign messages not counted: {link}"
    );
    assert!(
        f(link, "garbage_bytes") >= f(j, "foreign_garbage_bytes_heard")
            && f(link, "bad_frames") >= 3.0,
        "garbage not counted: {link}"
    );
    // Follow: position + yaw setpoints at >= 10 Hz in LOCAL_NED, at the standoff from the
    // target's ground truth while it is tracked.
    assert!(
        f(j, "setpoint_hz") >= 10.0,
        "setpoints at {} Hz",
        j["setpoint_hz"]
    );
    assert_eq!(j["setpoint_bad"], 0);
    // Following begins once PX4 is armed (before, on the ground, the setpoint is the vehicle's
    // own position), and the target leaves the view a few seconds in.
    assert!(
        f(j, "setpoint_following") >= 10.0,
        "only {} setpoints at the standoff (detections {}, target updates {})",
        j["setpoint_following"],
        r["detections"],
        r["target_updates"]
    );
    assert!(f(j, "setpoint_yaw_err_max_deg") < 15.0);
    // The target walks out of view in this flight: the setpoint then holds still.
    assert!(
        f(j, "holds_after_following") >= 10.0,
        "a lost target should produce a hold"
    );
    // OFFBOARD then ARM, after >= 1 s of setpoints and with the target tracked, each
    // acknowledged once; then, on SIGTERM, the failsafe AUTO.LOITER (main 4, sub 3).
    let first_sp = f(j, "first_setpoint_t");
    let offboard = commands(j, 176, Some(6.0));
    assert_eq!(
        offboard.len(),
        1,
        "OFFBOARD once (acknowledged): {}",
        j["commands"]
    );
    let mode = &offboard[0];
    assert_eq!(mode["param1"].as_f64(), Some(1.0));
    assert!(
        f(mode, "t") - first_sp >= 0.9,
        "OFFBOARD asked {} s after the stream began",
        f(mode, "t") - first_sp
    );
    let arm = commands(j, 400, None);
    assert_eq!(arm.len(), 1, "ARM once: {}", j["commands"]);
    assert_eq!(arm[0]["param1"].as_f64(), Some(1.0));
    assert!(f(&arm[0], "t") >= f(mode, "t"));
    let failsafe = commands(j, 176, Some(4.0));
    assert_eq!(failsafe.len(), 1, "one failsafe request: {}", j["commands"]);
    assert_eq!(failsafe[0]["param3"].as_f64(), Some(3.0), "AUTO.LOITER");
    assert!(f(&failsafe[0], "t") > f(&arm[0], "t"));
    assert_eq!(j["commands"].as_array().unwrap().len(), 3);
    assert_eq!(
        j["final_mode"],
        serde_json::json!({"main": 4, "sub": 3, "armed": true})
    );
    assert!(
        log.contains("PX4 is in the failsafe mode AUTO.LOITER"),
        "{log}"
    );
    // rpeod's count of the same.
    let fr = &r["follow"];
    assert_eq!(
        (
            f(fr, "offboard_accepted"),
            f(fr, "arm_accepted"),
            f(fr, "failsafe_acked"),
            f(fr, "failsafe_mode_seen"),
            f(fr, "left_offboard"),
        ),
        (1.0, 1.0, 1.0, 1.0, 0.0),
        "{fr}"
    );
    assert_eq!(fr["failsafe"], "confirmed");
    // The PX4 parameters were read, all safe.
    assert_eq!(fr["px4_params"]["EKF2_EV_CTRL"], 15.0, "{fr}");
    assert_eq!(fr["px4_params"]["COM_OF_LOSS_T"], 1.0, "{fr}");
    assert_eq!(fr["px4_param_warnings"], serde_json::json!([]));
    // rpeod's own view.
    assert!(f(r, "frames_in") >= 80.0);
    assert_eq!(r["estimator"], "sliding-window VIO");
    assert_eq!(r["vision"]["state"], "tracking", "{}", r["vision"]);
    assert!(
        log.contains("vision tracking"),
        "the status line names the state"
    );
    println!(
        "latency: frame -> ODOMETRY {}, stamp -> ODOMETRY {}",
        r["latency_frame_to_odometry"], r["latency_stamp_to_odometry"]
    );
}

/// No target, a vehicle on the ground, arming allowed: nothing is requested, no setpoint is
/// above the vehicle; an unsafe PX4 setting (EKF2_EV_QMIN 0) is read and warned about.
#[test]
fn follow_without_a_target_never_arms_or_climbs() {
    let _serial = serial();
    let Some(o) = run_follow(&FollowRun {
        target: false,
        follow: "",
        fake_args: &["--landed", "--param", "EKF2_EV_QMIN=0"],
        fake_s: 9.0,
        reset_at_s: None,
        sigterm_at_s: None,
    }) else {
        return;
    };
    let (j, r, log) = (&o.fake, &o.report, &o.log);
    assert_eq!(j["commands"], serde_json::json!([]), "no OFFBOARD, no ARM");
    assert!(
        f(j, "setpoints") >= 50.0,
        "setpoints stream: {}",
        j["setpoints"]
    );
    assert_eq!(j["setpoints_above_vehicle"], 0);
    assert!(
        f(j, "setpoint_max_climb_m") <= 0.1,
        "a setpoint {} m above the vehicle",
        j["setpoint_max_climb_m"]
    );
    let fr = &r["follow"];
    assert_eq!(fr["state"], "waiting", "{fr}");
    assert_eq!(
        (
            f(fr, "offboard_requests"),
            f(fr, "arm_requests"),
            f(fr, "failsafe_requests")
        ),
        (0.0, 0.0, 0.0),
        "{fr}"
    );
    // Each parameter asked for and answered (once each: no retry after the answer).
    let asked = j["param_requests"].as_array().unwrap();
    for p in [
        "EKF2_EV_CTRL",
        "EKF2_HGT_REF",
        "EKF2_EV_QMIN",
        "COM_OF_LOSS_T",
        "COM_OBL_RC_ACT",
    ] {
        assert_eq!(
            asked.iter().filter(|a| *a == p).count(),
            1,
            "{p}: {asked:?}"
        );
        assert!(fr["px4_params"][p].is_number(), "{p} not read: {fr}");
    }
    assert_eq!(fr["px4_params"]["EKF2_EV_QMIN"], 0.0);
    let warnings = fr["px4_param_warnings"].as_array().unwrap();
    assert_eq!(warnings.len(), 1, "{warnings:?}");
    assert!(
        warnings[0]
            .as_str()
            .unwrap()
            .starts_with("EKF2_EV_QMIN = 0")
    );
    assert!(
        log.lines()
            .any(|l| l.contains("WARN") && l.contains("EKF2_EV_QMIN")),
        "{log}"
    );
}

/// OFFBOARD accepted, then the pilot switches to POSCTL: rpeod never asks for OFFBOARD again
/// (the target still tracked and followed), and its SIGTERM failsafe leaves the pilot's mode
/// alone.
#[test]
fn a_pilot_switch_out_of_offboard_is_respected() {
    let _serial = serial();
    let Some(o) = run_follow(&FollowRun {
        target: true,
        // As soon as the target is tracked: this test is about what follows OFFBOARD.
        follow: "track_before_request_s = 0.0",
        fake_args: &["--pilot-switch-after-offboard", "1.0"],
        fake_s: 11.0,
        reset_at_s: None,
        sigterm_at_s: Some(10.5),
    }) else {
        return;
    };
    let (j, r) = (&o.fake, &o.report);
    assert!(
        j["pilot_switch_t"].is_number(),
        "OFFBOARD never entered (detections {}, target updates {}): {}",
        r["detections"],
        r["target_updates"],
        r["follow"]
    );
    let switch_t = f(j, "pilot_switch_t");
    let offboard = commands(j, 176, Some(6.0));
    assert_eq!(offboard.len(), 1, "{}", j["commands"]);
    assert!(f(&offboard[0], "t") < switch_t);
    let after: Vec<_> = j["commands"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|c| f(c, "t") > switch_t)
        .collect();
    assert!(
        after.is_empty(),
        "commands after the pilot's switch: {after:?}"
    );
    assert!(
        f(j, "following_after_pilot_switch") >= 1.0,
        "the target was still followed after the switch: {j}"
    );
    assert!(switch_t < 10.0, "the switch came late: {switch_t} s");
    assert_eq!(j["final_mode"]["main"], 3, "POSCTL: {}", j["final_mode"]);
    let fr = &r["follow"];
    assert_eq!(fr["state"], "released", "{fr}");
    assert_eq!(
        (f(fr, "left_offboard"), f(fr, "failsafe_requests")),
        (1.0, 0.0),
        "{fr}"
    );
}

/// A tracked target, but PX4's LOCAL_POSITION_NED 2 m from ours (EKF2 not on our frame):
/// OFFBOARD is never requested, and the reason is counted and logged.
#[test]
fn offboard_is_refused_while_px4_disagrees_on_the_position() {
    let _serial = serial();
    let Some(o) = run_follow(&FollowRun {
        target: true,
        follow: "",
        fake_args: &["--local-position-offset", "2.0"],
        fake_s: 9.0,
        reset_at_s: None,
        sigterm_at_s: None,
    }) else {
        return;
    };
    let (j, r, log) = (&o.fake, &o.report, &o.log);
    assert_eq!(j["commands"], serde_json::json!([]), "no OFFBOARD, no ARM");
    let fr = &r["follow"];
    assert!(f(fr, "blocked_by_position") >= 1.0, "{fr}");
    assert_eq!(f(fr, "offboard_requests"), 0.0, "{fr}");
    assert!(
        log.contains("no OFFBOARD/ARM request while PX4's LOCAL_POSITION_NED disagrees"),
        "{log}"
    );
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

/// The MAVLink IMU source end to end: the fake autopilot streams the simulated sequence's IMU
/// as HIGHRES_IMU (FRD, on its own clock 5 s ahead of ours) once rpeod asks with
/// SET_MESSAGE_INTERVAL (the first request goes unanswered: rpeod must retry), and injects three
/// NaN samples; rpeod replays only the camera of the same sequence, live on CLOCK_MONOTONIC,
/// maps the IMU onto its clock through TIMESYNC and must still track the ground truth, compared
/// at ODOMETRY's own timestamps.
#[test]
fn mavlink_imu_against_a_fake_autopilot() {
    let _serial = serial();
    let Some(python) = pymavlink_or_skip() else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let seconds = 12.0;
    let seq = simulated(dir.path(), seconds);
    let cam = dir.path().join("cam");
    common::camera_only_copy(&seq, &cam);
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
    let mut rpeod = spawn_rpeod(&cfg, &cam, port, &[], &log_path);
    let epoch_arg = epoch.to_string();
    let fake = run_fake(
        &python,
        port,
        15.0,
        &seq,
        &[
            "--imu-epoch-mono-ns",
            &epoch_arg,
            "--ignore-interval-requests",
            "1",
            "--nan-imu",
            "3",
        ],
    );
    assert_fake_ok(&fake, &log_path);
    // rpeod ends by itself with the camera (12 s after the epoch).
    let t = Instant::now();
    let status = loop {
        if let Some(s) = rpeod.try_wait().unwrap() {
            break s;
        }
        if t.elapsed() > Duration::from_secs(10) {
            let _ = rpeod.kill();
            let log = std::fs::read_to_string(&log_path).unwrap_or_default();
            panic!("rpeod did not end with its camera:\n{log}");
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    let (j, r, log) = reports(&fake, &mut rpeod, status, &log_path);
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
    assert!(f(&j, "odometry_time_matched") > 60.0, "{j}");
    // Every stamp is a camera frame's capture time (the replay's due time on our clock).
    assert_ekf2_accepts_all(&j);
    assert_measured_before_received(&j);
    let cam = stream_times(&seq, "cam0");
    let shift = epoch - cam[0];
    assert_eq!(r["odometry_stamp_shift_ns"], 0);
    for o in odometry_log(&j) {
        let e = stamp_err_ms(o.stamp_ns, &cam, shift);
        assert!(e < 1.0, "stamp {} is {e} ms from any frame", o.stamp_ns);
    }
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
    assert!(f(&j, "gt_progress") > 50.0);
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

/// MAVLink 2 signing against pymavlink's: rpeod's frames verify with the shared key, the
/// autopilot's signed ones are heard, and its unsigned and replayed TIMESYNC requests are
/// refused (never answered) and counted.
#[test]
fn signed_link_against_a_fake_autopilot() {
    let _serial = serial();
    let Some(python) = pymavlink_or_skip() else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    // Longer than the fake's 6 s, with room for its start on a loaded machine.
    let seq = simulated(dir.path(), 12.0);
    let key_hex = "5e".repeat(16) + &"c7".repeat(16);
    let key = dir.path().join("mavlink.key");
    std::fs::write(&key, format!("{key_hex}\n")).unwrap();
    let state = dir.path().join("state");
    let cfg = dir.path().join("config.toml");
    std::fs::write(
        &cfg,
        format!(
            "[mavlink]\nsigning_key = \"{}\"\nsigning_link_id = 3\nsigning_state_dir = \"{}\"\n\
             [service]\nstatus_interval_s = 2.0\n",
            key.display(),
            state.display()
        ),
    )
    .unwrap();
    let port = free_udp_port();
    let log_path = dir.path().join("rpeod.log");
    let mut rpeod = spawn_rpeod(&cfg, &seq, port, &["--speed", "1"], &log_path);
    let fake = run_fake(
        &python,
        port,
        6.0,
        &seq,
        &[
            "--signing-key",
            &key_hex,
            "--signing-link-id",
            "1",
            "--inject-unsigned",
            "4",
            "--replay",
            "3",
        ],
    );
    let status = stop(&mut rpeod);
    let (j, r, _log) = reports(&fake, &mut rpeod, status, &log_path);
    // rpeod's side verified by pymavlink: everything signed with the key, nothing refused.
    assert_eq!(j["rpeod_unsigned_or_bad"], 0, "{j}");
    assert!(
        f(&j, "odometry_hz") >= 9.0,
        "ODOMETRY at {} Hz",
        j["odometry_hz"]
    );
    assert!(
        f(&j, "rpeod_signed_ok") >= f(&j, "odometry"),
        "signed {} of {} ODOMETRY",
        j["rpeod_signed_ok"],
        j["odometry"]
    );
    // The autopilot's signed side heard: its requests answered, its offset measured.
    assert!(f(&j, "timesync_replies") >= 0.8 * (f(&j, "timesync_requests_sent") - 1.0));
    assert!(r["timesync_offset_ns"].as_f64().is_some(), "{r}");
    // Unsigned and replayed requests never answered, and counted as such.
    assert_eq!(
        (f(&j, "unsigned_sent"), f(&j, "replay_sent")),
        (4.0, 3.0),
        "{j}"
    );
    assert_eq!(
        (j["unsigned_answered"].clone(), j["replay_answered"].clone()),
        (0.into(), 0.into())
    );
    let link = &r["link"];
    assert!(f(link, "unsigned_rejected") >= 4.0, "{link}");
    assert!(f(link, "replayed_rejected") >= 3.0, "{link}");
    // The fake's corrupted HEARTBEAT (its last byte flipped, here the signature's) fails the
    // signature, not the checksum.
    assert!(
        (1.0..=f(&j, "garbage_sent")).contains(&f(link, "bad_signature")),
        "{link}"
    );
    // The timestamp reservation is on disk for the next run.
    let stored = std::fs::read_to_string(state.join("mavlink-signing-timestamp")).unwrap();
    assert!(stored.trim().parse::<u64>().is_ok(), "{stored:?}");
}

/// A dead camera: from 10 s to 12 s of the recording every cam0 image is text (undecodable, so
/// no frame reaches the estimator while the IMU goes on). Vision must turn degraded within
/// 0.5 s of the last good frame (ODOMETRY then carries IMU-propagated states with a growing
/// covariance and a falling quality), lost and ODOMETRY stopped within 1.5 s, and tracking
/// again, with ODOMETRY, once frames return; EKF2's acceptance rule refuses nothing.
#[test]
fn a_dead_camera_degrades_stops_odometry_and_recovers() {
    let _serial = serial();
    let Some(python) = python_with_pymavlink() else {
        skip_or_panic("no python with pymavlink (see .ci/run, or set RPEOD_PYTHON)");
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let seq = dir.path().join("seq");
    simulate(
        &seq,
        &SimOptions {
            seconds: 15.0,
            rate_cam_hz: 10.0,
            photos: common::shared("data/images"),
            ..SimOptions::default()
        },
        &|_, _| {},
    )
    .unwrap();
    let cam = stream_times(&seq, "cam0");
    // Late enough for the fake autopilot to be listening (python starts slowly on a loaded
    // machine), with 3 s of frames after it.
    let (dead_from, dead_to) = (cam[0] + 10_000_000_000, cam[0] + 12_000_000_000);
    let mut killed = 0;
    for &t in cam.iter().filter(|&&t| (dead_from..dead_to).contains(&t)) {
        let png = seq.join(format!("mav0/cam0/data/{t}.png"));
        assert!(png.is_file(), "{}", png.display());
        std::fs::write(&png, "this camera is dead\n").unwrap();
        killed += 1;
    }
    assert_eq!(killed, 20);
    let cfg = dir.path().join("config.toml");
    std::fs::write(&cfg, "[service]\nstatus_interval_s = 1.0\n").unwrap();
    let port = free_udp_port();
    let log_path = dir.path().join("rpeod.log");
    let mut rpeod = spawn_rpeod(&cfg, &seq, port, &[], &log_path);
    let fake = run_fake(&python, port, 16.0, &seq, &[]);
    let status = stop(&mut rpeod);
    let (j, r, log) = reports(&fake, &mut rpeod, status, &log_path);
    for l in log
        .lines()
        .filter(|l| l.contains("status:") || l.contains("vision"))
    {
        println!("{l}");
    }
    println!("vision: {}", r["vision"]);
    println!(
        "ODOMETRY gaps seen by the autopilot: {}",
        j["odometry_gaps"]
    );
    assert_ekf2_accepts_all(&j);
    assert_measured_before_received(&j);

    // Our clock = the recording's + shift (the ODOMETRY stream's anchor). The reference is
    // the autopilot's receipt of the last pre-blackout frame's ODOMETRY: fresh vision until
    // then (health runs from the estimates' publication; their stamps carry the capture).
    let shift = r["odometry_stamp_shift_ns"].as_i64().expect("stamp shift");
    let (dead_from, first_back) = (
        dead_from + shift,
        cam.iter().find(|&&t| t >= dead_to).unwrap() + shift,
    );
    let odo = odometry_log(&j);
    let good = *odo
        .iter()
        .rev()
        .find(|o| o.stamp_ns < dead_from && stamp_err_ms(o.stamp_ns, &cam, shift) < 0.002)
        .expect("a frame's ODOMETRY before the blackout");
    let transitions: Vec<(i64, String)> = r["vision"]["log"]
        .as_array()
        .unwrap()
        .iter()
        .map(|t| {
            (
                t["mono_ns"].as_i64().unwrap(),
                t["to"].as_str().unwrap().to_string(),
            )
        })
        .collect();
    let after = |from: i64, to: &str| {
        transitions
            .iter()
            .find(|(t, s)| *t > from && s == to)
            .map(|(t, _)| *t)
            .unwrap_or_else(|| panic!("no {to} after {from}: {transitions:?}"))
    };
    let s = |ns: i64| ns as f64 * 1e-9;
    let degraded = after(good.rx_ns, "degraded");
    let lost = after(degraded, "lost");
    let back = after(lost, "tracking");
    println!(
        "last frame's ODOMETRY -> degraded {:.3} s, -> lost {:.3} s; frames back -> tracking {:.3} s",
        s(degraded - good.rx_ns),
        s(lost - good.rx_ns),
        s(back - first_back)
    );
    assert!(
        (0.28..=0.5).contains(&s(degraded - good.rx_ns)),
        "degraded {:.3} s after the last frame's ODOMETRY",
        s(degraded - good.rx_ns)
    );
    assert!(
        s(lost - good.rx_ns) <= 1.5,
        "lost after {:.3} s",
        s(lost - good.rx_ns)
    );

    // What the autopilot saw: after the last frame, IMU-propagated states with growing
    // variance and falling quality, then nothing until the camera is back.
    let gap: Vec<&Odo> = odo
        .iter()
        .filter(|o| o.stamp_ns > good.stamp_ns && o.stamp_ns < first_back / 1000 * 1000)
        .collect();
    assert!(gap.len() >= 5, "propagated ODOMETRY in the gap: {gap:?}");
    assert!(
        gap.windows(2)
            .all(|w| w[1].pose_var > w[0].pose_var && w[1].quality <= w[0].quality),
        "{gap:?}"
    );
    assert!(
        gap.last().unwrap().quality < good.quality,
        "{gap:?} after {good:?}"
    );
    assert!(gap.first().unwrap().pose_var > good.pose_var);
    let last_rx = gap.last().unwrap().rx_ns;
    assert!(
        s(last_rx - good.rx_ns) <= 1.5,
        "ODOMETRY went on {:.3} s after the last frame's",
        s(last_rx - good.rx_ns)
    );
    let resumed = odo
        .iter()
        .find(|o| o.stamp_ns >= first_back)
        .expect("ODOMETRY once frames return");
    assert!(
        s(resumed.rx_ns - first_back) < 2.0,
        "ODOMETRY resumed {:.3} s after the frames",
        s(resumed.rx_ns - first_back)
    );
    assert!(f(&r, "odometry_degraded") >= 5.0, "{r}");
    let seconds = &r["vision"]["seconds"];
    assert!(seconds[2].as_f64().unwrap() > 0.5, "degraded {seconds}");
    assert!(seconds[3].as_f64().unwrap() > 0.5, "lost {seconds}");
}
