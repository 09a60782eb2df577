//! MAVLink messages <-> the program's domain types, as pure functions, one file per idea. Both
//! sides of the wire use these modules: the daemon builds setpoints and reads state with them, the
//! SITL emulator reads setpoints and builds state with them, so a mapping error shows up in both
//! at once and is tested once. Every message either side sends is built here. Frames convert
//! through [`crate::frames`] only.
//!
//! - [`modes`]: which stack ([`modes::AutopilotKind`]), PX4 and ArduCopter flight modes, and
//!   HEARTBEAT both ways (PX4 `main_mode << 16 | sub_mode << 24`, ArduCopter's mode number).
//! - [`setpoint`]: SET_ATTITUDE_TARGET (body rates FRD + normalised thrust through a
//!   [`crate::link::thrust_curve::ThrustCurve`]) per type_mask, both ways.
//! - [`state`]: ODOMETRY, LOCAL_POSITION_NED, ATTITUDE(_QUATERNION), HIGHRES_IMU <->
//!   [`crate::physics::QuadState`], the one state assembler, and the mocap pose the daemon
//!   forwards (ODOMETRY or VISION_POSITION_ESTIMATE).
//! - [`command`]: COMMAND_LONG / COMMAND_ACK for arming and mode changes, SET_MODE, and the
//!   stream requests (SET_MESSAGE_INTERVAL, REQUEST_DATA_STREAM).
//! - [`status`]: STATUSTEXT with MAVLink 2 chunking, SYS_STATUS, EXTENDED_SYS_STATE,
//!   SYSTEM_TIME, TIMESYNC.
//!
//! [`MapError`] is what every parser here refuses with.

pub mod command;
pub mod modes;
pub mod setpoint;
pub mod state;
pub mod status;

use mavlink::dialects::common::{MavCmd, MavFrame};
use modes::AutopilotKind;
use std::fmt;

/// Component id of an onboard computer (docs/DESIGN.md §11).
pub const COMP_ID_ONBOARD_COMPUTER: u8 = 191;
/// Component id of the autopilot.
pub const COMP_ID_AUTOPILOT: u8 = 1;

/// A message that is well-formed MAVLink but cannot mean what the program needs.
#[derive(Debug, Clone, PartialEq)]
pub enum MapError {
    NonFinite {
        message: &'static str,
        field: &'static str,
    },
    BadQuaternion {
        message: &'static str,
    },
    UnsupportedFrame {
        message: &'static str,
        frame: MavFrame,
    },
    NotCustomMode {
        base_mode: f32,
    },
    UnknownMode {
        autopilot: AutopilotKind,
        custom_mode: u32,
    },
    WrongCommand {
        expected: MavCmd,
        got: MavCmd,
    },
}

impl fmt::Display for MapError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            MapError::NonFinite { message, field } => {
                write!(f, "{message}: field {field} is not finite")
            }
            MapError::BadQuaternion { message } => {
                write!(f, "{message}: quaternion is not a unit rotation")
            }
            MapError::UnsupportedFrame { message, frame } => write!(
                f,
                "{message}: frame {frame:?} is not supported (allowed: MAV_FRAME_LOCAL_NED, \
                 MAV_FRAME_LOCAL_FRD, MAV_FRAME_BODY_FRD)"
            ),
            MapError::NotCustomMode { base_mode } => write!(
                f,
                "DO_SET_MODE base mode {base_mode} lacks MAV_MODE_FLAG_CUSTOM_MODE_ENABLED (1)"
            ),
            MapError::UnknownMode {
                autopilot,
                custom_mode,
            } => write!(
                f,
                "custom mode {custom_mode:#x} is not a {autopilot:?} mode"
            ),
            MapError::WrongCommand { expected, got } => {
                write!(f, "expected {expected:?}, got {got:?}")
            }
        }
    }
}

impl std::error::Error for MapError {}

/// `Err(NonFinite)` naming the first of `fields` that is not finite.
fn finite(message: &'static str, fields: &[(&'static str, f32)]) -> Result<(), MapError> {
    for (field, v) in fields {
        if !v.is_finite() {
            return Err(MapError::NonFinite {
                message,
                field: *field,
            });
        }
    }
    Ok(())
}

/// Through bytes and back, as the wire does it (the tests of every mapping file use it).
#[cfg(test)]
fn wire(msg: &mavlink::dialects::common::MavMessage) -> mavlink::dialects::common::MavMessage {
    use crate::link::codec::{decode_datagram, Encoder};
    let mut enc = Encoder::new(1, 1);
    let mut buf = Vec::new();
    enc.encode_into(msg, &mut buf);
    let mut out = None;
    decode_datagram(&buf, |f| out = Some(f.msg), |e| panic!("{e}"));
    out.expect("one frame")
}
