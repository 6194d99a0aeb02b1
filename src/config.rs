//! The typed configuration (`config.toml`). Every key has a default that works, so a missing file
//! or section is fine, but an unknown key is an error: a typo must not silently fall back to a
//! default on a flying vehicle.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::eval::{AlignMode, RpeUnit};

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
    pub player: PlayerConfig,
    pub eval: EvalConfig,
}

/// `[log]`
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LogConfig {
    /// A tracing filter: `error`, `warn`, `info`, `debug`, `trace`, or per-module directives.
    /// `RUST_LOG` overrides it.
    pub level: String,
}

/// `[dataset]`
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DatasetConfig {
    /// cam0 and cam1 frames closer than this form a stereo pair, nanoseconds.
    pub stereo_max_dt_ns: i64,
    /// IMU rows with NaN or infinite values: `false` fails with file and line, `true` skips them
    /// with one warning.
    pub skip_invalid_imu: bool,
}

/// `[player]`
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PlayerConfig {
    /// Replay speed relative to the recording (1.0 = real time); 0 = as fast as possible.
    pub speed: f64,
}

/// `[eval]`
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EvalConfig {
    /// Alignment before measuring: `none`, `se3`, `sim3` or `posyaw`.
    pub align: AlignMode,
    /// Maximum timestamp difference of an estimate/ground-truth pair, seconds.
    pub max_diff_s: f64,
    /// Added to the estimate's timestamps before association, seconds.
    pub offset_s: f64,
    /// RPE delta (in `rpe_unit`); 0 disables RPE.
    pub rpe_delta: f64,
    /// `frames` (matched poses) or `m` (distance travelled).
    pub rpe_unit: RpeUnit,
    /// With `rpe_unit = "m"`: measure the distance along the ground truth instead of the
    /// estimate (evo's `--pairs_from_reference`).
    pub rpe_pairs_from_reference: bool,
}

impl Default for LogConfig {
    fn default() -> Self {
        LogConfig {
            level: "info".into(),
        }
    }
}

impl Default for DatasetConfig {
    fn default() -> Self {
        DatasetConfig {
            stereo_max_dt_ns: 1_000_000,
            skip_invalid_imu: false,
        }
    }
}

impl Default for PlayerConfig {
    fn default() -> Self {
        PlayerConfig { speed: 0.0 }
    }
}

impl Default for EvalConfig {
    fn default() -> Self {
        EvalConfig {
            align: AlignMode::Se3,
            max_diff_s: 0.01,
            offset_s: 0.0,
            rpe_delta: 1.0,
            rpe_unit: RpeUnit::Frames,
            rpe_pairs_from_reference: false,
        }
    }
}

impl Config {
    /// Loads and validates a config file.
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|err| ConfigError::Io {
            path: path.to_path_buf(),
            err,
        })?;
        Self::parse(path, &text)
    }

    /// Parses and validates config text (`path` labels errors).
    pub fn parse(path: &Path, text: &str) -> Result<Self, ConfigError> {
        let cfg: Config = toml::from_str(text).map_err(|e| ConfigError::Parse {
            path: path.to_path_buf(),
            msg: e.to_string().trim_end().to_string(),
        })?;
        cfg.validate(path)?;
        Ok(cfg)
    }

    fn validate(&self, path: &Path) -> Result<(), ConfigError> {
        let bad = |key, msg: &str| {
            Err(ConfigError::Invalid {
                path: path.to_path_buf(),
                key,
                msg: msg.to_string(),
            })
        };
        if self.dataset.stereo_max_dt_ns < 0 {
            return bad("dataset.stereo_max_dt_ns", "must be >= 0");
        }
        if !(self.player.speed.is_finite() && self.player.speed >= 0.0) {
            return bad(
                "player.speed",
                "must be a finite number >= 0 (0 = as fast as possible)",
            );
        }
        if !(self.eval.max_diff_s.is_finite() && self.eval.max_diff_s > 0.0) {
            return bad("eval.max_diff_s", "must be a positive number of seconds");
        }
        if !self.eval.offset_s.is_finite() {
            return bad("eval.offset_s", "must be a finite number of seconds");
        }
        if !(self.eval.rpe_delta.is_finite() && self.eval.rpe_delta >= 0.0) {
            return bad("eval.rpe_delta", "must be >= 0 (0 disables RPE)");
        }
        if tracing_subscriber::EnvFilter::try_new(&self.log.level).is_err() {
            return bad("log.level", "is not a valid filter (try `info` or `debug`)");
        }
        Ok(())
    }

    /// Reader options taken from `[dataset]`.
    pub fn read_options(&self) -> crate::dataset::ReadOptions {
        crate::dataset::ReadOptions {
            stereo_max_dt_ns: self.dataset.stereo_max_dt_ns,
            skip_invalid_imu: self.dataset.skip_invalid_imu,
        }
    }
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
        let e = Config::parse(p, "[player]\nspeed = -1.0\n")
            .unwrap_err()
            .to_string();
        assert!(e.contains("player.speed"), "{e}");
        let e = Config::parse(p, "[eval]\nalign = \"affine\"\n")
            .unwrap_err()
            .to_string();
        assert!(e.contains("affine"), "{e}");
        assert_eq!(Config::parse(p, "").unwrap(), Config::default());
    }
}
