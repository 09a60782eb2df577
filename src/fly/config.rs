//! `[fly]` of `config/quadpilot.toml`: how the daemon flies (task, controller, state source,
//! loop trigger, takeoff and landing, the handshake's patience, the flight log) and the clearly
//! separated fault-injection knobs that only tests should touch. `[safety]` is
//! [`super::safety::SafetyConfig`].

use super::clock::Trigger;
use super::profile::{ArdupilotGuidedMode, HandoverMode};
use super::source::{Derivatives, SourceKind};
use crate::config::{join_key, Checker, Validate};
use crate::tasks::TaskKind;
use serde::{Deserialize, Serialize};

/// Who flies the task once the vehicle is up.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum ControllerKind {
    /// The ONNX multi-task actor, through tract.
    Policy,
    /// The built-in classical controller (the fallback), flying the task itself.
    Classical,
}

/// Where a motion-capture pose is forwarded to the autopilot (so its own estimator and
/// failsafes keep working).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum MocapForward {
    None,
    Odometry,
    VisionPositionEstimate,
}

/// `[fly]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FlyConfig {
    /// Task flown after takeoff (`--task` overrides).
    pub task: TaskKind,
    /// Policy file, relative to the working directory (`--policy` overrides).
    pub policy: String,
    /// SHA-256 of `policy`, lowercase hex; "" pins nothing.
    pub policy_sha256: String,
    pub controller: ControllerKind,
    pub trigger: Trigger,
    /// Spin (instead of sleeping) this long before each deadline, µs (normal scheduling only).
    pub spin_us: u32,
    /// SCHED_FIFO priority of the control thread, 1..=99 (0 = normal scheduling).
    pub realtime_priority: u8,
    /// Lock the daemon's memory in RAM (mlockall).
    pub lock_memory: bool,
    pub state_source: SourceKind,
    pub forward_mocap: MocapForward,
    /// Takeoff climbs this far above the starting point, m.
    pub takeoff_height_m: f64,
    /// Takeoff is done when within this distance of its target...
    pub takeoff_tolerance_m: f64,
    /// ...and slower than this...
    pub takeoff_speed_mps: f64,
    /// ...for this long, s.
    pub takeoff_settle_s: f64,
    /// Racing starts lined up: the classical controller turns to face the next gate (every
    /// racing training episode starts so) until the heading is within this, deg, after
    /// takeoff and on a switch into racing.
    pub racing_lineup_tolerance_deg: f64,
    /// Stream setpoints this long before requesting the offboard mode (PX4 wants a stream).
    pub stream_before_mode_s: f64,
    /// Each handshake step (mode, arm) must succeed within this, s.
    pub handshake_timeout_s: f64,
    /// ArduPilot: fly in GUIDED or GUIDED_NOGPS.
    pub ardupilot_mode: ArdupilotGuidedMode,
    /// Mode requested when the daemon hands the vehicle back (failsafe handover).
    pub handover_mode: HandoverMode,
    /// How long the task runs before the daemon lands by itself, s (0 = until told).
    pub task_duration_s: f64,
    /// Racing: land after this many laps (0 = until `task_duration_s` or told).
    pub racing_laps: u32,
    /// Stabilize: target height above the start, m (the operator's `height` changes it).
    pub stabilize_height_m: f64,
    /// Stabilize: before the policy takes over, the classical controller flies this velocity
    /// for `stabilize_entry_s` (the policy then recovers from it; 0 s = start from the hover).
    pub stabilize_entry_velocity_mps: [f64; 3],
    pub stabilize_entry_s: f64,
    /// Track: the velocity reference is a seeded random walk within these limits (speeds of 0
    /// hold v_d = 0 until the operator's `vel` command).
    pub track_speed_mps: [f64; 2],
    pub track_seed: u64,
    /// A failsafe hover (or an operator's hover) lands by itself after this long, s (0 = never).
    pub hover_timeout_s: f64,
    /// On SIGINT/SIGTERM: hover this long, then land, s.
    pub shutdown_hover_s: f64,
    /// After handing the vehicle to the autopilot, wait this long for it to disarm, s.
    pub handover_wait_s: f64,
    /// Where flight logs go (one `flight-<time>.csv` per flight), relative to the working dir.
    pub log_dir: String,
    /// Records in flight between the loop and the log writer (full = dropped and counted).
    pub log_capacity: usize,
    pub mocap: MocapConfig,
    /// `[fly.hover_estimate]`: the hover throttle estimated in flight.
    pub hover_estimate: crate::link::hover_throttle::HoverEstimateConfig,
    pub fault_injection: FaultInjection,
}

/// `[fly.mocap]`: how the Vicon stream (`[link.vicon]` says where it arrives) becomes a state.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MocapConfig {
    /// Tracker's frame rate, Hz (frame numbers give exact time steps).
    pub rate_hz: f64,
    /// Low-pass cutoff of the differentiated velocity, rates and acceleration, Hz.
    pub cutoff_hz: f64,
    pub derivatives: Derivatives,
}

/// `[fly.fault_injection]`: FAULT INJECTION for the failsafe tests. Never set on a vehicle.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FaultInjection {
    /// Sleep this long inside every task-controller tick, ms (0 = off)...
    pub tick_delay_ms: f64,
    /// ...starting this long after the task began, s.
    pub tick_delay_after_s: f64,
}

impl Default for FlyConfig {
    fn default() -> Self {
        Self {
            task: TaskKind::Stabilize,
            policy: "policies/mtrl.onnx".into(),
            policy_sha256: String::new(),
            controller: ControllerKind::Policy,
            trigger: Trigger::Clock,
            spin_us: 200,
            realtime_priority: 50,
            lock_memory: false,
            state_source: SourceKind::Autopilot,
            forward_mocap: MocapForward::VisionPositionEstimate,
            takeoff_height_m: 2.0,
            takeoff_tolerance_m: 0.2,
            takeoff_speed_mps: 0.3,
            takeoff_settle_s: 1.0,
            racing_lineup_tolerance_deg: 5.0,
            stream_before_mode_s: 1.0,
            handshake_timeout_s: 10.0,
            ardupilot_mode: ArdupilotGuidedMode::GuidedNogps,
            handover_mode: HandoverMode::Land,
            task_duration_s: 10.0,
            racing_laps: 1,
            stabilize_height_m: 2.0,
            stabilize_entry_velocity_mps: [3.0, 0.0, 0.0],
            stabilize_entry_s: 1.0,
            track_speed_mps: [2.0, 0.5],
            track_seed: 1,
            hover_timeout_s: 30.0,
            shutdown_hover_s: 1.0,
            handover_wait_s: 30.0,
            log_dir: "flights".into(),
            log_capacity: 4096,
            mocap: MocapConfig {
                rate_hz: 100.0,
                cutoff_hz: 15.0,
                derivatives: Derivatives::Differentiate,
            },
            hover_estimate: crate::link::hover_throttle::HoverEstimateConfig {
                enabled: true,
                time_constant_s: 1.5,
                range: [0.6, 1.6],
            },
            fault_injection: FaultInjection {
                tick_delay_ms: 0.0,
                tick_delay_after_s: 0.0,
            },
        }
    }
}

impl Validate for FlyConfig {
    fn validate(&self, c: &mut Checker, prefix: &str) {
        self.validate_policy(c, prefix);
        self.validate_loop(c, prefix);
        self.validate_start(c, prefix);
        self.validate_tasks(c, prefix);
        self.validate_endings(c, prefix);
        self.validate_log(c, prefix);
        self.validate_sections(c, prefix);
    }
}

impl FlyConfig {
    /// `policy` and its pin `policy_sha256`.
    fn validate_policy(&self, c: &mut Checker, prefix: &str) {
        if self.policy.trim().is_empty() && self.controller == ControllerKind::Policy {
            c.fail(
                prefix,
                "policy",
                "must name a policy file when controller = \"policy\"",
            );
        }
        let h = &self.policy_sha256;
        if !h.is_empty() && (h.len() != 64 || !h.bytes().all(|b| b.is_ascii_hexdigit())) {
            c.fail(
                prefix,
                "policy_sha256",
                format!(
                    "{h:?} is not a SHA-256; allowed: 64 hex digits (`sha256sum FILE`), or \"\" \
                     for no pin"
                ),
            );
        }
    }

    /// The control thread: `spin_us`, `realtime_priority`.
    fn validate_loop(&self, c: &mut Checker, prefix: &str) {
        c.range_u(prefix, "spin_us", self.spin_us as u64, 0, 5000);
        c.range_u(
            prefix,
            "realtime_priority",
            self.realtime_priority as u64,
            0,
            99,
        );
    }

    /// Takeoff, racing's line-up and the handshake before it.
    fn validate_start(&self, c: &mut Checker, prefix: &str) {
        c.range(prefix, "takeoff_height_m", self.takeoff_height_m, 0.3, 50.0);
        c.range(
            prefix,
            "takeoff_tolerance_m",
            self.takeoff_tolerance_m,
            0.02,
            2.0,
        );
        c.range(
            prefix,
            "takeoff_speed_mps",
            self.takeoff_speed_mps,
            0.02,
            2.0,
        );
        c.range(prefix, "takeoff_settle_s", self.takeoff_settle_s, 0.0, 30.0);
        c.range(
            prefix,
            "racing_lineup_tolerance_deg",
            self.racing_lineup_tolerance_deg,
            0.5,
            180.0,
        );
        c.range(
            prefix,
            "stream_before_mode_s",
            self.stream_before_mode_s,
            0.0,
            30.0,
        );
        c.range(
            prefix,
            "handshake_timeout_s",
            self.handshake_timeout_s,
            0.5,
            300.0,
        );
    }

    /// What each task flies: duration, laps, stabilize's and track's targets.
    fn validate_tasks(&self, c: &mut Checker, prefix: &str) {
        c.range(
            prefix,
            "task_duration_s",
            self.task_duration_s,
            0.0,
            86_400.0,
        );
        c.range_u(prefix, "racing_laps", self.racing_laps as u64, 0, 10_000);
        c.range(
            prefix,
            "stabilize_height_m",
            self.stabilize_height_m,
            0.3,
            50.0,
        );
        c.range_all(
            prefix,
            "stabilize_entry_velocity_mps",
            &self.stabilize_entry_velocity_mps,
            -20.0,
            20.0,
        );
        c.range(
            prefix,
            "stabilize_entry_s",
            self.stabilize_entry_s,
            0.0,
            10.0,
        );
        c.range_all(prefix, "track_speed_mps", &self.track_speed_mps, 0.0, 15.0);
    }

    /// How long hover, shutdown and handover wait.
    fn validate_endings(&self, c: &mut Checker, prefix: &str) {
        c.range(prefix, "hover_timeout_s", self.hover_timeout_s, 0.0, 3600.0);
        c.range(prefix, "shutdown_hover_s", self.shutdown_hover_s, 0.0, 60.0);
        c.range(prefix, "handover_wait_s", self.handover_wait_s, 0.0, 3600.0);
    }

    /// The flight log: `log_dir`, `log_capacity`.
    fn validate_log(&self, c: &mut Checker, prefix: &str) {
        if self.log_dir.trim().is_empty() {
            c.fail(prefix, "log_dir", "must name a directory");
        }
        c.range_u(
            prefix,
            "log_capacity",
            self.log_capacity as u64,
            16,
            1 << 20,
        );
    }

    /// The sub-tables: `[fly.hover_estimate]`, `[fly.mocap]`, `[fly.fault_injection]`.
    fn validate_sections(&self, c: &mut Checker, prefix: &str) {
        let v = join_key(prefix, "mocap");
        self.hover_estimate
            .validate(c, &join_key(prefix, "hover_estimate"));
        c.range(&v, "rate_hz", self.mocap.rate_hz, 1.0, 2000.0);
        c.range(
            &v,
            "cutoff_hz",
            self.mocap.cutoff_hz,
            0.1,
            self.mocap.rate_hz.max(0.2) / 2.0,
        );
        let f = join_key(prefix, "fault_injection");
        c.range(
            &f,
            "tick_delay_ms",
            self.fault_injection.tick_delay_ms,
            0.0,
            1000.0,
        );
        c.range(
            &f,
            "tick_delay_after_s",
            self.fault_injection.tick_delay_after_s,
            0.0,
            3600.0,
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn check(cfg: &FlyConfig) -> Result<(), crate::config::ConfigError> {
        let mut c = Checker::new();
        cfg.validate(&mut c, "fly");
        c.into_result(std::path::Path::new("quadpilot.toml"))
    }

    #[test]
    fn defaults_are_valid() {
        check(&FlyConfig::default()).unwrap();
    }

    #[test]
    fn bad_values_name_their_key() {
        let mut cfg = FlyConfig::default();
        cfg.mocap.cutoff_hz = 80.0;
        let e = check(&cfg).unwrap_err();
        assert_eq!(e.key, "fly.mocap.cutoff_hz");
        assert!(e.message.contains("0.1 ..= 50"), "{e}");
        let mut cfg = FlyConfig::default();
        cfg.fault_injection.tick_delay_ms = -1.0;
        assert_eq!(
            check(&cfg).unwrap_err().key,
            "fly.fault_injection.tick_delay_ms"
        );
    }
}
