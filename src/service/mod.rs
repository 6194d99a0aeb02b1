//! The onboard service behind `rpeod run`: the real-time pipeline and what running under
//! systemd needs.
//!
//! - [`pipeline`]: the threads (ingest -> front end -> estimator -> MAVLink; detector on the
//!   newest frame), their channels, the status line, the clean stop;
//! - [`odometry`]: the estimator seam ([`Odometry`]) and [`GroundTruthOdometry`]
//!   (ground-truth replay, for motion-capture feeds and link tests; not VIO);
//! - [`vio_odometry`]: [`VioOdometry`], the sliding-window VIO in that seam (the default);
//! - [`source`]: the sensor source seam ([`source::Source`]), the EuRoC replay and the
//!   camera-only live replay used with the MAVLink IMU (`[source] imu = "mavlink"`);
//! - [`queue`]: the drop-oldest frame queue;
//! - [`stats`]: counters and latency percentiles for the status line;
//! - [`notify`]: sd_notify (READY, WATCHDOG, STOPPING) over `$NOTIFY_SOCKET`;
//! - [`signals`]: SIGTERM/SIGINT -> a stop flag.

pub mod config;
pub mod notify;
pub mod odometry;
pub mod pipeline;
pub mod queue;
pub mod signals;
pub mod source;
pub mod stats;
pub mod vio_odometry;

pub use odometry::{GroundTruthOdometry, Odometry};
pub use pipeline::{RunReport, ServiceError, ground_truth_odometry, run, run_with, vio_odometry};
pub use vio_odometry::VioOdometry;
