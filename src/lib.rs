//! rpeod: real-time pose estimation and object detection for aerial robots.
//!
//! The library holds every stage; the `rpeod` binary is a thin CLI over it. Data flows one way:
//! `dataset` (ingest) -> front end -> estimator -> outputs, with `eval` judging trajectories
//! against ground truth. See `ARCHITECTURE.md` for the module map, where module imports depart
//! from that order, and the conventions:
//! world frame z-up and gravity-aligned, body = IMU frame, camera optical frame x right / y down /
//! z forward, Hamilton quaternions, `T_a_b` maps points from frame b into frame a, timestamps are
//! `i64` nanoseconds, SI units everywhere.

pub mod calib;
pub mod camera;
pub mod config;
pub mod dataset;
pub mod detector;
pub mod estimator;
pub mod eval;
pub mod frontend;
pub mod geometry;
pub mod gpu;
pub mod imu;
pub mod link;
pub mod measurement;
pub mod service;
pub mod shared;
pub mod sim;
pub mod simd;
pub mod target;
pub mod types;
pub mod vio;
