//! What differs between PX4 and ArduPilot for an offboard controller, on top of the shared
//! MAVLink mapping ([`crate::link::mavlink`], which both the daemon and the SITL use for
//! the numbers): which mode means "the companion computer flies" (PX4 OFFBOARD; ArduCopter
//! GUIDED or GUIDED_NOGPS, which read SET_ATTITUDE_TARGET thrust as thrust only with
//! GUID_OPTIONS bit 3), which mode the vehicle is handed back in, and what the autopilot's
//! HEARTBEAT says. Pure functions, unit-tested without a socket.

use crate::link::mavlink::command::{arm_disarm, set_mode_command};
use crate::link::mavlink::modes::{
    parse_heartbeat, AutopilotKind, CopterMode, FlightMode, Px4Mode,
};
use crate::link::streams::Readiness;
use mavlink::dialects::common::{MavMessage, COMMAND_LONG_DATA, HEARTBEAT_DATA};
use serde::{Deserialize, Serialize};

/// ArduPilot's mode for offboard attitude/thrust setpoints.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ArdupilotGuidedMode {
    Guided,
    GuidedNogps,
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

/// What the autopilot's HEARTBEAT says, with its receive time.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AutopilotStatus {
    pub armed: bool,
    pub mode: Option<FlightMode>,
    /// The mode is the one this daemon flies in.
    pub offboard: bool,
    pub mode_name: &'static str,
    /// Receive time of the HEARTBEAT, wall s since the daemon started (`-inf` before the first).
    pub t: f64,
    /// Receive time of the newest frame of any kind from the autopilot (the link's age).
    pub link_t: f64,
    /// The autopilot's MAVLink ids.
    pub system: u8,
    pub component: u8,
    /// Whether the state streams run at `[link.streams]` rates ([`super::streams`]).
    pub streams: Readiness,
    /// Measured period of the state stream, s (`NaN` until measured).
    pub state_period_s: f64,
}

impl AutopilotStatus {
    pub const UNKNOWN: AutopilotStatus = AutopilotStatus {
        armed: false,
        mode: None,
        offboard: false,
        mode_name: "unknown",
        t: f64::NEG_INFINITY,
        link_t: f64::NEG_INFINITY,
        system: 0,
        component: 0,
        streams: Readiness::Pending,
        state_period_s: f64::NAN,
    };
}

/// One flight stack's conventions as this daemon uses them.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Profile {
    pub kind: AutopilotKind,
    pub ardupilot_guided: ArdupilotGuidedMode,
    pub handover: HandoverMode,
}

/// Why a HEARTBEAT is not the autopilot we fly.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum NotOurs {
    /// A ground station, another companion, a camera...
    NotAnAutopilot,
    /// An autopilot of the other stack (the config names the wrong one).
    OtherStack(AutopilotKind),
}

impl Profile {
    pub fn new(kind: AutopilotKind, guided: ArdupilotGuidedMode, handover: HandoverMode) -> Self {
        Self {
            kind,
            ardupilot_guided: guided,
            handover,
        }
    }

    /// The mode in which the autopilot follows our SET_ATTITUDE_TARGET.
    pub fn offboard_mode(&self) -> FlightMode {
        match (self.kind, self.ardupilot_guided) {
            (AutopilotKind::Px4, _) => FlightMode::Px4(Px4Mode::Offboard),
            (AutopilotKind::Ardupilot, ArdupilotGuidedMode::Guided) => {
                FlightMode::Copter(CopterMode::Guided)
            }
            (AutopilotKind::Ardupilot, ArdupilotGuidedMode::GuidedNogps) => {
                FlightMode::Copter(CopterMode::GuidedNoGps)
            }
        }
    }

    /// The mode to request when handing the vehicle back, if any.
    pub fn handover_mode(&self) -> Option<FlightMode> {
        match (self.kind, self.handover) {
            (_, HandoverMode::None) => None,
            (AutopilotKind::Px4, HandoverMode::Land) => Some(FlightMode::Px4(Px4Mode::AutoLand)),
            (AutopilotKind::Px4, HandoverMode::Hold) => Some(FlightMode::Px4(Px4Mode::AutoLoiter)),
            (AutopilotKind::Ardupilot, HandoverMode::Land) => {
                Some(FlightMode::Copter(CopterMode::Land))
            }
            (AutopilotKind::Ardupilot, HandoverMode::Hold) => {
                Some(FlightMode::Copter(CopterMode::Loiter))
            }
        }
    }

    /// Read a HEARTBEAT received at `t` from `(system, component)`.
    pub fn status(
        &self,
        hb: &HEARTBEAT_DATA,
        t: f64,
        system: u8,
        component: u8,
    ) -> Result<AutopilotStatus, NotOurs> {
        let v = parse_heartbeat(hb).ok_or(NotOurs::NotAnAutopilot)?;
        if v.autopilot != self.kind {
            return Err(NotOurs::OtherStack(v.autopilot));
        }
        Ok(AutopilotStatus {
            armed: v.armed,
            mode: Some(v.mode),
            offboard: v.mode == self.offboard_mode(),
            mode_name: v.mode.name(),
            t,
            link_t: t,
            system,
            component,
            streams: Readiness::Pending,
            state_period_s: f64::NAN,
        })
    }

    /// PX4 with the defaults (hand over by landing).
    pub fn px4() -> Self {
        Self::new(
            AutopilotKind::Px4,
            ArdupilotGuidedMode::GuidedNogps,
            HandoverMode::Land,
        )
    }

    /// MAV_CMD_DO_SET_MODE for `m`.
    pub fn set_mode(&self, m: FlightMode, target: (u8, u8)) -> COMMAND_LONG_DATA {
        long(set_mode_command(m, target.0, target.1))
    }

    /// MAV_CMD_COMPONENT_ARM_DISARM; `force` disarms even in flight (the operator kill).
    pub fn arm(&self, arm: bool, force: bool, target: (u8, u8)) -> COMMAND_LONG_DATA {
        long(arm_disarm(arm, force, target.0, target.1))
    }
}

/// The payload of a COMMAND_LONG built by the shared mapping (which builds nothing else; a
/// default command would be ignored by the autopilot rather than crash the daemon).
fn long(m: MavMessage) -> COMMAND_LONG_DATA {
    match m {
        MavMessage::COMMAND_LONG(d) => d,
        _ => COMMAND_LONG_DATA::default(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::link::mavlink::modes::heartbeat;
    use mavlink::dialects::common::{MavCmd, MavState};

    fn hb(mode: FlightMode, armed: bool) -> HEARTBEAT_DATA {
        match heartbeat(mode, armed, MavState::MAV_STATE_ACTIVE) {
            MavMessage::HEARTBEAT(h) => h,
            _ => unreachable!(),
        }
    }

    #[test]
    fn px4_offboard_is_recognised_and_other_modes_are_not() {
        let p = Profile::new(
            AutopilotKind::Px4,
            ArdupilotGuidedMode::GuidedNogps,
            HandoverMode::Land,
        );
        let s = p
            .status(&hb(FlightMode::Px4(Px4Mode::Offboard), true), 1.0, 1, 1)
            .unwrap();
        assert!(s.armed && s.offboard);
        assert_eq!(s.mode_name, "OFFBOARD");
        let s = p
            .status(&hb(FlightMode::Px4(Px4Mode::AutoLand), true), 1.0, 1, 1)
            .unwrap();
        assert!(!s.offboard);
        assert_eq!(p.handover_mode(), Some(FlightMode::Px4(Px4Mode::AutoLand)));
        let c = p.set_mode(FlightMode::Px4(Px4Mode::AutoLand), (1, 1));
        assert_eq!(c.command, MavCmd::MAV_CMD_DO_SET_MODE);
        assert_eq!((c.param1, c.param2, c.param3), (1.0, 4.0, 6.0));
    }

    #[test]
    fn ardupilot_guided_flavour_is_configurable_and_the_wrong_stack_is_named() {
        let nogps = Profile::new(
            AutopilotKind::Ardupilot,
            ArdupilotGuidedMode::GuidedNogps,
            HandoverMode::Hold,
        );
        let guided = Profile::new(
            AutopilotKind::Ardupilot,
            ArdupilotGuidedMode::Guided,
            HandoverMode::Land,
        );
        let h = hb(FlightMode::Copter(CopterMode::GuidedNoGps), false);
        assert!(nogps.status(&h, 0.0, 1, 1).unwrap().offboard);
        assert!(!guided.status(&h, 0.0, 1, 1).unwrap().offboard);
        assert_eq!(
            nogps.handover_mode(),
            Some(FlightMode::Copter(CopterMode::Loiter))
        );
        let px4 = Profile::new(
            AutopilotKind::Px4,
            ArdupilotGuidedMode::GuidedNogps,
            HandoverMode::None,
        );
        assert_eq!(
            px4.status(&h, 0.0, 1, 1),
            Err(NotOurs::OtherStack(AutopilotKind::Ardupilot))
        );
        assert_eq!(px4.handover_mode(), None);
    }

    #[test]
    fn force_disarm_uses_the_magic_number() {
        let p = Profile::new(
            AutopilotKind::Px4,
            ArdupilotGuidedMode::GuidedNogps,
            HandoverMode::Land,
        );
        let c = p.arm(false, true, (1, 1));
        assert_eq!(c.command, MavCmd::MAV_CMD_COMPONENT_ARM_DISARM);
        assert_eq!((c.param1, c.param2), (0.0, 21196.0));
    }
}
