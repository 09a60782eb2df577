//! Commands and requests: COMMAND_LONG (arming, the kill, DO_SET_MODE in each stack's
//! encoding) and its COMMAND_ACK, the deprecated SET_MODE both stacks still obey, and the stream
//! requests the daemon sends (SET_MESSAGE_INTERVAL, ArduPilot's REQUEST_DATA_STREAM).

use super::modes::{AutopilotKind, CopterMode, FlightMode, Px4Mode};
use super::{finite, MapError};
use mavlink::dialects::common::*;

/// COMPONENT_ARM_DISARM param2 that forces a disarm in flight (PX4 and ArduPilot): the kill.
pub const FORCE_DISARM_MAGIC: f32 = 21196.0;

/// A COMMAND_LONG.
pub fn command_long(
    command: MavCmd,
    params: [f32; 7],
    target_system: u8,
    target_component: u8,
    confirmation: u8,
) -> MavMessage {
    MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
        param1: params[0],
        param2: params[1],
        param3: params[2],
        param4: params[3],
        param5: params[4],
        param6: params[5],
        param7: params[6],
        command,
        target_system,
        target_component,
        confirmation,
    })
}

/// MAV_CMD_COMPONENT_ARM_DISARM; `force` sets param2 = 21196 (disarm in flight: the kill).
pub fn arm_disarm(arm: bool, force: bool, target_system: u8, target_component: u8) -> MavMessage {
    let p1 = if arm { 1.0 } else { 0.0 };
    let p2 = if force { FORCE_DISARM_MAGIC } else { 0.0 };
    command_long(
        MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
        [p1, p2, 0.0, 0.0, 0.0, 0.0, 0.0],
        target_system,
        target_component,
        0,
    )
}

/// MAV_CMD_DO_SET_MODE with MAV_MODE_FLAG_CUSTOM_MODE_ENABLED: PX4 takes the main mode in
/// param2 and the sub mode in param3, ArduPilot the mode number in param2.
pub fn set_mode_command(mode: FlightMode, target_system: u8, target_component: u8) -> MavMessage {
    let base = MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED.bits() as f32;
    let (p2, p3) = match mode {
        FlightMode::Px4(m) => {
            let (main, sub) = m.main_sub();
            (main as f32, sub as f32)
        }
        FlightMode::Copter(m) => (m.number() as f32, 0.0),
    };
    command_long(
        MavCmd::MAV_CMD_DO_SET_MODE,
        [base, p2, p3, 0.0, 0.0, 0.0, 0.0],
        target_system,
        target_component,
        0,
    )
}

/// The mode a DO_SET_MODE asks for, read as `kind` reads it.
pub fn parse_set_mode_command(
    kind: AutopilotKind,
    m: &COMMAND_LONG_DATA,
) -> Result<FlightMode, MapError> {
    if m.command != MavCmd::MAV_CMD_DO_SET_MODE {
        return Err(MapError::WrongCommand {
            expected: MavCmd::MAV_CMD_DO_SET_MODE,
            got: m.command,
        });
    }
    finite(
        "COMMAND_LONG",
        &[
            ("param1", m.param1),
            ("param2", m.param2),
            ("param3", m.param3),
        ],
    )?;
    if (m.param1 as u32) & MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED.bits() as u32 == 0 {
        return Err(MapError::NotCustomMode {
            base_mode: m.param1,
        });
    }
    Ok(match kind {
        AutopilotKind::Px4 => {
            FlightMode::Px4(Px4Mode::from_main_sub(m.param2 as u8, m.param3 as u8))
        }
        AutopilotKind::Ardupilot => FlightMode::Copter(CopterMode::from_number(m.param2 as u32)),
    })
}

/// The mode a SET_MODE (#11) message asks for. Deprecated in MAVLink, but ground stations and
/// pymavlink's ArduPilot helpers still send it, and both stacks still obey it.
#[allow(deprecated)]
pub fn parse_set_mode_message(
    kind: AutopilotKind,
    m: &SET_MODE_DATA,
) -> Result<FlightMode, MapError> {
    if !m
        .base_mode
        .contains(MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED)
    {
        return Err(MapError::NotCustomMode {
            base_mode: m.base_mode.bits() as f32,
        });
    }
    Ok(kind.decode_mode(m.custom_mode))
}

pub fn command_ack(
    command: MavCmd,
    result: MavResult,
    target_system: u8,
    target_component: u8,
) -> MavMessage {
    MavMessage::COMMAND_ACK(COMMAND_ACK_DATA {
        command,
        result,
        progress: 0,
        result_param2: 0,
        target_system,
        target_component,
    })
}

/// MAV_CMD_SET_MESSAGE_INTERVAL: stream message `id` at `hz` (param2 is the interval in µs;
/// `hz <= 0` asks to stop it, -1).
pub fn set_message_interval(
    id: u32,
    hz: f64,
    target_system: u8,
    target_component: u8,
) -> COMMAND_LONG_DATA {
    let interval_us = if hz > 0.0 {
        (1e6 / hz).round() as f32
    } else {
        -1.0
    };
    COMMAND_LONG_DATA {
        param1: id as f32,
        param2: interval_us,
        param3: 0.0,
        param4: 0.0,
        param5: 0.0,
        param6: 0.0,
        param7: 0.0,
        command: MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL,
        target_system,
        target_component,
        confirmation: 0,
    }
}

/// REQUEST_DATA_STREAM (#66, deprecated, the fallback ArduPilot still honours): stream the
/// group `stream` at `hz`.
#[allow(deprecated)] // superseded by SET_MESSAGE_INTERVAL, which older ArduPilot lacks
pub fn request_data_stream(
    stream: MavDataStream,
    hz: f64,
    target_system: u8,
    target_component: u8,
) -> MavMessage {
    MavMessage::REQUEST_DATA_STREAM(REQUEST_DATA_STREAM_DATA {
        req_message_rate: hz.round().clamp(1.0, u16::MAX as f64) as u16,
        target_system,
        target_component,
        req_stream_id: stream,
        start_stop: 1,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::link::mavlink::wire;

    #[test]
    fn set_mode_commands_round_trip() {
        for (kind, mode) in [
            (AutopilotKind::Px4, FlightMode::Px4(Px4Mode::Offboard)),
            (AutopilotKind::Px4, FlightMode::Px4(Px4Mode::AutoLand)),
            (
                AutopilotKind::Ardupilot,
                FlightMode::Copter(CopterMode::GuidedNoGps),
            ),
        ] {
            let MavMessage::COMMAND_LONG(c) = wire(&set_mode_command(mode, 1, 1)) else {
                panic!()
            };
            assert_eq!(parse_set_mode_command(kind, &c).unwrap(), mode);
        }
        let MavMessage::COMMAND_LONG(mut c) = arm_disarm(false, true, 1, 1) else {
            panic!()
        };
        assert_eq!(c.param2, 21196.0);
        assert!(matches!(
            parse_set_mode_command(AutopilotKind::Px4, &c),
            Err(MapError::WrongCommand { .. })
        ));
        c.command = MavCmd::MAV_CMD_DO_SET_MODE;
        c.param1 = 0.0;
        assert!(matches!(
            parse_set_mode_command(AutopilotKind::Px4, &c),
            Err(MapError::NotCustomMode { .. })
        ));
    }
}
