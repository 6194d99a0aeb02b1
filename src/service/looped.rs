//! A replay repeated on one continuous clock (`[source] loops = N`), so a short recording can
//! stand in for a long flight (a soak test): loop `k` delivers every event of the recording
//! with its timestamp shifted by `k` spans, where the span is the cam0 time range plus one
//! frame period (the median interval, so removed rows do not shorten it). IMU samples and
//! frames stay strictly increasing across a wrap; the MOTION is continuous only when the
//! recording is periodic (same pose, velocity and acceleration at both ends, as a closed
//! `rpeod simulate --trajectory` flight is), else the estimator sees the pose jump at each wrap.
//!
//! Pacing is the replay's own: on the recording's clock at `speed` x wall clock (the folder's
//! IMU with its frames), or, with the MAVLink IMU ([`LoopPacing::Live`], also the single-pass
//! replayed camera of `[source] imu = "mavlink"`), frames only, stamped and paced on our clock
//! from `start_ns`, as a camera driver stamps the exposure (the autopilot then loops the same
//! IMU with the same span).

use std::time::{Duration, Instant};

use crate::dataset::{EurocSequence, Event, Player, PlayerOptions};
use crate::link::clock::monotonic_ns;
use crate::service::source::Source;
use crate::types::TimestampNs;

/// How a looped replay is paced and stamped.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum LoopPacing {
    /// The recording's clock, at this many times real time (IMU and frames).
    Recording { speed: f64 },
    /// Frames only, on CLOCK_MONOTONIC: the first cam0 frame is due at this time, ns.
    Live { start_ns: TimestampNs },
}

/// A recording replayed `loops` times back to back on continuous time.
pub struct LoopedReplay {
    seq: EurocSequence,
    stereo: bool,
    loops: u32,
    pacing: LoopPacing,
}

/// The time one loop of `seq` takes, ns: cam0's first-to-last range plus its median frame
/// interval (0 without at least two frames).
pub fn loop_span_ns(seq: &EurocSequence) -> TimestampNs {
    let Some(cam0) = seq.cam0.as_ref() else {
        return 0;
    };
    let t: Vec<TimestampNs> = cam0.frames.iter().map(|f| f.t_ns).collect();
    if t.len() < 2 {
        return 0;
    }
    let mut dt: Vec<TimestampNs> = t.windows(2).map(|w| w[1] - w[0]).collect();
    dt.sort_unstable();
    t[t.len() - 1] - t[0] + dt[dt.len() / 2]
}

impl LoopedReplay {
    /// Replays `seq` `loops` times (at least once). With [`LoopPacing::Live`] the folder's IMU
    /// is not replayed (it comes from the autopilot).
    pub fn new(mut seq: EurocSequence, stereo: bool, loops: u32, pacing: LoopPacing) -> Self {
        if matches!(pacing, LoopPacing::Live { .. }) {
            seq.imu = None;
        }
        LoopedReplay {
            seq,
            stereo,
            loops: loops.max(1),
            pacing,
        }
    }

    /// Our clock minus the recording's (0 on the recording's clock): `t_ours = t + shift`.
    pub fn shift_ns(&self) -> TimestampNs {
        match self.pacing {
            LoopPacing::Recording { .. } => 0,
            LoopPacing::Live { start_ns } => start_ns - first_frame_ns(&self.seq).unwrap_or(0),
        }
    }
}

/// The first cam0 timestamp of a sequence (the replay's anchor).
pub fn first_frame_ns(seq: &EurocSequence) -> Option<TimestampNs> {
    seq.cam0.as_ref()?.frames.first().map(|f| f.t_ns)
}

/// Waits until `due` (a wall-clock instant), in steps of at most 100 ms; false when stopped.
fn wait_until(due: Instant, stopped: &dyn Fn() -> bool) -> bool {
    loop {
        if stopped() {
            return false;
        }
        let now = Instant::now();
        if now >= due {
            return true;
        }
        std::thread::sleep((due - now).min(Duration::from_millis(100)));
    }
}

/// Sleeps until our clock reaches `due_ns`, in steps of at most 100 ms; false when stopped.
fn sleep_until(due_ns: TimestampNs, stopped: &dyn Fn() -> bool) -> bool {
    loop {
        if stopped() {
            return false;
        }
        let left = due_ns - monotonic_ns();
        if left <= 0 {
            return true;
        }
        std::thread::sleep(Duration::from_nanos(left.min(100_000_000) as u64));
    }
}

impl Source for LoopedReplay {
    fn run(self: Box<Self>, stopped: &dyn Fn() -> bool, sink: &mut dyn FnMut(Event) -> bool) {
        let span = loop_span_ns(&self.seq);
        let shift = self.shift_ns();
        if let LoopPacing::Live { start_ns } = self.pacing {
            let late = monotonic_ns() - start_ns;
            if late > 1_000_000_000 {
                tracing::warn!(
                    "replayed camera: its start is {:.1} s in the past; the first frames go out at once",
                    late as f64 * 1e-9
                );
            }
        }
        // On the recording's clock: the wall-clock instant of the first event's time.
        let mut anchor: Option<(Instant, TimestampNs)> = None;
        for k in 0..self.loops {
            let offset = span * k as TimestampNs;
            // Pacing is ours (speed 0 = no sleeping in the player); images decode before the
            // wait.
            let player = Player::new(
                &self.seq,
                PlayerOptions {
                    speed: 0.0,
                    stereo: self.stereo,
                    load_images: true,
                },
            );
            for ev in player {
                let mut ev = match ev {
                    Ok(Event::Imu(_)) if matches!(self.pacing, LoopPacing::Live { .. }) => continue,
                    Ok(ev) => ev,
                    Err(e) => {
                        tracing::warn!("skipped a frame: {e}");
                        continue;
                    }
                };
                let t = ev.t_ns() + offset;
                let on_time = match (self.pacing, &mut ev) {
                    // Frames due, and stamped, at their time on CLOCK_MONOTONIC.
                    (LoopPacing::Live { .. }, Event::Frame(f)) => {
                        f.t_ns = t + shift;
                        sleep_until(f.t_ns, stopped)
                    }
                    (LoopPacing::Live { .. }, Event::Imu(_)) => unreachable!("skipped above"),
                    (LoopPacing::Recording { speed }, ev) => {
                        match ev {
                            Event::Imu(s) => s.t_ns = t,
                            Event::Frame(f) => f.t_ns = t,
                        }
                        let (start, t0) = *anchor.get_or_insert((Instant::now(), t));
                        let due =
                            start + Duration::from_secs_f64((t - t0).max(0) as f64 * 1e-9 / speed);
                        wait_until(due, stopped)
                    }
                };
                if !on_time || !sink(ev) {
                    return;
                }
            }
            if span <= 0 {
                if self.loops > 1 {
                    tracing::warn!("looped replay: the sequence has under 2 frames; played once");
                }
                return;
            }
        }
    }

    fn describe(&self) -> String {
        let how = match self.pacing {
            LoopPacing::Recording { speed } => format!("at {speed}x"),
            LoopPacing::Live { start_ns } => {
                format!("frames only, live on CLOCK_MONOTONIC (first frame at {start_ns} ns)")
            }
        };
        if self.loops == 1 {
            return format!("replay of {} {how}", self.seq.root.display());
        }
        format!(
            "{} loops of {} ({:.3} s each, continuous time) {how}",
            self.loops,
            self.seq.root.display(),
            loop_span_ns(&self.seq) as f64 * 1e-9
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dataset::{ReadOptions, fixture};

    #[test]
    fn loops_shift_by_the_span_and_stay_increasing() {
        let dir = tempfile::tempdir().unwrap();
        let spec = fixture::FixtureSpec {
            seconds: 0.5,
            width: 64,
            height: 48,
            ..Default::default()
        };
        fixture::write_fixture(dir.path(), &spec).unwrap();
        let seq = EurocSequence::open(dir.path(), &ReadOptions::default()).unwrap();
        let span = loop_span_ns(&seq);
        let frames = seq.cam0.as_ref().unwrap().frames.len();
        let imu = seq.imu.as_ref().map_or(0, |i| i.samples.len());
        let period = (1e9 / spec.cam_rate_hz).round() as TimestampNs;
        assert!(
            (span - frames as TimestampNs * period).abs() < 1000,
            "{span} {frames}"
        );
        let src = Box::new(LoopedReplay::new(
            seq,
            false,
            3,
            LoopPacing::Recording { speed: 1000.0 },
        ));
        let mut got: Vec<(bool, TimestampNs)> = Vec::new();
        src.run(&|| false, &mut |ev| {
            got.push((matches!(ev, Event::Frame(_)), ev.t_ns()));
            true
        });
        let fr: Vec<TimestampNs> = got.iter().filter(|e| e.0).map(|e| e.1).collect();
        assert_eq!(fr.len(), 3 * frames);
        assert_eq!(got.len() - fr.len(), 3 * imu);
        assert_eq!(fr[frames] - fr[0], span);
        assert_eq!(fr[2 * frames + 1] - fr[1], 2 * span);
        assert!(fr.windows(2).all(|w| w[1] > w[0]), "frames not increasing");
        let im: Vec<TimestampNs> = got.iter().filter(|e| !e.0).map(|e| e.1).collect();
        assert!(im.windows(2).all(|w| w[1] > w[0]), "IMU not increasing");
    }
}
