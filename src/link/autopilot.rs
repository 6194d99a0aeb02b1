//! What the autopilot tells the follow logic, decoded from its messages: command
//! acknowledgements, its flight mode and armed state (HEARTBEAT), whether it is on the ground
//! (EXTENDED_SYS_STATE), parameter values (PARAM_VALUE) and its own local position
//! (LOCAL_POSITION_NED).
//!
//! PX4 puts its flight mode in HEARTBEAT `custom_mode` as the `px4_custom_mode` union of
//! PX4-Autopilot `src/modules/commander/px4_custom_mode.h`: bytes 0-1 reserved, byte 2 the main
//! mode (`PX4_CUSTOM_MAIN_MODE_*`: 1 MANUAL, 2 ALTCTL, 3 POSCTL, 4 AUTO, 5 ACRO, 6 OFFBOARD),
//! byte 3 the AUTO sub mode (`PX4_CUSTOM_SUB_MODE_AUTO_*`: 1 READY, 2 TAKEOFF, 3 LOITER,
//! 4 MISSION, 5 RTL, 6 LAND). MAV_CMD_DO_SET_MODE takes the same two numbers as param2 / param3.

use mavlink::dialects::common::{
    MavCmd, MavLandedState, MavMessage, MavModeFlag, MavParamType, MavResult,
};
use nalgebra::Vector3;

/// `PX4_CUSTOM_MAIN_MODE_AUTO`.
pub const PX4_MAIN_AUTO: u8 = 4;
/// `PX4_CUSTOM_MAIN_MODE_OFFBOARD`.
pub const PX4_MAIN_OFFBOARD: u8 = 6;
/// `PX4_CUSTOM_SUB_MODE_AUTO_LOITER` (PX4's "Hold").
pub const PX4_SUB_AUTO_LOITER: u8 = 3;
/// `PX4_CUSTOM_SUB_MODE_AUTO_LAND`.
pub const PX4_SUB_AUTO_LAND: u8 = 6;

/// A PX4 flight mode: main mode and (for AUTO) sub mode.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Px4Mode {
    pub main: u8,
    pub sub: u8,
}

impl Px4Mode {
    pub const OFFBOARD: Px4Mode = Px4Mode {
        main: PX4_MAIN_OFFBOARD,
        sub: 0,
    };
    pub const AUTO_LOITER: Px4Mode = Px4Mode {
        main: PX4_MAIN_AUTO,
        sub: PX4_SUB_AUTO_LOITER,
    };
    pub const AUTO_LAND: Px4Mode = Px4Mode {
        main: PX4_MAIN_AUTO,
        sub: PX4_SUB_AUTO_LAND,
    };

    /// From HEARTBEAT `custom_mode` (the `px4_custom_mode` union, little-endian).
    pub fn from_custom_mode(custom_mode: u32) -> Px4Mode {
        let b = custom_mode.to_le_bytes();
        Px4Mode {
            main: b[2],
            sub: b[3],
        }
    }

    /// The HEARTBEAT `custom_mode` of this mode.
    pub fn custom_mode(self) -> u32 {
        u32::from_le_bytes([0, 0, self.main, self.sub])
    }

    /// Whether `other` is this mode (the sub mode counts only in AUTO).
    pub fn is(self, other: Px4Mode) -> bool {
        self.main == other.main && (self.main != PX4_MAIN_AUTO || self.sub == other.sub)
    }

    /// PX4's name of the mode, for logs.
    pub fn name(self) -> String {
        let main = [
            "",
            "MANUAL",
            "ALTCTL",
            "POSCTL",
            "AUTO",
            "ACRO",
            "OFFBOARD",
            "STABILIZED",
        ];
        let sub = ["", "READY", "TAKEOFF", "LOITER", "MISSION", "RTL", "LAND"];
        match (main.get(self.main as usize), sub.get(self.sub as usize)) {
            (Some(m), Some(s)) if self.main == PX4_MAIN_AUTO && !s.is_empty() => format!("{m}.{s}"),
            (Some(m), _) if !m.is_empty() => m.to_string(),
            _ => format!("mode {}/{}", self.main, self.sub),
        }
    }
}

/// One thing the autopilot said that the send thread acts on.
#[derive(Debug, Clone, PartialEq)]
pub enum AutopilotReport {
    /// COMMAND_ACK.
    Ack(MavCmd, MavResult),
    /// HEARTBEAT of the autopilot: its mode and whether it is armed.
    Heartbeat { mode: Px4Mode, armed: bool },
    /// EXTENDED_SYS_STATE: true while PX4's land detector says on the ground (or does not know).
    OnGround(bool),
    /// PARAM_VALUE: the parameter's name and value (integers decoded from PX4's bytewise
    /// encoding).
    Param { name: String, value: f64 },
    /// LOCAL_POSITION_NED: PX4's own estimate of the position, NED, m.
    LocalPosition(Vector3<f64>),
}

impl AutopilotReport {
    /// The report a message from the autopilot carries, if any. HEARTBEATs are taken only from
    /// the caller's autopilot (the caller filters `MAV_AUTOPILOT_INVALID` senders).
    pub fn from_message(m: &MavMessage) -> Option<AutopilotReport> {
        Some(match m {
            MavMessage::COMMAND_ACK(a) => AutopilotReport::Ack(a.command, a.result),
            MavMessage::HEARTBEAT(h) => AutopilotReport::Heartbeat {
                mode: Px4Mode::from_custom_mode(h.custom_mode),
                armed: h
                    .base_mode
                    .contains(MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED),
            },
            MavMessage::EXTENDED_SYS_STATE(s) => AutopilotReport::OnGround(matches!(
                s.landed_state,
                MavLandedState::MAV_LANDED_STATE_ON_GROUND
                    | MavLandedState::MAV_LANDED_STATE_UNDEFINED
            )),
            MavMessage::PARAM_VALUE(p) => AutopilotReport::Param {
                name: param_name(&p.param_id[..]),
                value: param_value(p.param_value, p.param_type),
            },
            MavMessage::LOCAL_POSITION_NED(p) => {
                AutopilotReport::LocalPosition(Vector3::new(p.x as f64, p.y as f64, p.z as f64))
            }
            _ => return None,
        })
    }
}

/// A PARAM_VALUE's `param_id`: up to 16 bytes, NUL-terminated when shorter.
pub fn param_name(id: &[u8]) -> String {
    let end = id.iter().position(|&b| b == 0).unwrap_or(id.len());
    String::from_utf8_lossy(&id[..end]).into_owned()
}

/// A PARAM_VALUE's value: PX4 sends integer parameters bytewise (the integer's bytes in the
/// float field, MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE), floats as themselves.
pub fn param_value(raw: f32, kind: MavParamType) -> f64 {
    let bits = raw.to_bits();
    match kind {
        MavParamType::MAV_PARAM_TYPE_REAL32 | MavParamType::MAV_PARAM_TYPE_REAL64 => raw as f64,
        MavParamType::MAV_PARAM_TYPE_UINT8 => (bits & 0xff) as f64,
        MavParamType::MAV_PARAM_TYPE_INT8 => (bits as u8 as i8) as f64,
        MavParamType::MAV_PARAM_TYPE_UINT16 => (bits & 0xffff) as f64,
        MavParamType::MAV_PARAM_TYPE_INT16 => (bits as u16 as i16) as f64,
        MavParamType::MAV_PARAM_TYPE_UINT32 => bits as f64,
        _ => (bits as i32) as f64,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use mavlink::dialects::common::{
        EXTENDED_SYS_STATE_DATA, HEARTBEAT_DATA, MavVtolState, PARAM_VALUE_DATA,
    };

    #[test]
    fn px4_modes_round_trip_through_custom_mode() {
        // As PX4 sends them: OFFBOARD = main 6 in byte 2; AUTO.LOITER = 4 | 3 << 8 in bytes 2-3.
        assert_eq!(Px4Mode::OFFBOARD.custom_mode(), 6 << 16);
        assert_eq!(Px4Mode::AUTO_LOITER.custom_mode(), (4 << 16) | (3 << 24));
        assert_eq!(Px4Mode::AUTO_LAND.custom_mode(), (4 << 16) | (6 << 24));
        for m in [Px4Mode::OFFBOARD, Px4Mode::AUTO_LOITER, Px4Mode::AUTO_LAND] {
            assert_eq!(Px4Mode::from_custom_mode(m.custom_mode()), m);
        }
        assert!(Px4Mode::AUTO_LOITER.is(Px4Mode::AUTO_LOITER));
        assert!(!Px4Mode::AUTO_LAND.is(Px4Mode::AUTO_LOITER));
        // The sub mode does not count outside AUTO.
        assert!(Px4Mode { main: 6, sub: 9 }.is(Px4Mode::OFFBOARD));
        assert_eq!(Px4Mode::AUTO_LOITER.name(), "AUTO.LOITER");
        assert_eq!(Px4Mode { main: 3, sub: 0 }.name(), "POSCTL");
        assert_eq!(Px4Mode { main: 42, sub: 1 }.name(), "mode 42/1");
    }

    #[test]
    fn reports_from_messages() {
        let hb = MavMessage::HEARTBEAT(HEARTBEAT_DATA {
            custom_mode: Px4Mode::OFFBOARD.custom_mode(),
            base_mode: MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED
                | MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
            ..HEARTBEAT_DATA::default()
        });
        assert_eq!(
            AutopilotReport::from_message(&hb),
            Some(AutopilotReport::Heartbeat {
                mode: Px4Mode::OFFBOARD,
                armed: true
            })
        );
        let ground = |s| {
            AutopilotReport::from_message(&MavMessage::EXTENDED_SYS_STATE(
                EXTENDED_SYS_STATE_DATA {
                    vtol_state: MavVtolState::MAV_VTOL_STATE_UNDEFINED,
                    landed_state: s,
                },
            ))
        };
        use MavLandedState::*;
        assert_eq!(
            ground(MAV_LANDED_STATE_ON_GROUND),
            Some(AutopilotReport::OnGround(true))
        );
        assert_eq!(
            ground(MAV_LANDED_STATE_UNDEFINED),
            Some(AutopilotReport::OnGround(true))
        );
        assert_eq!(
            ground(MAV_LANDED_STATE_IN_AIR),
            Some(AutopilotReport::OnGround(false))
        );
        let mut id = [0u8; 16];
        id[..12].copy_from_slice(b"EKF2_EV_CTRL");
        let p = MavMessage::PARAM_VALUE(PARAM_VALUE_DATA {
            param_value: f32::from_bits(11),
            param_count: 1,
            param_index: 0,
            param_id: id.into(),
            param_type: MavParamType::MAV_PARAM_TYPE_INT32,
        });
        assert_eq!(
            AutopilotReport::from_message(&p),
            Some(AutopilotReport::Param {
                name: "EKF2_EV_CTRL".into(),
                value: 11.0
            })
        );
        assert_eq!(param_value(1.5, MavParamType::MAV_PARAM_TYPE_REAL32), 1.5);
        assert_eq!(
            param_value(
                f32::from_bits(-1i32 as u32),
                MavParamType::MAV_PARAM_TYPE_INT32
            ),
            -1.0
        );
        assert_eq!(param_name(b"COM_OF_LOSS_T\0\0\0"), "COM_OF_LOSS_T");
        assert_eq!(param_name(b"ABCDEFGHIJKLMNOP"), "ABCDEFGHIJKLMNOP");
    }
}
