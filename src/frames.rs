//! Frame conversions between the program's frames and the wire's frames. This is the only place
//! in the program that converts frames, so a sign error can live in one file and be tested once.
//!
//! - Simulation, policy, `physics::QuadState`: world ENU (x east, y north, z up), body FLU
//!   (x forward, y left, z up), Hamilton quaternions (w, x, y, z) rotating body to world.
//! - MAVLink, PX4, ArduPilot: world NED (x north, y east, z down), body FRD (x forward, y right,
//!   z down); MAVLink quaternions are (w, x, y, z) rotating body FRD to world NED.
//! - Vicon Tracker: positions in mm, attitude as Euler XYZ angles (see [`quat_from_vicon_euler_xyz`]),
//!   world z-up by default (Vicon's own convention) or NED when the lab calibrated it so
//!   ([`MocapWorld`]).
//!
//! Both frame changes are rotations by pi (ENU<->NED about (1, 1, 0)/sqrt 2, FLU<->FRD about x),
//! so every conversion here is its own inverse; the paired names exist for readability at the
//! call sites.

use crate::physics::QuadState;
use nalgebra::{Quaternion, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};
use std::f64::consts::FRAC_1_SQRT_2;

/// Millimetres per metre (Vicon positions are in mm).
pub const MM_PER_M: f64 = 1000.0;

/// World vector ENU -> NED: (e, n, u) -> (n, e, -u).
pub fn enu_to_ned(v: &Vector3<f64>) -> Vector3<f64> {
    Vector3::new(v.y, v.x, -v.z)
}

/// World vector NED -> ENU: (n, e, d) -> (e, n, -d).
pub fn ned_to_enu(v: &Vector3<f64>) -> Vector3<f64> {
    Vector3::new(v.y, v.x, -v.z)
}

/// Body vector (or body rates) FLU -> FRD: (x, y, z) -> (x, -y, -z).
pub fn flu_to_frd(v: &Vector3<f64>) -> Vector3<f64> {
    Vector3::new(v.x, -v.y, -v.z)
}

/// Body vector (or body rates) FRD -> FLU: (x, y, z) -> (x, -y, -z).
pub fn frd_to_flu(v: &Vector3<f64>) -> Vector3<f64> {
    Vector3::new(v.x, -v.y, -v.z)
}

/// Body rates FRD -> FLU per axis where an axis may be absent (a setpoint's ignored axes):
/// x kept, y and z negated, `None` stays `None`.
pub fn frd_to_flu_axes(r: [Option<f64>; 3]) -> [Option<f64>; 3] {
    [r[0], r[1].map(|v| -v), r[2].map(|v| -v)]
}

/// A body-frame vector in world coordinates, by the attitude `q` (body -> world): FRD -> NED
/// with a MAVLink attitude, FLU -> ENU with the program's.
pub fn body_to_world(q: &UnitQuaternion<f64>, v_body: &Vector3<f64>) -> Vector3<f64> {
    q * v_body
}

/// A world vector in body coordinates, by the attitude `q` (body -> world): NED -> FRD with a
/// MAVLink attitude, ENU -> FLU with the program's.
pub fn world_to_body(q: &UnitQuaternion<f64>, v_world: &Vector3<f64>) -> Vector3<f64> {
    q.inverse_transform_vector(v_world)
}

/// Rotation taking ENU coordinates to NED coordinates (pi about (1, 1, 0)/sqrt 2).
fn q_ned_from_enu() -> UnitQuaternion<f64> {
    UnitQuaternion::new_unchecked(Quaternion::new(0.0, FRAC_1_SQRT_2, FRAC_1_SQRT_2, 0.0))
}

/// Rotation taking FRD coordinates to FLU coordinates (pi about x).
fn q_flu_from_frd() -> UnitQuaternion<f64> {
    UnitQuaternion::new_unchecked(Quaternion::new(0.0, 1.0, 0.0, 0.0))
}

/// Attitude body FLU -> world ENU to body FRD -> world NED.
pub fn quat_enu_flu_to_ned_frd(q: &UnitQuaternion<f64>) -> UnitQuaternion<f64> {
    canonical(q_ned_from_enu() * q * q_flu_from_frd())
}

/// Attitude body FRD -> world NED to body FLU -> world ENU.
pub fn quat_ned_frd_to_enu_flu(q: &UnitQuaternion<f64>) -> UnitQuaternion<f64> {
    // Both frame rotations are their own inverse (up to sign).
    canonical(q_ned_from_enu() * q * q_flu_from_frd())
}

/// The quaternion with w >= 0 (same rotation), so conversions give one answer.
fn canonical(q: UnitQuaternion<f64>) -> UnitQuaternion<f64> {
    if q.w < 0.0 {
        UnitQuaternion::new_unchecked(-q.into_inner())
    } else {
        q
    }
}

/// MAVLink's quaternion array order (w, x, y, z) from a unit quaternion.
pub fn quat_to_wxyz(q: &UnitQuaternion<f64>) -> [f64; 4] {
    [q.w, q.i, q.j, q.k]
}

/// A unit quaternion from (w, x, y, z); `None` when not finite or too far from unit length to
/// be a rotation someone meant (|norm - 1| > 0.1) — a corrupt packet, not a rounding error.
pub fn quat_from_wxyz(q: [f64; 4]) -> Option<UnitQuaternion<f64>> {
    if !q.iter().all(|x| x.is_finite()) {
        return None;
    }
    let raw = Quaternion::new(q[0], q[1], q[2], q[3]);
    let n = raw.norm();
    if (n - 1.0).abs() > 0.1 {
        return None;
    }
    Some(UnitQuaternion::from_quaternion(raw))
}

/// Roll, pitch, yaw (rad) of a body FRD -> world NED attitude, aerospace ZYX convention as in
/// MAVLink's ATTITUDE: R = Rz(yaw) Ry(pitch) Rx(roll).
pub fn euler_ned_frd(q: &UnitQuaternion<f64>) -> [f64; 3] {
    let (r, p, y) = q.euler_angles();
    [r, p, y]
}

/// Body FRD -> world NED attitude from roll, pitch, yaw (rad), ZYX.
pub fn quat_from_euler_ned_frd(roll: f64, pitch: f64, yaw: f64) -> UnitQuaternion<f64> {
    UnitQuaternion::from_euler_angles(roll, pitch, yaw)
}

/// Vicon Euler XYZ angles (rx, ry, rz) to a quaternion: rotate about the fixed X axis by rx,
/// then the fixed Y by ry, then the fixed Z by rz, i.e. R = Rz(rz) Ry(ry) Rx(rx) (the same
/// matrix as intrinsic Z-Y'-X'' yaw/pitch/roll; scipy's `from_euler("xyz", ...)`).
pub fn quat_from_vicon_euler_xyz(r: [f64; 3]) -> UnitQuaternion<f64> {
    UnitQuaternion::from_euler_angles(r[0], r[1], r[2])
}

/// Inverse of [`quat_from_vicon_euler_xyz`]; ry in [-pi/2, pi/2].
pub fn vicon_euler_xyz(q: &UnitQuaternion<f64>) -> [f64; 3] {
    let (rx, ry, rz) = q.euler_angles();
    [rx, ry, rz]
}

/// The world frame the motion-capture system was calibrated in.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum MocapWorld {
    /// Vicon's default: z up, the object's frame x forward, y left, z up. Mapped to ENU / FLU
    /// as is (the lab's x axis becomes "east").
    Zup,
    /// World NED with the object's frame FRD.
    Ned,
}

impl MocapWorld {
    pub fn name(self) -> &'static str {
        match self {
            MocapWorld::Zup => "zup",
            MocapWorld::Ned => "ned",
        }
    }
}

/// A motion-capture pose (m, quaternion in the mocap's frames) to world ENU / body FLU.
pub fn mocap_to_enu_flu(
    p: &Vector3<f64>,
    q: &UnitQuaternion<f64>,
    world: MocapWorld,
) -> (Vector3<f64>, UnitQuaternion<f64>) {
    match world {
        MocapWorld::Zup => (*p, canonical(*q)),
        MocapWorld::Ned => (ned_to_enu(p), quat_ned_frd_to_enu_flu(q)),
    }
}

/// World ENU / body FLU pose to the mocap's frames (what a Vicon would report).
pub fn enu_flu_to_mocap(
    p: &Vector3<f64>,
    q: &UnitQuaternion<f64>,
    world: MocapWorld,
) -> (Vector3<f64>, UnitQuaternion<f64>) {
    match world {
        MocapWorld::Zup => (*p, canonical(*q)),
        MocapWorld::Ned => (enu_to_ned(p), quat_enu_flu_to_ned_frd(q)),
    }
}

/// What an accelerometer measures, body FRD, m/s^2: the specific force R^T (a - g) with
/// gravity g = (0, 0, -gravity) in ENU. At rest and level it reads (0, 0, -gravity), as PX4's
/// HIGHRES_IMU does.
pub fn specific_force_frd(
    q_enu_flu: &UnitQuaternion<f64>,
    acc_enu: &Vector3<f64>,
    gravity: f64,
) -> Vector3<f64> {
    let f_world = acc_enu + Vector3::new(0.0, 0.0, gravity);
    flu_to_frd(&q_enu_flu.inverse_transform_vector(&f_world))
}

/// World ENU acceleration from an accelerometer's specific force (body FRD) and the attitude.
pub fn acc_enu_from_specific_force(
    q_enu_flu: &UnitQuaternion<f64>,
    f_frd: &Vector3<f64>,
    gravity: f64,
) -> Vector3<f64> {
    q_enu_flu.transform_vector(&frd_to_flu(f_frd)) - Vector3::new(0.0, 0.0, gravity)
}

/// [`QuadState`] as the wire sees it: world NED, body FRD.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NedState {
    pub t: f64,
    pub p: Vector3<f64>,
    pub v: Vector3<f64>,
    /// Body FRD -> world NED.
    pub q: UnitQuaternion<f64>,
    /// Body rates, FRD, rad/s.
    pub omega: Vector3<f64>,
    /// World acceleration, NED, m/s^2.
    pub acc: Vector3<f64>,
}

impl NedState {
    pub fn from_enu(s: &QuadState) -> Self {
        Self {
            t: s.t,
            p: enu_to_ned(&s.p),
            v: enu_to_ned(&s.v),
            q: quat_enu_flu_to_ned_frd(&s.q),
            omega: flu_to_frd(&s.omega),
            acc: enu_to_ned(&s.acc),
        }
    }

    pub fn to_enu(&self) -> QuadState {
        QuadState {
            t: self.t,
            p: ned_to_enu(&self.p),
            q: quat_ned_frd_to_enu_flu(&self.q),
            v: ned_to_enu(&self.v),
            omega: frd_to_flu(&self.omega),
            acc: ned_to_enu(&self.acc),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rates_per_axis_flip_y_and_z_and_keep_absent_axes() {
        assert_eq!(
            frd_to_flu_axes([Some(0.5), Some(1.0), Some(-2.0)]),
            [Some(0.5), Some(-1.0), Some(2.0)]
        );
        assert_eq!(
            frd_to_flu_axes([None, Some(1.0), None]),
            [None, Some(-1.0), None]
        );
        // The same flip as the whole-vector conversion.
        let w = frd_to_flu(&Vector3::new(0.3, -0.2, 0.1));
        assert_eq!(
            frd_to_flu_axes([Some(0.3), Some(-0.2), Some(0.1)]),
            [Some(w.x), Some(w.y), Some(w.z)]
        );
    }

    #[test]
    fn body_and_world_vectors_by_attitude() {
        // Body FRD -> world NED, yawed 90 degrees right: forward is east, right is south.
        let q = quat_from_euler_ned_frd(0.0, 0.0, std::f64::consts::FRAC_PI_2);
        let fwd = body_to_world(&q, &Vector3::new(1.0, 0.0, 0.0));
        assert!(
            (fwd - Vector3::new(0.0, 1.0, 0.0)).norm() < 1e-12,
            "{fwd:?}"
        );
        let right = body_to_world(&q, &Vector3::new(0.0, 1.0, 0.0));
        assert!(
            (right - Vector3::new(-1.0, 0.0, 0.0)).norm() < 1e-12,
            "{right:?}"
        );
        let v = Vector3::new(0.5, -1.0, 2.0);
        let q = quat_from_euler_ned_frd(0.1, -0.2, 0.3);
        assert!((world_to_body(&q, &body_to_world(&q, &v)) - v).norm() < 1e-12);
        assert!((world_to_body(&q, &v) - q.inverse() * v).norm() < 1e-12);
    }
}
