//! Harness of the live tests (`gst:` pipelines playing a simulated flight, the fake autopilot):
//! `tests/live_gst.rs` (`rpeod run`) and `tests/record_gst.rs` (`rpeod record`). Included with
//! `#[path]` next to `mod common;`.
#![allow(dead_code)]

use std::io::Read;
use std::path::Path;
use std::process::{Child, Output};
use std::time::{Duration, Instant};

pub const REQUIRE_GSTREAMER_ENV: &str = "RPEOD_REQUIRE_GSTREAMER";

static SERIAL: std::sync::Mutex<()> = std::sync::Mutex::new(());

/// Held by each test that plays a flight in real time: two at once on a small machine would
/// each see the other's load as dropped frames.
pub fn serial() -> std::sync::MutexGuard<'static, ()> {
    SERIAL.lock().unwrap_or_else(|e| e.into_inner())
}

pub fn set(var: &str) -> bool {
    std::env::var_os(var).is_some_and(|v| !v.is_empty() && v != "0")
}

/// Whether the `gst:` cameras are built; prints why not (or panics where skipping is refused).
pub fn gstreamer_or_skip() -> bool {
    if cfg!(feature = "gstreamer") {
        return true;
    }
    let msg = "rpeod built without the `gstreamer` feature \
               (cargo test --release --features gstreamer --test live_gst --test record_gst)";
    if set(REQUIRE_GSTREAMER_ENV) {
        panic!("{msg}, and {REQUIRE_GSTREAMER_ENV} forbids skipping");
    }
    eprintln!("SKIPPED: {msg}");
    false
}

pub fn skip_or_panic(msg: &str) {
    if set(crate::common::REQUIRE_SHARED_ENV) || set(REQUIRE_GSTREAMER_ENV) {
        panic!("{msg}, and the RPEOD_REQUIRE_* environment forbids skipping");
    }
    eprintln!("SKIPPED: {msg}");
}

pub fn f(j: &serde_json::Value, k: &str) -> f64 {
    j[k].as_f64()
        .unwrap_or_else(|| panic!("`{k}` missing in {j}"))
}

/// Times (ns) and file names of a sequence's `mav0/<stream>/data.csv`, in file order.
pub fn stream_rows(seq: &Path, stream: &str) -> Vec<(i64, String)> {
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

/// `multifilesrc` reads numbered files: `dir/<stream>/000000.png ..` linked to the flight's
/// PNGs in time order (8-bit cameras or the 16-bit depth0). Returns the `gst:` URL playing them
/// at `hz` in real time (PTS k / hz from the pipeline's base time).
pub fn numbered_pipeline(seq: &Path, stream: &str, dir: &Path, hz: u32) -> String {
    let out = dir.join(stream);
    std::fs::create_dir_all(&out).unwrap();
    let rows = stream_rows(seq, stream);
    for (k, (_, name)) in rows.iter().enumerate() {
        let src = seq.join("mav0").join(stream).join("data").join(name);
        std::os::unix::fs::symlink(src, out.join(format!("{k:06}.png"))).unwrap();
    }
    format!(
        "gst:multifilesrc location={}/%06d.png index=0 stop-index={} \
         caps=image/png,framerate={hz}/1 ! pngdec ! videoconvert ! clocksync",
        out.display(),
        rows.len() - 1
    )
}

pub fn free_udp_port() -> u16 {
    std::net::UdpSocket::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// The rig's closing line: `cameras: F frames from B buffers, U undecodable, P unpaired, R
/// reopenings`, as numbers.
pub fn rig_counts(log: &str) -> Option<[u64; 5]> {
    let line = log.lines().rev().find(|l| l.contains("cameras: "))?;
    let rest = &line[line.find("cameras: ")? + 9..];
    let nums: Vec<u64> = rest
        .split(|c: char| !c.is_ascii_digit())
        .filter(|s| !s.is_empty())
        .filter_map(|s| s.parse().ok())
        .collect();
    nums.try_into().ok()
}

/// Checks that a simulated flight's cam0 frames are evenly spaced at `hz` (the pipelines' PTS
/// are k / hz) and returns their times.
pub fn even_frames(seq: &Path, hz: u32) -> Vec<i64> {
    let frames = stream_rows(seq, "cam0");
    let period = 1_000_000_000 / hz as i64;
    for (k, (t, _)) in frames.iter().enumerate() {
        assert_eq!(*t - frames[0].0, k as i64 * period, "frame {k}");
    }
    frames.into_iter().map(|(t, _)| t).collect()
}

/// Waits (10 s at most) for `rpeod`, started with `--duration`, to stop once the fake autopilot
/// (`fake`) has finished; asserts that both succeeded and that nothing panicked; returns rpeod's
/// log (`log_path`) and its stdout.
pub fn finish(rpeod: &mut Child, fake: &Output, log_path: &Path) -> (String, String) {
    let t = Instant::now();
    let status = loop {
        if let Some(s) = rpeod.try_wait().unwrap() {
            break s;
        }
        if t.elapsed() > Duration::from_secs(10) {
            let _ = rpeod.kill();
            let log = std::fs::read_to_string(log_path).unwrap_or_default();
            panic!("rpeod did not stop after its --duration:\n{log}");
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    let log = std::fs::read_to_string(log_path).unwrap_or_default();
    assert!(
        fake.status.success(),
        "fake autopilot failed:\n{}\nrpeod log:\n{log}",
        crate::common::stderr(fake)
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
    (log, out)
}
