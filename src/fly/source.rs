//! Where the daemon's vehicle state comes from, behind one small trait over
//! [`QuadState`] (Agilicious' estimator slot): the autopilot's own estimator over MAVLink, or a
//! Vicon motion-capture stream with velocities, rates and acceleration differentiated here or
//! taken from the autopilot's IMU.
//!
//! Sources are pure: the I/O side hands each received message or mocap pose in with its receive
//! time, and a finished [`QuadState`] (world ENU / body FLU, `t` = receive time on the daemon's
//! clock) comes out when that input completes one. Frames convert only through
//! [`crate::frames`]. So every source is unit-tested with hand-made messages, no socket.

use crate::frames;
use crate::link::mavlink::state::StateAssembler;
use crate::physics::QuadState;
use mavlink::dialects::common::MavMessage;
use nalgebra::{UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

/// One motion-capture pose, decoded from its datagram and converted to world ENU / body FLU
/// by the Vicon codec ([`crate::link::vicon`], through [`crate::frames`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MocapPose {
    /// Vicon frame number (exact time base: `frame / rate`).
    pub frame: u32,
    /// Position, world ENU, m.
    pub p: Vector3<f64>,
    /// Attitude, body FLU -> world ENU.
    pub q: UnitQuaternion<f64>,
}

/// Something a source may consume.
#[derive(Debug, Clone, Copy)]
pub enum Input<'a> {
    Mavlink(&'a MavMessage),
    Mocap(&'a MocapPose),
}

/// A state estimate assembled from received inputs.
pub trait StateSource: Send {
    fn name(&self) -> &'static str;
    /// Consume one input received at `t` (s, daemon clock); a new sample when it completes one.
    fn feed(&mut self, input: Input<'_>, t: f64) -> Option<QuadState>;
}

/// `[fly] state_source`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SourceKind {
    /// The autopilot's estimator over MAVLink.
    Autopilot,
    /// Vicon Tracker's UDP object stream.
    Vicon,
}

/// How a mocap source gets body rates and acceleration.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Derivatives {
    /// Filtered differentiation of the pose stream (velocity, rates, acceleration).
    Differentiate,
    /// Velocity by filtered differentiation; body rates and acceleration from the autopilot's
    /// HIGHRES_IMU (less lag, needs the MAVLink stream).
    Imu,
}

/// First-order low-pass coefficient for cutoff `fc` at step `dt`.
fn alpha(fc: f64, dt: f64) -> f64 {
    (-2.0 * std::f64::consts::PI * fc * dt).exp()
}

/// The newest IMU reading, kept for a source that attaches it to samples.
#[derive(Debug, Clone, Copy)]
struct Imu {
    t: f64,
    /// Specific force, body FRD, m/s^2.
    f_frd: Vector3<f64>,
    /// Gyro, body FRD, rad/s.
    w_frd: Vector3<f64>,
}

fn imu_of(msg: &MavMessage, t: f64) -> Option<Imu> {
    match msg {
        MavMessage::HIGHRES_IMU(m) => {
            let (f_frd, w_frd) =
                crate::link::mavlink::state::force_and_rates_from_highres_imu(m).ok()?;
            Some(Imu { t, f_frd, w_frd })
        }
        _ => None,
    }
}

/// The autopilot's estimator: ODOMETRY, or LOCAL_POSITION_NED + ATTITUDE_QUATERNION, with
/// HIGHRES_IMU for acceleration, assembled by the shared mapping
/// ([`StateAssembler`], the same code the SITL's tests read its telemetry with). A sample is
/// emitted on every ODOMETRY and every LOCAL_POSITION_NED once an attitude has been seen,
/// stamped with its receive time. Malformed messages (non-finite, bad quaternion, unknown
/// frame) are refused by the mapping and counted here; the state then ages and the gate acts.
#[derive(Debug, Clone)]
pub struct AutopilotEstimator {
    assembler: StateAssembler,
    /// Messages the mapping refused.
    pub refused: u64,
}

impl AutopilotEstimator {
    pub fn new(gravity: f64) -> Self {
        Self {
            assembler: StateAssembler::new(gravity),
            refused: 0,
        }
    }
}

impl StateSource for AutopilotEstimator {
    fn name(&self) -> &'static str {
        "autopilot"
    }

    fn feed(&mut self, input: Input<'_>, t: f64) -> Option<QuadState> {
        let Input::Mavlink(msg) = input else {
            return None;
        };
        match self.assembler.update(msg) {
            Ok(true) => {}
            Ok(false) => return None,
            Err(_) => {
                self.refused += 1;
                return None;
            }
        }
        match msg {
            MavMessage::ODOMETRY(_) | MavMessage::LOCAL_POSITION_NED(_) => {
                self.assembler.state().map(|mut s| {
                    s.t = t;
                    s
                })
            }
            _ => None,
        }
    }
}

/// `[fly.vicon]`-configured motion-capture source.
#[derive(Debug, Clone)]
pub struct MocapSource {
    rate_hz: f64,
    derivatives: Derivatives,
    gravity: f64,
    cutoff_hz: f64,
    imu_max_age_s: f64,
    imu: Option<Imu>,
    last: Option<(u32, Vector3<f64>, UnitQuaternion<f64>)>,
    v: Vector3<f64>,
    w: Vector3<f64>,
    a: Vector3<f64>,
    /// Velocity filter is warm (two poses seen).
    warm: bool,
}

impl MocapSource {
    /// Poses at `rate_hz` (Vicon frame rate), derivatives low-passed at `cutoff_hz`.
    pub fn new(rate_hz: f64, cutoff_hz: f64, derivatives: Derivatives, gravity: f64) -> Self {
        Self {
            rate_hz,
            derivatives,
            gravity,
            cutoff_hz,
            imu_max_age_s: 0.05,
            imu: None,
            last: None,
            v: Vector3::zeros(),
            w: Vector3::zeros(),
            a: Vector3::zeros(),
            warm: false,
        }
    }

    fn pose(&mut self, pose: &MocapPose, t: f64) -> Option<QuadState> {
        let (p, q) = (pose.p, pose.q);
        if let Some((f0, p0, q0)) = self.last {
            let frames_elapsed = pose.frame.wrapping_sub(f0);
            if frames_elapsed == 0 {
                return None; // the same frame twice (duplicate datagram)
            }
            if frames_elapsed > (self.rate_hz as u32).max(1) {
                // Backwards (u32 wrap makes it huge) or a gap over a second: restart.
                self.warm = false;
            } else {
                let dt = frames_elapsed as f64 / self.rate_hz;
                let k = alpha(self.cutoff_hz, dt);
                let v_raw = (p - p0) / dt;
                // Body rates from the relative rotation q0^-1 q over dt (FLU).
                let w_raw = (q0.inverse() * q).scaled_axis() / dt;
                if self.warm {
                    let v_new = self.v * k + v_raw * (1.0 - k);
                    let a_raw = (v_new - self.v) / dt;
                    self.a = self.a * k + a_raw * (1.0 - k);
                    self.v = v_new;
                    self.w = self.w * k + w_raw * (1.0 - k);
                } else {
                    self.v = v_raw;
                    self.w = w_raw;
                    self.a = Vector3::zeros();
                    self.warm = true;
                }
            }
        }
        self.last = Some((pose.frame, p, q));
        let (omega, acc) = match (self.derivatives, self.imu) {
            (Derivatives::Imu, Some(imu)) if t - imu.t <= self.imu_max_age_s => (
                frames::frd_to_flu(&imu.w_frd),
                frames::acc_enu_from_specific_force(&q, &imu.f_frd, self.gravity),
            ),
            // IMU wanted but missing: the differentiated values keep the vehicle flying.
            _ => (self.w, self.a),
        };
        Some(QuadState {
            t,
            p,
            q,
            v: self.v,
            omega,
            acc,
        })
    }
}

impl StateSource for MocapSource {
    fn name(&self) -> &'static str {
        "vicon"
    }

    fn feed(&mut self, input: Input<'_>, t: f64) -> Option<QuadState> {
        match input {
            Input::Mocap(pose) => self.pose(pose, t),
            Input::Mavlink(msg) => {
                if let Some(imu) = imu_of(msg, t) {
                    self.imu = Some(imu);
                }
                None
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use mavlink::dialects::common::*;

    fn odometry(x: f32, y: f32, z: f32, q: [f32; 4], v: [f32; 3], child: MavFrame) -> MavMessage {
        MavMessage::ODOMETRY(ODOMETRY_DATA {
            time_usec: 0,
            x,
            y,
            z,
            q,
            vx: v[0],
            vy: v[1],
            vz: v[2],
            rollspeed: 0.1,
            pitchspeed: 0.2,
            yawspeed: 0.3,
            pose_covariance: [f32::NAN; 21],
            velocity_covariance: [f32::NAN; 21],
            frame_id: MavFrame::MAV_FRAME_LOCAL_NED,
            child_frame_id: child,
            reset_counter: 0,
            estimator_type: MavEstimatorType::MAV_ESTIMATOR_TYPE_AUTOPILOT,
            quality: 100,
        })
    }

    fn close(a: &Vector3<f64>, b: [f64; 3]) -> bool {
        (a - Vector3::from(b)).norm() < 1e-5
    }

    #[test]
    fn odometry_is_converted_to_enu_flu() {
        let mut s = AutopilotEstimator::new(9.81);
        // 2 m north, 1 m east, 3 m up; level, facing north; climbing 1 m/s.
        let m = odometry(
            2.0,
            1.0,
            -3.0,
            [1.0, 0.0, 0.0, 0.0],
            [0.0, 0.0, -1.0],
            MavFrame::MAV_FRAME_LOCAL_NED,
        );
        let st = s.feed(Input::Mavlink(&m), 5.0).unwrap();
        assert_eq!(st.t, 5.0);
        assert!(close(&st.p, [1.0, 2.0, 3.0]), "{:?}", st.p);
        assert!(close(&st.v, [0.0, 0.0, 1.0]));
        // roll 0.1 (FRD x) stays x, pitch/yaw flip sign in FLU
        assert!(close(&st.omega, [0.1, -0.2, -0.3]));
        // NED identity = facing north = ENU yaw +90 deg: body x points along world y
        let x_world = st.q.transform_vector(&Vector3::x());
        assert!(close(&x_world, [0.0, 1.0, 0.0]), "{x_world:?}");
    }

    #[test]
    fn body_frame_odometry_velocity_is_rotated_into_the_world() {
        let mut s = AutopilotEstimator::new(9.81);
        // Yawed 90 deg right (facing east in NED), moving forward 2 m/s in the body frame.
        let h = std::f32::consts::FRAC_1_SQRT_2;
        let m = odometry(
            0.0,
            0.0,
            -1.0,
            [h, 0.0, 0.0, h],
            [2.0, 0.0, 0.0],
            MavFrame::MAV_FRAME_BODY_FRD,
        );
        let st = s.feed(Input::Mavlink(&m), 0.0).unwrap();
        // east in ENU is +x
        assert!(close(&st.v, [2.0, 0.0, 0.0]), "{:?}", st.v);
    }

    #[test]
    fn imu_gives_world_acceleration_and_position_needs_an_attitude_first() {
        let mut s = AutopilotEstimator::new(9.81);
        let imu = MavMessage::HIGHRES_IMU(HIGHRES_IMU_DATA {
            // level, 1 m/s^2 up on top of gravity: specific force -(9.81 + 1) along FRD z
            zacc: -10.81,
            ..Default::default()
        });
        assert!(s.feed(Input::Mavlink(&imu), 1.0).is_none());
        let lp = MavMessage::LOCAL_POSITION_NED(LOCAL_POSITION_NED_DATA {
            x: 1.0,
            y: 0.0,
            z: -2.0,
            ..Default::default()
        });
        assert!(
            s.feed(Input::Mavlink(&lp), 1.01).is_none(),
            "no attitude yet"
        );
        let att = MavMessage::ATTITUDE_QUATERNION(ATTITUDE_QUATERNION_DATA {
            q1: 1.0,
            ..Default::default()
        });
        assert!(s.feed(Input::Mavlink(&att), 1.02).is_none());
        let st = s.feed(Input::Mavlink(&lp), 1.03).unwrap();
        assert!(close(&st.p, [0.0, 1.0, 2.0]));
        assert!(close(&st.acc, [0.0, 0.0, 1.0]), "{:?}", st.acc);
    }

    #[test]
    fn a_corrupt_estimate_is_refused_and_counted() {
        let mut s = AutopilotEstimator::new(9.81);
        let m = odometry(
            0.0,
            0.0,
            0.0,
            [f32::NAN, 0.0, 0.0, 0.0],
            [0.0; 3],
            MavFrame::MAV_FRAME_LOCAL_NED,
        );
        assert!(s.feed(Input::Mavlink(&m), 0.0).is_none());
        assert_eq!(s.refused, 1);
    }

    fn pose(frame: u32, p: [f64; 3], yaw: f64) -> MocapPose {
        MocapPose {
            frame,
            p: Vector3::from(p),
            q: UnitQuaternion::from_euler_angles(0.0, 0.0, yaw),
        }
    }

    #[test]
    fn mocap_differentiation_recovers_constant_velocity_and_yaw_rate() {
        let mut s = MocapSource::new(100.0, 20.0, Derivatives::Differentiate, 9.81);
        let mut last = None;
        for k in 0..200u32 {
            let t = k as f64 / 100.0;
            let st = s.feed(
                Input::Mocap(&pose(1000 + k, [1.5 * t, -0.5 * t, 2.0], 0.8 * t)),
                t,
            );
            last = st;
        }
        let st = last.unwrap();
        assert!(close(&st.v, [1.5, -0.5, 0.0]), "{:?}", st.v);
        assert!(
            (st.omega - Vector3::new(0.0, 0.0, 0.8)).norm() < 1e-6,
            "{:?}",
            st.omega
        );
        assert!(st.acc.norm() < 1e-6, "{:?}", st.acc);
    }

    #[test]
    fn mocap_duplicates_are_dropped_and_a_gap_restarts_the_filter() {
        let mut s = MocapSource::new(100.0, 20.0, Derivatives::Differentiate, 9.81);
        assert!(s
            .feed(Input::Mocap(&pose(10, [0.0; 3], 0.0)), 0.0)
            .is_some());
        assert!(s
            .feed(Input::Mocap(&pose(10, [0.0; 3], 0.0)), 0.0)
            .is_none());
        s.feed(Input::Mocap(&pose(11, [0.01, 0.0, 0.0], 0.0)), 0.01);
        // Frame counter restarted (Tracker restarted): no wild velocity from the jump; the
        // last good estimate is held until the filter warms up again.
        let st = s
            .feed(Input::Mocap(&pose(3, [5.0, 0.0, 0.0], 0.0)), 0.02)
            .unwrap();
        assert!((st.v.x - 1.0).abs() < 1e-9, "{:?}", st.v);
    }

    #[test]
    fn mocap_with_imu_takes_rates_and_acceleration_from_the_autopilot() {
        let mut s = MocapSource::new(100.0, 20.0, Derivatives::Imu, 9.81);
        let imu = MavMessage::HIGHRES_IMU(HIGHRES_IMU_DATA {
            zacc: -9.81,
            xgyro: 0.5,
            ygyro: 0.25,
            ..Default::default()
        });
        s.feed(Input::Mavlink(&imu), 1.0);
        let st = s
            .feed(Input::Mocap(&pose(1, [0.0, 0.0, 1.0], 0.0)), 1.01)
            .unwrap();
        assert!(close(&st.omega, [0.5, -0.25, 0.0]), "{:?}", st.omega);
        assert!(st.acc.norm() < 1e-6);
        // A stale IMU is not used.
        let st = s
            .feed(Input::Mocap(&pose(2, [0.0, 0.0, 1.0], 0.0)), 2.0)
            .unwrap();
        assert!(st.omega.norm() < 1e-9);
    }
}
