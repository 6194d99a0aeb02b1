//! The typed configuration (`config.toml`). Every key has a default that works, so a missing file
//! or section is fine, but an unknown key is an error: a typo must not silently fall back to a
//! default on a flying vehicle.
//!
//! Each stage's section type and the checks of its own keys live with the module that owns it
//! (re-exported here), so no stage imports `config`; the sections of the service, which reads the
//! whole configuration, are in [`service`] here (a section type under `service/` would make
//! `config` and `service` import each other). This module holds the whole file: loading, the
//! error type, and the checks that span sections.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::link::config::IDENTITY_4X4;

pub mod service;

/// `[dataset]` is the reader's own options.
pub use crate::dataset::ReadOptions as DatasetConfig;
pub use crate::dataset::kalibr::CalibrationConfig;
pub use crate::eval::EvalConfig;
pub use crate::frontend::{Backend, FrontendConfig};
pub use crate::link::config::{EUROC_T_FLU_IMU, FollowConfig, MavlinkConfig};
pub use crate::target::TargetConfig;
pub use service::{
    HealthTimeouts, ImuSourceKind, OdometryKind, ServiceConfig, SourceConfig, SourceKind,
};

/// Why a configuration was refused.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("{}: {err}", path.display())]
    Io { path: PathBuf, err: std::io::Error },
    #[error("{}: {msg}", path.display())]
    Parse { path: PathBuf, msg: String },
    #[error("{}: `{key}` {msg}", path.display())]
    Invalid {
        path: PathBuf,
        key: &'static str,
        msg: String,
    },
}

#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Config {
    pub log: LogConfig,
    pub dataset: DatasetConfig,
    pub frontend: FrontendConfig,
    pub estimator: crate::estimator::EstimatorParams,
    pub eval: EvalConfig,
    pub source: SourceConfig,
    pub mavlink: MavlinkConfig,
    pub follow: FollowConfig,
    pub target: TargetConfig,
    pub service: ServiceConfig,
    pub calibration: CalibrationConfig,
}

/// `[log]`
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LogConfig {
    /// A tracing filter: `error`, `warn`, `info`, `debug`, `trace`, or per-module directives.
    /// `RUST_LOG` overrides it.
    pub level: String,
}

impl Default for LogConfig {
    fn default() -> Self {
        LogConfig {
            level: "info".into(),
        }
    }
}

impl LogConfig {
    /// The first key with a value logging cannot start with, and why.
    pub fn invalid(&self) -> Option<(&'static str, String)> {
        if tracing_subscriber::EnvFilter::try_new(&self.level).is_err() {
            return Some((
                "log.level",
                "is not a valid filter (try `info` or `debug`)".into(),
            ));
        }
        None
    }
}

impl Config {
    /// Loads and validates a config file.
    ///
    /// Relative paths in the file resolve against the file's folder: under systemd the working
    /// directory is `/`, and the folder is what the file's author saw.
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|err| ConfigError::Io {
            path: path.to_path_buf(),
            err,
        })?;
        let mut cfg = Self::parse(path, &text)?;
        cfg.resolve_relative_paths(path.parent().unwrap_or(Path::new("")));
        Ok(cfg)
    }

    /// Joins every relative path key onto `base` (empty paths stay empty: "none configured").
    pub fn resolve_relative_paths(&mut self, base: &Path) {
        let fix = |p: &mut PathBuf| {
            if !p.as_os_str().is_empty() && p.is_relative() {
                *p = base.join(&*p);
            }
        };
        fix(&mut self.source.path);
        fix(&mut self.target.model);
        for s in [
            &mut self.mavlink.signing_key,
            &mut self.mavlink.signing_state_dir,
        ] {
            let mut p = PathBuf::from(&*s);
            fix(&mut p);
            *s = p.to_string_lossy().into_owned();
        }
        for p in [&mut self.calibration.camchain, &mut self.calibration.imu]
            .into_iter()
            .flatten()
        {
            fix(p);
        }
    }

    /// Parses and validates config text (`path` labels errors).
    pub fn parse(path: &Path, text: &str) -> Result<Self, ConfigError> {
        let cfg: Config = toml::from_str(text).map_err(|e| {
            let mut msg = e.to_string().trim_end().to_string();
            if msg.contains("unknown field `player`") {
                msg.push_str(
                    "\n(there is no [player] section: offline commands replay as fast as \
                     possible; the service's replay pace is `source.speed`)",
                );
            }
            ConfigError::Parse {
                path: path.to_path_buf(),
                msg,
            }
        })?;
        cfg.validate(path)?;
        Ok(cfg)
    }

    /// Checks every section's keys, then the keys that depend on each other across sections;
    /// the first bad key is reported.
    pub fn validate(&self, path: &Path) -> Result<(), ConfigError> {
        let first_bad = self
            .dataset
            .invalid()
            .or_else(|| self.eval.invalid())
            .or_else(|| self.frontend.invalid())
            .or_else(|| {
                let e = self.estimator.invalid();
                e.map(|(key, msg)| (key, msg.to_string()))
            })
            .or_else(|| self.source.invalid())
            .or_else(|| self.mavlink.invalid())
            .or_else(|| self.cross_section_invalid())
            .or_else(|| self.follow.invalid())
            .or_else(|| self.target.invalid())
            .or_else(|| self.service.invalid())
            .or_else(|| self.log.invalid());
        match first_bad {
            Some((key, msg)) => Err(ConfigError::Invalid {
                path: path.to_path_buf(),
                key,
                msg,
            }),
            None => Ok(()),
        }
    }

    /// Keys valid on their own that another section's choice rules out.
    fn cross_section_invalid(&self) -> Option<(&'static str, String)> {
        if self.source.imu != ImuSourceKind::Mavlink {
            return None;
        }
        let mounting = self.mounting().ok()?;
        if !is_identity(&mounting) {
            return Some((
                "mavlink.t_flu_imu",
                "must be the identity (or unset) with source.imu = \"mavlink\": PX4's IMU is \
                 turned from FRD into the FLU body at ingest, so the estimator's body is FLU"
                    .into(),
            ));
        }
        if self.mavlink.timesync_hz <= 0.0 {
            return Some((
                "mavlink.timesync_hz",
                "must be > 0 with source.imu = \"mavlink\": HIGHRES_IMU is put on our clock with the TIMESYNC offset".into(),
            ));
        }
        None
    }

    /// The mounting `T_flu_imu` for the configured IMU source: `[mavlink] t_flu_imu`, or when
    /// unset the one the `[source] imu` implies (validated by [`Config::load`]).
    pub fn mounting(&self) -> Result<nalgebra::Isometry3<f64>, crate::calib::RigidError> {
        let m = self.mavlink.t_flu_imu.unwrap_or(match self.source.imu {
            ImuSourceKind::Euroc => EUROC_T_FLU_IMU,
            ImuSourceKind::Mavlink => IDENTITY_4X4,
        });
        crate::calib::isometry_from_row_major(&m)
    }

    /// Reader options taken from `[dataset]`.
    pub fn read_options(&self) -> crate::dataset::ReadOptions {
        self.dataset
    }
}

/// Whether a rigid transform is the identity (to 1e-9).
fn is_identity(t: &nalgebra::Isometry3<f64>) -> bool {
    t.translation.vector.norm() < 1e-9 && t.rotation.angle() < 1e-9
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shipped_config_equals_the_defaults() {
        let path = Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/config.toml"));
        assert_eq!(Config::load(path).unwrap(), Config::default());
    }

    #[test]
    fn relative_paths_resolve_against_the_config_folder() {
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("c.toml");
        std::fs::write(
            &p,
            "[source]\npath = \"seq\"\n[target]\nmodel = \"/abs/m.onnx\"\n\
             [calibration]\ncamchain = \"k/camchain.yaml\"\n\
             [mavlink]\nsigning_key = \"keys/px4.key\"\n",
        )
        .unwrap();
        let c = Config::load(&p).unwrap();
        assert_eq!(c.source.path, d.path().join("seq"));
        assert_eq!(c.target.model, Path::new("/abs/m.onnx"));
        assert_eq!(
            c.calibration.camchain.as_deref(),
            Some(d.path().join("k/camchain.yaml").as_path())
        );
        assert!(c.calibration.imu.is_none());
        assert_eq!(
            Path::new(&c.mavlink.signing_key),
            d.path().join("keys/px4.key")
        );
        assert!(c.mavlink.signing_state_dir.is_empty());
    }

    #[test]
    fn unknown_keys_and_bad_values_name_the_key_and_file() {
        let p = Path::new("my.toml");
        let e = Config::parse(p, "[eval]\nmax_dif_s = 0.02\n")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("my.toml") && e.contains("max_dif_s") && e.contains("line 2"),
            "{e}"
        );
        let e = Config::parse(p, "[evaluation]\n").unwrap_err().to_string();
        assert!(e.contains("evaluation"), "{e}");
        // The offline commands always replay as fast as possible; the service's pace is
        // `[source] speed`, which the error points to.
        let e = Config::parse(p, "[player]\nspeed = 1.0\n")
            .unwrap_err()
            .to_string();
        assert!(e.contains("player") && e.contains("source.speed"), "{e}");
        let e = Config::parse(p, "[eval]\nalign = \"affine\"\n")
            .unwrap_err()
            .to_string();
        assert!(e.contains("affine"), "{e}");
        // 0 switches the solve's clock off; a negative budget is a mistake.
        let e = Config::parse(p, "[estimator]\nmax_solve_ms = -1.0\n")
            .unwrap_err()
            .to_string();
        assert!(e.contains("estimator.max_solve_ms"), "{e}");
        let c = Config::parse(p, "[estimator]\nmax_solve_ms = 0.0\n").unwrap();
        assert_eq!(c.estimator.max_solve_ms, 0.0);
        assert_eq!(Config::parse(p, "").unwrap(), Config::default());
    }

    #[test]
    fn service_tables_are_checked() {
        let p = Path::new("my.toml");
        let e = |t: &str| Config::parse(p, t).unwrap_err().to_string();
        assert!(e("[mavlink]\nurl = \"tcp:x\"\n").contains("mavlink.url"));
        assert!(e("[mavlink]\nodometry_max_hz = 100.0\n").contains("mavlink.odometry_max_hz"));
        assert!(
            e("[mavlink]\nt_flu_imu = [2.0,0,0,0, 0,1,0,0, 0,0,1,0, 0,0,0,1]\n")
                .contains("mavlink.t_flu_imu")
        );
        assert!(
            e("[follow]\nstream_before_request_s = 0.5\n")
                .contains("follow.stream_before_request_s")
        );
        assert!(e("[follow]\nrequest_arm = true\n").contains("follow.request_arm"));
        assert!(e("[follow]\ngeofence_min = [0.0, 0.0, 9.0]\n").contains("follow.geofence_min"));
        assert!(e("[target]\ndepth_window = 0.0\n").contains("target.depth_window"));
        assert!(e("[source]\nspeed = 0.0\n").contains("source.speed"));
        assert!(e("[source]\nkind = \"v4l2\"\n").contains("v4l2"));
        assert!(e("[source]\nimu = \"serial\"\n").contains("serial"));
        // PX4's IMU is FLU after ingest: another mounting would rotate ODOMETRY wrongly.
        let euroc = format!("{EUROC_T_FLU_IMU:?}");
        let mounted = format!("[source]\nimu = \"mavlink\"\n[mavlink]\nt_flu_imu = {euroc}\n");
        assert!(e(&mounted).contains("mavlink.t_flu_imu"), "{}", e(&mounted));
        assert!(e("[mavlink]\nhighres_imu_hz = 0.0\n").contains("mavlink.highres_imu_hz"));
        assert!(e("[source]\nreplay_start_mono_ns = -5\n").contains("source.replay_start_mono_ns"));
        // Unset, the mounting follows the IMU source.
        let c = Config::parse(p, "[source]\nimu = \"mavlink\"\n").unwrap();
        assert!(is_identity(&c.mounting().unwrap()));
        let d = Config::default().mounting().unwrap();
        assert!((d * nalgebra::Vector3::z() - nalgebra::Vector3::x()).norm() < 1e-12);
        assert!(e("[service]\nwatchdog = 1\n").contains("watchdog"));
        let lost_first = "[service]\nhealth_timeout_s = { degraded = 1.0, lost = 0.5 }\n";
        assert!(e(lost_first).contains("service.health_timeout_s"));
        assert!(e("[service]\nhealth_timeout_s = { stale = 1.0 }\n").contains("stale"));
        let c = Config::parse(p, "[service]\nhealth_timeout_s = { lost = 2.0 }\n").unwrap();
        let h = c.service.health_timeout_s;
        assert_eq!((h.degraded, h.lost, h.autopilot), (0.3, 2.0, 3.0));
        let c = Config::parse(p, "[mavlink]\nurl = \"udpin:0.0.0.0:14540\"\n").unwrap();
        assert_eq!(c.mavlink.url, "udpin:0.0.0.0:14540");
    }
}
