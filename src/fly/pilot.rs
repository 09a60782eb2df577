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
//! Nothing here allocates, blocks or panics per tick (events are formatted into inline
//! buffers); the control thread ([`super::control_loop`]) only adds timing around it.

use super::config::{ControllerKind, FlyConfig};
use super::hover_throttle::HoverThrottle;
use super::metrics::FlightMetrics;
use super::profile::{AutopilotStatus, Profile};
use super::safety::{Authority, Evidence, Reason, SafetyGate, Verdict};
use crate::control::{ClassicalController, ClassicalMode, ControlInput, Controller};
use crate::flightlog::{TickRecord, TickSender};
use crate::frames;
use crate::link::mavlink::modes::{AutopilotKind, FlightMode};
use crate::link::mavlink::setpoint::attitude_target_wire;
use crate::link::streams::Readiness;
use crate::link::thrust_curve::ThrustCurve;
use crate::operator::command::{Command, CommandReceiver, Envelope, Status};
use crate::physics::{ActionMap, Command as FcCommand, QuadState};
use crate::tasks::reference::{ReferenceLimits, VelocityReference};
use crate::tasks::{self, Crossing, TaskContext, TaskKind, Track};
use nalgebra::Vector3;
use rand::rngs::StdRng;
use rand::SeedableRng;
use std::sync::Arc;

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

/// A command for the I/O side to carry out with the autopilot (acknowledged, with retries).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Request {
    SetMode(FlightMode, &'static str),
    Arm,
    Disarm,
    /// Disarm even in flight (operator kill).
    ForceDisarm,
    /// Stop streaming and request the profile's hand-over mode (if any).
    Handover,
}

/// How the I/O side's last command ended, as the loop needs it (details are in the log).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CommandReport {
    /// Increments with every finished command.
    pub seq: u64,
    pub label: &'static str,
    pub accepted: bool,
}

impl CommandReport {
    pub const NONE: CommandReport = CommandReport {
        seq: 0,
        label: "",
        accepted: false,
    };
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

/// The phase of the flight.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Phase {
    Connecting,
    Streaming {
        since: f64,
    },
    /// Handshake and hand-back phases count wall seconds from `since` (the autopilot answers
    /// on the wall clock; in lockstep flight time runs far faster).
    Offboard {
        since: f64,
    },
    Arming {
        since: f64,
    },
    Takeoff {
        target: [f64; 3],
        settled_since: Option<f64>,
    },
    /// Stabilize only: the classical controller builds up the entry velocity.
    Entry {
        since: f64,
    },
    /// Racing only: the classical controller flies to a racing start and faces the next gate.
    LineUp {
        since: f64,
        target: [f64; 3],
    },
    Task {
        since: f64,
    },
    Landing,
    Disarming {
        since: f64,
    },
    HandedOver {
        since: f64,
    },
    Killed {
        since: f64,
    },
    Done,
}

impl Phase {
    pub fn name(&self) -> &'static str {
        match self {
            Phase::Connecting => "connecting",
            Phase::Streaming { .. } => "streaming",
            Phase::Offboard { .. } => "offboard",
            Phase::Arming { .. } => "arming",
            Phase::Takeoff { .. } => "takeoff",
            Phase::Entry { .. } => "entry",
            Phase::LineUp { .. } => "line_up",
            Phase::Task { .. } => "task",
            Phase::Landing => "landing",
            Phase::Disarming { .. } => "disarming",
            Phase::HandedOver { .. } => "handed_over",
            Phase::Killed { .. } => "killed",
            Phase::Done => "done",
        }
    }

    /// The vehicle may be in the air and is ours to fly.
    fn airborne(&self) -> bool {
        matches!(
            self,
            Phase::Takeoff { .. }
                | Phase::Entry { .. }
                | Phase::LineUp { .. }
                | Phase::Task { .. }
                | Phase::Landing
        )
    }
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

/// After the autopilot refuses to arm, ask again this much later, s (wall clock).
pub const ARM_RETRY_S: f64 = 1.0;

/// Disarms on the ground before lift-off (ArduPilot DISARM_DELAY, PX4 COM_DISARM_PRFLT) the
/// daemon answers by arming again; one more ends the flight.
pub const MAX_GROUND_REARMS: u32 = 2;

/// Below this height above the takeoff origin the vehicle counts as not lifted off, m.
const LIFTOFF_HEIGHT_M: f64 = 0.15;

/// Line-ups away from the start box end this far before the next gate on its centre line, m
/// (inside the training starts' `racing.track_start_distance_m`, [1.5, 4]).
pub const LINEUP_DISTANCE_M: f64 = 3.0;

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

/// The per-tick state machine.
pub struct Pilot {
    s: PilotSetup,
    phase: Phase,
    verdict: Verdict,
    task: TaskContext,
    /// Reference generator of the track task (`None` when the operator set v_d).
    reference: Option<VelocityReference>,
    /// The operator's v_d (`vel`), kept across task switches; `None`: the configured walk.
    operator_v_d: Option<Vector3<f64>>,
    /// Racing's first gate at the next task start (the operator's `race --gate`), 0-based.
    race_from: usize,
    rng: StdRng,
    a_prev: [f32; 4],
    /// Start position on the ground (takeoff origin).
    origin: Option<Vector3<f64>>,
    z_d: f64,
    hover_since: Option<f64>,
    /// Flight time until which the agile tilt limit still applies ([`AGILE_TILT_GRACE_S`]).
    agile_until: f64,
    shutdown_land_at: Option<f64>,
    shutting_down: bool,
    last_report_seq: u64,
    left_offboard_since: Option<f64>,
    prev_p: Option<Vector3<f64>>,
    obs: [f32; tasks::MAX_OBS_LEN],
    pub metrics: Option<FlightMetrics>,
    record: TickRecord,
    tick: u64,
    /// Wall clock of this tick and of the last phase change (compared with receive times).
    wall: f64,
    phase_wall: f64,
    /// The label of the last command the autopilot refused (or that timed out).
    refused: Option<&'static str>,
    disarm_retry_at: Option<f64>,
    /// Throttle of the last setpoint, and the receive time of the state the estimator last
    /// took (each sample is taken once).
    last_throttle: f64,
    hover_state_t: f64,
    /// Wall time to ask for arming again after a refusal.
    arm_retry_at: Option<f64>,
    /// Wall time the autopilot accepted our arming (its COMMAND_ACK): armed from then on,
    /// though its next HEARTBEAT (1 Hz on ArduPilot and PX4's onboard link) may be a second away.
    arm_accepted_at: Option<f64>,
    /// Times the autopilot disarmed the vehicle on the ground before it lifted off.
    ground_disarms: u32,
}

impl Pilot {
    pub fn new(s: PilotSetup) -> Self {
        let task = context_for(s.cfg.task, &s.track, 0.0, Vector3::zeros());
        let seed = s.cfg.track_seed;
        Self {
            verdict: s.gate.verdict(),
            s,
            phase: Phase::Connecting,
            task,
            reference: None,
            operator_v_d: None,
            race_from: 0,
            rng: StdRng::seed_from_u64(seed),
            a_prev: [0.0; 4],
            origin: None,
            z_d: 0.0,
            hover_since: None,
            agile_until: f64::NEG_INFINITY,
            shutdown_land_at: None,
            shutting_down: false,
            last_report_seq: 0,
            left_offboard_since: None,
            prev_p: None,
            obs: [0.0; tasks::MAX_OBS_LEN],
            metrics: None,
            record: TickRecord::EMPTY,
            tick: 0,
            wall: 0.0,
            phase_wall: 0.0,
            refused: None,
            disarm_retry_at: None,
            last_throttle: 0.0,
            hover_state_t: f64::NEG_INFINITY,
            arm_retry_at: None,
            arm_accepted_at: None,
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
        self.task.kind()
    }

    /// The record of the last tick (the loop adds its timings and sends it to the log).
    pub fn record_mut(&mut self) -> &mut TickRecord {
        &mut self.record
    }

    pub fn status(&self, t: f64, autopilot: &AutopilotStatus, loop_rate_hz: f64) -> Status {
        Status {
            t,
            task: self.task.kind(),
            phase: self.phase.name(),
            authority: authority_name(self.verdict.authority),
            reason: self.verdict.reason,
            armed: autopilot.armed,
            autopilot_mode: autopilot.mode_name,
            loop_rate_hz,
            last_latency_us: self.record.latency_us as f64,
            position: self.record.p,
            z_d: self.z_d,
            v_d: self.task_v_d().into(),
            next_gate: match &self.task {
                TaskContext::Racing(rc) => (rc.next + 1) as u16,
                _ => 0,
            },
            done: self.phase == Phase::Done,
        }
    }

    fn set_phase(&mut self, p: Phase, t: f64, log: &mut TickSender) {
        if std::mem::discriminant(&p) != std::mem::discriminant(&self.phase) {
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

    /// Racing: where and facing where the task starts, as racing training episodes do: from
    /// inside the track's start box facing gate 0 when gate 0 is next, else on the next gate's
    /// centre line `LINEUP_DISTANCE_M` before it, facing through it. Other tasks: none.
    fn lineup_pose(&self, p: &Vector3<f64>) -> Option<(Vector3<f64>, f64)> {
        let tr = &self.s.track;
        if self.task.kind() != TaskKind::Racing || tr.gates.is_empty() {
            return None;
        }
        let k = self.race_from % tr.len();
        if k == 0 && tr.in_start_box(p) {
            return Some((*p, tr.heading_to_gate(0, p)));
        }
        Some(tr.centre_line_start(k, LINEUP_DISTANCE_M))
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
        let Some((target, heading)) = self.lineup_pose(&s.p) else {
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
        let kind = self.task.kind();
        let v_d = self.operator_v_d.unwrap_or_else(Vector3::zeros);
        self.task = context_for(kind, &self.s.track, self.z_d, v_d);
        if let TaskContext::Racing(rc) = &mut self.task {
            rc.next = self.race_from % rc.track.len().max(1);
        }
        self.race_from = 0;
        if kind == TaskKind::Track {
            let [xy, z] = self.s.cfg.track_speed_mps;
            let walk = self.operator_v_d.is_none() && (xy > 0.0 || z > 0.0);
            self.reference = walk.then(|| {
                VelocityReference::new(
                    ReferenceLimits {
                        speed_xy: xy,
                        speed_z: z,
                        accel_xy: 2.0,
                        accel_z: 1.0,
                        walk: 2.0,
                        z_range: [self.z_d - 1.0, self.z_d + 1.0],
                    },
                    state.p,
                )
            });
        }
        self.s.task_controller.reset();
        self.metrics = Some(FlightMetrics::new(kind, t, self.s.track.len()));
        self.set_phase(Phase::Task { since: t }, t, log);
        let by = match self.s.task_controller_kind {
            ControllerKind::Policy => "the policy",
            ControllerKind::Classical => "the classical controller",
        };
        log.event(t, format_args!("task {kind} started, flown by {by}"));
    }

    /// One tick. `cmds` is drained here.
    pub fn tick(&mut self, inp: &Inputs, cmds: &CommandReceiver, log: &mut TickSender) -> Outputs {
        self.tick += 1;
        // Mission timers run on flight time (lockstep-safe); ages of samples on the wall clock.
        let t = inp.flight_t;
        let wall = inp.t;
        self.wall = wall;
        let mut out = Outputs {
            setpoint: None,
            requests: [None, None],
            ending: None,
        };
        let ap = inp.autopilot;
        let state_age = inp.state.map_or(f64::INFINITY, |s| wall - s.t);
        let link_age = wall - ap.link_t;
        let cfg_safety = self.s.gate.config().clone();
        let healthy_link = link_age <= cfg_safety.autopilot_timeout_s;
        let state_limit = cfg_safety.stale_after_s(ap.state_period_s);
        let fresh_state = state_age <= state_limit && inp.state.is_some_and(|s| s.is_finite());
        let state_t = inp.state.map_or(f64::NEG_INFINITY, |s| s.t);
        // Controllers see the flight clock (lockstep-safe); the gate sees receive ages.
        let state = inp.state.map(|mut s| {
            s.t = inp.flight_t;
            s
        });

        // Reports from the autopilot about our commands.
        let report = (inp.report.seq != self.last_report_seq).then_some(inp.report);
        self.last_report_seq = inp.report.seq;
        if let Some(r) = report.filter(|r| !r.accepted) {
            self.refused = Some(r.label);
        }

        // Operator commands and signals.
        let kill = cmds.killed();
        while let Some(e) = cmds.next() {
            self.operator(e, t, state.as_ref(), log);
        }

        let mut evidence = Evidence {
            state_age_s: state_age,
            state_limit_s: state_limit,
            state_finite: inp.state.is_some_and(|s| s.is_finite()),
            autopilot_age_s: link_age,
            action_finite: true,
            consecutive_overruns: inp.consecutive_overruns,
            position: state.map_or(Vector3::zeros(), |s| s.p),
            tilt_rad: state.map_or(0.0, |s| s.tilt()),
            agile: self.agile_tilt(t),
            operator_kill: kill,
        };

        // Ground phases: the handshake.
        match self.phase {
            Phase::Connecting => {
                if kill || self.shutting_down {
                    return self.finish(t, true, "stopped before takeoff", &mut out, log);
                }
                if ap.streams == Readiness::Short {
                    return self.finish(
                        t,
                        false,
                        "no state stream at [link.streams] min_rate_hz; not arming (the log \
                         names the stream, its rate and the autopilot parameter to raise)",
                        &mut out,
                        log,
                    );
                }
                if healthy_link && fresh_state {
                    if ap.armed {
                        return self.finish(
                            t,
                            false,
                            "the vehicle is already armed; quadpilot fly starts from a disarmed vehicle on the ground",
                            &mut out,
                            log,
                        );
                    }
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
                out.setpoint = Some(Self::idle(t, state_t));
            }
            Phase::Streaming { since } => {
                out.setpoint = Some(Self::idle(t, state_t));
                if kill || self.shutting_down {
                    return self.finish(t, true, "stopped before takeoff", &mut out, log);
                }
                if ap.streams == Readiness::Short {
                    return self.finish(
                        t,
                        false,
                        "a state stream stayed under [link.streams] min_rate_hz; not arming \
                         (the log names the stream, its rate and the autopilot parameter to raise)",
                        &mut out,
                        log,
                    );
                }
                if !(healthy_link && fresh_state) {
                    self.set_phase(Phase::Connecting, t, log);
                } else if t - since >= self.s.cfg.stream_before_mode_s
                    && ap.streams == Readiness::Ready
                {
                    let m = self.s.profile.offboard_mode();
                    out.requests[0] = Some(Request::SetMode(m, "offboard"));
                    log.event(t, format_args!("requesting {}", m.name()));
                    self.set_phase(Phase::Offboard { since: self.wall }, t, log);
                }
            }
            Phase::Offboard { since } => {
                out.setpoint = Some(Self::idle(t, state_t));
                if kill || self.shutting_down {
                    return self.finish(t, true, "stopped before takeoff", &mut out, log);
                }
                if let Some(r) = report.filter(|r| r.label == "offboard" && !r.accepted) {
                    let _ = r;
                    return self.finish(
                        t,
                        false,
                        "the autopilot refused the offboard mode (its reason is in the log)",
                        &mut out,
                        log,
                    );
                }
                if ap.offboard {
                    out.requests[0] = Some(Request::Arm);
                    log.event(t, format_args!("in {}; arming", ap.mode_name));
                    self.set_phase(Phase::Arming { since: self.wall }, t, log);
                } else if self.wall - since > self.s.cfg.handshake_timeout_s {
                    return self.finish(
                        t,
                        false,
                        "the autopilot did not enter the offboard mode in time",
                        &mut out,
                        log,
                    );
                }
            }
            Phase::Arming { since } => {
                out.setpoint = Some(Self::idle(t, state_t));
                if kill || self.shutting_down {
                    out.requests[0] = Some(Request::Disarm);
                    self.set_phase(Phase::Disarming { since: self.wall }, t, log);
                } else if let Some(_r) = report.filter(|r| r.label == "arm" && !r.accepted) {
                    // Pre-arm checks pass a few seconds after boot (PX4's heading reference,
                    // ArduPilot's PreArm list): ask again, within the handshake timeout.
                    if self.wall + ARM_RETRY_S - since > self.s.cfg.handshake_timeout_s {
                        return self.finish(
                            t,
                            false,
                            "the autopilot refused to arm (its reason is in the log)",
                            &mut out,
                            log,
                        );
                    }
                    log.event(
                        t,
                        format_args!(
                            "arming refused; asking again in {ARM_RETRY_S} s (for up to handshake_timeout_s)"
                        ),
                    );
                    self.arm_retry_at = Some(self.wall + ARM_RETRY_S);
                } else if self.arm_retry_at.is_some_and(|at| self.wall >= at) && !ap.armed {
                    self.arm_retry_at = None;
                    out.requests[0] = Some(Request::Arm);
                } else if ap.armed
                    || self.arm_accepted_at.is_some()
                    || report.is_some_and(|r| r.label == "arm" && r.accepted)
                {
                    // Armed from the ACK on: thrust follows at once, not a HEARTBEAT later
                    // (ArduPilot disarms a vehicle left on the ground for DISARM_DELAY).
                    self.arm_accepted_at.get_or_insert(self.wall);
                    if let Some(s) = state.filter(|_| fresh_state) {
                        let target = s.p + Vector3::new(0.0, 0.0, self.s.cfg.takeoff_height_m);
                        self.origin = Some(s.p);
                        self.z_d = s.p.z + self.s.cfg.stabilize_height_m;
                        self.s.fallback.set_mode(ClassicalMode::Hover(Some(target)));
                        let heading = self.lineup_pose(&target).map(|(_, h)| h);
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
                } else if !ap.offboard && self.wall - since > 0.5 {
                    return self.finish(
                        t,
                        false,
                        "the autopilot left the offboard mode before arming",
                        &mut out,
                        log,
                    );
                } else if self.wall - since > self.s.cfg.handshake_timeout_s {
                    return self.finish(
                        t,
                        false,
                        "the autopilot did not arm in time",
                        &mut out,
                        log,
                    );
                }
            }
            _ => {}
        }
        if !self.phase.airborne() {
            return self.after_flight(t, inp, &ap, state_t, out, log);
        }

        // In the air (or about to be): the autopilot must stay with us.
        if ap.armed && !ap.offboard && link_age <= cfg_safety.autopilot_timeout_s {
            let since = *self.left_offboard_since.get_or_insert(t);
            if t - since > 0.3 {
                log.event(
                    t,
                    format_args!(
                        "the autopilot left offboard (now {}): it has control",
                        ap.mode_name
                    ),
                );
                self.s.gate.autopilot_took_over(ap.mode_name);
                let v = self.s.gate.verdict();
                log.event(
                    t,
                    format_args!(
                        "authority {} -> {}: {}",
                        authority_name(self.verdict.authority),
                        authority_name(v.authority),
                        ReasonText(v)
                    ),
                );
                self.verdict = v;
                self.set_phase(Phase::HandedOver { since: self.wall }, t, log);
                return self.after_flight(t, inp, &ap, state_t, out, log);
            }
        } else {
            self.left_offboard_since = None;
        }
        // A HEARTBEAT sent before our arming was accepted still says disarmed: not news.
        let before_arming = self.arm_accepted_at.is_some_and(|at| ap.t <= at);
        if !ap.armed && healthy_link && !before_arming {
            let on_ground = matches!(self.phase, Phase::Takeoff { .. })
                && match (state, self.origin) {
                    (Some(s), Some(o)) => s.p.z - o.z < LIFTOFF_HEIGHT_M,
                    _ => true,
                };
            if on_ground {
                return self.disarmed_on_ground(t, inp, &ap, state_t, out, log);
            }
            log.event(t, format_args!("the autopilot disarmed in flight"));
            return self.finish(t, false, "disarmed by the autopilot", &mut out, log);
        }

        // The gate's first word (no action yet), then the controllers, then its final word.
        self.assess(&evidence, t, log);
        let Some(s) = state else {
            // Unreachable in practice (the gate hands over without state); stay safe anyway.
            return self.after_flight(t, inp, &ap, state_t, out, log);
        };
        let mut action = [0.0f32; 4];
        let mut task_flew = false;
        let ctrl_start = std::time::Instant::now();
        if self.verdict.authority == Authority::Policy {
            self.advance_task_context(&s, t, log);
            self.advance_phase(&s, t, log);
            if let Phase::Task { since } = self.phase {
                if self.task_finished(t, since) {
                    log.event(
                        t,
                        format_args!("task {} complete; landing", self.task.kind()),
                    );
                    self.s.fallback.set_mode(ClassicalMode::Land);
                    self.set_phase(Phase::Landing, t, log);
                } else {
                    self.fault_injection(t - since);
                    let input = ControlInput {
                        state: &s,
                        task: &self.task,
                        a_prev: self.a_prev,
                    };
                    action = self.s.task_controller.act(&input);
                    if action.iter().all(|x| x.is_finite()) {
                        task_flew = true;
                        self.task_metrics(&s, t);
                    } else {
                        evidence.action_finite = false;
                        self.assess(&evidence, t, log);
                    }
                }
            }
        }
        let mut controller = match self.s.task_controller_kind {
            ControllerKind::Policy => "policy",
            ControllerKind::Classical => "classical-task",
        };
        if !task_flew {
            // Takeoff, entry, landing and every failsafe: the classical controller.
            controller = "classical";
            self.timeouts(t, log);
            match self.verdict.authority {
                Authority::Policy | Authority::Hover | Authority::Land => {
                    let input = ControlInput {
                        state: &s,
                        task: &self.task,
                        a_prev: self.a_prev,
                    };
                    action = self.s.fallback.act(&input);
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
                        action = [-1.0, 0.0, 0.0, 0.0];
                    }
                }
                Authority::Autopilot | Authority::Killed => {
                    return self.after_flight(t, inp, &ap, state_t, out, log);
                }
            }
        }
        let controller_us = ctrl_start.elapsed().as_secs_f64() * 1e6;
        if !action.iter().all(|x| x.is_finite()) {
            // Belt and braces: the classical controller never does this, but nothing
            // non-finite may reach the wire.
            action = self.s.fallback.hover_action();
        }
        self.estimate_hover(&s, state_t, fresh_state, t, log);
        let cmd = self.s.map.command(&action);
        let sp = setpoint(cmd, &self.s.curve, t, state_t);
        self.last_throttle = sp.thrust as f64;
        out.setpoint = Some(sp);
        self.fill_record(
            inp,
            &s,
            state_age,
            &action,
            cmd.thrust,
            &sp,
            controller,
            controller_us,
        );
        self.a_prev = action;
        self.prev_p = Some(s.p);
        out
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
            matches!(self.phase, Phase::Task { .. }) && self.task.kind() == TaskKind::Racing;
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
                    if self.task.kind() == TaskKind::Stabilize && self.s.cfg.stabilize_entry_s > 0.0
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
                && matches!(self.task.kind(), TaskKind::Racing | TaskKind::Stabilize);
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
        t: f64,
        inp: &Inputs,
        ap: &AutopilotStatus,
        state_t: f64,
        mut out: Outputs,
        log: &mut TickSender,
    ) -> Outputs {
        let param = match self.s.profile.kind {
            AutopilotKind::Px4 => "PX4 COM_DISARM_PRFLT",
            AutopilotKind::Ardupilot => "ArduPilot DISARM_DELAY",
        };
        self.arm_accepted_at = None;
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
                &mut out,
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
        out.setpoint = Some(Self::idle(t, state_t));
        out.requests[0] = Some(Request::Arm);
        self.set_phase(Phase::Arming { since: self.wall }, t, log);
        self.after_flight(t, inp, ap, state_t, out, log)
    }

    /// Phases after the vehicle left our hands: disarming, handed over, killed, done.
    fn after_flight(
        &mut self,
        t: f64,
        inp: &Inputs,
        ap: &AutopilotStatus,
        state_t: f64,
        mut out: Outputs,
        log: &mut TickSender,
    ) -> Outputs {
        // A failsafe decided in this tick moves the phase first.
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
        match self.phase {
            Phase::Disarming { since } => {
                out.setpoint = Some(Self::idle(t, state_t));
                if !ap.armed {
                    // Landed after nothing worse than an operator's request: a clean flight.
                    let clean = matches!(self.verdict.reason, None | Some(Reason::OperatorRequest));
                    return self.finish(t, clean, "landed and disarmed", &mut out, log);
                }
                // The autopilot's land detector may not agree yet ("Disarming denied: not
                // landed"): ask again a second later, idle thrust meanwhile.
                if self.refused == Some("disarm") {
                    self.refused = None;
                    self.disarm_retry_at = Some(t + 1.0);
                }
                if self.disarm_retry_at.is_some_and(|at| t >= at) {
                    self.disarm_retry_at = None;
                    out.requests[0] = Some(Request::Disarm);
                }
                if self.wall - since > self.s.cfg.handshake_timeout_s {
                    out.requests[0] = Some(Request::ForceDisarm);
                    self.set_phase(Phase::Killed { since: self.wall }, t, log);
                }
            }
            Phase::Killed { since } => {
                out.setpoint = Some(Self::idle(t, state_t));
                if !ap.armed && ap.t > self.phase_wall {
                    return self.finish(
                        t,
                        false,
                        "killed: motors stopped and disarmed",
                        &mut out,
                        log,
                    );
                }
                if self.wall - since > self.s.cfg.handshake_timeout_s {
                    return self.finish(
                        t,
                        false,
                        "killed, but the autopilot never confirmed the disarm",
                        &mut out,
                        log,
                    );
                }
            }
            Phase::HandedOver { since } => {
                if !ap.armed && ap.t > self.phase_wall {
                    return self.finish(
                        t,
                        false,
                        "handed over; the autopilot landed and disarmed",
                        &mut out,
                        log,
                    );
                }
                if self.wall - since > self.s.cfg.handover_wait_s {
                    return self.finish(t, false, "handed over to the autopilot", &mut out, log);
                }
            }
            Phase::Done => {}
            _ => {}
        }
        let mut r = TickRecord::EMPTY;
        r.t = t;
        r.wall_t = self.wall;
        r.tick = self.tick;
        if let Some(s) = inp.state {
            r.state_t = s.t;
            r.state_age_s = self.wall - s.t;
            r.p = s.p.into();
            r.q = frames::quat_to_wxyz(&s.q);
            r.v = s.v.into();
            r.omega = s.omega.into();
            r.acc = s.acc.into();
        }
        if let Some(sp) = out.setpoint {
            r.thrust_norm = sp.thrust;
            r.rates_frd = sp.rates_frd;
        }
        r.lateness_us = inp.lateness_us;
        r.consecutive_overruns = inp.consecutive_overruns;
        self.fill_names(&mut r, "none", ap);
        self.record = r;
        out
    }

    fn finish(
        &mut self,
        t: f64,
        clean: bool,
        why: &'static str,
        out: &mut Outputs,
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
        let mut r = TickRecord::EMPTY;
        r.t = t;
        r.wall_t = self.wall;
        r.tick = self.tick;
        self.fill_names(&mut r, "none", &AutopilotStatus::UNKNOWN);
        self.record = r;
        *out
    }

    fn assess(&mut self, e: &Evidence, t: f64, log: &mut TickSender) {
        let v = self.s.gate.assess(e);
        if v != self.verdict {
            log.event(
                t,
                format_args!(
                    "authority {} -> {}: {}",
                    authority_name(self.verdict.authority),
                    authority_name(v.authority),
                    ReasonText(v)
                ),
            );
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
            Command::Resume => {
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
            Command::Velocity(v) => {
                self.reference = None;
                self.operator_v_d = Some(Vector3::from(v));
                if let TaskContext::Track { v_d } = &mut self.task {
                    *v_d = Vector3::from(v);
                }
            }
            Command::Height(z) => {
                self.z_d = z;
                if let TaskContext::Stabilize { z_d } = &mut self.task {
                    *z_d = z;
                }
            }
            Command::Shutdown => {
                self.shutting_down = true;
                if self.phase.airborne() && self.phase != Phase::Landing {
                    self.s.gate.request(Authority::Hover);
                    self.shutdown_land_at = Some(t + self.s.cfg.shutdown_hover_s);
                }
            }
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
        self.race_from = gate;
        self.task = context_for(kind, &self.s.track, self.z_d, self.task_v_d());
        if matches!(self.phase, Phase::Task { .. } | Phase::LineUp { .. }) {
            if let Some(s) = state {
                self.begin_task(t, s, log);
            }
        }
    }

    fn task_v_d(&self) -> Vector3<f64> {
        match &self.task {
            TaskContext::Track { v_d } => *v_d,
            _ => Vector3::zeros(),
        }
    }

    /// Racing: advance the next gate on a pass; track: step the reference.
    fn advance_task_context(&mut self, s: &QuadState, t: f64, log: &mut TickSender) {
        if !matches!(self.phase, Phase::Task { .. }) {
            return;
        }
        let prev = self.prev_p;
        match &mut self.task {
            TaskContext::Racing(rc) => {
                let Some(p0) = prev else { return };
                let n = rc.track.len();
                if n == 0 {
                    return;
                }
                let k = rc.next % n;
                match rc.track.gates[k].crossing(&p0, &s.p) {
                    Crossing::Pass { error, .. } => {
                        rc.next = rc.track.after(k);
                        rc.passed += 1;
                        if let Some(m) = &mut self.metrics {
                            m.gate_pass(t, error);
                        }
                        log.event(
                            t,
                            format_args!("gate {} passed, {error:.3} m from its centre", k + 1),
                        );
                    }
                    Crossing::Frame { .. } => {
                        if let Some(m) = &mut self.metrics {
                            m.gate_frame();
                        }
                        log.event(t, format_args!("gate {} frame hit", k + 1));
                    }
                    Crossing::None => {}
                }
            }
            TaskContext::Track { v_d } => {
                if let Some(r) = &mut self.reference {
                    r.step(self.s.period, &mut self.rng);
                    *v_d = r.v;
                }
            }
            TaskContext::Stabilize { .. } => {}
        }
    }

    fn task_metrics(&mut self, s: &QuadState, t: f64) {
        let v_d = self.task_v_d();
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
        if let (TaskContext::Racing(rc), true) = (&self.task, c.racing_laps > 0) {
            if rc.laps() >= c.racing_laps {
                return true;
            }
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

    fn fill_names(&self, r: &mut TickRecord, controller: &'static str, ap: &AutopilotStatus) {
        r.task = self.task.kind().name();
        r.phase = self.phase.name();
        r.authority = authority_name(self.verdict.authority);
        r.controller = controller;
        r.armed = ap.armed;
        r.autopilot_mode = ap.mode_name;
    }

    #[allow(clippy::too_many_arguments)]
    fn fill_record(
        &mut self,
        inp: &Inputs,
        s: &QuadState,
        state_age: f64,
        action: &[f32; 4],
        thrust_n: f64,
        sp: &Setpoint,
        controller: &'static str,
        controller_us: f64,
    ) {
        let mut r = TickRecord::EMPTY;
        r.t = inp.flight_t;
        r.wall_t = inp.t;
        r.tick = self.tick;
        r.state_t = inp.state.map_or(f64::NAN, |x| x.t);
        r.state_age_s = state_age;
        r.p = s.p.into();
        r.q = frames::quat_to_wxyz(&s.q);
        r.v = s.v.into();
        r.omega = s.omega.into();
        r.acc = s.acc.into();
        // The observation as the policy sees it (the one builder), for every controller.
        tasks::observe(&self.task, s, &self.a_prev, &mut self.obs);
        let n = tasks::obs_len(self.task.kind());
        r.obs[..n].copy_from_slice(&self.obs[..n]);
        r.obs_len = n as u8;
        r.action = *action;
        r.thrust_n = thrust_n;
        r.thrust_norm = sp.thrust;
        r.rates_frd = sp.rates_frd;
        r.lateness_us = inp.lateness_us;
        r.controller_us = controller_us as f32;
        r.consecutive_overruns = inp.consecutive_overruns;
        self.fill_names(&mut r, controller, &inp.autopilot);
        self.record = r;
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

/// A fresh context for `kind`.
pub fn context_for(kind: TaskKind, track: &Arc<Track>, z_d: f64, v_d: Vector3<f64>) -> TaskContext {
    match kind {
        TaskKind::Racing => TaskContext::racing(track.clone()),
        TaskKind::Stabilize => TaskContext::Stabilize { z_d },
        TaskKind::Track => TaskContext::Track { v_d },
    }
}
