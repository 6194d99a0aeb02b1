//! A live frame's time on our clock (CLOCK_MONOTONIC, the clock the MAVLink IMU is mapped onto).
//!
//! A V4L2 driver stamps each buffer and says in the buffer flags on which clock
//! (`V4L2_BUF_FLAG_TIMESTAMP_MONOTONIC`) and at which moment (start of exposure or end of frame,
//! `V4L2_BUF_FLAG_TSTAMP_SRC_*`). A monotonic stamp is already our clock; anything else (unknown
//! or copied stamps) falls back to the arrival time, the moment the buffer was dequeued. A driver
//! stamp that is in the future or more than a second old is not believed either. When the
//! exposure time is known, the stamp is moved to the middle of the exposure, the instant the
//! image best represents.
//!
//! A GStreamer buffer (`gst:` URLs) carries a presentation time (PTS) in its stream's segment.
//! rpeod makes the pipeline run on the system clock of type CLOCK_MONOTONIC, so that the
//! pipeline's clock time of a buffer, `base_time + running_time(PTS)`, is our clock: for a live
//! source (a camera, RTSP) the capture time the source stamped, for a file played in real time
//! (`clocksync`) the instant the frame is due. The same plausibility rule applies (a file played
//! faster than real time gives times in the future: arrival time instead), and a buffer without
//! a PTS takes its arrival time.

use crate::types::TimestampNs;

const TIMESTAMP_MASK: u32 = 0x0000_e000;
const TIMESTAMP_MONOTONIC: u32 = 0x0000_2000;
const TSTAMP_SRC_MASK: u32 = 0x0007_0000;
const TSTAMP_SRC_SOE: u32 = 0x0001_0000;

/// A driver stamp is believed only this close before its arrival (and not after it).
pub const MAX_DRIVER_AGE_NS: TimestampNs = 1_000_000_000;
/// Scheduling slack: a stamp this far after its arrival reading is still taken.
const FUTURE_SLACK_NS: TimestampNs = 1_000_000;

/// What a dequeued buffer says about its time.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct BufferStamp {
    pub sec: i64,
    pub usec: i64,
    /// `v4l2_buffer.flags`.
    pub flags: u32,
}

/// A buffer's time as its device states it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RawStamp {
    /// A V4L2 buffer's timestamp and flags.
    V4l2(BufferStamp),
    /// A GStreamer buffer's pipeline clock time (CLOCK_MONOTONIC, ns), None without a PTS; see
    /// [`pipeline_clock_time`].
    Pipeline(Option<TimestampNs>),
}

/// Where a frame's time came from (logged, so a user knows what the estimator sees).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StampSource {
    /// The driver's CLOCK_MONOTONIC stamp, at the start of exposure.
    DriverStartOfExposure,
    /// The driver's CLOCK_MONOTONIC stamp, at the end of the frame.
    DriverEndOfFrame,
    /// The arrival time: the driver's clock is not ours (or unknown).
    ArrivalNotMonotonic,
    /// The arrival time: the driver's monotonic stamp was implausible.
    ArrivalImplausible,
    /// A GStreamer buffer's PTS on the pipeline's CLOCK_MONOTONIC clock.
    PipelineClock,
    /// The arrival time: the GStreamer buffer had no PTS.
    ArrivalNoPts,
}

impl StampSource {
    pub fn describe(self) -> &'static str {
        match self {
            StampSource::DriverStartOfExposure => {
                "the driver's CLOCK_MONOTONIC buffer timestamp (start of exposure)"
            }
            StampSource::DriverEndOfFrame => {
                "the driver's CLOCK_MONOTONIC buffer timestamp (end of frame)"
            }
            StampSource::ArrivalNotMonotonic => {
                "the arrival time (the driver's timestamps are not on CLOCK_MONOTONIC)"
            }
            StampSource::ArrivalImplausible => {
                "the arrival time (the driver's timestamp was in the future or over 1 s old)"
            }
            StampSource::PipelineClock => {
                "the buffers' PTS on the pipeline clock (base time + running time, CLOCK_MONOTONIC)"
            }
            StampSource::ArrivalNoPts => "the arrival time (the pipeline's buffers have no PTS)",
        }
    }
}

/// A GStreamer buffer's clock time, ns: the pipeline's base time plus the running time of the
/// buffer's PTS in its segment (GStreamer's own `gst_segment_to_running_time`). Either missing
/// (no PTS, a PTS outside the segment, a pipeline not yet playing): None. Clock times are
/// unsigned ns; one past i64 (year 2262 of uptime) is no time either.
pub fn pipeline_clock_time(
    base_time_ns: Option<u64>,
    running_ns: Option<u64>,
) -> Option<TimestampNs> {
    let t = base_time_ns?.checked_add(running_ns?)?;
    TimestampNs::try_from(t).ok()
}

/// [`frame_time`] for any device's stamp.
pub fn raw_frame_time(
    stamp: RawStamp,
    arrival_ns: TimestampNs,
    exposure_ns: Option<TimestampNs>,
) -> (TimestampNs, StampSource) {
    match stamp {
        RawStamp::V4l2(s) => frame_time(s, arrival_ns, exposure_ns),
        RawStamp::Pipeline(None) => (arrival_ns, StampSource::ArrivalNoPts),
        RawStamp::Pipeline(Some(t)) => {
            if plausible(t, arrival_ns) {
                (t, StampSource::PipelineClock)
            } else {
                (arrival_ns, StampSource::ArrivalImplausible)
            }
        }
    }
}

/// A stamp `t` at most [`MAX_DRIVER_AGE_NS`] before its arrival and not after it (beyond the
/// scheduling slack).
fn plausible(t: TimestampNs, arrival_ns: TimestampNs) -> bool {
    let age = arrival_ns.saturating_sub(t);
    t > 0 && (-FUTURE_SLACK_NS..=MAX_DRIVER_AGE_NS).contains(&age)
}

/// The frame's time on our clock and where it came from. `arrival_ns` is CLOCK_MONOTONIC when
/// the buffer was dequeued; `exposure_ns`, when known, moves a driver stamp to mid-exposure.
pub fn frame_time(
    stamp: BufferStamp,
    arrival_ns: TimestampNs,
    exposure_ns: Option<TimestampNs>,
) -> (TimestampNs, StampSource) {
    if stamp.flags & TIMESTAMP_MASK != TIMESTAMP_MONOTONIC {
        return (arrival_ns, StampSource::ArrivalNotMonotonic);
    }
    let t = stamp.sec.saturating_mul(1_000_000_000) + stamp.usec.saturating_mul(1000);
    if stamp.sec <= 0 || !plausible(t, arrival_ns) {
        return (arrival_ns, StampSource::ArrivalImplausible);
    }
    let half = exposure_ns.unwrap_or(0).max(0) / 2;
    if stamp.flags & TSTAMP_SRC_MASK == TSTAMP_SRC_SOE {
        (t + half, StampSource::DriverStartOfExposure)
    } else {
        (t - half, StampSource::DriverEndOfFrame)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const NOW: TimestampNs = 5_000_000_000_000;

    fn stamp(t_ns: TimestampNs, flags: u32) -> BufferStamp {
        BufferStamp {
            sec: t_ns / 1_000_000_000,
            usec: (t_ns % 1_000_000_000) / 1000,
            flags,
        }
    }

    #[test]
    fn monotonic_stamps_are_taken_to_the_microsecond() {
        let t = NOW - 12_345_678_000;
        let (got, src) = frame_time(stamp(NOW - 12_345_678, TIMESTAMP_MONOTONIC), NOW, None);
        // timeval holds microseconds: the stamp is the driver's to the microsecond.
        assert_eq!(got, NOW - 12_346_000);
        assert_eq!(src, StampSource::DriverEndOfFrame);
        // Over a second old: the arrival time instead.
        let (got, src) = frame_time(stamp(t, TIMESTAMP_MONOTONIC), NOW, None);
        assert_eq!((got, src), (NOW, StampSource::ArrivalImplausible));
        // In the future beyond the slack.
        let (got, src) = frame_time(stamp(NOW + 5_000_000, TIMESTAMP_MONOTONIC), NOW, None);
        assert_eq!((got, src), (NOW, StampSource::ArrivalImplausible));
        // Unset (zero) stamps.
        let (_, src) = frame_time(stamp(0, TIMESTAMP_MONOTONIC), NOW, None);
        assert_eq!(src, StampSource::ArrivalImplausible);
    }

    #[test]
    fn other_clocks_fall_back_to_arrival() {
        for flags in [0, 0x4000 /* COPY */, 0x4000 | TSTAMP_SRC_SOE] {
            let (got, src) = frame_time(stamp(NOW - 1_000_000, flags), NOW, Some(10_000_000));
            assert_eq!(
                (got, src),
                (NOW, StampSource::ArrivalNotMonotonic),
                "{flags:#x}"
            );
        }
    }

    #[test]
    fn exposure_moves_the_stamp_to_mid_exposure() {
        let t = NOW - 20_000_000;
        let exp = Some(8_000_000);
        let soe = TIMESTAMP_MONOTONIC | TSTAMP_SRC_SOE;
        assert_eq!(
            frame_time(stamp(t, soe), NOW, exp),
            (t + 4_000_000, StampSource::DriverStartOfExposure)
        );
        assert_eq!(
            frame_time(stamp(t, TIMESTAMP_MONOTONIC), NOW, exp),
            (t - 4_000_000, StampSource::DriverEndOfFrame)
        );
        // Other flag bits (mapped, done, keyframe) do not change the reading.
        let noisy = TIMESTAMP_MONOTONIC | 0x1 | 0x4 | 0x8;
        assert_eq!(frame_time(stamp(t, noisy), NOW, None).0, t);
    }

    #[test]
    fn pipeline_clock_time_is_base_plus_running_time() {
        let base = 4_000_000_000_000u64;
        assert_eq!(
            pipeline_clock_time(Some(base), Some(150_000_000)),
            Some(4_000_150_000_000)
        );
        // Not playing yet (no base time) or no PTS: no time.
        assert_eq!(pipeline_clock_time(None, Some(1)), None);
        assert_eq!(pipeline_clock_time(Some(base), None), None);
        // Past i64 or overflowing u64: no time, not a wrapped one.
        assert_eq!(pipeline_clock_time(Some(u64::MAX), Some(1)), None);
        assert_eq!(pipeline_clock_time(Some(i64::MAX as u64), Some(1)), None);
    }

    #[test]
    fn pipeline_stamps_are_checked_like_driver_stamps() {
        let t = NOW - 2_000_000;
        let p = |t| RawStamp::Pipeline(Some(t));
        assert_eq!(
            raw_frame_time(p(t), NOW, Some(8_000_000)),
            (t, StampSource::PipelineClock),
            "the pipeline's time is taken as it is (no exposure shift)"
        );
        // A file pipeline without `clocksync` runs ahead of its clock: arrival instead.
        assert_eq!(
            raw_frame_time(p(NOW + 40_000_000), NOW, None),
            (NOW, StampSource::ArrivalImplausible)
        );
        assert_eq!(
            raw_frame_time(p(NOW - 2 * MAX_DRIVER_AGE_NS), NOW, None),
            (NOW, StampSource::ArrivalImplausible)
        );
        assert_eq!(
            raw_frame_time(RawStamp::Pipeline(None), NOW, None),
            (NOW, StampSource::ArrivalNoPts)
        );
        let v = stamp(t, TIMESTAMP_MONOTONIC);
        assert_eq!(
            raw_frame_time(RawStamp::V4l2(v), NOW, None),
            frame_time(v, NOW, None)
        );
    }
}
