//! The emulated flight controller's own outer loops: what PX4's position/attitude controllers
//! or ArduCopter's do when the daemon is not in charge (AUTO.LOITER / AUTO.LAND, ArduCopter's
//! LAND and GUIDED timeout), and the attitude loop behind attitude setpoints. This is the
//! autopilot's logic inside the emulator, not the daemon's fallback controller.
//!
//! Cascade: position error -> velocity setpoint -> acceleration -> thrust vector (with the
//! vehicle's true mass: a real autopilot learns it through its hover-thrust estimator) ->
//! attitude -> body rates, handed to the shared rate loop in `physics` as a [`Command`].

use crate::physics::{Command, QuadState};
use nalgebra::{Matrix3, Rotation3, UnitQuaternion, Vector3};

const KP_POS: f64 = 1.0;
const KP_VEL: f64 = 3.0;
const KI_VEL: f64 = 0.8;
const VEL_XY_MAX: f64 = 3.0;
const VEL_UP_MAX: f64 = 2.0;
const VEL_DOWN_MAX: f64 = 1.5;
const TILT_MAX_RAD: f64 = 0.6;
const KP_ATT: [f64; 3] = [6.5, 6.5, 2.8];
const RATE_MAX: [f64; 3] = [3.5, 3.5, 2.0];
const VEL_INTEGRAL_MAX: f64 = 2.0;

/// What the vertical axis should do.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Vertical {
    HoldAltitude(f64),
    ClimbRate(f64),
}

/// What the horizontal axes should do.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Horizontal {
    HoldPosition([f64; 2]),
    /// Stay level (zero horizontal acceleration demand): ArduCopter's GUIDED timeout.
    Level,
}

/// The autopilot's position / velocity / attitude loops.
#[derive(Debug, Clone)]
pub struct FcControl {
    mass: f64,
    gravity: f64,
    thrust_max: f64,
    vel_integral: Vector3<f64>,
}

impl FcControl {
    pub fn new(mass: f64, gravity: f64, thrust_max: f64) -> Self {
        Self {
            mass,
            gravity,
            thrust_max,
            vel_integral: Vector3::zeros(),
        }
    }

    pub fn reset(&mut self) {
        self.vel_integral = Vector3::zeros();
    }

    /// Body rates (FLU) that turn attitude `q` towards `q_d`.
    pub fn attitude_rates(q: &UnitQuaternion<f64>, q_d: &UnitQuaternion<f64>) -> [f64; 3] {
        let mut e = q.inverse() * q_d;
        if e.w < 0.0 {
            e = UnitQuaternion::new_unchecked(-e.into_inner());
        }
        let v = e.imag();
        let mut r = [0.0; 3];
        for i in 0..3 {
            r[i] = (2.0 * KP_ATT[i] * v[i]).clamp(-RATE_MAX[i], RATE_MAX[i]);
        }
        r
    }

    /// Position or level hold horizontally, altitude hold or climb rate vertically, facing
    /// `yaw` (ENU rad).
    pub fn command(
        &mut self,
        s: &QuadState,
        horizontal: Horizontal,
        vertical: Vertical,
        yaw: f64,
        dt: f64,
    ) -> Command<f64> {
        let mut v_ref = Vector3::zeros();
        let mut use_xy = true;
        match horizontal {
            Horizontal::HoldPosition(p) => {
                let e = Vector3::new(p[0] - s.p.x, p[1] - s.p.y, 0.0) * KP_POS;
                let n = e.norm();
                v_ref = if n > VEL_XY_MAX {
                    e * (VEL_XY_MAX / n)
                } else {
                    e
                };
            }
            Horizontal::Level => use_xy = false,
        }
        let down = v_ref_down(vertical).max(VEL_DOWN_MAX);
        v_ref.z = match vertical {
            Vertical::HoldAltitude(z) => KP_POS * (z - s.p.z),
            Vertical::ClimbRate(vz) => vz,
        }
        .clamp(-down, VEL_UP_MAX);
        let mut err = v_ref - s.v;
        if !use_xy {
            err.x = 0.0;
            err.y = 0.0;
        }
        self.vel_integral += err * dt;
        let lim = VEL_INTEGRAL_MAX;
        self.vel_integral = self.vel_integral.map(|x| x.clamp(-lim, lim));
        let mut a = err * KP_VEL + self.vel_integral * KI_VEL;
        // Limit tilt: horizontal demand no larger than what TILT_MAX allows at this vertical.
        let az = a.z + self.gravity;
        let h = (a.x * a.x + a.y * a.y).sqrt();
        let h_max = az.max(0.1 * self.gravity) * TILT_MAX_RAD.tan();
        if h > h_max {
            a.x *= h_max / h;
            a.y *= h_max / h;
        }
        let f = Vector3::new(a.x, a.y, az.max(0.1 * self.gravity)) * self.mass;
        let z_b = f.normalize();
        let x_c = Vector3::new(yaw.cos(), yaw.sin(), 0.0);
        let y_b = z_b.cross(&x_c).normalize();
        let x_b = y_b.cross(&z_b);
        let r_d = Rotation3::from_matrix_unchecked(Matrix3::from_columns(&[x_b, y_b, z_b]));
        let q_d = UnitQuaternion::from_rotation_matrix(&r_d);
        let body_z = s.q * Vector3::z();
        let thrust = f.dot(&body_z).clamp(0.0, 0.9 * self.thrust_max);
        Command {
            thrust,
            rates: Self::attitude_rates(&s.q, &q_d),
        }
    }

    /// Thrust that makes the vertical speed `vz_ref` with the current tilt, N (ArduCopter's
    /// climb-rate reading of thrust without GUID_OPTIONS bit 3).
    pub fn climb_rate_thrust(&mut self, s: &QuadState, vz_ref: f64, dt: f64) -> f64 {
        let e = vz_ref - s.v.z;
        self.vel_integral.z =
            (self.vel_integral.z + e * dt).clamp(-VEL_INTEGRAL_MAX, VEL_INTEGRAL_MAX);
        let az = KP_VEL * e + KI_VEL * self.vel_integral.z + self.gravity;
        let cos_tilt = (s.q * Vector3::z()).z.max(0.3);
        (self.mass * az / cos_tilt).clamp(0.0, 0.9 * self.thrust_max)
    }
}

fn v_ref_down(vertical: Vertical) -> f64 {
    // A commanded descent rate (a landing) may exceed the hold limit.
    match vertical {
        Vertical::ClimbRate(vz) if vz < 0.0 => -vz,
        _ => VEL_DOWN_MAX,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::physics::{Quadrotor, VehicleParams};

    #[test]
    fn holds_position_from_an_offset() {
        let p = VehicleParams::paper();
        let mut quad = Quadrotor::hovering_at(p.clone(), [0.5, -0.5, 1.5]);
        let mut fc = FcControl::new(p.mass, p.gravity, p.thrust_max());
        for _ in 0..400 {
            let s = quad.state();
            let cmd = fc.command(
                &s,
                Horizontal::HoldPosition([0.0, 0.0]),
                Vertical::HoldAltitude(2.0),
                0.5,
                0.02,
            );
            quad.step(&cmd, 0.02);
        }
        let s = quad.state();
        assert!(
            (s.p - Vector3::new(0.0, 0.0, 2.0)).norm() < 0.05,
            "{:?}",
            s.p
        );
        let (_, _, yaw) = s.q.euler_angles();
        assert!((yaw - 0.5).abs() < 0.05, "yaw {yaw}");
    }

    #[test]
    fn descends_at_the_commanded_rate() {
        let p = VehicleParams::paper();
        let mut quad = Quadrotor::hovering_at(p.clone(), [0.0, 0.0, 5.0]);
        let mut fc = FcControl::new(p.mass, p.gravity, p.thrust_max());
        for _ in 0..150 {
            let s = quad.state();
            let cmd = fc.command(
                &s,
                Horizontal::HoldPosition([0.0, 0.0]),
                Vertical::ClimbRate(-0.7),
                0.0,
                0.02,
            );
            quad.step(&cmd, 0.02);
        }
        assert!(
            (quad.state().v.z + 0.7).abs() < 0.05,
            "{}",
            quad.state().v.z
        );
    }
}
