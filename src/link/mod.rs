//! The link to the flight controller: MAVLink 2 over UDP or a serial port (mavlink 0.21).
//!
//! - [`frames`]: ENU/FLU -> NED/FRD conversions PX4 needs;
//! - [`messages`]: builders for every message we send (HEARTBEAT, ODOMETRY, TIMESYNC,
//!   COMMAND_LONG, PARAM_REQUEST_READ, SET_POSITION_TARGET_LOCAL_NED), pure functions unit-tested field by field;
//! - [`timesync`]: answering PX4's TIMESYNC and estimating the offset to its clock;
//! - [`connection`]: [`Link`], the opened connection with our own header and a receive that
//!   never fails on bad bytes;
//! - [`follow`]: the follow controller (where the vehicle should be);
//! - [`offboard`]: when to ask PX4 for OFFBOARD, ARM and the failsafe mode, and what it answered;
//! - [`autopilot`]: what PX4 tells the follow logic (mode, armed, landed, parameters, position);
//! - [`px4_params`]: the PX4 parameters follow relies on, read at start and checked;
//! - [`highres_imu`]: PX4's HIGHRES_IMU turned into our IMU samples (FRD -> FLU, the
//!   autopilot's clock -> ours through the TIMESYNC offset, bad samples counted and skipped);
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
pub mod highres_imu;
pub mod message_interval;
pub mod messages;
pub mod offboard;
pub mod px4_params;
pub mod timesync;

pub use config::{FollowConfig, MavlinkConfig};
pub use connection::{Link, LinkUrl};

/// Why the link could not be opened or used.
#[derive(Debug, thiserror::Error)]
pub enum LinkError {
    #[error(
        "`{0}` is not a MAVLink URL (expected udpin:HOST:PORT, udpout:HOST:PORT or serial:DEVICE:BAUD)"
    )]
    Url(String),
    #[error("cannot open MAVLink link {url}: {err}")]
    Open { url: String, err: std::io::Error },
    #[error("cannot send {what} on {url}: {msg}")]
    Send {
        url: String,
        what: &'static str,
        msg: String,
    },
}
