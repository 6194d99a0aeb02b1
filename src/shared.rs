//! Locating the project's shared data folder (real EuRoC frames, reference models, ...).
//!
//! The data never lives in the repository. It is found through `RPEOD_SHARED`, then `../shared`
//! beside the working directory, then `../shared` beside the source tree this binary was built
//! from, so tests, the demo and benchmarks all agree on one place.

use std::path::PathBuf;

/// Environment variable naming the shared data folder explicitly.
pub const SHARED_ENV: &str = "RPEOD_SHARED";

/// Returns the shared data folder if one can be found.
pub fn shared_dir() -> Option<PathBuf> {
    if let Some(p) = std::env::var_os(SHARED_ENV) {
        let p = PathBuf::from(p);
        return p.is_dir().then_some(p);
    }
    let candidates = [
        PathBuf::from("../shared"),
        PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../shared")),
    ];
    candidates
        .into_iter()
        .find(|p| p.join("README.md").is_file())
}

/// Returns `shared/<rel>` if the shared folder exists and holds that path.
pub fn shared_path(rel: &str) -> Option<PathBuf> {
    shared_dir().map(|d| d.join(rel)).filter(|p| p.exists())
}
