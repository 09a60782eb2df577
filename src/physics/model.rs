//! The quadrotor model, written once over [`Real`]: rigid body, X-frame mixer, motor lag,
//! linear drag, the flight controller's body-rate loop, and the RK4 sub-step.
//!
//! Conventions: world ENU (z up, gravity along -z), body FLU, Hamilton quaternion (w, x, y, z)
//! rotating body to world, `q_dot = 0.5 q (x) (0, omega_B)`. Motors (PX4 quad-X numbering, FLU
//! positions at `d = arm / sqrt 2`): 0 front-right (CCW), 1 rear-left (CCW), 2 front-left (CW),
//! 3 rear-right (CW). A CCW propeller pushes the body's yaw clockwise, so its yaw torque is
//! `-kappa f`.

use super::real::Real;

/// Vehicle and model parameters, resolved from `config/quadrotor.toml`.
#[derive(Debug, Clone, PartialEq)]
pub struct VehicleParams {
    pub mass: f64,
    /// Diagonal of the inertia matrix, kg m^2.
    pub inertia: [f64; 3],
    pub arm_length: f64,
    /// Maximum thrust of one motor, N.
    pub motor_thrust_max: f64,
    /// Per-motor factor on `motor_thrust_max` (1 = healthy). The mixer does not know it: a
    /// weakened motor simply saturates earlier, as a failing ESC or damaged propeller does.
    /// Used by the SITL's motor-failure fault; every config-built vehicle has `[1; 4]`.
    pub motor_max_scale: [f64; 4],
    /// First-order motor time constant, s.
    pub motor_time_constant: f64,
    /// Yaw torque per unit thrust, m.
    pub yaw_torque_per_thrust: f64,
    pub gravity: f64,
    /// Linear drag coefficients along body x, y, z, N / (m/s).
    pub drag_coefficients: [f64; 3],
    pub motor_lag: bool,
    pub drag: bool,
    /// When false, [`Command`] rates are ignored and the mixer gets zero torque (used only with
    /// [`Actuation::Wrench`] in reference tests).
    pub rate_controller: bool,
    /// Proportional gain of the rate loop, 1/s (angular acceleration per rate error).
    pub rate_kp: [f64; 3],
    /// Integral gain of the rate loop, 1/s^2.
    pub rate_ki: [f64; 3],
    /// Clamp of the rate integral, rad.
    pub rate_integral_limit: f64,
    /// Integration sub-step, s.
    pub substep: f64,
}

impl VehicleParams {
    /// Maximum collective thrust of all four motors, N.
    pub fn thrust_max(&self) -> f64 {
        4.0 * self.motor_thrust_max
    }

    /// Collective thrust that balances gravity, N.
    pub fn hover_thrust(&self) -> f64 {
        self.mass * self.gravity
    }

    /// The paper's vehicle (docs/DESIGN.md §3) with the default model switches; the same numbers
    /// as `config/quadrotor.toml`, used by tests that must not depend on a file.
    pub fn paper() -> Self {
        Self {
            mass: 0.6,
            inertia: [0.00250, 0.00251, 0.00432],
            arm_length: 0.15,
            motor_thrust_max: 8.5,
            motor_max_scale: [1.0; 4],
            motor_time_constant: 0.033,
            yaw_torque_per_thrust: 0.016,
            gravity: 9.81,
            drag_coefficients: [0.1, 0.1, 0.2],
            motor_lag: true,
            drag: true,
            rate_controller: true,
            rate_kp: [15.0, 15.0, 8.0],
            rate_ki: [5.0, 5.0, 2.0],
            rate_integral_limit: 0.5,
            substep: 0.001,
        }
    }

    /// The bare rigid body: no motor lag, no drag, no rate loop.
    pub fn rigid_body_only(mut self) -> Self {
        self.motor_lag = false;
        self.drag = false;
        self.rate_controller = false;
        self
    }
}

/// State of one vehicle (or eight, with `Lanes`) as integrated.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RigidBody<R> {
    /// Position, world ENU, m.
    pub p: [R; 3],
    /// Attitude, Hamilton (w, x, y, z), body FLU to world ENU.
    pub q: [R; 4],
    /// Velocity, world, m/s.
    pub v: [R; 3],
    /// Body rates, FLU, rad/s.
    pub w: [R; 3],
    /// Thrust each motor produces now, N.
    pub motors: [R; 4],
    /// Integral of the rate error (the flight controller's rate-loop state), rad.
    pub rate_integral: [R; 3],
}

impl<R: Real> RigidBody<R> {
    /// At rest at `p`, level, motors at `motor_thrust`.
    pub fn at_rest(p: [f64; 3], motor_thrust: f64) -> Self {
        let z = R::splat(0.0);
        Self {
            p: [R::splat(p[0]), R::splat(p[1]), R::splat(p[2])],
            q: [R::splat(1.0), z, z, z],
            v: [z; 3],
            w: [z; 3],
            motors: [R::splat(motor_thrust); 4],
            rate_integral: [z; 3],
        }
    }
}

/// What the flight controller is told: collective thrust and body rates (SET_ATTITUDE_TARGET).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Command<R> {
    /// Collective thrust, N.
    pub thrust: R,
    /// Body rates, FLU, rad/s.
    pub rates: [R; 3],
}

/// What drives one sub-step.
#[derive(Debug, Clone, Copy)]
pub enum Actuation<R> {
    /// Through the rate loop and mixer to the motors (the real vehicle).
    Rates(Command<R>),
    /// Collective thrust and body torque applied directly (reference tests only).
    Wrench { thrust: R, torque: [R; 3] },
}

#[inline(always)]
fn cross<R: Real>(a: [R; 3], b: [R; 3]) -> [R; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

/// Rotate a body vector into the world frame.
#[inline(always)]
pub fn rotate<R: Real>(q: [R; 4], v: [R; 3]) -> [R; 3] {
    // v' = v + 2 w (u x v) + 2 u x (u x v), u = (x, y, z)
    let u = [q[1], q[2], q[3]];
    let two = R::splat(2.0);
    let t = cross(u, v);
    let t = [two * t[0], two * t[1], two * t[2]];
    let c = cross(u, t);
    [
        v[0] + q[0] * t[0] + c[0],
        v[1] + q[0] * t[1] + c[1],
        v[2] + q[0] * t[2] + c[2],
    ]
}

/// Rotate a world vector into the body frame.
#[inline(always)]
pub fn rotate_inv<R: Real>(q: [R; 4], v: [R; 3]) -> [R; 3] {
    rotate([q[0], -q[1], -q[2], -q[3]], v)
}

/// Motor thrusts that produce collective `thrust` and body `torque` (the X mixer), clamped to
/// what each motor can give.
#[inline(always)]
pub fn mix<R: Real>(params: &VehicleParams, thrust: R, torque: [R; 3]) -> [R; 4] {
    let d = params.arm_length / std::f64::consts::SQRT_2;
    let tx = torque[0] * R::splat(1.0 / d);
    let ty = torque[1] * R::splat(1.0 / d);
    let tz = torque[2] * R::splat(1.0 / params.yaw_torque_per_thrust);
    let quarter = R::splat(0.25);
    let lo = R::splat(0.0);
    let hi = |i: usize| R::splat(params.motor_thrust_max * params.motor_max_scale[i]);
    [
        ((thrust - tx - ty - tz) * quarter).clamp(lo, hi(0)),
        ((thrust + tx + ty - tz) * quarter).clamp(lo, hi(1)),
        ((thrust + tx - ty + tz) * quarter).clamp(lo, hi(2)),
        ((thrust - tx + ty + tz) * quarter).clamp(lo, hi(3)),
    ]
}

/// Collective thrust and body torque that motor thrusts `f` produce.
#[inline(always)]
pub fn wrench_of_motors<R: Real>(params: &VehicleParams, f: [R; 4]) -> (R, [R; 3]) {
    let d = R::splat(params.arm_length / std::f64::consts::SQRT_2);
    let k = R::splat(params.yaw_torque_per_thrust);
    let thrust = f[0] + f[1] + f[2] + f[3];
    let tx = d * (f[1] + f[2] - f[0] - f[3]);
    let ty = d * (f[1] + f[3] - f[0] - f[2]);
    let tz = k * (f[2] + f[3] - f[0] - f[1]);
    (thrust, [tx, ty, tz])
}

/// Time derivative of (p, q, v, w, motors) given motor commands or a direct wrench.
struct Derivative<R> {
    p: [R; 3],
    q: [R; 4],
    v: [R; 3],
    w: [R; 3],
    motors: [R; 4],
}

#[inline(always)]
fn linear_acceleration<R: Real>(params: &VehicleParams, q: [R; 4], v: [R; 3], thrust: R) -> [R; 3] {
    let inv_m = R::splat(1.0 / params.mass);
    let zero = R::splat(0.0);
    let mut a = rotate(q, [zero, zero, thrust * inv_m]);
    a[2] = a[2] - R::splat(params.gravity);
    if params.drag {
        let vb = rotate_inv(q, v);
        let fb = [
            -R::splat(params.drag_coefficients[0]) * vb[0] * inv_m,
            -R::splat(params.drag_coefficients[1]) * vb[1] * inv_m,
            -R::splat(params.drag_coefficients[2]) * vb[2] * inv_m,
        ];
        let fw = rotate(q, fb);
        a = [a[0] + fw[0], a[1] + fw[1], a[2] + fw[2]];
    }
    a
}

#[inline(always)]
fn derivative<R: Real>(
    params: &VehicleParams,
    x: &RigidBody<R>,
    motor_cmd: &[R; 4],
    wrench: Option<(R, [R; 3])>,
) -> Derivative<R> {
    let (thrust, torque) = match wrench {
        Some(w) => w,
        None => wrench_of_motors(params, x.motors),
    };
    let half = R::splat(0.5);
    let [qw, qx, qy, qz] = x.q;
    let [wx, wy, wz] = x.w;
    // 0.5 q (x) (0, w)
    let dq = [
        half * (-qx * wx - qy * wy - qz * wz),
        half * (qw * wx + qy * wz - qz * wy),
        half * (qw * wy - qx * wz + qz * wx),
        half * (qw * wz + qx * wy - qy * wx),
    ];
    let dv = linear_acceleration(params, x.q, x.v, thrust);
    let j = [
        R::splat(params.inertia[0]),
        R::splat(params.inertia[1]),
        R::splat(params.inertia[2]),
    ];
    let jw = [j[0] * x.w[0], j[1] * x.w[1], j[2] * x.w[2]];
    let gyro = cross(x.w, jw);
    let dw = [
        (torque[0] - gyro[0]) / j[0],
        (torque[1] - gyro[1]) / j[1],
        (torque[2] - gyro[2]) / j[2],
    ];
    let zero = R::splat(0.0);
    let dm = if params.motor_lag && wrench.is_none() {
        let k = R::splat(1.0 / params.motor_time_constant);
        [
            (motor_cmd[0] - x.motors[0]) * k,
            (motor_cmd[1] - x.motors[1]) * k,
            (motor_cmd[2] - x.motors[2]) * k,
            (motor_cmd[3] - x.motors[3]) * k,
        ]
    } else {
        [zero; 4]
    };
    Derivative {
        p: x.v,
        q: dq,
        v: dv,
        w: dw,
        motors: dm,
    }
}

#[inline(always)]
fn add_scaled<R: Real>(x: &RigidBody<R>, d: &Derivative<R>, h: R) -> RigidBody<R> {
    let mut y = *x;
    for i in 0..3 {
        y.p[i] = x.p[i] + d.p[i] * h;
        y.v[i] = x.v[i] + d.v[i] * h;
        y.w[i] = x.w[i] + d.w[i] * h;
    }
    for i in 0..4 {
        y.q[i] = x.q[i] + d.q[i] * h;
        y.motors[i] = x.motors[i] + d.motors[i] * h;
    }
    y
}

/// The flight controller's rate loop: torque that drives body rates to `cmd.rates`, with
/// gyroscopic feed-forward; updates the rate integral. Returns motor commands.
#[inline(always)]
pub fn rate_loop<R: Real>(
    params: &VehicleParams,
    x: &mut RigidBody<R>,
    cmd: &Command<R>,
) -> [R; 4] {
    let zero = R::splat(0.0);
    if !params.rate_controller {
        return mix(params, cmd.thrust, [zero; 3]);
    }
    let h = R::splat(params.substep);
    let lim = R::splat(params.rate_integral_limit);
    let j = [
        R::splat(params.inertia[0]),
        R::splat(params.inertia[1]),
        R::splat(params.inertia[2]),
    ];
    let jw = [j[0] * x.w[0], j[1] * x.w[1], j[2] * x.w[2]];
    let gyro = cross(x.w, jw);
    let mut torque = [zero; 3];
    for i in 0..3 {
        let e = cmd.rates[i] - x.w[i];
        x.rate_integral[i] = (x.rate_integral[i] + e * h).clamp(-lim, lim);
        let alpha =
            R::splat(params.rate_kp[i]) * e + R::splat(params.rate_ki[i]) * x.rate_integral[i];
        torque[i] = j[i] * alpha + gyro[i];
    }
    mix(params, cmd.thrust, torque)
}

/// Advance one vehicle by one sub-step (`params.substep`) with RK4.
#[inline(always)]
pub fn substep<R: Real>(params: &VehicleParams, x: &mut RigidBody<R>, act: &Actuation<R>) {
    let (motor_cmd, wrench) = match act {
        Actuation::Rates(cmd) => (rate_loop(params, x, cmd), None),
        Actuation::Wrench { thrust, torque } => ([R::splat(0.0); 4], Some((*thrust, *torque))),
    };
    if !params.motor_lag && wrench.is_none() {
        x.motors = motor_cmd;
    }
    let h = R::splat(params.substep);
    let half_h = R::splat(0.5 * params.substep);
    let k1 = derivative(params, x, &motor_cmd, wrench);
    let x2 = add_scaled(x, &k1, half_h);
    let k2 = derivative(params, &x2, &motor_cmd, wrench);
    let x3 = add_scaled(x, &k2, half_h);
    let k3 = derivative(params, &x3, &motor_cmd, wrench);
    let x4 = add_scaled(x, &k3, h);
    let k4 = derivative(params, &x4, &motor_cmd, wrench);
    let sixth = R::splat(params.substep / 6.0);
    let two = R::splat(2.0);
    for i in 0..3 {
        x.p[i] += (k1.p[i] + two * k2.p[i] + two * k3.p[i] + k4.p[i]) * sixth;
        x.v[i] += (k1.v[i] + two * k2.v[i] + two * k3.v[i] + k4.v[i]) * sixth;
        x.w[i] += (k1.w[i] + two * k2.w[i] + two * k3.w[i] + k4.w[i]) * sixth;
    }
    for i in 0..4 {
        x.q[i] += (k1.q[i] + two * k2.q[i] + two * k3.q[i] + k4.q[i]) * sixth;
        x.motors[i] +=
            (k1.motors[i] + two * k2.motors[i] + two * k3.motors[i] + k4.motors[i]) * sixth;
    }
    let n = (x.q[0] * x.q[0] + x.q[1] * x.q[1] + x.q[2] * x.q[2] + x.q[3] * x.q[3]).sqrt();
    let inv = R::splat(1.0) / n;
    for i in 0..4 {
        x.q[i] = x.q[i] * inv;
    }
}

/// The vehicle's acceleration in the world frame now (what an accelerometer plus gravity
/// reports): thrust of the motors as they are, drag and gravity.
#[inline(always)]
pub fn acceleration<R: Real>(params: &VehicleParams, x: &RigidBody<R>) -> [R; 3] {
    let (thrust, _) = wrench_of_motors(params, x.motors);
    linear_acceleration(params, x.q, x.v, thrust)
}

#[cfg(test)]
mod motor_scale_tests {
    use super::*;

    #[test]
    fn a_weakened_motor_saturates_at_its_scaled_maximum() {
        let mut p = VehicleParams::paper();
        p.motor_max_scale = [1.0, 0.25, 1.0, 1.0];
        let f = mix(&p, 30.0, [0.0; 3]);
        assert!((f[1] - 0.25 * p.motor_thrust_max).abs() < 1e-12, "{f:?}");
        assert!((f[0] - 7.5).abs() < 1e-12, "{f:?}");
    }
}
