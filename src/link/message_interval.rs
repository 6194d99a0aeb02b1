//! Asking the autopilot to stream a message at a rate: `MAV_CMD_SET_MESSAGE_INTERVAL`, resent
//! until a COMMAND_ACK comes back.
//!
//! PX4 streams HIGHRES_IMU on an onboard link at a low default rate (or not at all), so the
//! MAVLink IMU source asks for its rate at start. UDP loses datagrams and PX4 may still be
//! booting, so the command is resent every `timeout_s` (the confirmation field counting the
//! retransmissions, as MAVLink's command protocol wants) until acknowledged, at most
//! [`MAX_TRIES`] times. Any final ACK ends it; only ACCEPTED means the rate is set, every other
//! result is logged as a warning (the IMU then keeps whatever rate the autopilot chose).
//!
//! An autopilot that reboots forgets the rates it was asked for (PX4 starts its MAVLink streams
//! from the mode's defaults), and a link that drops for a while loses the stream too; so once
//! accepted, the stream is watched ([`IntervalRequester::stream`]): no new message for
//! [`STALE_S`] restarts the request, as many rounds of [`MAX_TRIES`] as it takes.

use mavlink::dialects::common::{MavCmd, MavResult};

/// Sends before giving up.
pub const MAX_TRIES: u8 = 10;

/// An accepted stream silent this long, s, is asked for again.
pub const STALE_S: f64 = 1.0;

/// Where the request stands.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum IntervalState {
    /// Not acknowledged yet: `tries` sends so far.
    Pending { tries: u8 },
    /// Acknowledged with this result.
    Acked(MavResult),
    /// No ACK after [`MAX_TRIES`] sends.
    GaveUp,
}

/// One SET_MESSAGE_INTERVAL request and its retries. Times are seconds on any monotonic clock.
#[derive(Debug, Clone)]
pub struct IntervalRequester {
    /// The message asked for (HIGHRES_IMU = 105).
    pub message_id: u32,
    /// Interval asked for, us.
    pub interval_us: f32,
    timeout_s: f64,
    state: IntervalState,
    sent_at: Option<f64>,
    /// Once accepted: the stream's message count and when it last grew.
    watched: Option<(u64, f64)>,
    /// Times the request was restarted for a silent stream.
    restarts: u32,
}

impl IntervalRequester {
    /// Asks for `message_id` at `rate_hz`; resends after `timeout_s` without an ACK.
    pub fn new(message_id: u32, rate_hz: f64, timeout_s: f64) -> Self {
        IntervalRequester {
            message_id,
            interval_us: (1e6 / rate_hz).round() as f32,
            timeout_s,
            state: IntervalState::Pending { tries: 0 },
            sent_at: None,
            watched: None,
            restarts: 0,
        }
    }

    /// Times the request was restarted because an accepted stream fell silent.
    pub fn restarts(&self) -> u32 {
        self.restarts
    }

    /// The stream's message count so far (`count`, any counter that grows with each message)
    /// at `now`. Once the request was accepted and the stream has started (an autopilot may
    /// accept before its data flows), a count that stays put for [`STALE_S`] while no request
    /// is pending restarts the request.
    pub fn stream(&mut self, count: u64, now: f64) {
        let Some((seen, at)) = self.watched else {
            if self.state == IntervalState::Acked(MavResult::MAV_RESULT_ACCEPTED) && count > 0 {
                self.watched = Some((count, now));
            }
            return;
        };
        if count != seen {
            self.watched = Some((count, now));
            return;
        }
        let idle = matches!(self.state, IntervalState::Acked(_) | IntervalState::GaveUp);
        if idle && now - at >= STALE_S {
            self.restarts += 1;
            tracing::warn!(
                "message {} stopped for {:.1} s after the autopilot accepted its interval (a \
                 reboot or a lost link): asking again",
                self.message_id,
                now - at
            );
            self.state = IntervalState::Pending { tries: 0 };
            self.sent_at = None;
            self.watched = Some((count, now));
        }
    }

    pub fn state(&self) -> IntervalState {
        self.state
    }

    /// The confirmation number to send with now, when a (re)send is due.
    pub fn poll(&mut self, now: f64) -> Option<u8> {
        let IntervalState::Pending { tries } = self.state else {
            return None;
        };
        if self.sent_at.is_some_and(|t| now - t < self.timeout_s) {
            return None;
        }
        if tries >= MAX_TRIES {
            tracing::warn!(
                "no COMMAND_ACK to MAV_CMD_SET_MESSAGE_INTERVAL (message {}) after {tries} tries: \
                 the autopilot streams it at its own rate, if at all",
                self.message_id
            );
            self.state = IntervalState::GaveUp;
            return None;
        }
        if tries > 0 {
            tracing::info!(
                "no COMMAND_ACK to MAV_CMD_SET_MESSAGE_INTERVAL within {} s: resending",
                self.timeout_s
            );
        }
        Some(tries)
    }

    /// The command went out at `now` (call only when it did: on `udpin` nothing goes out
    /// before the autopilot is heard).
    pub fn sent(&mut self, now: f64) {
        if let IntervalState::Pending { tries } = self.state {
            self.state = IntervalState::Pending {
                tries: tries.saturating_add(1),
            };
            self.sent_at = Some(now);
        }
    }

    /// A COMMAND_ACK; others' commands are ignored. IN_PROGRESS restarts the wait;
    /// TEMPORARILY_REJECTED is retried; every other result is final.
    pub fn ack(&mut self, command: MavCmd, result: MavResult, now: f64) {
        if command != MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL
            || !matches!(self.state, IntervalState::Pending { .. })
        {
            return;
        }
        match result {
            MavResult::MAV_RESULT_IN_PROGRESS => self.sent_at = Some(now),
            MavResult::MAV_RESULT_TEMPORARILY_REJECTED => {
                tracing::info!("SET_MESSAGE_INTERVAL temporarily rejected: will retry");
            }
            MavResult::MAV_RESULT_ACCEPTED => {
                tracing::info!(
                    "autopilot accepted message {} every {} us ({:.0} Hz)",
                    self.message_id,
                    self.interval_us,
                    1e6 / self.interval_us as f64
                );
                self.state = IntervalState::Acked(result);
            }
            other => {
                tracing::warn!(
                    "autopilot refused SET_MESSAGE_INTERVAL for message {}: {other:?}; it streams \
                     at its own rate, if at all",
                    self.message_id
                );
                self.state = IntervalState::Acked(other);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const CMD: MavCmd = MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL;

    #[test]
    fn resends_until_acknowledged() {
        let mut r = IntervalRequester::new(105, 200.0, 1.0);
        assert_eq!(r.interval_us, 5000.0);
        assert_eq!(r.poll(0.0), Some(0));
        // Not sent (no peer yet): due again at once.
        assert_eq!(r.poll(0.1), Some(0));
        r.sent(0.1);
        assert_eq!(r.poll(0.5), None);
        assert_eq!(r.poll(1.2), Some(1));
        r.sent(1.2);
        // Someone else's ACK changes nothing.
        r.ack(
            MavCmd::MAV_CMD_DO_SET_MODE,
            MavResult::MAV_RESULT_ACCEPTED,
            1.3,
        );
        assert_eq!(r.state(), IntervalState::Pending { tries: 2 });
        r.ack(CMD, MavResult::MAV_RESULT_IN_PROGRESS, 2.0);
        assert_eq!(r.poll(2.5), None, "IN_PROGRESS restarts the wait");
        r.ack(CMD, MavResult::MAV_RESULT_ACCEPTED, 2.6);
        assert_eq!(
            r.state(),
            IntervalState::Acked(MavResult::MAV_RESULT_ACCEPTED)
        );
        assert_eq!(r.poll(10.0), None);
    }

    #[test]
    fn a_silent_accepted_stream_is_asked_for_again() {
        let mut r = IntervalRequester::new(105, 200.0, 1.0);
        r.stream(0, 0.0);
        assert_eq!(r.poll(0.0), Some(0));
        r.sent(0.0);
        r.stream(0, 0.5);
        assert_eq!(r.poll(1.1), Some(1), "pending: plain retries, no restart");
        r.sent(1.1);
        r.ack(CMD, MavResult::MAV_RESULT_ACCEPTED, 1.2);
        // Accepted before the data flows: not yet watched.
        r.stream(0, 1.2);
        r.stream(0, 3.0);
        assert_eq!(r.poll(3.0), None);
        assert_eq!(r.restarts(), 0);
        // Streaming: the count grows, nothing is sent.
        for k in 1..20u64 {
            let t = 1.6 + 0.1 * k as f64;
            r.stream(k * 20, t);
            assert_eq!(r.poll(t), None);
        }
        // The autopilot reboots: the count stops at 380.
        r.stream(380, 3.5);
        assert_eq!(r.poll(3.5), None);
        r.stream(380, 4.6);
        assert_eq!(r.restarts(), 1);
        assert_eq!(r.poll(4.6), Some(0), "asked again from try 1");
        r.sent(4.6);
        r.stream(380, 5.7);
        assert_eq!(r.restarts(), 1, "no restart while pending");
        r.ack(CMD, MavResult::MAV_RESULT_ACCEPTED, 5.8);
        r.stream(400, 5.9);
        r.stream(420, 6.0);
        assert_eq!(r.poll(6.0), None);
        assert_eq!(r.restarts(), 1);
        // A stream that never started is not watched (nothing was accepted).
        let mut q = IntervalRequester::new(105, 200.0, 1.0);
        q.stream(0, 0.0);
        q.stream(0, 50.0);
        assert_eq!(q.restarts(), 0);
    }

    #[test]
    fn refusals_are_final_and_silence_gives_up() {
        let mut r = IntervalRequester::new(105, 100.0, 1.0);
        r.poll(0.0);
        r.sent(0.0);
        r.ack(CMD, MavResult::MAV_RESULT_TEMPORARILY_REJECTED, 0.1);
        assert_eq!(r.poll(1.1), Some(1), "temporarily rejected: retried");
        r.sent(1.1);
        r.ack(CMD, MavResult::MAV_RESULT_UNSUPPORTED, 1.2);
        assert_eq!(
            r.state(),
            IntervalState::Acked(MavResult::MAV_RESULT_UNSUPPORTED)
        );
        assert_eq!(r.poll(5.0), None);

        let mut r = IntervalRequester::new(105, 200.0, 1.0);
        let mut sends = 0;
        for k in 0..30 {
            if let Some(c) = r.poll(k as f64) {
                assert_eq!(c, sends);
                sends += 1;
                r.sent(k as f64);
            }
        }
        assert_eq!(sends, MAX_TRIES);
        assert_eq!(r.state(), IntervalState::GaveUp);
    }
}
