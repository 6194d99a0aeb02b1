//! Subcommands and what they share: the loaded config and logging.

pub mod dataset;
pub mod demo;
pub mod detect;
pub mod devices;
pub mod euroc;
pub mod eval;
pub mod info;
pub mod record;
pub mod run;
pub mod simulate;
pub mod track;

use std::path::Path;

use anyhow::Context as _;
use rpeod::config::Config;
use rpeod::dataset::kalibr::CalibrationOverride;
use rpeod::dataset::{DatasetError, EurocSequence};

/// What every subcommand receives.
pub struct Context {
    pub config: Config,
    /// `--camchain` / `--imu-yaml`, applied to every sequence the subcommand opens.
    pub calibration: CalibrationOverride,
}

impl Context {
    /// Loads the config (defaults without `--config`) and starts logging to stderr.
    pub fn new(config: Option<&Path>, verbose: u8, quiet: bool) -> anyhow::Result<Self> {
        let config = match config {
            Some(p) => Config::load(p).context("invalid configuration")?,
            None => Config::default(),
        };
        let level = match (quiet, verbose) {
            (true, _) => "error".to_string(),
            (false, 0) => config.log.level.clone(),
            (false, 1) => "debug".to_string(),
            (false, _) => "trace".to_string(),
        };
        let filter = match std::env::var("RUST_LOG") {
            Ok(env) if !quiet && verbose == 0 => tracing_subscriber::EnvFilter::try_new(env)
                .context("RUST_LOG is not a valid tracing filter")?,
            _ => tracing_subscriber::EnvFilter::new(level),
        };
        tracing_subscriber::fmt()
            .with_env_filter(filter)
            .with_writer(std::io::stderr)
            .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
            .with_target(false)
            .compact()
            .init();
        Ok(Context {
            config,
            calibration: CalibrationOverride::default(),
        })
    }

    /// Reads the Kalibr files named on the command line or in `[calibration]`. The camchain's
    /// `timeshift_cam_imu`
    /// becomes the estimator's time offset (`t_imu = t_cam + td`, the same convention).
    pub fn with_calibration(
        mut self,
        camchain: Option<&Path>,
        imu_yaml: Option<&Path>,
    ) -> anyhow::Result<Self> {
        // The command line over `[calibration]`; kept in the config so `rpeod run` applies it too.
        let cal = &mut self.config.calibration;
        if let Some(p) = camchain {
            cal.camchain = Some(p.to_path_buf());
        }
        if let Some(p) = imu_yaml {
            cal.imu = Some(p.to_path_buf());
        }
        let (camchain, imu_yaml) = (cal.camchain.clone(), cal.imu.clone());
        let (camchain, imu_yaml) = (camchain.as_deref(), imu_yaml.as_deref());
        self.calibration =
            CalibrationOverride::read(camchain, imu_yaml).context("cannot import calibration")?;
        if let Some(td) = self.calibration.time_offset_s() {
            if td != self.config.estimator.time_offset_s {
                tracing::info!(
                    "time offset {td} s from the camchain's timeshift_cam_imu (was {} s)",
                    self.config.estimator.time_offset_s
                );
            }
            if !(td.is_finite() && td.abs() <= 0.5) {
                anyhow::bail!(
                    "{}: timeshift_cam_imu {td} s is outside the estimator's range (-0.5 .. 0.5 s)",
                    camchain
                        .map(Path::display)
                        .map(|d| d.to_string())
                        .unwrap_or_default()
                );
            }
            self.config.estimator.time_offset_s = td;
        }
        Ok(self)
    }

    /// Opens a sequence with the configured read options and the imported calibration.
    pub fn open_sequence(&self, path: &Path) -> Result<EurocSequence, DatasetError> {
        let mut seq = EurocSequence::open(path, &self.config.read_options())?;
        self.calibration.apply(&mut seq)?;
        Ok(seq)
    }
}

/// Prints a value as one line of JSON on stdout.
pub fn print_json<T: serde::Serialize>(v: &T) -> anyhow::Result<()> {
    println!("{}", serde_json::to_string(v)?);
    Ok(())
}
