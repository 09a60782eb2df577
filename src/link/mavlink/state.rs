//! The vehicle state on the wire: ODOMETRY, LOCAL_POSITION_NED, ATTITUDE(_QUATERNION) and
//! HIGHRES_IMU built from a [`QuadState`] (the emulator's telemetry), each read by one parser,
//! and [`StateAssembler`], which puts the parsed samples together into a [`QuadState`] (the
//! daemon's autopilot source). Also the mocap pose the daemon forwards to the autopilot's
//! estimator (ODOMETRY or VISION_POSITION_ESTIMATE).

use super::{finite, MapError};
use crate::frames::{self, NedState};
use crate::physics::QuadState;
use mavlink::dialects::common::*;
use nalgebra::{UnitQuaternion, Vector3};

/// A vector as the wire's f32 triple.
fn v3f(v: &Vector3<f64>) -> [f32; 3] {
    [v.x as f32, v.y as f32, v.z as f32]
}

/// ODOMETRY (#331) the way PX4 sends it: pose in MAV_FRAME_LOCAL_NED, velocity and rates in
/// MAV_FRAME_BODY_FRD, covariances unknown. `estimator` says who produced it (the FC's
/// estimator, or a mocap pose forwarded by the daemon).
pub fn odometry(s: &QuadState, time_usec: u64, estimator: MavEstimatorType) -> MavMessage {
    let n = NedState::from_enu(s);
    let v_body = frames::world_to_body(&n.q, &n.v);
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
        MavFrame::MAV_FRAME_BODY_FRD => frames::body_to_world(&q, &v),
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

/// VISION_POSITION_ESTIMATE (#102): a mocap pose for the autopilot's estimator, position world
/// NED and roll, pitch, yaw of body FRD -> world NED (ZYX), covariance unknown.
pub fn vision_position_estimate(s: &QuadState, usec: u64) -> MavMessage {
    let n = NedState::from_enu(s);
    let [roll, pitch, yaw] = frames::euler_ned_frd(&n.q);
    let mut covariance = [0.0f32; 21];
    covariance[0] = f32::NAN; // unknown
    MavMessage::VISION_POSITION_ESTIMATE(VISION_POSITION_ESTIMATE_DATA {
        usec,
        x: n.p.x as f32,
        y: n.p.y as f32,
        z: n.p.z as f32,
        roll: roll as f32,
        pitch: pitch as f32,
        yaw: yaw as f32,
        covariance,
        reset_counter: 0,
    })
}

/// Position and velocity, world ENU, at `t` (s, the autopilot's clock).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PositionSample {
    pub t: f64,
    pub p: Vector3<f64>,
    pub v: Vector3<f64>,
}

/// Attitude (body FLU -> world ENU) and body rates (FLU, rad/s) at `t` (s, the autopilot's
/// clock).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AttitudeSample {
    pub t: f64,
    pub q: UnitQuaternion<f64>,
    pub omega: Vector3<f64>,
}

/// Position and velocity from LOCAL_POSITION_NED; non-finite fields are refused.
pub fn position_from_local_position_ned(
    m: &LOCAL_POSITION_NED_DATA,
) -> Result<PositionSample, MapError> {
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
    Ok(PositionSample {
        t: m.time_boot_ms as f64 * 1e-3,
        p: frames::ned_to_enu(&p),
        v: frames::ned_to_enu(&v),
    })
}

/// Attitude and body rates from ATTITUDE_QUATERNION; non-finite rates or a quaternion that is
/// no rotation are refused.
pub fn attitude_from_attitude_quaternion(
    m: &ATTITUDE_QUATERNION_DATA,
) -> Result<AttitudeSample, MapError> {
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
    Ok(AttitudeSample {
        t: m.time_boot_ms as f64 * 1e-3,
        q: frames::quat_ned_frd_to_enu_flu(&q),
        omega: frames::frd_to_flu(&w),
    })
}

/// The accelerometer's specific force, body FRD, m/s^2, from HIGHRES_IMU; non-finite
/// acceleration fields are refused (the gyro is not read).
pub fn specific_force_from_highres_imu(m: &HIGHRES_IMU_DATA) -> Result<Vector3<f64>, MapError> {
    finite(
        "HIGHRES_IMU",
        &[("xacc", m.xacc), ("yacc", m.yacc), ("zacc", m.zacc)],
    )?;
    Ok(Vector3::new(m.xacc as f64, m.yacc as f64, m.zacc as f64))
}

/// Specific force and body rates, both FRD, from HIGHRES_IMU (what a motion-capture source
/// differentiates against); refused unless all six are finite.
pub fn force_and_rates_from_highres_imu(
    m: &HIGHRES_IMU_DATA,
) -> Result<(Vector3<f64>, Vector3<f64>), MapError> {
    let force = specific_force_from_highres_imu(m)?;
    finite(
        "HIGHRES_IMU",
        &[("xgyro", m.xgyro), ("ygyro", m.ygyro), ("zgyro", m.zgyro)],
    )?;
    Ok((
        force,
        Vector3::new(m.xgyro as f64, m.ygyro as f64, m.zgyro as f64),
    ))
}

/// Builds a [`QuadState`] from the state messages a flight controller streams: position and
/// velocity (LOCAL_POSITION_NED or ODOMETRY), attitude and rates (ATTITUDE_QUATERNION or
/// ODOMETRY), acceleration (HIGHRES_IMU with the attitude), each read by its parser above. Bad
/// messages are refused and leave the last good values in place.
#[derive(Debug, Clone)]
pub struct StateAssembler {
    gravity: f64,
    pos: Option<PositionSample>,
    att: Option<AttitudeSample>,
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
                self.pos = Some(PositionSample {
                    t: s.t,
                    p: s.p,
                    v: s.v,
                });
                self.att = Some(AttitudeSample {
                    t: s.t,
                    q: s.q,
                    omega: s.omega,
                });
            }
            MavMessage::LOCAL_POSITION_NED(m) => {
                self.pos = Some(position_from_local_position_ned(m)?);
            }
            MavMessage::ATTITUDE_QUATERNION(m) => {
                self.att = Some(attitude_from_attitude_quaternion(m)?);
            }
            MavMessage::HIGHRES_IMU(m) => {
                self.specific_force_frd = Some(specific_force_from_highres_imu(m)?);
            }
            _ => return Ok(false),
        }
        Ok(true)
    }

    /// The state once position and attitude have both been seen; `t` is the newer sample's.
    pub fn state(&self) -> Option<QuadState> {
        let pos = self.pos?;
        let att = self.att?;
        let acc = self
            .specific_force_frd
            .map(|f| frames::acc_enu_from_specific_force(&att.q, &f, self.gravity))
            .unwrap_or_else(Vector3::zeros);
        Some(QuadState {
            t: pos.t.max(att.t),
            p: pos.p,
            q: att.q,
            v: pos.v,
            omega: att.omega,
            acc,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::link::mavlink::wire;

    #[test]
    fn highres_imu_gives_force_and_rates_and_refuses_a_non_finite_gyro() {
        let st = state();
        let MavMessage::HIGHRES_IMU(mut m) = highres_imu(&st, 9.81, 1) else {
            panic!("not HIGHRES_IMU")
        };
        let (f, w) = force_and_rates_from_highres_imu(&m).unwrap();
        assert_eq!(f, specific_force_from_highres_imu(&m).unwrap());
        assert!((w - frames::flu_to_frd(&st.omega)).norm() < 1e-5);
        m.ygyro = f32::NAN;
        assert!(force_and_rates_from_highres_imu(&m).is_err());
        assert!(
            specific_force_from_highres_imu(&m).is_ok(),
            "acceleration alone still reads"
        );
    }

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
    fn bad_messages_are_refused_and_the_last_good_state_kept() {
        let s = state();
        let mut a = StateAssembler::new(9.81);
        assert_eq!(a.update(&system_time_message()), Ok(false));
        a.update(&wire(&local_position_ned(&s, 2500))).unwrap();
        assert!(a.state().is_none(), "no attitude yet");
        a.update(&wire(&attitude_quaternion(&s, 2500))).unwrap();
        let good = a.state().unwrap();
        let MavMessage::LOCAL_POSITION_NED(mut lp) = local_position_ned(&s, 2600) else {
            panic!()
        };
        lp.vz = f32::NAN;
        assert_eq!(
            a.update(&MavMessage::LOCAL_POSITION_NED(lp)),
            Err(MapError::NonFinite {
                message: "LOCAL_POSITION_NED",
                field: "vz"
            })
        );
        let MavMessage::ATTITUDE_QUATERNION(mut aq) = attitude_quaternion(&s, 2600) else {
            panic!()
        };
        aq.q1 = 0.0;
        aq.q2 = 0.0;
        aq.q3 = 0.0;
        aq.q4 = 0.0;
        assert!(matches!(
            a.update(&MavMessage::ATTITUDE_QUATERNION(aq)),
            Err(MapError::BadQuaternion { .. })
        ));
        let MavMessage::HIGHRES_IMU(mut imu) = highres_imu(&s, 9.81, 2_600_000) else {
            panic!()
        };
        imu.zacc = f32::INFINITY;
        assert!(a.update(&MavMessage::HIGHRES_IMU(imu)).is_err());
        assert_eq!(a.state(), Some(good));
    }

    fn system_time_message() -> MavMessage {
        MavMessage::SYSTEM_TIME(SYSTEM_TIME_DATA {
            time_unix_usec: 0,
            time_boot_ms: 1,
        })
    }

    #[test]
    fn vision_position_estimate_is_the_ned_pose() {
        let s = state();
        let MavMessage::VISION_POSITION_ESTIMATE(v) = wire(&vision_position_estimate(&s, 7)) else {
            panic!()
        };
        let n = NedState::from_enu(&s);
        assert_eq!(v.usec, 7);
        assert_eq!([v.x, v.y, v.z], v3f(&n.p));
        // NED: north is ENU y, down is minus ENU z.
        assert_eq!(v.x, 2.0);
        assert_eq!(v.z, -3.0);
        let MavMessage::ATTITUDE(att) = attitude(&s, 0) else {
            panic!()
        };
        assert_eq!([v.roll, v.pitch, v.yaw], [att.roll, att.pitch, att.yaw]);
        assert!(v.covariance[0].is_nan());
        let back = frames::quat_from_euler_ned_frd(v.roll as f64, v.pitch as f64, v.yaw as f64);
        assert!(frames::quat_ned_frd_to_enu_flu(&back).angle_to(&s.q) < 1e-6);
    }
}
