//! systemd's notification protocol (`sd_notify(3)`): READY, STATUS, WATCHDOG and STOPPING to
//! the unix datagram socket `$NOTIFY_SOCKET` names. The `sd-notify` crate gives the messages
//! ([`NotifyState`]) and the watchdog's period (`sd_watchdog_enabled(3)`'s rules); the socket
//! is addressed here because the crate connects to `$NOTIFY_SOCKET` as a path only, while the
//! protocol also allows a Linux abstract name (a leading `@`), which containers and older
//! managers use. Without the variable (not started with `Type=notify`) every call is a no-op.

use std::io;
use std::os::unix::net::{SocketAddr, UnixDatagram};
use std::time::Duration;

pub use sd_notify::NotifyState;

/// A connection to systemd's notification socket, or nothing.
#[derive(Debug)]
pub struct Notifier {
    target: Option<(UnixDatagram, SocketAddr)>,
}

impl Notifier {
    /// From `$NOTIFY_SOCKET`; a no-op notifier when it is unset or empty.
    pub fn from_env() -> io::Result<Notifier> {
        match std::env::var_os("NOTIFY_SOCKET") {
            Some(s) if !s.is_empty() => Notifier::to_socket(&s.to_string_lossy()),
            _ => Ok(Notifier::disabled()),
        }
    }

    /// To an explicit socket name (`@name` = Linux abstract namespace).
    pub fn to_socket(name: &str) -> io::Result<Notifier> {
        let addr = match name.strip_prefix('@') {
            Some(abs) => {
                use std::os::linux::net::SocketAddrExt as _;
                SocketAddr::from_abstract_name(abs.as_bytes())?
            }
            None => SocketAddr::from_pathname(name)?,
        };
        Ok(Notifier {
            target: Some((UnixDatagram::unbound()?, addr)),
        })
    }

    /// A notifier that sends nothing.
    pub fn disabled() -> Notifier {
        Notifier { target: None }
    }

    /// Whether notifications go anywhere.
    pub fn is_active(&self) -> bool {
        self.target.is_some()
    }

    /// Sends `states` in one datagram, one `KEY=VALUE` per line.
    pub fn notify(&self, states: &[NotifyState]) -> io::Result<()> {
        let Some((sock, addr)) = &self.target else {
            return Ok(());
        };
        let msg = states
            .iter()
            .map(ToString::to_string)
            .collect::<Vec<_>>()
            .join("\n");
        sock.send_to_addr(msg.as_bytes(), addr).map(|_| ())
    }

    pub fn ready(&self) -> io::Result<()> {
        self.notify(&[NotifyState::Ready])
    }

    pub fn watchdog(&self) -> io::Result<()> {
        self.notify(&[NotifyState::Watchdog])
    }

    pub fn stopping(&self) -> io::Result<()> {
        self.notify(&[NotifyState::Stopping])
    }

    /// A free-form status line (`systemctl status` shows it).
    pub fn status(&self, text: &str) -> io::Result<()> {
        self.notify(&[NotifyState::Status(&text.replace('\n', " "))])
    }
}

/// How often to ping the watchdog: half of `$WATCHDOG_USEC` (as `sd_watchdog_enabled(3)`
/// advises), when the watchdog is meant for this process (`$WATCHDOG_PID` unset or ours).
pub fn watchdog_interval() -> Option<Duration> {
    sd_notify::watchdog_enabled()
        .filter(|d| !d.is_zero())
        .map(|d| d / 2)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn datagrams_reach_path_and_abstract_sockets() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("notify.sock");
        let server = UnixDatagram::bind(&path).unwrap();
        let n = Notifier::to_socket(path.to_str().unwrap()).unwrap();
        n.ready().unwrap();
        n.watchdog().unwrap();
        n.status("a\nb").unwrap();
        n.notify(&[NotifyState::Stopping, NotifyState::Status("last")])
            .unwrap();
        let mut buf = [0u8; 64];
        for want in [
            "READY=1",
            "WATCHDOG=1",
            "STATUS=a b",
            "STOPPING=1\nSTATUS=last",
        ] {
            let k = server.recv(&mut buf).unwrap();
            assert_eq!(std::str::from_utf8(&buf[..k]).unwrap(), want);
        }

        use std::os::linux::net::SocketAddrExt as _;
        let name = format!("rpeod-test-{}", std::process::id());
        let abs = SocketAddr::from_abstract_name(name.as_bytes()).unwrap();
        let server = UnixDatagram::bind_addr(&abs).unwrap();
        let n = Notifier::to_socket(&format!("@{name}")).unwrap();
        n.stopping().unwrap();
        let k = server.recv(&mut buf).unwrap();
        assert_eq!(&buf[..k], b"STOPPING=1");
    }

    #[test]
    fn no_socket_no_op() {
        let n = Notifier::disabled();
        assert!(!n.is_active());
        n.ready().unwrap();
    }
}
