//! [`Link`]: an open MAVLink 2 connection that sends with our own header (signed when
//! configured), listens only to its autopilot, and whose receive survives anything the wire
//! brings, counting what it throws away.
//!
//! Our own sockets and framing ([`super::framing`]) rather than the mavlink crate's
//! connections: its `udpin` answers whoever sent last (one stray datagram or a ground station
//! redirected our stream) and its reader skips garbage without telling. Here:
//! - who is listened to is [`super::peer::PeerLock`]'s decision (the autopilot by its ids);
//! - signing, when configured, is [`super::signing::Signing`]'s;
//! - reads time out after [`RECV_TIMEOUT`] so receiving threads can notice a stop request.

use std::collections::VecDeque;
use std::io::{self, Read as _, Write as _};
use std::net::{SocketAddr, ToSocketAddrs, UdpSocket};
use std::path::PathBuf;
use std::sync::Mutex;
use std::sync::atomic::{AtomicU8, Ordering};
use std::time::Duration;

use mavlink::MavHeader;
use mavlink::dialects::common::MavMessage;
use serialport::TTYPort;

use super::LinkError;
use super::framing::{Deframer, Frame, FrameCounts, Signature, encode};
use super::peer::{Admit, PeerLock};
use super::signing::{Signing, SigningKey, Verdict, wall_clock_units};

/// How long one receive waits before returning `Ok(None)`.
pub const RECV_TIMEOUT: Duration = Duration::from_millis(100);

/// A parsed link address.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum LinkUrl {
    /// Listen on HOST:PORT; answers go to the autopilot's address (PX4 SITL's onboard port).
    UdpIn(String),
    /// Send to HOST:PORT from an ephemeral port.
    UdpOut(String),
    /// A serial device at a baud rate (a telemetry port of the flight controller).
    Serial { device: String, baud: u32 },
}

impl LinkUrl {
    /// Parses `udpin:HOST:PORT`, `udpout:HOST:PORT` or `serial:DEVICE:BAUD`.
    pub fn parse(url: &str) -> Result<LinkUrl, LinkError> {
        let bad = |why: String| LinkError::Url {
            url: url.to_string(),
            why,
        };
        let (scheme, rest) = url
            .split_once(':')
            .ok_or_else(|| bad("no scheme (udpin:, udpout: or serial:)".into()))?;
        let host_port = |rest: &str| -> Result<String, LinkError> {
            let (host, port) = rest
                .rsplit_once(':')
                .ok_or_else(|| bad(format!("`{rest}` has no `:PORT`")))?;
            if host.is_empty() {
                return Err(bad("the host is empty (e.g. 0.0.0.0 or 127.0.0.1)".into()));
            }
            if port.parse::<u16>().is_err() {
                return Err(bad(format!("the port `{port}` is not a number 0-65535")));
            }
            Ok(rest.to_string())
        };
        match scheme {
            "udpin" => Ok(LinkUrl::UdpIn(host_port(rest)?)),
            "udpout" => Ok(LinkUrl::UdpOut(host_port(rest)?)),
            "serial" => {
                let (device, baud) = rest
                    .rsplit_once(':')
                    .ok_or_else(|| bad(format!("`{rest}` has no `:BAUD`")))?;
                if device.is_empty() {
                    return Err(bad("the device is empty (e.g. /dev/ttyS1)".into()));
                }
                match baud.parse::<u32>() {
                    Ok(b) if b > 0 => Ok(LinkUrl::Serial {
                        device: device.to_string(),
                        baud: b,
                    }),
                    _ => Err(bad(format!(
                        "the baud rate `{baud}` is not a positive number (e.g. 921600)"
                    ))),
                }
            }
            other => Err(bad(format!(
                "unknown scheme `{other}` (udpin, udpout or serial)"
            ))),
        }
    }
}

/// Counters of what the link saw.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct LinkCounters {
    /// Messages from the autopilot passed on.
    pub received: u64,
    /// Bytes outside any valid frame, and rejected frame candidates (see [`FrameCounts`]).
    pub garbage_bytes: u64,
    pub bad_frames: u64,
    /// Valid messages from senders other than the autopilot, once it is known.
    pub foreign: u64,
    /// Valid messages before any autopilot was heard (ground stations, other companions).
    pub before_lock: u64,
    /// With signing required: unsigned (or MAVLink 1) frames refused.
    pub unsigned_rejected: u64,
    /// With signing: frames whose timestamp was not newer than their stream's (replays), or
    /// that start a stream more than a minute behind our timestamp.
    pub replayed_rejected: u64,
    /// With signing: frames whose signature does not match our key.
    pub bad_signature: u64,
    /// Socket or serial errors other than a read timeout.
    pub socket_errors: u64,
}

/// `[mavlink] signing_*`: the key and where the timestamp is kept.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SigningOptions {
    pub key_file: PathBuf,
    pub link_id: u8,
    /// Refuse unsigned frames (and MAVLink 1, which cannot be signed).
    pub required: bool,
    pub state_dir: PathBuf,
}

/// Who we are on the link and whom we listen to.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct LinkOptions {
    pub system_id: u8,
    pub component_id: u8,
    /// The autopilot's (system, component); None: the first autopilot HEARTBEAT's.
    pub autopilot: Option<(u8, u8)>,
    pub signing: Option<SigningOptions>,
}

enum Transport {
    /// Bound; sends go to the locked autopilot's address.
    UdpIn(UdpSocket),
    /// Unbound ephemeral port; sends go to the fixed address.
    UdpOut(UdpSocket),
    Serial {
        read: Mutex<TTYPort>,
        write: Mutex<TTYPort>,
    },
}

/// The receive side: bytes not yet framed and messages not yet handed out.
struct Rx {
    deframer: Deframer,
    buf: Vec<u8>,
    pending: VecDeque<(MavHeader, MavMessage)>,
}

/// An open link with our identity.
pub struct Link {
    url: String,
    transport: Transport,
    system_id: u8,
    component_id: u8,
    sequence: AtomicU8,
    peer: Mutex<PeerLock>,
    /// Held across a signed send, so frames leave in timestamp order.
    signing: Option<Mutex<Signing>>,
    rx: Mutex<Rx>,
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}

impl Link {
    /// Opens `url` as MAVLink 2 without signing, sending as `system_id`/`component_id` and
    /// listening to the first autopilot heard.
    pub fn open(url: &str, system_id: u8, component_id: u8) -> Result<Link, LinkError> {
        Link::open_with(
            url,
            &LinkOptions {
                system_id,
                component_id,
                autopilot: None,
                signing: None,
            },
        )
    }

    /// Opens `url` with `o`: the socket or port, then the signing key and state.
    pub fn open_with(url: &str, o: &LinkOptions) -> Result<Link, LinkError> {
        let parsed = LinkUrl::parse(url)?;
        let open_err = |err: io::Error| LinkError::Open {
            url: url.to_string(),
            err,
        };
        let (transport, peer) = match parsed {
            LinkUrl::UdpIn(a) => {
                let s = UdpSocket::bind(&a).map_err(open_err)?;
                s.set_read_timeout(Some(RECV_TIMEOUT)).map_err(open_err)?;
                (Transport::UdpIn(s), PeerLock::new(o.autopilot))
            }
            LinkUrl::UdpOut(a) => {
                let to = a
                    .to_socket_addrs()
                    .map_err(open_err)?
                    .next()
                    .ok_or_else(|| open_err(io::Error::other("the host has no address")))?;
                let any: SocketAddr = if to.is_ipv4() {
                    ([0, 0, 0, 0], 0).into()
                } else {
                    (std::net::Ipv6Addr::UNSPECIFIED, 0).into()
                };
                let s = UdpSocket::bind(any).map_err(open_err)?;
                s.set_read_timeout(Some(RECV_TIMEOUT)).map_err(open_err)?;
                (Transport::UdpOut(s), PeerLock::with_addr(o.autopilot, to))
            }
            LinkUrl::Serial { device, baud } => {
                let read = serialport::new(&device, baud)
                    .timeout(RECV_TIMEOUT)
                    .open_native()
                    .map_err(|e| open_err(e.into()))?;
                let write = read.try_clone_native().map_err(|e| open_err(e.into()))?;
                let t = Transport::Serial {
                    read: Mutex::new(read),
                    write: Mutex::new(write),
                };
                (t, PeerLock::new(o.autopilot))
            }
        };
        let signing = match &o.signing {
            None => None,
            Some(s) => Some(Mutex::new(Signing::open(
                SigningKey::from_file(&s.key_file)?,
                s.link_id,
                s.required,
                &s.state_dir,
                wall_clock_units,
            )?)),
        };
        Ok(Link {
            url: url.to_string(),
            transport,
            system_id: o.system_id,
            component_id: o.component_id,
            sequence: AtomicU8::new(0),
            peer: Mutex::new(peer),
            signing,
            rx: Mutex::new(Rx {
                deframer: Deframer::default(),
                buf: vec![0u8; 65536],
                pending: VecDeque::new(),
            }),
        })
    }

    pub fn url(&self) -> &str {
        &self.url
    }

    /// The autopilot's (system, component) once known.
    pub fn autopilot(&self) -> Option<(u8, u8)> {
        lock(&self.peer).ids()
    }

    /// Sends with our header; `Ok(false)` when nothing went out because the autopilot's
    /// address is not known yet (`udpin` before its first frame).
    pub fn send(&self, msg: &MavMessage) -> Result<bool, LinkError> {
        let to = match &self.transport {
            Transport::Serial { .. } => None,
            _ => match lock(&self.peer).addr() {
                Some(a) => Some(a),
                None => return Ok(false),
            },
        };
        let header = MavHeader {
            system_id: self.system_id as u32,
            component_id: self.component_id,
            sequence: self.sequence.fetch_add(1, Ordering::Relaxed),
        };
        let mut signing = self.signing.as_ref().map(lock);
        let bytes = match signing.as_deref_mut() {
            None => encode(header, msg, None),
            Some(s) => {
                let sig = Signature {
                    link_id: s.link_id(),
                    timestamp: s.next_timestamp(),
                };
                let key = s.key();
                encode(header, msg, Some((sig, &|b: &[u8]| key.sign(b))))
            }
        };
        let r = match (&self.transport, to) {
            (Transport::UdpIn(s) | Transport::UdpOut(s), Some(to)) => {
                s.send_to(&bytes, to).map(|_| ())
            }
            (Transport::Serial { write, .. }, _) => lock(write).write_all(&bytes),
            (_, None) => Ok(()),
        };
        drop(signing);
        r.map(|()| true).map_err(|e| LinkError::Send {
            url: self.url.clone(),
            what: super::messages::name(msg),
            msg: e.to_string(),
        })
    }

    /// Receives one message from the autopilot: None when nothing valid came within
    /// [`RECV_TIMEOUT`], or what came was not for us (garbage, another sender, a frame that
    /// fails signing): counted in `counters`, never fatal.
    pub fn recv(&self, counters: &mut LinkCounters) -> Option<(MavHeader, MavMessage)> {
        let mut guard = lock(&self.rx);
        let rx = &mut *guard;
        if let Some(m) = rx.pending.pop_front() {
            return Some(m);
        }
        let (n, from, datagram) = match self.read(&mut rx.buf) {
            Ok(r) => r,
            Err(e)
                if matches!(
                    e.kind(),
                    io::ErrorKind::WouldBlock
                        | io::ErrorKind::TimedOut
                        | io::ErrorKind::Interrupted
                ) =>
            {
                return None;
            }
            Err(e) => {
                counters.socket_errors += 1;
                tracing::debug!("{}: receive failed: {e}", self.url);
                // An error that is not a timeout: do not spin on it.
                std::thread::sleep(Duration::from_millis(10));
                return None;
            }
        };
        rx.deframer.push(&rx.buf[..n]);
        let mut fc = FrameCounts::default();
        while let Some(frame) = rx.deframer.next_frame(&mut fc) {
            if let Some(m) = self.take(&frame, from, counters, &mut fc) {
                rx.pending.push_back(m);
            }
        }
        if datagram {
            rx.deframer.end_datagram(&mut fc);
        }
        counters.garbage_bytes += fc.garbage_bytes;
        counters.bad_frames += fc.bad_frames;
        rx.pending.pop_front()
    }

    /// One read: bytes, the sender's address (UDP) and whether they were one datagram.
    fn read(&self, buf: &mut [u8]) -> io::Result<(usize, Option<SocketAddr>, bool)> {
        match &self.transport {
            Transport::UdpIn(s) | Transport::UdpOut(s) => {
                s.recv_from(buf).map(|(n, a)| (n, Some(a), true))
            }
            Transport::Serial { read, .. } => lock(read).read(buf).map(|n| (n, None, false)),
        }
    }

    /// Signing, decoding and the autopilot lock for one checked frame.
    fn take(
        &self,
        frame: &Frame,
        from: Option<SocketAddr>,
        c: &mut LinkCounters,
        fc: &mut FrameCounts,
    ) -> Option<(MavHeader, MavMessage)> {
        if let Some(s) = &self.signing {
            match lock(s).check(frame) {
                Verdict::Accept => {}
                Verdict::Unsigned => {
                    c.unsigned_rejected += 1;
                    return None;
                }
                Verdict::Replayed => {
                    c.replayed_rejected += 1;
                    return None;
                }
                Verdict::StaleStream => {
                    c.replayed_rejected += 1;
                    if let (Transport::UdpIn(_), Some(a)) = (&self.transport, from) {
                        lock(&self.peer).bootstrap_addr(a);
                    }
                    return None;
                }
                Verdict::BadSignature => {
                    c.bad_signature += 1;
                    return None;
                }
            }
        }
        let Some(msg) = frame.decode() else {
            fc.bad_frames += 1;
            fc.garbage_bytes += frame.bytes.len() as u64;
            return None;
        };
        let ids = (
            frame.header.system_id.min(255) as u8,
            frame.header.component_id,
        );
        let fixed = matches!(self.transport, Transport::UdpOut(_));
        match lock(&self.peer).admit(ids, &msg, from, fixed) {
            Admit::Accept { .. } => {
                c.received += 1;
                Some((frame.header, msg))
            }
            Admit::Foreign => {
                c.foreign += 1;
                None
            }
            Admit::BeforeLock => {
                c.before_lock += 1;
                None
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn urls() {
        assert_eq!(
            LinkUrl::parse("udpin:0.0.0.0:14540").unwrap(),
            LinkUrl::UdpIn("0.0.0.0:14540".into())
        );
        assert_eq!(
            LinkUrl::parse("udpout:127.0.0.1:14580").unwrap(),
            LinkUrl::UdpOut("127.0.0.1:14580".into())
        );
        assert_eq!(
            LinkUrl::parse("serial:/dev/ttyS1:921600").unwrap(),
            LinkUrl::Serial {
                device: "/dev/ttyS1".into(),
                baud: 921600
            }
        );
        // Each error names the part that is wrong.
        for (bad, part) in [
            ("", "no scheme"),
            ("udp:1.2.3.4:5", "unknown scheme `udp`"),
            ("udpin:1.2.3.4", "no `:PORT`"),
            ("udpin::5", "host is empty"),
            ("udpout:h:99999", "port `99999`"),
            ("serial:/dev/x:fast", "baud rate `fast`"),
            ("serial::57600", "device is empty"),
        ] {
            let e = LinkUrl::parse(bad).unwrap_err().to_string();
            assert!(
                e.contains(part) && e.contains("expected udpin"),
                "{bad}: {e}"
            );
        }
    }

    use crate::link::framing::{Deframer, FrameCounts};
    use crate::link::messages;
    use mavlink::dialects::common::{HEARTBEAT_DATA, MavAutopilot, MavType};

    fn heartbeat_of(mavtype: MavType, autopilot: MavAutopilot) -> MavMessage {
        MavMessage::HEARTBEAT(HEARTBEAT_DATA {
            mavtype,
            autopilot,
            ..HEARTBEAT_DATA::default()
        })
    }

    fn hdr(sys: u32, comp: u8) -> MavHeader {
        MavHeader {
            system_id: sys,
            component_id: comp,
            sequence: 0,
        }
    }

    /// A raw peer on loopback and the frames it reads back within `wait`.
    fn peer() -> UdpSocket {
        let s = UdpSocket::bind("127.0.0.1:0").unwrap();
        s.set_read_timeout(Some(Duration::from_millis(200)))
            .unwrap();
        s
    }

    fn frames_at(s: &UdpSocket) -> Vec<Frame> {
        let mut buf = [0u8; 2048];
        let mut d = Deframer::default();
        let mut out = Vec::new();
        while let Ok(n) = s.recv(&mut buf) {
            d.push(&buf[..n]);
            while let Some(f) = d.next_frame(&mut FrameCounts::default()) {
                out.push(f);
            }
        }
        out
    }

    fn drain(link: &Link, c: &mut LinkCounters) -> Vec<(MavHeader, MavMessage)> {
        let mut got = Vec::new();
        for _ in 0..5 {
            while let Some(m) = link.recv(c) {
                got.push(m);
            }
        }
        got
    }

    /// Garbage and a ground station before and after the autopilot: only the autopilot's
    /// messages come through, answers go to its address, everything else is counted.
    #[test]
    fn udpin_stays_with_its_autopilot() {
        let port = peer().local_addr().unwrap().port();
        let server = Link::open(&format!("udpin:127.0.0.1:{port}"), 1, 197).unwrap();
        let to = ("127.0.0.1", port);
        let (px4, gcs) = (peer(), peer());
        let px4_hb = heartbeat_of(MavType::MAV_TYPE_QUADROTOR, MavAutopilot::MAV_AUTOPILOT_PX4);
        let gcs_hb = heartbeat_of(MavType::MAV_TYPE_GCS, MavAutopilot::MAV_AUTOPILOT_INVALID);
        let garbage = [0xfd, 0x09, 0xff, 0x00, 0x13, 0x37];
        gcs.send_to(&garbage, to).unwrap();
        gcs.send_to(&encode(hdr(42, 190), &gcs_hb, None), to)
            .unwrap();
        px4.send_to(&encode(hdr(1, 1), &px4_hb, None), to).unwrap();
        let mut c = LinkCounters::default();
        let got = drain(&server, &mut c);
        assert_eq!(got.len(), 1, "{got:?}");
        assert_eq!((got[0].0.system_id, got[0].0.component_id), (1, 1));
        assert_eq!(server.autopilot(), Some((1, 1)));
        assert_eq!((c.before_lock, c.garbage_bytes), (1, garbage.len() as u64));
        // The ground station again, last sender now: our answer still goes to the autopilot.
        gcs.send_to(&encode(hdr(42, 190), &gcs_hb, None), to)
            .unwrap();
        gcs.send_to(&[0u8; 40], to).unwrap();
        assert!(drain(&server, &mut c).is_empty());
        assert!(server.send(&messages::heartbeat()).unwrap());
        let at_px4 = frames_at(&px4);
        assert_eq!(at_px4.len(), 1);
        assert_eq!(at_px4[0].header.component_id, 197);
        assert!(
            frames_at(&gcs).is_empty(),
            "the ground station got our frame"
        );
        assert_eq!((c.foreign, c.garbage_bytes), (1, garbage.len() as u64 + 40));
        // The autopilot from a new port (a reboot): followed.
        let px4_again = peer();
        px4_again
            .send_to(&encode(hdr(1, 1), &px4_hb, None), to)
            .unwrap();
        assert_eq!(drain(&server, &mut c).len(), 1);
        assert!(server.send(&messages::heartbeat()).unwrap());
        assert_eq!(frames_at(&px4_again).len(), 1);
        assert!(frames_at(&px4).is_empty());
    }

    /// A `udpin` link on a free port requiring signatures with the key in `key_file`.
    fn signed_server(
        key_file: &std::path::Path,
        autopilot: Option<(u8, u8)>,
        link_id: u8,
        dir: &std::path::Path,
    ) -> (LinkOptions, Link, u16) {
        let port = peer().local_addr().unwrap().port();
        let o = LinkOptions {
            system_id: 1,
            component_id: 197,
            autopilot,
            signing: Some(SigningOptions {
                key_file: key_file.to_path_buf(),
                link_id,
                required: true,
                state_dir: dir.join("state"),
            }),
        };
        let server = Link::open_with(&format!("udpin:127.0.0.1:{port}"), &o).unwrap();
        (o, server, port)
    }

    /// Signing required: a signed peer with our key is heard and our frames verify with its
    /// key; unsigned, replayed and wrongly signed frames are counted and dropped.
    #[test]
    fn signed_link_rejects_unsigned_and_replayed_frames() {
        let dir = tempfile::tempdir().unwrap();
        let key_file = dir.path().join("key");
        std::fs::write(&key_file, "a1".repeat(32)).unwrap();
        let (o, server, port) = signed_server(&key_file, Some((1, 1)), 4, dir.path());
        let to = ("127.0.0.1", port);
        let px4 = peer();
        let key = SigningKey::from_file(&key_file).unwrap();
        let ts = messages::timesync_request(1);
        let signed = |t: u64, k: &SigningKey| {
            let sign = |b: &[u8]| k.sign(b);
            let sig = Signature {
                link_id: 0,
                timestamp: t,
            };
            encode(hdr(1, 1), &ts, Some((sig, &sign)))
        };
        let now = wall_clock_units();
        let first = signed(now, &key);
        px4.send_to(&first, to).unwrap();
        px4.send_to(&encode(hdr(1, 1), &ts, None), to).unwrap();
        px4.send_to(&first, to).unwrap();
        px4.send_to(&signed(now + 1, &SigningKey::new([0; 32])), to)
            .unwrap();
        px4.send_to(&signed(now + 2, &key), to).unwrap();
        let mut c = LinkCounters::default();
        assert_eq!(drain(&server, &mut c).len(), 2);
        assert_eq!(
            (c.unsigned_rejected, c.replayed_rejected, c.bad_signature),
            (1, 1, 1)
        );
        assert!(server.send(&messages::heartbeat()).unwrap());
        assert!(server.send(&messages::heartbeat()).unwrap());
        let got = frames_at(&px4);
        assert_eq!(got.len(), 2);
        let stamps: Vec<u64> = got
            .iter()
            .map(|f| {
                let s = f.signature().expect("signed");
                assert_eq!(s.link_id, 4);
                let (covered, value) = f.signed_parts();
                assert_eq!(key.sign(covered), value);
                s.timestamp
            })
            .collect();
        assert!(stamps[1] > stamps[0] && stamps[0] >= now + 2);
        // A missing key file is named.
        let mut bad = o.clone();
        bad.signing.as_mut().unwrap().key_file = dir.path().join("missing.key");
        let e = Link::open_with("udpin:127.0.0.1:0", &bad).err().unwrap();
        assert!(e.to_string().contains("missing.key"), "{e}");
    }

    /// An autopilot whose signing timestamp lags ours by 10 minutes (no real-time clock): its
    /// frames are refused as the spec says, but ours go to it, and once it has caught up (the
    /// spec has it raise its timestamp to ours) it is heard.
    #[test]
    fn a_lagging_signed_autopilot_is_sent_to_until_it_catches_up() {
        let dir = tempfile::tempdir().unwrap();
        let key_file = dir.path().join("key");
        std::fs::write(&key_file, [9u8; 32]).unwrap();
        let (_, server, port) = signed_server(&key_file, None, 0, dir.path());
        let to = ("127.0.0.1", port);
        let key = SigningKey::from_file(&key_file).unwrap();
        let px4 = peer();
        let hb = heartbeat_of(MavType::MAV_TYPE_QUADROTOR, MavAutopilot::MAV_AUTOPILOT_PX4);
        let signed = |t: u64| {
            let sign = |b: &[u8]| key.sign(b);
            let sig = Signature {
                link_id: 0,
                timestamp: t,
            };
            encode(hdr(1, 1), &hb, Some((sig, &sign)))
        };
        let lagging = wall_clock_units() - 600 * 100_000;
        px4.send_to(&signed(lagging), to).unwrap();
        let mut c = LinkCounters::default();
        assert!(drain(&server, &mut c).is_empty());
        assert_eq!(c.replayed_rejected, 1);
        assert_eq!(server.autopilot(), None);
        assert!(server.send(&messages::heartbeat()).unwrap());
        let ours = frames_at(&px4);
        assert_eq!(ours.len(), 1, "our frame went to the lagging autopilot");
        let caught_up = ours[0].signature().unwrap().timestamp + 1;
        px4.send_to(&signed(caught_up), to).unwrap();
        assert_eq!(drain(&server, &mut c).len(), 1);
        assert_eq!(server.autopilot(), Some((1, 1)));
    }
}
