//! MAVLink frames off the wire and onto it, with every byte accounted for.
//!
//! Our own framing rather than the mavlink crate's reader because the link must count what it
//! throws away (garbage between frames, candidates with a bad checksum or unknown flags) and
//! must see a frame's signature before it is decoded; the crate skips bad bytes silently.
//! Frames are checked with the crate's CRC (`calculate_crc` and the common dialect's CRC_EXTRA)
//! and decoded with its `MavMessage::parse`; a message id outside the common dialect has no
//! CRC_EXTRA, so its frame fails the checksum and counts as a bad frame.
//!
//! Layout (<https://mavlink.io/en/guide/serialization.html>): MAVLink 2 is `0xFD len incompat
//! compat seq sysid compid msgid[3] payload crc[2] [link_id timestamp[6] signature[6]]`, the
//! signature present when `incompat & 0x01`; MAVLink 1 is `0xFE len seq sysid compid msgid
//! payload crc[2]`.

use mavlink::dialects::common::MavMessage;
use mavlink::{MAVLinkV2MessageRaw, MavHeader, MavlinkVersion, Message, calculate_crc};

const STX_V2: u8 = 0xFD;
const STX_V1: u8 = 0xFE;
/// `incompat_flags` bit: the frame carries a signature.
pub const IFLAG_SIGNED: u8 = 0x01;
/// Bytes from the start marker to the payload in MAVLink 2 and 1.
const HEADER_V2: usize = 10;
const HEADER_V1: usize = 6;
/// The signature trailer: link id, 48-bit timestamp, 48-bit signature.
pub const SIGNATURE_LEN: usize = 13;
/// The signature value: the last 6 bytes of a signed frame.
pub const SIGNATURE_VALUE_LEN: usize = 6;

/// What the decoder threw away.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct FrameCounts {
    /// Bytes that were not part of a valid frame (noise, truncated or corrupted frames).
    pub garbage_bytes: u64,
    /// Frame candidates rejected: bad checksum (which includes ids outside the common
    /// dialect), unknown incompatibility flags, or a payload that does not decode.
    pub bad_frames: u64,
}

/// A frame whose checksum is valid.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Frame {
    pub version: MavlinkVersion,
    pub header: MavHeader,
    pub msg_id: u32,
    /// The whole frame, signature included.
    pub bytes: Vec<u8>,
}

/// A signed frame's trailer.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Signature {
    pub link_id: u8,
    /// 10 us units since 2015-01-01 00:00 UTC.
    pub timestamp: u64,
}

impl Frame {
    fn header_len(&self) -> usize {
        match self.version {
            MavlinkVersion::V2 => HEADER_V2,
            MavlinkVersion::V1 => HEADER_V1,
        }
    }

    pub fn payload(&self) -> &[u8] {
        let h = self.header_len();
        &self.bytes[h..h + self.bytes[1] as usize]
    }

    /// The trailer of a signed MAVLink 2 frame.
    pub fn signature(&self) -> Option<Signature> {
        if self.version != MavlinkVersion::V2 || self.bytes[2] & IFLAG_SIGNED == 0 {
            return None;
        }
        let s = &self.bytes[self.bytes.len() - SIGNATURE_LEN..];
        let mut ts = [0u8; 8];
        ts[..6].copy_from_slice(&s[1..7]);
        Some(Signature {
            link_id: s[0],
            timestamp: u64::from_le_bytes(ts),
        })
    }

    /// The bytes a signature covers (everything but the signature value) and the value.
    pub fn signed_parts(&self) -> (&[u8], &[u8]) {
        self.bytes.split_at(self.bytes.len() - SIGNATURE_VALUE_LEN)
    }

    /// The message, or None when the payload does not decode (an enum value out of range).
    pub fn decode(&self) -> Option<MavMessage> {
        MavMessage::parse(self.version, self.msg_id, self.payload()).ok()
    }
}

/// Splits a byte stream (serial) or a sequence of datagrams (UDP) into checked frames.
#[derive(Debug, Default)]
pub struct Deframer {
    buf: Vec<u8>,
}

impl Deframer {
    pub fn push(&mut self, bytes: &[u8]) {
        self.buf.extend_from_slice(bytes);
    }

    /// The end of a datagram: a frame never spans two, so what is left is garbage.
    pub fn end_datagram(&mut self, counts: &mut FrameCounts) {
        counts.garbage_bytes += self.buf.len() as u64;
        self.buf.clear();
    }

    /// The next valid frame, or None until more bytes arrive. A rejected candidate is retried
    /// from its second byte, so a start marker inside noise cannot hide the frame after it.
    pub fn next_frame(&mut self, counts: &mut FrameCounts) -> Option<Frame> {
        loop {
            let Some(start) = self.buf.iter().position(|&b| b == STX_V2 || b == STX_V1) else {
                counts.garbage_bytes += self.buf.len() as u64;
                self.buf.clear();
                return None;
            };
            counts.garbage_bytes += start as u64;
            self.buf.drain(..start);
            match self.candidate() {
                Candidate::NeedMore => return None,
                Candidate::Bad => {
                    counts.bad_frames += 1;
                    counts.garbage_bytes += 1;
                    self.buf.drain(..1);
                }
                Candidate::Frame(f) => {
                    self.buf.drain(..f.bytes.len());
                    return Some(f);
                }
            }
        }
    }

    /// The frame starting at `buf[0]` (a start marker).
    fn candidate(&self) -> Candidate {
        let b = &self.buf;
        let v2 = b[0] == STX_V2;
        let header = if v2 { HEADER_V2 } else { HEADER_V1 };
        if b.len() < header {
            return Candidate::NeedMore;
        }
        let len = b[1] as usize;
        let signed = v2 && b[2] & IFLAG_SIGNED != 0;
        if v2 && b[2] & !IFLAG_SIGNED != 0 {
            return Candidate::Bad;
        }
        let total = header + len + 2 + if signed { SIGNATURE_LEN } else { 0 };
        if b.len() < total {
            return Candidate::NeedMore;
        }
        let (msg_id, header_fields) = if v2 {
            (
                u32::from_le_bytes([b[7], b[8], b[9], 0]),
                (b[4], b[5], b[6]),
            )
        } else {
            (b[5] as u32, (b[2], b[3], b[4]))
        };
        let crc = calculate_crc(&b[1..header + len], MavMessage::extra_crc(msg_id));
        if crc.to_le_bytes() != [b[header + len], b[header + len + 1]] {
            return Candidate::Bad;
        }
        let (sequence, system_id, component_id) = header_fields;
        Candidate::Frame(Frame {
            version: if v2 {
                MavlinkVersion::V2
            } else {
                MavlinkVersion::V1
            },
            header: MavHeader {
                system_id: system_id as u32,
                component_id,
                sequence,
            },
            msg_id,
            bytes: b[..total].to_vec(),
        })
    }
}

enum Candidate {
    NeedMore,
    Bad,
    Frame(Frame),
}

/// Computes a signature value from the bytes it covers.
pub type Sign<'a> = &'a dyn Fn(&[u8]) -> [u8; SIGNATURE_VALUE_LEN];

/// `msg` as a MAVLink 2 frame from `header`; with `signature`, the frame is marked signed, its
/// checksum covers that flag, and the trailer is filled by `sign` (given the bytes the
/// signature covers).
pub fn encode(
    header: MavHeader,
    msg: &MavMessage,
    signature: Option<(Signature, Sign<'_>)>,
) -> Vec<u8> {
    let mut raw = MAVLinkV2MessageRaw::new();
    if signature.is_some() {
        *raw.incompatibility_flags_mut() = IFLAG_SIGNED;
    }
    raw.serialize_message(header, msg);
    let mut bytes = raw.raw_bytes().to_vec();
    if let Some((s, sign)) = signature {
        let n = bytes.len();
        bytes[n - SIGNATURE_LEN] = s.link_id;
        bytes[n - SIGNATURE_LEN + 1..n - SIGNATURE_VALUE_LEN]
            .copy_from_slice(&s.timestamp.to_le_bytes()[..6]);
        let value = sign(&bytes[..n - SIGNATURE_VALUE_LEN]);
        bytes[n - SIGNATURE_VALUE_LEN..].copy_from_slice(&value);
    }
    bytes
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::link::messages;

    fn header(sys: u32, comp: u8) -> MavHeader {
        MavHeader {
            system_id: sys,
            component_id: comp,
            sequence: 7,
        }
    }

    #[test]
    fn round_trip_and_counted_garbage() {
        let hb = encode(header(1, 1), &messages::heartbeat(), None);
        let mut d = Deframer::default();
        let mut c = FrameCounts::default();
        let noise = [0x13u8, 0x37, 0xFD, 0x09, 0xFF, 0x00];
        d.push(&noise);
        d.push(&hb);
        let f = d.next_frame(&mut c).expect("the heartbeat after the noise");
        assert_eq!(f.header, header(1, 1));
        assert!(matches!(f.decode(), Some(MavMessage::HEARTBEAT(_))));
        assert_eq!(f.signature(), None);
        // The noise: 2 bytes before a start marker, then a candidate with unknown flags (0xFF)
        // retried byte by byte.
        assert_eq!(c.garbage_bytes, noise.len() as u64);
        assert!(c.bad_frames >= 1);
        assert!(d.next_frame(&mut c).is_none());
    }

    #[test]
    fn corrupted_and_truncated_frames_are_rejected() {
        let mut hb = encode(header(1, 1), &messages::heartbeat(), None);
        let n = hb.len();
        hb[n - 1] ^= 0xFF;
        let good = encode(header(2, 3), &messages::heartbeat(), None);
        let mut d = Deframer::default();
        let mut c = FrameCounts::default();
        d.push(&hb);
        d.push(&good);
        let f = d.next_frame(&mut c).expect("the good frame");
        assert_eq!(f.header.system_id, 2);
        assert_eq!(c.garbage_bytes, n as u64);
        assert_eq!(c.bad_frames, 1);
        // A truncated frame at the end of a datagram is garbage too.
        d.push(&good[..good.len() - 3]);
        assert!(d.next_frame(&mut c).is_none());
        d.end_datagram(&mut c);
        assert_eq!(c.garbage_bytes, (n + good.len() - 3) as u64);
    }

    #[test]
    fn a_stream_split_anywhere_gives_the_same_frames() {
        let frames: Vec<Vec<u8>> = (0..5)
            .map(|i| encode(header(1, i), &messages::heartbeat(), None))
            .collect();
        let all: Vec<u8> = frames.concat();
        for chunk in [1, 3, 7, 64] {
            let mut d = Deframer::default();
            let mut c = FrameCounts::default();
            let mut got = Vec::new();
            for piece in all.chunks(chunk) {
                d.push(piece);
                while let Some(f) = d.next_frame(&mut c) {
                    got.push(f.header.component_id);
                }
            }
            assert_eq!(got, vec![0, 1, 2, 3, 4], "chunks of {chunk}");
            assert_eq!(c, FrameCounts::default());
        }
    }

    #[test]
    fn signed_frames_carry_their_trailer() {
        let s = Signature {
            link_id: 3,
            timestamp: 0x0000_1234_5678_9abc,
        };
        let sign = |b: &[u8]| {
            let mut v = [0u8; SIGNATURE_VALUE_LEN];
            v[0] = b.len() as u8;
            v
        };
        let bytes = encode(header(1, 197), &messages::heartbeat(), Some((s, &sign)));
        let mut d = Deframer::default();
        let mut c = FrameCounts::default();
        d.push(&bytes);
        let f = d.next_frame(&mut c).expect("a signed frame");
        assert_eq!(f.signature(), Some(s));
        let (covered, value) = f.signed_parts();
        assert_eq!(value[0] as usize, covered.len());
        assert_eq!(covered.len(), bytes.len() - SIGNATURE_VALUE_LEN);
        assert!(matches!(f.decode(), Some(MavMessage::HEARTBEAT(_))));
    }
}
