//! Helpers shared by the integration tests.
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};

/// Set in CI: a test that would skip for missing shared data fails instead.
pub const REQUIRE_SHARED_ENV: &str = "RPEOD_REQUIRE_SHARED";

/// `shared/<rel>`, or `None` (with a printed reason) when the shared data is absent.
/// Panics instead of skipping when `RPEOD_REQUIRE_SHARED` is set.
pub fn shared(rel: &str) -> Option<PathBuf> {
    match rpeod::shared::shared_path(rel) {
        Some(p) => Some(p),
        None => {
            let msg = format!(
                "shared data `{rel}` not found (set RPEOD_SHARED or place it at ../shared)"
            );
            if std::env::var_os(REQUIRE_SHARED_ENV).is_some_and(|v| !v.is_empty() && v != "0") {
                panic!("{msg}, and {REQUIRE_SHARED_ENV} forbids skipping");
            }
            eprintln!("SKIPPED: {msg}");
            None
        }
    }
}

/// Runs the `rpeod` binary with `args` (logging plain, no colours).
pub fn rpeod(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_rpeod"))
        .args(args)
        .env_remove("RUST_LOG")
        .output()
        .expect("cannot start rpeod")
}

pub fn stdout(o: &Output) -> String {
    String::from_utf8_lossy(&o.stdout).into_owned()
}

pub fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// Parses the single JSON object a `--json` run prints.
pub fn json(o: &Output) -> serde_json::Value {
    assert!(o.status.success(), "rpeod failed: {}", stderr(o));
    serde_json::from_str(stdout(o).trim()).expect("stdout is not one JSON object")
}

/// Asserts that a run failed cleanly: exit code 2, no panic, and stderr mentions every `needle`.
pub fn assert_clean_failure(o: &Output, needles: &[&str]) {
    let err = stderr(o);
    assert_eq!(
        o.status.code(),
        Some(2),
        "expected exit code 2, stderr:\n{err}"
    );
    assert!(!err.contains("panicked"), "panicked:\n{err}");
    for n in needles {
        assert!(err.contains(n), "stderr lacks `{n}`:\n{err}");
    }
}

/// A python with pymavlink: `RPEOD_PYTHON`, CI's venv, or the system's python3.
pub fn python_with_pymavlink() -> Option<PathBuf> {
    let candidates: Vec<PathBuf> = std::env::var_os("RPEOD_PYTHON")
        .map(PathBuf::from)
        .into_iter()
        .chain([
            Path::new(env!("CARGO_MANIFEST_DIR")).join("target/ci-venv/bin/python"),
            Path::new(env!("CARGO_MANIFEST_DIR")).join("target/bench-venv/bin/python"),
            PathBuf::from("python3"),
        ])
        .collect();
    candidates.into_iter().find(|py| {
        Command::new(py)
            .args(["-c", "import pymavlink"])
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .status()
            .is_ok_and(|s| s.success())
    })
}

/// Relative difference.
pub fn rel(a: f64, b: f64) -> f64 {
    (a - b).abs() / b.abs().max(1e-300)
}

/// Max abs differences of two YOLO head outputs (rows of `row_len`: x, y, w, h in pixels, then
/// objectness and class scores in [0, 1]), as (box columns, score columns), so each part gets
/// a tolerance in its own unit. `a` may be shorter than a whole row (a golden prefix).
#[allow(dead_code)]
pub fn box_score_errors(a: &[f64], b: &[f64], row_len: usize) -> (f64, f64) {
    assert_eq!(a.len(), b.len());
    let (mut boxes, mut scores) = (0.0f64, 0.0f64);
    for (i, (x, y)) in a.iter().zip(b).enumerate() {
        let e = (x - y).abs();
        let part = if i % row_len < 4 {
            &mut boxes
        } else {
            &mut scores
        };
        *part = part.max(e);
    }
    (boxes, scores)
}

/// Set in CI: a GPU test that finds no adapter fails instead of skipping.
pub const REQUIRE_GPU_ENV: &str = "RPEOD_REQUIRE_GPU";

/// The GPU, or `None` (with a printed reason) when there is no adapter; panics instead under
/// `RPEOD_REQUIRE_GPU`.
pub fn gpu() -> Option<rpeod::gpu::GpuContext> {
    match rpeod::gpu::GpuContext::new() {
        Ok(g) => {
            eprintln!("GPU: {} ({:?})", g.info.name, g.info.backend);
            Some(g)
        }
        Err(e) => {
            if std::env::var_os(REQUIRE_GPU_ENV).is_some_and(|v| !v.is_empty() && v != "0") {
                panic!("{e}, and {REQUIRE_GPU_ENV} forbids skipping");
            }
            eprintln!("SKIPPED: {e}");
            None
        }
    }
}

/// Copies the EuRoC folder `src` to `dst` starting `skip_s` after its first cam0 frame: the
/// cam0, cam1, imu0 and ground-truth `data.csv` keep only rows at or after that time, the yaml
/// files are copied and the image folders symlinked (the reader opens only listed images).
/// Every simulated scenario starts with 1 s at rest; this makes a start in flight
/// (`tools/trim_euroc.sh` does the same from the shell).
pub fn trim_euroc(src: &std::path::Path, dst: &std::path::Path, skip_s: f64) {
    use std::fs;
    let first: i64 = fs::read_to_string(src.join("mav0/cam0/data.csv"))
        .unwrap()
        .lines()
        .find(|l| !l.starts_with('#'))
        .and_then(|l| l.split(',').next()?.trim().parse().ok())
        .expect("cam0/data.csv has a row");
    let t0 = first + (skip_s * 1e9).round() as i64;
    if src.join("mav0/body.yaml").exists() {
        fs::create_dir_all(dst.join("mav0")).unwrap();
        fs::copy(src.join("mav0/body.yaml"), dst.join("mav0/body.yaml")).unwrap();
    }
    for d in ["cam0", "cam1", "imu0", "state_groundtruth_estimate0"] {
        let (s, t) = (src.join("mav0").join(d), dst.join("mav0").join(d));
        if !s.exists() {
            continue;
        }
        fs::create_dir_all(&t).unwrap();
        for e in fs::read_dir(&s).unwrap() {
            let p = e.unwrap().path();
            if p.extension().is_some_and(|x| x == "yaml") {
                fs::copy(&p, t.join(p.file_name().unwrap())).unwrap();
            }
        }
        if s.join("data").is_dir() {
            std::os::unix::fs::symlink(s.join("data").canonicalize().unwrap(), t.join("data"))
                .unwrap();
        }
        let csv = fs::read_to_string(s.join("data.csv")).unwrap();
        let kept: String = csv
            .lines()
            .filter(|l| {
                l.starts_with('#')
                    || l.split(',')
                        .next()
                        .and_then(|x| x.trim().parse::<i64>().ok())
                        .is_some_and(|t| t >= t0)
            })
            .flat_map(|l| [l, "\n"])
            .collect();
        fs::write(t.join("data.csv"), kept).unwrap();
    }
}

/// A simulated flight (`opts`, textured with the shared photos) written into a fresh temporary
/// folder and opened, or `None` (a printed skip, a failure in CI) without the photos. The folder
/// must outlive the sequence: its images are read when played.
pub fn simulated_flight(
    opts: rpeod::sim::SimOptions,
) -> Option<(tempfile::TempDir, rpeod::dataset::EurocSequence)> {
    let photos = shared("data/images")?;
    let dir = tempfile::tempdir().unwrap();
    let opts = rpeod::sim::SimOptions {
        photos: Some(photos),
        ..opts
    };
    rpeod::sim::simulate(dir.path(), &opts, &|_, _| {}).unwrap();
    let seq = rpeod::dataset::EurocSequence::open(dir.path(), &Default::default()).unwrap();
    Some((dir, seq))
}

/// A camera-only copy of the ASL folder `seq` for `rpeod run --imu mavlink`: cam0/cam1 with
/// their extrinsics re-expressed in the FLU body the MAVLink IMU gives the estimator (`T_flu_c =
/// T_flu_imu * T_imu_c`, the simulator's IMU being EuRoC's x up, y right, z forward), the images
/// linked, and imu0/sensor.yaml (the noise model) without imu0/data.csv.
pub fn camera_only_copy(seq: &Path, out: &Path) {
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
