//! Selects the IMU samples of a keyframe interval and makes its ends exact.
//!
//! Keyframes rarely fall on IMU sample times, so the window's first and last samples are
//! replaced by readings linearly interpolated to the keyframe timestamps: integrating from the
//! sample before `t_i` (or to the one after `t_j`) would add up to one sample period (5 ms at
//! 200 Hz) of motion to the wrong factor.

use super::ImuError;
use crate::types::{ImuSample, NS_PER_S, TimestampNs};

/// `b - a` in seconds, through `i128` so that no pair of timestamps can overflow.
pub(crate) fn span_s(a: TimestampNs, b: TimestampNs) -> f64 {
    (b as i128 - a as i128) as f64 / NS_PER_S
}

/// The reading at `t` on the straight line between `a` and `b` (`a.t_ns <= t <= b.t_ns`).
/// Ends are returned unchanged so that samples on a keyframe time stay bit-exact.
pub(crate) fn interpolate(a: &ImuSample, b: &ImuSample, t: TimestampNs) -> ImuSample {
    if t == a.t_ns {
        return *a;
    }
    if t == b.t_ns {
        return *b;
    }
    // Integer differences first: absolute ns values near 1.4e18 do not fit f64 exactly.
    let s = span_s(a.t_ns, t) / span_s(a.t_ns, b.t_ns);
    ImuSample {
        t_ns: t,
        gyro: a.gyro + (b.gyro - a.gyro) * s,
        accel: a.accel + (b.accel - a.accel) * s,
    }
}

/// Checks one sample against its predecessor: finite readings, strictly later timestamp.
pub(crate) fn check_sample(
    index: usize,
    s: &ImuSample,
    prev: Option<TimestampNs>,
) -> Result<(), ImuError> {
    if !(s.gyro.iter().chain(s.accel.iter()).all(|x| x.is_finite())) {
        return Err(ImuError::NonFinite {
            index,
            t_ns: s.t_ns,
        });
    }
    if let Some(prev_ns) = prev
        && s.t_ns <= prev_ns
    {
        return Err(ImuError::NotIncreasing {
            index,
            prev_ns,
            t_ns: s.t_ns,
        });
    }
    Ok(())
}

/// Fills `out` with the samples of `[t_i, t_j]`: the first at exactly `t_i`, the last at exactly
/// `t_j`, the original samples strictly between. `imu` may be a whole stream; only the samples
/// from the one at or before `t_i` to the one at or after `t_j` are read and validated.
pub(crate) fn select(
    imu: &[ImuSample],
    t_i: TimestampNs,
    t_j: TimestampNs,
    out: &mut Vec<ImuSample>,
) -> Result<(), ImuError> {
    if t_j <= t_i {
        return Err(ImuError::EmptyInterval {
            t_i_ns: t_i,
            t_j_ns: t_j,
        });
    }
    let not_covered = || ImuError::NotCovered {
        t_i_ns: t_i,
        t_j_ns: t_j,
        first_ns: imu.first().map(|s| s.t_ns),
        last_ns: imu.last().map(|s| s.t_ns),
    };
    let after_i = imu.partition_point(|s| s.t_ns <= t_i);
    let end = imu.partition_point(|s| s.t_ns < t_j);
    if after_i == 0 || end >= imu.len() {
        return Err(not_covered());
    }
    let start = after_i - 1;
    // On unsorted input the two searches can cross; validating the span between them then
    // finds the offending sample.
    let (lo, hi) = (start.min(end), start.max(end));
    let mut prev = None;
    for (k, s) in imu[lo..=hi].iter().enumerate() {
        check_sample(lo + k, s, prev)?;
        prev = Some(s.t_ns);
    }
    if end <= start {
        return Err(not_covered());
    }
    out.clear();
    out.reserve(end - start + 1);
    out.push(interpolate(&imu[start], &imu[start + 1], t_i));
    out.extend_from_slice(&imu[start + 1..end]);
    out.push(interpolate(&imu[end - 1], &imu[end], t_j));
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector3;

    fn s(t: i64, x: f64) -> ImuSample {
        ImuSample {
            t_ns: t,
            gyro: Vector3::new(x, 0.0, 0.0),
            accel: Vector3::new(0.0, 0.0, 2.0 * x),
        }
    }

    #[test]
    fn ends_are_interpolated_to_the_keyframe_times() {
        let imu: Vec<_> = (0..10).map(|k| s(k * 10, k as f64)).collect();
        let mut out = Vec::new();
        select(&imu, 15, 42, &mut out).unwrap();
        let t: Vec<_> = out.iter().map(|s| s.t_ns).collect();
        assert_eq!(t, [15, 20, 30, 40, 42]);
        assert!((out[0].gyro.x - 1.5).abs() < 1e-15 && (out[4].accel.z - 8.4).abs() < 1e-14);
        // On sample times nothing is interpolated.
        select(&imu, 20, 40, &mut out).unwrap();
        assert_eq!(out, imu[2..=4]);
        // Both ends inside one sample interval.
        select(&imu, 21, 29, &mut out).unwrap();
        assert_eq!(out.len(), 2);
        assert!((out[1].gyro.x - 2.9).abs() < 1e-15);
    }

    #[test]
    fn bad_input_is_refused() {
        let mut imu: Vec<_> = (0..10).map(|k| s(k * 10, k as f64)).collect();
        let mut out = Vec::new();
        assert!(matches!(
            select(&imu, 30, 30, &mut out),
            Err(ImuError::EmptyInterval { .. })
        ));
        assert!(matches!(
            select(&imu, -1, 30, &mut out),
            Err(ImuError::NotCovered { .. })
        ));
        assert!(matches!(
            select(&imu, 10, 91, &mut out),
            Err(ImuError::NotCovered { .. })
        ));
        assert!(matches!(
            select(&[], 10, 91, &mut out),
            Err(ImuError::NotCovered { .. })
        ));
        imu[4].accel.y = f64::NAN;
        assert_eq!(
            select(&imu, 10, 50, &mut out),
            Err(ImuError::NonFinite { index: 4, t_ns: 40 })
        );
        // Outside the window a bad sample does not matter.
        assert!(select(&imu, 50, 70, &mut out).is_ok());
        imu[4].accel.y = 0.0;
        imu[5].t_ns = 40;
        assert!(matches!(
            select(&imu, 10, 60, &mut out),
            Err(ImuError::NotIncreasing { index: 5, .. })
        ));
    }
}
