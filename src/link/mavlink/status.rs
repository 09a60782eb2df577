//! What the autopilot says about itself and its clock: STATUSTEXT (MAVLink 2 chunking both
//! ways), SYS_STATUS, EXTENDED_SYS_STATE, SYSTEM_TIME, and TIMESYNC requests and answers.

use mavlink::dialects::common::*;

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
    use crate::link::mavlink::wire;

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
