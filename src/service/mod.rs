//! The onboard service behind `rpeod run`: the real-time pipeline and what running under
//! systemd needs.
//!
//! - [`pipeline`]: [`run`] / [`run_with`], the data flow (ingest -> front end -> estimator ->
//!   MAVLink; detector on the newest frame) put together from the parts below;
//! - [`startup`]: the configuration's checks and everything opened before READY=1
//!   ([`ServiceError`]);
//! - `stages`: one module per thread (ingest, front end, estimator, detector, MAVLink rx/tx);
//! - `shared`: what the threads share (counters, the newest estimate, pose history, target);
//! - `supervisor`: READY, health, watchdog, status line, the stop and the join;
//! - `heartbeat`: per-thread loop counters the watchdog reads;
//! - [`health`]: [`health::VisionState`] (initialising, tracking, degraded, lost) and the state
//!   machine driving it from camera-frame estimates;
//! - [`ev_stream`]: which estimates become ODOMETRY and how (stamps, spacing, covariance,
//!   quality), as PX4's EKF2 accepts them;
//! - [`report`]: the status line and the [`RunReport`];
//! - [`control`]: [`Control`], the stop/reset handle (SIGTERM/SIGINT/SIGHUP stop, SIGUSR1 reset);
//! - [`notify`]: sd_notify (READY, STATUS, WATCHDOG, STOPPING) over `$NOTIFY_SOCKET`;
//! - [`odometry`]: the estimator seam ([`Odometry`]) and [`GroundTruthOdometry`]
//!   (ground-truth replay, for motion-capture feeds and link tests; not VIO);
//! - [`vio_odometry`]: [`VioOdometry`], the sliding-window VIO in that seam (the default);
//! - [`depth`]: the target's range source (stereo, a folder's depth0, or `[source] depth` live,
//!   paired with cam0 frames by time);
//! - [`source`]: the sensor source seam ([`source::Source`]), the EuRoC replay and the live
//!   cameras;
//! - [`looped`]: a replay repeated on continuous time (`[source] loops`), for soak tests, and
//!   the camera-only live replay used with the MAVLink IMU (`[source] imu = "mavlink"`);
//! - [`imu_guard`]: breaks and lone spikes in the IMU stream, found before the estimator;
//! - [`queue`]: the drop-oldest frame queue;
//! - [`stats`]: counters and latency percentiles for the status line.

pub mod control;
pub mod depth;
pub mod error;
pub mod ev_stream;
pub mod health;
mod heartbeat;
pub mod imu_guard;
pub mod looped;
pub mod notify;
pub mod odometry;
pub mod pipeline;
pub mod queue;
pub mod report;
mod shared;
pub mod source;
mod stages;
pub mod startup;
pub mod stats;
mod supervisor;
pub mod vio_odometry;

pub use control::Control;
pub use error::ServiceError;
pub use odometry::{GroundTruthOdometry, Odometry, ground_truth_odometry};
pub use pipeline::{run, run_with};
pub use report::RunReport;
pub use vio_odometry::{VioOdometry, vio_odometry};
