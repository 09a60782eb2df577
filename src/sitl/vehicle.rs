//! The emulated vehicle: the shared `physics::Quadrotor` (never a second copy of the dynamics)
//! plus what the physics leaves out and a flight controller's world has: the ground (resting,
//! take-off, touchdown, crash), and the injected faults that change the airframe (mass, thrust
//! and inertia mismatch, a failing motor, wind and gusts).
//!
//! Wind and gusts are applied as the velocity change their force makes over each physics
//! sub-step (F/m dt), so the physics needs no external-force input. Ground contact is checked
//! after every sub-step.

use super::settings::{FaultConfig, GroundConfig};
use crate::physics::{model, Actuation, Command, QuadState, Quadrotor, RigidBody, VehicleParams};
use nalgebra::{UnitQuaternion, Vector3};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

/// Something that happened to the airframe during a step.
#[derive(Debug, Clone, PartialEq)]
pub enum VehicleEvent {
    Touchdown { vertical_speed: f64 },
    Takeoff,
    Crash { vertical_speed: f64, tilt_deg: f64 },
    MotorFailed { motor: u8, scale: f64 },
    GustStart { force_n: [f64; 3] },
}

/// Height above the ground at which a resting vehicle counts as having taken off, m. Keeps a
/// vehicle pushing at exactly its weight from chattering between contact and flight.
const TAKEOFF_CLEARANCE_M: f64 = 0.02;

#[derive(Debug, Clone)]
pub struct EmulatedVehicle {
    pub quad: Quadrotor,
    pub on_ground: bool,
    pub crashed: bool,
    ground: GroundConfig,
    faults: FaultConfig,
    motor_failed: bool,
    rng: StdRng,
    next_gust_t: f64,
    gust_end_t: f64,
    gust_force: Vector3<f64>,
}

impl EmulatedVehicle {
    /// The vehicle the policy knows (`nominal`) altered by the mismatch faults, resting on the
    /// ground at (x, y, 0) facing `yaw` (ENU, rad), motors stopped.
    pub fn new(
        nominal: &VehicleParams,
        faults: &FaultConfig,
        ground: &GroundConfig,
        start_xy: [f64; 2],
        yaw: f64,
        seed: u64,
    ) -> Self {
        let mut params = nominal.clone();
        params.mass *= faults.mass_scale;
        params.motor_thrust_max *= faults.thrust_scale;
        for j in params.inertia.iter_mut() {
            *j *= faults.inertia_scale;
        }
        let mut body = RigidBody::at_rest([start_xy[0], start_xy[1], 0.0], 0.0);
        let q = UnitQuaternion::from_euler_angles(0.0, 0.0, yaw);
        body.q = [q.w, q.i, q.j, q.k];
        let mut rng = StdRng::seed_from_u64(seed ^ 0x6775_7374); // "gust"
        let next_gust_t = if faults.gust_n > 0.0 {
            exp_sample(&mut rng, faults.gust_interval_s)
        } else {
            f64::INFINITY
        };
        Self {
            quad: Quadrotor {
                params,
                body,
                t: 0.0,
            },
            on_ground: true,
            crashed: false,
            ground: ground.clone(),
            faults: faults.clone(),
            motor_failed: false,
            rng,
            next_gust_t,
            gust_end_t: 0.0,
            gust_force: Vector3::zeros(),
        }
    }

    pub fn params(&self) -> &VehicleParams {
        &self.quad.params
    }

    /// The true state (what a perfect estimator would report).
    pub fn state(&self) -> QuadState {
        let mut s = self.quad.state();
        if self.on_ground && self.quad.body.p[2] <= 0.0 {
            // Resting: the ground's reaction cancels gravity.
            s.acc = Vector3::zeros();
        }
        s
    }

    /// Thrust the motors produce now, N.
    pub fn thrust_now(&self) -> f64 {
        self.quad.body.motors.iter().sum()
    }

    /// Advance by `dt` (whole sub-steps) holding `cmd`.
    pub fn step(&mut self, cmd: &Command<f64>, dt: f64, events: &mut Vec<VehicleEvent>) {
        let n = crate::physics::substeps_per(dt, self.quad.params.substep);
        let h = self.quad.params.substep;
        let cmd = if self.crashed {
            Command {
                thrust: 0.0,
                rates: [0.0; 3],
            }
        } else {
            *cmd
        };
        for _ in 0..n {
            self.faults_due(events);
            self.quad.advance(&Actuation::Rates(cmd), 1);
            if !(self.on_ground && self.quad.body.p[2] <= 0.0) {
                let f = self.external_force();
                let k = h / self.quad.params.mass;
                for (v, f) in self.quad.body.v.iter_mut().zip(f.iter()) {
                    *v += f * k;
                }
            }
            self.ground_contact(events);
        }
    }

    fn external_force(&self) -> Vector3<f64> {
        let mut f = Vector3::from(self.faults.wind_n);
        if self.quad.t < self.gust_end_t {
            f += self.gust_force;
        }
        f
    }

    fn faults_due(&mut self, events: &mut Vec<VehicleEvent>) {
        let t = self.quad.t;
        if !self.motor_failed
            && self.faults.motor_failure > 0
            && t >= self.faults.motor_failure_at_s
        {
            let i = (self.faults.motor_failure - 1) as usize;
            self.quad.params.motor_max_scale[i] = self.faults.motor_failure_scale;
            self.motor_failed = true;
            events.push(VehicleEvent::MotorFailed {
                motor: self.faults.motor_failure,
                scale: self.faults.motor_failure_scale,
            });
        }
        if t >= self.next_gust_t {
            let angle = self.rng.random_range(0.0..std::f64::consts::TAU);
            let mag = self.faults.gust_n * self.rng.random_range(0.5..=1.0);
            self.gust_force = Vector3::new(mag * angle.cos(), mag * angle.sin(), 0.0);
            self.gust_end_t = t + self.faults.gust_duration_s;
            self.next_gust_t = t + exp_sample(&mut self.rng, self.faults.gust_interval_s);
            events.push(VehicleEvent::GustStart {
                force_n: self.gust_force.into(),
            });
        }
    }

    fn ground_contact(&mut self, events: &mut Vec<VehicleEvent>) {
        let b = &mut self.quad.body;
        if b.p[2] > 0.0 {
            if self.on_ground && b.p[2] > TAKEOFF_CLEARANCE_M {
                self.on_ground = false;
                events.push(VehicleEvent::Takeoff);
            }
            return;
        }
        if !self.on_ground {
            let vz = b.v[2];
            let q = UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
                b.q[0], b.q[1], b.q[2], b.q[3],
            ));
            let tilt_deg = (q * Vector3::z()).z.clamp(-1.0, 1.0).acos().to_degrees();
            self.on_ground = true;
            if -vz > self.ground.crash_vertical_speed_mps || tilt_deg > self.ground.crash_tilt_deg {
                self.crashed = true;
                events.push(VehicleEvent::Crash {
                    vertical_speed: -vz,
                    tilt_deg,
                });
            } else {
                events.push(VehicleEvent::Touchdown {
                    vertical_speed: -vz,
                });
            }
        }
        // Resting: the ground holds the vehicle level at z = 0 and stops it; the flight
        // controller's rate integrator does not wind up against the ground (PX4 and ArduPilot
        // reset it while landed).
        let q = UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
            b.q[0], b.q[1], b.q[2], b.q[3],
        ));
        let (_, _, yaw) = q.euler_angles();
        let level = UnitQuaternion::from_euler_angles(0.0, 0.0, yaw);
        b.p[2] = 0.0;
        b.v = [0.0; 3];
        b.w = [0.0; 3];
        b.q = [level.w, level.i, level.j, level.k];
        b.rate_integral = [0.0; 3];
    }

    /// Thrust that holds the true vehicle in the air, N.
    pub fn hover_thrust(&self) -> f64 {
        self.quad.params.hover_thrust()
    }

    /// The true vehicle's maximum collective thrust (healthy motors), N.
    pub fn thrust_max(&self) -> f64 {
        self.quad.params.thrust_max()
    }

    /// World acceleration from the motors as they are (for tests).
    pub fn acceleration(&self) -> [f64; 3] {
        model::acceleration(&self.quad.params, &self.quad.body)
    }
}

fn exp_sample(rng: &mut StdRng, mean: f64) -> f64 {
    let u: f64 = rng.random_range(f64::EPSILON..1.0);
    -mean * u.ln()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn faults() -> FaultConfig {
        crate::program::ProgramFile::load_default()
            .unwrap()
            .sitl
            .faults
    }

    fn ground() -> GroundConfig {
        GroundConfig {
            crash_vertical_speed_mps: 3.0,
            crash_tilt_deg: 60.0,
            land_detect_s: 0.5,
        }
    }

    fn hover(v: &EmulatedVehicle, k: f64) -> Command<f64> {
        Command {
            thrust: k * v.hover_thrust(),
            rates: [0.0; 3],
        }
    }

    #[test]
    fn rests_takes_off_and_touches_down() {
        let p = VehicleParams::paper();
        let mut v = EmulatedVehicle::new(&p, &faults(), &ground(), [1.0, 2.0], 0.3, 1);
        let mut ev = Vec::new();
        for _ in 0..50 {
            v.step(&hover(&v, 0.5), 0.02, &mut ev);
        }
        assert!(v.on_ground && ev.is_empty(), "{ev:?}");
        assert_eq!(v.state().p.z, 0.0);
        for _ in 0..25 {
            v.step(&hover(&v, 1.3), 0.02, &mut ev);
        }
        assert!(!v.on_ground && v.state().p.z > 0.2, "{:?}", v.state().p);
        assert_eq!(ev, vec![VehicleEvent::Takeoff]);
        ev.clear();
        for _ in 0..400 {
            v.step(&hover(&v, 0.9), 0.02, &mut ev);
        }
        assert!(v.on_ground && !v.crashed, "{ev:?}");
        assert!(matches!(ev[0], VehicleEvent::Touchdown { .. }));
        let s = v.state();
        assert!((s.p.x - 1.0).abs() < 1e-6 && (s.p.y - 2.0).abs() < 1e-6);
    }

    #[test]
    fn falling_from_height_is_a_crash() {
        let p = VehicleParams::paper();
        let mut v = EmulatedVehicle::new(&p, &faults(), &ground(), [0.0, 0.0], 0.0, 1);
        let mut ev = Vec::new();
        for _ in 0..60 {
            v.step(&hover(&v, 2.0), 0.02, &mut ev);
        }
        for _ in 0..300 {
            v.step(&hover(&v, 0.0), 0.02, &mut ev);
        }
        assert!(v.crashed, "{ev:?}");
        assert!(ev.iter().any(
            |e| matches!(e, VehicleEvent::Crash { vertical_speed, .. } if *vertical_speed > 3.0)
        ));
    }

    #[test]
    fn mismatch_and_motor_failure_change_the_airframe() {
        let p = VehicleParams::paper();
        let mut f = faults();
        f.mass_scale = 1.5;
        f.thrust_scale = 0.8;
        f.motor_failure = 2;
        f.motor_failure_scale = 0.1;
        let mut v = EmulatedVehicle::new(&p, &f, &ground(), [0.0, 0.0], 0.0, 1);
        assert!((v.hover_thrust() - 1.5 * p.hover_thrust()).abs() < 1e-12);
        assert!((v.thrust_max() - 0.8 * p.thrust_max()).abs() < 1e-12);
        let mut ev = Vec::new();
        v.step(&hover(&v, 1.0), 0.02, &mut ev);
        assert!(matches!(ev[0], VehicleEvent::MotorFailed { motor: 2, .. }));
        assert_eq!(v.params().motor_max_scale[1], 0.1);
    }

    #[test]
    fn wind_pushes_a_hovering_vehicle() {
        let p = VehicleParams::paper();
        let mut f = faults();
        f.wind_n = [1.2, 0.0, 0.0];
        let mut v = EmulatedVehicle::new(&p, &f, &ground(), [0.0, 0.0], 0.0, 1);
        let mut ev = Vec::new();
        for _ in 0..25 {
            v.step(&hover(&v, 2.0), 0.02, &mut ev);
        }
        let x0 = v.state().v.x;
        for _ in 0..25 {
            v.step(&hover(&v, 1.0), 0.02, &mut ev);
        }
        // 1.2 N on 0.6 kg is 2 m/s^2, less drag.
        assert!(v.state().v.x - x0 > 0.5, "{}", v.state().v.x);
    }
}
