//! Subcommands and what they share: the loaded config and logging.

pub mod dataset;
pub mod demo;
pub mod detect;
pub mod euroc;
pub mod eval;
pub mod info;
pub mod run;
pub mod simulate;
pub mod track;

use std::path::Path;

use anyhow::Context as _;
use rpeod::config::Config;

/// What every subcommand receives.
pub struct Context {
    pub config: Config,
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
        Ok(Context { config })
    }
}

/// Prints a value as one line of JSON on stdout.
pub fn print_json<T: serde::Serialize>(v: &T) -> anyhow::Result<()> {
    println!("{}", serde_json::to_string(v)?);
    Ok(())
}
