//! Which flight stack is at the other end (or emulated), its flight modes in its own encoding
//! (PX4's main and sub mode, ArduCopter's mode number), and HEARTBEAT both ways: the
//! autopilot's (built by the emulator, read by the daemon) and the daemon's own.

use mavlink::dialects::common::*;
use serde::{Deserialize, Serialize};
use std::fmt;

/// Which flight stack the other end is (or the SITL emulates).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum AutopilotKind {
    Px4,
    Ardupilot,
}

impl AutopilotKind {
    pub fn name(self) -> &'static str {
        match self {
            AutopilotKind::Px4 => "px4",
            AutopilotKind::Ardupilot => "ardupilot",
        }
    }

    pub fn mav_autopilot(self) -> MavAutopilot {
        match self {
            AutopilotKind::Px4 => MavAutopilot::MAV_AUTOPILOT_PX4,
            AutopilotKind::Ardupilot => MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA,
        }
    }

    pub fn from_mav_autopilot(a: MavAutopilot) -> Option<Self> {
        match a {
            MavAutopilot::MAV_AUTOPILOT_PX4 => Some(AutopilotKind::Px4),
            MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA => Some(AutopilotKind::Ardupilot),
            _ => None,
        }
    }

    /// The custom mode in which external attitude/rate setpoints are flown.
    pub fn offboard_mode(self) -> FlightMode {
        match self {
            AutopilotKind::Px4 => FlightMode::Px4(Px4Mode::Offboard),
            AutopilotKind::Ardupilot => FlightMode::Copter(CopterMode::GuidedNoGps),
        }
    }

    pub fn decode_mode(self, custom_mode: u32) -> FlightMode {
        match self {
            AutopilotKind::Px4 => FlightMode::Px4(Px4Mode::from_custom_mode(custom_mode)),
            AutopilotKind::Ardupilot => FlightMode::Copter(CopterMode::from_number(custom_mode)),
        }
    }
}

impl std::str::FromStr for AutopilotKind {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "px4" => Ok(AutopilotKind::Px4),
            "ardupilot" | "arducopter" => Ok(AutopilotKind::Ardupilot),
            _ => Err(format!("unknown profile {s:?}; allowed: px4, ardupilot")),
        }
    }
}

/// PX4 flight modes (px4_custom_mode.h): main mode, and for AUTO a sub mode.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Px4Mode {
    Manual,
    Altctl,
    Posctl,
    AutoReady,
    AutoTakeoff,
    AutoLoiter,
    AutoMission,
    AutoRtl,
    AutoLand,
    Acro,
    Offboard,
    Stabilized,
    Other { main: u8, sub: u8 },
}

impl Px4Mode {
    pub const MAIN_MANUAL: u8 = 1;
    pub const MAIN_ALTCTL: u8 = 2;
    pub const MAIN_POSCTL: u8 = 3;
    pub const MAIN_AUTO: u8 = 4;
    pub const MAIN_ACRO: u8 = 5;
    pub const MAIN_OFFBOARD: u8 = 6;
    pub const MAIN_STABILIZED: u8 = 7;
    pub const SUB_AUTO_READY: u8 = 1;
    pub const SUB_AUTO_TAKEOFF: u8 = 2;
    pub const SUB_AUTO_LOITER: u8 = 3;
    pub const SUB_AUTO_MISSION: u8 = 4;
    pub const SUB_AUTO_RTL: u8 = 5;
    pub const SUB_AUTO_LAND: u8 = 6;

    pub fn from_main_sub(main: u8, sub: u8) -> Self {
        match (main, sub) {
            (Self::MAIN_MANUAL, _) => Px4Mode::Manual,
            (Self::MAIN_ALTCTL, _) => Px4Mode::Altctl,
            (Self::MAIN_POSCTL, _) => Px4Mode::Posctl,
            (Self::MAIN_AUTO, Self::SUB_AUTO_READY) => Px4Mode::AutoReady,
            (Self::MAIN_AUTO, Self::SUB_AUTO_TAKEOFF) => Px4Mode::AutoTakeoff,
            (Self::MAIN_AUTO, Self::SUB_AUTO_LOITER) => Px4Mode::AutoLoiter,
            (Self::MAIN_AUTO, Self::SUB_AUTO_MISSION) => Px4Mode::AutoMission,
            (Self::MAIN_AUTO, Self::SUB_AUTO_RTL) => Px4Mode::AutoRtl,
            (Self::MAIN_AUTO, Self::SUB_AUTO_LAND) => Px4Mode::AutoLand,
            (Self::MAIN_ACRO, _) => Px4Mode::Acro,
            (Self::MAIN_OFFBOARD, _) => Px4Mode::Offboard,
            (Self::MAIN_STABILIZED, _) => Px4Mode::Stabilized,
            (main, sub) => Px4Mode::Other { main, sub },
        }
    }

    pub fn main_sub(self) -> (u8, u8) {
        match self {
            Px4Mode::Manual => (Self::MAIN_MANUAL, 0),
            Px4Mode::Altctl => (Self::MAIN_ALTCTL, 0),
            Px4Mode::Posctl => (Self::MAIN_POSCTL, 0),
            Px4Mode::AutoReady => (Self::MAIN_AUTO, Self::SUB_AUTO_READY),
            Px4Mode::AutoTakeoff => (Self::MAIN_AUTO, Self::SUB_AUTO_TAKEOFF),
            Px4Mode::AutoLoiter => (Self::MAIN_AUTO, Self::SUB_AUTO_LOITER),
            Px4Mode::AutoMission => (Self::MAIN_AUTO, Self::SUB_AUTO_MISSION),
            Px4Mode::AutoRtl => (Self::MAIN_AUTO, Self::SUB_AUTO_RTL),
            Px4Mode::AutoLand => (Self::MAIN_AUTO, Self::SUB_AUTO_LAND),
            Px4Mode::Acro => (Self::MAIN_ACRO, 0),
            Px4Mode::Offboard => (Self::MAIN_OFFBOARD, 0),
            Px4Mode::Stabilized => (Self::MAIN_STABILIZED, 0),
            Px4Mode::Other { main, sub } => (main, sub),
        }
    }

    /// HEARTBEAT.custom_mode: `main_mode << 16 | sub_mode << 24`.
    pub fn custom_mode(self) -> u32 {
        let (m, s) = self.main_sub();
        (m as u32) << 16 | (s as u32) << 24
    }

    pub fn from_custom_mode(c: u32) -> Self {
        Self::from_main_sub(((c >> 16) & 0xFF) as u8, ((c >> 24) & 0xFF) as u8)
    }

    /// The names PX4's shell and QGroundControl use.
    pub fn name(self) -> &'static str {
        match self {
            Px4Mode::Manual => "MANUAL",
            Px4Mode::Altctl => "ALTCTL",
            Px4Mode::Posctl => "POSCTL",
            Px4Mode::AutoReady => "AUTO.READY",
            Px4Mode::AutoTakeoff => "AUTO.TAKEOFF",
            Px4Mode::AutoLoiter => "AUTO.LOITER",
            Px4Mode::AutoMission => "AUTO.MISSION",
            Px4Mode::AutoRtl => "AUTO.RTL",
            Px4Mode::AutoLand => "AUTO.LAND",
            Px4Mode::Acro => "ACRO",
            Px4Mode::Offboard => "OFFBOARD",
            Px4Mode::Stabilized => "STABILIZED",
            Px4Mode::Other { .. } => "UNKNOWN",
        }
    }
}

/// ArduCopter flight modes (the number is HEARTBEAT.custom_mode).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum CopterMode {
    Stabilize,
    Acro,
    AltHold,
    Auto,
    Guided,
    Loiter,
    Rtl,
    Land,
    PosHold,
    Brake,
    GuidedNoGps,
    Other(u32),
}

impl CopterMode {
    pub fn number(self) -> u32 {
        match self {
            CopterMode::Stabilize => 0,
            CopterMode::Acro => 1,
            CopterMode::AltHold => 2,
            CopterMode::Auto => 3,
            CopterMode::Guided => 4,
            CopterMode::Loiter => 5,
            CopterMode::Rtl => 6,
            CopterMode::Land => 9,
            CopterMode::PosHold => 16,
            CopterMode::Brake => 17,
            CopterMode::GuidedNoGps => 20,
            CopterMode::Other(n) => n,
        }
    }

    pub fn from_number(n: u32) -> Self {
        match n {
            0 => CopterMode::Stabilize,
            1 => CopterMode::Acro,
            2 => CopterMode::AltHold,
            3 => CopterMode::Auto,
            4 => CopterMode::Guided,
            5 => CopterMode::Loiter,
            6 => CopterMode::Rtl,
            9 => CopterMode::Land,
            16 => CopterMode::PosHold,
            17 => CopterMode::Brake,
            20 => CopterMode::GuidedNoGps,
            n => CopterMode::Other(n),
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            CopterMode::Stabilize => "STABILIZE",
            CopterMode::Acro => "ACRO",
            CopterMode::AltHold => "ALT_HOLD",
            CopterMode::Auto => "AUTO",
            CopterMode::Guided => "GUIDED",
            CopterMode::Loiter => "LOITER",
            CopterMode::Rtl => "RTL",
            CopterMode::Land => "LAND",
            CopterMode::PosHold => "POSHOLD",
            CopterMode::Brake => "BRAKE",
            CopterMode::GuidedNoGps => "GUIDED_NOGPS",
            CopterMode::Other(_) => "UNKNOWN",
        }
    }
}

/// A flight mode of either stack.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum FlightMode {
    Px4(Px4Mode),
    Copter(CopterMode),
}

impl FlightMode {
    pub fn custom_mode(self) -> u32 {
        match self {
            FlightMode::Px4(m) => m.custom_mode(),
            FlightMode::Copter(m) => m.number(),
        }
    }

    /// Does the stack fly external attitude / rate setpoints in this mode?
    pub fn is_offboard(self) -> bool {
        matches!(
            self,
            FlightMode::Px4(Px4Mode::Offboard)
                | FlightMode::Copter(CopterMode::Guided)
                | FlightMode::Copter(CopterMode::GuidedNoGps)
        )
    }

    pub fn name(self) -> &'static str {
        match self {
            FlightMode::Px4(m) => m.name(),
            FlightMode::Copter(m) => m.name(),
        }
    }

    pub fn autopilot(self) -> AutopilotKind {
        match self {
            FlightMode::Px4(_) => AutopilotKind::Px4,
            FlightMode::Copter(_) => AutopilotKind::Ardupilot,
        }
    }

    /// The base_mode flags the stack sets next to this custom mode (armed flag excluded).
    fn base_flags(self) -> MavModeFlag {
        let custom = MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED;
        let manual = MavModeFlag::MAV_MODE_FLAG_MANUAL_INPUT_ENABLED;
        let stab = MavModeFlag::MAV_MODE_FLAG_STABILIZE_ENABLED;
        let guided = MavModeFlag::MAV_MODE_FLAG_GUIDED_ENABLED;
        let auto = MavModeFlag::MAV_MODE_FLAG_AUTO_ENABLED;
        match self {
            FlightMode::Px4(m) => match m {
                Px4Mode::Manual | Px4Mode::Acro => custom | manual,
                Px4Mode::Stabilized | Px4Mode::Altctl | Px4Mode::Posctl => custom | manual | stab,
                // The recording of real PX4: OFFBOARD sets only CUSTOM_MODE_ENABLED (1, and 129
                // armed), unlike the AUTO modes' 29.
                Px4Mode::Offboard | Px4Mode::Other { .. } => custom,
                _ => custom | auto | stab | guided,
            },
            FlightMode::Copter(m) => match m {
                CopterMode::Guided
                | CopterMode::GuidedNoGps
                | CopterMode::Auto
                | CopterMode::Rtl
                | CopterMode::Land => custom | manual | stab | guided,
                _ => custom | manual | stab,
            },
        }
    }
}

impl fmt::Display for FlightMode {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// What a flight controller's HEARTBEAT says.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VehicleStatus {
    pub autopilot: AutopilotKind,
    pub mode: FlightMode,
    pub armed: bool,
    pub system_status: MavState,
}

/// The flight controller's HEARTBEAT (MAV_TYPE_QUADROTOR).
pub fn heartbeat(mode: FlightMode, armed: bool, system_status: MavState) -> MavMessage {
    let mut base = mode.base_flags();
    if armed {
        base |= MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED;
    }
    MavMessage::HEARTBEAT(HEARTBEAT_DATA {
        custom_mode: mode.custom_mode(),
        mavtype: MavType::MAV_TYPE_QUADROTOR,
        autopilot: mode.autopilot().mav_autopilot(),
        base_mode: base,
        system_status,
        mavlink_version: 3,
    })
}

/// The daemon's HEARTBEAT as an onboard controller (docs/DESIGN.md §11).
pub fn onboard_heartbeat() -> MavMessage {
    MavMessage::HEARTBEAT(HEARTBEAT_DATA {
        custom_mode: 0,
        mavtype: MavType::MAV_TYPE_ONBOARD_CONTROLLER,
        autopilot: MavAutopilot::MAV_AUTOPILOT_INVALID,
        base_mode: MavModeFlag::empty(),
        system_status: MavState::MAV_STATE_ACTIVE,
        mavlink_version: 3,
    })
}

/// A flight controller's status from its HEARTBEAT; `None` for heartbeats of other kinds of
/// systems (ground stations, companions, cameras) and stacks this program does not fly.
pub fn parse_heartbeat(hb: &HEARTBEAT_DATA) -> Option<VehicleStatus> {
    let autopilot = AutopilotKind::from_mav_autopilot(hb.autopilot)?;
    if matches!(
        hb.mavtype,
        MavType::MAV_TYPE_GCS | MavType::MAV_TYPE_ONBOARD_CONTROLLER
    ) {
        return None;
    }
    Some(VehicleStatus {
        autopilot,
        mode: autopilot.decode_mode(hb.custom_mode),
        armed: hb
            .base_mode
            .contains(MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED),
        system_status: hb.system_status,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::link::mavlink::wire;

    #[test]
    fn px4_custom_mode_encoding() {
        assert_eq!(Px4Mode::Offboard.custom_mode(), 6 << 16);
        assert_eq!(Px4Mode::Offboard.custom_mode(), 393216);
        assert_eq!(Px4Mode::AutoLand.custom_mode(), 4 << 16 | 6 << 24);
        assert_eq!(Px4Mode::AutoLoiter.custom_mode(), 4 << 16 | 3 << 24);
        for m in [
            Px4Mode::Manual,
            Px4Mode::Posctl,
            Px4Mode::AutoLoiter,
            Px4Mode::AutoLand,
            Px4Mode::Offboard,
        ] {
            assert_eq!(Px4Mode::from_custom_mode(m.custom_mode()), m);
        }
    }

    #[test]
    fn heartbeat_round_trip_both_stacks() {
        for (mode, armed) in [
            (FlightMode::Px4(Px4Mode::Offboard), true),
            (FlightMode::Px4(Px4Mode::AutoLand), false),
            (FlightMode::Copter(CopterMode::GuidedNoGps), true),
            (FlightMode::Copter(CopterMode::Land), false),
        ] {
            let m = wire(&heartbeat(mode, armed, MavState::MAV_STATE_ACTIVE));
            let MavMessage::HEARTBEAT(hb) = m else {
                panic!()
            };
            let st = parse_heartbeat(&hb).expect("an autopilot");
            assert_eq!(st.mode, mode);
            assert_eq!(st.armed, armed);
            assert_eq!(hb.mavtype, MavType::MAV_TYPE_QUADROTOR);
        }
        let MavMessage::HEARTBEAT(hb) = onboard_heartbeat() else {
            panic!()
        };
        assert!(parse_heartbeat(&hb).is_none());
    }
}
