//! [`Link`]: an open MAVLink 2 connection that always sends with our own header and whose
//! receive survives anything the wire brings.
//!
//! mavlink's parser resynchronises on the next start byte after garbage or a bad checksum; what
//! still comes back as an error (a truncated frame, an unknown message id, a socket error) is
//! logged and the caller simply calls [`Link::recv`] again. Reads time out after
//! [`RECV_TIMEOUT`] so receiving threads can notice a stop request.

use std::io;
use std::time::Duration;

use mavlink::dialects::common::MavMessage;
use mavlink::error::MessageReadError;
use mavlink::{
    Connectable, Connection, MavConnection, MavHeader, SerialConfig, UdpConfig, UdpMode,
};

use super::LinkError;

/// How long one receive waits before returning `Ok(None)`.
pub const RECV_TIMEOUT: Duration = Duration::from_millis(100);

/// A parsed link address.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum LinkUrl {
    /// Listen on HOST:PORT; answers go to whoever sent last (PX4 SITL's onboard port, a GCS).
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
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct LinkCounters {
    pub received: u64,
    /// Receive errors skipped (bad frames, unknown ids, socket errors).
    pub recv_errors: u64,
}

/// An open link with our identity.
pub struct Link {
    url: String,
    conn: Connection<MavMessage>,
    /// Serial reads time out inside `recv` and are retried there, so serial uses `try_recv`.
    serial: bool,
    header: MavHeader,
}

impl Link {
    /// Opens `url` as MAVLink 2; we send as `system_id`/`component_id`.
    pub fn open(url: &str, system_id: u8, component_id: u8) -> Result<Link, LinkError> {
        let parsed = LinkUrl::parse(url)?;
        let open_err = |err: io::Error| LinkError::Open {
            url: url.to_string(),
            err,
        };
        let (conn, serial) = match parsed {
            LinkUrl::UdpIn(a) => (
                UdpConfig::new(a, UdpMode::Udpin)
                    .read_timeout(RECV_TIMEOUT)
                    .connect::<MavMessage>()
                    .map_err(open_err)?,
                false,
            ),
            LinkUrl::UdpOut(a) => (
                UdpConfig::new(a, UdpMode::Udpout)
                    .read_timeout(RECV_TIMEOUT)
                    .connect::<MavMessage>()
                    .map_err(open_err)?,
                false,
            ),
            LinkUrl::Serial { device, baud } => (
                SerialConfig::new(device, baud)
                    .timeout(RECV_TIMEOUT)
                    .connect::<MavMessage>()
                    .map_err(open_err)?,
                true,
            ),
        };
        let mut conn = conn;
        conn.set_protocol_version(mavlink::MavlinkVersion::V2);
        Ok(Link {
            url: url.to_string(),
            conn,
            serial,
            header: MavHeader {
                system_id: system_id as u32,
                component_id,
                sequence: 0,
            },
        })
    }

    pub fn url(&self) -> &str {
        &self.url
    }

    /// Our header (the connection numbers the sequence).
    pub fn header(&self) -> MavHeader {
        self.header
    }

    /// Sends with our header; `Ok(false)` when nothing went out because no peer is known yet
    /// (`udpin` before the first datagram arrived).
    pub fn send(&self, msg: &MavMessage) -> Result<bool, LinkError> {
        self.conn
            .send(&self.header, msg)
            .map(|n| n > 0)
            .map_err(|e| LinkError::Send {
                url: self.url.clone(),
                what: super::messages::name(msg),
                msg: e.to_string(),
            })
    }

    /// Receives one message: `Ok(None)` when nothing valid came within [`RECV_TIMEOUT`] or the
    /// bytes were not a valid message (logged at debug and counted, never fatal).
    pub fn recv(&self, counters: &mut LinkCounters) -> Option<(MavHeader, MavMessage)> {
        let r = if self.serial {
            self.conn.try_recv()
        } else {
            self.conn.recv()
        };
        match r {
            Ok(m) => {
                counters.received += 1;
                Some(m)
            }
            Err(MessageReadError::Io(e))
                if matches!(
                    e.kind(),
                    io::ErrorKind::WouldBlock
                        | io::ErrorKind::TimedOut
                        | io::ErrorKind::Interrupted
                ) =>
            {
                None
            }
            Err(e) => {
                counters.recv_errors += 1;
                tracing::debug!("{}: skipped bad MAVLink input: {e}", self.url);
                if matches!(e, MessageReadError::Io(_)) {
                    // A socket error that is not a timeout: do not spin on it.
                    std::thread::sleep(Duration::from_millis(10));
                }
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

    /// Two links over loopback: our header goes out, garbage in between is skipped.
    #[test]
    fn loopback_with_garbage() {
        // mavlink's API does not tell the bound port: find a free one first.
        let port = std::net::UdpSocket::bind("127.0.0.1:0")
            .unwrap()
            .local_addr()
            .unwrap()
            .port();
        let server = Link::open(&format!("udpin:127.0.0.1:{port}"), 1, 197).unwrap();
        let raw = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
        raw.send_to(&[0xfd, 0x09, 0xff, 0x00, 0x13, 0x37], ("127.0.0.1", port))
            .unwrap();
        raw.send_to(&[0u8; 40], ("127.0.0.1", port)).unwrap();
        let client = Link::open(&format!("udpout:127.0.0.1:{port}"), 1, 1).unwrap();
        assert!(client.send(&super::super::messages::heartbeat()).unwrap());
        let mut c = LinkCounters::default();
        let mut got = None;
        for _ in 0..50 {
            if let Some(m) = server.recv(&mut c) {
                got = Some(m);
                break;
            }
        }
        let (h, m) = got.expect("the heartbeat after the garbage");
        assert_eq!((h.system_id, h.component_id), (1, 1));
        assert!(matches!(m, MavMessage::HEARTBEAT(_)));
    }
}
