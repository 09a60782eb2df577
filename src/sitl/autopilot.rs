//! The emulated flight controller's state machine, as PX4 (or ArduCopter) behaves for the
//! offboard subset: arming and its preconditions, mode changes, the offboard "proof of life",
//! offboard loss after COM_OF_LOSS_T leading to the configured failsafe, the land detector and
//! auto-disarm, COMMAND_ACK for every command, STATUSTEXT for refusals and failsafes, and the
//! parameter protocol over [`super::params`] (each stack's names and encoding).
//!
//! Proof of life, as real PX4 behaves (the recording shows OFFBOARD accepted 0.3 s after the
//! first setpoint): OFFBOARD, and arming in it, are accepted as soon as one setpoint arrived
//! within the last `1 / offboard_min_rate_hz` (0.5 s: the stream is faster than 2 Hz) and
//! within COM_OF_LOSS_T; no minimum streaming time. Once in OFFBOARD, the failsafe acts when no
//! setpoint arrived for COM_OF_LOSS_T.
//!
//! Pure and synchronous: messages and simulated time in, messages and a motor [`Command`] out.
//! The server does all I/O and decides when time moves.

use super::fc_control::{FcControl, Horizontal, Vertical};
use super::params::{self, ParamTable, SetOutcome, Settings};
use super::settings::{ArduPilotParams, LossAction, Px4Params};
use super::vehicle::VehicleEvent;
use crate::link::mavlink::command::FORCE_DISARM_MAGIC;
use crate::link::mavlink::modes::{AutopilotKind, CopterMode, FlightMode, Px4Mode};
use crate::link::mavlink::setpoint::AttitudeTarget;
use crate::link::mavlink::{command, modes, setpoint, status};
use crate::link::thrust_curve::ThrustCurve;
use crate::physics::{Command, QuadState};
use mavlink::dialects::common::{
    MavCmd, MavLandedState, MavMessage, MavResult, MavSeverity, MavState, PARAM_REQUEST_READ_DATA,
    PARAM_SET_DATA,
};

/// Fixed facts of the emulated flight controller.
#[derive(Debug, Clone)]
pub struct AutopilotConfig {
    pub kind: AutopilotKind,
    pub system_id: u8,
    pub component_id: u8,
    pub px4: Px4Params,
    pub ardupilot: ArduPilotParams,
    pub land_detect_s: f64,
    /// The emulated vehicle's normalised thrust -> N.
    pub thrust_curve: ThrustCurve,
    pub mass: f64,
    pub gravity: f64,
    pub thrust_max: f64,
    /// The emulated vehicle's hover throttle (PX4's MPC_THR_HOVER reads it).
    pub hover_throttle: f64,
    /// Parameters set at start (`quadpilot sitl --param NAME=VALUE`), checked by
    /// [`check_param_overrides`].
    pub param_overrides: Vec<(String, f64)>,
}

/// The parameter table of `cfg` with its overrides applied; the first override it cannot take
/// is the error (naming the parameter and what is allowed).
pub fn check_param_overrides(
    kind: AutopilotKind,
    hover_throttle: f64,
    px4: &mut Px4Params,
    ardupilot: &mut ArduPilotParams,
    overrides: &[(String, f64)],
) -> Result<ParamTable, String> {
    let mut t = ParamTable::new(kind, hover_throttle);
    for (name, x) in overrides {
        t.set_number(name, *x, Settings { px4, ardupilot })
            .map_err(|e| format!("--param {name}={x}: {e}"))?;
    }
    Ok(t)
}

/// Parameters of one command, whichever message carried it.
#[derive(Debug, Clone, Copy)]
struct CommandParams {
    command: MavCmd,
    p: [f32; 4],
}

#[derive(Debug, Clone)]
pub struct Autopilot {
    cfg: AutopilotConfig,
    pub mode: FlightMode,
    pub armed: bool,
    pub crashed: bool,
    /// Why the autopilot took over, while it still has.
    pub failsafe: Option<&'static str>,
    last_setpoint_t: Option<f64>,
    target: Option<AttitudeTarget>,
    guided_timed_out: bool,
    contact_since: Option<f64>,
    pub landed: bool,
    landed_since: f64,
    armed_at: f64,
    took_off: bool,
    hold_xy: [f64; 2],
    hold_z: f64,
    hold_yaw: f64,
    fc: FcControl,
    text_id: u16,
    /// Messages to send (responses and announcements), drained by the server.
    pub out: Vec<MavMessage>,
    /// Human-readable events for the emulator's log.
    pub events: Vec<String>,
    /// Setpoints that could not be used (non-finite, broken quaternion).
    pub bad_setpoints: u64,
    params: ParamTable,
    /// ArduPilot's boot announcements made so far ([`Self::boot`]).
    boot_stage: u8,
}

impl Autopilot {
    pub fn new(mut cfg: AutopilotConfig) -> Self {
        let mode = match cfg.kind {
            AutopilotKind::Px4 => FlightMode::Px4(Px4Mode::AutoLoiter),
            AutopilotKind::Ardupilot => FlightMode::Copter(CopterMode::Stabilize),
        };
        let fc = FcControl::new(cfg.mass, cfg.gravity, cfg.thrust_max);
        let mut events = Vec::new();
        let overrides = std::mem::take(&mut cfg.param_overrides);
        let params = match check_param_overrides(
            cfg.kind,
            cfg.hover_throttle,
            &mut cfg.px4,
            &mut cfg.ardupilot,
            &overrides,
        ) {
            Ok(t) => {
                events.extend(
                    overrides
                        .iter()
                        .map(|(n, x)| format!("PARAM {n} = {x} (--param)")),
                );
                t
            }
            // Checked when the command line was read; here only a caller that skipped it.
            Err(e) => {
                events.push(format!("parameters at their defaults: {e}"));
                ParamTable::new(cfg.kind, cfg.hover_throttle)
            }
        };
        Self {
            cfg,
            mode,
            armed: false,
            crashed: false,
            failsafe: None,
            last_setpoint_t: None,
            target: None,
            guided_timed_out: false,
            contact_since: Some(0.0),
            landed: true,
            landed_since: 0.0,
            armed_at: 0.0,
            took_off: false,
            hold_xy: [0.0; 2],
            hold_z: 0.0,
            hold_yaw: 0.0,
            fc,
            text_id: 0,
            out: Vec::with_capacity(16),
            events,
            bad_setpoints: 0,
            params,
            boot_stage: 0,
        }
    }

    /// Has the estimator a position at `t`? PX4's SIH at once; ArduPilot from
    /// `ekf_position_s` (before it, no LOCAL_POSITION_NED).
    pub fn has_position(&self, t: f64) -> bool {
        self.px4() || t + 1e-9 >= self.cfg.ardupilot.ekf_position_s
    }

    /// ArduPilot's EKF aligned at `t`: arming can pass.
    pub fn ekf_aligned(&self, t: f64) -> bool {
        self.px4() || t + 1e-9 >= self.cfg.ardupilot.arming_ready_s
    }

    /// When ArduPilot's EKF sets its origin, halfway from alignment to a position (its SITL:
    /// 19 s, between 5 s and 40 s): SYS_STATUS reports the AHRS healthy from then on.
    fn ekf_origin_s(&self) -> f64 {
        let a = &self.cfg.ardupilot;
        0.5 * (a.arming_ready_s + a.ekf_position_s.max(a.arming_ready_s))
    }

    /// SYS_STATUS's AHRS health at `t` (PX4's SIH: at once).
    pub fn ahrs_healthy(&self, t: f64) -> bool {
        self.px4() || t + 1e-9 >= self.ekf_origin_s()
    }

    /// ArduPilot's boot STATUSTEXTs, each once when simulated time reaches it (texts as
    /// ArduCopter's SITL sends them).
    fn boot(&mut self, t: f64) {
        if self.px4() {
            return;
        }
        let a = &self.cfg.ardupilot;
        let stages: [(f64, &[&str]); 3] = [
            (
                a.arming_ready_s,
                &["EKF3 IMU0 initialised", "EKF3 IMU0 tilt alignment complete"],
            ),
            (self.ekf_origin_s(), &["EKF3 IMU0 origin set"]),
            (a.ekf_position_s, &["EKF3 IMU0 is using GPS"]),
        ];
        while let Some((at, texts)) = stages.get(self.boot_stage as usize).copied() {
            if t + 1e-9 < at {
                break;
            }
            for text in texts {
                self.statustext(MavSeverity::MAV_SEVERITY_INFO, text);
            }
            self.boot_stage += 1;
        }
    }

    pub fn kind(&self) -> AutopilotKind {
        self.cfg.kind
    }

    /// The emulated PX4's parameters as they are now (PARAM_SET included).
    pub fn px4_params(&self) -> &Px4Params {
        &self.cfg.px4
    }

    fn px4(&self) -> bool {
        self.cfg.kind == AutopilotKind::Px4
    }

    /// A STATUSTEXT from the autopilot, logged (also for the core's own answers).
    pub fn statustext(&mut self, severity: MavSeverity, text: &str) {
        self.text_id = self.text_id.wrapping_add(1).max(1);
        self.out
            .extend(status::statustext(severity, text, self.text_id));
        self.events.push(format!("STATUSTEXT {severity:?}: {text}"));
    }

    /// HEARTBEAT, through the shared mapping (which carries PX4's base-mode flags per mode).
    pub fn heartbeat(&self) -> MavMessage {
        modes::heartbeat(self.mode, self.armed, self.system_status())
    }

    pub fn system_status(&self) -> MavState {
        if self.crashed {
            MavState::MAV_STATE_EMERGENCY
        } else if self.failsafe.is_some() {
            MavState::MAV_STATE_CRITICAL
        } else if self.armed {
            MavState::MAV_STATE_ACTIVE
        } else {
            MavState::MAV_STATE_STANDBY
        }
    }

    pub fn landed_state(&self) -> MavLandedState {
        if self.landed {
            MavLandedState::MAV_LANDED_STATE_ON_GROUND
        } else if self.is_land_mode() {
            MavLandedState::MAV_LANDED_STATE_LANDING
        } else {
            MavLandedState::MAV_LANDED_STATE_IN_AIR
        }
    }

    fn is_land_mode(&self) -> bool {
        matches!(
            self.mode,
            FlightMode::Px4(Px4Mode::AutoLand) | FlightMode::Copter(CopterMode::Land)
        )
    }

    /// Is the offboard stream alive for OFFBOARD (PX4's proof of life: a setpoint within the
    /// last `1 / offboard_min_rate_hz` and COM_OF_LOSS_T)?
    pub fn offboard_available(&self, t: f64) -> bool {
        let p = &self.cfg.px4;
        let window = (1.0 / p.offboard_min_rate_hz).min(p.com_of_loss_t_s);
        self.last_setpoint_t
            .map(|last| t - last <= window + 1e-9)
            .unwrap_or(false)
    }

    /// A SET_ATTITUDE_TARGET reaching the autopilot at `t` (after any injected delay).
    pub fn on_setpoint(&mut self, t: f64, m: &mavlink::dialects::common::SET_ATTITUDE_TARGET_DATA) {
        if m.target_system != self.cfg.system_id && m.target_system != 0 {
            return;
        }
        let parsed = match setpoint::parse_set_attitude_target(m) {
            Ok(p) => p,
            Err(e) => {
                self.bad_setpoints += 1;
                if self.bad_setpoints == 1 || self.bad_setpoints.is_multiple_of(100) {
                    self.events.push(format!("setpoint refused: {e}"));
                }
                return;
            }
        };
        self.last_setpoint_t = Some(t);
        let mut target = parsed;
        if target.throttle.is_none() {
            // THROTTLE_IGNORE keeps the thrust the last setpoint asked for.
            target.throttle = self.target.and_then(|p| p.throttle);
        }
        self.target = Some(target);
        if self.guided_timed_out {
            self.guided_timed_out = false;
            self.events.push("GUIDED setpoints resumed".into());
        }
    }

    /// Any message other than a setpoint, from system `src_sys`.
    pub fn handle(&mut self, t: f64, msg: &MavMessage, src_sys: u8, src_comp: u8, est: &QuadState) {
        let ours = |ts: u8| ts == self.cfg.system_id || ts == 0;
        match msg {
            MavMessage::COMMAND_LONG(c) if ours(c.target_system) => {
                let cp = CommandParams {
                    command: c.command,
                    p: [c.param1, c.param2, c.param3, c.param4],
                };
                self.command(t, cp, src_sys, src_comp, est);
            }
            MavMessage::COMMAND_INT(c) if ours(c.target_system) => {
                let cp = CommandParams {
                    command: c.command,
                    p: [c.param1, c.param2, c.param3, c.param4],
                };
                self.command(t, cp, src_sys, src_comp, est);
            }
            #[allow(deprecated)]
            MavMessage::SET_MODE(m) if ours(m.target_system) => {
                let result = match command::parse_set_mode_message(self.cfg.kind, m) {
                    Ok(mode) => self.request_mode(t, mode, est),
                    Err(e) => {
                        self.events.push(format!("SET_MODE refused: {e}"));
                        MavResult::MAV_RESULT_DENIED
                    }
                };
                self.ack(MavCmd::MAV_CMD_DO_SET_MODE, result, src_sys, src_comp);
            }
            // The parameter protocol, each stack its own names and encoding.
            MavMessage::PARAM_REQUEST_READ(r)
                if self.for_us(r.target_system, r.target_component) =>
            {
                self.param_read(r);
            }
            MavMessage::PARAM_REQUEST_LIST(r)
                if self.for_us(r.target_system, r.target_component) =>
            {
                for i in 0..params::count(self.cfg.kind) {
                    if let Some(m) =
                        self.params
                            .param_value(i, &self.cfg.px4, &self.cfg.ardupilot, false)
                    {
                        self.out.push(m);
                    }
                }
            }
            MavMessage::PARAM_SET(m) if self.for_us(m.target_system, m.target_component) => {
                self.param_set(m);
            }
            _ => {}
        }
    }

    /// Addressed to this autopilot: its system (or broadcast) and its component (or all).
    fn for_us(&self, sys: u8, comp: u8) -> bool {
        (sys == self.cfg.system_id || sys == 0) && (comp == self.cfg.component_id || comp == 0)
    }

    /// PARAM_REQUEST_READ: by index when `param_index` >= 0, else by name; for one it does not
    /// have PX4 says so in a STATUSTEXT, ArduPilot says nothing (neither sends a PARAM_VALUE).
    fn param_read(&mut self, r: &PARAM_REQUEST_READ_DATA) {
        let kind = self.cfg.kind;
        let by_name = r.param_index < 0;
        let index = if !by_name {
            let i = r.param_index as usize;
            if i >= params::count(kind) {
                let msg = format!("[pm] unknown param ID: {}", r.param_index);
                self.unknown_param(&msg);
                return;
            }
            i
        } else {
            let name = params::name_of(&r.param_id);
            match params::index_of(kind, &name) {
                Some(i) => i,
                None => {
                    let msg = format!("[pm] unknown param: {name}");
                    self.unknown_param(&msg);
                    return;
                }
            }
        };
        if let Some(m) = self
            .params
            .param_value(index, &self.cfg.px4, &self.cfg.ardupilot, by_name)
        {
            self.out.push(m);
        }
    }

    /// A read or write of a parameter this autopilot does not have: PX4's STATUSTEXT; ArduPilot
    /// answers nothing (logged only).
    fn unknown_param(&mut self, msg: &str) {
        if self.px4() {
            self.statustext(MavSeverity::MAV_SEVERITY_INFO, msg);
        } else {
            self.events.push(format!("(no answer) {msg}"));
        }
    }

    /// PARAM_SET: taken when the emulator can fly the value, answered with the value in force;
    /// an unknown name or a wrong type gets PX4's STATUSTEXT (ArduPilot: nothing) and no
    /// PARAM_VALUE.
    fn param_set(&mut self, m: &PARAM_SET_DATA) {
        let kind = self.cfg.kind;
        let name = params::name_of(&m.param_id);
        let outcome = self.params.set(
            &name,
            m.param_value,
            m.param_type,
            Settings {
                px4: &mut self.cfg.px4,
                ardupilot: &mut self.cfg.ardupilot,
            },
        );
        let text = match outcome {
            SetOutcome::Set => None,
            SetOutcome::Refused(why) => {
                self.events.push(format!("PARAM_SET refused: {why}"));
                None
            }
            SetOutcome::TypeMismatch => Some(format!("[pm] param types mismatch param: {name}")),
            SetOutcome::Unknown => Some(format!("[pm] unknown param: {name}")),
        };
        if let Some(t) = text {
            self.unknown_param(&t);
            return;
        }
        if let Some(i) = params::index_of(kind, &name) {
            let v = self.params.get(i, &self.cfg.px4, &self.cfg.ardupilot);
            self.events.push(format!("PARAM {name} = {v:?}"));
            if let Some(msg) = self
                .params
                .param_value(i, &self.cfg.px4, &self.cfg.ardupilot, false)
            {
                self.out.push(msg);
            }
        }
    }

    /// COMMAND_ACK to (`sys`, `comp`), logged.
    pub fn ack(&mut self, command: MavCmd, result: MavResult, sys: u8, comp: u8) {
        self.out
            .push(command::command_ack(command, result, sys, comp));
        self.events
            .push(format!("COMMAND_ACK {command:?} -> {result:?}"));
    }

    fn command(&mut self, t: f64, c: CommandParams, sys: u8, comp: u8, est: &QuadState) {
        let result = match c.command {
            MavCmd::MAV_CMD_COMPONENT_ARM_DISARM => self.arm_disarm(t, c.p, est),
            MavCmd::MAV_CMD_DO_SET_MODE => {
                let long = mavlink::dialects::common::COMMAND_LONG_DATA {
                    command: c.command,
                    param1: c.p[0],
                    param2: c.p[1],
                    param3: c.p[2],
                    param4: c.p[3],
                    ..Default::default()
                };
                match command::parse_set_mode_command(self.cfg.kind, &long) {
                    Ok(mode) => self.request_mode(t, mode, est),
                    Err(e) => {
                        self.events.push(format!("DO_SET_MODE refused: {e}"));
                        MavResult::MAV_RESULT_DENIED
                    }
                }
            }
            MavCmd::MAV_CMD_NAV_LAND => {
                let land = match self.cfg.kind {
                    AutopilotKind::Px4 => FlightMode::Px4(Px4Mode::AutoLand),
                    AutopilotKind::Ardupilot => FlightMode::Copter(CopterMode::Land),
                };
                self.request_mode(t, land, est)
            }
            _ => MavResult::MAV_RESULT_UNSUPPORTED,
        };
        self.ack(c.command, result, sys, comp);
    }

    fn rejected(&self) -> MavResult {
        // PX4 answers a refused arming or mode change "temporarily rejected", ArduPilot "failed".
        if self.px4() {
            MavResult::MAV_RESULT_TEMPORARILY_REJECTED
        } else {
            MavResult::MAV_RESULT_FAILED
        }
    }

    fn arm_disarm(&mut self, t: f64, p: [f32; 4], est: &QuadState) -> MavResult {
        if p[0] == 1.0 {
            if self.armed {
                return MavResult::MAV_RESULT_ACCEPTED;
            }
            if let Some(reason) = self.arming_refusal(t) {
                self.statustext(MavSeverity::MAV_SEVERITY_CRITICAL, &reason);
                return self.rejected();
            }
            self.armed = true;
            self.armed_at = t;
            self.took_off = false;
            self.failsafe = None;
            self.fc.reset();
            self.set_hold(est);
            let msg = if self.px4() {
                "Armed by external command"
            } else {
                "Arming motors"
            };
            self.statustext(MavSeverity::MAV_SEVERITY_INFO, msg);
            MavResult::MAV_RESULT_ACCEPTED
        } else if p[0] == 0.0 {
            if !self.armed {
                return MavResult::MAV_RESULT_ACCEPTED;
            }
            let force = p[1] == FORCE_DISARM_MAGIC;
            if !force && !self.landed {
                let msg = if self.px4() {
                    "Disarming denied: not landed"
                } else {
                    "Disarm: not landed"
                };
                self.statustext(MavSeverity::MAV_SEVERITY_CRITICAL, msg);
                return self.rejected();
            }
            let msg = if force {
                "Disarmed by external command (forced)"
            } else if self.px4() {
                "Disarmed by external command"
            } else {
                "Disarming motors"
            };
            self.disarm(msg);
            MavResult::MAV_RESULT_ACCEPTED
        } else {
            MavResult::MAV_RESULT_DENIED
        }
    }

    fn arming_refusal(&self, t: f64) -> Option<String> {
        let px4 = self.px4();
        if !self.ekf_aligned(t) {
            // ArduCopter with ARMING_CHECK 0 still waits for its EKF (its SITL, 4 s from boot).
            return Some("Arm: AHRS: EKF3 still initialising".into());
        }
        if self.crashed {
            return Some(if px4 {
                "Arming denied: crash detected, reboot required".into()
            } else {
                "PreArm: Crash detected".into()
            });
        }
        if !self.landed {
            return Some(if px4 {
                "Arming denied: not landed".into()
            } else {
                "Arm: Not landed".into()
            });
        }
        match self.mode {
            FlightMode::Px4(Px4Mode::Offboard) if !self.offboard_available(t) => {
                Some("Arming denied: No offboard signal".into())
            }
            FlightMode::Px4(
                Px4Mode::AutoLand | Px4Mode::AutoRtl | Px4Mode::AutoTakeoff | Px4Mode::Other { .. },
            ) => Some("Arming denied: Mode not suitable for arming".into()),
            FlightMode::Copter(CopterMode::Land | CopterMode::Rtl | CopterMode::Other(_)) => {
                Some("Arm: Mode not armable".into())
            }
            _ => None,
        }
    }

    fn disarm(&mut self, why: &str) {
        self.armed = false;
        self.failsafe = None;
        self.statustext(MavSeverity::MAV_SEVERITY_INFO, why);
    }

    fn supported(&self, mode: FlightMode) -> bool {
        matches!(
            mode,
            FlightMode::Px4(
                Px4Mode::Manual
                    | Px4Mode::Stabilized
                    | Px4Mode::Altctl
                    | Px4Mode::Posctl
                    | Px4Mode::AutoLoiter
                    | Px4Mode::AutoLand
                    | Px4Mode::Offboard
            ) | FlightMode::Copter(
                CopterMode::Stabilize
                    | CopterMode::AltHold
                    | CopterMode::Loiter
                    | CopterMode::PosHold
                    | CopterMode::Brake
                    | CopterMode::Land
                    | CopterMode::Guided
                    | CopterMode::GuidedNoGps
            )
        ) && mode.autopilot() == self.cfg.kind
    }

    fn request_mode(&mut self, t: f64, mode: FlightMode, est: &QuadState) -> MavResult {
        if !self.supported(mode) {
            let msg = if self.px4() {
                format!("Switching to mode '{}' is not supported", mode.name())
            } else {
                "Flight mode change failed".to_string()
            };
            self.statustext(MavSeverity::MAV_SEVERITY_CRITICAL, &msg);
            return self.rejected();
        }
        if mode == FlightMode::Px4(Px4Mode::Offboard) && !self.offboard_available(t) {
            self.statustext(
                MavSeverity::MAV_SEVERITY_CRITICAL,
                "Switching to Offboard denied: No offboard signal",
            );
            return self.rejected();
        }
        if mode != self.mode {
            self.events
                .push(format!("mode {} -> {}", self.mode.name(), mode.name()));
            self.mode = mode;
            self.fc.reset();
            self.set_hold(est);
        }
        self.failsafe = None;
        MavResult::MAV_RESULT_ACCEPTED
    }

    fn set_hold(&mut self, est: &QuadState) {
        self.hold_xy = [est.p.x, est.p.y];
        self.hold_z = est.p.z;
        let (_, _, yaw) = est.q.euler_angles();
        self.hold_yaw = yaw;
    }

    /// The motor command for the next `dt`, from the estimator's view `est` at time `t`.
    /// Runs the offboard-loss failsafe and ArduPilot's guided timeout first.
    pub fn control(&mut self, t: f64, dt: f64, est: &QuadState) -> Command<f64> {
        let idle = Command {
            thrust: 0.0,
            rates: [0.0; 3],
        };
        if !self.armed || self.crashed {
            return idle;
        }
        let age = self.last_setpoint_t.map(|l| t - l).unwrap_or(f64::INFINITY);
        if self.mode.is_offboard() {
            if self.px4() && age > self.cfg.px4.com_of_loss_t_s {
                self.offboard_lost(est);
            } else if !self.px4()
                && age > self.cfg.ardupilot.guid_timeout_s
                && !self.guided_timed_out
            {
                // ArduCopter: no mode change and no message; it levels and holds altitude.
                self.guided_timed_out = true;
                self.fc.reset();
                self.set_hold(est);
                self.events
                    .push("GUIDED timeout: levelling, holding altitude".into());
            }
        }
        if self.mode.is_offboard() {
            if self.guided_timed_out {
                return self.fc.command(
                    est,
                    Horizontal::Level,
                    Vertical::ClimbRate(0.0),
                    self.hold_yaw,
                    dt,
                );
            }
            return match self.target {
                Some(tg) => self.offboard_command(&tg, est, dt),
                None => idle,
            };
        }
        if self.landed && !matches!(self.mode, FlightMode::Px4(Px4Mode::Offboard)) {
            // Armed on the ground in an autopilot mode: spin at idle, do not take off.
            return idle;
        }
        let land_speed = if self.px4() {
            self.cfg.px4.land_speed_mps
        } else {
            self.cfg.ardupilot.land_speed_mps
        };
        let (h, v) = match self.mode {
            FlightMode::Px4(Px4Mode::AutoLand) | FlightMode::Copter(CopterMode::Land) => (
                Horizontal::HoldPosition(self.hold_xy),
                Vertical::ClimbRate(-land_speed),
            ),
            FlightMode::Px4(Px4Mode::Altctl | Px4Mode::Stabilized | Px4Mode::Manual)
            | FlightMode::Copter(CopterMode::AltHold | CopterMode::Stabilize) => {
                (Horizontal::Level, Vertical::HoldAltitude(self.hold_z))
            }
            _ => (
                Horizontal::HoldPosition(self.hold_xy),
                Vertical::HoldAltitude(self.hold_z),
            ),
        };
        self.fc.command(est, h, v, self.hold_yaw, dt)
    }

    fn offboard_command(&mut self, tg: &AttitudeTarget, est: &QuadState, dt: f64) -> Command<f64> {
        let rates = match tg.attitude {
            Some(q_d) => FcControl::attitude_rates(&est.q, &q_d),
            None => tg.rates_flu.map(|r| r.unwrap_or(0.0)),
        };
        let u = tg.throttle.unwrap_or(0.0);
        let thrust = if self.px4() || self.cfg.ardupilot.thrust_is_thrust() {
            self.cfg.thrust_curve.thrust(u)
        } else {
            // ArduCopter without GUID_OPTIONS bit 3: thrust is a climb rate around 0.5.
            let a = &self.cfg.ardupilot;
            let u = u.clamp(0.0, 1.0);
            let vz = if u >= 0.5 {
                (u - 0.5) * 2.0 * a.wpnav_speed_up_mps
            } else {
                (u - 0.5) * 2.0 * a.wpnav_speed_dn_mps
            };
            self.fc.climb_rate_thrust(est, vz, dt)
        };
        Command { thrust, rates }
    }

    fn offboard_lost(&mut self, est: &QuadState) {
        let (mode, text, why) = match self.cfg.px4.offboard_loss_action {
            LossAction::Land => (
                Px4Mode::AutoLand,
                "No offboard signal, failsafe: Land",
                "offboard signal lost: land",
            ),
            LossAction::Hold => (
                Px4Mode::AutoLoiter,
                "No offboard signal, failsafe: Hold",
                "offboard signal lost: hold",
            ),
        };
        self.events.push(format!(
            "failsafe: {why} (mode {} -> {})",
            self.mode.name(),
            mode.name()
        ));
        self.mode = FlightMode::Px4(mode);
        self.fc.reset();
        self.set_hold(est);
        self.failsafe = Some(why);
        self.statustext(MavSeverity::MAV_SEVERITY_CRITICAL, text);
    }

    /// After the physics step ending at `t`: land detector, auto-disarm, crash handling.
    pub fn after_step(&mut self, t: f64, on_ground: bool, events: &[VehicleEvent]) {
        self.boot(t);
        for e in events {
            match e {
                VehicleEvent::Crash {
                    vertical_speed,
                    tilt_deg,
                } => {
                    self.crashed = true;
                    self.events.push(format!(
                        "CRASH: ground contact at {vertical_speed:.2} m/s down, tilt {tilt_deg:.0} deg"
                    ));
                    if self.armed {
                        self.armed = false;
                    }
                    self.statustext(
                        MavSeverity::MAV_SEVERITY_EMERGENCY,
                        "Crash detected, motors stopped",
                    );
                }
                VehicleEvent::Touchdown { vertical_speed } => {
                    self.events
                        .push(format!("touchdown at {vertical_speed:.2} m/s"));
                }
                VehicleEvent::Takeoff => self.events.push("lift-off".into()),
                VehicleEvent::MotorFailed { motor, scale } => self
                    .events
                    .push(format!("fault: motor {motor} maximum thrust x{scale}")),
                VehicleEvent::GustStart { force_n } => self.events.push(format!(
                    "fault: gust [{:.2}, {:.2}, {:.2}] N",
                    force_n[0], force_n[1], force_n[2]
                )),
            }
        }
        if on_ground {
            let since = *self.contact_since.get_or_insert(t);
            if !self.landed && t - since >= self.cfg.land_detect_s - 1e-9 {
                self.landed = true;
                self.landed_since = t;
                if self.px4() {
                    self.statustext(MavSeverity::MAV_SEVERITY_INFO, "Landing detected");
                } else {
                    self.events.push("land complete".into());
                }
            }
        } else {
            self.contact_since = None;
            if self.landed {
                self.landed = false;
                if self.armed {
                    self.took_off = true;
                }
                if self.px4() {
                    self.statustext(MavSeverity::MAV_SEVERITY_INFO, "Takeoff detected");
                }
            }
        }
        if self.armed && self.landed {
            self.auto_disarm(t);
        }
    }

    fn auto_disarm(&mut self, t: f64) {
        let since_landing = t - self.landed_since.max(self.armed_at);
        if self.px4() {
            let p = &self.cfg.px4;
            if self.took_off && p.com_disarm_land_s > 0.0 && since_landing >= p.com_disarm_land_s {
                self.disarm("Disarmed by landing");
            } else if !self.took_off
                && p.com_disarm_prflt_s > 0.0
                && t - self.armed_at >= p.com_disarm_prflt_s
            {
                self.disarm("Disarmed by auto preflight disarming");
            }
        } else {
            let a = &self.cfg.ardupilot;
            if self.is_land_mode() && self.took_off {
                self.disarm("Disarming motors");
            } else if a.disarm_delay_s > 0.0 && since_landing >= a.disarm_delay_s {
                self.disarm("Disarming motors");
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::program::ProgramFile;
    use mavlink::dialects::common::{
        AttitudeTargetTypemask, MavParamType, SET_ATTITUDE_TARGET_DATA,
    };

    /// An autopilot whose boot is over (ArduPilot's EKF ready at t = 0).
    fn autopilot(kind: AutopilotKind) -> Autopilot {
        let mut sitl = ProgramFile::load_default().unwrap().sitl;
        sitl.ardupilot.arming_ready_s = 0.0;
        sitl.ardupilot.ekf_position_s = 0.0;
        booting(kind, sitl)
    }

    fn booting(kind: AutopilotKind, sitl: crate::sitl::SitlConfig) -> Autopilot {
        let p = crate::physics::VehicleParams::paper();
        Autopilot::new(AutopilotConfig {
            kind,
            system_id: 1,
            component_id: 1,
            px4: sitl.px4,
            ardupilot: sitl.ardupilot,
            land_detect_s: 0.5,
            thrust_curve: ThrustCurve::new(p.thrust_max(), 0.0),
            mass: p.mass,
            gravity: p.gravity,
            thrust_max: p.thrust_max(),
            hover_throttle: 0.173,
            param_overrides: Vec::new(),
        })
    }

    fn sp(throttle: f32, mask: AttitudeTargetTypemask) -> SET_ATTITUDE_TARGET_DATA {
        SET_ATTITUDE_TARGET_DATA {
            q: [1.0, 0.0, 0.0, 0.0],
            thrust: throttle,
            target_system: 1,
            target_component: 1,
            type_mask: mask,
            ..Default::default()
        }
    }

    fn rates() -> AttitudeTargetTypemask {
        AttitudeTargetTypemask::ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE
    }

    fn rest() -> QuadState {
        QuadState::at_rest(nalgebra::Vector3::zeros())
    }

    #[test]
    fn proof_of_life_is_one_recent_setpoint() {
        let mut a = autopilot(AutopilotKind::Px4);
        assert!(!a.offboard_available(0.0), "no setpoint yet");
        // One setpoint is enough, at once (no minimum streaming time).
        a.on_setpoint(2.0, &sp(0.0, rates()));
        assert!(a.offboard_available(2.0));
        // Within the last 0.5 s (the stream is faster than 2 Hz), not after.
        assert!(a.offboard_available(2.5));
        assert!(!a.offboard_available(2.51));
        // A COM_OF_LOSS_T shorter than 0.5 s narrows the window.
        a.cfg.px4.com_of_loss_t_s = 0.2;
        assert!(a.offboard_available(2.2));
        assert!(!a.offboard_available(2.21));
        let est = rest();
        a.cfg.px4.com_of_loss_t_s = 1.0;
        a.on_setpoint(3.0, &sp(0.0, rates()));
        a.handle(
            3.0,
            &command::set_mode_command(FlightMode::Px4(Px4Mode::Offboard), 1, 1),
            1,
            191,
            &est,
        );
        assert_eq!(a.mode, FlightMode::Px4(Px4Mode::Offboard));
    }

    #[test]
    fn px4_offboard_heartbeat_sets_only_custom_and_armed() {
        let mut a = autopilot(AutopilotKind::Px4);
        let base = |a: &Autopilot| match a.heartbeat() {
            MavMessage::HEARTBEAT(h) => h.base_mode.bits(),
            _ => unreachable!(),
        };
        // The recording: AUTO.LOITER 29, OFFBOARD 1, OFFBOARD armed 129.
        assert_eq!(base(&a), 29);
        a.mode = FlightMode::Px4(Px4Mode::Offboard);
        assert_eq!(base(&a), 1);
        a.armed = true;
        assert_eq!(base(&a), 129);
        a.mode = FlightMode::Px4(Px4Mode::AutoLand);
        assert_eq!(base(&a), 157);
    }

    fn read(name: &str, index: i16) -> MavMessage {
        MavMessage::PARAM_REQUEST_READ(mavlink::dialects::common::PARAM_REQUEST_READ_DATA {
            param_index: index,
            target_system: 1,
            target_component: 1,
            param_id: params::param_id(name),
        })
    }

    fn values(a: &mut Autopilot) -> Vec<(String, f32, MavParamType, u16, u16)> {
        a.out
            .drain(..)
            .filter_map(|m| match m {
                MavMessage::PARAM_VALUE(v) => Some((
                    params::name_of(&v.param_id),
                    v.param_value,
                    v.param_type,
                    v.param_index,
                    v.param_count,
                )),
                _ => None,
            })
            .collect()
    }

    #[test]
    fn params_by_name_index_and_list() {
        let mut a = autopilot(AutopilotKind::Px4);
        let est = rest();
        a.handle(0.0, &read("COM_OF_LOSS_T", -1), 1, 191, &est);
        let v = values(&mut a);
        assert_eq!(v.len(), 1);
        assert_eq!(v[0].0, "COM_OF_LOSS_T");
        assert_eq!(v[0].1, 1.0);
        assert_eq!(v[0].2, MavParamType::MAV_PARAM_TYPE_REAL32);
        let idx = v[0].3;
        a.handle(0.0, &read("", idx as i16), 1, 191, &est);
        assert_eq!(values(&mut a)[0].0, "COM_OF_LOSS_T", "the same by index");
        a.handle(0.0, &read("COM_OBL_RC_ACT", -1), 1, 191, &est);
        let v = values(&mut a);
        assert_eq!(v[0].2, MavParamType::MAV_PARAM_TYPE_INT32);
        assert_eq!(v[0].1.to_bits(), 4, "Land, bytewise");
        a.handle(0.0, &read("MPC_THR_HOVER", -1), 1, 191, &est);
        assert_eq!(values(&mut a)[0].1, 0.173);
        let list =
            MavMessage::PARAM_REQUEST_LIST(mavlink::dialects::common::PARAM_REQUEST_LIST_DATA {
                target_system: 1,
                target_component: 1,
            });
        a.handle(0.0, &list, 1, 191, &est);
        let v = values(&mut a);
        let n = params::count(AutopilotKind::Px4);
        assert_eq!(v.len(), n);
        for (i, p) in v.iter().enumerate() {
            assert_eq!((p.3 as usize, p.4 as usize), (i, n));
        }
        // What PX4 says for what it does not have: a STATUSTEXT, no PARAM_VALUE.
        a.handle(0.0, &read("NO_SUCH", -1), 1, 191, &est);
        a.handle(0.0, &read("", 99), 1, 191, &est);
        assert!(values(&mut a).is_empty());
        assert!(a
            .events
            .iter()
            .any(|e| e.contains("[pm] unknown param: NO_SUCH")));
        assert!(a
            .events
            .iter()
            .any(|e| e.contains("[pm] unknown param ID: 99")));
        // Another component's request is not ours.
        if let MavMessage::PARAM_REQUEST_READ(mut r) = read("COM_OF_LOSS_T", -1) {
            r.target_component = 154;
            a.handle(0.0, &MavMessage::PARAM_REQUEST_READ(r), 1, 191, &est);
        }
        assert!(values(&mut a).is_empty());
        // ArduPilot has its own names: PX4's get no answer at all (no STATUSTEXT either), its
        // own come as real ArduCopter sends them (the number as a float, its type, index -1).
        let mut ap = autopilot(AutopilotKind::Ardupilot);
        ap.handle(0.0, &read("COM_OF_LOSS_T", -1), 1, 191, &est);
        assert!(ap.out.is_empty());
        ap.handle(0.0, &read("SERIAL1_BAUD", -1), 1, 191, &est);
        ap.handle(0.0, &read("FS_GCS_ENABLE", -1), 1, 191, &est);
        ap.handle(0.0, &read("GUID_OPTIONS", -1), 1, 191, &est);
        let v = values(&mut ap);
        assert_eq!(v.len(), 3);
        assert_eq!(
            (v[0].1, v[0].2, v[0].3),
            (57.0, MavParamType::MAV_PARAM_TYPE_INT32, u16::MAX)
        );
        assert_eq!((v[1].1, v[1].2), (0.0, MavParamType::MAV_PARAM_TYPE_INT8));
        assert_eq!((v[2].1, v[2].2), (8.0, MavParamType::MAV_PARAM_TYPE_INT32));
        assert_eq!(v[2].4 as usize, params::count(AutopilotKind::Ardupilot));
    }

    #[test]
    fn param_set_changes_the_failsafe() {
        let mut a = autopilot(AutopilotKind::Px4);
        let est = rest();
        let set = |name: &str, v: f32, ty: MavParamType| {
            MavMessage::PARAM_SET(mavlink::dialects::common::PARAM_SET_DATA {
                param_value: v,
                target_system: 1,
                target_component: 1,
                param_id: params::param_id(name),
                param_type: ty,
            })
        };
        let real = MavParamType::MAV_PARAM_TYPE_REAL32;
        a.handle(0.0, &set("COM_OF_LOSS_T", 0.3, real), 1, 191, &est);
        let v = values(&mut a);
        assert_eq!((v[0].0.as_str(), v[0].1), ("COM_OF_LOSS_T", 0.3));
        let hold = params::ParamValue::Int(params::COM_OBL_RC_ACT_HOLD).encode(AutopilotKind::Px4);
        let int = MavParamType::MAV_PARAM_TYPE_INT32;
        a.handle(0.0, &set("COM_OBL_RC_ACT", hold, int), 1, 191, &est);
        assert_eq!(values(&mut a)[0].1.to_bits(), 5);
        // A refused write is answered with the value in force.
        a.handle(0.0, &set("COM_OF_LOSS_T", -5.0, real), 1, 191, &est);
        assert_eq!(values(&mut a)[0].1, 0.3);
        a.handle(0.0, &set("COM_OF_LOSS_T", 1.0, int), 1, 191, &est);
        assert!(values(&mut a).is_empty(), "type mismatch: no PARAM_VALUE");
        // Fly it: offboard, armed, then the stream stops; 0.3 s later the Hold failsafe acts.
        a.on_setpoint(1.0, &sp(0.3, rates()));
        a.handle(
            1.0,
            &command::set_mode_command(FlightMode::Px4(Px4Mode::Offboard), 1, 1),
            1,
            191,
            &est,
        );
        a.handle(1.0, &command::arm_disarm(true, false, 1, 1), 1, 191, &est);
        assert!(a.armed);
        a.control(1.25, 0.02, &est);
        assert_eq!(a.mode, FlightMode::Px4(Px4Mode::Offboard));
        a.control(1.35, 0.02, &est);
        assert_eq!(
            a.mode,
            FlightMode::Px4(Px4Mode::AutoLoiter),
            "COM_OBL_RC_ACT 5"
        );
    }

    #[test]
    fn other_systems_setpoints_and_commands_are_ignored() {
        let mut a = autopilot(AutopilotKind::Px4);
        let mut s = sp(0.5, rates());
        s.target_system = 7;
        a.on_setpoint(0.0, &s);
        assert!(a.last_setpoint_t.is_none());
        let m = command::arm_disarm(true, false, 7, 1);
        a.handle(0.0, &m, 1, 191, &rest());
        assert!(a.out.is_empty() && !a.armed);
    }

    #[test]
    fn throttle_ignore_keeps_the_last_thrust() {
        let mut a = autopilot(AutopilotKind::Px4);
        a.on_setpoint(0.0, &sp(0.4, rates()));
        let mut s = sp(f32::NAN, rates());
        s.type_mask |= AttitudeTargetTypemask::ATTITUDE_TARGET_TYPEMASK_THROTTLE_IGNORE;
        s.body_roll_rate = 1.0;
        a.on_setpoint(0.02, &s);
        let t = a.target.unwrap();
        assert_eq!(t.throttle, Some(0.4f32 as f64));
        assert_eq!(t.rates_flu[0], Some(1.0));
    }

    #[test]
    fn ardupilot_boot_refuses_arming_until_its_ekf_aligns_then_gets_a_position() {
        let mut sitl = ProgramFile::load_default().unwrap().sitl;
        sitl.ardupilot.arming_ready_s = 4.0;
        sitl.ardupilot.ekf_position_s = 20.0;
        let mut a = booting(AutopilotKind::Ardupilot, sitl);
        let arm = command::arm_disarm(true, false, 1, 1);
        a.after_step(1.0, true, &[]);
        a.handle(1.0, &arm, 255, 190, &rest());
        assert!(!a.armed);
        assert!(a
            .events
            .iter()
            .any(|e| e.contains("Arm: AHRS: EKF3 still initialising")));
        assert!(matches!(
            a.out.last(),
            Some(MavMessage::COMMAND_ACK(ack)) if ack.result == MavResult::MAV_RESULT_FAILED
        ));
        assert!(!a.ekf_aligned(1.0) && !a.has_position(1.0));
        a.after_step(4.0, true, &[]);
        assert!(a
            .events
            .iter()
            .any(|e| e.contains("tilt alignment complete")));
        assert!(a.ekf_aligned(4.0) && !a.ahrs_healthy(4.0) && !a.has_position(4.0));
        a.after_step(12.0, true, &[]);
        assert!(a.events.iter().any(|e| e.contains("origin set")));
        assert!(a.ahrs_healthy(12.0) && !a.has_position(12.0));
        a.handle(4.0, &arm, 255, 190, &rest());
        assert!(a.armed, "{:?}", a.events);
        a.after_step(20.0, true, &[]);
        assert!(a.has_position(20.0));
        let n = a
            .events
            .iter()
            .filter(|e| e.contains("is using GPS"))
            .count();
        a.after_step(21.0, true, &[]);
        assert_eq!(n, 1, "each boot text once");
        assert_eq!(
            a.events
                .iter()
                .filter(|e| e.contains("is using GPS"))
                .count(),
            1
        );
        // PX4's estimator is there from the start.
        let p = autopilot(AutopilotKind::Px4);
        assert!(p.has_position(0.0) && p.ekf_aligned(0.0));
    }

    #[test]
    #[allow(deprecated)]
    fn set_mode_message_and_arming_in_ardupilot_guided() {
        let mut a = autopilot(AutopilotKind::Ardupilot);
        let m = MavMessage::SET_MODE(mavlink::dialects::common::SET_MODE_DATA {
            custom_mode: 20,
            target_system: 1,
            base_mode: mavlink::dialects::common::MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
        });
        a.handle(0.0, &m, 255, 190, &rest());
        assert_eq!(a.mode, FlightMode::Copter(CopterMode::GuidedNoGps));
        a.handle(
            0.0,
            &command::arm_disarm(true, false, 1, 1),
            255,
            190,
            &rest(),
        );
        assert!(a.armed);
        assert!(matches!(
            a.out.last(),
            Some(MavMessage::COMMAND_ACK(ack)) if ack.result == MavResult::MAV_RESULT_ACCEPTED
        ));
    }

    #[test]
    fn ardupilot_guided_timeout_levels_without_a_mode_change() {
        let mut a = autopilot(AutopilotKind::Ardupilot);
        let est = rest();
        a.handle(
            0.0,
            &command::set_mode_command(FlightMode::Copter(CopterMode::Guided), 1, 1),
            1,
            191,
            &est,
        );
        a.handle(0.0, &command::arm_disarm(true, false, 1, 1), 1, 191, &est);
        let mut s = sp(0.6, rates());
        s.body_roll_rate = 2.0;
        a.on_setpoint(0.0, &s);
        let c = a.control(1.0, 0.02, &est);
        assert_eq!(c.rates[0], 2.0, "setpoint flown");
        let c = a.control(3.1, 0.02, &est);
        assert!(c.rates[0].abs() < 1e-9, "levelled: {c:?}");
        assert_eq!(a.mode, FlightMode::Copter(CopterMode::Guided));
        assert!(a.events.iter().any(|e| e.contains("GUIDED timeout")));
        assert!(a.failsafe.is_none());
    }

    #[test]
    fn px4_offboard_loss_switches_mode_and_announces() {
        let mut a = autopilot(AutopilotKind::Px4);
        let est = rest();
        for k in 0..=60 {
            a.on_setpoint(k as f64 * 0.02, &sp(0.3, rates()));
        }
        a.handle(
            1.2,
            &command::set_mode_command(FlightMode::Px4(Px4Mode::Offboard), 1, 1),
            1,
            191,
            &est,
        );
        a.handle(1.2, &command::arm_disarm(true, false, 1, 1), 1, 191, &est);
        assert!(a.armed && a.mode == FlightMode::Px4(Px4Mode::Offboard));
        a.out.clear();
        a.control(2.1, 0.02, &est);
        assert_eq!(a.mode, FlightMode::Px4(Px4Mode::Offboard), "0.9 s: not yet");
        a.control(2.25, 0.02, &est);
        assert_eq!(a.mode, FlightMode::Px4(Px4Mode::AutoLand));
        assert_eq!(a.system_status(), MavState::MAV_STATE_CRITICAL);
        assert!(a.out.iter().any(|m| matches!(m, MavMessage::STATUSTEXT(_))));
    }
}
