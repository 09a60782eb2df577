//! The classical (non-learned) controller: the daemon's hover/land failsafe and the evaluation
//! baseline. It speaks the policy's interface (collective thrust + body rates, as an action in
//! [-1, 1]^4 through the one `ActionMap`), so every layer treats it like the policy.
//!
//! Structure (a cascade, as on PX4 / Agilicious): an outer loop per mode gives a velocity
//! command (position hold, velocity hold, stabilize = brake then hold z_d, land = bounded
//! descent, racing = gate-axis guidance); a velocity loop gives a desired acceleration, limited
//! with vertical priority (vertical first, then as much horizontal as tilt and thrust allow);
//! drag is fed forward from the vehicle file; thrust is the desired force projected on the
//! current body z; body rates turn body z towards the desired force (tilt-prioritised, yaw
//! rate zero).
//!
//! Flight safety: `act` allocates nothing, never panics, and returns a finite action for any
//! input (a non-finite state gives the level hover action). Configured by
//! `config/classical.toml`.

use super::{ControlInput, Controller};
use crate::config::{self, join_key, Checker, ConfigError, Validate};
use crate::physics::{ActionMap, Command, QuadState, QuadrotorFile};
use crate::tasks::TaskContext;
use nalgebra::{Matrix3, Vector3};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// `config/classical.toml`.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct ClassicalConfig {
    pub gains: Gains,
    pub limits: Limits,
    pub racing: RacingGuidance,
    pub land: LandConfig,
}

#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct Gains {
    pub position_per_s: [f64; 3],
    pub velocity_per_s: [f64; 3],
    pub attitude_per_s: f64,
    /// Yaw-rate command per radian of heading error, while a heading is held
    /// ([`ClassicalController::set_heading`]); otherwise the yaw rate is zero.
    pub heading_per_s: f64,
    /// Acceleration per metre of integrated vertical velocity error, 1/s^2.
    pub altitude_integral_per_s2: f64,
}

#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct Limits {
    pub max_tilt_deg: f64,
    pub max_speed_xy_mps: f64,
    pub max_climb_mps: f64,
    pub max_descent_mps: f64,
    pub max_accel_xy_mps2: f64,
    pub max_accel_up_mps2: f64,
    pub max_accel_down_mps2: f64,
    pub min_thrust_fraction: f64,
    pub drag_feedforward: bool,
    pub max_feedforward_mps2: f64,
    /// Bound of the altitude integral's acceleration, m/s^2.
    pub max_integral_mps2: f64,
}

#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct RacingGuidance {
    pub cruise_speed_mps: f64,
    pub lookahead_m: f64,
    pub exit_m: f64,
}

#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct LandConfig {
    /// A landing begun faster than this first brakes to a hover at its height, m/s.
    pub brake_speed_mps: f64,
    /// ... for at most this long, then descends anyway, s.
    pub brake_timeout_s: f64,
    pub descent_mps: f64,
    pub final_descent_mps: f64,
    pub final_height_m: f64,
    pub ground_z_m: f64,
    pub touchdown_height_m: f64,
    pub stall_after_s: f64,
    pub stall_speed_mps: f64,
    pub stall_time_s: f64,
}

impl Validate for ClassicalConfig {
    fn validate(&self, c: &mut Checker, prefix: &str) {
        let p = join_key(prefix, "gains");
        c.range_all(&p, "position_per_s", &self.gains.position_per_s, 0.0, 20.0);
        c.range_all(&p, "velocity_per_s", &self.gains.velocity_per_s, 0.0, 50.0);
        c.range(&p, "attitude_per_s", self.gains.attitude_per_s, 0.1, 50.0);
        c.range(&p, "heading_per_s", self.gains.heading_per_s, 0.0, 20.0);
        c.range(
            &p,
            "altitude_integral_per_s2",
            self.gains.altitude_integral_per_s2,
            0.0,
            20.0,
        );
        let p = join_key(prefix, "limits");
        let l = &self.limits;
        c.range(&p, "max_tilt_deg", l.max_tilt_deg, 1.0, 85.0);
        c.range(&p, "max_speed_xy_mps", l.max_speed_xy_mps, 0.1, 50.0);
        c.range(&p, "max_climb_mps", l.max_climb_mps, 0.1, 20.0);
        c.range(&p, "max_descent_mps", l.max_descent_mps, 0.1, 20.0);
        c.range(&p, "max_accel_xy_mps2", l.max_accel_xy_mps2, 0.1, 100.0);
        c.range(&p, "max_accel_up_mps2", l.max_accel_up_mps2, 0.1, 100.0);
        // Below 0.9 g so the desired force always points up (thrust stays meaningful).
        c.range(&p, "max_accel_down_mps2", l.max_accel_down_mps2, 0.0, 8.8);
        c.range(&p, "min_thrust_fraction", l.min_thrust_fraction, 0.0, 0.5);
        c.range(
            &p,
            "max_feedforward_mps2",
            l.max_feedforward_mps2,
            0.0,
            100.0,
        );
        c.range(&p, "max_integral_mps2", l.max_integral_mps2, 0.0, 9.0);
        let p = join_key(prefix, "racing");
        let r = &self.racing;
        c.range(&p, "cruise_speed_mps", r.cruise_speed_mps, 0.1, 30.0);
        c.range(&p, "lookahead_m", r.lookahead_m, 0.1, 50.0);
        c.range(&p, "exit_m", r.exit_m, 0.0, 20.0);
        let p = join_key(prefix, "land");
        let d = &self.land;
        c.range(&p, "brake_speed_mps", d.brake_speed_mps, 0.05, 5.0);
        c.range(&p, "brake_timeout_s", d.brake_timeout_s, 0.0, 60.0);
        c.range(&p, "descent_mps", d.descent_mps, 0.05, 5.0);
        c.range(&p, "final_descent_mps", d.final_descent_mps, 0.05, 2.0);
        c.range(&p, "final_height_m", d.final_height_m, 0.0, 20.0);
        c.range(&p, "ground_z_m", d.ground_z_m, -100.0, 100.0);
        c.range(&p, "touchdown_height_m", d.touchdown_height_m, 0.0, 1.0);
        c.range(&p, "stall_after_s", d.stall_after_s, 0.0, 60.0);
        c.range(&p, "stall_speed_mps", d.stall_speed_mps, 0.0, 1.0);
        c.range(&p, "stall_time_s", d.stall_time_s, 0.02, 10.0);
    }
}

impl ClassicalConfig {
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        config::load(path)
    }

    /// `config/classical.toml` from the default config directory.
    pub fn load_default() -> Result<Self, ConfigError> {
        Self::load(&config::default_config_dir().join("classical.toml"))
    }
}

/// What the classical controller flies.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ClassicalMode {
    /// Fly the task in the input's context: racing = gate-axis guidance through the next gate,
    /// stabilize = brake to zero velocity and hold z_d, track = velocity hold at v_d.
    FollowTask,
    /// Hold a position; `None` = where the vehicle is when the mode starts.
    Hover(Option<Vector3<f64>>),
    /// Hold a world velocity.
    Velocity(Vector3<f64>),
    /// Brake to a hover at the current height (a landing begun at speed, after racing or a
    /// failsafe), then hold the horizontal position where it stopped and descend at a bounded
    /// rate; idle thrust once touchdown is detected ([`ClassicalController::landed`]).
    Land,
}

/// ENU yaw of the body x axis projected on the horizontal plane, rad.
fn yaw_of(s: &QuadState) -> f64 {
    let x = s.q * Vector3::x();
    x.y.atan2(x.x)
}

fn wrap_angle(a: f64) -> f64 {
    let w = (a + std::f64::consts::PI).rem_euclid(2.0 * std::f64::consts::PI);
    w - std::f64::consts::PI
}

/// The classical controller.
#[derive(Debug, Clone)]
pub struct ClassicalController {
    cfg: ClassicalConfig,
    map: ActionMap,
    mass: f64,
    gravity: f64,
    thrust_max: f64,
    thrust_min: f64,
    /// Body-frame drag coefficients / mass, when fed forward.
    drag_per_mass: Option<[f64; 3]>,
    tan_tilt: f64,
    hover_action: [f32; 4],
    mode: ClassicalMode,
    /// Latched hold position (Hover(None), Land).
    hold: Option<Vector3<f64>>,
    land_started: Option<f64>,
    /// Land: the height held and the time braking began, until the vehicle is slow.
    brake: Option<(f64, f64)>,
    stall_since: Option<f64>,
    landed: bool,
    /// The last velocity reference and its time: its change is fed forward as acceleration.
    last_reference: Option<(f64, Vector3<f64>)>,
    /// Heading to turn to and hold (ENU yaw, rad); `None`: yaw rate zero.
    heading: Option<f64>,
    /// The altitude integral (acceleration, m/s^2) and the time of the last step.
    altitude_integral: f64,
    last_t: Option<f64>,
}

impl ClassicalController {
    pub fn new(cfg: ClassicalConfig, vehicle: &QuadrotorFile) -> Self {
        let params = vehicle.params();
        let map = vehicle.action_map();
        let thrust_max = map.thrust_max;
        let drag_per_mass = (params.drag && cfg.limits.drag_feedforward).then(|| {
            let c = params.drag_coefficients;
            [c[0] / params.mass, c[1] / params.mass, c[2] / params.mass]
        });
        let hover_action = map.action(&Command {
            thrust: params.hover_thrust(),
            rates: [0.0; 3],
        });
        Self {
            tan_tilt: cfg.limits.max_tilt_deg.to_radians().tan(),
            thrust_min: cfg.limits.min_thrust_fraction * thrust_max,
            cfg,
            map,
            mass: params.mass,
            gravity: params.gravity,
            thrust_max,
            drag_per_mass,
            hover_action,
            mode: ClassicalMode::FollowTask,
            hold: None,
            land_started: None,
            brake: None,
            stall_since: None,
            landed: false,
            last_reference: None,
            heading: None,
            altitude_integral: 0.0,
            last_t: None,
        }
    }

    /// Turn to and hold this heading (ENU yaw, rad) in every mode, or (`None`) command zero
    /// yaw rate. Kept across [`Self::set_mode`]: the daemon lines up before racing with it.
    pub fn set_heading(&mut self, yaw: Option<f64>) {
        self.heading = yaw.filter(|y| y.is_finite());
    }

    /// The heading error (wrapped to [-pi, pi], rad) of `s` from the held heading, if any.
    pub fn heading_error(&self, s: &QuadState) -> Option<f64> {
        self.heading.map(|h| wrap_angle(h - yaw_of(s)))
    }

    pub fn mode(&self) -> ClassicalMode {
        self.mode
    }

    /// Switch mode; latched positions and touchdown state start afresh.
    pub fn set_mode(&mut self, mode: ClassicalMode) {
        self.mode = mode;
        self.clear_latches();
    }

    fn clear_latches(&mut self) {
        self.hold = match self.mode {
            ClassicalMode::Hover(Some(p)) => Some(p),
            _ => None,
        };
        self.land_started = None;
        self.brake = None;
        self.stall_since = None;
        self.landed = false;
        self.last_reference = None;
    }

    /// Land mode detected touchdown: the descent stalled (vertical speed above
    /// `-stall_speed_mps` for `stall_time_s`), as on ground contact, once descending for
    /// `stall_after_s` or at once when the height above `land.ground_z_m` is down to
    /// `land.touchdown_height_m`. Thrust is idle from then on.
    pub fn landed(&self) -> bool {
        self.landed
    }

    /// The level hover action (hover thrust, zero rates): the answer to a state that cannot be
    /// trusted.
    pub fn hover_action(&self) -> [f32; 4] {
        self.hover_action
    }

    fn update_touchdown(&mut self, s: &QuadState) {
        if self.landed {
            return;
        }
        let l = &self.cfg.land;
        // At the ground's height the descent goes on until it stalls on the ground: an
        // estimate a few centimetres low (ArduCopter's EKF near the ground) must not cut the
        // thrust in the air (a 3 cm drop at 0.3 m/s lands at 0.8 m/s).
        let down_there = s.p.z - l.ground_z_m <= l.touchdown_height_m;
        if self.hold.is_none() && !down_there {
            return; // still braking: not descending, so no stall to see
        }
        let started = *self.land_started.get_or_insert(s.t);
        if (down_there || s.t - started >= l.stall_after_s) && s.v.z > -l.stall_speed_mps {
            let since = *self.stall_since.get_or_insert(s.t);
            if s.t - since >= l.stall_time_s {
                self.landed = true;
            }
        } else {
            self.stall_since = None;
        }
    }

    /// Accumulate the vertical velocity error `e` (m/s) at time `t`: only near steady flight
    /// (|e| < 0.5 m/s) and over a sane step, bounded.
    fn integrate_altitude(&mut self, t: f64, e: f64) {
        let dt = self.last_t.map_or(0.0, |t0| t - t0);
        self.last_t = Some(t);
        if dt > 0.0 && dt < 0.1 && e.abs() < 0.5 {
            let lim = self.cfg.limits.max_integral_mps2;
            self.altitude_integral = (self.altitude_integral
                + self.cfg.gains.altitude_integral_per_s2 * e * dt)
                .clamp(-lim, lim);
        }
    }

    /// Velocity towards holding `target`, limited.
    fn position_hold(&self, s: &QuadState, target: &Vector3<f64>) -> Vector3<f64> {
        let k = self.cfg.gains.position_per_s;
        let l = &self.cfg.limits;
        let e = target - s.p;
        let mut v = Vector3::new(k[0] * e.x, k[1] * e.y, k[2] * e.z);
        let xy = v.xy().norm();
        if xy > l.max_speed_xy_mps {
            let f = l.max_speed_xy_mps / xy;
            v.x *= f;
            v.y *= f;
        }
        v.z = v.z.clamp(-l.max_descent_mps, l.max_climb_mps);
        v
    }

    /// Racing: fly along the next gate's axis. Aim at the point `lookahead` ahead of the
    /// vehicle's projection on the axis (at most `exit_m` past the gate), at cruise speed.
    fn gate_guidance(&self, s: &QuadState, task: &TaskContext) -> Vector3<f64> {
        let TaskContext::Racing(rc) = task else {
            return Vector3::zeros();
        };
        let gates = &rc.track.gates;
        if gates.is_empty() {
            return Vector3::zeros();
        }
        let g = &gates[rc.next % gates.len()];
        let r = &self.cfg.racing;
        let along = g.signed_distance(&s.p);
        let aim_along = if along < 0.0 {
            (along + r.lookahead_m).min(r.exit_m)
        } else {
            // On the exit side of the next gate: go back round to its approach.
            -r.lookahead_m
        };
        let aim = g.centre + g.normal * aim_along;
        let d = aim - s.p;
        let n = d.norm();
        if n < 1e-6 {
            return g.normal * r.cruise_speed_mps;
        }
        d * (r.cruise_speed_mps / n)
    }

    /// Acceleration feed-forward of a moving velocity reference: its change since the last
    /// step (the reference itself carries no acceleration).
    fn reference_feedforward(&mut self, t: f64, v_ref: &Vector3<f64>) -> Vector3<f64> {
        let ff = match self.last_reference {
            Some((t0, v0)) if t > t0 && t - t0 < 0.2 => (v_ref - v0) / (t - t0),
            _ => Vector3::zeros(),
        };
        self.last_reference = Some((t, *v_ref));
        let limit = self.cfg.limits.max_feedforward_mps2;
        let n = ff.norm();
        if n > limit {
            ff * (limit / n)
        } else {
            ff
        }
    }

    /// The outer loop: the velocity this step should fly.
    fn velocity_command(&mut self, s: &QuadState, task: &TaskContext) -> Vector3<f64> {
        match self.mode {
            ClassicalMode::Hover(_) => {
                let target = *self.hold.get_or_insert(s.p);
                self.position_hold(s, &target)
            }
            ClassicalMode::Velocity(v) => v,
            ClassicalMode::Land => {
                let l = &self.cfg.land;
                if self.hold.is_none() {
                    let (z, since) = *self.brake.get_or_insert((s.p.z, s.t));
                    if s.v.norm() > l.brake_speed_mps && s.t - since < l.brake_timeout_s {
                        let k = self.cfg.gains.position_per_s[2];
                        let lim = &self.cfg.limits;
                        return Vector3::new(
                            0.0,
                            0.0,
                            (k * (z - s.p.z)).clamp(-lim.max_descent_mps, lim.max_climb_mps),
                        );
                    }
                }
                let start = *self.hold.get_or_insert(s.p);
                let l = &self.cfg.land;
                let mut v = self.position_hold(s, &Vector3::new(start.x, start.y, s.p.z));
                let h = s.p.z - l.ground_z_m;
                v.z = if h > l.final_height_m {
                    -l.descent_mps
                } else {
                    -l.final_descent_mps
                };
                v
            }
            ClassicalMode::FollowTask => match task {
                TaskContext::Racing(_) => self.gate_guidance(s, task),
                TaskContext::Stabilize { z_d } => {
                    let target = Vector3::new(s.p.x, s.p.y, *z_d);
                    let mut v = self.position_hold(s, &target);
                    v.x = 0.0;
                    v.y = 0.0;
                    v
                }
                TaskContext::Track { v_d } => *v_d,
            },
        }
    }

    /// Collective thrust and body rates that fly desired acceleration `a` (world) from `s`.
    fn attitude_command(&self, s: &QuadState, a: Vector3<f64>, r: &Matrix3<f64>) -> Command<f64> {
        let l = &self.cfg.limits;
        let g = self.gravity;
        let az = a.z.clamp(-l.max_accel_down_mps2, l.max_accel_up_mps2);
        let fz = az + g;
        let amax = self.thrust_max / self.mass;
        let by_thrust = (amax * amax - fz * fz).max(0.0).sqrt();
        let lim = l.max_accel_xy_mps2.min(fz * self.tan_tilt).min(by_thrust);
        let mut f = Vector3::new(a.x, a.y, fz);
        let xy = a.xy().norm();
        if xy > lim {
            f.x *= lim / xy;
            f.y *= lim / xy;
        }
        if let Some(c) = self.drag_per_mass {
            // Thrust must also cancel drag: + R diag(c/m) R^T v.
            let vb = r.transpose() * s.v;
            f += r * Vector3::new(c[0] * vb.x, c[1] * vb.y, c[2] * vb.z);
        }
        let b3 = r.column(2).into_owned();
        let thrust = (self.mass * f.dot(&b3)).clamp(self.thrust_min, self.thrust_max);
        let n = f.norm();
        let d_b = if n > 1e-9 {
            r.transpose() * (f / n)
        } else {
            Vector3::z()
        };
        let s_xy = (d_b.x * d_b.x + d_b.y * d_b.y).sqrt();
        let angle = s_xy.atan2(d_b.z);
        let axis = if s_xy > 1e-9 {
            Vector3::new(-d_b.y / s_xy, d_b.x / s_xy, 0.0)
        } else if d_b.z < 0.0 {
            Vector3::x()
        } else {
            Vector3::zeros()
        };
        let k = self.cfg.gains.attitude_per_s * angle;
        let rm = self.map.rate_max;
        // Heading: body z rate towards the held yaw (tilt-prioritised: it only turns the
        // vehicle about its own z, which changes no force).
        let yaw_rate = self.heading_error(s).map_or(0.0, |e| {
            (self.cfg.gains.heading_per_s * e).clamp(-rm[2], rm[2])
        });
        Command {
            thrust,
            rates: [
                (k * axis.x).clamp(-rm[0], rm[0]),
                (k * axis.y).clamp(-rm[1], rm[1]),
                yaw_rate,
            ],
        }
    }

    /// The flight-controller command for this step (what [`Controller::act`] maps to an
    /// action).
    pub fn command(&mut self, input: &ControlInput<'_>) -> Command<f64> {
        let s = input.state;
        let hover = Command {
            thrust: self.mass * self.gravity,
            rates: [0.0; 3],
        };
        if !s.is_finite() {
            return hover;
        }
        if self.mode == ClassicalMode::Land {
            self.update_touchdown(s);
            if self.landed {
                return Command {
                    thrust: 0.0,
                    rates: [0.0; 3],
                };
            }
        }
        let v_cmd = self.velocity_command(s, input.task);
        let ff = match (self.mode, input.task) {
            (ClassicalMode::FollowTask, TaskContext::Track { v_d }) => {
                self.reference_feedforward(s.t, v_d)
            }
            _ => Vector3::zeros(),
        };
        let k = self.cfg.gains.velocity_per_s;
        let e = v_cmd - s.v;
        self.integrate_altitude(s.t, e.z);
        let a = Vector3::new(k[0] * e.x, k[1] * e.y, k[2] * e.z + self.altitude_integral) + ff;
        let r = s.rotation();
        let cmd = self.attitude_command(s, a, &r);
        if cmd.thrust.is_finite() && cmd.rates.iter().all(|x| x.is_finite()) {
            cmd
        } else {
            hover
        }
    }
}

impl Controller for ClassicalController {
    fn name(&self) -> String {
        "classical".to_string()
    }

    fn reset(&mut self) {
        self.clear_latches();
        self.altitude_integral = 0.0;
        self.last_t = None;
    }

    fn act(&mut self, input: &ControlInput<'_>) -> [f32; 4] {
        let cmd = self.command(input);
        let a = self.map.action(&cmd);
        if a.iter().all(|x| x.is_finite()) {
            a
        } else {
            self.hover_action
        }
    }
}
