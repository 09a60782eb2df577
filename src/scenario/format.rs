//! The scenario file (`sitl/scenarios/*.toml`): one regression flight as data — the vehicle and
//! where it starts, who flies (the shipped policy, the classical controller or a named policy
//! file), the task, the emulator's faults, faults injected at given times, operator steps, and
//! the pass thresholds. Read through [`crate::config::load`] like every config file
//! (`deny_unknown_fields`, then [`Validate`]); [`load`] then merges its `[program]` overrides
//! into `config/quadpilot.toml` and checks them against [`ProgramFile`], so every error names
//! the scenario file, the dotted key and what is allowed. sitl/README.md documents each key.

use crate::config::{join_key, Checker, ConfigError, Validate};
use crate::link::mavlink::modes::AutopilotKind;
use crate::operator::command::Command;
use crate::program::ProgramFile;
use crate::sitl::ClockMode;
use crate::tasks::TaskKind;
use serde::Deserialize;
use std::path::{Path, PathBuf};

/// Where the shipped multi-task policy lives (issue 5), relative to the project root.
pub const SHIPPED_POLICY: &str = "policies/mtrl.onnx";

/// Keys of `config/quadpilot.toml` the runner sets itself (each run gets its own ports, and the
/// scenario's own keys say the rest); `[program]` may not set them.
const RUNNER_KEYS: &[(&str, &str)] = &[
    ("link.connection", "the runner picks free loopback ports"),
    ("link.autopilot", "set sitl.profile in the scenario"),
    ("link.vicon.listen", "the runner picks free loopback ports"),
    ("sitl.bind", "the runner picks free loopback ports"),
    ("sitl.peers", "the runner relays the link itself"),
    ("sitl.profile", "set sitl.profile in the scenario"),
    ("sitl.clock", "set sitl.clock in the scenario"),
    ("sitl.seed", "set sitl.seed in the scenario"),
    ("sitl.start_xy_m", "set vehicle.start_xy_m in the scenario"),
    (
        "sitl.start_yaw_deg",
        "set vehicle.start_yaw_deg in the scenario",
    ),
    ("sitl.log_path", "the truth log goes to the output folder"),
    ("sitl.faults", "set [sitl.faults] in the scenario"),
    ("sitl.vicon.target", "the runner picks free loopback ports"),
    ("link.signing_key", "set sitl.signed in the scenario"),
    ("sitl.signing_key", "set sitl.signed in the scenario"),
    ("fly.task", "set flight.task in the scenario"),
    (
        "fly.task_duration_s",
        "set flight.duration_s in the scenario",
    ),
    ("fly.racing_laps", "set flight.racing_laps in the scenario"),
    ("fly.controller", "set controller in the scenario"),
    ("fly.policy", "set policy in the scenario"),
    ("fly.trigger", "it follows sitl.clock"),
    ("fly.log_dir", "the flight log goes to the output folder"),
];

/// Who flies the task.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ControllerChoice {
    /// The shipped policy (`policies/mtrl.onnx`) when it exists, else the classical controller.
    #[default]
    Default,
    /// The built-in classical controller.
    Classical,
    /// The policy file named by `policy`.
    Policy,
}

/// `[vehicle]`: the vehicle file both processes load, and where it starts.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct VehicleSection {
    /// Vehicle file (the daemon's and the emulator's, before `[sitl.faults]`).
    pub file: String,
    /// Where the vehicle rests on the ground at the start, world ENU x, y, m.
    pub start_xy_m: [f64; 2],
    /// Its heading, deg (ENU yaw).
    pub start_yaw_deg: f64,
}

impl Default for VehicleSection {
    fn default() -> Self {
        Self {
            file: "config/quadrotor.toml".into(),
            start_xy_m: [0.0, 0.0],
            start_yaw_deg: 0.0,
        }
    }
}

/// `[sitl]`: the emulated flight controller.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SitlSection {
    pub profile: AutopilotKind,
    /// `lockstep` (fast, deterministic; the daemon ticks per state) or `realtime`.
    pub clock: ClockMode,
    pub seed: u64,
    /// Keys of `[sitl.faults]` of config/quadpilot.toml (the rest keep their values there).
    pub faults: toml::Table,
    /// The link is MAVLink 2 signed: the runner makes a key for the run and sets it up on both
    /// ends (`[link] signing_key`, `[sitl] signing_key`).
    pub signed: bool,
}

impl Default for SitlSection {
    fn default() -> Self {
        Self {
            profile: AutopilotKind::Px4,
            clock: ClockMode::Lockstep,
            seed: 1,
            faults: toml::Table::new(),
            signed: false,
        }
    }
}

/// `[flight]`: what the daemon flies after takeoff.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FlightSection {
    /// The first task (the operator's `task` steps switch it).
    pub task: TaskKind,
    /// The task runs this long, then the daemon lands, s (0 = until the laps or the operator).
    pub duration_s: f64,
    /// Racing: land after this many laps (0 = by `duration_s` only).
    #[serde(default)]
    pub racing_laps: u32,
    /// Racing track file (default: the one config/tasks.toml names).
    #[serde(default)]
    pub track: Option<String>,
}

/// A fault the runner injects at a time.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FaultKind {
    /// The link drops the autopilot's state messages (ODOMETRY, LOCAL_POSITION_NED, ATTITUDE*,
    /// HIGHRES_IMU) on their way to the daemon; heartbeats and the rest pass.
    DropState,
    /// The link drops everything, both ways.
    CutLink,
    /// The link passes everything again.
    RestoreLink,
    /// SIGKILL the daemon (no landing of its own: the autopilot's failsafe must act).
    KillDaemon,
    /// The next position sample reaches the daemon 1 km off (a glitching estimator).
    GlitchState,
    /// The autopilot's first HEARTBEAT (disarmed, on the ground) reaches the daemon again from
    /// the autopilot's address, bytes unchanged: a replay.
    Replay,
    /// A disarmed HEARTBEAT and a position 1 km off in the autopilot's name, from its address,
    /// once unsigned and once signed with another key.
    Forge,
    /// Another system (id 42) from the autopilot's address, and the autopilot's ids from
    /// another port: a disarmed HEARTBEAT, 5 armed POSCTL ones, a position 1 km off and an
    /// IN_PROGRESS COMMAND_ACK each.
    Spoof,
    /// A ground station on another port floods the daemon for 1 s: HEARTBEATs and commands
    /// addressed to it, about 5000 frames a second.
    GcsFlood,
    /// Eight operator-socket clients connect and send nothing for the rest of the flight.
    IdleClients,
}

impl FaultKind {
    pub fn name(self) -> &'static str {
        match self {
            FaultKind::DropState => "drop_state",
            FaultKind::CutLink => "cut_link",
            FaultKind::RestoreLink => "restore_link",
            FaultKind::KillDaemon => "kill_daemon",
            FaultKind::GlitchState => "glitch_state",
            FaultKind::Replay => "replay",
            FaultKind::Forge => "forge",
            FaultKind::Spoof => "spoof",
            FaultKind::GcsFlood => "gcs_flood",
            FaultKind::IdleClients => "idle_clients",
        }
    }
}

/// `[[inject]]`: a fault at a simulated time.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Injection {
    /// Seconds of the emulator's clock (it starts with the daemon's first setpoint).
    pub at_s: f64,
    pub fault: FaultKind,
}

/// The operator's commands, as `quadpilot ctl` names them.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum OperatorVerb {
    Task,
    /// Racing from gate `gate`.
    Race,
    Vel,
    Height,
    Hover,
    Land,
    Kill,
    Resume,
}

/// `[[operator]]`: one operator command at a simulated time, sent through the daemon's
/// operator socket.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OperatorStep {
    pub at_s: f64,
    pub command: OperatorVerb,
    /// With `command = "task"`.
    #[serde(default)]
    pub task: Option<TaskKind>,
    /// With `command = "vel"`: world ENU, m/s.
    #[serde(default)]
    pub velocity_mps: Option<[f64; 3]>,
    /// With `command = "height"`: world ENU z, m.
    #[serde(default)]
    pub height_m: Option<f64>,
    /// With `command = "race"`: the first gate, 1-based as `quadpilot ctl race` counts.
    #[serde(default)]
    pub gate: Option<u16>,
}

impl OperatorStep {
    /// The daemon's command for this step (validated: the argument is present).
    pub fn command(&self) -> Option<Command> {
        Some(match self.command {
            OperatorVerb::Task => Command::Task(self.task?),
            OperatorVerb::Race => Command::RaceFrom(self.gate?.checked_sub(1)?),
            OperatorVerb::Vel => Command::Velocity(self.velocity_mps?),
            OperatorVerb::Height => Command::Height(self.height_m?),
            OperatorVerb::Hover => Command::Hover,
            OperatorVerb::Land => Command::Land,
            OperatorVerb::Kill => Command::Kill,
            OperatorVerb::Resume => Command::Resume,
        })
    }
}

/// How the daemon's run ends.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Outcome {
    /// Exit 0: the flight landed and disarmed as planned.
    Clean,
    /// Non-zero exit after arming: a failsafe ended the flight.
    Failsafe,
    /// Non-zero exit without the vehicle ever arming (bad policy file, wrong stack...).
    Refused,
    /// The scenario SIGKILLed the daemon.
    Killed,
    /// The run hit `timeout_s` (never expected; always a failure).
    #[serde(skip)]
    TimedOut,
}

impl Outcome {
    pub fn name(self) -> &'static str {
        match self {
            Outcome::Clean => "clean",
            Outcome::Failsafe => "failsafe",
            Outcome::Refused => "refused",
            Outcome::Killed => "killed",
            Outcome::TimedOut => "timed out",
        }
    }
}

/// `[expect]`: how the run must end.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Expect {
    pub outcome: Outcome,
    /// Text the daemon's output must contain (its exit message names a failsafe's reason).
    #[serde(default)]
    pub reason: Option<String>,
    /// Each must appear in one of the flight log's events.
    #[serde(default)]
    pub events: Vec<String>,
}

/// A numeric threshold: `{ min = .., max = .. }`, either or both.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Bound {
    #[serde(default)]
    pub min: Option<f64>,
    #[serde(default)]
    pub max: Option<f64>,
}

/// Declares [`Thresholds`] (one optional field per metric, in this order), the metric names,
/// and what each measures, from one list.
macro_rules! metrics {
    (numbers { $($n:ident : $nd:literal,)* } flags { $($b:ident : $bd:literal,)* }) => {
        /// `[thresholds]`: pass bounds on the measured figures (see [`METRICS`]).
        #[derive(Debug, Clone, Default, PartialEq, Deserialize)]
        #[serde(deny_unknown_fields)]
        pub struct Thresholds {
            $(#[doc = $nd] #[serde(default)] pub $n: Option<Bound>,)*
            $(#[doc = $bd] #[serde(default)] pub $b: Option<bool>,)*
        }

        /// Every metric a threshold can name, with what it measures.
        pub const METRICS: &[(&str, &str)] = &[
            $((stringify!($n), $nd),)*
            $((stringify!($b), $bd),)*
        ];

        impl Thresholds {
            /// The thresholds set, in declaration order.
            pub fn set(&self) -> Vec<(&'static str, Threshold)> {
                let mut v = Vec::new();
                $(if let Some(b) = self.$n { v.push((stringify!($n), Threshold::Number(b))); })*
                $(if let Some(b) = self.$b { v.push((stringify!($b), Threshold::Flag(b))); })*
                v
            }
        }
    };
}

metrics! {
    numbers {
        laps: "Racing: completed laps (the daemon's figures).",
        gate_passes: "Racing: gates passed.",
        gate_frame_hits: "Racing: gate frames hit.",
        mean_gate_error_m: "Racing: mean distance from the gate centre at a pass, m.",
        lap_time_s: "Racing: the first lap's time, s.",
        initial_speed_mps: "Stabilize: speed when the task took over, m/s.",
        t_half_s: "Stabilize: time to half that speed, s.",
        t_full_s: "Stabilize: time to below 0.5 m/s, s.",
        velocity_error_mps: "Track: mean |v - v_d| over the task, m/s.",
        task_time_s: "Flight log: time the task phase lasted, s.",
        takeoff_time_s: "Flight log: time from arming to the takeoff settled at its target (the takeoff phase), s.",
        hover_height_error_max_m: "Flight log: largest |z - z_d| in the task phase, m (z_d = takeoff point + [fly] stabilize_height_m).",
        hover_height_error_mean_m: "Flight log: mean |z - z_d| in the task phase, m.",
        hover_drift_max_m: "Flight log: largest horizontal distance from where the task began, m.",
        stabilize_height_error_end_m: "Flight log: mean |z - z_d| over the last second of the last stretch the stabilize task flew, m (z_d as the controller was given it).",
        track_speed_end_mps: "Flight log: mean speed over the last second of the last stretch the track task flew, m/s.",
        track_velocity_error_end_mps: "Flight log: mean |v - v_d| over the last second of the last stretch the track task flew, m/s (v_d as the controller was given it).",
        hold_drift_max_m: "Flight log: largest horizontal distance from where the classical controller began holding position (authority hover: an operator hover or a failsafe), m.",
        hold_speed_end_mps: "Flight log: mean speed over the last second of that hold, m/s.",
        hold_height_error_max_m: "Flight log: largest height change from where that hold began, m.",
        hold_time_s: "Flight log: how long that hold lasted, s.",
        max_height_m: "Truth: highest z, m.",
        max_speed_mps: "Truth: highest speed, m/s.",
        max_tilt_deg: "Truth: largest tilt, deg.",
        max_distance_m: "Truth: largest horizontal distance from the start, m.",
        touchdown_speed_mps: "Truth: fastest descent at a ground contact after flying, m/s.",
        touchdown_horizontal_speed_mps: "Truth: fastest horizontal speed at a ground contact after flying, m/s.",
        airborne_s: "Truth: time off the ground, s.",
    }
    flags {
        crashed: "Truth: the emulator detected a crash.",
        landed_disarmed: "Truth: the run ends on the ground, disarmed.",
        armed_ever: "Truth: the vehicle armed at some point.",
    }
}

/// One threshold's kind.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Threshold {
    Number(Bound),
    Flag(bool),
}

/// A scenario file as written.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ScenarioFile {
    /// One line: what the flight proves.
    pub description: String,
    /// Wall-clock limit of the run, s.
    #[serde(default = "default_timeout_s")]
    pub timeout_s: f64,
    #[serde(default)]
    pub controller: ControllerChoice,
    /// Policy file, with `controller = "policy"`.
    #[serde(default)]
    pub policy: Option<String>,
    #[serde(default)]
    pub vehicle: VehicleSection,
    #[serde(default)]
    pub sitl: SitlSection,
    pub flight: FlightSection,
    #[serde(default)]
    pub inject: Vec<Injection>,
    #[serde(default)]
    pub operator: Vec<OperatorStep>,
    /// Overrides of config/quadpilot.toml, as its tables (`[program.safety]` ...).
    #[serde(default)]
    pub program: toml::Table,
    pub expect: Expect,
    #[serde(default)]
    pub thresholds: Thresholds,
}

fn default_timeout_s() -> f64 {
    120.0
}

impl Validate for ScenarioFile {
    fn validate(&self, c: &mut Checker, prefix: &str) {
        self.validate_top(c, prefix);
        self.validate_vehicle(c, prefix);
        self.validate_flight(c, prefix);
        for (i, inj) in self.inject.iter().enumerate() {
            c.range(
                &format!("{}[{i}]", join_key(prefix, "inject")),
                "at_s",
                inj.at_s,
                0.0,
                3600.0,
            );
        }
        for (i, o) in self.operator.iter().enumerate() {
            validate_operator_step(o, c, &format!("{}[{i}]", join_key(prefix, "operator")));
        }
        self.validate_expect(c, prefix);
        self.validate_thresholds(c, prefix);
    }
}

impl ScenarioFile {
    /// `description`, `timeout_s` and who flies (`controller`, `policy`).
    fn validate_top(&self, c: &mut Checker, prefix: &str) {
        if self.description.trim().is_empty() {
            c.fail(prefix, "description", "must say what the flight proves");
        }
        c.range(prefix, "timeout_s", self.timeout_s, 1.0, 3600.0);
        match (self.controller, &self.policy) {
            (ControllerChoice::Policy, None) => c.fail(
                prefix,
                "policy",
                "controller = \"policy\" needs policy = \"FILE.onnx\"",
            ),
            (ControllerChoice::Policy, Some(_)) | (_, None) => {}
            (other, Some(_)) => c.fail(
                prefix,
                "policy",
                format!(
                    "only with controller = \"policy\" (controller is {other:?}); allowed \
                     controllers: default, classical, policy"
                ),
            ),
        }
    }

    /// `[vehicle]`.
    fn validate_vehicle(&self, c: &mut Checker, prefix: &str) {
        let v = join_key(prefix, "vehicle");
        if self.vehicle.file.trim().is_empty() {
            c.fail(&v, "file", "must name a vehicle file");
        }
        c.range_all(&v, "start_xy_m", &self.vehicle.start_xy_m, -1e4, 1e4);
        c.range(
            &v,
            "start_yaw_deg",
            self.vehicle.start_yaw_deg,
            -360.0,
            360.0,
        );
    }

    /// `[flight]`: its length, laps, and that something ends it.
    fn validate_flight(&self, c: &mut Checker, prefix: &str) {
        let f = join_key(prefix, "flight");
        c.range(&f, "duration_s", self.flight.duration_s, 0.0, 3600.0);
        c.range_u(&f, "racing_laps", self.flight.racing_laps as u64, 0, 100);
        if self.flight.duration_s == 0.0
            && self.flight.racing_laps == 0
            && !self
                .operator
                .iter()
                .any(|o| matches!(o.command, OperatorVerb::Land | OperatorVerb::Kill))
            && !self.inject.iter().any(|i| i.fault == FaultKind::KillDaemon)
        {
            c.fail(
                &f,
                "duration_s",
                "0 flies until told, but nothing ends the flight: set duration_s, racing_laps, \
                 an operator land, or a kill_daemon injection",
            );
        }
        if self.flight.racing_laps > 0 && self.flight.task != TaskKind::Racing {
            let switches = self
                .operator
                .iter()
                .any(|o| o.task == Some(TaskKind::Racing) || o.command == OperatorVerb::Race);
            if !switches {
                c.fail(&f, "racing_laps", "only counts with the racing task");
            }
        }
    }

    /// `[expect]`.
    fn validate_expect(&self, c: &mut Checker, prefix: &str) {
        let e = join_key(prefix, "expect");
        if self.expect.outcome == Outcome::Killed
            && !self.inject.iter().any(|i| i.fault == FaultKind::KillDaemon)
        {
            c.fail(
                &e,
                "outcome",
                "\"killed\" needs a kill_daemon injection; allowed: clean, failsafe, refused, killed",
            );
        }
        if self.expect.reason.as_deref().is_some_and(|r| r.is_empty()) {
            c.fail(&e, "reason", "must not be empty (leave it out instead)");
        }
    }

    /// `[thresholds]`: each set bound a number range.
    fn validate_thresholds(&self, c: &mut Checker, prefix: &str) {
        let t = join_key(prefix, "thresholds");
        for (name, th) in self.thresholds.set() {
            if let Threshold::Number(b) = th {
                match (b.min, b.max) {
                    (None, None) => c.fail(&t, name, "needs min, max or both"),
                    (Some(lo), Some(hi)) if lo > hi => {
                        c.fail(&t, name, format!("min {lo} is above max {hi}"))
                    }
                    _ => {}
                }
                for (k, x) in [("min", b.min), ("max", b.max)] {
                    if let Some(x) = x {
                        c.range(&join_key(&t, name), k, x, -1e9, 1e9);
                    }
                }
            }
        }
    }
}

/// One `[[operator]]` step at `p`: its time, the one field its command needs, the values' ranges.
fn validate_operator_step(o: &OperatorStep, c: &mut Checker, p: &str) {
    c.range(p, "at_s", o.at_s, 0.0, 3600.0);
    let (needs, has): (Option<&str>, [(&str, bool); 4]) = (
        match o.command {
            OperatorVerb::Task => Some("task"),
            OperatorVerb::Race => Some("gate"),
            OperatorVerb::Vel => Some("velocity_mps"),
            OperatorVerb::Height => Some("height_m"),
            _ => None,
        },
        [
            ("task", o.task.is_some()),
            ("velocity_mps", o.velocity_mps.is_some()),
            ("height_m", o.height_m.is_some()),
            ("gate", o.gate.is_some()),
        ],
    );
    for (key, present) in has {
        if Some(key) == needs && !present {
            c.fail(p, key, format!("command {:?} needs {key}", o.command));
        }
        if Some(key) != needs && present {
            c.fail(
                p,
                key,
                format!(
                    "not used by command {:?} (task goes with \"task\", velocity_mps \
                     with \"vel\", height_m with \"height\", gate with \"race\")",
                    o.command
                ),
            );
        }
    }
    if let Some(v) = o.velocity_mps {
        c.range_all(p, "velocity_mps", &v, -20.0, 20.0);
    }
    if let Some(h) = o.height_m {
        c.range(p, "height_m", h, 0.3, 50.0);
    }
    if let Some(g) = o.gate {
        // The track's own gate count is the daemon's to check (its answer says it).
        c.range_u(p, "gate", u64::from(g), 1, 1000);
    }
}

/// Who flies, after the `default` choice is decided.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum ResolvedController {
    Classical,
    Policy(PathBuf),
}

impl ResolvedController {
    pub fn describe(&self) -> String {
        match self {
            ResolvedController::Classical => "the classical controller".into(),
            ResolvedController::Policy(p) => format!("policy {}", p.display()),
        }
    }
}

/// A loaded scenario: its file, the program file with its overrides (before the runner's own
/// settings), and resolved paths.
#[derive(Debug, Clone)]
pub struct Scenario {
    /// The file's stem, e.g. `hover`.
    pub name: String,
    pub path: PathBuf,
    pub file: ScenarioFile,
    pub program: ProgramFile,
    pub vehicle_path: PathBuf,
    pub track_path: Option<PathBuf>,
    pub controller: ResolvedController,
}

/// The directory holding `config/` (the working directory, or the crate root in tests):
/// relative paths in a scenario start here.
pub fn project_root() -> PathBuf {
    let c = crate::config::default_config_dir();
    let root = match c.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
        _ => PathBuf::from("."),
    };
    std::path::absolute(&root).unwrap_or(root)
}

fn resolve_path(p: &str) -> PathBuf {
    let p = PathBuf::from(p);
    if p.is_absolute() {
        p
    } else {
        project_root().join(p)
    }
}

/// Read, check and resolve a scenario file.
pub fn load(path: &Path) -> Result<Scenario, ConfigError> {
    let file: ScenarioFile = crate::config::load(path)?;
    resolve(path, file)
}

/// Parse scenario text (`path` names it in errors; relative paths resolve as in [`load`]).
pub fn parse(path: &Path, text: &str) -> Result<Scenario, ConfigError> {
    let file: ScenarioFile = crate::config::parse(path, text)?;
    resolve(path, file)
}

fn err(path: &Path, key: &str, message: impl Into<String>) -> ConfigError {
    ConfigError {
        file: path.to_path_buf(),
        key: key.to_string(),
        message: message.into(),
    }
}

fn resolve(path: &Path, file: ScenarioFile) -> Result<Scenario, ConfigError> {
    let name = path
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_else(|| "scenario".into());
    let must_exist = |key: &str, p: &str| -> Result<PathBuf, ConfigError> {
        let r = resolve_path(p);
        if r.is_file() {
            Ok(r)
        } else {
            Err(err(
                path,
                key,
                format!(
                    "{} does not exist (relative paths start at the project root {})",
                    r.display(),
                    project_root().display()
                ),
            ))
        }
    };
    let vehicle_path = must_exist("vehicle.file", &file.vehicle.file)?;
    crate::physics::QuadrotorFile::load(&vehicle_path)?;
    let track_path = match &file.flight.track {
        Some(t) => {
            let p = must_exist("flight.track", t)?;
            let tasks: crate::tasks::config::TasksFile =
                crate::config::load(&crate::config::default_config_dir().join("tasks.toml"))?;
            crate::tasks::TasksConfig::with_track(tasks, &p)?;
            Some(p)
        }
        None => None,
    };
    let controller = match file.controller {
        ControllerChoice::Classical => ResolvedController::Classical,
        ControllerChoice::Policy => {
            let p = file.policy.as_deref().unwrap_or_default();
            ResolvedController::Policy(must_exist("policy", p)?)
        }
        ControllerChoice::Default => {
            let p = resolve_path(SHIPPED_POLICY);
            if p.is_file() {
                ResolvedController::Policy(p)
            } else {
                ResolvedController::Classical
            }
        }
    };
    let program = merge_program(path, &file)?;
    Ok(Scenario {
        name,
        path: path.to_path_buf(),
        file,
        program,
        vehicle_path,
        track_path,
        controller,
    })
}

/// `config/quadpilot.toml` with the scenario's `[program]` and `[sitl.faults]` applied, checked
/// as a program file.
fn merge_program(path: &Path, file: &ScenarioFile) -> Result<ProgramFile, ConfigError> {
    let base_path = crate::config::default_config_dir().join("quadpilot.toml");
    let text = std::fs::read_to_string(&base_path)
        .map_err(|e| err(&base_path, "", format!("cannot read file: {e}")))?;
    let mut base: toml::Table = toml::from_str(&text)
        .map_err(|e| err(&base_path, "", format!("not TOML: {}", e.message())))?;
    overlay(path, "program", &mut base, &file.program)?;
    let merged = toml::to_string(&base)
        .map_err(|e| err(path, "program", format!("cannot serialise: {e}")))?;
    let mut program: ProgramFile = crate::config::parse(path, &merged).map_err(|mut e| {
        e.key = join_key("program", &e.key);
        // A line number would point into the merged text, not this file.
        if let Some(i) = e.message.rfind(" (line ") {
            e.message.truncate(i);
        }
        e
    })?;
    for (k, v) in &file.sitl.faults {
        program
            .sitl
            .apply_fault_override(&format!("{k}={v}"))
            .map_err(|m| err(path, &format!("sitl.faults.{k}"), m.replace("--fault ", "")))?;
    }
    let mut c = Checker::new();
    program.sitl.validate(&mut c, "sitl");
    c.into_result(path)?;
    Ok(program)
}

/// Lay `over` onto `base` key by key; a key `base` lacks is named with the keys it has.
fn overlay(
    path: &Path,
    prefix: &str,
    base: &mut toml::Table,
    over: &toml::Table,
) -> Result<(), ConfigError> {
    for (k, v) in over {
        let key = join_key(prefix, k);
        let inner = key.strip_prefix("program.").unwrap_or(&key);
        if let Some((_, why)) = RUNNER_KEYS.iter().find(|(r, _)| *r == inner) {
            return Err(err(
                path,
                &key,
                format!("set by the scenario runner: {why}"),
            ));
        }
        match (base.get_mut(k), v) {
            (Some(toml::Value::Table(b)), toml::Value::Table(o)) => overlay(path, &key, b, o)?,
            (Some(slot), v) => *slot = v.clone(),
            (None, _) => {
                let allowed: Vec<&str> = base.keys().map(String::as_str).collect();
                return Err(err(
                    path,
                    &key,
                    format!(
                        "no such key in config/quadpilot.toml; allowed here: {}",
                        allowed.join(", ")
                    ),
                ));
            }
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    const BASE: &str = r#"
description = "a test"
[flight]
task = "stabilize"
duration_s = 5.0
[expect]
outcome = "clean"
"#;

    fn err(extra: &str) -> ConfigError {
        parse(
            Path::new("sitl/scenarios/x.toml"),
            &format!("{BASE}{extra}"),
        )
        .unwrap_err()
    }

    /// `extra` placed before the first table (top-level keys).
    fn err_top(extra: &str) -> ConfigError {
        parse(
            Path::new("sitl/scenarios/x.toml"),
            &format!("{extra}\n{BASE}"),
        )
        .unwrap_err()
    }

    #[test]
    fn every_shipped_scenario_loads() {
        let dir = project_root().join("sitl/scenarios");
        let mut n = 0;
        for e in std::fs::read_dir(&dir).unwrap() {
            let p = e.unwrap().path();
            if p.extension().is_some_and(|x| x == "toml") {
                load(&p).unwrap_or_else(|e| panic!("{e}"));
                n += 1;
            }
        }
        assert!(n >= 13, "{n} scenarios in {}", dir.display());
    }

    #[test]
    fn a_minimal_scenario_takes_the_defaults() {
        let s = parse(Path::new("x.toml"), BASE).unwrap();
        assert_eq!(s.file.sitl.clock, ClockMode::Lockstep);
        assert_eq!(s.file.controller, ControllerChoice::Default);
        assert_eq!(s.name, "x");
        let shipped = project_root().join(SHIPPED_POLICY);
        match &s.controller {
            ResolvedController::Policy(p) => assert_eq!(p, &shipped),
            ResolvedController::Classical => assert!(!shipped.exists()),
        }
        assert_eq!(s.program, ProgramFile::load_default().unwrap());
    }

    #[test]
    fn errors_name_the_file_the_key_and_what_is_allowed() {
        let e = err_top("bogus = 1");
        assert_eq!(e.key, "bogus");
        assert!(e.to_string().contains("sitl/scenarios/x.toml"), "{e}");
        assert!(e.message.contains("expected"), "{e}");
        let e = err_top("controller = \"neural\"");
        assert_eq!(e.key, "controller");
        for a in ["default", "classical", "policy"] {
            assert!(e.message.contains(a), "{e}");
        }
        let e = err("[thresholds]\nlapz = { min = 3 }\n");
        assert_eq!(e.key, "thresholds.lapz");
        assert!(e.message.contains("laps"), "{e}");
        let e = err("[thresholds]\nlaps = {}\n");
        assert_eq!(e.key, "thresholds.laps");
        assert!(e.message.contains("min, max"), "{e}");
        let e = err("[sitl]\nclock = \"fast\"\n");
        assert!(
            e.message.contains("lockstep") && e.message.contains("realtime"),
            "{e}"
        );
        let e = err("[[inject]]\nat_s = 3.0\nfault = \"explode\"\n");
        assert!(e.message.contains("kill_daemon"), "{e}");
        let e = err("[[operator]]\nat_s = 3.0\ncommand = \"task\"\n");
        assert_eq!(e.key, "operator[0].task");
        let e = err("[[operator]]\nat_s = 3.0\ncommand = \"hover\"\nheight_m = 2.0\n");
        assert_eq!(e.key, "operator[0].height_m");
        let e = err("[[operator]]\nat_s = 3.0\ncommand = \"race\"\n");
        assert_eq!(e.key, "operator[0].gate");
        let e = err("[[operator]]\nat_s = 3.0\ncommand = \"race\"\ngate = 0\n");
        assert_eq!(e.key, "operator[0].gate");
        let e = err_top("policy = \"p.onnx\"");
        assert_eq!(e.key, "policy");
        let e = err_top("controller = \"policy\"");
        assert_eq!(e.key, "policy");
        let e = err_top("controller = \"policy\"\npolicy = \"no/such/file.onnx\"");
        assert_eq!(e.key, "policy");
        assert!(e.message.contains("does not exist"), "{e}");
        let e = err("[vehicle]\nfile = \"no/such/vehicle.toml\"\n");
        assert_eq!(e.key, "vehicle.file");
        let e = parse(
            Path::new("x.toml"),
            &BASE.replace("outcome = \"clean\"", "outcome = \"killed\""),
        )
        .unwrap_err();
        assert_eq!(e.key, "expect.outcome");
        let e = parse(
            Path::new("x.toml"),
            &BASE.replace("duration_s = 5.0", "duration_s = 0.0"),
        )
        .unwrap_err();
        assert_eq!(e.key, "flight.duration_s");
    }

    #[test]
    fn program_overrides_are_checked_as_the_program_file() {
        let s = parse(
            Path::new("x.toml"),
            &format!("{BASE}[program.safety]\ntilt_max_deg = 30.0\n"),
        )
        .unwrap();
        assert_eq!(s.program.safety.tilt_max_deg, 30.0);
        let e = err("[program.safety]\ntilt_max_deg = 500.0\n");
        assert_eq!(e.key, "program.safety.tilt_max_deg");
        assert!(e.message.contains("allowed"), "{e}");
        assert!(!e.message.contains("(line"), "{e}");
        let e = err("[program.safety]\ntilt_limit = 30.0\n");
        assert_eq!(e.key, "program.safety.tilt_limit");
        assert!(e.message.contains("tilt_max_deg"), "{e}");
        let e = err("[program.bogus]\nx = 1\n");
        assert_eq!(e.key, "program.bogus");
        let e = err("[program.fly]\ntrigger = \"clock\"\n");
        assert_eq!(e.key, "program.fly.trigger");
        assert!(e.message.contains("runner"), "{e}");
        let e = err("[program.safety]\ntilt_max_deg = \"steep\"\n");
        assert_eq!(e.key, "program.safety.tilt_max_deg");
    }

    #[test]
    fn emulator_faults_are_checked_with_their_allowed_keys_and_ranges() {
        let s = parse(
            Path::new("x.toml"),
            &format!("{BASE}[sitl.faults]\nmass_scale = 1.2\nloss_uplink = 0.1\n"),
        )
        .unwrap();
        assert_eq!(s.program.sitl.faults.mass_scale, 1.2);
        assert_eq!(s.program.sitl.faults.loss_uplink, 0.1);
        let e = err("[sitl.faults]\nloss_sideways = 0.1\n");
        assert_eq!(e.key, "sitl.faults.loss_sideways");
        assert!(
            e.message.contains("allowed") && e.message.contains("loss_uplink"),
            "{e}"
        );
        let e = err("[sitl.faults]\nloss_uplink = 2.0\n");
        assert_eq!(e.key, "sitl.faults.loss_uplink");
        assert!(e.message.contains("0 ..= 1"), "{e}");
    }
}
