//! The simulator: EuRoC-format synthetic sequences with rendered stereo images, IMU and ground
//! truth, physically consistent by construction (the IMU is the exact derivative of the ground
//! truth, the images are ray-traced through the written calibration).
//!
//! [`simulate`] runs one request through its parts, each one job: `options` (what can be asked
//! and what is refused), `flight` (the motion, its clock and span, a copied IMU), `world` (the
//! room, its obstacles and textures, the walking target), `rig` (the cameras' calibration, true
//! and written, the IMU model, the exposure) and `write` (the streams into the ASL folder).

pub mod band;
mod flight;
pub mod imu;
pub mod motion;
mod options;
pub mod render;
mod rig;
pub mod scenarios;
pub mod scene;
pub mod spline;
pub mod target_dataset;
pub mod texture;
mod world;
mod write;

use std::path::Path;

use crate::dataset::DatasetError;
use crate::dataset::euroc_writer::{EurocWriter, WriterSetup};
use crate::types::TimestampNs;
use flight::Flight;
pub use options::{Blackout, CameraKind, Faults, MotionSource, SimOptions, SimReport};
use rig::Rig;
pub use rig::{
    EXTRINSIC_ERROR_AXIS, EXTRINSIC_ERROR_DIRECTION, euroc_stereo, fisheye_stereo,
    perturb_extrinsics,
};
pub use world::TargetPath;
use world::World;

/// Why a simulation could not be written.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    #[error(transparent)]
    Dataset(#[from] DatasetError),
    #[error(transparent)]
    Spline(#[from] spline::SplineError),
    #[error("{0}")]
    Invalid(String),
}

/// First timestamp of simulated sequences (an epoch-like value, like EuRoC's).
pub const SIM_T0_NS: TimestampNs = 1_700_000_000_000_000_000;

/// Writes a simulated sequence to `out` (an ASL folder), reporting progress through `progress`
/// (frames done, frames total). Nothing is written before the request, the flight and its world
/// have been checked.
pub fn simulate(
    out: &Path,
    opts: &SimOptions,
    progress: &dyn Fn(usize, usize),
) -> Result<SimReport, SimError> {
    let start = std::time::Instant::now();
    opts.validate()?;
    let flight = Flight::load(opts)?;
    let mut world = World::build(&flight, opts)?;
    let rig = Rig::new(opts, &flight);
    let mut w = EurocWriter::create(
        out,
        &WriterSetup {
            cameras: &rig.written,
            imu: Some(&rig.imu),
            groundtruth: true,
            comment: &format!(
                "rpeod simulator: {}, seed {}{}",
                flight.label,
                opts.seed,
                opts.calibration_note()
            ),
        },
    )?;
    let imu_samples = write::imu_and_groundtruth(&mut w, &flight, opts, &rig)?;
    let frames = write::frames(out, &mut w, &flight, &mut world, &rig, opts, progress)?;
    w.finish()?;
    Ok(SimReport {
        out: out.display().to_string(),
        motion: flight.label,
        frames,
        imu_samples,
        duration_s: flight.duration,
        path_length_m: world.path_length_m,
        max_speed_mps: world.max_speed_mps,
        elapsed_s: start.elapsed().as_secs_f64(),
    })
}
