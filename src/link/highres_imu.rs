//! PX4's `HIGHRES_IMU` (message 105) as our [`ImuSample`]s.
//!
//! PX4 sends the vehicle's IMU in its FRD body frame (x forward, y right, z down; the board
//! rotation already applied): `xacc..zacc` specific force in m/s^2, `xgyro..zgyro` rate in
//! rad/s, `time_usec` the sample time on the autopilot's boot clock. The estimator gets it in
//! the FLU body (x forward, y left, z up): `(x, -y, -z)` for both vectors, a 180 degree turn
//! about x. So with this source the estimator's body ("IMU frame") IS the vehicle's FLU body,
//! the mounting `T_flu_imu` is the identity, and the camera extrinsics `T_B_S` of the
//! calibration must be expressed in that FLU body.
//!
//! Time: our clock is CLOCK_MONOTONIC ([`super::clock::monotonic_ns`]); TIMESYNC
//! ([`super::timesync::TimeSync`]) estimates `offset = autopilot - ours`, so a sample's time on
//! our clock is `time_usec * 1000 - offset`. Until the first TIMESYNC answer there is no
//! offset, and samples are DROPPED (counted in `before_timesync`, logged): holding them would
//! need a guess of the offset, and the estimator cannot start on IMU alone anyway.
//!
//! Nothing here panics on bad input: every rejected message is counted by reason and logged
//! (the 1st, 10th, 100th, ... of each reason, so a broken stream does not flood the journal).

use mavlink::dialects::common::{HIGHRES_IMU_DATA, HighresImuUpdatedFlags};
use nalgebra::Vector3;

use super::frames::frd_to_flu;
use crate::types::{ImuSample, TimestampNs};

/// MAVLink message id of HIGHRES_IMU (param1 of MAV_CMD_SET_MESSAGE_INTERVAL).
pub const HIGHRES_IMU_ID: u32 = 105;

/// A sample must be at most this far ahead of our clock once mapped (it cannot come from the
/// future: a wrong offset, or an autopilot reboot that restarted its clock), ns.
const MAX_AHEAD_NS: i64 = 100_000_000;
/// ... and at most this far behind (a serial link delays by milliseconds, not seconds), ns.
const MAX_BEHIND_NS: i64 = 2_000_000_000;

/// Why one HIGHRES_IMU was not used.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Skip {
    /// No TIMESYNC offset yet: the sample cannot be put on our clock.
    BeforeTimesync,
    /// A NaN or infinite accelerometer or gyro field.
    NonFinite,
    /// `fields_updated` does not mark all six accelerometer and gyro fields: a message sent
    /// for another sensor (magnetometer, baro) repeats stale IMU values.
    NotUpdated,
    /// Not after the previous sample on our clock.
    OutOfOrder,
    /// Mapped time implausibly far from now (or not representable).
    BadTime,
}

/// What the MAVLink IMU ingest saw (the status line and `rpeod run`'s report).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct MavlinkImuStats {
    pub received: u64,
    /// Samples handed to the estimator.
    pub used: u64,
    pub before_timesync: u64,
    pub non_finite: u64,
    pub not_updated: u64,
    pub out_of_order: u64,
    pub bad_time: u64,
    /// The offset (autopilot minus ours, ns) applied to the latest used sample.
    pub offset_ns: Option<i64>,
}

impl MavlinkImuStats {
    /// Everything received and not used.
    pub fn skipped(&self) -> u64 {
        self.before_timesync
            + self.non_finite
            + self.not_updated
            + self.out_of_order
            + self.bad_time
    }
}

/// The autopilot's `time_usec` on our clock (ns) given `offset_ns` = autopilot minus ours;
/// `None` when it does not fit an i64.
pub fn autopilot_to_ours(time_usec: u64, offset_ns: i64) -> Option<TimestampNs> {
    i64::try_from(time_usec)
        .ok()?
        .checked_mul(1000)?
        .checked_sub(offset_ns)
}

/// The reading in the FLU body: `(gyro rad/s, accel m/s^2)`, or why it is unusable.
pub fn reading_flu(m: &HIGHRES_IMU_DATA) -> Result<(Vector3<f64>, Vector3<f64>), Skip> {
    let gyro = Vector3::new(m.xgyro, m.ygyro, m.zgyro).cast::<f64>();
    let accel = Vector3::new(m.xacc, m.yacc, m.zacc).cast::<f64>();
    if !(gyro.iter().chain(accel.iter()).all(|x| x.is_finite())) {
        return Err(Skip::NonFinite);
    }
    Ok((frd_to_flu(&gyro), frd_to_flu(&accel)))
}

/// The six bits that must be set for a usable sample.
fn accel_and_gyro() -> HighresImuUpdatedFlags {
    HighresImuUpdatedFlags::HIGHRES_IMU_UPDATED_XACC
        | HighresImuUpdatedFlags::HIGHRES_IMU_UPDATED_YACC
        | HighresImuUpdatedFlags::HIGHRES_IMU_UPDATED_ZACC
        | HighresImuUpdatedFlags::HIGHRES_IMU_UPDATED_XGYRO
        | HighresImuUpdatedFlags::HIGHRES_IMU_UPDATED_YGYRO
        | HighresImuUpdatedFlags::HIGHRES_IMU_UPDATED_ZGYRO
}

/// Turns a stream of HIGHRES_IMU into strictly increasing samples on our clock.
#[derive(Debug, Default)]
pub struct HighresImuIngest {
    last_t: Option<TimestampNs>,
    stats: MavlinkImuStats,
}

impl HighresImuIngest {
    pub fn new() -> Self {
        Self::default()
    }

    pub fn stats(&self) -> MavlinkImuStats {
        self.stats
    }

    /// One message, with the current TIMESYNC offset (autopilot minus ours, ns) and our clock
    /// now: the sample, or the (counted, logged) reason it was skipped.
    pub fn take(
        &mut self,
        m: &HIGHRES_IMU_DATA,
        offset_ns: Option<i64>,
        now_ns: TimestampNs,
    ) -> Result<ImuSample, Skip> {
        self.stats.received += 1;
        let r = self.convert(m, offset_ns, now_ns);
        match r {
            Ok(s) => {
                self.stats.used += 1;
                self.stats.offset_ns = offset_ns;
                self.last_t = Some(s.t_ns);
            }
            Err(skip) => {
                let (n, why) = match skip {
                    Skip::BeforeTimesync => (
                        &mut self.stats.before_timesync,
                        "no TIMESYNC offset yet (dropped until the autopilot answers)",
                    ),
                    Skip::NonFinite => (&mut self.stats.non_finite, "NaN or infinite field"),
                    Skip::NotUpdated => (
                        &mut self.stats.not_updated,
                        "fields_updated lacks accelerometer or gyro bits (stale values)",
                    ),
                    Skip::OutOfOrder => (
                        &mut self.stats.out_of_order,
                        "not after the previous sample on our clock",
                    ),
                    Skip::BadTime => (
                        &mut self.stats.bad_time,
                        "time_usec maps too far from now (wrong offset or autopilot reboot?)",
                    ),
                };
                *n += 1;
                let count = *n;
                if is_power_of_ten(count) {
                    tracing::warn!(
                        "HIGHRES_IMU skipped ({count} so far): {why}; time_usec {}, fields_updated {:#x}",
                        m.time_usec,
                        m.fields_updated.bits()
                    );
                }
            }
        }
        r
    }

    fn convert(
        &self,
        m: &HIGHRES_IMU_DATA,
        offset_ns: Option<i64>,
        now_ns: TimestampNs,
    ) -> Result<ImuSample, Skip> {
        if !m.fields_updated.contains(accel_and_gyro()) {
            return Err(Skip::NotUpdated);
        }
        let (gyro, accel) = reading_flu(m)?;
        let offset = offset_ns.ok_or(Skip::BeforeTimesync)?;
        let t_ns = autopilot_to_ours(m.time_usec, offset).ok_or(Skip::BadTime)?;
        if t_ns > now_ns.saturating_add(MAX_AHEAD_NS) || t_ns < now_ns.saturating_sub(MAX_BEHIND_NS)
        {
            return Err(Skip::BadTime);
        }
        if self.last_t.is_some_and(|l| t_ns <= l) {
            return Err(Skip::OutOfOrder);
        }
        Ok(ImuSample { t_ns, gyro, accel })
    }
}

fn is_power_of_ten(mut n: u64) -> bool {
    while n >= 10 && n % 10 == 0 {
        n /= 10;
    }
    n == 1
}

#[cfg(test)]
mod tests {
    use super::*;

    fn msg(t_us: u64, acc: [f32; 3], gyro: [f32; 3]) -> HIGHRES_IMU_DATA {
        HIGHRES_IMU_DATA {
            time_usec: t_us,
            xacc: acc[0],
            yacc: acc[1],
            zacc: acc[2],
            xgyro: gyro[0],
            ygyro: gyro[1],
            zgyro: gyro[2],
            fields_updated: HighresImuUpdatedFlags::from_bits_truncate(0x1fff),
            ..HIGHRES_IMU_DATA::default()
        }
    }

    /// At rest, level: PX4 reads -g on its z (down) axis; FLU has +g on z (up). A yaw rate to
    /// the right (positive about FRD z, down) is negative about FLU z; a roll to the right
    /// (positive about x) stays positive; pitch up (positive about FRD y, right) is positive
    /// about FRD y but negative about FLU y (left).
    #[test]
    fn frd_readings_become_flu() {
        let (g, a) = reading_flu(&msg(0, [0.5, 0.25, -9.81], [0.1, 0.2, 0.3])).unwrap();
        assert_eq!(a, Vector3::new(0.5, -0.25, 9.81f32 as f64));
        assert!((g - Vector3::new(0.1, -0.2, -0.3)).norm() < 1e-7, "{g}");
        // The same rotation as frames::flu_to_frd: converting back gives the reading again.
        let back = crate::link::frames::flu_to_frd(&a);
        assert_eq!(back, Vector3::new(0.5, 0.25, -(9.81f32 as f64)));
    }

    #[test]
    fn autopilot_time_maps_onto_ours() {
        // PX4 booted 5 s after our clock's origin would be an offset of -5 s; ours runs ahead.
        assert_eq!(
            autopilot_to_ours(1_000_000, -5_000_000_000),
            Some(6_000_000_000)
        );
        assert_eq!(autopilot_to_ours(2_500, 1_000_000), Some(1_500_000));
        assert_eq!(autopilot_to_ours(u64::MAX, 0), None);
        assert_eq!(autopilot_to_ours(u64::MAX / 1000, 0), None);
    }

    #[test]
    fn ingest_counts_every_skip_and_never_goes_back() {
        let mut ing = HighresImuIngest::new();
        let off = 3_000_000_000i64; // the autopilot's clock is 3 s ahead of ours
        let now = 10_000_000_000i64;
        let t_us = |ours_ns: i64| ((ours_ns + off) / 1000) as u64;
        let ok = |t| msg(t, [0.0, 0.0, -9.81], [0.0; 3]);
        assert_eq!(
            ing.take(&ok(t_us(now)), None, now),
            Err(Skip::BeforeTimesync)
        );
        let s = ing
            .take(&ok(t_us(now - 5_000_000)), Some(off), now)
            .unwrap();
        assert_eq!(s.t_ns, now - 5_000_000);
        assert_eq!(s.accel.z, 9.81f32 as f64);
        // NaN, infinity: skipped, whatever the field.
        let mut bad = ok(t_us(now));
        bad.ygyro = f32::NAN;
        assert_eq!(ing.take(&bad, Some(off), now), Err(Skip::NonFinite));
        let mut bad = ok(t_us(now));
        bad.xacc = f32::INFINITY;
        assert_eq!(ing.take(&bad, Some(off), now), Err(Skip::NonFinite));
        // Only the magnetometer updated: stale accelerometer and gyro.
        let mut stale = ok(t_us(now));
        stale.fields_updated = HighresImuUpdatedFlags::HIGHRES_IMU_UPDATED_XMAG;
        assert_eq!(ing.take(&stale, Some(off), now), Err(Skip::NotUpdated));
        // The same time again, then an older one.
        let same = ok(t_us(now - 5_000_000));
        assert_eq!(ing.take(&same, Some(off), now), Err(Skip::OutOfOrder));
        // Far in the future or the past of our clock (a stale offset after a reboot).
        assert_eq!(
            ing.take(&ok(t_us(now + 1_000_000_000)), Some(off), now),
            Err(Skip::BadTime)
        );
        assert_eq!(ing.take(&ok(5), Some(off), now), Err(Skip::BadTime));
        assert!(ing.take(&ok(t_us(now)), Some(off), now).is_ok());
        let st = ing.stats();
        assert_eq!(
            (st.received, st.used, st.before_timesync, st.non_finite),
            (9, 2, 1, 2)
        );
        assert_eq!((st.not_updated, st.out_of_order, st.bad_time), (1, 1, 2));
        assert_eq!(st.skipped(), 7);
        assert_eq!(st.offset_ns, Some(off));
    }

    #[test]
    fn powers_of_ten() {
        let p: Vec<u64> = (1..=1000).filter(|&n| is_power_of_ten(n)).collect();
        assert_eq!(p, [1, 10, 100, 1000]);
    }
}
