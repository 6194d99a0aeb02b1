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
    pub frontend: FrontendConfig,
    pub eval: EvalConfig,
}

/// Which implementation runs a GPU-capable stage.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Backend {
    Cpu,
    Gpu,
    /// The GPU when one is usable, else the CPU.
    Auto,
}

/// `[frontend]`: Shi-Tomasi + pyramidal KLT (defaults are VINS-Fusion's tracker settings).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FrontendConfig {
    /// Where the front end runs: `cpu`, `gpu` (wgpu: pyramids, corner response + NMS, KLT) or
    /// `auto` (GPU when an adapter opens).
    pub backend: Backend,
    /// Features kept per camera.
    pub max_features: usize,
    /// Minimum distance between features, pixels.
    pub min_distance_px: f32,
    /// Shi-Tomasi quality level relative to the strongest corner.
    pub quality_level: f32,
    /// Grid (columns, rows) over which new corners are balanced.
    pub grid: [usize; 2],
    /// KLT window side, pixels (odd, 3..=31).
    pub window_px: usize,
    /// Pyramid levels above full resolution.
    pub pyramid_levels: usize,
    /// KLT iterations per level.
    pub max_iterations: usize,
    /// KLT convergence threshold, pixels.
    pub epsilon_px: f32,
    /// Forward-backward check threshold, pixels.
    pub fb_threshold_px: f32,
    /// RANSAC threshold (Sampson distance), pixels; 0 disables RANSAC.
    pub ransac_threshold_px: f64,
    /// RANSAC iterations.
    pub ransac_iterations: usize,
    /// Stereo matches farther from their epipolar line are rejected, pixels.
    pub epipolar_threshold_px: f64,
    /// Match features into cam1.
    pub stereo: bool,
}

impl Default for FrontendConfig {
    fn default() -> Self {
        FrontendConfig {
            backend: Backend::Cpu,
            max_features: 150,
            min_distance_px: 30.0,
            quality_level: 0.01,
            grid: [8, 5],
            window_px: 21,
            pyramid_levels: 3,
            max_iterations: 30,
            epsilon_px: 0.01,
            fb_threshold_px: 0.5,
            ransac_threshold_px: 1.0,
            ransac_iterations: 100,
            epipolar_threshold_px: 2.0,
            stereo: true,
        }
    }
}

impl FrontendConfig {
    /// The tracker's parameters.
    pub fn tracker_params(&self) -> crate::frontend::TrackerParams {
        use crate::frontend::{klt::KltParams, shi_tomasi::DetectParams};
        crate::frontend::TrackerParams {
            max_features: self.max_features,
            detect: DetectParams {
                quality_level: self.quality_level,
                min_distance: self.min_distance_px,
                grid: (self.grid[0], self.grid[1]),
                ..DetectParams::default()
            },
            klt: KltParams {
                window: self.window_px,
                levels: self.pyramid_levels,
                max_iterations: self.max_iterations,
                epsilon: self.epsilon_px,
                ..KltParams::default()
            },
            fb_threshold_px: self.fb_threshold_px,
            ransac_threshold_px: self.ransac_threshold_px,
            ransac_iterations: self.ransac_iterations,
            epipolar_threshold_px: self.epipolar_threshold_px,
            stereo: self.stereo,
        }
    }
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
        let f = &self.frontend;
        if f.window_px < 3 || f.window_px > crate::frontend::klt::MAX_WINDOW || f.window_px % 2 == 0
        {
            return bad("frontend.window_px", "must be odd, between 3 and 31");
        }
        if f.pyramid_levels > 6 {
            return bad("frontend.pyramid_levels", "must be at most 6");
        }
        if f.max_features == 0 || f.max_iterations == 0 {
            return bad(
                "frontend.max_features",
                "and frontend.max_iterations must be positive",
            );
        }
        if !(f.quality_level > 0.0 && f.quality_level < 1.0) {
            return bad("frontend.quality_level", "must be in (0, 1)");
        }
        if f.grid[0] == 0 || f.grid[1] == 0 {
            return bad("frontend.grid", "needs positive [columns, rows]");
        }
        if !(f.min_distance_px >= 0.0 && f.epsilon_px > 0.0 && f.fb_threshold_px > 0.0) {
            return bad(
                "frontend.min_distance_px",
                "epsilon_px and fb_threshold_px must be positive",
            );
        }
        if !(f.ransac_threshold_px >= 0.0 && f.epipolar_threshold_px > 0.0) {
            return bad(
                "frontend.ransac_threshold_px",
                "must be >= 0 and epipolar_threshold_px > 0",
            );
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
