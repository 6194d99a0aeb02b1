//! `rpeod run` over a serial link (`--mavlink serial:DEVICE:BAUD`), the flight controller's
//! telemetry port on a vehicle. A pseudo-terminal pair (serialport's `TTYPort::pair`, openpty
//! underneath: no extra system package, no hardware) stands in for the cable; the test plays
//! PX4 on the master end with the crate's own framing: HEARTBEATs of an autopilot in, and
//! rpeod's HEARTBEAT and ODOMETRY read back and decoded.

mod common;

use std::io::{Read as _, Write as _};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use mavlink::MavHeader;
use mavlink::dialects::common::{
    HEARTBEAT_DATA, MavAutopilot, MavFrame, MavMessage, MavModeFlag, MavState, MavType,
};
use rpeod::link::framing::{Deframer, FrameCounts, encode};
use rpeod::sim::{SimOptions, simulate};
use serialport::{SerialPort as _, TTYPort};

/// PX4's HEARTBEAT (a quadrotor, system 1, autopilot component 1).
fn px4_heartbeat(seq: u8) -> Vec<u8> {
    let msg = MavMessage::HEARTBEAT(HEARTBEAT_DATA {
        custom_mode: 0,
        mavtype: MavType::MAV_TYPE_QUADROTOR,
        autopilot: MavAutopilot::MAV_AUTOPILOT_PX4,
        base_mode: MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
        system_status: MavState::MAV_STATE_STANDBY,
        mavlink_version: 3,
    });
    let header = MavHeader {
        system_id: 1,
        component_id: 1,
        sequence: seq,
    };
    encode(header, &msg, None)
}

#[test]
fn serial_link_heartbeats_both_ways_and_odometry_arrives() {
    let dir = tempfile::tempdir().unwrap();
    let seq = dir.path().join("seq");
    simulate(
        &seq,
        &SimOptions {
            seconds: 4.0,
            rate_cam_hz: 10.0,
            photos: None,
            ..SimOptions::default()
        },
        &|_, _| {},
    )
    .unwrap();
    // The ground-truth replay: this tests the link, not the VIO.
    let cfg = dir.path().join("config.toml");
    std::fs::write(
        &cfg,
        "[service]\nodometry = \"ground-truth\"\nstatus_interval_s = 1.0\n",
    )
    .unwrap();
    let (mut master, slave) = TTYPort::pair().expect("a pseudo-terminal pair");
    let device = slave.name().expect("the slave's path");
    master.set_timeout(Duration::from_millis(50)).unwrap();
    let log_path = dir.path().join("rpeod.log");
    let mut rpeod = Command::new(env!("CARGO_BIN_EXE_rpeod"))
        .args(["--config", cfg.to_str().unwrap(), "run"])
        .args(["--source", &format!("euroc:{}", seq.display())])
        .args(["--speed", "1"])
        .args(["--mavlink", &format!("serial:{device}:921600")])
        .env_remove("RUST_LOG")
        .env_remove("NOTIFY_SOCKET")
        .stdout(Stdio::piped())
        .stderr(std::fs::File::create(&log_path).unwrap())
        .spawn()
        .unwrap();
    let log = || std::fs::read_to_string(&log_path).unwrap_or_default();

    let (mut deframer, mut counts) = (Deframer::default(), FrameCounts::default());
    let (mut heartbeats, mut odometry, mut odometry_bad) = (0, 0, 0);
    let mut buf = [0u8; 4096];
    let mut next_hb = Instant::now();
    let mut seq_no = 0u8;
    let t = Instant::now();
    // The replay ends by itself after its 4 s (start-up on a loaded machine allowed for).
    while rpeod.try_wait().unwrap().is_none() {
        assert!(
            t.elapsed() < Duration::from_secs(60),
            "rpeod did not end with its source:\n{}",
            log()
        );
        if Instant::now() >= next_hb {
            master.write_all(&px4_heartbeat(seq_no)).unwrap();
            seq_no = seq_no.wrapping_add(1);
            next_hb += Duration::from_millis(500);
        }
        let n = match master.read(&mut buf) {
            Ok(n) => n,
            Err(e) if e.kind() == std::io::ErrorKind::TimedOut => 0,
            // The slave side closed (rpeod is exiting).
            Err(_) => break,
        };
        deframer.push(&buf[..n]);
        while let Some(frame) = deframer.next_frame(&mut counts) {
            match frame.decode() {
                Some(MavMessage::HEARTBEAT(h)) => {
                    assert_eq!(h.mavtype, MavType::MAV_TYPE_ONBOARD_CONTROLLER);
                    assert_eq!(h.autopilot, MavAutopilot::MAV_AUTOPILOT_INVALID);
                    heartbeats += 1;
                }
                Some(MavMessage::ODOMETRY(o)) => {
                    let finite = [o.x, o.y, o.z].iter().all(|v| v.is_finite())
                        && o.q.iter().all(|v| v.is_finite());
                    if finite && o.frame_id == MavFrame::MAV_FRAME_LOCAL_FRD && o.time_usec > 0 {
                        odometry += 1;
                    } else {
                        odometry_bad += 1;
                    }
                }
                _ => {}
            }
        }
    }
    let status = rpeod.wait().unwrap();
    let mut out = String::new();
    rpeod
        .stdout
        .take()
        .unwrap()
        .read_to_string(&mut out)
        .unwrap();
    let log = log();
    assert!(status.success(), "rpeod exit {status:?}:\n{log}");
    let r: serde_json::Value = serde_json::from_str(out.trim())
        .unwrap_or_else(|e| panic!("rpeod's report is not JSON ({e}): {out}\n{log}"));
    println!("rpeod report: {r}");
    println!("frames read: {counts:?}");
    // rpeod -> PX4: a HEARTBEAT a second, ODOMETRY at the camera's 10 Hz for most of 4 s.
    assert!(heartbeats >= 2, "{heartbeats} heartbeats\n{log}");
    assert!(odometry >= 20, "{odometry} ODOMETRY\n{log}");
    assert_eq!(odometry_bad, 0);
    assert_eq!(counts.bad_frames, 0, "{counts:?}");
    // PX4 -> rpeod: our HEARTBEATs were heard (the autopilot counted as heard on the link).
    let link = &r["link"];
    assert!(link["received"].as_u64().unwrap_or(0) >= 4, "{link}\n{log}");
    assert_eq!(link["socket_errors"], 0, "{link}");
    assert!(
        r["autopilot_silent_s"].as_f64().is_some_and(|s| s < 2.0),
        "{}",
        r["autopilot_silent_s"]
    );
    assert!(r["odometry_sent"].as_u64().unwrap() >= odometry);
}
