//! The link to the flight controller. So far: the frame conventions MAVLink needs.

pub mod frames;
