//! The quadrotor model, written once over [`Real`]: rigid body, X-frame mixer, motor lag,
//! linear drag, the flight controller's body-rate loop (the emulator's PI or PX4's PID,
//! [`RateLoopKind`]), and the RK4 sub-step.
//!
//! The integrator reads the vehicle's numbers as [`Coefficients`]: `f64` for one vehicle, one
//! lane per vehicle for the batch, so every vehicle of a batch may fly its own mass, motor lag,
//! drag and rate loop (training's per-episode randomisation) through the same formulas.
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
    /// Which rate loop the flight controller runs: the PI above or PX4's PID.
    pub rate_loop: RateLoopKind,
    /// Thrust the motors make per newton the flight controller's mixer asks of them (1 = the
    /// thrust curve the controller was told; a vehicle that needs 30 % more throttle to hover
    /// than its configured hover throttle says has 1 / 1.3). Scales collective thrust and
    /// torque alike, before each motor's limit.
    pub thrust_response: f64,
    /// Integration sub-step, s.
    pub substep: f64,
}

/// The flight controller's body-rate loop.
#[derive(Debug, Clone, PartialEq)]
pub enum RateLoopKind {
    /// Angular-acceleration PI on the true rates with gyroscopic feed-forward: `rate_kp`,
    /// `rate_ki`, `rate_integral_limit` (config/quadrotor.toml `[rate_controller]`).
    Pi,
    /// PX4's multicopter rate controller (mc_rate_control), docs/DESIGN.md §3.
    Px4(Px4RateGains),
}

/// One axis of PX4's rate PID, in PX4's units: normalised torque per rad/s (P), per rad (I),
/// per rad/s^2 (D); `k` multiplies all three; `int_lim` clamps the integral term (normalised
/// torque). Parameter names MC_ROLLRATE_P/I/D/K and MC_RR_INT_LIM (pitch: MC_PITCHRATE_*,
/// MC_PR_INT_LIM; yaw: MC_YAWRATE_*, MC_YR_INT_LIM).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Px4AxisGains {
    pub p: f64,
    pub i: f64,
    pub d: f64,
    pub k: f64,
    pub int_lim: f64,
}

/// PX4's rate controller and the gyro filters in front of it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Px4RateGains {
    /// Roll, pitch, yaw (FLU axes; PX4's FRD pitch and yaw differ only in sign, which the
    /// PID does not see).
    pub axes: [Px4AxisGains; 3],
    /// IMU_GYRO_CUTOFF: low-pass on the rates the PID closes on, Hz (0 = none).
    pub gyro_cutoff_hz: f64,
    /// IMU_DGYRO_CUTOFF: low-pass on the differentiated rates of the D term, Hz (0 = none).
    pub dgyro_cutoff_hz: f64,
    /// IMU_GYRO_RATEMAX: how often the PID runs, Hz (PX4 runs its rate controller on each
    /// published gyro sample). The motors hold its output in between; the gyro's low-pass runs
    /// at the sub-step (the sensor's rate), the D term's derivative and filter and the integral
    /// at this rate. 0, or a rate at or above the sub-step's, runs it every sub-step.
    pub loop_rate_hz: f64,
}

impl Px4RateGains {
    /// PX4's defaults (main, mc_rate_control_params.yaml and imu_gyro_parameters.yaml):
    /// roll and pitch P 0.15, I 0.2, D 0.003, yaw P 0.2, I 0.1, D 0; K 1, integral limits 0.3;
    /// gyro cut-off 40 Hz, D-term cut-off 20 Hz; the loop at IMU_GYRO_RATEMAX's 400 Hz.
    pub const DEFAULTS: Self = Self {
        axes: [
            Px4AxisGains {
                p: 0.15,
                i: 0.2,
                d: 0.003,
                k: 1.0,
                int_lim: 0.3,
            },
            Px4AxisGains {
                p: 0.15,
                i: 0.2,
                d: 0.003,
                k: 1.0,
                int_lim: 0.3,
            },
            Px4AxisGains {
                p: 0.2,
                i: 0.1,
                d: 0.0,
                k: 1.0,
                int_lim: 0.3,
            },
        ],
        gyro_cutoff_hz: 40.0,
        dgyro_cutoff_hz: 20.0,
        loop_rate_hz: 400.0,
    };
}

/// PX4 stops integrating a rate error of this size (its RateControl's i_factor falls from 1 at
/// no error to 0 at 400 deg/s), rad/s.
const PX4_I_FACTOR_RATE: f64 = 400.0 * std::f64::consts::PI / 180.0;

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
            rate_loop: RateLoopKind::Pi,
            thrust_response: 1.0,
            substep: 0.001,
        }
    }

    /// Torque, N m, that a normalised torque of 1 from PX4's rate controller asks of this
    /// vehicle's motors, per axis: PX4's control allocator scales its quad-X mix so that a
    /// normalised roll or pitch of 1 moves each motor by 1 / sqrt 2 of its range and a yaw of 1
    /// by all of it, which is `2 arm f_max` about roll and pitch and `4 kappa f_max` about yaw.
    pub fn px4_torque_authority(&self) -> [f64; 3] {
        let rp = 2.0 * self.arm_length * self.motor_thrust_max;
        [
            rp,
            rp,
            4.0 * self.yaw_torque_per_thrust * self.motor_thrust_max,
        ]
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
    /// The rate loop's gyro filters (PX4's PID; the PI reads the true rates).
    pub rate_filter: RateFilter<R>,
}

/// The rate loop's view of the gyro: the low-passed rates, the last raw rates and the
/// low-passed angular acceleration of the D term.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RateFilter<R> {
    pub rates: [R; 3],
    pub last: [R; 3],
    pub accel: [R; 3],
    /// The motor commands of the loop's last run, held until the next.
    pub held: [R; 4],
    /// Seconds since the loop last ran, less its period's remainder; [`RateFilter::DUE`] runs
    /// it at the next sub-step.
    pub phase: R,
}

impl<R: Real> RateFilter<R> {
    /// A phase that runs the loop at the next sub-step, whatever its period.
    pub const DUE: f64 = 1e9;

    /// Settled on body rates `w` (no angular acceleration): what a vehicle has after holding
    /// `w` for a while; a body placed anywhere starts so, its loop due at the first sub-step.
    pub fn settled(w: [R; 3]) -> Self {
        Self {
            rates: w,
            last: w,
            accel: [R::splat(0.0); 3],
            held: [R::splat(0.0); 4],
            phase: R::splat(Self::DUE),
        }
    }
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
            rate_filter: RateFilter::settled([z; 3]),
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

/// A vehicle's numbers as the integrator reads them: `f64` for one vehicle, [`Lanes`] with one
/// lane per vehicle for the batch. Built from [`VehicleParams`] by [`Coefficients::of`]; the
/// switches (`motor_lag`, `drag`, `rate_controller`), gravity and the sub-step stay in the
/// params, shared by a whole batch.
///
/// [`Lanes`]: super::real::Lanes
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Coefficients<R> {
    pub inv_mass: R,
    pub inertia: [R; 3],
    /// Lever of each motor about the roll and pitch axes, `arm / sqrt 2`, m, and its inverse.
    pub lever: R,
    pub inv_lever: R,
    /// Yaw torque per unit thrust, m, and its inverse.
    pub kappa: R,
    pub inv_kappa: R,
    /// Each motor's thrust limit, N.
    pub motor_max: [R; 4],
    /// 1 / motor time constant, 1/s.
    pub inv_motor_tau: R,
    pub drag: [R; 3],
    /// Rate loop, angular acceleration per rad/s of error, per rad of integral, per rad/s^2 of
    /// filtered angular acceleration; the integral's clamp, rad.
    pub rate_kp: [R; 3],
    pub rate_ki: [R; 3],
    pub rate_kd: [R; 3],
    pub rate_int_lim: [R; 3],
    /// 1 adds the gyroscopic torque `w x J w` (the PI), 0 leaves it to the PID (PX4).
    pub gyro_feedforward: R,
    /// First-order gyro low-pass per sub-step: new = old * keep + raw * alpha (alpha 1 = none).
    pub gyro_alpha: R,
    pub gyro_keep: R,
    pub dgyro_alpha: R,
    pub dgyro_keep: R,
    /// The integral's weight falls as `1 - (e * this)^2` (PX4's i_factor; 0 = always 1).
    pub i_factor_per_rate: R,
    /// 1: PX4's control allocation (sequential desaturation, airmode off) turns thrust and
    /// torque into motor thrusts; 0: each motor is clipped on its own (the PI's vehicle).
    pub px4_allocation: R,
    pub thrust_response: R,
    /// Seconds between the rate loop's runs (the sub-step for the PI) and its inverse.
    pub loop_h: R,
    pub inv_loop_h: R,
}

/// First-order low-pass at `hz` sampled every `h` s: (alpha, keep); 0 Hz = no filter.
fn low_pass(hz: f64, h: f64) -> (f64, f64) {
    if hz <= 0.0 {
        return (1.0, 0.0);
    }
    let alpha = 1.0 - (-2.0 * std::f64::consts::PI * hz * h).exp();
    (alpha, 1.0 - alpha)
}

impl Coefficients<f64> {
    pub fn of(p: &VehicleParams) -> Self {
        let d = p.arm_length / std::f64::consts::SQRT_2;
        let motor_max = [0, 1, 2, 3].map(|i| p.motor_thrust_max * p.motor_max_scale[i]);
        let pi = Self {
            inv_mass: 1.0 / p.mass,
            inertia: p.inertia,
            lever: d,
            inv_lever: 1.0 / d,
            kappa: p.yaw_torque_per_thrust,
            inv_kappa: 1.0 / p.yaw_torque_per_thrust,
            motor_max,
            inv_motor_tau: 1.0 / p.motor_time_constant,
            drag: p.drag_coefficients,
            rate_kp: p.rate_kp,
            rate_ki: p.rate_ki,
            rate_kd: [0.0; 3],
            rate_int_lim: [p.rate_integral_limit; 3],
            gyro_feedforward: 1.0,
            gyro_alpha: 1.0,
            gyro_keep: 0.0,
            dgyro_alpha: 1.0,
            dgyro_keep: 0.0,
            i_factor_per_rate: 0.0,
            px4_allocation: 0.0,
            thrust_response: p.thrust_response,
            loop_h: p.substep,
            inv_loop_h: 1.0 / p.substep,
        };
        match &p.rate_loop {
            RateLoopKind::Pi => pi,
            RateLoopKind::Px4(g) => {
                let authority = p.px4_torque_authority();
                let per_axis = |f: &dyn Fn(&Px4AxisGains) -> f64| {
                    [0, 1, 2].map(|i| f(&g.axes[i]) * authority[i] / p.inertia[i])
                };
                let loop_h = if g.loop_rate_hz > 0.0 {
                    (1.0 / g.loop_rate_hz).max(p.substep)
                } else {
                    p.substep
                };
                let (gyro_alpha, gyro_keep) = low_pass(g.gyro_cutoff_hz, p.substep);
                let (dgyro_alpha, dgyro_keep) = low_pass(g.dgyro_cutoff_hz, loop_h);
                Self {
                    rate_kp: per_axis(&|a| a.k * a.p),
                    rate_ki: per_axis(&|a| a.k * a.i),
                    rate_kd: per_axis(&|a| a.k * a.d),
                    rate_int_lim: g.axes.map(|a| {
                        if a.k * a.i > 0.0 {
                            a.int_lim / (a.k * a.i)
                        } else {
                            0.0
                        }
                    }),
                    gyro_feedforward: 0.0,
                    gyro_alpha,
                    gyro_keep,
                    dgyro_alpha,
                    dgyro_keep,
                    i_factor_per_rate: 1.0 / PX4_I_FACTOR_RATE,
                    px4_allocation: 1.0,
                    loop_h,
                    inv_loop_h: 1.0 / loop_h,
                    ..pi
                }
            }
        }
    }
}

impl<R: Real> Coefficients<R> {
    /// The same numbers in every lane.
    pub fn splat(c: &Coefficients<f64>) -> Self {
        let s = |x: f64| R::splat(x);
        let s3 = |x: [f64; 3]| x.map(R::splat);
        Self {
            inv_mass: s(c.inv_mass),
            inertia: s3(c.inertia),
            lever: s(c.lever),
            inv_lever: s(c.inv_lever),
            kappa: s(c.kappa),
            inv_kappa: s(c.inv_kappa),
            motor_max: c.motor_max.map(R::splat),
            inv_motor_tau: s(c.inv_motor_tau),
            drag: s3(c.drag),
            rate_kp: s3(c.rate_kp),
            rate_ki: s3(c.rate_ki),
            rate_kd: s3(c.rate_kd),
            rate_int_lim: s3(c.rate_int_lim),
            gyro_feedforward: s(c.gyro_feedforward),
            gyro_alpha: s(c.gyro_alpha),
            gyro_keep: s(c.gyro_keep),
            dgyro_alpha: s(c.dgyro_alpha),
            dgyro_keep: s(c.dgyro_keep),
            i_factor_per_rate: s(c.i_factor_per_rate),
            px4_allocation: s(c.px4_allocation),
            thrust_response: s(c.thrust_response),
            loop_h: s(c.loop_h),
            inv_loop_h: s(c.inv_loop_h),
        }
    }
}

/// Motor thrusts that produce collective `thrust` and body `torque` (the X mixer), clamped to
/// what each motor can give.
#[inline(always)]
pub fn mix<R: Real>(params: &VehicleParams, thrust: R, torque: [R; 3]) -> [R; 4] {
    mix_with(
        &Coefficients::<R>::splat(&Coefficients::of(params)),
        thrust,
        torque,
    )
}

#[inline(always)]
fn mix_with<R: Real>(k: &Coefficients<R>, thrust: R, torque: [R; 3]) -> [R; 4] {
    let tx = torque[0] * k.inv_lever;
    let ty = torque[1] * k.inv_lever;
    let tz = torque[2] * k.inv_kappa;
    let quarter = R::splat(0.25);
    let lo = R::splat(0.0);
    let hi = k.motor_max;
    [
        ((thrust - tx - ty - tz) * quarter).clamp(lo, hi[0]),
        ((thrust + tx + ty - tz) * quarter).clamp(lo, hi[1]),
        ((thrust + tx - ty + tz) * quarter).clamp(lo, hi[2]),
        ((thrust - tx + ty + tz) * quarter).clamp(lo, hi[3]),
    ]
}

/// PX4's gain along `v` that brings the motor thrusts `sp` back inside `[0, hi]` as far as it
/// can (ControlAllocationSequentialDesaturation::computeDesaturationGain): the most negative
/// plus the most positive per-motor correction of the saturated motors.
#[inline(always)]
fn desaturation_gain<R: Real>(v: [R; 4], sp: [R; 4], hi: [R; 4]) -> R {
    let zero = R::splat(0.0);
    let (mut k_min, mut k_max) = (zero, zero);
    for i in 0..4 {
        let over = (sp[i] - hi[i]).max(zero);
        let under = (zero - sp[i]).max(zero);
        let k = (under - over) / v[i];
        k_min = k_min.min(k);
        k_max = k_max.max(k);
    }
    k_min + k_max
}

/// PX4's desaturation along `v` (desaturateActuators): the gain, then half the gain of what
/// is left; with `reduce_only`, nothing when the first gain would push the other way.
#[inline(always)]
fn desaturate<R: Real>(sp: &mut [R; 4], v: [R; 4], hi: [R; 4], reduce_only: bool) {
    let zero = R::splat(0.0);
    let g = desaturation_gain(v, *sp, hi);
    // reduce_only: a gain below 0 leaves sp as it is (both passes).
    let keep = if reduce_only {
        g.if_nonneg(R::splat(1.0), zero)
    } else {
        R::splat(1.0)
    };
    for i in 0..4 {
        sp[i] = sp[i] + g * keep * v[i];
    }
    let g2 = R::splat(0.5) * desaturation_gain(v, *sp, hi) * keep;
    for i in 0..4 {
        sp[i] = sp[i] + g2 * v[i];
    }
}

/// Motor thrusts from collective `thrust` and body `torque` as PX4's control allocator gives
/// them with airmode off (MC_AIRMODE 0, its default): roll and pitch mixed with thrust, the
/// thrust lowered (never raised) until the motors fit, then roll and pitch cut; yaw added
/// last with 15 % headroom over the top and cut first, the thrust lowered again; the outputs
/// clipped. The quad-X mix's columns are the directions.
#[inline(always)]
fn px4_allocation<R: Real>(k: &Coefficients<R>, thrust: R, torque: [R; 3]) -> [R; 4] {
    let quarter = R::splat(0.25);
    let tx = torque[0] * k.inv_lever * quarter;
    let ty = torque[1] * k.inv_lever * quarter;
    let tz = torque[2] * k.inv_kappa * quarter;
    let t = thrust * quarter;
    let one = R::splat(1.0);
    let (p, n) = (one, -one);
    let down = [n, n, n, n];
    let roll = [n, p, p, n];
    let pitch = [n, p, n, p];
    let yaw = [n, n, p, p];
    let hi = k.motor_max;
    let mut sp = [t - tx - ty, t + tx + ty, t + tx - ty, t - tx + ty];
    desaturate(&mut sp, down, hi, true);
    desaturate(&mut sp, roll, hi, false);
    desaturate(&mut sp, pitch, hi, false);
    for i in 0..4 {
        sp[i] = sp[i] + tz * yaw[i];
    }
    let m = R::splat(1.15);
    desaturate(
        &mut sp,
        yaw,
        [hi[0] * m, hi[1] * m, hi[2] * m, hi[3] * m],
        false,
    );
    desaturate(&mut sp, down, hi, true);
    let lo = R::splat(0.0);
    [0, 1, 2, 3].map(|i| sp[i].clamp(lo, hi[i]))
}

/// Collective thrust and body torque that motor thrusts `f` produce.
#[inline(always)]
pub fn wrench_of_motors<R: Real>(params: &VehicleParams, f: [R; 4]) -> (R, [R; 3]) {
    wrench_with(&Coefficients::<R>::splat(&Coefficients::of(params)), f)
}

#[inline(always)]
fn wrench_with<R: Real>(k: &Coefficients<R>, f: [R; 4]) -> (R, [R; 3]) {
    let d = k.lever;
    let kappa = k.kappa;
    let thrust = f[0] + f[1] + f[2] + f[3];
    let tx = d * (f[1] + f[2] - f[0] - f[3]);
    let ty = d * (f[1] + f[3] - f[0] - f[2]);
    let tz = kappa * (f[2] + f[3] - f[0] - f[1]);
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
fn linear_acceleration<R: Real>(
    params: &VehicleParams,
    k: &Coefficients<R>,
    q: [R; 4],
    v: [R; 3],
    thrust: R,
) -> [R; 3] {
    let inv_m = k.inv_mass;
    let zero = R::splat(0.0);
    let mut a = rotate(q, [zero, zero, thrust * inv_m]);
    a[2] = a[2] - R::splat(params.gravity);
    if params.drag {
        let vb = rotate_inv(q, v);
        let fb = [
            -k.drag[0] * vb[0] * inv_m,
            -k.drag[1] * vb[1] * inv_m,
            -k.drag[2] * vb[2] * inv_m,
        ];
        let fw = rotate(q, fb);
        a = [a[0] + fw[0], a[1] + fw[1], a[2] + fw[2]];
    }
    a
}

#[inline(always)]
fn derivative<R: Real>(
    params: &VehicleParams,
    k: &Coefficients<R>,
    x: &RigidBody<R>,
    motor_cmd: &[R; 4],
    wrench: Option<(R, [R; 3])>,
) -> Derivative<R> {
    let (thrust, torque) = match wrench {
        Some(w) => w,
        None => wrench_with(k, x.motors),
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
    let dv = linear_acceleration(params, k, x.q, x.v, thrust);
    let j = k.inertia;
    let jw = [j[0] * x.w[0], j[1] * x.w[1], j[2] * x.w[2]];
    let gyro = cross(x.w, jw);
    let dw = [
        (torque[0] - gyro[0]) / j[0],
        (torque[1] - gyro[1]) / j[1],
        (torque[2] - gyro[2]) / j[2],
    ];
    let zero = R::splat(0.0);
    let dm = if params.motor_lag && wrench.is_none() {
        let kt = k.inv_motor_tau;
        [
            (motor_cmd[0] - x.motors[0]) * kt,
            (motor_cmd[1] - x.motors[1]) * kt,
            (motor_cmd[2] - x.motors[2]) * kt,
            (motor_cmd[3] - x.motors[3]) * kt,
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

/// The flight controller's rate loop: torque that drives body rates to `cmd.rates`; updates
/// the rate integral and the gyro filters. Returns motor commands.
///
/// One formula for both loops ([`RateLoopKind`]): `alpha = kp e + ki I - kd a_f` on the
/// filtered rates, torque `J alpha` plus the gyroscopic feed-forward where the loop has it.
/// The PI's coefficients make the filters pass the true rates, `kd` zero and the integral's
/// weight one, so it runs exactly its own equations.
#[inline(always)]
pub fn rate_loop<R: Real>(
    params: &VehicleParams,
    x: &mut RigidBody<R>,
    cmd: &Command<R>,
) -> [R; 4] {
    rate_loop_with(
        params,
        &Coefficients::<R>::splat(&Coefficients::of(params)),
        x,
        cmd,
    )
}

#[inline(always)]
fn rate_loop_with<R: Real>(
    params: &VehicleParams,
    k: &Coefficients<R>,
    x: &mut RigidBody<R>,
    cmd: &Command<R>,
) -> [R; 4] {
    let zero = R::splat(0.0);
    let one = R::splat(1.0);
    let response = k.thrust_response;
    if !params.rate_controller {
        return mix_with(k, cmd.thrust * response, [zero; 3]);
    }
    let h = R::splat(params.substep);
    let j = k.inertia;
    let jw = [j[0] * x.w[0], j[1] * x.w[1], j[2] * x.w[2]];
    let gyro = cross(x.w, jw);
    let f = &mut x.rate_filter;
    // Does the loop run at this sub-step (every one for the PI; PX4's at IMU_GYRO_RATEMAX)?
    // `due` >= 0 where it does; the states below advance only there (selected, not blended,
    // so a loop that runs every sub-step computes exactly what it did without the hold).
    f.phase = f.phase + h;
    let due = f.phase - k.loop_h + R::splat(0.5 * params.substep);
    let ran = |new: R, old: R| due.if_nonneg(new, old);
    // After a run the phase keeps the period's remainder (within half a sub-step, so a
    // period of 2.5 sub-steps runs 2, 3, 2, 3 apart); after `DUE` it starts from 0.
    let rest = f.phase - k.loop_h;
    let rest = (rest - k.loop_h).if_nonneg(zero, rest);
    f.phase = due.if_nonneg(rest, f.phase);
    let mut torque = [zero; 3];
    for i in 0..3 {
        let w = x.w[i];
        // The gyro's low-pass at the sensor's rate.
        f.rates[i] = f.rates[i] * k.gyro_keep + w * k.gyro_alpha;
        let accel = (w - f.last[i]) * k.inv_loop_h;
        f.accel[i] = ran(
            f.accel[i] * k.dgyro_keep + accel * k.dgyro_alpha,
            f.accel[i],
        );
        f.last[i] = ran(w, f.last[i]);
        let e = cmd.rates[i] - f.rates[i];
        let scaled = e * k.i_factor_per_rate;
        let i_factor = (one - scaled * scaled).max(zero);
        let lim = k.rate_int_lim[i];
        x.rate_integral[i] = ran(
            (x.rate_integral[i] + i_factor * e * k.loop_h).clamp(-lim, lim),
            x.rate_integral[i],
        );
        let alpha =
            k.rate_kp[i] * e + k.rate_ki[i] * x.rate_integral[i] - k.rate_kd[i] * f.accel[i];
        torque[i] = j[i] * alpha + gyro[i] * k.gyro_feedforward;
    }
    let (thrust, torque) = (
        cmd.thrust * response,
        [
            torque[0] * response,
            torque[1] * response,
            torque[2] * response,
        ],
    );
    let clipped = mix_with(k, thrust, torque);
    let px4 = px4_allocation(k, thrust, torque);
    // Blend by the lane's allocator: exactly `clipped` where it is 0 (the PI's vehicles).
    let w = k.px4_allocation;
    let out = [0, 1, 2, 3].map(|i| clipped[i] + w * (px4[i] - clipped[i]));
    let f = &mut x.rate_filter;
    f.held = [0, 1, 2, 3].map(|i| ran(out[i], f.held[i]));
    f.held
}

/// Advance one vehicle by one sub-step (`params.substep`) with RK4.
#[inline(always)]
pub fn substep<R: Real>(params: &VehicleParams, x: &mut RigidBody<R>, act: &Actuation<R>) {
    substep_with(
        params,
        &Coefficients::<R>::splat(&Coefficients::of(params)),
        x,
        act,
    )
}

/// [`substep`] with the vehicle's numbers in `k` (per lane for the batch); `params` gives the
/// switches, gravity and the sub-step.
#[inline(always)]
pub fn substep_with<R: Real>(
    params: &VehicleParams,
    k: &Coefficients<R>,
    x: &mut RigidBody<R>,
    act: &Actuation<R>,
) {
    let (motor_cmd, wrench) = match act {
        Actuation::Rates(cmd) => (rate_loop_with(params, k, x, cmd), None),
        Actuation::Wrench { thrust, torque } => ([R::splat(0.0); 4], Some((*thrust, *torque))),
    };
    if !params.motor_lag && wrench.is_none() {
        x.motors = motor_cmd;
    }
    let h = R::splat(params.substep);
    let half_h = R::splat(0.5 * params.substep);
    let k1 = derivative(params, k, x, &motor_cmd, wrench);
    let x2 = add_scaled(x, &k1, half_h);
    let k2 = derivative(params, k, &x2, &motor_cmd, wrench);
    let x3 = add_scaled(x, &k2, half_h);
    let k3 = derivative(params, k, &x3, &motor_cmd, wrench);
    let x4 = add_scaled(x, &k3, h);
    let k4 = derivative(params, k, &x4, &motor_cmd, wrench);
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
    acceleration_with(
        params,
        &Coefficients::<R>::splat(&Coefficients::of(params)),
        x,
    )
}

#[inline(always)]
pub fn acceleration_with<R: Real>(
    params: &VehicleParams,
    k: &Coefficients<R>,
    x: &RigidBody<R>,
) -> [R; 3] {
    let (thrust, _) = wrench_with(k, x.motors);
    linear_acceleration(params, k, x.q, x.v, thrust)
}

#[cfg(test)]
mod motor_scale_tests {
    use super::*;

    #[test]
    fn px4_allocation_gives_up_thrust_to_keep_roll_and_yaw_last() {
        let p = VehicleParams::paper();
        let k = Coefficients::of(&p);
        // Inside the limits both allocations are the plain mix.
        let easy = px4_allocation(&k, 12.0, [0.1, -0.05, 0.01]);
        let plain = mix_with(&k, 12.0, [0.1, -0.05, 0.01]);
        for i in 0..4 {
            assert!((easy[i] - plain[i]).abs() < 1e-12, "{easy:?} vs {plain:?}");
        }
        // Full thrust and a hard roll: clipping loses half the roll torque, PX4 keeps all
        // of it by lowering the collective thrust.
        let (t, roll) = (33.0, [0.8, 0.0, 0.0]);
        let (tc, wc) = wrench_with(&k, mix_with(&k, t, roll));
        let (tp, wp) = wrench_with(&k, px4_allocation(&k, t, roll));
        assert!((wp[0] - 0.8).abs() < 1e-9, "PX4 roll {wp:?}");
        assert!(wc[0] < 0.6, "clipped roll {wc:?}");
        assert!(tp < tc && tp < t, "thrust {tp} vs clipped {tc}");
        // Yaw is cut before roll and pitch.
        let (_, wy) = wrench_with(&k, px4_allocation(&k, 33.0, [0.8, 0.0, 0.3]));
        assert!((wy[0] - 0.8).abs() < 1e-9 && wy[2] < 0.3, "{wy:?}");
    }

    #[test]
    fn a_weakened_motor_saturates_at_its_scaled_maximum() {
        let mut p = VehicleParams::paper();
        p.motor_max_scale = [1.0, 0.25, 1.0, 1.0];
        let f = mix(&p, 30.0, [0.0; 3]);
        assert!((f[1] - 0.25 * p.motor_thrust_max).abs() < 1e-12, "{f:?}");
        assert!((f[0] - 7.5).abs() < 1e-12, "{f:?}");
    }
}
