//! MAVLink 2 message signing (<https://mavlink.io/en/guide/message_signing.html>): our
//! outgoing frames signed with the shared key, incoming ones checked and, when signing is
//! required, unsigned and replayed ones rejected.
//!
//! Our own layer on the crate's raw frames rather than its `mav2-message-signing` feature:
//! the feature keeps its timestamp in memory only (a restart on a companion computer without
//! a real-time clock could reuse old timestamps, which the autopilot then rejects as
//! replays, or worse, lets an attacker replay), and it reports only accept/reject, while we
//! count unsigned, replayed and badly signed frames apart.
//!
//! - signature: the first 48 bits of SHA-256(key, frame up to and including the timestamp);
//! - timestamp: 10 us units since 2015-01-01 00:00 UTC, strictly increasing per link. Ours is
//!   the larger of the wall clock and the last one used (or seen from the peer). So that it
//!   stays monotonic across restarts, a reservation ahead of it is kept in
//!   `STATE_DIR/mavlink-signing-timestamp` (written before any timestamp past it is used; a
//!   restart starts from the stored reservation), so a crash never loses the high-water mark;
//! - replay: per stream (link id, system, component) a timestamp must be newer than the last
//!   accepted one; a new stream more than a minute older than our timestamp is refused
//!   ([`Verdict::StaleStream`]).

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use sha2::{Digest, Sha256};

use super::LinkError;
use super::framing::{Frame, SIGNATURE_VALUE_LEN};

/// Seconds from the Unix epoch to the signing epoch, 2015-01-01 00:00:00 UTC.
const EPOCH_2015_S: u64 = 1_420_070_400;
/// Timestamp units per second (10 us).
const UNITS_PER_S: u64 = 100_000;
/// A new stream may start at most this far behind our timestamp (the spec's one minute).
const NEW_STREAM_SLACK: u64 = 60 * UNITS_PER_S;
/// How far ahead of the timestamps in use the stored reservation is kept.
const RESERVE: u64 = 30 * UNITS_PER_S;
/// The state file's name under the state directory.
pub const STATE_FILE: &str = "mavlink-signing-timestamp";

/// A 32-byte secret key.
#[derive(Clone)]
pub struct SigningKey([u8; 32]);

impl std::fmt::Debug for SigningKey {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("SigningKey(..)")
    }
}

impl SigningKey {
    pub fn new(bytes: [u8; 32]) -> SigningKey {
        SigningKey(bytes)
    }

    /// Reads a key file: 32 raw bytes, or 64 hex digits (surrounding whitespace ignored), the
    /// form `mavproxy`'s `signing setup` and PX4's `mav_sign_key` hold it in.
    pub fn from_file(path: &Path) -> Result<SigningKey, LinkError> {
        let bad = |why: String| LinkError::SigningKey {
            path: path.to_path_buf(),
            why,
        };
        let raw = std::fs::read(path).map_err(|e| bad(e.to_string()))?;
        if raw.len() == 32 {
            let mut k = [0u8; 32];
            k.copy_from_slice(&raw);
            return Ok(SigningKey(k));
        }
        let text = std::str::from_utf8(&raw)
            .map_err(|_| bad(format!("{} bytes: neither 32 raw bytes nor hex", raw.len())))?
            .trim();
        if text.len() != 64 || !text.bytes().all(|b| b.is_ascii_hexdigit()) {
            return Err(bad(format!(
                "expected 32 raw bytes or 64 hex digits, found {} characters",
                text.len()
            )));
        }
        let mut k = [0u8; 32];
        for (i, byte) in k.iter_mut().enumerate() {
            *byte =
                u8::from_str_radix(&text[2 * i..2 * i + 2], 16).map_err(|e| bad(e.to_string()))?;
        }
        Ok(SigningKey(k))
    }

    /// The 48-bit signature of `covered` (a frame up to and including its timestamp).
    pub fn sign(&self, covered: &[u8]) -> [u8; SIGNATURE_VALUE_LEN] {
        let mut h = Sha256::new();
        h.update(self.0);
        h.update(covered);
        let d = h.finalize();
        let mut v = [0u8; SIGNATURE_VALUE_LEN];
        v.copy_from_slice(&d[..SIGNATURE_VALUE_LEN]);
        v
    }
}

/// What the check made of an incoming frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Verdict {
    /// Signed with our key and fresh, or unsigned while signing is not required.
    Accept,
    /// Unsigned (or MAVLink 1) while signing is required.
    Unsigned,
    /// A timestamp not newer than its stream's last.
    Replayed,
    /// Correctly signed, but a new stream more than a minute behind our timestamp: refused
    /// as the spec says (it may be a recording), yet evidence of a peer with our key whose
    /// timestamp lags ours (an autopilot without a real-time clock): the link sends to it so
    /// that it catches up (the spec has a receiver raise its timestamp to the newest accepted).
    StaleStream,
    /// The signature does not match our key.
    BadSignature,
}

/// The wall clock in signing units (0 before 2015: a board without a real-time clock).
pub fn wall_clock_units() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .unwrap_or(Duration::ZERO)
        .as_micros()
        .saturating_sub(EPOCH_2015_S as u128 * 1_000_000) as u64
        / 10
}

/// The signing state of one link.
pub struct Signing {
    key: SigningKey,
    link_id: u8,
    required: bool,
    clock: fn() -> u64,
    /// The last timestamp we used or accepted.
    timestamp: u64,
    /// Timestamps up to this one may be used without writing the state file.
    reserved: u64,
    state: PathBuf,
    streams: HashMap<(u8, u8, u8), u64>,
    /// Set once a failed state write was logged, so a full disk warns once.
    write_failed: bool,
}

impl Signing {
    /// Opens the state under `state_dir` (created if missing) and reserves timestamps ahead.
    pub fn open(
        key: SigningKey,
        link_id: u8,
        required: bool,
        state_dir: &Path,
        clock: fn() -> u64,
    ) -> Result<Signing, LinkError> {
        let state = state_dir.join(STATE_FILE);
        let bad = |why: String| LinkError::SigningState {
            path: state.clone(),
            why,
        };
        std::fs::create_dir_all(state_dir).map_err(|e| bad(e.to_string()))?;
        let stored = match std::fs::read_to_string(&state) {
            Ok(s) => s
                .trim()
                .parse::<u64>()
                .map_err(|e| bad(format!("not a timestamp ({e}): {:?}", s.trim())))?,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => 0,
            Err(e) => return Err(bad(e.to_string())),
        };
        let mut s = Signing {
            key,
            link_id,
            required,
            clock,
            timestamp: stored.max(clock()),
            reserved: 0,
            state: state.clone(),
            streams: HashMap::new(),
            write_failed: false,
        };
        s.reserve().map_err(|e| bad(e.to_string()))?;
        Ok(s)
    }

    pub fn key(&self) -> &SigningKey {
        &self.key
    }

    pub fn link_id(&self) -> u8 {
        self.link_id
    }

    /// Writes a reservation [`RESERVE`] past the current timestamp (atomically: a crash leaves
    /// the old or the new value, never a torn one).
    fn reserve(&mut self) -> std::io::Result<()> {
        let want = self.timestamp + RESERVE;
        let tmp = self.state.with_extension("tmp");
        {
            use std::io::Write as _;
            let mut f = std::fs::File::create(&tmp)?;
            writeln!(f, "{want}")?;
            f.sync_all()?;
        }
        std::fs::rename(&tmp, &self.state)?;
        self.reserved = want;
        Ok(())
    }

    /// The timestamp for the next outgoing frame: strictly increasing, never behind the clock.
    pub fn next_timestamp(&mut self) -> u64 {
        self.timestamp = (self.timestamp + 1).max((self.clock)());
        if self.timestamp >= self.reserved {
            match self.reserve() {
                Ok(()) => self.write_failed = false,
                Err(e) if !self.write_failed => {
                    self.write_failed = true;
                    tracing::warn!(
                        "cannot store the MAVLink signing timestamp in {}: {e} (a restart may reuse timestamps)",
                        self.state.display()
                    );
                }
                Err(_) => {}
            }
        }
        self.timestamp
    }

    /// Checks an incoming frame; an accepted signed frame advances its stream and, if newer,
    /// our own timestamp.
    pub fn check(&mut self, frame: &Frame) -> Verdict {
        let Some(sig) = frame.signature() else {
            return if self.required {
                Verdict::Unsigned
            } else {
                Verdict::Accept
            };
        };
        let stream = (
            sig.link_id,
            frame.header.system_id.min(255) as u8,
            frame.header.component_id,
        );
        let stale = match self.streams.get(&stream) {
            Some(&last) if sig.timestamp <= last => return Verdict::Replayed,
            Some(_) => false,
            None => sig.timestamp + NEW_STREAM_SLACK < self.timestamp,
        };
        let (covered, value) = frame.signed_parts();
        if self.key.sign(covered) != value {
            return Verdict::BadSignature;
        }
        if stale {
            return Verdict::StaleStream;
        }
        self.streams.insert(stream, sig.timestamp);
        self.timestamp = self.timestamp.max(sig.timestamp);
        Verdict::Accept
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::link::framing::{Deframer, FrameCounts, Signature, encode};
    use crate::link::messages;
    use mavlink::MavHeader;

    fn frame_of(bytes: &[u8]) -> Frame {
        let mut d = Deframer::default();
        d.push(bytes);
        d.next_frame(&mut FrameCounts::default()).unwrap()
    }

    fn signed(key: &SigningKey, link_id: u8, timestamp: u64, comp: u8) -> Frame {
        let h = MavHeader {
            system_id: 1,
            component_id: comp,
            sequence: 0,
        };
        let sign = |b: &[u8]| key.sign(b);
        frame_of(&encode(
            h,
            &messages::heartbeat(),
            Some((Signature { link_id, timestamp }, &sign)),
        ))
    }

    fn early_clock() -> u64 {
        1_000
    }

    #[test]
    fn key_files_raw_or_hex_and_errors_name_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let raw = dir.path().join("raw.key");
        std::fs::write(&raw, [7u8; 32]).unwrap();
        let hex = dir.path().join("hex.key");
        std::fs::write(&hex, format!("{}\n", "07".repeat(32))).unwrap();
        let a = SigningKey::from_file(&raw).unwrap();
        let b = SigningKey::from_file(&hex).unwrap();
        assert_eq!(a.0, b.0);
        let short = dir.path().join("short.key");
        std::fs::write(&short, "abcd").unwrap();
        let e = SigningKey::from_file(&short).unwrap_err().to_string();
        assert!(
            e.contains("short.key") && e.contains("64 hex digits"),
            "{e}"
        );
        let e = SigningKey::from_file(&dir.path().join("none.key"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("none.key"), "{e}");
    }

    /// Replays, stale streams, wrong keys and unsigned frames (pymavlink's signing is checked
    /// end to end in tests/service.rs).
    #[test]
    fn unsigned_replayed_and_forged_frames_are_rejected() {
        let dir = tempfile::tempdir().unwrap();
        let key = SigningKey::new([1u8; 32]);
        let now = wall_clock_units();
        let mut s = Signing::open(key.clone(), 0, true, dir.path(), wall_clock_units).unwrap();
        assert_eq!(s.check(&signed(&key, 2, now, 1)), Verdict::Accept);
        assert_eq!(s.check(&signed(&key, 2, now, 1)), Verdict::Replayed);
        assert_eq!(s.check(&signed(&key, 2, now - 5, 1)), Verdict::Replayed);
        assert_eq!(s.check(&signed(&key, 2, now + 1, 1)), Verdict::Accept);
        // Another stream (component) starts on its own; one from two minutes ago does not.
        assert_eq!(s.check(&signed(&key, 2, now - 10, 2)), Verdict::Accept);
        let old = now - 2 * NEW_STREAM_SLACK;
        assert_eq!(s.check(&signed(&key, 9, old, 1)), Verdict::StaleStream);
        assert_eq!(s.check(&signed(&key, 9, old + 1, 1)), Verdict::StaleStream);
        let other = SigningKey::new([2u8; 32]);
        assert_eq!(
            s.check(&signed(&other, 2, now + 5, 1)),
            Verdict::BadSignature
        );
        // A forged frame did not advance the stream: the genuine next one still passes.
        assert_eq!(s.check(&signed(&key, 2, now + 2, 1)), Verdict::Accept);
        let unsigned = frame_of(&encode(MavHeader::default(), &messages::heartbeat(), None));
        assert_eq!(s.check(&unsigned), Verdict::Unsigned);
        let mut lax = Signing::open(key, 0, false, dir.path(), wall_clock_units).unwrap();
        assert_eq!(lax.check(&unsigned), Verdict::Accept);
    }

    /// A board whose clock restarts near 0: timestamps still increase across restarts,
    /// because the reservation written before use is where the next run starts.
    #[test]
    fn timestamps_increase_across_restarts_without_a_clock() {
        let dir = tempfile::tempdir().unwrap();
        let key = SigningKey::new([3u8; 32]);
        let mut last = 0;
        for _run in 0..3 {
            let mut s = Signing::open(key.clone(), 0, true, dir.path(), early_clock).unwrap();
            for _ in 0..(RESERVE + 10) {
                let t = s.next_timestamp();
                assert!(t > last, "{t} after {last}");
                last = t;
            }
            // Dropped without any shutdown step, as a crash would.
        }
        let stored: u64 = std::fs::read_to_string(dir.path().join(STATE_FILE))
            .unwrap()
            .trim()
            .parse()
            .unwrap();
        assert!(stored > last);
        std::fs::write(dir.path().join(STATE_FILE), "yesterday").unwrap();
        let e = Signing::open(key, 0, true, dir.path(), early_clock)
            .err()
            .unwrap()
            .to_string();
        assert!(e.contains(STATE_FILE), "{e}");
    }
}
