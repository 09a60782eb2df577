//! One episode of one task: reset sampling (with the curriculum level), the task context's
//! evolution (gates passed, the velocity reference), rewards, terminations and truncation. It
//! only sees [`QuadState`]s before and after each control step, so the same code runs under the
//! single-vehicle simulator (evaluation) and the batched one (training, [`super::VecEnv`]).
//!
//! Terminations (all carry the task's crash penalty, because stabilize and track rewards are
//! negative per step and ending early must never pay): non-finite state, ground (z ≤ ground),
//! leaving the arena, body rate above the upset limit, and for racing the frame of any gate.
//! Running out of time is a truncation, not a termination; so is, in training, a stabilize
//! episode that has hovered for `train_hover_truncate_s`. In evaluation a racing episode also
//! ends (terminated, as a success) when the lap is complete.

use super::config::TasksConfig;
use super::curriculum::{self, SpeedLimits};
use super::reference::{ReferenceLimits, VelocityReference};
use super::reward;
use super::track::{Crossing, Track};
use super::{observe, RacingContext, TaskContext, TaskKind};
use crate::physics::model::{self, Actuation};
use crate::physics::{Command, QuadState, QuadrotorFile, RigidBody, VehicleParams};
use nalgebra::{UnitQuaternion, Vector3};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use std::f64::consts::PI;
use std::sync::Arc;

/// Which distributions a reset draws from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Protocol {
    /// Curriculum-limited starts; racing continues lap after lap until the time is up.
    Training,
    /// The paper's evaluation protocol (docs/DESIGN.md §9): the full ranges; racing ends after one
    /// lap.
    Evaluation,
}

/// Why an episode terminated early.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Crash {
    NonFinite,
    Ground,
    Arena,
    /// Body rate above `termination.max_body_rate_radps`.
    Upset,
    /// The frame of gate `i`.
    Gate(usize),
}

/// A gate passed during a step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GatePass {
    pub gate: usize,
    /// Distance of the crossing point from the gate centre, m.
    pub error: f64,
}

/// What one control step did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepInfo {
    pub reward: f64,
    pub terminated: bool,
    pub truncated: bool,
    pub crash: Option<Crash>,
    pub pass: Option<GatePass>,
    /// A lap was completed by this step's pass.
    pub lap_completed: bool,
    /// Stabilize: hovering at z_d after this step.
    pub hovering: bool,
}

impl StepInfo {
    pub fn done(&self) -> bool {
        self.terminated || self.truncated
    }
}

fn uniform<R: Rng>(rng: &mut R, lo: f64, hi: f64) -> f64 {
    lo + (hi - lo) * rng.random::<f64>()
}

/// The simulator body for a reset state: motors at hover thrust, rate integral zero.
pub fn initial_body(s: &QuadState, params: &VehicleParams) -> RigidBody<f64> {
    RigidBody::from_quad_state(s, params.hover_thrust() / 4.0)
}

/// The lowest height a vehicle starting in `s` reaches within `horizon` seconds with no
/// control input: the command stays at hover thrust and zero body rates (what the reset's motors
/// spin at), simulated with the shared physics, drag and tilt included. Heights shift with the
/// start height one to one (nothing in the model depends on z), so one run tells how far to
/// raise a start.
///
/// Resets are frequent early in training, so this runs [`CHECK_STEPS`] RK4 steps over the
/// horizon (5 ms for 1 s) instead of the vehicle's 1 ms sub-step: five times cheaper, and the
/// lowest height agrees within a centimetre, well inside the start rule's margin.
pub fn uncontrolled_lowest_height(params: &VehicleParams, s: &QuadState, horizon: f64) -> f64 {
    let mut coarse = params.clone();
    coarse.substep = (horizon / CHECK_STEPS as f64).max(params.substep);
    let mut body = initial_body(s, &coarse);
    let k = model::Coefficients::of(&coarse);
    let act = Actuation::Rates(Command {
        thrust: params.hover_thrust(),
        rates: [0.0; 3],
    });
    let n = (horizon / coarse.substep).round() as usize;
    let mut lowest = body.p[2];
    for _ in 0..n {
        model::substep_with(&coarse, &k, &mut body, &act);
        lowest = lowest.min(body.p[2]);
    }
    lowest
}

/// Integration steps of the start-height check.
pub const CHECK_STEPS: usize = 200;

/// One environment: one task, its RNG, its episode.
#[derive(Debug, Clone)]
pub struct TaskEnv {
    kind: TaskKind,
    cfg: Arc<TasksConfig>,
    protocol: Protocol,
    ctx: TaskContext,
    /// The track this episode flies (racing; `cfg.track` outside training).
    track: Arc<Track>,
    rng: StdRng,
    reference: VelocityReference,
    params: VehicleParams,
    dt: f64,
    max_steps: u32,
    steps: u32,
    /// Training stabilize: truncate after this many consecutive hovering steps (0 = never).
    hover_truncate_steps: u32,
    /// Consecutive hovering steps up to now.
    hover_steps: u32,
    a_prev: [f32; 4],
    a_reset: [f32; 4],
    episode_return: f64,
    /// The crash that ended the last step, if any (read by `VecEnv` for training logs).
    last_crash: Option<Crash>,
    total_samples: u64,
}

impl TaskEnv {
    /// An environment of task `kind` seeded with `seed`; call [`Self::reset`] before stepping.
    pub fn new(
        cfg: Arc<TasksConfig>,
        kind: TaskKind,
        vehicle: &QuadrotorFile,
        seed: u64,
        protocol: Protocol,
    ) -> Self {
        let params = vehicle.params();
        let hover = Command {
            thrust: params.hover_thrust(),
            rates: [0.0; 3],
        };
        let a_reset = vehicle.action_map().action(&hover);
        let dt = vehicle.control_dt();
        let episode_s = cfg.episode_s(kind);
        let hover_truncate_steps = match (kind, protocol) {
            (TaskKind::Stabilize, Protocol::Training) => {
                (cfg.file.stabilize.train_hover_truncate_s / dt).round() as u32
            }
            _ => 0,
        };
        let ctx = match kind {
            TaskKind::Racing => TaskContext::racing(cfg.track.clone()),
            TaskKind::Stabilize => TaskContext::Stabilize { z_d: 0.0 },
            TaskKind::Track => TaskContext::Track {
                v_d: Vector3::zeros(),
            },
        };
        let reference = VelocityReference::new(
            Self::reference_limits(&cfg, SpeedLimits { xy: 0.0, z: 0.0 }),
            Vector3::zeros(),
        );
        Self {
            kind,
            protocol,
            ctx,
            track: cfg.track.clone(),
            rng: StdRng::seed_from_u64(seed),
            reference,
            params,
            dt,
            max_steps: ((episode_s / dt).round() as u32).max(1),
            steps: 0,
            hover_truncate_steps,
            hover_steps: 0,
            a_prev: a_reset,
            a_reset,
            episode_return: 0.0,
            last_crash: None,
            total_samples: 0,
            cfg,
        }
    }

    fn reference_limits(cfg: &TasksConfig, s: SpeedLimits) -> ReferenceLimits {
        let t = &cfg.file.track;
        ReferenceLimits {
            speed_xy: s.xy,
            speed_z: s.z,
            accel_xy: t.accel_max_xy_mps2,
            accel_z: t.accel_max_z_mps2,
            walk: t.accel_walk_mps2_per_sqrt_s,
            z_range: t.reference_z_range_m,
        }
    }

    pub fn kind(&self) -> TaskKind {
        self.kind
    }

    pub fn context(&self) -> &TaskContext {
        &self.ctx
    }

    /// The previous action (what the observation calls a_prev).
    pub fn a_prev(&self) -> &[f32; 4] {
        &self.a_prev
    }

    /// Control steps taken in this episode.
    pub fn steps(&self) -> u32 {
        self.steps
    }

    /// Episode length in control steps (truncation).
    pub fn max_steps(&self) -> u32 {
        self.max_steps
    }

    /// Time since the episode started, s.
    pub fn time(&self) -> f64 {
        self.steps as f64 * self.dt
    }

    /// The crash that ended the latest step, if it ended in one.
    pub fn last_crash(&self) -> Option<Crash> {
        self.last_crash
    }

    pub fn episode_return(&self) -> f64 {
        self.episode_return
    }

    /// The total training samples so far (drives the curricula at the next reset).
    pub fn set_total_samples(&mut self, samples: u64) {
        self.total_samples = samples;
    }

    /// The speed limits the next reset draws from: the curriculum's in training, the full
    /// ranges in evaluation. Racing has no curriculum (zero).
    pub fn speed_limits(&self) -> SpeedLimits {
        let f = &self.cfg.file;
        match (self.kind, self.protocol) {
            (TaskKind::Racing, _) => SpeedLimits { xy: 0.0, z: 0.0 },
            (TaskKind::Stabilize, Protocol::Training) => {
                curriculum::stabilize_limits(&f.stabilize.curriculum, self.total_samples)
            }
            (TaskKind::Stabilize, Protocol::Evaluation) => SpeedLimits {
                xy: f.stabilize.curriculum.max_xy_mps,
                z: f.stabilize.curriculum.max_z_mps,
            },
            (TaskKind::Track, Protocol::Training) => {
                curriculum::track_limits(&f.track.curriculum, self.total_samples)
            }
            (TaskKind::Track, Protocol::Evaluation) => SpeedLimits {
                xy: f.track.curriculum.max_xy_mps,
                z: f.track.curriculum.max_z_mps,
            },
        }
    }

    /// Start a new episode; returns the initial kinematic state (t = 0, acc = 0; the caller
    /// puts it into its simulator with [`initial_body`] and reads back the full state).
    pub fn reset(&mut self) -> QuadState {
        self.steps = 0;
        self.hover_steps = 0;
        self.last_crash = None;
        self.episode_return = 0.0;
        self.a_prev = self.a_reset;
        let limits = self.speed_limits();
        match self.kind {
            TaskKind::Racing => self.reset_racing(),
            TaskKind::Stabilize => self.reset_stabilize(limits),
            TaskKind::Track => self.reset_track(limits),
        }
    }

    /// Racing: the episode's track (in training one of the training tracks), then a training
    /// start in front of a random gate (`track_start_share` of them) or a start in the box.
    fn reset_racing(&mut self) -> QuadState {
        let cfg = self.cfg.clone();
        let rng = &mut self.rng;
        self.track = match (self.protocol, cfg.training_tracks.len()) {
            (Protocol::Training, n) if n > 1 => cfg.training_tracks[rng.random_range(0..n)].clone(),
            _ => cfg.track.clone(),
        };
        if self.protocol == Protocol::Training
            && !self.track.gates.is_empty()
            && rng.random::<f64>() < cfg.file.racing.track_start_share
        {
            self.start_before_gate()
        } else {
            self.start_in_box()
        }
    }

    /// A racing start on a random gate's centre line, moving through it.
    fn start_before_gate(&mut self) -> QuadState {
        let cfg = self.cfg.clone();
        let f = &cfg.file;
        let rng = &mut self.rng;
        let tr = &self.track;
        let r = &f.racing;
        let k = rng.random_range(0..tr.gates.len());
        let [near, far] = r.track_start_distance_m;
        let (p, yaw) = tr.centre_line_start(k, uniform(rng, near, far));
        let normal = tr.gates[k].normal;
        let speed = uniform(rng, 0.0, r.track_start_speed_mps);
        // laps count from this gate on (`passed` starts at 0)
        self.ctx = TaskContext::Racing(RacingContext {
            track: tr.clone(),
            next: k,
            passed: 0,
        });
        let mut s = QuadState::at_rest(p);
        s.q = UnitQuaternion::from_euler_angles(0.0, 0.0, yaw);
        s.v = normal * speed;
        s
    }

    /// A racing start in the track's start box: level, at rest, facing the first gate.
    fn start_in_box(&mut self) -> QuadState {
        let rng = &mut self.rng;
        let tr = &self.track;
        let mut p = tr.start_centre;
        for k in 0..3 {
            let h = tr.start_half_extent[k];
            p[k] += uniform(rng, -h, h);
        }
        // Level, at rest, facing the first gate.
        let yaw = tr.heading_to_gate(0, &p);
        self.ctx = TaskContext::racing(tr.clone());
        let mut s = QuadState::at_rest(p);
        s.q = UnitQuaternion::from_euler_angles(0.0, 0.0, yaw);
        s
    }

    /// Stabilize: a random attitude, velocity (within the curriculum's `limits`) and body rate
    /// near a random target height, raised until it does not fall to the ground uncontrolled.
    fn reset_stabilize(&mut self, limits: SpeedLimits) -> QuadState {
        let cfg = self.cfg.clone();
        let f = &cfg.file;
        let rng = &mut self.rng;
        let c = &f.stabilize;
        let z_d = uniform(rng, c.z_d_range_m[0], c.z_d_range_m[1]);
        let tilt_max = c.start_tilt_max_deg.to_radians();
        let roll = uniform(rng, -tilt_max, tilt_max);
        let pitch = uniform(rng, -tilt_max, tilt_max);
        let yaw = uniform(rng, -PI, PI);
        let q = UnitQuaternion::from_euler_angles(roll, pitch, yaw);
        let v = Vector3::new(
            uniform(rng, -limits.xy, limits.xy),
            uniform(rng, -limits.xy, limits.xy),
            uniform(rng, -limits.z, limits.z),
        );
        let w = c.start_rate_max_radps;
        let omega = Vector3::new(
            uniform(rng, -w, w),
            uniform(rng, -w, w),
            uniform(rng, -w, w),
        );
        let x = uniform(rng, -c.start_xy_m, c.start_xy_m);
        let y = uniform(rng, -c.start_xy_m, c.start_xy_m);
        let spread = c.start_height_spread_m;
        let z0 = z_d + uniform(rng, -spread, spread);
        let mut s = QuadState::at_rest(Vector3::new(x, y, z0));
        s.q = q;
        s.v = v;
        s.omega = omega;
        // Raise the start until, uncontrolled, it stays fall_margin_m above the ground
        // for fall_horizon_s (paper: "will not crash within one second").
        let floor = f.termination.ground_z_m + c.fall_margin_m;
        let lowest = uncontrolled_lowest_height(&self.params, &s, c.fall_horizon_s);
        s.p.z += (floor - lowest).max(0.0);
        self.ctx = TaskContext::Stabilize { z_d };
        s
    }

    /// Track: level at rest at a random point with a random heading, and a new velocity
    /// reference within the curriculum's `limits`.
    fn reset_track(&mut self, limits: SpeedLimits) -> QuadState {
        let cfg = self.cfg.clone();
        let f = &cfg.file;
        let rng = &mut self.rng;
        let c = &f.track;
        let p = Vector3::new(
            uniform(rng, -c.start_xy_m, c.start_xy_m),
            uniform(rng, -c.start_xy_m, c.start_xy_m),
            uniform(rng, c.start_z_range_m[0], c.start_z_range_m[1]),
        );
        let yaw = uniform(rng, -PI, PI);
        self.reference = VelocityReference::new(Self::reference_limits(&cfg, limits), p);
        self.ctx = TaskContext::Track {
            v_d: self.reference.v,
        };
        let mut s = QuadState::at_rest(p);
        s.q = UnitQuaternion::from_euler_angles(0.0, 0.0, yaw);
        s
    }

    fn crash_of(&self, s: &QuadState) -> Option<Crash> {
        let f = &self.cfg.file;
        if !s.is_finite() {
            return Some(Crash::NonFinite);
        }
        if s.p.z <= f.termination.ground_z_m {
            return Some(Crash::Ground);
        }
        let in_box =
            |min: &[f64; 3], max: &[f64; 3]| (0..3).all(|k| s.p[k] > min[k] && s.p[k] < max[k]);
        let inside = match self.kind {
            TaskKind::Racing => self.track.in_arena(&s.p),
            TaskKind::Stabilize => in_box(&f.stabilize.arena_min_m, &f.stabilize.arena_max_m),
            TaskKind::Track => in_box(&f.track.arena_min_m, &f.track.arena_max_m),
        };
        if !inside {
            return Some(Crash::Arena);
        }
        if s.omega.norm() > f.termination.max_body_rate_radps {
            return Some(Crash::Upset);
        }
        None
    }

    /// Account for one control step: `prev` was the state the action was chosen on, `next` the
    /// state after it. Updates the context (gates, reference), a_prev and the return.
    pub fn step(&mut self, prev: &QuadState, next: &QuadState, action: &[f32; 4]) -> StepInfo {
        let mut crash = self.crash_of(next);
        let mut pass = None;
        let mut lap_completed = false;
        let mut hovering = false;
        // Borrowed, not cloned: an Arc count touched by every environment every step would
        // bounce one cache line between the worker threads.
        let f = &self.cfg.file;
        let reward = match &mut self.ctx {
            TaskContext::Racing(rc) => {
                // The context flies this episode's track (`self.track`).
                let track = &self.track;
                let next_gate = rc.next % track.len();
                let gate = &track.gates[next_gate];
                let d_prev = (prev.p - gate.centre).norm();
                let d_now = (next.p - gate.centre).norm();
                for (i, g) in track.gates.iter().enumerate() {
                    match g.crossing(&prev.p, &next.p) {
                        Crossing::Frame { .. } => {
                            crash.get_or_insert(Crash::Gate(i));
                        }
                        Crossing::Pass { error, .. } if i == next_gate && crash.is_none() => {
                            pass = Some(GatePass { gate: i, error });
                        }
                        _ => {}
                    }
                }
                if crash.is_some() {
                    pass = None;
                }
                if pass.is_some() {
                    rc.next = track.after(next_gate);
                    rc.passed += 1;
                    lap_completed = rc.passed % track.len() as u32 == 0;
                }
                let target = track.gates[rc.next].centre;
                reward::racing_terms(
                    &f.racing,
                    d_prev,
                    d_now,
                    next,
                    &target,
                    action,
                    &self.a_prev,
                    pass.map(|p| p.error),
                    crash.is_some(),
                )
                .total()
            }
            TaskContext::Stabilize { z_d } => {
                hovering = crash.is_none() && reward::is_hovering(&f.stabilize, next, *z_d);
                reward::stabilize_terms(
                    &f.stabilize,
                    f.termination.ground_z_m,
                    next,
                    *z_d,
                    action,
                    &self.a_prev,
                    crash.is_some(),
                )
                .total()
            }
            TaskContext::Track { v_d } => {
                self.reference.step(self.dt, &mut self.rng);
                *v_d = self.reference.v;
                reward::track_terms(&f.track, next, v_d, action, &self.a_prev, crash.is_some())
                    .total()
            }
        };
        // A non-finite state gives a non-finite reward; learning must never see one.
        let reward = if reward.is_finite() {
            reward
        } else {
            self.crash_penalty()
        };
        self.steps += 1;
        self.a_prev = *action;
        self.episode_return += reward;
        self.last_crash = crash;
        let lap_end = self.protocol == Protocol::Evaluation && lap_completed;
        let terminated = crash.is_some() || lap_end;
        self.hover_steps = if hovering { self.hover_steps + 1 } else { 0 };
        let hovered_enough =
            self.hover_truncate_steps > 0 && self.hover_steps >= self.hover_truncate_steps;
        StepInfo {
            reward,
            terminated,
            truncated: !terminated && (self.steps >= self.max_steps || hovered_enough),
            crash,
            pass,
            lap_completed,
            hovering,
        }
    }

    fn crash_penalty(&self) -> f64 {
        let f = &self.cfg.file;
        match self.kind {
            TaskKind::Racing => f.racing.crash,
            TaskKind::Stabilize => f.stabilize.crash,
            TaskKind::Track => f.track.crash,
        }
    }

    /// The observation of `state` in this episode ([`super::observe`] with this context and
    /// a_prev).
    pub fn observe(&self, state: &QuadState, out: &mut [f32]) {
        observe(&self.ctx, state, &self.a_prev, out);
    }

    /// The racing context, when this is a racing environment.
    pub fn racing(&self) -> Option<&RacingContext> {
        match &self.ctx {
            TaskContext::Racing(rc) => Some(rc),
            _ => None,
        }
    }
}
