//! The flight's phase machine: the phases (connect -> stream -> offboard -> arm -> takeoff ->
//! task -> land -> disarm, and the exits: handed over, killed, done), the commands the pilot
//! asks of the autopilot as a typed [`Request`], the autopilot's answers as a typed
//! [`CommandReport`], and the ground handshake ([`Handshake::step`]) as a pure decision: what
//! one tick on the ground should do, which the pilot then carries out (log lines, requests,
//! phase changes). No I/O, no clocks: times come in.

use super::super::profile::AutopilotStatus;
use crate::link::mavlink::modes::FlightMode;
use crate::link::streams::Readiness;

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
    pub fn airborne(&self) -> bool {
        matches!(
            self,
            Phase::Takeoff { .. }
                | Phase::Entry { .. }
                | Phase::LineUp { .. }
                | Phase::Task { .. }
                | Phase::Landing
        )
    }

    /// A phase of the ground handshake, which [`Handshake::step`] decides.
    pub fn handshaking(&self) -> bool {
        matches!(
            self,
            Phase::Connecting
                | Phase::Streaming { .. }
                | Phase::Offboard { .. }
                | Phase::Arming { .. }
        )
    }

    /// The same phase, whatever its data (a change of phase is logged only across kinds).
    pub fn same_kind(&self, other: &Phase) -> bool {
        std::mem::discriminant(self) == std::mem::discriminant(other)
    }
}

/// A command for the I/O side to carry out with the autopilot (acknowledged, with retries).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Request {
    /// Enter the profile's offboard mode.
    Offboard(FlightMode),
    Arm,
    Disarm,
    /// Disarm even in flight (operator kill).
    ForceDisarm,
    /// Stop streaming and request the profile's hand-over mode (if any).
    Handover,
}

impl Request {
    /// Which command this is, as its acknowledgement names it.
    pub fn command(&self) -> AutopilotCommand {
        match self {
            Request::Offboard(_) => AutopilotCommand::Offboard,
            Request::Arm => AutopilotCommand::Arm,
            Request::Disarm => AutopilotCommand::Disarm,
            Request::ForceDisarm => AutopilotCommand::Kill,
            Request::Handover => AutopilotCommand::Handover,
        }
    }
}

/// Which of the pilot's commands an acknowledgement answers.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum AutopilotCommand {
    Offboard,
    Arm,
    Disarm,
    Kill,
    Handover,
}

impl AutopilotCommand {
    const ALL: [AutopilotCommand; 5] = [
        AutopilotCommand::Offboard,
        AutopilotCommand::Arm,
        AutopilotCommand::Disarm,
        AutopilotCommand::Kill,
        AutopilotCommand::Handover,
    ];

    /// The label the command carries through the I/O side's [`super::super::commander`] and
    /// its log lines ("arm: accepted").
    pub const fn label(self) -> &'static str {
        match self {
            AutopilotCommand::Offboard => "offboard",
            AutopilotCommand::Arm => "arm",
            AutopilotCommand::Disarm => "disarm",
            AutopilotCommand::Kill => "kill",
            AutopilotCommand::Handover => "handover",
        }
    }

    /// The command a finished command's label names (`None`: not one of the pilot's).
    pub fn from_label(label: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|c| c.label() == label)
    }
}

/// How the autopilot answered a command (no answer after the retries counts as refused).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum AckOutcome {
    Accepted,
    Refused,
}

/// How the I/O side's last command ended, as the loop needs it (details are in the log).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CommandReport {
    /// Increments with every finished command.
    pub seq: u64,
    /// `None` before the first, or for a command that is not the pilot's.
    pub command: Option<AutopilotCommand>,
    pub outcome: AckOutcome,
}

impl CommandReport {
    pub const NONE: CommandReport = CommandReport {
        seq: 0,
        command: None,
        outcome: AckOutcome::Refused,
    };

    /// This report says the autopilot refused `c` (or never answered it).
    pub fn refused(&self, c: AutopilotCommand) -> bool {
        self.command == Some(c) && self.outcome == AckOutcome::Refused
    }

    /// This report says the autopilot accepted `c`.
    pub fn accepted(&self, c: AutopilotCommand) -> bool {
        self.command == Some(c) && self.outcome == AckOutcome::Accepted
    }
}

/// After the autopilot refuses to arm, ask again this much later, s (wall clock).
pub const ARM_RETRY_S: f64 = 1.0;

/// An armed autopilot that leaves the offboard mode this long after we asked to arm ends the
/// flight, s (wall clock).
const LEFT_OFFBOARD_BEFORE_ARMING_S: f64 = 0.5;

/// What the ground phases see at one tick.
#[derive(Debug, Clone, Copy)]
pub struct GroundView {
    /// Flight time, s.
    pub t: f64,
    /// Wall time, s.
    pub wall: f64,
    /// The operator's kill, or a shutdown: stop before takeoff.
    pub stop: bool,
    pub autopilot: AutopilotStatus,
    /// The autopilot's link is alive and the state is fresh and finite.
    pub link_and_state_ok: bool,
    /// The vehicle's tilt is within `[safety] tilt_max_deg` (a vehicle lying on its side, or
    /// an estimator that thinks so, is not armed).
    pub upright: bool,
    /// The command report that is new this tick.
    pub report: Option<CommandReport>,
    /// `[fly] stream_before_mode_s`.
    pub stream_before_mode_s: f64,
    /// `[fly] handshake_timeout_s`.
    pub handshake_timeout_s: f64,
}

/// What one tick of the ground handshake does.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum GroundStep {
    /// Nothing changes.
    Wait,
    /// The flight ends here.
    Finish { clean: bool, why: &'static str },
    /// Link and state are good: start streaming idle setpoints.
    Connected,
    /// Link or state lost while streaming: back to connecting.
    Lost,
    /// Streamed long enough on ready streams: ask for the offboard mode.
    RequestOffboard,
    /// In the offboard mode: ask to arm.
    Arm,
    /// Stopped while arming: disarm.
    Disarm,
    /// Arming was refused: ask again [`ARM_RETRY_S`] later.
    RetryArmLater,
    /// The retry is due: ask to arm again.
    ArmAgain,
    /// Armed (its ACK or a HEARTBEAT): take off once the state is fresh.
    Armed,
}

const STOPPED: GroundStep = GroundStep::Finish {
    clean: true,
    why: "stopped before takeoff",
};

/// The arming handshake's memory across ticks.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Handshake {
    /// Wall time to ask for arming again after a refusal.
    arm_retry_at: Option<f64>,
    /// Wall time the autopilot accepted our arming (its COMMAND_ACK): armed from then on,
    /// though its next HEARTBEAT (1 Hz on ArduPilot and PX4's onboard link) may be a second
    /// away.
    arm_accepted_at: Option<f64>,
}

impl Handshake {
    /// A HEARTBEAT received at `heartbeat_t` was sent before our arming was accepted: its
    /// "disarmed" is not news.
    pub fn before_arming(&self, heartbeat_t: f64) -> bool {
        self.arm_accepted_at.is_some_and(|at| heartbeat_t <= at)
    }

    /// The autopilot disarmed on the ground: the next arming starts afresh.
    pub fn disarmed(&mut self) {
        self.arm_accepted_at = None;
    }

    /// The ground phases' step at this tick (other phases: [`GroundStep::Wait`]).
    pub fn step(&mut self, phase: &Phase, v: &GroundView) -> GroundStep {
        match *phase {
            Phase::Connecting => connecting(v),
            Phase::Streaming { since } => streaming(v, since),
            Phase::Offboard { since } => offboard(v, since),
            Phase::Arming { since } => self.arming(v, since),
            _ => GroundStep::Wait,
        }
    }

    fn arming(&mut self, v: &GroundView, since: f64) -> GroundStep {
        let ap = &v.autopilot;
        let report = v.report;
        if v.stop {
            return GroundStep::Disarm;
        }
        if report.is_some_and(|r| r.refused(AutopilotCommand::Arm)) {
            // Pre-arm checks pass a few seconds after boot (PX4's heading reference,
            // ArduPilot's PreArm list): ask again, within the handshake timeout.
            if v.wall + ARM_RETRY_S - since > v.handshake_timeout_s {
                return GroundStep::Finish {
                    clean: false,
                    why: "the autopilot refused to arm (its reason is in the log)",
                };
            }
            self.arm_retry_at = Some(v.wall + ARM_RETRY_S);
            return GroundStep::RetryArmLater;
        }
        if self.arm_retry_at.is_some_and(|at| v.wall >= at) && !ap.armed {
            self.arm_retry_at = None;
            return GroundStep::ArmAgain;
        }
        if ap.armed
            || self.arm_accepted_at.is_some()
            || report.is_some_and(|r| r.accepted(AutopilotCommand::Arm))
        {
            // Armed from the ACK on: thrust follows at once, not a HEARTBEAT later
            // (ArduPilot disarms a vehicle left on the ground for DISARM_DELAY).
            self.arm_accepted_at.get_or_insert(v.wall);
            return GroundStep::Armed;
        }
        if !ap.offboard && v.wall - since > LEFT_OFFBOARD_BEFORE_ARMING_S {
            return GroundStep::Finish {
                clean: false,
                why: "the autopilot left the offboard mode before arming",
            };
        }
        if v.wall - since > v.handshake_timeout_s {
            return GroundStep::Finish {
                clean: false,
                why: "the autopilot did not arm in time",
            };
        }
        GroundStep::Wait
    }
}

fn connecting(v: &GroundView) -> GroundStep {
    if v.stop {
        return STOPPED;
    }
    if v.autopilot.streams == Readiness::Short {
        return GroundStep::Finish {
            clean: false,
            why: "no state stream at [link.streams] min_rate_hz; not arming (the log \
                  names the stream, its rate and the autopilot parameter to raise)",
        };
    }
    if !v.link_and_state_ok {
        return GroundStep::Wait;
    }
    if v.autopilot.armed {
        return GroundStep::Finish {
            clean: false,
            why: "the vehicle is already armed; quadpilot fly starts from a disarmed vehicle on the ground",
        };
    }
    GroundStep::Connected
}

fn streaming(v: &GroundView, since: f64) -> GroundStep {
    if v.stop {
        return STOPPED;
    }
    if v.autopilot.streams == Readiness::Short {
        return GroundStep::Finish {
            clean: false,
            why: "a state stream stayed under [link.streams] min_rate_hz; not arming \
                  (the log names the stream, its rate and the autopilot parameter to raise)",
        };
    }
    if !v.link_and_state_ok {
        GroundStep::Lost
    } else if !v.upright {
        NOT_UPRIGHT
    } else if v.t - since >= v.stream_before_mode_s && v.autopilot.streams == Readiness::Ready {
        GroundStep::RequestOffboard
    } else {
        GroundStep::Wait
    }
}

/// The vehicle is tilted past `[safety] tilt_max_deg` before arming: real PX4 SIH left its
/// vehicle on its side (94-98 deg) after a landing, and the next flight armed and took off.
const NOT_UPRIGHT: GroundStep = GroundStep::Finish {
    clean: false,
    why: "the vehicle is not upright on the ground (tilt over [safety] tilt_max_deg); not arming",
};

fn offboard(v: &GroundView, since: f64) -> GroundStep {
    if v.stop {
        return STOPPED;
    }
    if v.report
        .is_some_and(|r| r.refused(AutopilotCommand::Offboard))
    {
        return GroundStep::Finish {
            clean: false,
            why: "the autopilot refused the offboard mode (its reason is in the log)",
        };
    }
    if v.autopilot.offboard && !v.upright {
        NOT_UPRIGHT
    } else if v.autopilot.offboard {
        GroundStep::Arm
    } else if v.wall - since > v.handshake_timeout_s {
        GroundStep::Finish {
            clean: false,
            why: "the autopilot did not enter the offboard mode in time",
        }
    } else {
        GroundStep::Wait
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn view() -> GroundView {
        GroundView {
            t: 10.0,
            wall: 10.0,
            stop: false,
            autopilot: AutopilotStatus {
                streams: Readiness::Ready,
                ..AutopilotStatus::UNKNOWN
            },
            link_and_state_ok: true,
            upright: true,
            report: None,
            stream_before_mode_s: 1.0,
            handshake_timeout_s: 5.0,
        }
    }

    fn report(c: AutopilotCommand, outcome: AckOutcome) -> Option<CommandReport> {
        Some(CommandReport {
            seq: 1,
            command: Some(c),
            outcome,
        })
    }

    fn finishes(s: GroundStep, clean: bool) -> bool {
        matches!(s, GroundStep::Finish { clean: c, .. } if c == clean)
    }

    #[test]
    fn labels_round_trip_and_name_what_the_requests_ask() {
        for c in AutopilotCommand::ALL {
            assert_eq!(AutopilotCommand::from_label(c.label()), Some(c));
        }
        assert_eq!(AutopilotCommand::from_label("SET_MESSAGE_INTERVAL"), None);
        assert_eq!(Request::ForceDisarm.command().label(), "kill");
        assert_eq!(
            Request::Offboard(FlightMode::Px4(
                crate::link::mavlink::modes::Px4Mode::Offboard
            ))
            .command(),
            AutopilotCommand::Offboard
        );
        let r = report(AutopilotCommand::Arm, AckOutcome::Refused).unwrap();
        assert!(r.refused(AutopilotCommand::Arm));
        assert!(!r.refused(AutopilotCommand::Disarm));
        assert!(!r.accepted(AutopilotCommand::Arm));
        assert!(!CommandReport::NONE.refused(AutopilotCommand::Arm));
    }

    #[test]
    fn connecting_waits_for_link_and_state_and_refuses_an_armed_vehicle() {
        let mut h = Handshake::default();
        let mut v = view();
        v.link_and_state_ok = false;
        assert_eq!(h.step(&Phase::Connecting, &v), GroundStep::Wait);
        v.link_and_state_ok = true;
        assert_eq!(h.step(&Phase::Connecting, &v), GroundStep::Connected);
        v.autopilot.armed = true;
        assert!(finishes(h.step(&Phase::Connecting, &v), false));
        v.stop = true;
        assert_eq!(h.step(&Phase::Connecting, &v), STOPPED);
        let mut v = view();
        v.autopilot.streams = Readiness::Short;
        assert!(finishes(h.step(&Phase::Connecting, &v), false));
    }

    #[test]
    fn streaming_asks_for_offboard_after_its_time_on_ready_streams() {
        let mut h = Handshake::default();
        let mut v = view();
        let p = Phase::Streaming { since: 9.5 };
        assert_eq!(h.step(&p, &v), GroundStep::Wait);
        v.t = 10.5;
        assert_eq!(h.step(&p, &v), GroundStep::RequestOffboard);
        v.autopilot.streams = Readiness::Pending;
        assert_eq!(h.step(&p, &v), GroundStep::Wait);
        v.link_and_state_ok = false;
        assert_eq!(h.step(&p, &v), GroundStep::Lost);
    }

    #[test]
    fn a_vehicle_that_is_not_upright_is_not_armed() {
        let mut h = Handshake::default();
        let mut v = view();
        v.t = 10.5;
        v.upright = false;
        let streaming = Phase::Streaming { since: 9.5 };
        assert_eq!(h.step(&streaming, &v), NOT_UPRIGHT);
        v.autopilot.offboard = true;
        assert_eq!(h.step(&Phase::Offboard { since: 9.5 }, &v), NOT_UPRIGHT);
        v.upright = true;
        assert_eq!(h.step(&Phase::Offboard { since: 9.5 }, &v), GroundStep::Arm);
    }

    #[test]
    fn offboard_arms_when_entered_and_ends_on_refusal_or_timeout() {
        let mut h = Handshake::default();
        let mut v = view();
        let p = Phase::Offboard { since: 9.0 };
        assert_eq!(h.step(&p, &v), GroundStep::Wait);
        v.report = report(AutopilotCommand::Arm, AckOutcome::Refused);
        assert_eq!(h.step(&p, &v), GroundStep::Wait);
        v.report = report(AutopilotCommand::Offboard, AckOutcome::Refused);
        assert!(finishes(h.step(&p, &v), false));
        v.report = None;
        v.autopilot.offboard = true;
        assert_eq!(h.step(&p, &v), GroundStep::Arm);
        v.autopilot.offboard = false;
        v.wall = 14.5;
        assert!(finishes(h.step(&p, &v), false));
    }

    #[test]
    fn arming_retries_a_refusal_then_is_armed_from_the_ack_on() {
        let mut h = Handshake::default();
        let mut v = view();
        v.autopilot.offboard = true;
        let p = Phase::Arming { since: 10.0 };
        assert_eq!(h.step(&p, &v), GroundStep::Wait);
        v.report = report(AutopilotCommand::Arm, AckOutcome::Refused);
        assert_eq!(h.step(&p, &v), GroundStep::RetryArmLater);
        v.report = None;
        v.wall = 10.5;
        assert_eq!(h.step(&p, &v), GroundStep::Wait);
        v.wall = 11.0;
        assert_eq!(h.step(&p, &v), GroundStep::ArmAgain);
        assert_eq!(h.step(&p, &v), GroundStep::Wait);
        v.wall = 11.2;
        v.report = report(AutopilotCommand::Arm, AckOutcome::Accepted);
        assert_eq!(h.step(&p, &v), GroundStep::Armed);
        // Armed from the ACK on, even before a HEARTBEAT says so.
        v.report = None;
        v.wall = 11.3;
        assert_eq!(h.step(&p, &v), GroundStep::Armed);
        assert!(h.before_arming(11.1));
        assert!(!h.before_arming(11.25));
        h.disarmed();
        assert!(!h.before_arming(11.1));
    }

    #[test]
    fn arming_gives_up_late_refusals_timeouts_and_a_lost_offboard() {
        let p = Phase::Arming { since: 10.0 };
        let mut v = view();
        v.autopilot.offboard = true;
        v.wall = 14.5;
        v.report = report(AutopilotCommand::Arm, AckOutcome::Refused);
        assert!(finishes(Handshake::default().step(&p, &v), false));
        v.report = None;
        v.wall = 15.5;
        assert!(finishes(Handshake::default().step(&p, &v), false));
        v.wall = 10.6;
        v.autopilot.offboard = false;
        assert!(finishes(Handshake::default().step(&p, &v), false));
        v.stop = true;
        assert_eq!(Handshake::default().step(&p, &v), GroundStep::Disarm);
    }

    #[test]
    fn only_ground_phases_step_and_only_flying_phases_are_airborne() {
        let mut h = Handshake::default();
        assert_eq!(h.step(&Phase::Landing, &view()), GroundStep::Wait);
        assert!(Phase::Landing.airborne());
        assert!(!Phase::Arming { since: 0.0 }.airborne());
        assert!(Phase::Arming { since: 0.0 }.handshaking());
        assert!(!Phase::Disarming { since: 0.0 }.handshaking());
        assert!(Phase::Task { since: 1.0 }.same_kind(&Phase::Task { since: 2.0 }));
        assert!(!Phase::Task { since: 1.0 }.same_kind(&Phase::Landing));
    }
}
