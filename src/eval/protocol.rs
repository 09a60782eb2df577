//! The paper's evaluation protocol (docs/DESIGN.md §9) in simulation, for any [`Controller`]:
//! episodes of a learned task through [`TaskEnv`] (the code path training uses) on the
//! single-vehicle simulator, with the configured sensor model between the true state and the
//! controller, and the metrics computed on the true state. Plus the classical controller's two
//! scenarios, hover and land.
//!
//! Metrics:
//! - racing: success rate = episodes that complete a lap without a crash; mean gate error =
//!   mean distance of the crossing point from the gate centre over every pass; lap time = mean
//!   time from the start to the pass that completes the lap, over successful episodes.
//! - stabilize: t_half = first time ‖v‖ ≤ ‖v0‖ / 2; t_full = the time from which ‖v‖ stays
//!   below `hover_speed_mps` (0.5 m/s) to the end of the episode (means over episodes that
//!   reach them); success = hovering (‖v‖ < 0.5 m/s and within the height tolerance of z_d) at
//!   the end.
//! - track: e_v = mean over the episode of ‖v − v_d‖ (mean over episodes); success = no crash.
//! - hover: the largest position error over the hold; success = within the tolerance.
//! - land: vertical speed at touchdown (first step at z ≤ ground); success = below the limit.

use crate::control::{ClassicalController, ClassicalMode, ControlInput, Controller};
use crate::link::hover_throttle::HoverThrottle;
use crate::link::thrust_curve::ThrustCurve;
use crate::physics::sensors::SensorModel;
use crate::physics::{ActionMap, QuadState, Quadrotor, QuadrotorFile, Variation};
use crate::tasks::channel::CommandChannel;
use crate::tasks::config::{ShareByTask, TrainingLinkConfig};
use crate::tasks::episode::initial_body;
use crate::tasks::{derive_seed, Protocol, StepInfo, TaskContext, TaskEnv, TaskKind, TasksConfig};
use crate::trace::{FlightTrace, TraceRow};
use nalgebra::Vector3;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use std::sync::Arc;

/// What `quadpilot eval` can evaluate.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum EvalTask {
    Racing,
    Stabilize,
    #[value(alias = "tracking")]
    Track,
    /// Classical controller only: hold a point for `hover.duration_s`.
    Hover,
    /// Classical controller only: land from a hover.
    Land,
}

impl EvalTask {
    pub const ALL: [EvalTask; 5] = [
        EvalTask::Racing,
        EvalTask::Stabilize,
        EvalTask::Track,
        EvalTask::Hover,
        EvalTask::Land,
    ];

    pub fn name(self) -> &'static str {
        match self {
            EvalTask::Racing => "racing",
            EvalTask::Stabilize => "stabilize",
            EvalTask::Track => "track",
            EvalTask::Hover => "hover",
            EvalTask::Land => "land",
        }
    }

    /// The learned task, for racing, stabilize and track.
    pub fn learned(self) -> Option<TaskKind> {
        match self {
            EvalTask::Racing => Some(TaskKind::Racing),
            EvalTask::Stabilize => Some(TaskKind::Stabilize),
            EvalTask::Track => Some(TaskKind::Track),
            EvalTask::Hover | EvalTask::Land => None,
        }
    }

    fn stream(self) -> u64 {
        self as u64
    }
}

/// The metrics of one task (fields that do not apply to the task are `None`).
#[derive(Debug, Clone, PartialEq)]
pub struct TaskMetrics {
    pub task: EvalTask,
    pub controller: String,
    pub seed: u64,
    pub episodes: usize,
    pub success_rate: f64,
    pub crash_rate: f64,
    pub mean_gate_error_m: Option<f64>,
    pub lap_time_s: Option<f64>,
    /// Racing: mean gates passed per episode.
    pub gates_passed: Option<f64>,
    pub t_half_s: Option<f64>,
    pub t_full_s: Option<f64>,
    pub velocity_error_mps: Option<f64>,
    /// Hover: the largest position error of any episode.
    pub max_position_error_m: Option<f64>,
    /// Land: mean and largest vertical speed at touchdown.
    pub touchdown_speed_mps: Option<f64>,
    pub max_touchdown_speed_mps: Option<f64>,
}

impl TaskMetrics {
    fn empty(task: EvalTask, controller: String, seed: u64, episodes: usize) -> Self {
        Self {
            task,
            controller,
            seed,
            episodes,
            success_rate: 0.0,
            crash_rate: 0.0,
            mean_gate_error_m: None,
            lap_time_s: None,
            gates_passed: None,
            t_half_s: None,
            t_full_s: None,
            velocity_error_mps: None,
            max_position_error_m: None,
            touchdown_speed_mps: None,
            max_touchdown_speed_mps: None,
        }
    }
}

fn mean(xs: &[f64]) -> Option<f64> {
    (!xs.is_empty()).then(|| xs.iter().sum::<f64>() / xs.len() as f64)
}

/// Everything an evaluation reads from the config directory.
#[derive(Debug, Clone)]
pub struct EvalSetup {
    pub vehicle: QuadrotorFile,
    pub tasks: Arc<TasksConfig>,
    /// The setpoint link every episode flies ([`EvalSetup::PERFECT_LINK`] for the paper's
    /// protocol; `eval --link-delay-steps/--link-loss` degrade it).
    pub link: TrainingLinkConfig,
    /// How the flown vehicle differs from `vehicle`, which the controller believes
    /// ([`Variation::NOMINAL`] for the paper's protocol; `eval --robustness` sweeps it).
    pub plant: Variation,
    /// How the controller's newtons reach the vehicle's mixer: `None` as commanded (the paper's
    /// protocol); `Some` through the daemon's thrust curve and the autopilot's
    /// (`eval --robustness --hover-estimate`).
    pub thrust: Option<FlownThrust>,
}

/// The daemon's way from newtons to the vehicle: it turns the controller's newtons into a
/// throttle on its own curve (`[link.thrust_curve]`, re-calibrated in flight by
/// [`HoverThrottle`]), and the autopilot turns that throttle back into newtons on the curve the
/// vehicle was set up with (the same config; the plant's [`Variation::hover_throttle`] is what
/// that setup got wrong). Equal curves pass the newtons through, up to the curve's range.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FlownThrust {
    /// The curve the vehicle's autopilot was set up with.
    pub configured: ThrustCurve,
    /// The curve the daemon flies.
    pub calibrated: ThrustCurve,
}

impl FlownThrust {
    /// Newtons the autopilot asks of the motors for `newtons` commanded.
    pub fn thrust(&self, newtons: f64) -> f64 {
        self.configured.thrust(self.calibrated.throttle(newtons))
    }
}

/// The classical controller holding `target` (its hover mode) in an evaluation [`Sim`], one
/// control step at a time: the hover task's episodes and the thrust calibration's hover.
struct HoverHold {
    ctx: TaskContext,
    a_prev: [f32; 4],
}

impl HoverHold {
    fn start(ctrl: &mut ClassicalController, target: Vector3<f64>) -> Self {
        ctrl.set_mode(ClassicalMode::Hover(Some(target)));
        Self {
            ctx: TaskContext::Stabilize { z_d: target.z },
            a_prev: ctrl.hover_action(),
        }
    }

    /// The action for state `s`, as the sensor model shows it.
    fn act(&mut self, ctrl: &mut ClassicalController, sim: &mut Sim, s: &QuadState) -> [f32; 4] {
        let seen = sim.seen(s);
        let a = ctrl.act(&ControlInput {
            state: &seen,
            task: &self.ctx,
            a_prev: self.a_prev,
        });
        self.a_prev = a;
        a
    }
}

/// Seconds of the hover that calibrates the thrust curve before a robustness point's episodes:
/// about 12 time constants of the shipped estimator (0.8 s), what the daemon's takeoff and
/// hover give it before a task starts.
pub const CALIBRATION_HOVER_S: f64 = 10.0;

/// Hover the classical controller (the daemon's fallback) at rest 2 m above the ground for
/// [`CALIBRATION_HOVER_S`] while `estimate` learns the plant's hover throttle from the throttle
/// sent and the state the sensor model reports, as the daemon's airborne ticks do; the curve
/// the estimate calibrates is flown from the next step. Returns the estimator after the hover.
pub fn calibrate_hover_throttle(
    setup: &EvalSetup,
    ctrl: &mut ClassicalController,
    configured: ThrustCurve,
    mut estimate: HoverThrottle,
    seed: u64,
) -> HoverThrottle {
    let ground = setup.tasks.file.termination.ground_z_m;
    let target = Vector3::new(0.0, 0.0, ground + 2.0);
    let mut cal = setup.clone();
    cal.thrust = Some(FlownThrust {
        configured,
        calibrated: estimate.curve(),
    });
    let (mut sim, mut s) = Sim::new(&cal, &QuadState::at_rest(target), seed);
    let mut hold = HoverHold::start(ctrl, target);
    let steps = (CALIBRATION_HOVER_S / sim.dt).round() as usize;
    for _ in 0..steps {
        let a = hold.act(ctrl, &mut sim, &s);
        let throttle = estimate.curve().throttle(sim.map.command(&a).thrust);
        s = sim.step(&a);
        let seen = sim.seen(&s);
        if estimate.update(throttle, &seen, ground, sim.dt) {
            if let Some(t) = &mut sim.thrust {
                t.calibrated = estimate.curve();
            }
        }
        if !s.is_finite() || s.p.z <= ground {
            break;
        }
    }
    estimate
}

impl EvalSetup {
    /// No delay, no loss: the paper's protocol.
    pub const PERFECT_LINK: TrainingLinkConfig = TrainingLinkConfig {
        tasks: Vec::new(),
        share: 0.0,
        share_by_task: ShareByTask::NONE,
        delay_steps: [0, 0],
        hold_probability: 0.0,
        widen_over: None,
    };

    /// Every episode's setpoints arrive `delay_steps` control steps late and each is lost with
    /// `loss` (the vehicle keeps the last one).
    pub fn degraded_link(delay_steps: u32, loss: f64) -> TrainingLinkConfig {
        TrainingLinkConfig {
            tasks: TaskKind::LEARNED.to_vec(),
            share: 1.0,
            share_by_task: ShareByTask::NONE,
            delay_steps: [delay_steps, delay_steps],
            hold_probability: loss,
            widen_over: None,
        }
    }
}

/// One simulated vehicle with its sensor model.
struct Sim {
    quad: Quadrotor,
    sensors: SensorModel,
    map: ActionMap,
    thrust: Option<FlownThrust>,
    dt: f64,
}

impl Sim {
    fn new(setup: &EvalSetup, s0: &QuadState, seed: u64) -> (Self, QuadState) {
        let vehicle = &setup.vehicle;
        let params = setup.plant.apply(&vehicle.params());
        let mut quad = Quadrotor::hovering_at(params.clone(), [0.0; 3]);
        quad.body = initial_body(s0, &params);
        quad.t = 0.0;
        let s = quad.state();
        let sim = Self {
            quad,
            sensors: SensorModel::new(vehicle.sensors.clone(), seed),
            map: vehicle.action_map(),
            thrust: setup.thrust,
            dt: vehicle.control_dt(),
        };
        (sim, s)
    }

    fn seen(&mut self, s: &QuadState) -> QuadState {
        self.sensors.observe(s)
    }

    fn step(&mut self, a: &[f32; 4]) -> QuadState {
        let mut cmd = self.map.command(a);
        if let Some(t) = &self.thrust {
            cmd.thrust = t.thrust(cmd.thrust);
        }
        self.quad.step(&cmd, self.dt);
        self.quad.state()
    }
}

fn row(s: &QuadState, a: &[f32; 4], reward: f64, reference: [f64; 3], next_gate: i64) -> TraceRow {
    let q = s.q.quaternion();
    TraceRow {
        t: s.t,
        p: s.p.into(),
        v: s.v.into(),
        q: [q.w, q.i, q.j, q.k],
        omega: s.omega.into(),
        action: *a,
        reward,
        reference,
        next_gate,
    }
}

fn reference_of(ctx: &TaskContext) -> ([f64; 3], i64) {
    match ctx {
        TaskContext::Racing(rc) => {
            let g = &rc.track.gates[rc.next % rc.track.len().max(1)];
            (g.centre.into(), rc.next as i64)
        }
        TaskContext::Stabilize { z_d } => ([f64::NAN, f64::NAN, *z_d], -1),
        TaskContext::Track { v_d } => ((*v_d).into(), -1),
    }
}

/// Whether episode `ep` is the one `trace` (if any) records.
fn records(trace: &Option<&mut FlightTrace>, ep: usize) -> bool {
    trace.as_deref().is_some_and(|tr| tr.episode == ep)
}

/// Evaluate `controller` on learned task `kind`: `episodes` episodes from the protocol's start
/// distribution, seeded from `seed` (the same starts for every controller). When `trace` is
/// given, its `episode` is recorded into it.
pub fn evaluate_learned(
    setup: &EvalSetup,
    controller: &mut dyn Controller,
    kind: TaskKind,
    episodes: usize,
    seed: u64,
    mut trace: Option<&mut FlightTrace>,
) -> TaskMetrics {
    let task = match kind {
        TaskKind::Racing => EvalTask::Racing,
        TaskKind::Stabilize => EvalTask::Stabilize,
        TaskKind::Track => EvalTask::Track,
    };
    let m = TaskMetrics::empty(task, controller.name(), seed, episodes);
    let mut tally = LearnedTally::default();
    let task_seed = derive_seed(seed, task.stream());
    for ep in 0..episodes {
        let ep_seed = derive_seed(task_seed, ep as u64);
        let ep_trace = if records(&trace, ep) {
            trace.as_deref_mut()
        } else {
            None
        };
        let end = fly_learned_episode(
            setup,
            controller,
            kind,
            ep_seed,
            ep_trace,
            &mut tally.gate_errors,
        );
        tracing::debug!(
            task = task.name(),
            episode = ep,
            start_speed_mps = end.start_speed,
            start_height_m = end.start_height,
            end_t_s = end.time,
            crash = ?end.info.crash,
            hovering = end.info.hovering,
            t_half_s = ?end.t_half,
            t_full_s = ?end.slow_since,
            gates = end.passes,
            "evaluation episode"
        );
        tally.add(kind, &end);
    }
    tally.metrics(m, kind, episodes)
}

/// How one episode of a learned task ended, and what its metrics need.
#[derive(Debug, Clone, Copy)]
struct LearnedEpisode {
    /// The last step's outcome (crash, lap, hovering).
    info: StepInfo,
    start_speed: f64,
    start_height: f64,
    /// Episode time at the end, s.
    time: f64,
    /// First time the speed was at most half the start speed.
    t_half: Option<f64>,
    /// Since when the speed has stayed below `hover_speed_mps` (to the end).
    slow_since: Option<f64>,
    /// Track: mean of |v - v_d| over the episode's steps.
    velocity_error: f64,
    /// Racing: gates passed.
    passes: u32,
}

/// One episode of learned task `kind` from the start seeded by `ep_seed`: the controller sees
/// the sensor model's state through the training link's channel, the metrics are taken on the
/// true state. Each gate pass's error goes to `gate_errors`; `trace`, when given, records the
/// episode.
fn fly_learned_episode(
    setup: &EvalSetup,
    controller: &mut dyn Controller,
    kind: TaskKind,
    ep_seed: u64,
    mut trace: Option<&mut FlightTrace>,
    gate_errors: &mut Vec<f64>,
) -> LearnedEpisode {
    let hover_speed = setup.tasks.file.stabilize.hover_speed_mps;
    let mut env = TaskEnv::new(
        setup.tasks.clone(),
        kind,
        &setup.vehicle,
        ep_seed,
        Protocol::Evaluation,
    );
    let s0 = env.reset();
    let (mut sim, mut s) = Sim::new(setup, &s0, derive_seed(ep_seed, 1));
    let mut link = CommandChannel::new(&setup.link, kind, derive_seed(ep_seed, 2));
    link.reset(env.a_prev());
    controller.reset();
    if let Some(tr) = trace.as_deref_mut() {
        let (r, g) = reference_of(env.context());
        tr.rows.push(row(&s, env.a_prev(), 0.0, r, g));
    }
    let v0 = s.v.norm();
    let mut t_half = (v0 <= 0.0).then_some(0.0);
    let mut slow_since = (v0 < hover_speed).then_some(0.0);
    let mut e_v_sum = 0.0;
    let mut passes = 0u32;
    let info = loop {
        let seen = sim.seen(&s);
        let a = controller.act(&ControlInput {
            state: &seen,
            task: env.context(),
            a_prev: *env.a_prev(),
        });
        let next = sim.step(&link.transmit(&a));
        let info = env.step(&s, &next, &a);
        let t = next.t;
        let speed = next.v.norm();
        if t_half.is_none() && speed <= 0.5 * v0 {
            t_half = Some(t);
        }
        if speed < hover_speed {
            slow_since.get_or_insert(t);
        } else {
            slow_since = None;
        }
        if let TaskContext::Track { v_d } = env.context() {
            e_v_sum += (next.v - v_d).norm();
        }
        if let Some(p) = info.pass {
            gate_errors.push(p.error);
            passes += 1;
        }
        if let Some(tr) = trace.as_deref_mut() {
            let (r, g) = reference_of(env.context());
            tr.rows.push(row(&next, &a, info.reward, r, g));
        }
        s = next;
        if info.done() {
            break info;
        }
    };
    LearnedEpisode {
        info,
        start_speed: v0,
        start_height: s0.p.z,
        time: env.time(),
        t_half,
        slow_since,
        velocity_error: e_v_sum / env.steps().max(1) as f64,
        passes,
    }
}

/// The learned-task metrics summed over episodes, in episode order.
#[derive(Debug, Default)]
struct LearnedTally {
    successes: usize,
    crashes: usize,
    gate_errors: Vec<f64>,
    lap_times: Vec<f64>,
    gates_passed: Vec<f64>,
    t_halves: Vec<f64>,
    t_fulls: Vec<f64>,
    e_vs: Vec<f64>,
}

impl LearnedTally {
    /// Count one episode of `kind` (its gate errors are already in `gate_errors`).
    fn add(&mut self, kind: TaskKind, e: &LearnedEpisode) {
        let crashed = e.info.crash.is_some();
        if crashed {
            self.crashes += 1;
        }
        match kind {
            TaskKind::Racing => {
                self.gates_passed.push(e.passes as f64);
                if e.info.lap_completed && !crashed {
                    self.successes += 1;
                    self.lap_times.push(e.time);
                }
            }
            TaskKind::Stabilize => {
                if let Some(t) = e.t_half {
                    self.t_halves.push(t);
                }
                if !crashed && e.info.hovering {
                    self.successes += 1;
                    if let Some(t) = e.slow_since {
                        self.t_fulls.push(t);
                    }
                }
            }
            TaskKind::Track => {
                if !crashed {
                    self.successes += 1;
                }
                self.e_vs.push(e.velocity_error);
            }
        }
    }

    /// The metrics of `episodes` episodes of `kind` into `m`.
    fn metrics(&self, mut m: TaskMetrics, kind: TaskKind, episodes: usize) -> TaskMetrics {
        let n = episodes.max(1) as f64;
        m.success_rate = self.successes as f64 / n;
        m.crash_rate = self.crashes as f64 / n;
        match kind {
            TaskKind::Racing => {
                m.mean_gate_error_m = mean(&self.gate_errors);
                m.lap_time_s = mean(&self.lap_times);
                m.gates_passed = mean(&self.gates_passed);
            }
            TaskKind::Stabilize => {
                m.t_half_s = mean(&self.t_halves);
                m.t_full_s = mean(&self.t_fulls);
            }
            TaskKind::Track => m.velocity_error_mps = mean(&self.e_vs),
        }
        m
    }
}

fn scenario_start(rng: &mut StdRng, xy: f64, z: [f64; 2]) -> Vector3<f64> {
    let mut u = |lo: f64, hi: f64| lo + (hi - lo) * rng.random::<f64>();
    Vector3::new(u(-xy, xy), u(-xy, xy), u(z[0], z[1]))
}

/// The hover scenario: from rest at a point, hold it.
pub fn evaluate_hover(
    setup: &EvalSetup,
    ctrl: &mut ClassicalController,
    episodes: usize,
    seed: u64,
    mut trace: Option<&mut FlightTrace>,
) -> TaskMetrics {
    let c = &setup.tasks.file.hover;
    let ground = setup.tasks.file.termination.ground_z_m;
    let mut m = TaskMetrics::empty(EvalTask::Hover, Controller::name(ctrl), seed, episodes);
    let task_seed = derive_seed(seed, EvalTask::Hover.stream());
    let steps = (c.duration_s / setup.vehicle.control_dt()).round() as usize;
    let (mut successes, mut crashes) = (0usize, 0usize);
    let mut worst: f64 = 0.0;
    for ep in 0..episodes {
        let ep_seed = derive_seed(task_seed, ep as u64);
        let mut rng = StdRng::seed_from_u64(ep_seed);
        let target = scenario_start(&mut rng, c.start_xy_m, c.start_z_range_m);
        let (mut sim, mut s) =
            Sim::new(setup, &QuadState::at_rest(target), derive_seed(ep_seed, 1));
        let mut hold = HoverHold::start(ctrl, target);
        let mut err: f64 = 0.0;
        let mut crashed = false;
        let record = records(&trace, ep);
        for _ in 0..steps {
            let a = hold.act(ctrl, &mut sim, &s);
            s = sim.step(&a);
            err = err.max((s.p - target).norm());
            if record {
                if let Some(tr) = trace.as_deref_mut() {
                    tr.rows.push(row(&s, &a, 0.0, target.into(), -1));
                }
            }
            if !s.is_finite() || s.p.z <= ground {
                crashed = true;
                break;
            }
        }
        if crashed {
            crashes += 1;
            err = f64::INFINITY;
        } else if err <= c.tolerance_m {
            successes += 1;
        }
        worst = worst.max(err);
    }
    let n = episodes.max(1) as f64;
    m.success_rate = successes as f64 / n;
    m.crash_rate = crashes as f64 / n;
    m.max_position_error_m = (episodes > 0 && worst.is_finite()).then_some(worst);
    m
}

/// The landing scenario: from a hover at rest, land; touchdown at the first step at or below
/// the ground.
pub fn evaluate_land(
    setup: &EvalSetup,
    ctrl: &mut ClassicalController,
    episodes: usize,
    seed: u64,
    mut trace: Option<&mut FlightTrace>,
) -> TaskMetrics {
    let c = &setup.tasks.file.land;
    let ground = setup.tasks.file.termination.ground_z_m;
    let mut m = TaskMetrics::empty(EvalTask::Land, Controller::name(ctrl), seed, episodes);
    let task_seed = derive_seed(seed, EvalTask::Land.stream());
    let steps = (c.timeout_s / setup.vehicle.control_dt()).round() as usize;
    let mut successes = 0usize;
    let mut speeds = Vec::new();
    for ep in 0..episodes {
        let ep_seed = derive_seed(task_seed, ep as u64);
        let mut rng = StdRng::seed_from_u64(ep_seed);
        let start = scenario_start(&mut rng, c.start_xy_m, c.start_z_range_m);
        let ctx = TaskContext::Stabilize { z_d: ground };
        let (mut sim, mut s) = Sim::new(setup, &QuadState::at_rest(start), derive_seed(ep_seed, 1));
        ctrl.set_mode(ClassicalMode::Land);
        let mut a_prev = ctrl.hover_action();
        let record = records(&trace, ep);
        let mut touchdown = None;
        for _ in 0..steps {
            let seen = sim.seen(&s);
            let a = ctrl.act(&ControlInput {
                state: &seen,
                task: &ctx,
                a_prev,
            });
            s = sim.step(&a);
            a_prev = a;
            if record {
                if let Some(tr) = trace.as_deref_mut() {
                    tr.rows
                        .push(row(&s, &a, 0.0, [start.x, start.y, ground], -1));
                }
            }
            if !s.is_finite() {
                break;
            }
            if s.p.z <= ground {
                touchdown = Some(-s.v.z);
                break;
            }
        }
        if let Some(vz) = touchdown {
            speeds.push(vz);
            if vz.abs() < c.max_touchdown_speed_mps {
                successes += 1;
            }
        }
    }
    m.success_rate = successes as f64 / episodes.max(1) as f64;
    m.touchdown_speed_mps = mean(&speeds);
    m.max_touchdown_speed_mps = speeds.iter().copied().reduce(f64::max);
    m
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::tasks::Crash;

    fn episode(crash: Option<Crash>, lap: bool, hovering: bool) -> LearnedEpisode {
        LearnedEpisode {
            info: StepInfo {
                reward: 0.0,
                terminated: crash.is_some(),
                truncated: crash.is_none(),
                crash,
                pass: None,
                lap_completed: lap,
                hovering,
            },
            start_speed: 4.0,
            start_height: 2.0,
            time: 3.0,
            t_half: Some(0.5),
            slow_since: Some(1.5),
            velocity_error: 0.25,
            passes: 2,
        }
    }

    #[test]
    fn racing_success_needs_a_lap_without_a_crash() {
        let mut t = LearnedTally::default();
        t.add(TaskKind::Racing, &episode(None, true, false));
        t.add(TaskKind::Racing, &episode(Some(Crash::Ground), true, false));
        t.add(TaskKind::Racing, &episode(None, false, false));
        let m = TaskMetrics::empty(EvalTask::Racing, "c".into(), 1, 3);
        let m = t.metrics(m, TaskKind::Racing, 3);
        assert!((m.success_rate - 1.0 / 3.0).abs() < 1e-12);
        assert!((m.crash_rate - 1.0 / 3.0).abs() < 1e-12);
        assert_eq!(m.lap_time_s, Some(3.0));
        assert_eq!(m.gates_passed, Some(2.0));
    }

    #[test]
    fn stabilize_counts_t_full_only_for_hovering_successes() {
        let mut t = LearnedTally::default();
        t.add(TaskKind::Stabilize, &episode(None, false, true));
        t.add(TaskKind::Stabilize, &episode(None, false, false));
        let m = TaskMetrics::empty(EvalTask::Stabilize, "c".into(), 1, 2);
        let m = t.metrics(m, TaskKind::Stabilize, 2);
        assert_eq!(m.success_rate, 0.5);
        assert_eq!(t.t_halves.len(), 2);
        assert_eq!(t.t_fulls.len(), 1);
        assert_eq!(m.t_full_s, Some(1.5));
    }
}
