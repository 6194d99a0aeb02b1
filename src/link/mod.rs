//! The link to the flight controller: MAVLink 2 over UDP or a serial port (mavlink 0.21).
//!
//! - [`frames`]: ENU/FLU -> NED/FRD conversions PX4 needs;
//! - [`messages`]: builders for every message we send (HEARTBEAT, ODOMETRY, TIMESYNC,
//!   COMMAND_LONG, PARAM_REQUEST_READ, SET_POSITION_TARGET_LOCAL_NED), pure functions unit-tested field by field;
//! - [`timesync`]: answering PX4's TIMESYNC and estimating the offset to its clock;
//! - [`connection`]: [`Link`], the opened connection (our own sockets) with our own header, a
//!   receive that never fails on bad bytes and counts them;
//! - [`framing`]: MAVLink frames split from the bytes (garbage counted) and encoded;
//! - [`peer`]: the autopilot the link listens to, by its ids, and its address;
//! - [`signing`]: MAVLink 2 signing, its key file and its timestamp kept across restarts;
//! - [`follow`]: the follow controller (where the vehicle should be);
//! - [`offboard`]: when to ask PX4 for OFFBOARD, ARM and the failsafe mode, and what it answered;
//! - [`autopilot`]: what PX4 tells the follow logic (mode, armed, landed, parameters, position);
//! - [`px4_params`]: the PX4 parameters follow relies on, read at start and checked;
//! - [`highres_imu`]: PX4's HIGHRES_IMU turned into our IMU samples (FRD -> FLU, the
//!   autopilot's clock -> ours through the TIMESYNC offset, bad samples counted and skipped);
//! - [`imu_capture`]: PX4's IMU on its own thread (TIMESYNC, the interval request, the
//!   samples), for `rpeod record` without the rest of the service;
//! - [`message_interval`]: MAV_CMD_SET_MESSAGE_INTERVAL, resent until acknowledged;
//! - [`config`]: the `[mavlink]` and `[follow]` config sections and the checks of their keys.
//!
//! Our clock is [`clock::monotonic_ns`] (CLOCK_MONOTONIC): TIMESYNC's `tc1` and ODOMETRY's
//! `time_usec` both use it, so PX4 can map our stamps onto its own clock.

pub mod autopilot;
pub mod clock;
pub mod config;
pub mod connection;
pub mod follow;
pub mod frames;
pub mod framing;
pub mod highres_imu;
pub mod imu_capture;
pub mod message_interval;
pub mod messages;
pub mod offboard;
pub mod peer;
pub mod px4_params;
pub mod signing;
pub mod timesync;

pub use config::{FollowConfig, MavlinkConfig};
pub use connection::{Link, LinkOptions, LinkUrl, SigningOptions};

/// Why the link could not be opened or used.
#[derive(Debug, thiserror::Error)]
pub enum LinkError {
    #[error(
        "`{url}` is not a MAVLink URL: {why} (expected udpin:HOST:PORT, udpout:HOST:PORT or serial:DEVICE:BAUD)"
    )]
    Url { url: String, why: String },
    #[error("cannot open MAVLink link {url}: {err}")]
    Open { url: String, err: std::io::Error },
    #[error("MAVLink signing key {path}: {why}")]
    SigningKey {
        path: std::path::PathBuf,
        why: String,
    },
    #[error("MAVLink signing state {path}: {why}")]
    SigningState {
        path: std::path::PathBuf,
        why: String,
    },
    #[error("cannot send {what} on {url}: {msg}")]
    Send {
        url: String,
        what: &'static str,
        msg: String,
    },
}
