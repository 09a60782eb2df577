//! SET_ATTITUDE_TARGET, the daemon's one setpoint: body rates (FLU in the program, FRD on the
//! wire) and normalised thrust through a [`ThrustCurve`], built by the daemon and read per
//! type_mask by the emulator.

use super::MapError;
use crate::frames;
use crate::link::thrust_curve::ThrustCurve;
use crate::physics::Command;
use mavlink::dialects::common::*;
use nalgebra::{UnitQuaternion, Vector3};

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
    /// The setpoint docs/DESIGN.md §11 prescribes: rates and thrust, attitude ignored.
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
    let rates_flu = frames::frd_to_flu_axes([p, q, r]);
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::link::mavlink::wire;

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
}
