//! MAVLink messages <-> the program's domain types, as pure functions. Both sides of the wire
//! use this module: the daemon builds setpoints and reads state with it, the SITL emulator
//! reads setpoints and builds state with it, so a mapping error shows up in both at once and is
//! tested once. Frames convert through [`crate::frames`] only.
//!
//! Covered: HEARTBEAT with PX4 (`main_mode << 16 | sub_mode << 24`) and ArduCopter (mode number)
//! custom modes; SET_ATTITUDE_TARGET (body rates FRD + normalised thrust through a
//! [`ThrustCurve`]) per type_mask; ODOMETRY, LOCAL_POSITION_NED, ATTITUDE(_QUATERNION),
//! HIGHRES_IMU <-> [`QuadState`]; COMMAND_LONG / COMMAND_ACK for arming and mode changes;
//! STATUSTEXT with MAVLink 2 chunking; SYS_STATUS, EXTENDED_SYS_STATE, SYSTEM_TIME.

use super::thrust_curve::ThrustCurve;
use crate::frames::{self, NedState};
use crate::physics::{Command, QuadState};
use mavlink::dialects::common::*;
use nalgebra::{UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};
use std::fmt;

/// COMPONENT_ARM_DISARM param2 that forces a disarm in flight (PX4 and ArduPilot): the kill.
pub const FORCE_DISARM_MAGIC: f32 = 21196.0;
/// Component id of an onboard computer (SPEC 8).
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

/// The daemon's HEARTBEAT as an onboard controller (SPEC 8).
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

/// A SET_ATTITUDE_TARGET as the flight controller reads it: each part present unless its
/// type_mask bit says ignore. Rates are body FLU, the attitude body FLU -> world ENU.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AttitudeTarget {
    pub target_system: u8,
    pub target_component: u8,
    pub time_boot_ms: u32,
    pub rates_flu: [Option<f64>; 3],
    /// Normalised thrust 0..1 (values outside are kept; the receiver clamps).
    pub throttle: Option<f64>,
    pub attitude: Option<UnitQuaternion<f64>>,
}

impl AttitudeTarget {
    /// The setpoint SPEC 8 prescribes: rates and thrust, attitude ignored.
    pub fn is_rates_and_thrust(&self) -> bool {
        self.attitude.is_none() && self.throttle.is_some()
    }
}

/// What the daemon's setpoint puts on the wire for `cmd`: normalised thrust through `curve`
/// and body rates FRD (FLU in).
pub fn attitude_target_wire(cmd: &Command<f64>, curve: &ThrustCurve) -> (f32, [f32; 3]) {
    let r = frames::flu_to_frd(&Vector3::from(cmd.rates));
    (
        curve.throttle(cmd.thrust) as f32,
        [r.x as f32, r.y as f32, r.z as f32],
    )
}

/// The daemon's setpoint from its wire values ([`attitude_target_wire`]): type_mask =
/// ATTITUDE_IGNORE, q = identity.
pub fn set_attitude_target(
    thrust: f32,
    rates_frd: [f32; 3],
    target_system: u8,
    target_component: u8,
    time_boot_ms: u32,
) -> MavMessage {
    MavMessage::SET_ATTITUDE_TARGET(SET_ATTITUDE_TARGET_DATA {
        time_boot_ms,
        q: [1.0, 0.0, 0.0, 0.0],
        body_roll_rate: rates_frd[0],
        body_pitch_rate: rates_frd[1],
        body_yaw_rate: rates_frd[2],
        thrust,
        target_system,
        target_component,
        type_mask: AttitudeTargetTypemask::ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE,
        thrust_body: [0.0; 3],
    })
}

/// The daemon's setpoint for `cmd`: body rates (FLU in, FRD on the wire) and thrust through
/// `curve`, type_mask = ATTITUDE_IGNORE, q = identity.
pub fn set_attitude_target_rates(
    cmd: &Command<f64>,
    curve: &ThrustCurve,
    target_system: u8,
    target_component: u8,
    time_boot_ms: u32,
) -> MavMessage {
    let (thrust, rates) = attitude_target_wire(cmd, curve);
    set_attitude_target(thrust, rates, target_system, target_component, time_boot_ms)
}

/// Read a SET_ATTITUDE_TARGET per its type_mask. Non-finite used fields or a broken used
/// quaternion are errors (a controller that sends NaN must not fly).
pub fn parse_set_attitude_target(m: &SET_ATTITUDE_TARGET_DATA) -> Result<AttitudeTarget, MapError> {
    const MSG: &str = "SET_ATTITUDE_TARGET";
    let mask = m.type_mask;
    let rate = |bit: AttitudeTargetTypemask, v: f32, field: &'static str| {
        if mask.contains(bit) {
            Ok(None)
        } else if v.is_finite() {
            Ok(Some(v as f64))
        } else {
            Err(MapError::NonFinite {
                message: MSG,
                field,
            })
        }
    };
    let p = rate(
        AttitudeTargetTypemask::ATTITUDE_TARGET_TYPEMASK_BODY_ROLL_RATE_IGNORE,
        m.body_roll_rate,
        "body_roll_rate",
    )?;
    let q = rate(
        AttitudeTargetTypemask::ATTITUDE_TARGET_TYPEMASK_BODY_PITCH_RATE_IGNORE,
        m.body_pitch_rate,
        "body_pitch_rate",
    )?;
    let r = rate(
        AttitudeTargetTypemask::ATTITUDE_TARGET_TYPEMASK_BODY_YAW_RATE_IGNORE,
        m.body_yaw_rate,
        "body_yaw_rate",
    )?;
    // FRD -> FLU per axis: x kept, y and z negated.
    let rates_flu = [p, q.map(|v| -v), r.map(|v| -v)];
    let throttle = rate(
        AttitudeTargetTypemask::ATTITUDE_TARGET_TYPEMASK_THROTTLE_IGNORE,
        m.thrust,
        "thrust",
    )?;
    let attitude =
        if mask.contains(AttitudeTargetTypemask::ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE) {
            None
        } else {
            let q = frames::quat_from_wxyz(m.q.map(|x| x as f64))
                .ok_or(MapError::BadQuaternion { message: MSG })?;
            Some(frames::quat_ned_frd_to_enu_flu(&q))
        };
    Ok(AttitudeTarget {
        target_system: m.target_system,
        target_component: m.target_component,
        time_boot_ms: m.time_boot_ms,
        rates_flu,
        throttle,
        attitude,
    })
}

/// A rates + thrust setpoint as a physics command through `curve` (ignored rate axes are 0).
pub fn command_from_target(t: &AttitudeTarget, curve: &ThrustCurve) -> Option<Command<f64>> {
    let u = t.throttle?;
    Some(Command {
        thrust: curve.thrust(u),
        rates: t.rates_flu.map(|r| r.unwrap_or(0.0)),
    })
}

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

fn v3f(v: &Vector3<f64>) -> [f32; 3] {
    [v.x as f32, v.y as f32, v.z as f32]
}

/// ODOMETRY (#331) the way PX4 sends it: pose in MAV_FRAME_LOCAL_NED, velocity and rates in
/// MAV_FRAME_BODY_FRD, covariances unknown. `estimator` says who produced it (the FC's
/// estimator, or a mocap pose forwarded by the daemon).
pub fn odometry(s: &QuadState, time_usec: u64, estimator: MavEstimatorType) -> MavMessage {
    let n = NedState::from_enu(s);
    let v_body = n.q.inverse_transform_vector(&n.v);
    let q = frames::quat_to_wxyz(&n.q).map(|x| x as f32);
    let mut cov = [0.0f32; 21];
    cov[0] = f32::NAN;
    let p = v3f(&n.p);
    let vb = v3f(&v_body);
    let w = v3f(&n.omega);
    MavMessage::ODOMETRY(ODOMETRY_DATA {
        time_usec,
        x: p[0],
        y: p[1],
        z: p[2],
        q,
        vx: vb[0],
        vy: vb[1],
        vz: vb[2],
        rollspeed: w[0],
        pitchspeed: w[1],
        yawspeed: w[2],
        pose_covariance: cov,
        velocity_covariance: cov,
        frame_id: MavFrame::MAV_FRAME_LOCAL_NED,
        child_frame_id: MavFrame::MAV_FRAME_BODY_FRD,
        reset_counter: 0,
        estimator_type: estimator,
        quality: 100,
    })
}

/// A [`QuadState`] from ODOMETRY (acceleration zero: ODOMETRY has none; take it from
/// HIGHRES_IMU). Velocity is read in the frame `child_frame_id` names.
pub fn state_from_odometry(m: &ODOMETRY_DATA) -> Result<QuadState, MapError> {
    const MSG: &str = "ODOMETRY";
    finite(
        MSG,
        &[
            ("x", m.x),
            ("y", m.y),
            ("z", m.z),
            ("vx", m.vx),
            ("vy", m.vy),
            ("vz", m.vz),
            ("rollspeed", m.rollspeed),
            ("pitchspeed", m.pitchspeed),
            ("yawspeed", m.yawspeed),
        ],
    )?;
    if !matches!(
        m.frame_id,
        MavFrame::MAV_FRAME_LOCAL_NED | MavFrame::MAV_FRAME_LOCAL_FRD
    ) {
        return Err(MapError::UnsupportedFrame {
            message: MSG,
            frame: m.frame_id,
        });
    }
    let q = frames::quat_from_wxyz(m.q.map(|x| x as f64))
        .ok_or(MapError::BadQuaternion { message: MSG })?;
    let v = Vector3::new(m.vx as f64, m.vy as f64, m.vz as f64);
    let v_ned = match m.child_frame_id {
        MavFrame::MAV_FRAME_BODY_FRD => q * v,
        MavFrame::MAV_FRAME_LOCAL_NED | MavFrame::MAV_FRAME_LOCAL_FRD => v,
        other => {
            return Err(MapError::UnsupportedFrame {
                message: MSG,
                frame: other,
            })
        }
    };
    Ok(NedState {
        t: m.time_usec as f64 * 1e-6,
        p: Vector3::new(m.x as f64, m.y as f64, m.z as f64),
        v: v_ned,
        q,
        omega: Vector3::new(m.rollspeed as f64, m.pitchspeed as f64, m.yawspeed as f64),
        acc: Vector3::zeros(),
    }
    .to_enu())
}

pub fn local_position_ned(s: &QuadState, time_boot_ms: u32) -> MavMessage {
    let n = NedState::from_enu(s);
    let p = v3f(&n.p);
    let v = v3f(&n.v);
    MavMessage::LOCAL_POSITION_NED(LOCAL_POSITION_NED_DATA {
        time_boot_ms,
        x: p[0],
        y: p[1],
        z: p[2],
        vx: v[0],
        vy: v[1],
        vz: v[2],
    })
}

pub fn attitude_quaternion(s: &QuadState, time_boot_ms: u32) -> MavMessage {
    let n = NedState::from_enu(s);
    let q = frames::quat_to_wxyz(&n.q).map(|x| x as f32);
    let w = v3f(&n.omega);
    MavMessage::ATTITUDE_QUATERNION(ATTITUDE_QUATERNION_DATA {
        time_boot_ms,
        q1: q[0],
        q2: q[1],
        q3: q[2],
        q4: q[3],
        rollspeed: w[0],
        pitchspeed: w[1],
        yawspeed: w[2],
        repr_offset_q: [0.0; 4],
    })
}

pub fn attitude(s: &QuadState, time_boot_ms: u32) -> MavMessage {
    let n = NedState::from_enu(s);
    let [roll, pitch, yaw] = frames::euler_ned_frd(&n.q);
    let w = v3f(&n.omega);
    MavMessage::ATTITUDE(ATTITUDE_DATA {
        time_boot_ms,
        roll: roll as f32,
        pitch: pitch as f32,
        yaw: yaw as f32,
        rollspeed: w[0],
        pitchspeed: w[1],
        yawspeed: w[2],
    })
}

/// HIGHRES_IMU: accelerometer specific force and gyro, body FRD (at rest: z = -g).
pub fn highres_imu(s: &QuadState, gravity: f64, time_usec: u64) -> MavMessage {
    let f = v3f(&frames::specific_force_frd(&s.q, &s.acc, gravity));
    let w = v3f(&frames::flu_to_frd(&s.omega));
    MavMessage::HIGHRES_IMU(HIGHRES_IMU_DATA {
        time_usec,
        xacc: f[0],
        yacc: f[1],
        zacc: f[2],
        xgyro: w[0],
        ygyro: w[1],
        zgyro: w[2],
        xmag: 0.0,
        ymag: 0.0,
        zmag: 0.0,
        abs_pressure: 1013.25,
        diff_pressure: 0.0,
        pressure_alt: s.p.z as f32,
        temperature: 20.0,
        fields_updated: HighresImuUpdatedFlags::from_bits_retain(0x3F),
        id: 0,
    })
}

/// Builds a [`QuadState`] from the state messages a flight controller streams: position and
/// velocity (LOCAL_POSITION_NED or ODOMETRY), attitude and rates (ATTITUDE_QUATERNION or
/// ODOMETRY), acceleration (HIGHRES_IMU with the attitude). Bad messages are refused and
/// leave the last good values in place.
#[derive(Debug, Clone)]
pub struct StateAssembler {
    gravity: f64,
    pos: Option<(f64, Vector3<f64>, Vector3<f64>)>,
    att: Option<(f64, UnitQuaternion<f64>, Vector3<f64>)>,
    specific_force_frd: Option<Vector3<f64>>,
}

impl StateAssembler {
    pub fn new(gravity: f64) -> Self {
        Self {
            gravity,
            pos: None,
            att: None,
            specific_force_frd: None,
        }
    }

    /// Take in one message; `Ok(true)` if it updated the state, `Ok(false)` if it was not a
    /// state message.
    pub fn update(&mut self, msg: &MavMessage) -> Result<bool, MapError> {
        match msg {
            MavMessage::ODOMETRY(m) => {
                let s = state_from_odometry(m)?;
                self.pos = Some((s.t, s.p, s.v));
                self.att = Some((s.t, s.q, s.omega));
            }
            MavMessage::LOCAL_POSITION_NED(m) => {
                const MSG: &str = "LOCAL_POSITION_NED";
                finite(
                    MSG,
                    &[
                        ("x", m.x),
                        ("y", m.y),
                        ("z", m.z),
                        ("vx", m.vx),
                        ("vy", m.vy),
                        ("vz", m.vz),
                    ],
                )?;
                let p = Vector3::new(m.x as f64, m.y as f64, m.z as f64);
                let v = Vector3::new(m.vx as f64, m.vy as f64, m.vz as f64);
                self.pos = Some((
                    m.time_boot_ms as f64 * 1e-3,
                    frames::ned_to_enu(&p),
                    frames::ned_to_enu(&v),
                ));
            }
            MavMessage::ATTITUDE_QUATERNION(m) => {
                const MSG: &str = "ATTITUDE_QUATERNION";
                finite(
                    MSG,
                    &[
                        ("rollspeed", m.rollspeed),
                        ("pitchspeed", m.pitchspeed),
                        ("yawspeed", m.yawspeed),
                    ],
                )?;
                let q = frames::quat_from_wxyz([m.q1, m.q2, m.q3, m.q4].map(|x| x as f64))
                    .ok_or(MapError::BadQuaternion { message: MSG })?;
                let w = Vector3::new(m.rollspeed as f64, m.pitchspeed as f64, m.yawspeed as f64);
                self.att = Some((
                    m.time_boot_ms as f64 * 1e-3,
                    frames::quat_ned_frd_to_enu_flu(&q),
                    frames::frd_to_flu(&w),
                ));
            }
            MavMessage::HIGHRES_IMU(m) => {
                finite(
                    "HIGHRES_IMU",
                    &[("xacc", m.xacc), ("yacc", m.yacc), ("zacc", m.zacc)],
                )?;
                self.specific_force_frd =
                    Some(Vector3::new(m.xacc as f64, m.yacc as f64, m.zacc as f64));
            }
            _ => return Ok(false),
        }
        Ok(true)
    }

    /// The state once position and attitude have both been seen; `t` is the newer sample's.
    pub fn state(&self) -> Option<QuadState> {
        let (tp, p, v) = self.pos?;
        let (ta, q, omega) = self.att?;
        let acc = self
            .specific_force_frd
            .map(|f| frames::acc_enu_from_specific_force(&q, &f, self.gravity))
            .unwrap_or_else(Vector3::zeros);
        Some(QuadState {
            t: tp.max(ta),
            p,
            q,
            v,
            omega,
            acc,
        })
    }
}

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

/// STATUSTEXT, split into 50-byte chunks sharing `id` when longer (MAVLink 2 chunking; the
/// last chunk is shorter than 50 bytes, an empty one when the text fills them exactly).
pub fn statustext(severity: MavSeverity, text: &str, id: u16) -> Vec<MavMessage> {
    let bytes = text.as_bytes();
    let one = |chunk: &[u8], id: u16, seq: u8| {
        let mut data = [0u8; 50];
        data[..chunk.len()].copy_from_slice(chunk);
        MavMessage::STATUSTEXT(STATUSTEXT_DATA {
            severity,
            text: data.into(),
            id,
            chunk_seq: seq,
        })
    };
    if bytes.len() <= 50 {
        return vec![one(bytes, 0, 0)];
    }
    let mut out: Vec<MavMessage> = bytes
        .chunks(50)
        .enumerate()
        .map(|(i, c)| one(c, id, i as u8))
        .collect();
    if bytes.len() % 50 == 0 {
        let n = out.len() as u8;
        out.push(one(&[], id, n));
    }
    out
}

/// The text of one STATUSTEXT (invalid UTF-8 replaced, not refused).
pub fn statustext_str(m: &STATUSTEXT_DATA) -> String {
    let raw: &[u8; 50] = &m.text;
    let end = raw.iter().position(|&b| b == 0).unwrap_or(50);
    String::from_utf8_lossy(&raw[..end]).into_owned()
}

pub fn extended_sys_state(landed: MavLandedState) -> MavMessage {
    MavMessage::EXTENDED_SYS_STATE(EXTENDED_SYS_STATE_DATA {
        vtol_state: MavVtolState::MAV_VTOL_STATE_UNDEFINED,
        landed_state: landed,
    })
}

/// SYS_STATUS with the sensors a multicopter has, a battery, and the link's drop rate
/// (percent x 100) and bad-frame count. `ahrs_healthy`: the AHRS bit (MAV_SYS_STATUS_AHRS,
/// which ArduPilot sets present and reports healthy once its EKF runs); `None` leaves it out.
pub fn sys_status(
    voltage_mv: u16,
    battery_percent: i8,
    drop_rate_comm: u16,
    errors_comm: u16,
    ahrs_healthy: Option<bool>,
) -> MavMessage {
    let mut sensors = MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_3D_GYRO
        | MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_3D_ACCEL
        | MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_3D_MAG
        | MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
        | MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
        | MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION;
    let mut health = sensors;
    if let Some(h) = ahrs_healthy {
        sensors |= MavSysStatusSensor::MAV_SYS_STATUS_AHRS;
        if h {
            health |= MavSysStatusSensor::MAV_SYS_STATUS_AHRS;
        }
    }
    MavMessage::SYS_STATUS(SYS_STATUS_DATA {
        onboard_control_sensors_present: sensors,
        onboard_control_sensors_enabled: sensors,
        onboard_control_sensors_health: health,
        load: 200,
        voltage_battery: voltage_mv,
        current_battery: -1,
        drop_rate_comm,
        errors_comm,
        errors_count1: 0,
        errors_count2: 0,
        errors_count3: 0,
        errors_count4: 0,
        battery_remaining: battery_percent,
        onboard_control_sensors_present_extended: MavSysStatusSensorExtended::empty(),
        onboard_control_sensors_enabled_extended: MavSysStatusSensorExtended::empty(),
        onboard_control_sensors_health_extended: MavSysStatusSensorExtended::empty(),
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

/// TIMESYNC (#111). A request has `tc1 = 0` and the sender's time in `ts1`, ns; the answer
/// carries the answerer's time in `tc1` and echoes `ts1`.
pub fn timesync(tc1: i64, ts1: i64, target_system: u8, target_component: u8) -> MavMessage {
    MavMessage::TIMESYNC(TIMESYNC_DATA {
        tc1,
        ts1,
        target_system,
        target_component,
    })
}

pub fn system_time(time_boot_ms: u32) -> MavMessage {
    MavMessage::SYSTEM_TIME(SYSTEM_TIME_DATA {
        time_unix_usec: 0,
        time_boot_ms,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::link::codec::{decode_datagram, Encoder};

    fn state() -> QuadState {
        QuadState {
            t: 2.5,
            p: Vector3::new(1.0, 2.0, 3.0),
            q: UnitQuaternion::from_euler_angles(0.1, -0.2, 0.3),
            v: Vector3::new(0.5, -1.0, 2.0),
            omega: Vector3::new(0.3, -0.2, 0.1),
            acc: Vector3::new(0.2, 0.1, -0.5),
        }
    }

    /// Through bytes and back, as the wire does it.
    fn wire(msg: &MavMessage) -> MavMessage {
        let mut enc = Encoder::new(1, 1);
        let mut buf = Vec::new();
        enc.encode_into(msg, &mut buf);
        let mut out = None;
        decode_datagram(&buf, |f| out = Some(f.msg), |e| panic!("{e}"));
        out.expect("one frame")
    }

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

    #[test]
    fn setpoint_round_trip_flu_frd_and_thrust_curve() {
        let curve = ThrustCurve::from_hover(5.886, 0.3, 0.5);
        let cmd = Command {
            thrust: 7.0,
            rates: [0.5, -1.0, 2.0],
        };
        let m = wire(&set_attitude_target_rates(&cmd, &curve, 1, 1, 40));
        let MavMessage::SET_ATTITUDE_TARGET(sp) = m else {
            panic!()
        };
        // Pitch and yaw flip sign on the wire (FRD).
        assert_eq!(sp.body_pitch_rate, 1.0);
        assert_eq!(sp.body_yaw_rate, -2.0);
        let t = parse_set_attitude_target(&sp).unwrap();
        assert!(t.is_rates_and_thrust());
        let back = command_from_target(&t, &curve).unwrap();
        assert!((back.thrust - 7.0).abs() < 1e-4, "{back:?}");
        for i in 0..3 {
            assert!((back.rates[i] - cmd.rates[i]).abs() < 1e-6);
        }
    }

    #[test]
    fn type_mask_is_honoured_and_nan_refused() {
        let mut sp = SET_ATTITUDE_TARGET_DATA {
            type_mask: AttitudeTargetTypemask::ATTITUDE_TARGET_TYPEMASK_BODY_YAW_RATE_IGNORE
                | AttitudeTargetTypemask::ATTITUDE_TARGET_TYPEMASK_THROTTLE_IGNORE,
            body_yaw_rate: f32::NAN,
            thrust: f32::NAN,
            body_roll_rate: 0.2,
            q: [1.0, 0.0, 0.0, 0.0],
            ..Default::default()
        };
        let t = parse_set_attitude_target(&sp).unwrap();
        assert_eq!(t.rates_flu[2], None);
        assert_eq!(t.throttle, None);
        assert!(t.attitude.is_some(), "attitude not ignored");
        sp.type_mask = AttitudeTargetTypemask::ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE;
        assert!(matches!(
            parse_set_attitude_target(&sp),
            Err(MapError::NonFinite { .. })
        ));
        sp.type_mask = AttitudeTargetTypemask::empty();
        sp.body_yaw_rate = 0.0;
        sp.thrust = 0.5;
        sp.q = [0.0; 4];
        assert!(matches!(
            parse_set_attitude_target(&sp),
            Err(MapError::BadQuaternion { .. })
        ));
    }

    #[test]
    fn odometry_and_split_messages_give_the_same_state() {
        let s = state();
        let mut a = StateAssembler::new(9.81);
        a.update(&wire(&odometry(
            &s,
            2_500_000,
            MavEstimatorType::MAV_ESTIMATOR_TYPE_AUTOPILOT,
        )))
        .unwrap();
        a.update(&wire(&highres_imu(&s, 9.81, 2_500_000))).unwrap();
        let from_odo = a.state().unwrap();
        let mut b = StateAssembler::new(9.81);
        b.update(&wire(&local_position_ned(&s, 2500))).unwrap();
        b.update(&wire(&attitude_quaternion(&s, 2500))).unwrap();
        b.update(&wire(&highres_imu(&s, 9.81, 2_500_000))).unwrap();
        let split = b.state().unwrap();
        for got in [from_odo, split] {
            assert!((got.p - s.p).norm() < 1e-5, "{got:?}");
            assert!((got.v - s.v).norm() < 1e-5);
            assert!(got.q.angle_to(&s.q) < 1e-5);
            assert!((got.omega - s.omega).norm() < 1e-6);
            assert!((got.acc - s.acc).norm() < 1e-4, "{:?}", got.acc);
            assert!((got.t - 2.5).abs() < 1e-9);
        }
    }

    #[test]
    fn odometry_in_world_velocity_frame_and_bad_frames() {
        let s = state();
        let MavMessage::ODOMETRY(mut o) =
            odometry(&s, 0, MavEstimatorType::MAV_ESTIMATOR_TYPE_MOCAP)
        else {
            panic!()
        };
        let n = NedState::from_enu(&s);
        o.child_frame_id = MavFrame::MAV_FRAME_LOCAL_NED;
        o.vx = n.v.x as f32;
        o.vy = n.v.y as f32;
        o.vz = n.v.z as f32;
        let got = state_from_odometry(&o).unwrap();
        assert!((got.v - s.v).norm() < 1e-5);
        o.frame_id = MavFrame::MAV_FRAME_GLOBAL;
        assert!(matches!(
            state_from_odometry(&o),
            Err(MapError::UnsupportedFrame { .. })
        ));
    }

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

    #[test]
    fn statustext_chunks() {
        let short = statustext(MavSeverity::MAV_SEVERITY_CRITICAL, "Arming denied", 3);
        assert_eq!(short.len(), 1);
        let MavMessage::STATUSTEXT(t) = &short[0] else {
            panic!()
        };
        assert_eq!(statustext_str(t), "Arming denied");
        let long = "x".repeat(120);
        let parts = statustext(MavSeverity::MAV_SEVERITY_INFO, &long, 9);
        assert_eq!(parts.len(), 3);
        let text: String = parts
            .iter()
            .map(|m| match wire(m) {
                MavMessage::STATUSTEXT(t) => {
                    assert_eq!(t.id, 9);
                    statustext_str(&t)
                }
                _ => panic!(),
            })
            .collect();
        assert_eq!(text, long);
        assert_eq!(
            statustext(MavSeverity::MAV_SEVERITY_INFO, &"y".repeat(100), 1).len(),
            3
        );
    }
}
