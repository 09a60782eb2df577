//! What differs between PX4 and ArduPilot for an offboard controller: how a mode is requested and
//! recognised in HEARTBEAT, which mode means "the companion computer flies", which mode to hand
//! the vehicle back in, and how to force a disarm. Pure functions over MAVLink messages, so each
//! stack's numbers are unit-tested without a socket.
//!
//! PX4: `DO_SET_MODE(base = CUSTOM_MODE_ENABLED, main, sub)`, HEARTBEAT `custom_mode = main << 16
//! | sub << 24`; OFFBOARD is main mode 6. ArduPilot Copter: `DO_SET_MODE(base = CUSTOM_MODE_ENABLED,
//! mode)`, HEARTBEAT `custom_mode = mode`; attitude/thrust setpoints are accepted in GUIDED (4) and
//! GUIDED_NOGPS (20), and read as thrust (not climb rate) only with GUID_OPTIONS bit 3.

use mavlink::dialects::common::{
    MavAutopilot, MavCmd, MavModeFlag, COMMAND_LONG_DATA, HEARTBEAT_DATA,
};
use serde::{Deserialize, Serialize};

/// The flight stack on the other end of the link.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum FlightStack {
    Px4,
    Ardupilot,
}

impl FlightStack {
    pub fn name(self) -> &'static str {
        match self {
            FlightStack::Px4 => "px4",
            FlightStack::Ardupilot => "ardupilot",
        }
    }
}

/// ArduPilot's mode for offboard attitude/thrust setpoints.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ArdupilotGuidedMode {
    Guided,
    GuidedNogps,
}

/// A mode as the autopilot encodes it in DO_SET_MODE and HEARTBEAT.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Mode {
    /// PX4 main mode or ArduPilot mode number.
    pub main: u8,
    /// PX4 sub mode (0 for ArduPilot).
    pub sub: u8,
}

/// PX4 main modes (px4_custom_mode.h).
pub mod px4 {
    use super::Mode;
    pub const MANUAL: Mode = Mode { main: 1, sub: 0 };
    pub const ALTCTL: Mode = Mode { main: 2, sub: 0 };
    pub const POSCTL: Mode = Mode { main: 3, sub: 0 };
    pub const AUTO_LOITER: Mode = Mode { main: 4, sub: 3 };
    pub const AUTO_RTL: Mode = Mode { main: 4, sub: 5 };
    pub const AUTO_LAND: Mode = Mode { main: 4, sub: 6 };
    pub const ACRO: Mode = Mode { main: 5, sub: 0 };
    pub const OFFBOARD: Mode = Mode { main: 6, sub: 0 };
    pub const STABILIZED: Mode = Mode { main: 7, sub: 0 };
}

/// ArduPilot Copter modes (mode.h).
pub mod ardupilot {
    use super::Mode;
    pub const STABILIZE: Mode = Mode { main: 0, sub: 0 };
    pub const ALT_HOLD: Mode = Mode { main: 2, sub: 0 };
    pub const GUIDED: Mode = Mode { main: 4, sub: 0 };
    pub const LOITER: Mode = Mode { main: 5, sub: 0 };
    pub const RTL: Mode = Mode { main: 6, sub: 0 };
    pub const LAND: Mode = Mode { main: 9, sub: 0 };
    pub const BRAKE: Mode = Mode { main: 17, sub: 0 };
    pub const GUIDED_NOGPS: Mode = Mode { main: 20, sub: 0 };
}

/// Where the daemon hands the vehicle back when it stops flying it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum HandoverMode {
    /// Land where it is (PX4 AUTO.LAND, ArduPilot LAND).
    Land,
    /// Hold position (PX4 AUTO.LOITER, ArduPilot LOITER; needs the autopilot's own position
    /// estimate).
    Hold,
    /// Request no mode: stop streaming and let the autopilot's offboard-loss failsafe act.
    None,
}

/// Magic number of MAV_CMD_COMPONENT_ARM_DISARM's param2 that disarms even in flight.
pub const FORCE_DISARM_MAGIC: f32 = 21196.0;

/// What the autopilot's HEARTBEAT says.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AutopilotStatus {
    pub armed: bool,
    pub mode: Mode,
    /// The mode is the one this daemon flies in.
    pub offboard: bool,
    pub mode_name: &'static str,
    /// Receive time of the HEARTBEAT, s since the daemon started (`-inf` before the first).
    pub t: f64,
    /// The autopilot's system id (learned from its HEARTBEAT).
    pub system: u8,
    pub component: u8,
}

impl AutopilotStatus {
    pub const UNKNOWN: AutopilotStatus = AutopilotStatus {
        armed: false,
        mode: Mode { main: 0, sub: 0 },
        offboard: false,
        mode_name: "unknown",
        t: f64::NEG_INFINITY,
        system: 0,
        component: 0,
    };
}

/// One flight stack's conventions.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Profile {
    pub stack: FlightStack,
    pub ardupilot_guided: ArdupilotGuidedMode,
    pub handover: HandoverMode,
}

impl Profile {
    pub fn px4() -> Self {
        Self {
            stack: FlightStack::Px4,
            ardupilot_guided: ArdupilotGuidedMode::GuidedNogps,
            handover: HandoverMode::Land,
        }
    }

    pub fn ardupilot(guided: ArdupilotGuidedMode) -> Self {
        Self {
            stack: FlightStack::Ardupilot,
            ardupilot_guided: guided,
            handover: HandoverMode::Land,
        }
    }

    /// The mode in which the autopilot follows our SET_ATTITUDE_TARGET.
    pub fn offboard_mode(&self) -> Mode {
        match (self.stack, self.ardupilot_guided) {
            (FlightStack::Px4, _) => px4::OFFBOARD,
            (FlightStack::Ardupilot, ArdupilotGuidedMode::Guided) => ardupilot::GUIDED,
            (FlightStack::Ardupilot, ArdupilotGuidedMode::GuidedNogps) => ardupilot::GUIDED_NOGPS,
        }
    }

    /// The mode to request when handing the vehicle back, if any.
    pub fn handover_mode(&self) -> Option<Mode> {
        match (self.stack, self.handover) {
            (_, HandoverMode::None) => None,
            (FlightStack::Px4, HandoverMode::Land) => Some(px4::AUTO_LAND),
            (FlightStack::Px4, HandoverMode::Hold) => Some(px4::AUTO_LOITER),
            (FlightStack::Ardupilot, HandoverMode::Land) => Some(ardupilot::LAND),
            (FlightStack::Ardupilot, HandoverMode::Hold) => Some(ardupilot::LOITER),
        }
    }

    /// The autopilot HEARTBEAT's custom_mode for `m`.
    pub fn encode_custom_mode(&self, m: Mode) -> u32 {
        match self.stack {
            FlightStack::Px4 => ((m.main as u32) << 16) | ((m.sub as u32) << 24),
            FlightStack::Ardupilot => m.main as u32,
        }
    }

    pub fn decode_custom_mode(&self, custom_mode: u32) -> Mode {
        match self.stack {
            FlightStack::Px4 => Mode {
                main: ((custom_mode >> 16) & 0xff) as u8,
                sub: ((custom_mode >> 24) & 0xff) as u8,
            },
            FlightStack::Ardupilot => Mode {
                main: custom_mode.min(255) as u8,
                sub: 0,
            },
        }
    }

    /// A mode's name as the stack's ground stations show it.
    pub fn mode_name(&self, m: Mode) -> &'static str {
        match self.stack {
            FlightStack::Px4 => match (m.main, m.sub) {
                (1, _) => "MANUAL",
                (2, _) => "ALTCTL",
                (3, _) => "POSCTL",
                (4, 1) => "AUTO.READY",
                (4, 2) => "AUTO.TAKEOFF",
                (4, 3) => "AUTO.LOITER",
                (4, 4) => "AUTO.MISSION",
                (4, 5) => "AUTO.RTL",
                (4, 6) => "AUTO.LAND",
                (4, _) => "AUTO",
                (5, _) => "ACRO",
                (6, _) => "OFFBOARD",
                (7, _) => "STABILIZED",
                (8, _) => "RATTITUDE",
                _ => "unknown",
            },
            FlightStack::Ardupilot => match m.main {
                0 => "STABILIZE",
                1 => "ACRO",
                2 => "ALT_HOLD",
                3 => "AUTO",
                4 => "GUIDED",
                5 => "LOITER",
                6 => "RTL",
                9 => "LAND",
                16 => "POSHOLD",
                17 => "BRAKE",
                20 => "GUIDED_NOGPS",
                _ => "unknown",
            },
        }
    }

    /// The autopilot kind its HEARTBEAT should announce (others are refused at start).
    pub fn autopilot(&self) -> MavAutopilot {
        match self.stack {
            FlightStack::Px4 => MavAutopilot::MAV_AUTOPILOT_PX4,
            FlightStack::Ardupilot => MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA,
        }
    }

    /// Read the autopilot's HEARTBEAT received at `t` from `(system, component)`.
    pub fn status(
        &self,
        hb: &HEARTBEAT_DATA,
        t: f64,
        system: u8,
        component: u8,
    ) -> AutopilotStatus {
        let custom = hb
            .base_mode
            .contains(MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED);
        let mode = if custom {
            self.decode_custom_mode(hb.custom_mode)
        } else {
            Mode { main: 0, sub: 0 }
        };
        let off = self.offboard_mode();
        AutopilotStatus {
            armed: hb
                .base_mode
                .contains(MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED),
            mode,
            offboard: custom
                && mode.main == off.main
                && (self.stack == FlightStack::Ardupilot || mode.sub == off.sub),
            mode_name: if custom {
                self.mode_name(mode)
            } else {
                "unknown"
            },
            t,
            system,
            component,
        }
    }

    /// MAV_CMD_DO_SET_MODE for `m`.
    pub fn set_mode(&self, m: Mode, target: (u8, u8)) -> COMMAND_LONG_DATA {
        let (p2, p3) = match self.stack {
            FlightStack::Px4 => (m.main as f32, m.sub as f32),
            FlightStack::Ardupilot => (m.main as f32, 0.0),
        };
        command(
            MavCmd::MAV_CMD_DO_SET_MODE,
            [
                MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED.bits() as f32,
                p2,
                p3,
                0.0,
                0.0,
                0.0,
                0.0,
            ],
            target,
        )
    }

    /// MAV_CMD_COMPONENT_ARM_DISARM; `force` disarms even in flight (the operator kill).
    pub fn arm(&self, arm: bool, force: bool, target: (u8, u8)) -> COMMAND_LONG_DATA {
        let p2 = if force { FORCE_DISARM_MAGIC } else { 0.0 };
        command(
            MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
            [if arm { 1.0 } else { 0.0 }, p2, 0.0, 0.0, 0.0, 0.0, 0.0],
            target,
        )
    }
}

/// A COMMAND_LONG to `(system, component)`.
pub fn command(cmd: MavCmd, p: [f32; 7], target: (u8, u8)) -> COMMAND_LONG_DATA {
    COMMAND_LONG_DATA {
        param1: p[0],
        param2: p[1],
        param3: p[2],
        param4: p[3],
        param5: p[4],
        param6: p[5],
        param7: p[6],
        command: cmd,
        target_system: target.0,
        target_component: target.1,
        confirmation: 0,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use mavlink::dialects::common::{MavState, MavType};

    fn hb(base: MavModeFlag, custom_mode: u32) -> HEARTBEAT_DATA {
        HEARTBEAT_DATA {
            custom_mode,
            mavtype: MavType::MAV_TYPE_QUADROTOR,
            autopilot: MavAutopilot::MAV_AUTOPILOT_PX4,
            base_mode: base,
            system_status: MavState::MAV_STATE_ACTIVE,
            mavlink_version: 3,
        }
    }

    #[test]
    fn px4_offboard_is_main_mode_6_in_bits_16_to_23() {
        let p = Profile::px4();
        assert_eq!(p.encode_custom_mode(px4::OFFBOARD), 6 << 16);
        assert_eq!(p.encode_custom_mode(px4::AUTO_LAND), (4 << 16) | (6 << 24));
        let base = MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
            | MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED;
        let s = p.status(&hb(base, 6 << 16), 1.0, 1, 1);
        assert!(s.armed && s.offboard);
        assert_eq!(s.mode_name, "OFFBOARD");
        let s = p.status(&hb(base, (4 << 16) | (6 << 24)), 1.0, 1, 1);
        assert!(!s.offboard);
        assert_eq!(s.mode_name, "AUTO.LAND");
        // custom mode bits mean nothing without the custom-mode flag
        let s = p.status(&hb(MavModeFlag::empty(), 6 << 16), 1.0, 1, 1);
        assert!(!s.offboard && !s.armed);
    }

    #[test]
    fn px4_set_mode_command_carries_base_main_and_sub() {
        let c = Profile::px4().set_mode(px4::AUTO_LAND, (1, 1));
        assert_eq!(c.command, MavCmd::MAV_CMD_DO_SET_MODE);
        assert_eq!((c.param1, c.param2, c.param3), (1.0, 4.0, 6.0));
        assert_eq!((c.target_system, c.target_component), (1, 1));
    }

    #[test]
    fn ardupilot_modes_are_plain_numbers() {
        let p = Profile::ardupilot(ArdupilotGuidedMode::GuidedNogps);
        assert_eq!(p.offboard_mode(), ardupilot::GUIDED_NOGPS);
        assert_eq!(p.encode_custom_mode(ardupilot::GUIDED_NOGPS), 20);
        let c = p.set_mode(ardupilot::GUIDED_NOGPS, (1, 1));
        assert_eq!((c.param1, c.param2, c.param3), (1.0, 20.0, 0.0));
        let s = p.status(
            &hb(MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 20),
            0.0,
            1,
            1,
        );
        assert!(s.offboard && !s.armed);
        assert_eq!(s.mode_name, "GUIDED_NOGPS");
        let g = Profile::ardupilot(ArdupilotGuidedMode::Guided);
        assert!(
            !g.status(
                &hb(MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 20),
                0.0,
                1,
                1
            )
            .offboard
        );
        assert_eq!(g.handover_mode(), Some(ardupilot::LAND));
    }

    #[test]
    fn force_disarm_uses_the_magic_number() {
        let c = Profile::px4().arm(false, true, (1, 1));
        assert_eq!(c.command, MavCmd::MAV_CMD_COMPONENT_ARM_DISARM);
        assert_eq!((c.param1, c.param2), (0.0, 21196.0));
        let c = Profile::px4().arm(true, false, (1, 1));
        assert_eq!((c.param1, c.param2), (1.0, 0.0));
    }
}
