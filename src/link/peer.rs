//! Which sender the link listens to: the autopilot, by its MAVLink ids, never by who sent last.
//!
//! The ids are configured (`[mavlink] autopilot_system_id` with `autopilot_component_id`) or
//! taken from the first HEARTBEAT of an autopilot: not a ground station (MAV_TYPE_GCS) and not
//! MAV_AUTOPILOT_INVALID (what companion computers, cameras and gimbals send). Everything else
//! is ignored and counted. On `udpin` the autopilot's address is where its own frames come
//! from, followed when that changes (PX4 rebooting onto another port); without signing, anyone
//! on the network who forges the autopilot's ids can still move it.

use std::net::SocketAddr;

use mavlink::dialects::common::{MavAutopilot, MavMessage, MavType};

/// What the lock made of one decoded message.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Admit {
    /// From the autopilot; `moved` is its new address when it changed.
    Accept { moved: Option<SocketAddr> },
    /// From another sender once the autopilot is known.
    Foreign,
    /// Not an autopilot HEARTBEAT while no autopilot is known yet.
    BeforeLock,
}

/// The autopilot's ids and (on `udpin`) its address.
#[derive(Debug, Clone, Default)]
pub struct PeerLock {
    ids: Option<(u8, u8)>,
    addr: Option<SocketAddr>,
}

impl PeerLock {
    /// A lock on `ids` from the start, or one learnt from the first autopilot HEARTBEAT.
    pub fn new(ids: Option<(u8, u8)>) -> PeerLock {
        PeerLock { ids, addr: None }
    }

    /// A lock whose address is fixed (`udpout`): only the ids are learnt.
    pub fn with_addr(ids: Option<(u8, u8)>, addr: SocketAddr) -> PeerLock {
        PeerLock {
            ids,
            addr: Some(addr),
        }
    }

    pub fn ids(&self) -> Option<(u8, u8)> {
        self.ids
    }

    /// Where frames to the autopilot go (None on `udpin` before it was heard).
    pub fn addr(&self) -> Option<SocketAddr> {
        self.addr
    }

    /// Sends to `addr` while no autopilot frame was accepted yet (`udpin`): a correctly signed
    /// autopilot whose signing timestamp lags ours is heard only once it has seen ours.
    pub fn bootstrap_addr(&mut self, addr: SocketAddr) {
        if self.addr.is_none() {
            tracing::info!(
                "{addr} signs with our key but its timestamp is over a minute behind ours: sending to it so that it catches up"
            );
            self.addr = Some(addr);
        }
    }

    /// Admits `msg` from `from` (system, component) that arrived from `addr` (None on serial;
    /// ignored when the address is fixed).
    pub fn admit(
        &mut self,
        from: (u8, u8),
        msg: &MavMessage,
        addr: Option<SocketAddr>,
        fixed_addr: bool,
    ) -> Admit {
        match self.ids {
            Some(ids) if ids != from => return Admit::Foreign,
            Some(_) => {}
            None if is_autopilot_heartbeat(msg) => {
                tracing::info!(
                    "locked onto the autopilot: system {} component {}",
                    from.0,
                    from.1
                );
                self.ids = Some(from);
            }
            None => return Admit::BeforeLock,
        }
        if fixed_addr || addr.is_none() || addr == self.addr {
            return Admit::Accept { moved: None };
        }
        if let (Some(old), Some(new)) = (self.addr, addr) {
            tracing::info!("the autopilot now sends from {new} (was {old})");
        }
        self.addr = addr;
        Admit::Accept { moved: addr }
    }
}

/// A HEARTBEAT from a flight controller.
fn is_autopilot_heartbeat(msg: &MavMessage) -> bool {
    matches!(msg, MavMessage::HEARTBEAT(hb)
        if hb.autopilot != MavAutopilot::MAV_AUTOPILOT_INVALID && hb.mavtype != MavType::MAV_TYPE_GCS)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::link::messages;
    use mavlink::dialects::common::HEARTBEAT_DATA;

    pub(crate) fn px4_heartbeat() -> MavMessage {
        MavMessage::HEARTBEAT(HEARTBEAT_DATA {
            mavtype: MavType::MAV_TYPE_QUADROTOR,
            autopilot: MavAutopilot::MAV_AUTOPILOT_PX4,
            ..HEARTBEAT_DATA::default()
        })
    }

    fn gcs_heartbeat() -> MavMessage {
        MavMessage::HEARTBEAT(HEARTBEAT_DATA {
            mavtype: MavType::MAV_TYPE_GCS,
            autopilot: MavAutopilot::MAV_AUTOPILOT_INVALID,
            ..HEARTBEAT_DATA::default()
        })
    }

    fn addr(port: u16) -> Option<SocketAddr> {
        Some(SocketAddr::from(([127, 0, 0, 1], port)))
    }

    #[test]
    fn locks_on_the_first_autopilot_heartbeat_and_follows_its_address() {
        let mut l = PeerLock::new(None);
        let ts = messages::timesync_request(1);
        // A ground station, a companion computer and a TIMESYNC before any autopilot.
        assert_eq!(
            l.admit((42, 190), &gcs_heartbeat(), addr(1), false),
            Admit::BeforeLock
        );
        assert_eq!(
            l.admit((1, 197), &messages::heartbeat(), addr(2), false),
            Admit::BeforeLock
        );
        assert_eq!(l.admit((1, 1), &ts, addr(3), false), Admit::BeforeLock);
        assert_eq!(l.addr(), None);
        assert_eq!(
            l.admit((1, 1), &px4_heartbeat(), addr(3), false),
            Admit::Accept { moved: addr(3) }
        );
        assert_eq!(l.ids(), Some((1, 1)));
        // Another autopilot, or the ground station, later: ignored, the address stays.
        assert_eq!(
            l.admit((2, 1), &px4_heartbeat(), addr(4), false),
            Admit::Foreign
        );
        assert_eq!(l.admit((42, 190), &ts, addr(1), false), Admit::Foreign);
        assert_eq!(l.addr(), addr(3));
        // The autopilot itself from a new port: followed.
        assert_eq!(
            l.admit((1, 1), &ts, addr(5), false),
            Admit::Accept { moved: addr(5) }
        );
        assert_eq!(
            l.admit((1, 1), &ts, addr(5), false),
            Admit::Accept { moved: None }
        );
    }

    #[test]
    fn configured_ids_admit_before_any_heartbeat() {
        let ts = messages::timesync_request(1);
        let mut l = PeerLock::new(Some((3, 1)));
        assert_eq!(
            l.admit((1, 1), &px4_heartbeat(), addr(1), false),
            Admit::Foreign
        );
        assert_eq!(
            l.admit((3, 1), &ts, addr(2), false),
            Admit::Accept { moved: addr(2) }
        );
        let mut fixed = PeerLock::with_addr(None, addr(9).unwrap());
        assert_eq!(
            fixed.admit((1, 1), &px4_heartbeat(), addr(7), true),
            Admit::Accept { moved: None }
        );
        assert_eq!(fixed.addr(), addr(9));
    }
}
