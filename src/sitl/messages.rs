//! Messages only the emulator sends (the daemon never builds them), shaped as real PX4 sends
//! them on its onboard link (`../shared/data/px4_sih_offboard_link.jsonl.gz`): TIMESYNC
//! requests and answers, AUTOPILOT_VERSION, BATTERY_STATUS, ESTIMATOR_STATUS, ALTITUDE,
//! MESSAGE_INTERVAL. The state messages both sides share live in `link::mavlink::state`.

use crate::link::mavlink::status;
use crate::physics::QuadState;
use mavlink::dialects::common::*;

/// Altitude of the emulated home above mean sea level, m (PX4 SIH's default origin is about
/// there: the recording's ALTITUDE says 490.1 m at the start point).
pub const HOME_AMSL_M: f64 = 490.0;

/// The battery every message reports: a full 4S pack.
pub const BATTERY_MV: u16 = 16_200;

/// What AUTOPILOT_VERSION claims. Real PX4 also claims missions (float, int, fence, rally),
/// FTP, SET_POSITION_TARGET_LOCAL_NED and flight termination; the emulator does none of those,
/// so it claims only what it does: the parameter protocol with PX4's bytewise encoding,
/// COMMAND_INT, SET_ATTITUDE_TARGET and MAVLink 2. Each bit is one the recording's PX4 sets
/// (PARAM_FLOAT among them, deprecated in the standard but still set by PX4). ArduPilot claims
/// no parameter encoding (GCS_MAVLINK::capabilities: PARAM_FLOAT, not BYTEWISE or C_CAST; it
/// sends the number as a float), so the ArduPilot profile does not claim BYTEWISE.
#[allow(deprecated)]
pub fn capabilities(kind: crate::link::mavlink::modes::AutopilotKind) -> MavProtocolCapability {
    let common = MavProtocolCapability::MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
        | MavProtocolCapability::MAV_PROTOCOL_CAPABILITY_COMMAND_INT
        | MavProtocolCapability::MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
        | MavProtocolCapability::MAV_PROTOCOL_CAPABILITY_MAVLINK2;
    match kind {
        crate::link::mavlink::modes::AutopilotKind::Px4 => {
            common | MavProtocolCapability::MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
        }
        crate::link::mavlink::modes::AutopilotKind::Ardupilot => common,
    }
}

/// This build's version as PX4 encodes `flight_sw_version`: major << 24 | minor << 16 |
/// patch << 8 | type (255 = official release, what the recording's PX4 reports).
pub fn sw_version() -> u32 {
    let mut parts = env!("CARGO_PKG_VERSION")
        .split(['.', '-', '+'])
        .map(|p| p.parse::<u32>().unwrap_or(0).min(255));
    let mut v = 0u32;
    for shift in [24, 16, 8] {
        v |= parts.next().unwrap_or(0) << shift;
    }
    v | 255
}

/// AUTOPILOT_VERSION (answer to MAV_CMD_REQUEST_MESSAGE 148). `uid` identifies the emulated
/// board (stable per system id).
pub fn autopilot_version(
    system_id: u8,
    kind: crate::link::mavlink::modes::AutopilotKind,
) -> MavMessage {
    let v = sw_version();
    MavMessage::AUTOPILOT_VERSION(AUTOPILOT_VERSION_DATA {
        capabilities: capabilities(kind),
        uid: 0x5150_494c_4f54_0000 | system_id as u64, // "QPILOT" + system id
        flight_sw_version: v,
        middleware_sw_version: v,
        os_sw_version: 0,
        board_version: 1,
        vendor_id: 0,
        product_id: 0,
        flight_custom_version: [0; 8],
        middleware_custom_version: [0; 8],
        os_custom_version: [0; 8],
        uid2: [0; 18],
    })
}

/// The emulator's clock in ns for TIMESYNC; never 0, which would read as a request.
pub fn time_ns(t: f64) -> i64 {
    ((t * 1e9).round() as i64).max(1)
}

/// PX4's own TIMESYNC request (10 Hz): tc1 = 0, ts1 = its time, ns, to everyone.
pub fn timesync_request(t: f64) -> MavMessage {
    status::timesync(0, time_ns(t), 0, 0)
}

/// The answer to a client's TIMESYNC request (tc1 = 0): tc1 = the emulator's time, ns, ts1
/// echoed, addressed to the requester. `None` for a message that is not a request (an answer
/// to the emulator's own requests: nothing to synchronise here).
pub fn timesync_answer(req: &TIMESYNC_DATA, t: f64, sys: u8, comp: u8) -> Option<MavMessage> {
    (req.tc1 == 0).then(|| status::timesync(time_ns(t), req.ts1, sys, comp))
}

/// MESSAGE_INTERVAL (answer to MAV_CMD_GET_MESSAGE_INTERVAL): -1 = off, 0 = no such stream.
pub fn message_interval(message_id: u32, interval_us: i32) -> MavMessage {
    MavMessage::MESSAGE_INTERVAL(MESSAGE_INTERVAL_DATA {
        interval_us,
        message_id: message_id.min(u16::MAX as u32) as u16,
    })
}

/// BATTERY_STATUS as PX4's (a full pack, no current sensor, temperature unknown).
pub fn battery_status() -> MavMessage {
    let mut voltages = [u16::MAX; 10];
    voltages[0] = BATTERY_MV;
    MavMessage::BATTERY_STATUS(BATTERY_STATUS_DATA {
        current_consumed: 0,
        energy_consumed: -1,
        temperature: i16::MAX,
        voltages,
        current_battery: -1,
        id: 0,
        battery_function: MavBatteryFunction::MAV_BATTERY_FUNCTION_ALL,
        mavtype: MavBatteryType::MAV_BATTERY_TYPE_LIPO,
        battery_remaining: 100,
        time_remaining: 0,
        charge_state: MavBatteryChargeState::MAV_BATTERY_CHARGE_STATE_OK,
        voltages_ext: [0; 4],
        mode: MavBatteryMode::MAV_BATTERY_MODE_UNKNOWN,
        fault_bitmask: MavBatteryFault::empty(),
    })
}

/// ESTIMATOR_STATUS: the flags PX4's healthy EKF sets (1023: attitude, velocity, relative and
/// absolute position, heights), small test ratios, and the configured sensor noise as accuracy.
pub fn estimator_status(time_usec: u64, position_std_m: f64) -> MavMessage {
    let acc = position_std_m.max(0.01) as f32;
    MavMessage::ESTIMATOR_STATUS(ESTIMATOR_STATUS_DATA {
        time_usec,
        vel_ratio: 0.0,
        pos_horiz_ratio: 0.0,
        pos_vert_ratio: 0.0,
        mag_ratio: 0.0,
        hagl_ratio: 0.0,
        tas_ratio: 0.0,
        pos_horiz_accuracy: acc,
        pos_vert_accuracy: acc,
        flags: EstimatorStatusFlags::from_bits_truncate(1023),
    })
}

/// ALTITUDE from the estimate: the ground is flat at the home's height, so the height above
/// home is the height above the terrain.
pub fn altitude(s: &QuadState, time_usec: u64) -> MavMessage {
    let up = s.p.z;
    let amsl = (HOME_AMSL_M + up) as f32;
    MavMessage::ALTITUDE(ALTITUDE_DATA {
        time_usec,
        altitude_monotonic: amsl,
        altitude_amsl: amsl,
        altitude_local: up as f32,
        altitude_relative: up as f32,
        altitude_terrain: 0.0,
        bottom_clearance: up.max(0.0) as f32,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::link::codec::{decode_datagram, Encoder};

    fn round_trip(m: &MavMessage) -> MavMessage {
        let mut buf = Vec::new();
        Encoder::new(1, 1).encode_into(m, &mut buf);
        let mut got = Vec::new();
        decode_datagram(&buf, |f| got.push(f.msg), |e| panic!("{e}"));
        got.remove(0)
    }

    #[test]
    fn every_builder_survives_the_wire() {
        let s = QuadState::at_rest(nalgebra::Vector3::new(1.0, 2.0, 3.0));
        for m in [
            autopilot_version(1, crate::link::mavlink::modes::AutopilotKind::Px4),
            timesync_request(1.5),
            message_interval(331, 10_000),
            battery_status(),
            estimator_status(1_000_000, 0.005),
            altitude(&s, 1_000_000),
        ] {
            assert_eq!(round_trip(&m), m);
        }
    }

    #[test]
    fn capabilities_are_a_subset_of_what_the_recorded_px4_claims() {
        // The recording's AUTOPILOT_VERSION.capabilities.
        let px4 = 59647u64;
        let ours = capabilities(crate::link::mavlink::modes::AutopilotKind::Px4).bits();
        assert_eq!(ours & !px4, 0, "{ours:#x} claims a bit PX4 does not");
        assert!(ours & 16 != 0, "PARAM_ENCODE_BYTEWISE");
        assert!(ours & 8192 != 0, "MAVLINK2");
        let ap = capabilities(crate::link::mavlink::modes::AutopilotKind::Ardupilot).bits();
        assert_eq!(
            ap & 16,
            0,
            "ArduPilot sends parameters as floats, not bytewise"
        );
    }

    #[test]
    fn timesync_answers_requests_only_and_never_with_zero() {
        let req = TIMESYNC_DATA {
            tc1: 0,
            ts1: 123_456_789,
            target_system: 1,
            target_component: 1,
        };
        let Some(MavMessage::TIMESYNC(a)) = timesync_answer(&req, 0.0, 7, 191) else {
            panic!("a request is answered")
        };
        assert_eq!(
            (a.tc1, a.ts1, a.target_system, a.target_component),
            (1, 123_456_789, 7, 191)
        );
        let Some(MavMessage::TIMESYNC(a)) = timesync_answer(&req, 2.5, 7, 191) else {
            panic!()
        };
        assert_eq!(a.tc1, 2_500_000_000);
        let reply = TIMESYNC_DATA { tc1: 5, ..req };
        assert!(timesync_answer(&reply, 1.0, 7, 191).is_none());
    }

    #[test]
    fn version_encoding_is_px4s() {
        let v = sw_version();
        assert_eq!(v & 0xFF, 255);
        let want: Vec<u32> = env!("CARGO_PKG_VERSION")
            .split('.')
            .map(|p| p.parse().unwrap())
            .collect();
        assert_eq!(v >> 24, want[0]);
        assert_eq!((v >> 16) & 0xFF, want[1]);
        assert_eq!((v >> 8) & 0xFF, want[2]);
    }
}
