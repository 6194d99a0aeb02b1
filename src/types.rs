//! Plain data shared by every stage.

use nalgebra::Vector3;

/// Time since the Unix epoch (or any fixed origin) in nanoseconds: the only clock inside rpeod.
/// Seconds appear only at the edges (TUM files, MAVLink microseconds).
pub type TimestampNs = i64;

/// Nanoseconds per second, for the conversions at the edges.
pub const NS_PER_S: f64 = 1e9;

/// Converts nanoseconds to seconds (for printing and file formats that use seconds).
pub fn ns_to_s(t: TimestampNs) -> f64 {
    t as f64 / NS_PER_S
}

/// Converts seconds to the nearest nanosecond.
pub fn s_to_ns(s: f64) -> TimestampNs {
    (s * NS_PER_S).round() as TimestampNs
}

/// Gravity magnitude, m/s^2. The world frame is z-up, so gravity is `(0, 0, -GRAVITY)`.
pub const GRAVITY: f64 = 9.81;

/// One IMU reading in the IMU (body) frame: angular rate in rad/s, specific force in m/s^2.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ImuSample {
    pub t_ns: TimestampNs,
    pub gyro: Vector3<f64>,
    pub accel: Vector3<f64>,
}
