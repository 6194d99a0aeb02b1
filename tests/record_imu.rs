//! `rpeod record --imu mavlink` end to end, without camera hardware: `tools/fake_autopilot.py`
//! (pymavlink) plays PX4 and streams a 200 Hz IMU as HIGHRES_IMU on its own clock (5 s ahead of
//! ours) once asked, while a fake 20 Hz camera stands behind the rig's `Device` seam (no
//! replay camera scheme exists); the recording is stopped by a real SIGTERM. The folder must
//! pass `rpeod info --verify`, every CSV must end on a whole row, the IMU rate must be within
//! 1 % of 200 Hz after the first TIMESYNC, and the camera stamps carry the time shift once.
//!
//! Needs python3 with pymavlink (CI's `target/ci-venv`; `RPEOD_PYTHON` names another); skips
//! with a reason otherwise, unless `RPEOD_REQUIRE_SHARED` is set.

mod common;

use std::io::Write as _;
use std::path::Path;
use std::process::{Command, Stdio};
use std::sync::Arc;
use std::time::Duration;

use rpeod::camera::clock::{BufferStamp, RawStamp};
use rpeod::camera::pixel::{Geometry, PixelFormat};
use rpeod::camera::record::{RecordLayout, Recorder, nominal_calibration};
use rpeod::camera::rig::{Device, Opener, RawBuffer, RigOptions};
use rpeod::camera::{CameraError, CameraUrl, Rig};
use rpeod::link::clock::monotonic_ns;
use rpeod::link::imu_capture::ImuCapture;
use rpeod::link::{Link, MavlinkConfig};

const REPO: &str = env!("CARGO_MANIFEST_DIR");
const W: u32 = 160;
const H: u32 = 120;
const PERIOD_NS: i64 = 50_000_000;

/// A camera giving a textured frame every 50 ms, stamped (CLOCK_MONOTONIC, as a UVC driver
/// does) when it is due.
struct FakeCamera {
    next_ns: i64,
    n: u32,
}

impl Device for FakeCamera {
    fn next(
        &mut self,
        timeout: Duration,
        f: &mut dyn FnMut(RawBuffer<'_>),
    ) -> Result<bool, CameraError> {
        let wait = self.next_ns - monotonic_ns();
        if wait > timeout.as_nanos() as i64 {
            std::thread::sleep(timeout);
            return Ok(false);
        }
        if wait > 0 {
            std::thread::sleep(Duration::from_nanos(wait as u64));
        }
        let t = self.next_ns;
        self.next_ns += PERIOD_NS;
        self.n += 1;
        let n = self.n;
        let data: Vec<u8> = (0..W * H)
            .map(|i| ((i % W) * 2 + (i / W) + n) as u8)
            .collect();
        f(RawBuffer {
            data: &data,
            stamp: RawStamp::V4l2(BufferStamp {
                sec: t / 1_000_000_000,
                usec: (t % 1_000_000_000) / 1000,
                flags: 0x2000,
            }),
            arrival_ns: monotonic_ns(),
        });
        Ok(true)
    }

    fn format(&self) -> (PixelFormat, Geometry) {
        (
            PixelFormat::Grey,
            Geometry {
                width: W,
                height: H,
                stride: 0,
            },
        )
    }

    fn exposure_ns(&self) -> Option<i64> {
        None
    }
}

/// A sequence the fake autopilot streams from: 200 Hz IMU (at rest, gravity along the
/// recording IMU's x, EuRoC's "up"), ground truth and one cam0 row (its time origin).
fn imu_sequence(dir: &Path, seconds: f64) {
    let mav0 = dir.join("mav0");
    for d in ["imu0", "cam0", "state_groundtruth_estimate0"] {
        std::fs::create_dir_all(mav0.join(d)).unwrap();
    }
    let t0: i64 = 1_000_000_000_000;
    let n = (seconds * 200.0) as i64;
    let mut imu = String::from("#timestamp [ns],w_x,w_y,w_z,a_x,a_y,a_z\n");
    let mut gt = String::from(
        "#timestamp,p_x,p_y,p_z,q_w,q_x,q_y,q_z,v_x,v_y,v_z,b_w_x,b_w_y,b_w_z,b_a_x,b_a_y,b_a_z\n",
    );
    for k in 0..n {
        let t = t0 + k * 5_000_000;
        let s = k as f64 * 0.005;
        imu += &format!(
            "{t},{},0.0,0.0,9.81,0.0,{}\n",
            0.01 * s.sin(),
            0.1 * s.cos()
        );
        gt += &format!("{t},0,0,1,1,0,0,0,0,0,0,0,0,0,0,0,0\n");
    }
    std::fs::write(mav0.join("imu0/data.csv"), imu).unwrap();
    std::fs::write(mav0.join("state_groundtruth_estimate0/data.csv"), gt).unwrap();
    std::fs::write(
        mav0.join("cam0/data.csv"),
        format!("#timestamp [ns],filename\n{t0},{t0}.png\n"),
    )
    .unwrap();
}

/// Every data row of `csv` (the header skipped), checked to be whole: the file ends with a
/// newline and each row has `fields` comma-separated numbers or names.
fn whole_rows(csv: &Path, fields: usize) -> Vec<Vec<String>> {
    let text = std::fs::read_to_string(csv).unwrap();
    assert!(text.ends_with('\n'), "{} ends mid-row", csv.display());
    text.lines()
        .filter(|l| !l.starts_with('#'))
        .map(|l| {
            let r: Vec<String> = l.split(',').map(str::to_string).collect();
            assert_eq!(r.len(), fields, "{}: `{l}`", csv.display());
            r
        })
        .collect()
}

#[test]
fn record_with_the_mavlink_imu_until_sigterm() {
    let Some(python) = common::python_with_pymavlink() else {
        if std::env::var_os(common::REQUIRE_SHARED_ENV).is_some_and(|v| !v.is_empty() && v != "0") {
            panic!(
                "no python with pymavlink, and {} forbids skipping",
                common::REQUIRE_SHARED_ENV
            );
        }
        eprintln!("skipped: no python with pymavlink (see .ci/run, or set RPEOD_PYTHON)");
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let seq = dir.path().join("seq");
    imu_sequence(&seq, 20.0);
    let port = std::net::UdpSocket::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let cfg = MavlinkConfig {
        url: format!("udpin:127.0.0.1:{port}"),
        ..MavlinkConfig::default()
    };
    let link = Link::open_with(&cfg.url, &cfg.link_options()).unwrap();
    let imu = ImuCapture::start(link, &cfg).unwrap();
    // The IMU starts 1.5 s from now on our clock (TIMESYNC converges meanwhile).
    let epoch = monotonic_ns() + 1_500_000_000;
    let fake = Command::new(&python)
        .arg(Path::new(REPO).join("tools/fake_autopilot.py"))
        .args(["--port", &port.to_string(), "--duration", "9"])
        .args(["--sequence", seq.to_str().unwrap()])
        .args(["--imu-epoch-mono-ns", &epoch.to_string()])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();

    let opener: Opener = Arc::new(|_: &CameraUrl| {
        Ok(Box::new(FakeCamera {
            next_ns: monotonic_ns() + PERIOD_NS,
            n: 0,
        }) as Box<dyn Device>)
    });
    let url = CameraUrl::parse("v4l2:/dev/video-fake?fps=20").unwrap();
    let cal = nominal_calibration(W, H, 20.0);
    let rig = Rig::open(&[url], &cal, None, opener, RigOptions::default()).unwrap();
    let out = dir.path().join("rec");
    let imu_cal = rpeod::calib::ImuCalibration::euroc_default();
    let shift_ns = 2_500_123;
    let rec = Recorder::create(
        &out,
        &RecordLayout {
            cameras: std::slice::from_ref(&cal),
            imu: Some(&imu_cal),
            depth: None,
            calibrated: true,
            time_shift_ns: shift_ns,
        },
    )
    .unwrap();

    // SIGTERM, as systemd or `kill` sends it, 7 s in: the handler (rpeod record's) asks for the
    // stop, and the recording must end on whole rows.
    let control = rpeod::service::Control::with_signals().unwrap();
    std::thread::spawn(|| {
        std::thread::sleep(Duration::from_secs(7));
        signal_hook::low_level::raise(signal_hook::consts::SIGTERM).unwrap();
    });
    let mut lines = 0;
    let report = rpeod::camera::session::record(
        rec,
        rig,
        Some(imu),
        None,
        None,
        &|| control.stop_requested(),
        &mut |p| {
            lines += 1;
            eprintln!("{p}");
        },
    )
    .unwrap();
    assert_eq!(control.stop_cause(), Some("SIGTERM"));
    let fake = fake.wait_with_output().unwrap();
    assert!(
        fake.status.success(),
        "fake autopilot failed:\n{}",
        String::from_utf8_lossy(&fake.stderr)
    );
    // Without ODOMETRY its position errors are NaN, which JSON has not.
    let text = String::from_utf8_lossy(&fake.stdout).replace("NaN", "null");
    let j: serde_json::Value = serde_json::from_str(&text).unwrap();
    println!("{}", serde_json::to_string(&report).unwrap());
    assert!(lines >= 4, "a progress line about once a second ({lines})");

    // The IMU: asked for at 200 Hz, mapped through TIMESYNC (within 1 ms of the fake's 5 s).
    let stats = report.imu.unwrap();
    assert!(
        j["interval_requests"]
            .as_array()
            .is_some_and(|r| !r.is_empty())
    );
    assert_eq!(j["imu_stride"], 1, "{j}");
    let offset = stats.imu.offset_ns.unwrap() as f64;
    assert!((offset - 5e9).abs() < 1e6, "offset {offset} ns");
    assert!(
        stats.first_timesync_mono_ns.unwrap() < epoch,
        "TIMESYNC before the IMU"
    );

    // Whole rows, and the rates.
    let mav0 = out.join("mav0");
    let imu_rows = whole_rows(&mav0.join("imu0/data.csv"), 7);
    let cam_rows = whole_rows(&mav0.join("cam0/data.csv"), 2);
    assert_eq!(imu_rows.len() as u64, report.summary.imu_samples);
    assert_eq!(cam_rows.len() as u64, report.summary.frames);
    let t = |r: &Vec<String>| r[0].parse::<i64>().unwrap();
    let imu_t: Vec<i64> = imu_rows.iter().map(t).collect();
    assert!(imu_t.windows(2).all(|w| w[0] < w[1]));
    let span = (imu_t[imu_t.len() - 1] - imu_t[0]) as f64 * 1e-9;
    let rate = (imu_t.len() - 1) as f64 / span;
    println!(
        "IMU: {} samples over {span:.2} s = {rate:.2} Hz",
        imu_t.len()
    );
    assert!(span > 4.0, "{span} s of IMU");
    assert!((rate - 200.0).abs() < 2.0, "IMU rate {rate} Hz");
    assert!((report.summary.imu_rate_hz - rate).abs() < 1e-6);
    assert!(
        report.frames_before_imu > 0,
        "frames before the IMU are not written"
    );
    // Camera stamps: the driver's are whole microseconds, so the shift's 123 ns show that it
    // was applied exactly once; within the IMU's span, at 20 Hz.
    let cam_t: Vec<i64> = cam_rows.iter().map(t).collect();
    assert!(cam_t.iter().all(|t| t % 1000 == 123), "{:?}", &cam_t[..3]);
    assert!(
        cam_t[0] >= imu_t[0] - PERIOD_NS,
        "{} vs {}",
        cam_t[0],
        imu_t[0]
    );
    assert!(
        cam_t
            .windows(2)
            .all(|w| (w[1] - w[0] - PERIOD_NS).abs() < 1_000_000)
    );
    for r in &cam_rows {
        assert_eq!(r[1], format!("{}.png", r[0]));
    }
    let readme = std::fs::read_to_string(out.join("README.txt")).unwrap();
    assert!(readme.contains("0.002500123 s"), "{readme}");
    assert!(readme.contains("ADDED ONCE"), "{readme}");
    assert!(
        std::fs::read_to_string(mav0.join("cam0/sensor.yaml"))
            .unwrap()
            .contains("shifted by 0.002500123 s")
    );

    // rpeod's own reader accepts it.
    let info = Command::new(env!("CARGO_BIN_EXE_rpeod"))
        .args(["info", "--verify", out.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(
        info.status.success(),
        "rpeod info --verify:\n{}{}",
        String::from_utf8_lossy(&info.stdout),
        String::from_utf8_lossy(&info.stderr)
    );
    let _ = std::io::stdout().flush();
}
