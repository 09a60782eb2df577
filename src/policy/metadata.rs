//! What a policy file says about itself: the `metadata_props` of the ONNX model, as one struct.
//!
//! The graph alone cannot tell a daemon whether it was trained for this build's observation
//! layout, this vehicle and this control rate; flying a policy trained for something else is a
//! crash. So the exporter writes every assumption the training made into string key/value pairs
//! and the loader compares them with the code and the vehicle config before anything flies.
//!
//! # Keys (format version 1)
//!
//! Every value is a UTF-8 string. Numbers are written with Rust's shortest round-trip formatting
//! (`34`, `0.0025`), lists of numbers comma separated (`6,6,2`), booleans `true`/`false`,
//! layouts as `name:width` pairs, comma separated, in order (`p:3,R~:6,v:3,omega_B:3,a_prev:4`).
//! Keys from `config/quadrotor.toml` are that file's dotted key with a `quadpilot.` prefix.
//!
//! | key | value |
//! |---|---|
//! | `quadpilot.format_version` | `1` ([`FORMAT_VERSION`]) |
//! | `quadpilot.input.name` | `obs`: the graph's only input, float `[batch, width]` |
//! | `quadpilot.input.width` | `46` |
//! | `quadpilot.input.layout` | `shared:19,task:24,onehot:3`: task obs zero padded to 24 |
//! | `quadpilot.input.normalization` | `in-graph`: feed raw observations, the graph normalises |
//! | `quadpilot.output.name` | `action`: the graph's only output, float `[batch, width]` |
//! | `quadpilot.output.width` | `4` |
//! | `quadpilot.output.layout` | `thrust:1,rate_x:1,rate_y:1,rate_z:1` (body FLU) |
//! | `quadpilot.obs.shared` | `p:3,R~:6,v:3,omega_B:3,a_prev:4` |
//! | `quadpilot.tasks` | `racing,stabilize,track`: the tasks in one-hot order |
//! | `quadpilot.obs.task.<task>` | one per listed task, e.g. racing `dp1:12,dp2:12` |
//! | `quadpilot.action.mapping` | `ctbr-v1` ([`ACTION_MAPPING`]): see below |
//! | `quadpilot.action.thrust_max_n` | maximum collective thrust, N (4 x motor maximum) |
//! | `quadpilot.action.body_rate_max_radps` | body-rate limits x,y,z, rad/s |
//! | `quadpilot.action.control_rate_hz` | the rate the policy was trained at, Hz |
//! | `quadpilot.vehicle.name` | label only, never checked |
//! | `quadpilot.vehicle.mass_kg` | checked |
//! | `quadpilot.vehicle.inertia_kg_m2` | diagonal, three values, checked |
//! | `quadpilot.vehicle.arm_length_m` | checked |
//! | `quadpilot.vehicle.motor_thrust_max_n` | per motor, checked |
//! | `quadpilot.vehicle.motor_time_constant_s` | checked |
//! | `quadpilot.vehicle.yaw_torque_per_thrust_m` | checked |
//! | `quadpilot.vehicle.gravity_mps2` | checked |
//! | `quadpilot.vehicle.drag_coefficients_n_per_mps` | three values, checked |
//! | `quadpilot.model.motor_lag`, `.drag`, `.rate_controller`, `.substep_s` | the simulator's switches during training (recorded, not checked) |
//! | `quadpilot.rate_controller.kp_per_s`, `.ki_per_s2`, `.integral_limit_rad` | the simulated rate loop during training (recorded, not checked) |
//! | `quadpilot.provenance.architecture` | `mtrl`, `actor`, `separate` or `single` |
//! | `quadpilot.provenance.samples` | environment samples trained on |
//! | `quadpilot.provenance.seed` | training seed |
//! | `quadpilot.provenance.code_revision` | the quadpilot build that trained it |
//! | `quadpilot.provenance.command_line` | the command that trained it |
//! | `quadpilot.provenance.created_utc` | RFC 3339 time of export |
//! | `quadpilot.provenance.training` | optional: the PPO settings and `[[schedule]]` the run trained with (JSON) |
//!
//! Action mapping `ctbr-v1` (= [`crate::physics::ActionMap::command`]): each action component is
//! clamped to [-1, 1]; thrust = (a0 + 1) / 2 * thrust_max_n; rate_i = a_i * body_rate_max_radps[i].
//!
//! The simulator switches and rate-loop gains are recorded but not checked: in flight the real
//! flight controller runs its own rate loop, and evaluating under another simulator setting is a
//! legitimate robustness experiment. The vehicle's physical numbers, the action mapping and the
//! control rate are what the policy's behaviour depends on, so those are refused on mismatch.
//! Keys outside the `quadpilot.` namespace are ignored; unknown keys inside it are refused.

use super::error::Problem;
use super::network::{ActorNetwork, ARCH_NAMES, MAX_TASK_OBS, N_TASKS, SHARED_OBS};
use crate::physics::{ActionMap, ModelConfig, QuadrotorFile, RateControllerConfig, VehicleConfig};
use crate::tasks::observation_layout as layout;
use crate::tasks::TaskKind;
use std::collections::{BTreeMap, BTreeSet};
use std::fmt::Write as _;

/// The metadata format this build writes and reads.
pub const FORMAT_VERSION: u32 = 1;
/// Name of the graph's input.
pub const INPUT_NAME: &str = "obs";
/// Name of the graph's output.
pub const OUTPUT_NAME: &str = "action";
/// Identifier of the action-to-command formula of [`crate::physics::ActionMap`].
pub const ACTION_MAPPING: &str = "ctbr-v1";
/// Value of `quadpilot.input.normalization`: normalisers are part of the graph.
pub const NORMALIZATION_IN_GRAPH: &str = "in-graph";
/// Default relative tolerance for vehicle numbers: the exporter writes them exactly, so any
/// larger difference is a different vehicle.
pub const DEFAULT_REL_TOLERANCE: f64 = 1e-6;

const PREFIX: &str = "quadpilot.";

/// One named slice of an observation or action row.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ObsField {
    pub name: String,
    pub width: usize,
}

impl ObsField {
    pub fn new(name: &str, width: usize) -> Self {
        Self {
            name: name.to_string(),
            width,
        }
    }
}

/// A task and the layout of its task-specific observation.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TaskLayout {
    pub task: TaskKind,
    pub fields: Vec<ObsField>,
}

/// Fields as the policy file records them.
fn fields(table: &[(&str, usize)]) -> Vec<ObsField> {
    table.iter().map(|&(n, w)| ObsField::new(n, w)).collect()
}

/// The shared observation as this build's `tasks::observe` writes it (docs/DESIGN.md §5;
/// `tasks::observation_layout` owns the fields).
pub fn shared_layout() -> Vec<ObsField> {
    fields(&layout::SHARED_FIELDS)
}

/// The task observation of `task` as this build's `tasks::observe` writes it (docs/DESIGN.md §5).
pub fn task_layout(task: TaskKind) -> TaskLayout {
    let fields = match task {
        TaskKind::Racing => fields(&layout::RACING_FIELDS),
        TaskKind::Stabilize => fields(&layout::STABILIZE_FIELDS),
        TaskKind::Track => fields(&layout::TRACK_FIELDS),
    };
    TaskLayout { task, fields }
}

/// The policy input row of [`super::network::pack_input`].
pub fn input_layout() -> Vec<ObsField> {
    vec![
        ObsField::new("shared", SHARED_OBS),
        ObsField::new("task", MAX_TASK_OBS),
        ObsField::new("onehot", N_TASKS),
    ]
}

/// The action row, in the order [`ActionMap`] reads it.
pub fn output_layout() -> Vec<ObsField> {
    vec![
        ObsField::new("thrust", 1),
        ObsField::new("rate_x", 1),
        ObsField::new("rate_y", 1),
        ObsField::new("rate_z", 1),
    ]
}

/// How actions become flight-controller commands.
#[derive(Debug, Clone, PartialEq)]
pub struct ActionMapping {
    /// Formula identifier, [`ACTION_MAPPING`] for this build.
    pub mapping: String,
    /// Maximum collective thrust, N.
    pub thrust_max_n: f64,
    /// Body-rate limits, rad/s, FLU.
    pub body_rate_max_radps: [f64; 3],
}

impl From<ActionMap> for ActionMapping {
    fn from(m: ActionMap) -> Self {
        Self {
            mapping: ACTION_MAPPING.to_string(),
            thrust_max_n: m.thrust_max,
            body_rate_max_radps: m.rate_max,
        }
    }
}

/// Where a policy came from.
#[derive(Debug, Clone, PartialEq)]
pub struct Provenance {
    /// One of [`ARCH_NAMES`]; the exporter refuses one that differs from the network's.
    pub architecture: String,
    /// Environment samples trained on.
    pub samples: u64,
    pub seed: u64,
    /// The quadpilot build that trained it (version, plus the git revision where the build
    /// recorded one in `QUADPILOT_GIT_REVISION`).
    pub code_revision: String,
    pub command_line: String,
    /// RFC 3339 UTC time of export.
    pub created_utc: String,
    /// The PPO settings the run trained with, its `[[schedule]]` included, as JSON (optional:
    /// files written before it was recorded have none).
    pub training: Option<String>,
}

impl Provenance {
    /// Provenance stamped with this build's revision and the current time.
    pub fn now(architecture: &str, samples: u64, seed: u64, command_line: &str) -> Self {
        Self {
            architecture: architecture.to_string(),
            samples,
            seed,
            code_revision: code_revision(),
            command_line: command_line.to_string(),
            created_utc: rfc3339_utc(std::time::SystemTime::now()),
            training: None,
        }
    }
}

/// This build's revision string for [`Provenance::code_revision`].
pub fn code_revision() -> String {
    let version = concat!("quadpilot ", env!("CARGO_PKG_VERSION"));
    match option_env!("QUADPILOT_GIT_REVISION") {
        Some(rev) if !rev.is_empty() => format!("{version} ({rev})"),
        _ => version.to_string(),
    }
}

/// `t` as `YYYY-MM-DDTHH:MM:SSZ`. Times before 1970 print as the epoch (they do not occur).
pub fn rfc3339_utc(t: std::time::SystemTime) -> String {
    let secs = t
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_secs()) as i64;
    let (days, rem) = (secs.div_euclid(86_400), secs.rem_euclid(86_400));
    // Days since 1970-01-01 to a civil date (H. Hinnant's algorithm, proleptic Gregorian).
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let day = doy - (153 * mp + 2) / 5 + 1;
    let month = if mp < 10 { mp + 3 } else { mp - 9 };
    let year = yoe + era * 400 + i64::from(month <= 2);
    format!(
        "{year:04}-{month:02}-{day:02}T{:02}:{:02}:{:02}Z",
        rem / 3600,
        rem / 60 % 60,
        rem % 60
    )
}

/// Everything a policy file says about itself (see the module doc for the keys).
#[derive(Debug, Clone, PartialEq)]
pub struct PolicyMetadata {
    pub format_version: u32,
    pub input_name: String,
    pub input_layout: Vec<ObsField>,
    pub normalization: String,
    pub output_name: String,
    pub output_layout: Vec<ObsField>,
    pub shared_obs: Vec<ObsField>,
    /// Tasks in one-hot order with their observation layouts.
    pub tasks: Vec<TaskLayout>,
    pub action: ActionMapping,
    pub control_rate_hz: f64,
    pub vehicle: VehicleConfig,
    pub model: ModelConfig,
    pub rate_controller: RateControllerConfig,
    pub provenance: Provenance,
}

/// What the loader compares a file's metadata with: the vehicle config this process flies or
/// simulates. The observation and action layouts are compared with this build's own
/// ([`shared_layout`], [`task_layout`], [`input_layout`], [`output_layout`]).
#[derive(Debug, Clone, PartialEq)]
pub struct Expectations {
    pub action: ActionMapping,
    pub control_rate_hz: f64,
    pub vehicle: VehicleConfig,
    /// Largest accepted `|file - config| / max(|file|, |config|)` for each vehicle, action and
    /// rate number.
    pub rel_tolerance: f64,
}

impl Expectations {
    /// Expect exactly the vehicle, action mapping and control rate of `q`.
    pub fn for_vehicle(q: &QuadrotorFile) -> Self {
        Self {
            action: q.action_map().into(),
            control_rate_hz: q.action.control_rate_hz,
            vehicle: q.vehicle.clone(),
            rel_tolerance: DEFAULT_REL_TOLERANCE,
        }
    }
}

impl PolicyMetadata {
    /// Metadata for exporting `net` trained on vehicle config `q`: this build's layouts, the
    /// config's vehicle, action mapping and control rate, and `provenance`.
    pub fn new(net: &ActorNetwork, q: &QuadrotorFile, provenance: Provenance) -> Self {
        Self {
            format_version: FORMAT_VERSION,
            input_name: INPUT_NAME.to_string(),
            input_layout: input_layout(),
            normalization: NORMALIZATION_IN_GRAPH.to_string(),
            output_name: OUTPUT_NAME.to_string(),
            output_layout: output_layout(),
            shared_obs: shared_layout(),
            tasks: net.tasks.iter().map(|&t| task_layout(t)).collect(),
            action: q.action_map().into(),
            control_rate_hz: q.action.control_rate_hz,
            vehicle: q.vehicle.clone(),
            model: q.model.clone(),
            rate_controller: q.rate_controller.clone(),
            provenance,
        }
    }

    /// The key/value pairs written into `metadata_props`, in a stable order.
    pub fn to_props(&self) -> Vec<(String, String)> {
        let mut w = Writer(Vec::new());
        w.put("format_version", self.format_version.to_string());
        w.put("input.name", self.input_name.clone());
        w.put("input.width", width(&self.input_layout).to_string());
        w.put("input.layout", fields_str(&self.input_layout));
        w.put("input.normalization", self.normalization.clone());
        w.put("output.name", self.output_name.clone());
        w.put("output.width", width(&self.output_layout).to_string());
        w.put("output.layout", fields_str(&self.output_layout));
        w.put("obs.shared", fields_str(&self.shared_obs));
        let names: Vec<&str> = self.tasks.iter().map(|t| t.task.name()).collect();
        w.put("tasks", names.join(","));
        for t in &self.tasks {
            w.put(
                &format!("obs.task.{}", t.task.name()),
                fields_str(&t.fields),
            );
        }
        w.put("action.mapping", self.action.mapping.clone());
        w.put("action.thrust_max_n", self.action.thrust_max_n.to_string());
        w.put(
            "action.body_rate_max_radps",
            floats_str(&self.action.body_rate_max_radps),
        );
        w.put("action.control_rate_hz", self.control_rate_hz.to_string());
        let v = &self.vehicle;
        w.put("vehicle.name", v.name.clone());
        w.put("vehicle.mass_kg", v.mass_kg.to_string());
        w.put("vehicle.inertia_kg_m2", floats_str(&v.inertia_kg_m2));
        w.put("vehicle.arm_length_m", v.arm_length_m.to_string());
        w.put(
            "vehicle.motor_thrust_max_n",
            v.motor_thrust_max_n.to_string(),
        );
        w.put(
            "vehicle.motor_time_constant_s",
            v.motor_time_constant_s.to_string(),
        );
        w.put(
            "vehicle.yaw_torque_per_thrust_m",
            v.yaw_torque_per_thrust_m.to_string(),
        );
        w.put("vehicle.gravity_mps2", v.gravity_mps2.to_string());
        w.put(
            "vehicle.drag_coefficients_n_per_mps",
            floats_str(&v.drag_coefficients_n_per_mps),
        );
        let m = &self.model;
        w.put("model.motor_lag", m.motor_lag.to_string());
        w.put("model.drag", m.drag.to_string());
        w.put("model.rate_controller", m.rate_controller.to_string());
        w.put("model.substep_s", m.substep_s.to_string());
        let r = &self.rate_controller;
        w.put("rate_controller.kp_per_s", floats_str(&r.kp_per_s));
        w.put("rate_controller.ki_per_s2", floats_str(&r.ki_per_s2));
        w.put(
            "rate_controller.integral_limit_rad",
            r.integral_limit_rad.to_string(),
        );
        let p = &self.provenance;
        w.put("provenance.architecture", p.architecture.clone());
        w.put("provenance.samples", p.samples.to_string());
        w.put("provenance.seed", p.seed.to_string());
        w.put("provenance.code_revision", p.code_revision.clone());
        w.put("provenance.command_line", p.command_line.clone());
        w.put("provenance.created_utc", p.created_utc.clone());
        if let Some(t) = &p.training {
            w.put("provenance.training", t.clone());
        }
        w.0
    }

    /// Parse `metadata_props`. Refuses a file without `quadpilot.*` keys, another format
    /// version, a missing, malformed, duplicated or unknown `quadpilot.*` key. Checks only the
    /// file's own consistency; [`Self::check`] compares it with the code and the vehicle.
    pub fn from_props<'a>(
        props: impl IntoIterator<Item = (&'a str, &'a str)>,
    ) -> Result<Self, Problem> {
        let r = Reader {
            map: quadpilot_props(props)?,
            used: Default::default(),
        };
        let version = r.str("format_version")?;
        if version.trim() != FORMAT_VERSION.to_string() {
            return Err(Problem::FormatVersion {
                found: version.to_string(),
                supported: FORMAT_VERSION,
            });
        }
        let input_layout = r.fields("input.layout")?;
        r.width_matches("input.width", &input_layout)?;
        let output_layout = r.fields("output.layout")?;
        r.width_matches("output.width", &output_layout)?;
        let tasks = r.tasks()?;
        let meta = Self {
            format_version: FORMAT_VERSION,
            input_name: r.str("input.name")?.to_string(),
            input_layout,
            normalization: r.str("input.normalization")?.to_string(),
            output_name: r.str("output.name")?.to_string(),
            output_layout,
            shared_obs: r.fields("obs.shared")?,
            tasks,
            action: r.action_mapping()?,
            control_rate_hz: r.f64("action.control_rate_hz")?,
            vehicle: r.vehicle()?,
            model: r.model()?,
            rate_controller: r.rate_controller()?,
            provenance: r.provenance()?,
        };
        r.no_unknown_keys()?;
        Ok(meta)
    }

    /// Compare with this build's layouts and with `exp`; the first disagreement is the error.
    pub fn check(&self, exp: &Expectations) -> Result<(), Problem> {
        self.check_layouts()?;
        self.check_numbers(exp)
    }

    /// The names, layouts, task list and action mapping are this build's.
    fn check_layouts(&self) -> Result<(), Problem> {
        same_layout("input.name", self.input_name.clone(), INPUT_NAME.into())?;
        same_layout(
            "input.layout",
            fields_str(&self.input_layout),
            fields_str(&input_layout()),
        )?;
        same_layout(
            "input.normalization",
            self.normalization.clone(),
            NORMALIZATION_IN_GRAPH.into(),
        )?;
        same_layout("output.name", self.output_name.clone(), OUTPUT_NAME.into())?;
        same_layout(
            "output.layout",
            fields_str(&self.output_layout),
            fields_str(&output_layout()),
        )?;
        same_layout(
            "obs.shared",
            fields_str(&self.shared_obs),
            fields_str(&shared_layout()),
        )?;
        let names = |ts: &mut dyn Iterator<Item = TaskKind>| {
            ts.map(|t| t.name()).collect::<Vec<_>>().join(",")
        };
        same_layout(
            "tasks",
            names(&mut self.tasks.iter().map(|t| t.task)),
            names(&mut TaskKind::LEARNED.iter().copied()),
        )?;
        for t in &self.tasks {
            same_layout(
                &format!("obs.task.{}", t.task),
                fields_str(&t.fields),
                fields_str(&task_layout(t.task).fields),
            )?;
        }
        same_layout(
            "action.mapping",
            self.action.mapping.clone(),
            ACTION_MAPPING.into(),
        )
    }

    /// The action mapping, control rate and vehicle numbers are `exp`'s, within its relative
    /// tolerance.
    fn check_numbers(&self, exp: &Expectations) -> Result<(), Problem> {
        let tol = exp.rel_tolerance;
        let (a, e) = (&self.action, &exp.action);
        within(
            tol,
            "action.thrust_max_n",
            "4 x vehicle.motor_thrust_max_n",
            &[a.thrust_max_n],
            &[e.thrust_max_n],
        )?;
        within(
            tol,
            "action.body_rate_max_radps",
            "action.body_rate_max_radps",
            &a.body_rate_max_radps,
            &e.body_rate_max_radps,
        )?;
        within(
            tol,
            "action.control_rate_hz",
            "action.control_rate_hz",
            &[self.control_rate_hz],
            &[exp.control_rate_hz],
        )?;
        let (v, c) = (&self.vehicle, &exp.vehicle);
        let pairs: [(&str, &[f64], &[f64]); 8] = [
            ("mass_kg", &[v.mass_kg], &[c.mass_kg]),
            ("inertia_kg_m2", &v.inertia_kg_m2, &c.inertia_kg_m2),
            ("arm_length_m", &[v.arm_length_m], &[c.arm_length_m]),
            (
                "motor_thrust_max_n",
                &[v.motor_thrust_max_n],
                &[c.motor_thrust_max_n],
            ),
            (
                "motor_time_constant_s",
                &[v.motor_time_constant_s],
                &[c.motor_time_constant_s],
            ),
            (
                "yaw_torque_per_thrust_m",
                &[v.yaw_torque_per_thrust_m],
                &[c.yaw_torque_per_thrust_m],
            ),
            ("gravity_mps2", &[v.gravity_mps2], &[c.gravity_mps2]),
            (
                "drag_coefficients_n_per_mps",
                &v.drag_coefficients_n_per_mps,
                &c.drag_coefficients_n_per_mps,
            ),
        ];
        for (field, file, config) in pairs {
            let k = format!("vehicle.{field}");
            within(tol, &k, &k, file, config)?;
        }
        Ok(())
    }

    /// Width of the input row the file declares.
    pub fn input_width(&self) -> usize {
        width(&self.input_layout)
    }

    /// Width of the action row the file declares.
    pub fn output_width(&self) -> usize {
        width(&self.output_layout)
    }
}

fn key(k: &str) -> String {
    format!("{PREFIX}{k}")
}

/// The `quadpilot.*` props without their prefix; refuses a key given twice and a file with none.
fn quadpilot_props<'a>(
    props: impl IntoIterator<Item = (&'a str, &'a str)>,
) -> Result<BTreeMap<&'a str, &'a str>, Problem> {
    let mut map = BTreeMap::new();
    for (k, v) in props {
        let Some(key) = k.strip_prefix(PREFIX) else {
            continue;
        };
        if map.insert(key, v).is_some() {
            return Err(Problem::BadValue {
                key: k.to_string(),
                value: v.to_string(),
                reason: "the key appears more than once".into(),
            });
        }
    }
    if map.is_empty() {
        return Err(Problem::NotQuadpilot);
    }
    Ok(map)
}

/// The file's value of layout key `k` is this build's.
fn same_layout(k: &str, file: String, code: String) -> Result<(), Problem> {
    if file == code {
        Ok(())
    } else {
        Err(Problem::Layout {
            key: key(k),
            file,
            code,
        })
    }
}

/// The file's numbers under key `k` are the config's (`config_key`) within relative `tol`.
fn within(
    tol: f64,
    k: &str,
    config_key: &str,
    file: &[f64],
    config: &[f64],
) -> Result<(), Problem> {
    let far = file.iter().zip(config).any(|(a, b)| {
        let scale = a.abs().max(b.abs());
        // NaN never gets here (the parser refuses it), but a NaN must not pass either.
        a.is_nan() || b.is_nan() || (a - b).abs() > tol * scale
    });
    if far || file.len() != config.len() {
        Err(Problem::Vehicle {
            key: key(k),
            config_key: config_key.to_string(),
            file: floats_str(file),
            config: floats_str(config),
            tolerance: tol,
        })
    } else {
        Ok(())
    }
}

fn width(fields: &[ObsField]) -> usize {
    fields.iter().map(|f| f.width).sum()
}

fn fields_str(fields: &[ObsField]) -> String {
    let mut s = String::new();
    for (i, f) in fields.iter().enumerate() {
        if i > 0 {
            s.push(',');
        }
        let _ = write!(s, "{}:{}", f.name, f.width);
    }
    s
}

fn floats_str(xs: &[f64]) -> String {
    xs.iter()
        .map(|x| x.to_string())
        .collect::<Vec<_>>()
        .join(",")
}

struct Writer(Vec<(String, String)>);

impl Writer {
    fn put(&mut self, k: &str, v: String) {
        self.0.push((key(k), v));
    }
}

/// Typed access to the `quadpilot.*` props, remembering which keys were read so leftovers can
/// be refused as unknown.
struct Reader<'a> {
    map: BTreeMap<&'a str, &'a str>,
    used: std::cell::RefCell<BTreeSet<String>>,
}

impl<'a> Reader<'a> {
    fn str(&self, k: &str) -> Result<&'a str, Problem> {
        self.used.borrow_mut().insert(k.to_string());
        self.map
            .get(k)
            .copied()
            .ok_or_else(|| Problem::MissingKey { key: key(k) })
    }

    /// An optional key: `None` when the file has none.
    fn opt_str(&self, k: &str) -> Option<&'a str> {
        self.used.borrow_mut().insert(k.to_string());
        self.map.get(k).copied()
    }

    fn bad(&self, k: &str, reason: impl Into<String>) -> Problem {
        Problem::BadValue {
            key: key(k),
            value: self.map.get(k).copied().unwrap_or_default().to_string(),
            reason: reason.into(),
        }
    }

    fn f64(&self, k: &str) -> Result<f64, Problem> {
        let s = self.str(k)?;
        match s.trim().parse::<f64>() {
            Ok(x) if x.is_finite() => Ok(x),
            _ => Err(self.bad(k, "expected one finite number")),
        }
    }

    fn f64x3(&self, k: &str) -> Result<[f64; 3], Problem> {
        let s = self.str(k)?;
        let xs: Vec<f64> = s
            .split(',')
            .map(|x| x.trim().parse::<f64>())
            .collect::<Result<_, _>>()
            .map_err(|_| self.bad(k, "expected three comma-separated finite numbers"))?;
        match xs[..] {
            [a, b, c] if xs.iter().all(|x| x.is_finite()) => Ok([a, b, c]),
            _ => Err(self.bad(k, "expected three comma-separated finite numbers")),
        }
    }

    /// `tasks` and each listed task's `obs.task.<task>` layout.
    fn tasks(&self) -> Result<Vec<TaskLayout>, Problem> {
        let task_names = self.str("tasks")?;
        let mut tasks = Vec::new();
        for name in task_names.split(',') {
            let task: TaskKind = name.trim().parse().map_err(|e| Problem::BadValue {
                key: key("tasks"),
                value: task_names.to_string(),
                reason: e,
            })?;
            if tasks.iter().any(|t: &TaskLayout| t.task == task) {
                return Err(self.bad("tasks", format!("task {task} is listed twice")));
            }
            let fields = self.fields(&format!("obs.task.{task}"))?;
            tasks.push(TaskLayout { task, fields });
        }
        Ok(tasks)
    }

    fn action_mapping(&self) -> Result<ActionMapping, Problem> {
        Ok(ActionMapping {
            mapping: self.str("action.mapping")?.to_string(),
            thrust_max_n: self.f64("action.thrust_max_n")?,
            body_rate_max_radps: self.f64x3("action.body_rate_max_radps")?,
        })
    }

    fn vehicle(&self) -> Result<VehicleConfig, Problem> {
        Ok(VehicleConfig {
            name: self.str("vehicle.name")?.to_string(),
            mass_kg: self.f64("vehicle.mass_kg")?,
            inertia_kg_m2: self.f64x3("vehicle.inertia_kg_m2")?,
            arm_length_m: self.f64("vehicle.arm_length_m")?,
            motor_thrust_max_n: self.f64("vehicle.motor_thrust_max_n")?,
            motor_time_constant_s: self.f64("vehicle.motor_time_constant_s")?,
            yaw_torque_per_thrust_m: self.f64("vehicle.yaw_torque_per_thrust_m")?,
            gravity_mps2: self.f64("vehicle.gravity_mps2")?,
            drag_coefficients_n_per_mps: self.f64x3("vehicle.drag_coefficients_n_per_mps")?,
        })
    }

    fn model(&self) -> Result<ModelConfig, Problem> {
        Ok(ModelConfig {
            motor_lag: self.bool("model.motor_lag")?,
            drag: self.bool("model.drag")?,
            rate_controller: self.bool("model.rate_controller")?,
            substep_s: self.f64("model.substep_s")?,
        })
    }

    fn rate_controller(&self) -> Result<RateControllerConfig, Problem> {
        Ok(RateControllerConfig {
            kp_per_s: self.f64x3("rate_controller.kp_per_s")?,
            ki_per_s2: self.f64x3("rate_controller.ki_per_s2")?,
            integral_limit_rad: self.f64("rate_controller.integral_limit_rad")?,
        })
    }

    /// The provenance, its architecture one of [`ARCH_NAMES`].
    fn provenance(&self) -> Result<Provenance, Problem> {
        let provenance = Provenance {
            architecture: self.str("provenance.architecture")?.to_string(),
            samples: self.u64("provenance.samples")?,
            seed: self.u64("provenance.seed")?,
            code_revision: self.str("provenance.code_revision")?.to_string(),
            command_line: self.str("provenance.command_line")?.to_string(),
            created_utc: self.str("provenance.created_utc")?.to_string(),
            training: self.opt_str("provenance.training").map(str::to_string),
        };
        if !ARCH_NAMES.contains(&provenance.architecture.as_str()) {
            return Err(self.bad(
                "provenance.architecture",
                format!("allowed: {}", ARCH_NAMES.join(", ")),
            ));
        }
        Ok(provenance)
    }

    fn u64(&self, k: &str) -> Result<u64, Problem> {
        self.str(k)?
            .trim()
            .parse()
            .map_err(|_| self.bad(k, "expected a whole number >= 0"))
    }

    fn bool(&self, k: &str) -> Result<bool, Problem> {
        match self.str(k)?.trim() {
            "true" => Ok(true),
            "false" => Ok(false),
            _ => Err(self.bad(k, "expected true or false")),
        }
    }

    fn fields(&self, k: &str) -> Result<Vec<ObsField>, Problem> {
        let s = self.str(k)?;
        let reason = "expected name:width pairs separated by commas, e.g. p:3,v:3";
        s.split(',')
            .map(|part| {
                let (name, w) = part.split_once(':').ok_or_else(|| self.bad(k, reason))?;
                let width = w.trim().parse().map_err(|_| self.bad(k, reason))?;
                let name = name.trim();
                if name.is_empty() {
                    return Err(self.bad(k, reason));
                }
                Ok(ObsField::new(name, width))
            })
            .collect()
    }

    fn width_matches(&self, k: &str, fields: &[ObsField]) -> Result<(), Problem> {
        let w = self.u64(k)?;
        if w != width(fields) as u64 {
            return Err(self.bad(
                k,
                format!("the layout's widths add up to {}", width(fields)),
            ));
        }
        Ok(())
    }

    fn no_unknown_keys(&self) -> Result<(), Problem> {
        let used = self.used.borrow();
        if let Some(k) = self.map.keys().find(|k| !used.contains(**k)) {
            return Err(Problem::UnknownKey {
                key: key(k),
                version: FORMAT_VERSION,
                allowed: used.iter().map(|k| key(k)).collect::<Vec<_>>().join(", "),
            });
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::policy::network::{ACTION_DIM, INPUT_WIDTH};

    #[test]
    fn code_layouts_add_up_to_the_network_widths() {
        assert_eq!(width(&shared_layout()), SHARED_OBS);
        for t in TaskKind::LEARNED {
            assert_eq!(width(&task_layout(t).fields), t.obs_dim(), "{t}");
        }
        assert_eq!(width(&input_layout()), INPUT_WIDTH);
        assert_eq!(width(&output_layout()), ACTION_DIM);
    }

    #[test]
    fn rfc3339_of_known_instants() {
        let at = |s: u64| rfc3339_utc(std::time::UNIX_EPOCH + std::time::Duration::from_secs(s));
        assert_eq!(at(0), "1970-01-01T00:00:00Z");
        assert_eq!(at(951_782_400), "2000-02-29T00:00:00Z");
        assert_eq!(at(1_798_761_599), "2026-12-31T23:59:59Z");
    }
}
