//! The soak and fault test, short (CI) version: `tools/soak.py` flies a closed 12 s lap in
//! loops for 45 s of `rpeod run` against `tools/fake_autopilot.py` (PX4's IMU over MAVLink),
//! with a camera blackout, frozen frames, an IMU gap and IMU spikes in every lap, a 5 s link
//! loss and an autopilot reboot (TIMESYNC jump, HIGHRES_IMU forgotten). The 20-minute
//! benchmark is the same tool with `--minutes 20` (BENCHMARKS.md).
//!
//! The service's own recovery is asserted for every fault (ODOMETRY flowing again, the
//! HIGHRES_IMU interval asked for again and the clock jump noticed after the reboot, no IMU
//! sample lost unexplained, the spikes replaced and the IMU breaks counted); the ESTIMATE's
//! recovery (position error back under 0.3 m) for the camera blackout, the frozen frames, the
//! 200 ms IMU gap and the spikes on their first occurrence (before the link faults). The link
//! loss and the reboot are 5 s without IMU: the estimator resets when it resumes (the autopilot
//! sees ODOMETRY stop, then a `reset_counter` step) from its last state, so the position is
//! back within [`BREAK_ERR_M`] only (the motion during the break is unknown; how the reset
//! resumes is the estimator's).
//!
//! Needs python3 with pymavlink (CI's `target/ci-venv`, or `RPEOD_PYTHON`); skips otherwise
//! unless `RPEOD_REQUIRE_SHARED` is set.

mod common;

/// The position error allowed after a 5 s IMU break (the lap's speed is about 1.5 m/s), m.
const BREAK_ERR_M: f64 = 1.5;

use std::path::Path;
use std::process::Command;

fn f(j: &serde_json::Value, k: &str) -> f64 {
    j[k].as_f64()
        .unwrap_or_else(|| panic!("`{k}` missing in {j}"))
}

#[test]
fn soak_with_faults_recovers_from_each() {
    let Some(python) = common::python_with_pymavlink() else {
        if std::env::var_os(common::REQUIRE_SHARED_ENV).is_some_and(|v| !v.is_empty() && v != "0") {
            panic!(
                "no python with pymavlink, and {} forbids skipping",
                common::REQUIRE_SHARED_ENV
            );
        }
        eprintln!("SKIPPED: no python with pymavlink (see .ci/run, or set RPEOD_PYTHON)");
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let out = Command::new(&python)
        .arg(Path::new(env!("CARGO_MANIFEST_DIR")).join("tools/soak.py"))
        .args(["--seconds", "45", "--period", "12", "--rss-from", "20"])
        .args([
            "--faults",
            "camera_blackout,frozen_frames,imu_gap,imu_spikes,link_loss,reboot",
        ])
        .args(["--out", dir.path().to_str().unwrap()])
        .args(["--rpeod", env!("CARGO_BIN_EXE_rpeod")])
        .args(["--python", python.to_str().unwrap()])
        .output()
        .unwrap();
    let log = std::fs::read_to_string(dir.path().join("rpeod.log")).unwrap_or_default();
    assert!(
        out.status.success(),
        "soak.py failed:\n{}\n{}\nrpeod log:\n{log}",
        common::stdout(&out),
        common::stderr(&out)
    );
    let j: serde_json::Value = serde_json::from_str(common::stdout(&out).trim()).unwrap();
    println!("{j:#}");
    assert_eq!(j["rpeod_exit"], 0, "{log}");
    assert_eq!(j["rpeod_log"]["panicked"], false, "{log}");
    assert_eq!(j["report"]["stop_reason"], "duration", "{}", j["report"]);

    // Continuous time: every lap replayed, no reset at the wraps or the faults.
    assert!(f(&j, "loops") >= 5.0);
    // (10 Hz, less the 2 s blackout of each 12 s lap.)
    assert!(
        f(&j["report"], "frames_in") >= 0.8 * 10.0 * 40.0 * 10.0 / 12.0,
        "{}",
        j["report"]
    );
    let wraps = &j["wraps"];
    assert!(f(wraps, "count") >= 3.0, "{wraps}");
    assert_eq!(f(wraps, "with_reset"), 0.0, "a reset at a wrap: {wraps}");

    // Memory: flat once warm (a leak of one frame a second would be ~5 MB here).
    let rss = &j["rss_kb"];
    assert!(f(rss, "growth_mb") < 5.0, "RSS {rss}");

    // No IMU sample lost inside rpeod: every HIGHRES_IMU received is used or counted with a
    // reason (and loopback UDP loses next to none).
    let imu = &j["imu"];
    assert_eq!(f(imu, "unexplained_drops"), 0.0, "{imu}");
    assert!(f(imu, "lost_in_transit") <= 20.0, "{imu}");
    assert!(
        f(&imu["rpeod_imu_mavlink"], "used") > 0.8 * 200.0 * 40.0,
        "{imu}"
    );

    // Each fault recovered: ODOMETRY flowing again within 2 s after the window.
    let faults = &j["faults"];
    for name in ["camera_blackout", "frozen_frames", "imu_gap", "imu_spikes"] {
        let v = &faults[name];
        assert!(f(v, "occurrences") >= 1.0, "{name}: {v}");
        assert_eq!(
            f(v, "recovered"),
            f(v, "occurrences"),
            "{name}: ODOMETRY not back within 2 s every time: {v}"
        );
        let first = &v["first"];
        assert!(
            f(first, "pos_err_before_m") < 0.5 && f(first, "pos_err_after_m") < 0.3,
            "{name}: the estimate did not recover: {first}"
        );
    }
    // Three spikes a lap replaced (the laps whose spikes fall in a link fault excepted).
    let report = &j["report"];
    assert!(f(report, "imu_spikes") >= 6.0, "{report}");
    // (After the reboot the IMU resumes once TIMESYNC has restarted: 3 answers, at 5 Hz once
    // the jump is suspected.)
    for (name, within) in [("link_loss", 3.0), ("reboot", 5.0)] {
        let v = &faults[name];
        let back = f(v, "first_after_end_s");
        assert!(back < within, "{name}: ODOMETRY back after {back} s: {v}");
        let resets = v["reset_counters"].as_array().unwrap();
        assert!(
            resets.len() >= 2,
            "{name}: no reset across the IMU break: {v}"
        );
        assert!(
            f(v, "pos_err_after_m") < BREAK_ERR_M,
            "{name}: the estimate did not come back: {v}"
        );
    }
    assert!(f(report, "imu_gaps") >= 2.0, "{report}");
    // The reboot: the clock jump detected, HIGHRES_IMU asked for again.
    let reboot = &faults["reboot"];
    assert!(
        !reboot["interval_requests_after"]
            .as_array()
            .unwrap()
            .is_empty(),
        "HIGHRES_IMU interval not re-requested after the reboot: {reboot}\n{log}"
    );
    assert!(f(&j["rpeod_log"], "clock_jumps") >= 1.0, "{log}");
}
