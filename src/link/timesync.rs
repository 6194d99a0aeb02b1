//! TIMESYNC: the offset between our clock and the autopilot's.
//!
//! Protocol (MAVLink's, as PX4 implements it): a request has `tc1 = 0` and `ts1` = the sender's
//! clock in ns; the answer echoes `ts1` and puts the responder's clock in `tc1`. From the answer
//! to our own request sent at `ts1` and received at `now`: round trip `now - ts1`, offset
//! `tc1 - (ts1 + now) / 2` (their clock minus ours, assuming a symmetric path).
//!
//! The estimate is a running average of the samples with the shortest round trips, so one slow
//! packet does not move it: a sample whose round trip exceeds 2x the best recent one (and
//! 10 ms) is ignored.
//!
//! A clock jump on the autopilot (a reboot restarts PX4's boot clock) would take the average
//! dozens of samples to follow, stamping IMU samples seconds off meanwhile. So, as PX4's own
//! synchroniser does (src/lib/timesync/Timesync.cpp: samples more than 100 ms off the estimate
//! are not averaged; a run of them resets the filter), a fast-round-trip sample more than
//! [`JUMP_NS`] off the estimate is set aside, and [`JUMP_SAMPLES`] such samples in a row that
//! agree with each other (within [`JUMP_AGREE_NS`]) restart the estimate from them. A loaded
//! machine delays single answers by 100 ms and more, in both directions: those neither move the
//! estimate nor, not agreeing, restart it; the offset stays in use meanwhile (a reboot's jump
//! maps HIGHRES_IMU samples far from now, and those are skipped as `bad_time` until the restart).

/// What one TIMESYNC message is, from our side.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TimesyncKind {
    /// A request from the peer: answer it.
    Request { ts1: i64 },
    /// An answer to one of our requests.
    Response { tc1: i64, ts1: i64 },
}

/// Classifies a TIMESYNC by its fields.
pub fn classify(tc1: i64, ts1: i64) -> TimesyncKind {
    if tc1 == 0 {
        TimesyncKind::Request { ts1 }
    } else {
        TimesyncKind::Response { tc1, ts1 }
    }
}

/// Filtered offset to the autopilot's clock.
#[derive(Debug, Clone, Default)]
pub struct TimeSync {
    /// Our requests still unanswered (their `ts1`), newest last; a few are kept.
    pending: Vec<i64>,
    offset_ns: Option<f64>,
    best_rtt_ns: Option<i64>,
    samples: u64,
    rejected: u64,
    /// Consecutive samples off the estimate by more than [`JUMP_NS`], and their mean.
    suspect: u32,
    suspect_mean: f64,
    jumps: u64,
}

/// Samples averaged (exponential weight 1/N) once there are that many.
const WINDOW: f64 = 10.0;

/// A sample this far from the estimate, ns, is a suspected clock jump (PX4's threshold).
pub const JUMP_NS: f64 = 100e6;

/// Consecutive suspect samples that restart the estimate.
pub const JUMP_SAMPLES: u32 = 3;

/// How close suspect samples must be to their run's mean to count as one jump, ns.
pub const JUMP_AGREE_NS: f64 = 20e6;

impl TimeSync {
    pub fn new() -> Self {
        Self::default()
    }

    /// Remembers a request we sent at `ts1` (our clock, ns).
    pub fn sent(&mut self, ts1: i64) {
        self.pending.push(ts1);
        if self.pending.len() > 8 {
            self.pending.remove(0);
        }
    }

    /// Takes an answer `(tc1, ts1)` received at `now_ns`; returns the round trip (ns) when it
    /// answers one of ours (answers to other nodes' requests are ignored).
    pub fn response(&mut self, tc1: i64, ts1: i64, now_ns: i64) -> Option<i64> {
        let k = self.pending.iter().position(|&t| t == ts1)?;
        self.pending.remove(k);
        let rtt = now_ns - ts1;
        if rtt < 0 {
            return None;
        }
        let best = self.best_rtt_ns.map_or(rtt, |b| b.min(rtt));
        // The best round trip ages slowly so a network that got slower is accepted again.
        self.best_rtt_ns = Some(best + (rtt - best) / 20);
        if rtt > (2 * best).max(10_000_000) {
            self.rejected += 1;
            return Some(rtt);
        }
        let sample = tc1 as f64 - (ts1 as f64 + now_ns as f64) * 0.5;
        if self.offset_ns.is_some_and(|o| (sample - o).abs() > JUMP_NS) {
            if self.suspect > 0 && (sample - self.suspect_mean).abs() > JUMP_AGREE_NS {
                self.suspect = 0;
                self.suspect_mean = 0.0;
            }
            self.suspect += 1;
            self.suspect_mean += (sample - self.suspect_mean) / self.suspect as f64;
            if self.suspect < JUMP_SAMPLES {
                return Some(rtt);
            }
            tracing::warn!(
                "the autopilot's clock jumped by {:.3} s (a reboot?): TIMESYNC restarts its estimate",
                (self.suspect_mean - self.offset_ns.unwrap_or(0.0)) * 1e-9
            );
            self.jumps += 1;
            self.offset_ns = None;
            self.samples = 0;
            self.best_rtt_ns = Some(rtt);
        }
        self.suspect = 0;
        self.suspect_mean = 0.0;
        self.samples += 1;
        let w = 1.0 / (self.samples as f64).min(WINDOW);
        self.offset_ns = Some(match self.offset_ns {
            Some(o) => o + w * (sample - o),
            None => sample,
        });
        Some(rtt)
    }

    /// Their clock minus ours, ns, once an answer came.
    pub fn offset_ns(&self) -> Option<i64> {
        self.offset_ns.map(|o| o.round() as i64)
    }

    /// Whether a suspected jump waits for its confirming samples: until then the IMU maps far
    /// from now and is skipped, so the requester asks faster.
    pub fn confirming_jump(&self) -> bool {
        self.suspect > 0
    }

    /// Clock jumps seen (the estimate restarted).
    pub fn jumps(&self) -> u64 {
        self.jumps
    }

    /// Answers used and answers rejected for their round trip.
    pub fn counts(&self) -> (u64, u64) {
        (self.samples, self.rejected)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn requests_and_responses_are_told_apart() {
        assert_eq!(classify(0, 5), TimesyncKind::Request { ts1: 5 });
        assert_eq!(classify(7, 5), TimesyncKind::Response { tc1: 7, ts1: 5 });
    }

    #[test]
    fn offset_from_symmetric_round_trips_ignoring_slow_ones() {
        let offset = 123_456_789_000i64;
        let mut ts = TimeSync::new();
        assert_eq!(ts.response(1, 1, 2), None, "not ours");
        for k in 0..20i64 {
            let sent = 1_000_000_000 * k;
            let rtt = if k == 7 { 80_000_000 } else { 2_000_000 };
            ts.sent(sent);
            let tc1 = if k == 7 {
                sent + 1_000_000 + offset
            } else {
                sent + rtt / 2 + offset
            };
            assert_eq!(ts.response(tc1, sent, sent + rtt), Some(rtt));
            // A slow answer with an asymmetric path would bias the offset by 30 ms.
            if k == 7 {
                assert_eq!(ts.counts().1, 1);
            }
        }
        assert_eq!(ts.offset_ns(), Some(offset));
        assert_eq!(ts.counts(), (19, 1));
    }

    #[test]
    fn a_clock_jump_restarts_the_estimate_and_load_does_not() {
        let mut ts = TimeSync::new();
        let answer = |ts: &mut TimeSync, k: i64, offset: i64| {
            let sent = 1_000_000_000 * k;
            ts.sent(sent);
            ts.response(sent + 1_000_000 + offset, sent, sent + 2_000_000);
        };
        for k in 0..15 {
            answer(&mut ts, k, 50_000_000_000);
        }
        assert_eq!(ts.offset_ns(), Some(50_000_000_000));
        // Reboot: the autopilot's clock restarts near zero.
        let after = -14_000_000_000;
        assert!(!ts.confirming_jump());
        answer(&mut ts, 15, after);
        assert_eq!(
            ts.offset_ns(),
            Some(50_000_000_000),
            "one sample: set aside"
        );
        assert!(ts.confirming_jump(), "the requester asks faster now");
        answer(&mut ts, 16, after + 5_000_000);
        assert_eq!(ts.offset_ns(), Some(50_000_000_000));
        answer(&mut ts, 17, after);
        assert_eq!(ts.offset_ns(), Some(after));
        assert_eq!(ts.jumps(), 1);
        assert!(!ts.confirming_jump());
        // A lone sample off by less than the threshold is averaged in as before.
        answer(&mut ts, 18, after + 50_000_000);
        assert_eq!(ts.offset_ns(), Some(after + 50_000_000 / 2));
        assert_eq!(ts.jumps(), 1);
        // Delayed answers far off in both directions (a loaded machine) do not agree: no jump.
        let settled = ts.offset_ns().unwrap();
        for (k, d) in [(19, 150), (20, -200), (21, 400), (22, -150), (23, 250)] {
            answer(&mut ts, k, settled + d * 1_000_000);
        }
        assert_eq!(ts.jumps(), 1);
        assert_eq!(ts.offset_ns(), Some(settled));
    }
}
