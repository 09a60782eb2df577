//! The daemon's brain for one control tick, as a plain struct with no threads, sockets or
//! clocks: newest state, autopilot status and operator commands in; the setpoint to stream,
//! the commands for the autopilot and one flight-log record out.
//!
//! A flight is a sequence of phases: connect (heartbeat and fresh state), stream idle setpoints,
//! request the offboard mode, arm, take off with the classical controller, fly the task with the
//! task controller (the policy, or the classical controller on request), land, disarm. The
//! safety gate ([`super::safety`]) is asked every tick in the air and can take authority away at
//! any point: to the classical hover or land, to the autopilot (leave offboard), or to a kill.
//! The action is produced before the gate's final word, so a non-finite policy output is caught
//! in the same tick and never reaches the wire.
//!
//! [`Pilot`] composes small parts, each tested on its own: the phase machine and its typed
//! commands and acknowledgements ([`phase`]), the task's progression ([`task_runner`]), and the
//! one record builder ([`record`]). The observation is built once per tick, here, for the log
//! and for the task controller. The setpoint's wire values come from the shared mapping
//! ([`setpoint`]); the I/O side sends exactly those.
//!
//! Nothing here allocates, blocks or panics per tick (events are formatted into inline
//! buffers); the control thread ([`super::control_loop`]) only adds timing around it.

pub mod phase;
pub mod record;
pub mod task_runner;

pub use phase::{AckOutcome, AutopilotCommand, CommandReport, Phase, Request, ARM_RETRY_S};
pub use task_runner::{context_for, LINEUP_DISTANCE_M};

use super::config::{ControllerKind, FlyConfig};
use super::metrics::FlightMetrics;
use super::profile::{AutopilotStatus, Profile};
use super::safety::{Authority, Evidence, Reason, SafetyGate, Verdict};
use crate::control::{ClassicalController, ClassicalMode, ControlInput, Controller};
use crate::flightlog::{TickRecord, TickSender};
use crate::link::hover_throttle::HoverThrottle;
use crate::link::mavlink::modes::AutopilotKind;
use crate::link::mavlink::setpoint::attitude_target_wire;
use crate::link::thrust_curve::ThrustCurve;
use crate::operator::command::{Command, CommandReceiver, Envelope, Status};
use crate::physics::{ActionMap, Command as FcCommand, QuadState};
use crate::tasks::{self, TaskKind, Track};
use nalgebra::Vector3;
use phase::{GroundStep, GroundView, Handshake};
use record::{Control, Names, RecordParts};
use std::sync::Arc;
use task_runner::{GateEvent, TaskRunner};

/// What to stream this tick: the command, and what the shared mapping puts on the wire for it
/// (SET_ATTITUDE_TARGET's normalised thrust and FRD rates, for the log).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Setpoint {
    /// Collective thrust (N) and body rates (FLU, rad/s).
    pub cmd: FcCommand<f64>,
    /// Normalised throttle through the thrust curve, 0..1.
    pub thrust: f32,
    /// Body rates, FRD, rad/s.
    pub rates_frd: [f32; 3],
    /// Tick start, s since the daemon started.
    pub t: f64,
    /// Receive time of the state this setpoint answers (for the latency figure).
    pub state_t: f64,
}

/// Everything the pilot is told at one tick.
#[derive(Debug, Clone, Copy)]
pub struct Inputs {
    /// Tick start, s since the daemon started (wall clock).
    pub t: f64,
    /// Flight time for controllers: `t`, or tick count x period in lockstep.
    pub flight_t: f64,
    /// Newest state (`t` = its receive time), `None` before the first.
    pub state: Option<QuadState>,
    pub autopilot: AutopilotStatus,
    pub report: CommandReport,
    pub consecutive_overruns: u32,
    /// Lateness of this tick's start, µs (logged).
    pub lateness_us: f32,
}

/// How the flight ended.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Ending {
    /// Landed and disarmed as planned (or stopped cleanly on the ground).
    pub clean: bool,
    pub why: &'static str,
    /// The failsafe in force at the end, if any.
    pub verdict: Verdict,
}

/// Up to two requests per tick (e.g. hand over, then nothing else).
pub type Requests = [Option<Request>; 2];

/// What one tick produced.
#[derive(Debug, Clone, Copy)]
pub struct Outputs {
    /// `None`: do not stream (handed over, or nothing to say yet).
    pub setpoint: Option<Setpoint>,
    pub requests: Requests,
    pub ending: Option<Ending>,
}

impl Outputs {
    const NOTHING: Outputs = Outputs {
        setpoint: None,
        requests: [None, None],
        ending: None,
    };
}

fn authority_name(a: Authority) -> &'static str {
    match a {
        Authority::Policy => "policy",
        Authority::Hover => "hover",
        Authority::Land => "land",
        Authority::Autopilot => "autopilot",
        Authority::Killed => "killed",
    }
}

/// A line-up that has not converged by then starts racing anyway, s (the classical position
/// hold flies at up to 3 m/s and the heading loop turns 180 deg in about 2 s; this only bounds
/// a vehicle that cannot get there).
pub const LINEUP_TIMEOUT_S: f64 = 15.0;

/// After an agile phase ends (a race completes banked at 87 deg, a switch out of racing), its
/// tilt limit (`[safety] agile_tilt_max_deg`) holds this long while the classical controller
/// levels the vehicle, s; then `tilt_max_deg` applies again. Levelling from 90 deg takes it
/// about 0.3 s.
pub const AGILE_TILT_GRACE_S: f64 = 1.0;

/// Disarms on the ground before lift-off (ArduPilot DISARM_DELAY, PX4 COM_DISARM_PRFLT) the
/// daemon answers by arming again; one more ends the flight.
pub const MAX_GROUND_REARMS: u32 = 2;

/// Below this height above the takeoff origin the vehicle counts as not lifted off, m.
const LIFTOFF_HEIGHT_M: f64 = 0.15;

/// An armed autopilot out of the offboard mode this long has taken control, s (flight time).
const LEFT_OFFBOARD_S: f64 = 0.3;

/// A disarm the autopilot refused (its land detector disagrees) is asked again this much
/// later, s (flight time).
const DISARM_RETRY_S: f64 = 1.0;

/// The action at touchdown: no thrust, no rates.
const TOUCHDOWN_ACTION: [f32; 4] = [-1.0, 0.0, 0.0, 0.0];

/// Everything fixed for the flight.
pub struct PilotSetup {
    pub cfg: FlyConfig,
    pub profile: Profile,
    pub map: ActionMap,
    pub curve: ThrustCurve,
    /// Re-calibrates `curve` in flight ([`super::hover_throttle`]).
    pub hover: HoverThrottle,
    pub gate: SafetyGate,
    /// Flies the task (the policy adapter, or a classical controller in FollowTask).
    pub task_controller: Box<dyn Controller>,
    pub task_controller_kind: ControllerKind,
    /// The fallback: takeoff, hover, land.
    pub fallback: ClassicalController,
    pub track: Arc<Track>,
    /// Control period, s.
    pub period: f64,
}

/// What one tick knows, derived once from its inputs.
#[derive(Debug, Clone, Copy)]
struct Now {
    /// Flight time: mission timers run on it (lockstep-safe).
    t: f64,
    /// Wall time: ages of samples are judged on it.
    wall: f64,
    /// The newest state as controllers see it (its `t` the flight clock).
    state: Option<QuadState>,
    /// Receive time of the newest state (`-inf` before the first).
    state_t: f64,
    state_age: f64,
    /// Older than this, the state is stale (in measured stream periods, bounded).
    state_limit: f64,
    /// The state is fresh and finite.
    fresh: bool,
    link_age: f64,
    /// The autopilot's link is alive.
    link_ok: bool,
}

/// The per-tick state machine.
pub struct Pilot {
    s: PilotSetup,
    phase: Phase,
    /// Wall clock of the last phase change (compared with receive times).
    phase_wall: f64,
    handshake: Handshake,
    verdict: Verdict,
    tasks: TaskRunner,
    a_prev: [f32; 4],
    /// Start position on the ground (takeoff origin).
    origin: Option<Vector3<f64>>,
    hover_since: Option<f64>,
    /// Flight time until which the agile tilt limit still applies ([`AGILE_TILT_GRACE_S`]).
    agile_until: f64,
    shutdown_land_at: Option<f64>,
    shutting_down: bool,
    last_report_seq: u64,
    left_offboard_since: Option<f64>,
    /// This tick's observation (the one builder's).
    obs: [f32; tasks::MAX_OBS_LEN],
    pub metrics: Option<FlightMetrics>,
    record: TickRecord,
    tick: u64,
    /// Wall clock of this tick.
    wall: f64,
    /// The last command the autopilot refused (or that timed out).
    refused: Option<AutopilotCommand>,
    disarm_retry_at: Option<f64>,
    /// Throttle of the last setpoint, and the receive time of the state the estimator last
    /// took (each sample is taken once).
    last_throttle: f64,
    hover_state_t: f64,
    /// Times the autopilot disarmed the vehicle on the ground before it lifted off.
    ground_disarms: u32,
}

impl Pilot {
    pub fn new(s: PilotSetup) -> Self {
        let tasks = TaskRunner::new(s.cfg.task, s.track.clone(), s.cfg.track_seed);
        Self {
            verdict: s.gate.verdict(),
            s,
            phase: Phase::Connecting,
            phase_wall: 0.0,
            handshake: Handshake::default(),
            tasks,
            a_prev: [0.0; 4],
            origin: None,
            hover_since: None,
            agile_until: f64::NEG_INFINITY,
            shutdown_land_at: None,
            shutting_down: false,
            last_report_seq: 0,
            left_offboard_since: None,
            obs: [0.0; tasks::MAX_OBS_LEN],
            metrics: None,
            record: TickRecord::EMPTY,
            tick: 0,
            wall: 0.0,
            refused: None,
            disarm_retry_at: None,
            last_throttle: 0.0,
            hover_state_t: f64::NEG_INFINITY,
            ground_disarms: 0,
        }
    }

    pub fn phase(&self) -> Phase {
        self.phase
    }

    pub fn verdict(&self) -> Verdict {
        self.verdict
    }

    pub fn task_kind(&self) -> TaskKind {
        self.tasks.kind()
    }

    /// The record of the last tick (the loop adds its timings and sends it to the log).
    pub fn record_mut(&mut self) -> &mut TickRecord {
        &mut self.record
    }

    pub fn status(&self, t: f64, autopilot: &AutopilotStatus, loop_rate_hz: f64) -> Status {
        Status {
            t,
            task: self.tasks.kind(),
            phase: self.phase.name(),
            authority: authority_name(self.verdict.authority),
            reason: self.verdict.reason,
            armed: autopilot.armed,
            autopilot_mode: autopilot.mode_name,
            loop_rate_hz,
            last_latency_us: self.record.latency_us as f64,
            position: self.record.p,
            z_d: self.tasks.z_d(),
            v_d: self.tasks.v_d().into(),
            next_gate: self.tasks.next_gate_number(),
            done: self.phase == Phase::Done,
        }
    }

    /// One tick. `cmds` is drained here.
    pub fn tick(&mut self, inp: &Inputs, cmds: &CommandReceiver, log: &mut TickSender) -> Outputs {
        self.tick += 1;
        self.wall = inp.t;
        let now = self.now(inp);
        let t = now.t;
        let report = self.take_report(inp.report);
        // Operator commands and signals.
        let kill = cmds.killed();
        while let Some(e) = cmds.next() {
            self.operator(e, t, now.state.as_ref(), log);
        }
        let mut evidence = self.evidence(&now, inp, kill);
        let mut out = Outputs::NOTHING;
        if self.phase.handshaking() {
            if let Some(ended) = self.handshake_step(&now, inp, report, kill, &mut out, log) {
                return ended;
            }
        }
        if !self.phase.airborne() {
            return self.after_flight(&now, inp, out, log);
        }
        if let Some(lost) = self.autopilot_gone(&now, inp, out, log) {
            return lost;
        }
        // The gate's first word (no action yet), then the controllers, then its final word.
        self.assess(&evidence, t, log);
        let Some(s) = now.state else {
            // Unreachable in practice (the gate hands over without state); stay safe anyway.
            return self.after_flight(&now, inp, out, log);
        };
        let ctrl_start = std::time::Instant::now();
        if self.verdict.authority == Authority::Policy {
            self.advance_task(&s, t, log);
            self.advance_phase(&s, t, log);
        }
        let obs_len = self.observe(&s);
        let Some((action, controller)) = self.act(&s, t, obs_len, &mut evidence, &mut out, log)
        else {
            return self.after_flight(&now, inp, out, log);
        };
        let controller_us = ctrl_start.elapsed().as_secs_f64() * 1e6;
        self.estimate_hover(&s, now.state_t, now.fresh, t, log);
        let cmd = self.s.map.command(&action);
        let sp = setpoint(cmd, &self.s.curve, t, now.state_t);
        self.last_throttle = sp.thrust as f64;
        out.setpoint = Some(sp);
        let control = Control {
            obs: self.obs.get(..obs_len).unwrap_or(&[]),
            action,
            thrust_n: cmd.thrust,
            controller_us,
        };
        let r = self.record(&now, inp, Some(&sp), self.names(controller), Some(control));
        self.record = r;
        self.a_prev = action;
        self.tasks.flown_at(s.p);
        out
    }

    fn now(&self, inp: &Inputs) -> Now {
        let wall = inp.t;
        let ap = &inp.autopilot;
        let cfg = self.s.gate.config();
        let state_age = inp.state.map_or(f64::INFINITY, |s| wall - s.t);
        let link_age = wall - ap.link_t;
        let state_limit = cfg.stale_after_s(ap.state_period_s);
        Now {
            t: inp.flight_t,
            wall,
            // Controllers see the flight clock (lockstep-safe); the gate sees receive ages.
            state: inp.state.map(|mut s| {
                s.t = inp.flight_t;
                s
            }),
            state_t: inp.state.map_or(f64::NEG_INFINITY, |s| s.t),
            state_age,
            state_limit,
            fresh: state_age <= state_limit && inp.state.is_some_and(|s| s.is_finite()),
            link_age,
            link_ok: link_age <= cfg.autopilot_timeout_s,
        }
    }

    /// The report of the autopilot about our commands, when it is new this tick.
    fn take_report(&mut self, r: CommandReport) -> Option<CommandReport> {
        let new = (r.seq != self.last_report_seq).then_some(r);
        self.last_report_seq = r.seq;
        if let Some(r) = new.filter(|r| r.outcome == AckOutcome::Refused) {
            self.refused = r.command;
        }
        new
    }

    fn evidence(&mut self, now: &Now, inp: &Inputs, kill: bool) -> Evidence {
        Evidence {
            state_age_s: now.state_age,
            state_limit_s: now.state_limit,
            state_finite: inp.state.is_some_and(|s| s.is_finite()),
            autopilot_age_s: now.link_age,
            action_finite: true,
            consecutive_overruns: inp.consecutive_overruns,
            position: now.state.map_or(Vector3::zeros(), |s| s.p),
            tilt_rad: now.state.map_or(0.0, |s| s.tilt()),
            agile: self.agile_tilt(now.t),
            landing: matches!(self.phase, Phase::Landing | Phase::Disarming { .. }),
            operator_kill: kill,
        }
    }

    fn set_phase(&mut self, p: Phase, t: f64, log: &mut TickSender) {
        if !p.same_kind(&self.phase) {
            log.event(
                t,
                format_args!("phase {} -> {}", self.phase.name(), p.name()),
            );
        }
        self.phase = p;
        self.phase_wall = self.wall;
    }

    fn idle(t: f64, state_t: f64) -> Setpoint {
        Setpoint {
            cmd: FcCommand {
                thrust: 0.0,
                rates: [0.0; 3],
            },
            thrust: 0.0,
            rates_frd: [0.0; 3],
            t,
            state_t,
        }
    }

    /// The ground handshake's step this tick, carried out: idle setpoints (but for a flight
    /// that ends while connecting), the request, the log line, the phase. `Some`: the flight
    /// ended.
    fn handshake_step(
        &mut self,
        now: &Now,
        inp: &Inputs,
        report: Option<CommandReport>,
        kill: bool,
        out: &mut Outputs,
        log: &mut TickSender,
    ) -> Option<Outputs> {
        let (t, ap) = (now.t, &inp.autopilot);
        let view = GroundView {
            t,
            wall: now.wall,
            stop: kill || self.shutting_down,
            autopilot: *ap,
            link_and_state_ok: now.link_ok && now.fresh,
            upright: now
                .state
                .is_some_and(|s| s.tilt().to_degrees() <= self.s.gate.config().tilt_max_deg),
            report,
            stream_before_mode_s: self.s.cfg.stream_before_mode_s,
            handshake_timeout_s: self.s.cfg.handshake_timeout_s,
        };
        let connecting = self.phase == Phase::Connecting;
        let step = self.handshake.step(&self.phase, &view);
        if !(connecting && matches!(step, GroundStep::Finish { .. })) {
            out.setpoint = Some(Self::idle(t, now.state_t));
        }
        match step {
            GroundStep::Wait => {}
            GroundStep::Finish { clean, why } => return Some(self.finish(t, clean, why, *out, log)),
            GroundStep::Connected => {
                log.event(
                    t,
                    format_args!(
                        "autopilot {} (system {}) in {}, state from the estimator is fresh",
                        self.s.profile.kind.name(),
                        ap.system,
                        ap.mode_name
                    ),
                );
                self.set_phase(Phase::Streaming { since: t }, t, log);
            }
            GroundStep::Lost => self.set_phase(Phase::Connecting, t, log),
            GroundStep::RequestOffboard => {
                let m = self.s.profile.offboard_mode();
                out.requests[0] = Some(Request::Offboard(m));
                log.event(t, format_args!("requesting {}", m.name()));
                self.set_phase(Phase::Offboard { since: self.wall }, t, log);
            }
            GroundStep::Arm => {
                out.requests[0] = Some(Request::Arm);
                log.event(t, format_args!("in {}; arming", ap.mode_name));
                self.set_phase(Phase::Arming { since: self.wall }, t, log);
            }
            GroundStep::Disarm => {
                out.requests[0] = Some(Request::Disarm);
                self.set_phase(Phase::Disarming { since: self.wall }, t, log);
            }
            GroundStep::RetryArmLater => log.event(
                t,
                format_args!(
                    "arming refused; asking again in {ARM_RETRY_S} s (for up to handshake_timeout_s)"
                ),
            ),
            GroundStep::ArmAgain => out.requests[0] = Some(Request::Arm),
            GroundStep::Armed => {
                if let Some(s) = now.state.filter(|_| now.fresh) {
                    self.take_off(&s, t, log);
                }
            }
        }
        None
    }

    /// Armed with a fresh state: the classical controller climbs to the takeoff height above
    /// where the vehicle stands, facing where the race will start.
    fn take_off(&mut self, s: &QuadState, t: f64, log: &mut TickSender) {
        let target = s.p + Vector3::new(0.0, 0.0, self.s.cfg.takeoff_height_m);
        self.origin = Some(s.p);
        self.tasks
            .set_base_height(s.p.z + self.s.cfg.stabilize_height_m);
        self.s.fallback.set_mode(ClassicalMode::Hover(Some(target)));
        let heading = self.tasks.lineup_pose(&target).map(|(_, h)| h);
        self.s.fallback.set_heading(heading);
        log.event(
            t,
            format_args!(
                "armed; taking off to ({:.2}, {:.2}, {:.2})",
                target.x, target.y, target.z
            ),
        );
        self.set_phase(
            Phase::Takeoff {
                target: target.into(),
                settled_since: None,
            },
            t,
            log,
        );
    }

    /// In the air (or about to be), the autopilot must stay with us: out of the offboard mode
    /// for [`LEFT_OFFBOARD_S`], it has control; disarmed, the flight ends (or, on the ground
    /// before lift-off, arms again). `Some`: this tick's outputs.
    fn autopilot_gone(
        &mut self,
        now: &Now,
        inp: &Inputs,
        out: Outputs,
        log: &mut TickSender,
    ) -> Option<Outputs> {
        let (t, ap) = (now.t, &inp.autopilot);
        if ap.armed && !ap.offboard && now.link_ok {
            let since = *self.left_offboard_since.get_or_insert(t);
            if t - since > LEFT_OFFBOARD_S {
                self.autopilot_took_over(t, ap.mode_name, log);
                return Some(self.after_flight(now, inp, out, log));
            }
        } else {
            self.left_offboard_since = None;
        }
        // A HEARTBEAT sent before our arming was accepted still says disarmed: not news.
        if ap.armed || !now.link_ok || self.handshake.before_arming(ap.t) {
            return None;
        }
        let on_ground = matches!(self.phase, Phase::Takeoff { .. })
            && match (now.state, self.origin) {
                (Some(s), Some(o)) => s.p.z - o.z < LIFTOFF_HEIGHT_M,
                _ => true,
            };
        if on_ground {
            return Some(self.disarmed_on_ground(now, inp, out, log));
        }
        log.event(t, format_args!("the autopilot disarmed in flight"));
        Some(self.finish(t, false, "disarmed by the autopilot", out, log))
    }

    fn autopilot_took_over(&mut self, t: f64, mode: &'static str, log: &mut TickSender) {
        log.event(
            t,
            format_args!("the autopilot left offboard (now {mode}): it has control"),
        );
        self.s.gate.autopilot_took_over(mode);
        let v = self.s.gate.verdict();
        self.log_authority_change(v, t, log);
        self.verdict = v;
        self.set_phase(Phase::HandedOver { since: self.wall }, t, log);
    }

    /// This tick's observation of `s`, as the policy sees it (the one builder); its length.
    fn observe(&mut self, s: &QuadState) -> usize {
        self.tasks.observe(s, &self.a_prev, &mut self.obs);
        tasks::obs_len(self.tasks.kind())
    }

    /// This tick's action and the controller that chose it: the task controller's when the
    /// task flies, else the classical controller's (`None`: the vehicle is no longer ours to
    /// fly). Nothing non-finite comes out.
    fn act(
        &mut self,
        s: &QuadState,
        t: f64,
        obs_len: usize,
        evidence: &mut Evidence,
        out: &mut Outputs,
        log: &mut TickSender,
    ) -> Option<([f32; 4], &'static str)> {
        let (action, controller) = match self.fly_task(s, t, obs_len, evidence, log) {
            Some(action) => (action, self.task_controller_name()),
            None => (self.fly_classical(s, t, out, log)?, "classical"),
        };
        // Belt and braces: the classical controller never does this, but nothing non-finite
        // may reach the wire.
        if action.iter().all(|x| x.is_finite()) {
            Some((action, controller))
        } else {
            Some((self.s.fallback.hover_action(), controller))
        }
    }

    /// The task controller's action, when the task flies this tick (nominal authority, the
    /// task phase, not finished, a finite action); a finished task starts the landing, a
    /// non-finite action is the gate's final word.
    fn fly_task(
        &mut self,
        s: &QuadState,
        t: f64,
        obs_len: usize,
        evidence: &mut Evidence,
        log: &mut TickSender,
    ) -> Option<[f32; 4]> {
        if self.verdict.authority != Authority::Policy {
            return None;
        }
        let Phase::Task { since } = self.phase else {
            return None;
        };
        if self.task_finished(t, since) {
            log.event(
                t,
                format_args!("task {} complete; landing", self.tasks.kind()),
            );
            self.s.fallback.set_mode(ClassicalMode::Land);
            self.set_phase(Phase::Landing, t, log);
            return None;
        }
        self.fault_injection(t - since);
        let input = ControlInput {
            state: s,
            task: self.tasks.context(),
            a_prev: self.a_prev,
        };
        let obs = self.obs.get(..obs_len).unwrap_or(&[]);
        let action = self.s.task_controller.act_observed(&input, obs);
        if action.iter().all(|x| x.is_finite()) {
            self.task_metrics(s, t);
            Some(action)
        } else {
            evidence.action_finite = false;
            self.assess(evidence, t, log);
            None
        }
    }

    /// Takeoff, entry, landing and every failsafe: the classical controller's action (`None`:
    /// the vehicle is the autopilot's now, or killed). Touchdown asks to disarm.
    fn fly_classical(
        &mut self,
        s: &QuadState,
        t: f64,
        out: &mut Outputs,
        log: &mut TickSender,
    ) -> Option<[f32; 4]> {
        self.timeouts(t, log);
        if matches!(
            self.verdict.authority,
            Authority::Autopilot | Authority::Killed
        ) {
            return None;
        }
        let input = ControlInput {
            state: s,
            task: self.tasks.context(),
            a_prev: self.a_prev,
        };
        let action = self.s.fallback.act(&input);
        if self.phase == Phase::Landing && self.s.fallback.landed() {
            log.event(
                t,
                format_args!(
                    "touchdown at ({:.2}, {:.2}, {:.2}); disarming",
                    s.p.x, s.p.y, s.p.z
                ),
            );
            out.requests[0] = Some(Request::Disarm);
            self.set_phase(Phase::Disarming { since: self.wall }, t, log);
            return Some(TOUCHDOWN_ACTION);
        }
        Some(action)
    }

    fn task_controller_name(&self) -> &'static str {
        match self.s.task_controller_kind {
            ControllerKind::Policy => "policy",
            ControllerKind::Classical => "classical-task",
        }
    }

    /// The held heading, if any, is within `racing_lineup_tolerance_deg`.
    fn lined_up(&self, s: &QuadState) -> bool {
        let tol = self.s.cfg.racing_lineup_tolerance_deg.to_radians();
        self.s
            .fallback
            .heading_error(s)
            .is_none_or(|e| e.abs() <= tol)
    }

    /// Start the task now, or, racing away from a racing start, line up first (the classical
    /// controller flies there and turns; `advance_phase` then starts the task).
    fn begin_task(&mut self, t: f64, s: &QuadState, log: &mut TickSender) {
        let Some((target, heading)) = self.tasks.lineup_pose(&s.p) else {
            self.s.fallback.set_heading(None);
            return self.start_task(t, s, log);
        };
        self.s.fallback.set_mode(ClassicalMode::Hover(Some(target)));
        self.s.fallback.set_heading(Some(heading));
        if self.at_lineup(s, &target) {
            self.start_task(t, s, log);
        } else {
            log.event(
                t,
                format_args!(
                    "lining up for racing at ({:.2}, {:.2}, {:.2}), heading {:.0} deg",
                    target.x,
                    target.y,
                    target.z,
                    heading.to_degrees()
                ),
            );
            self.set_phase(
                Phase::LineUp {
                    since: t,
                    target: target.into(),
                },
                t,
                log,
            );
        }
    }

    /// At the line-up pose: within the takeoff tolerances of `target`, slow, heading right.
    fn at_lineup(&self, s: &QuadState, target: &Vector3<f64>) -> bool {
        (s.p - target).norm() < self.s.cfg.takeoff_tolerance_m
            && s.v.norm() < self.s.cfg.takeoff_speed_mps
            && self.lined_up(s)
    }

    fn start_task(&mut self, t: f64, state: &QuadState, log: &mut TickSender) {
        self.s.fallback.set_heading(None);
        let kind = self.tasks.kind();
        self.tasks.start(&state.p, self.s.cfg.track_speed_mps);
        self.s.task_controller.reset();
        self.metrics = Some(FlightMetrics::new(kind, t, self.s.track.len()));
        self.set_phase(Phase::Task { since: t }, t, log);
        let by = match self.s.task_controller_kind {
            ControllerKind::Policy => "the policy",
            ControllerKind::Classical => "the classical controller",
        };
        log.event(t, format_args!("task {kind} started, flown by {by}"));
    }

    /// Feed the hover-throttle estimator a new airborne sample; the curve follows it.
    fn estimate_hover(
        &mut self,
        s: &QuadState,
        state_t: f64,
        fresh: bool,
        t: f64,
        log: &mut TickSender,
    ) {
        let Some(origin) = self.origin else { return };
        // Racing's accelerations change faster than the motors and the link follow (the
        // throttle of one tick is not what the next sample's acceleration answers): the
        // estimate holds while a race flies, as it does while landing.
        let racing =
            matches!(self.phase, Phase::Task { .. }) && self.tasks.kind() == TaskKind::Racing;
        if !fresh || state_t == self.hover_state_t || self.phase == Phase::Landing || racing {
            return;
        }
        self.hover_state_t = state_t;
        if self
            .s
            .hover
            .update(self.last_throttle, s, origin.z, self.s.period)
        {
            self.s.curve = self.s.hover.curve();
            if let Some(u) = self.s.hover.report() {
                log.event(
                    t,
                    format_args!(
                        "hover throttle estimate {u:.3} (configured {:.3})",
                        self.s.hover.configured()
                    ),
                );
            }
        }
    }

    /// Takeoff settles into the task (through the stabilize entry); nominal authority only.
    fn advance_phase(&mut self, s: &QuadState, t: f64, log: &mut TickSender) {
        match self.phase {
            Phase::Takeoff {
                target,
                settled_since,
            } => {
                let tv = Vector3::from(target);
                let settled = (s.p - tv).norm() < self.s.cfg.takeoff_tolerance_m
                    && s.v.norm() < self.s.cfg.takeoff_speed_mps;
                let since = settled.then(|| settled_since.unwrap_or(t));
                self.phase = Phase::Takeoff {
                    target,
                    settled_since: since,
                };
                if since.is_some_and(|x| t - x >= self.s.cfg.takeoff_settle_s) {
                    log.event(t, format_args!("takeoff complete at z = {:.2} m", s.p.z));
                    if self.tasks.kind() == TaskKind::Stabilize
                        && self.s.cfg.stabilize_entry_s > 0.0
                    {
                        let v = Vector3::from(self.s.cfg.stabilize_entry_velocity_mps);
                        self.s.fallback.set_mode(ClassicalMode::Velocity(v));
                        self.set_phase(Phase::Entry { since: t }, t, log);
                    } else {
                        self.begin_task(t, s, log);
                    }
                }
            }
            Phase::Entry { since } if t - since >= self.s.cfg.stabilize_entry_s => {
                self.start_task(t, s, log);
            }
            Phase::LineUp { since, target } => {
                if self.at_lineup(s, &Vector3::from(target)) {
                    self.start_task(t, s, log);
                } else if t - since >= LINEUP_TIMEOUT_S {
                    log.event(
                        t,
                        format_args!(
                            "line-up not done in {LINEUP_TIMEOUT_S} s ({:.2} m away, heading error {:.1} deg); racing anyway",
                            (s.p - Vector3::from(target)).norm(),
                            self.s.fallback.heading_error(s).unwrap_or(0.0).to_degrees()
                        ),
                    );
                    self.start_task(t, s, log);
                }
            }
            _ => {}
        }
    }

    /// Whether the agile tilt limit applies now: an agile task is flying, a line-up is (it may
    /// begin mid-manoeuvre, a switch while racing), or one of them ended under
    /// [`AGILE_TILT_GRACE_S`] ago.
    fn agile_tilt(&mut self, t: f64) -> bool {
        let agile_now = matches!(self.phase, Phase::LineUp { .. })
            || matches!(self.phase, Phase::Task { .. })
                && matches!(self.tasks.kind(), TaskKind::Racing | TaskKind::Stabilize);
        if agile_now {
            self.agile_until = t + AGILE_TILT_GRACE_S;
        }
        agile_now || t <= self.agile_until
    }

    /// A hover that lasts too long lands; a shutdown's hover lands after its pause. Neither
    /// asks the gate (the failsafe's reason stays the reason the flight ends with): the
    /// classical controller simply switches from holding to landing.
    fn timeouts(&mut self, t: f64, log: &mut TickSender) {
        if self.phase == Phase::Landing {
            return;
        }
        let hovering = self.verdict.authority == Authority::Hover;
        if !hovering {
            self.hover_since = None;
        }
        let since = hovering.then(|| *self.hover_since.get_or_insert(t));
        let timeout = self.s.cfg.hover_timeout_s;
        let hover_done = since.is_some_and(|x| timeout > 0.0 && t - x >= timeout);
        let shutdown_due = self.shutdown_land_at.is_some_and(|at| t >= at)
            && matches!(self.verdict.authority, Authority::Policy | Authority::Hover);
        if hover_done || shutdown_due {
            if hover_done {
                log.event(
                    t,
                    format_args!("hovered {timeout:.0} s without a resume; landing"),
                );
            } else {
                log.event(t, format_args!("shutdown: landing"));
            }
            self.shutdown_land_at = None;
            self.s.fallback.set_mode(ClassicalMode::Land);
            self.set_phase(Phase::Landing, t, log);
        }
    }

    /// The autopilot disarmed the vehicle before it lifted off: its auto-disarm of a vehicle
    /// left on the ground (thrust came too late, or cannot lift it). Arm again, a bounded
    /// number of times.
    fn disarmed_on_ground(
        &mut self,
        now: &Now,
        inp: &Inputs,
        mut out: Outputs,
        log: &mut TickSender,
    ) -> Outputs {
        let t = now.t;
        let param = match self.s.profile.kind {
            AutopilotKind::Px4 => "PX4 COM_DISARM_PRFLT",
            AutopilotKind::Ardupilot => "ArduPilot DISARM_DELAY",
        };
        self.handshake.disarmed();
        if self.ground_disarms >= MAX_GROUND_REARMS {
            log.event(
                t,
                format_args!(
                    "the autopilot disarmed the vehicle on the ground again ({param}), {} times before it lifted off",
                    self.ground_disarms + 1
                ),
            );
            return self.finish(
                t,
                false,
                "the autopilot kept disarming the vehicle on the ground before lift-off: check that the thrust can lift it (hover_throttle) and the autopilot's auto-disarm delay",
                out,
                log,
            );
        }
        self.ground_disarms += 1;
        log.event(
            t,
            format_args!(
                "the autopilot disarmed the vehicle on the ground before lift-off ({param}); arming again ({} of {MAX_GROUND_REARMS})",
                self.ground_disarms
            ),
        );
        out.setpoint = Some(Self::idle(t, now.state_t));
        out.requests[0] = Some(Request::Arm);
        self.set_phase(Phase::Arming { since: self.wall }, t, log);
        self.after_flight(now, inp, out, log)
    }

    /// Phases after the vehicle left our hands: disarming, handed over, killed, done (and
    /// every ground tick ends here): a failsafe decided in this tick moves the phase first,
    /// then the phase may end the flight; else the tick's record without a controller.
    fn after_flight(
        &mut self,
        now: &Now,
        inp: &Inputs,
        mut out: Outputs,
        log: &mut TickSender,
    ) -> Outputs {
        self.leave_for_failsafe(&mut out, now.t, log);
        if let Some(ended) = self.exit_phase(now, &inp.autopilot, &mut out, log) {
            return ended;
        }
        let r = self.record(now, inp, out.setpoint.as_ref(), self.names("none"), None);
        self.record = r;
        out
    }

    /// A kill or a hand-over decided by the gate: the request, and its phase.
    fn leave_for_failsafe(&mut self, out: &mut Outputs, t: f64, log: &mut TickSender) {
        match self.verdict.authority {
            Authority::Killed if !matches!(self.phase, Phase::Killed { .. } | Phase::Done) => {
                out.requests[0] = Some(Request::ForceDisarm);
                self.set_phase(Phase::Killed { since: self.wall }, t, log);
            }
            Authority::Autopilot
                if !matches!(
                    self.phase,
                    Phase::HandedOver { .. } | Phase::Killed { .. } | Phase::Done
                ) =>
            {
                out.requests[0] = Some(Request::Handover);
                self.set_phase(Phase::HandedOver { since: self.wall }, t, log);
            }
            _ => {}
        }
    }

    /// Disarming, killed or handed over: idle setpoints where ours, retries, and the end of
    /// the flight once the autopilot confirms it or the wait runs out. `Some`: it ended.
    fn exit_phase(
        &mut self,
        now: &Now,
        ap: &AutopilotStatus,
        out: &mut Outputs,
        log: &mut TickSender,
    ) -> Option<Outputs> {
        let t = now.t;
        let timeout = self.s.cfg.handshake_timeout_s;
        // The autopilot said disarmed in a HEARTBEAT sent after this phase began.
        let disarm_seen = !ap.armed && ap.t > self.phase_wall;
        let ended = match self.phase {
            Phase::Disarming { since } => {
                out.setpoint = Some(Self::idle(t, now.state_t));
                if !ap.armed {
                    // Landed after nothing worse than an operator's request: a clean flight.
                    let clean = matches!(self.verdict.reason, None | Some(Reason::OperatorRequest));
                    return Some(self.finish(t, clean, "landed and disarmed", *out, log));
                }
                self.retry_disarm(t, out);
                if self.wall - since > timeout {
                    out.requests[0] = Some(Request::ForceDisarm);
                    self.set_phase(Phase::Killed { since: self.wall }, t, log);
                }
                None
            }
            Phase::Killed { since } => {
                out.setpoint = Some(Self::idle(t, now.state_t));
                if disarm_seen {
                    Some((false, "killed: motors stopped and disarmed"))
                } else if self.wall - since > timeout {
                    Some((
                        false,
                        "killed, but the autopilot never confirmed the disarm",
                    ))
                } else {
                    None
                }
            }
            Phase::HandedOver { since } => {
                if disarm_seen {
                    Some((false, "handed over; the autopilot landed and disarmed"))
                } else if self.wall - since > self.s.cfg.handover_wait_s {
                    Some((false, "handed over to the autopilot"))
                } else {
                    None
                }
            }
            _ => None,
        };
        ended.map(|(clean, why)| self.finish(t, clean, why, *out, log))
    }

    /// The autopilot's land detector may not agree yet ("Disarming denied: not landed"): ask
    /// again [`DISARM_RETRY_S`] later, idle thrust meanwhile.
    fn retry_disarm(&mut self, t: f64, out: &mut Outputs) {
        if self.refused == Some(AutopilotCommand::Disarm) {
            self.refused = None;
            self.disarm_retry_at = Some(t + DISARM_RETRY_S);
        }
        if self.disarm_retry_at.is_some_and(|at| t >= at) {
            self.disarm_retry_at = None;
            out.requests[0] = Some(Request::Disarm);
        }
    }

    fn finish(
        &mut self,
        t: f64,
        clean: bool,
        why: &'static str,
        mut out: Outputs,
        log: &mut TickSender,
    ) -> Outputs {
        log.event(
            t,
            format_args!("flight ended: {why} ({})", ReasonText(self.verdict)),
        );
        self.set_phase(Phase::Done, t, log);
        out.ending = Some(Ending {
            clean,
            why,
            verdict: self.verdict,
        });
        self.record = record::build(&RecordParts {
            t,
            wall_t: self.wall,
            tick: self.tick,
            state: None,
            setpoint: None,
            lateness_us: 0.0,
            consecutive_overruns: 0,
            autopilot: &AutopilotStatus::UNKNOWN,
            names: self.names("none"),
            control: None,
        });
        out
    }

    /// The flight log's line for a change of authority, from the verdict in force to `v`.
    fn log_authority_change(&self, v: Verdict, t: f64, log: &mut TickSender) {
        log.event(
            t,
            format_args!(
                "authority {} -> {}: {}",
                authority_name(self.verdict.authority),
                authority_name(v.authority),
                ReasonText(v)
            ),
        );
    }

    fn assess(&mut self, e: &Evidence, t: f64, log: &mut TickSender) {
        let v = self.s.gate.assess(e);
        if v != self.verdict {
            self.log_authority_change(v, t, log);
            match v.authority {
                // Already landing: the land controller levels the vehicle as the hover would,
                // and a hover here would never end (hover timeouts do not run while landing).
                Authority::Hover if self.phase == Phase::Landing => {}
                Authority::Hover => {
                    self.hover_since = None;
                    self.s.fallback.set_mode(ClassicalMode::Hover(None));
                }
                Authority::Land => {
                    self.s.fallback.set_mode(ClassicalMode::Land);
                    self.phase = Phase::Landing;
                    log.event(t, format_args!("phase -> landing"));
                }
                _ => {}
            }
            self.verdict = v;
        }
    }

    fn operator(&mut self, e: Envelope, t: f64, state: Option<&QuadState>, log: &mut TickSender) {
        let c = e.command;
        if e.reason.is_empty() {
            log.event(t, format_args!("operator: {c:?} from {}", e.caller));
        } else {
            log.event(
                t,
                format_args!("operator: {c:?} from {} ({})", e.caller, e.reason.as_str()),
            );
        }
        match c {
            Command::Task(kind) => self.switch_task(kind, 0, t, state, log),
            Command::RaceFrom(gate) => {
                self.switch_task(TaskKind::Racing, gate as usize, t, state, log)
            }
            Command::Hover => {
                self.s.gate.request(Authority::Hover);
            }
            Command::Land => {
                self.s.gate.request(Authority::Land);
            }
            Command::Kill => {} // the kill flag is read every tick
            Command::Resume => self.resume(t, state, log),
            Command::Velocity(v) => self.tasks.set_velocity(Vector3::from(v)),
            Command::Height(z) => self.tasks.set_height(z),
            Command::Shutdown => {
                self.shutting_down = true;
                if self.phase.airborne() && self.phase != Phase::Landing {
                    self.s.gate.request(Authority::Hover);
                    self.shutdown_land_at = Some(t + self.s.cfg.shutdown_hover_s);
                }
            }
        }
    }

    /// The operator's resume: the gate back to nominal if nothing is wrong now, and in the
    /// air the task starts again.
    fn resume(&mut self, t: f64, state: Option<&QuadState>, log: &mut TickSender) {
        let e = Evidence {
            state_age_s: 0.0,
            state_limit_s: f64::INFINITY,
            state_finite: state.is_some_and(|s| s.is_finite()),
            autopilot_age_s: 0.0,
            action_finite: true,
            consecutive_overruns: 0,
            position: state.map_or(Vector3::zeros(), |s| s.p),
            tilt_rad: state.map_or(0.0, |s| s.tilt()),
            agile: false,
            landing: false,
            operator_kill: false,
        };
        match self.s.gate.reset(&e) {
            Ok(()) => {
                self.verdict = self.s.gate.verdict();
                self.shutdown_land_at = None;
                if self.phase.airborne() {
                    if let Some(s) = state {
                        self.start_task(t, s, log);
                    }
                }
            }
            Err(why) => log.event(t, format_args!("resume refused: {why}")),
        }
    }

    /// A task switch takes effect in this very tick when the task is flying (the controller
    /// runs after the commands with the new context and the same a_prev, so the thrust moves
    /// only as the controller moves it); otherwise when the task phase starts.
    fn switch_task(
        &mut self,
        kind: TaskKind,
        gate: usize,
        t: f64,
        state: Option<&QuadState>,
        log: &mut TickSender,
    ) {
        self.tasks.switch(kind, gate);
        if matches!(self.phase, Phase::Task { .. } | Phase::LineUp { .. }) {
            if let Some(s) = state {
                self.begin_task(t, s, log);
            }
        }
    }

    /// Racing: a gate passed or hit; track: the reference steps. While the task phase flies.
    fn advance_task(&mut self, s: &QuadState, t: f64, log: &mut TickSender) {
        if !matches!(self.phase, Phase::Task { .. }) {
            return;
        }
        match self.tasks.advance(&s.p, self.s.period) {
            Some(GateEvent::Pass { gate, error }) => {
                if let Some(m) = &mut self.metrics {
                    m.gate_pass(t, error);
                }
                log.event(
                    t,
                    format_args!("gate {} passed, {error:.3} m from its centre", gate + 1),
                );
            }
            Some(GateEvent::Frame { gate }) => {
                if let Some(m) = &mut self.metrics {
                    m.gate_frame();
                }
                log.event(t, format_args!("gate {} frame hit", gate + 1));
            }
            None => {}
        }
    }

    fn task_metrics(&mut self, s: &QuadState, t: f64) {
        let v_d = self.tasks.v_d();
        if let Some(m) = &mut self.metrics {
            match m.task {
                TaskKind::Stabilize => m.stabilize(t, &s.v),
                TaskKind::Track => m.track(t, &s.v, &v_d),
                TaskKind::Racing => m.tick(t),
            }
        }
    }

    fn task_finished(&self, t: f64, since: f64) -> bool {
        let c = &self.s.cfg;
        if self.shutting_down {
            return false; // the shutdown path lands
        }
        if self.tasks.laps_done(c.racing_laps) {
            return true;
        }
        c.task_duration_s > 0.0 && t - since >= c.task_duration_s
    }

    /// FAULT INJECTION (`[fly.fault_injection]`, tests only): make the task tick slow.
    fn fault_injection(&self, task_time: f64) {
        let f = &self.s.cfg.fault_injection;
        if f.tick_delay_ms > 0.0 && task_time >= f.tick_delay_after_s {
            std::thread::sleep(std::time::Duration::from_secs_f64(f.tick_delay_ms * 1e-3));
        }
    }

    fn names(&self, controller: &'static str) -> Names {
        Names {
            task: self.tasks.kind().name(),
            phase: self.phase.name(),
            authority: authority_name(self.verdict.authority),
            controller,
        }
    }

    /// This tick's record: its clocks and inputs, `setpoint`, and what a controller did.
    fn record(
        &self,
        now: &Now,
        inp: &Inputs,
        setpoint: Option<&Setpoint>,
        names: Names,
        control: Option<Control<'_>>,
    ) -> TickRecord {
        record::build(&RecordParts {
            t: now.t,
            wall_t: now.wall,
            tick: self.tick,
            state: inp.state.as_ref(),
            setpoint,
            lateness_us: inp.lateness_us,
            consecutive_overruns: inp.consecutive_overruns,
            autopilot: &inp.autopilot,
            names,
            control,
        })
    }
}

/// The setpoint for `cmd`, with the wire values the shared mapping puts on the wire (the I/O
/// side encodes exactly these, so the log shows what is sent).
pub fn setpoint(cmd: FcCommand<f64>, curve: &ThrustCurve, t: f64, state_t: f64) -> Setpoint {
    let (thrust, rates_frd) = attitude_target_wire(&cmd, curve);
    Setpoint {
        cmd,
        thrust,
        rates_frd,
        t,
        state_t,
    }
}

/// A verdict's reason, formatted without allocating.
struct ReasonText(Verdict);

impl std::fmt::Display for ReasonText {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self.0.reason {
            None => f.write_str("nominal"),
            Some(r) => write!(f, "{r}"),
        }
    }
}
