//! The quadrotor physics shared by training, evaluation, the SITL emulator and the daemon's
//! fallback. No I/O here, ever: the module is pure computation over numbers handed in.
//!
//! - [`model`]: the dynamics, written once over [`real::Real`].
//! - [`Quadrotor`]: one vehicle in `f64`.
//! - [`batch::BatchSim`]: many vehicles, eight per SIMD value, on all cores, same code.
//! - [`QuadState`]: the state type every layer above physics speaks (tasks, control, fly).
//! - [`ActionMap`]: policy action in [-1, 1]^4 to a flight-controller [`Command`].
//! - [`sensors`]: seeded noise and latency applied to what a controller sees.
//! - [`variation`]: how a real vehicle differs from its config (robustness, randomisation).

pub mod batch;
pub mod model;
pub mod real;
pub mod sensors;
pub mod variation;
mod vehicle_config;

pub use model::{Actuation, Command, Px4RateGains, RateLoopKind, RigidBody, VehicleParams};
pub use variation::Variation;
pub use vehicle_config::{
    ActionConfig, ModelConfig, QuadrotorFile, RateControllerConfig, SensorConfig, VehicleConfig,
};

use nalgebra::{Matrix3, Quaternion, UnitQuaternion, Vector3};

/// Everything a controller may know about the vehicle, in world ENU / body FLU.
/// The one state type of the program above the integrator (Agilicious' `QuadState`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct QuadState {
    /// Time of the sample, s (simulation time or the daemon's monotonic clock).
    pub t: f64,
    pub p: Vector3<f64>,
    pub q: UnitQuaternion<f64>,
    pub v: Vector3<f64>,
    /// Body rates, FLU, rad/s.
    pub omega: Vector3<f64>,
    /// World-frame acceleration, m/s^2 (p_ddot_W).
    pub acc: Vector3<f64>,
}

impl QuadState {
    /// At rest, level, at `p`.
    pub fn at_rest(p: Vector3<f64>) -> Self {
        Self {
            t: 0.0,
            p,
            q: UnitQuaternion::identity(),
            v: Vector3::zeros(),
            omega: Vector3::zeros(),
            acc: Vector3::zeros(),
        }
    }

    /// R_WB, body to world.
    pub fn rotation(&self) -> Matrix3<f64> {
        *self.q.to_rotation_matrix().matrix()
    }

    /// Angle between body z and world z, rad.
    pub fn tilt(&self) -> f64 {
        self.rotation()[(2, 2)].clamp(-1.0, 1.0).acos()
    }

    /// All components finite.
    pub fn is_finite(&self) -> bool {
        self.p.iter().all(|x| x.is_finite())
            && self.q.coords.iter().all(|x| x.is_finite())
            && self.v.iter().all(|x| x.is_finite())
            && self.omega.iter().all(|x| x.is_finite())
            && self.acc.iter().all(|x| x.is_finite())
    }
}

impl RigidBody<f64> {
    /// The controller-facing view of this body at time `t`.
    pub fn quad_state(&self, params: &VehicleParams, t: f64) -> QuadState {
        self.quad_state_with(params, &model::Coefficients::of(params), t)
    }

    /// [`Self::quad_state`] with the vehicle's coefficients at hand (the batch keeps them).
    pub fn quad_state_with(
        &self,
        params: &VehicleParams,
        k: &model::Coefficients<f64>,
        t: f64,
    ) -> QuadState {
        let a = model::acceleration_with(params, k, self);
        QuadState {
            t,
            p: Vector3::from(self.p),
            q: UnitQuaternion::from_quaternion(Quaternion::new(
                self.q[0], self.q[1], self.q[2], self.q[3],
            )),
            v: Vector3::from(self.v),
            omega: Vector3::from(self.w),
            acc: Vector3::from(a),
        }
    }

    /// A body in the kinematic state `s` (motors at `motor_thrust` each, rate integral zero).
    pub fn from_quad_state(s: &QuadState, motor_thrust: f64) -> Self {
        let q = s.q.quaternion();
        Self {
            p: s.p.into(),
            q: [q.w, q.i, q.j, q.k],
            v: s.v.into(),
            w: s.omega.into(),
            motors: [motor_thrust; 4],
            rate_integral: [0.0; 3],
            rate_filter: model::RateFilter::settled(s.omega.into()),
        }
    }
}

/// One simulated vehicle, `f64`.
#[derive(Debug, Clone)]
pub struct Quadrotor {
    pub params: VehicleParams,
    pub body: RigidBody<f64>,
    /// Simulated time, s.
    pub t: f64,
}

impl Quadrotor {
    /// At rest at `p`, motors spinning at hover thrust.
    pub fn hovering_at(params: VehicleParams, p: [f64; 3]) -> Self {
        let m = params.hover_thrust() / 4.0;
        Self {
            params,
            body: RigidBody::at_rest(p, m),
            t: 0.0,
        }
    }

    /// Advance by `n` sub-steps holding `act`.
    pub fn advance(&mut self, act: &Actuation<f64>, n: usize) {
        let k = model::Coefficients::of(&self.params);
        for _ in 0..n {
            model::substep_with(&self.params, &k, &mut self.body, act);
        }
        self.t += n as f64 * self.params.substep;
    }

    /// Advance by `dt` (a whole number of sub-steps) holding the flight-controller command.
    pub fn step(&mut self, cmd: &Command<f64>, dt: f64) {
        let n = substeps_per(dt, self.params.substep);
        self.advance(&Actuation::Rates(*cmd), n);
    }

    pub fn state(&self) -> QuadState {
        self.body.quad_state(&self.params, self.t)
    }
}

/// Number of sub-steps in `dt` (rounded; configs are validated to divide evenly).
pub fn substeps_per(dt: f64, substep: f64) -> usize {
    ((dt / substep).round() as usize).max(1)
}

/// Policy action in [-1, 1]^4 to a flight-controller command (Flightmare's mapping): thrust
/// `(a0 + 1) / 2 * thrust_max`, rates `a[1..4] * rate_max`. Actions outside [-1, 1] are clamped.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ActionMap {
    /// Maximum collective thrust, N.
    pub thrust_max: f64,
    /// Body-rate limits, rad/s, FLU.
    pub rate_max: [f64; 3],
}

impl ActionMap {
    pub fn command(&self, a: &[f32; 4]) -> Command<f64> {
        let c = |x: f32| (x as f64).clamp(-1.0, 1.0);
        Command {
            thrust: (c(a[0]) + 1.0) * 0.5 * self.thrust_max,
            rates: [
                c(a[1]) * self.rate_max[0],
                c(a[2]) * self.rate_max[1],
                c(a[3]) * self.rate_max[2],
            ],
        }
    }

    /// The action that commands `cmd` (inverse of [`Self::command`] inside the limits).
    pub fn action(&self, cmd: &Command<f64>) -> [f32; 4] {
        let t = (2.0 * cmd.thrust / self.thrust_max - 1.0).clamp(-1.0, 1.0);
        let r = |i: usize| (cmd.rates[i] / self.rate_max[i]).clamp(-1.0, 1.0);
        [t as f32, r(0) as f32, r(1) as f32, r(2) as f32]
    }
}
