//! The safety gate: a pure function from evidence (sample ages, link state, action finiteness,
//! deadline overruns, geofence, tilt, operator kill) to who flies the vehicle and why.
//!
//! It does no I/O and keeps no clock of its own, so every failsafe is a row in a table-driven
//! unit test. The daemon calls [`SafetyGate::assess`] once per control tick, before sending
//! anything, and logs every change of [`Verdict`] with its reason string (the same string
//! `quadpilot ctl status` shows).

use crate::config::{Checker, Validate};
use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

/// What the gate can decide to do when something is wrong.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FailsafeAction {
    /// The daemon's classical controller holds position where the failsafe happened.
    Hover,
    /// The daemon's classical controller lands where it is.
    Land,
    /// Leave OFFBOARD / stop streaming: the autopilot's own failsafe takes over.
    Handover,
}

/// Who is flying.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Authority {
    /// The learned policy.
    Policy,
    /// The classical controller, holding position.
    Hover,
    /// The classical controller, landing.
    Land,
    /// The autopilot (we leave OFFBOARD and stop streaming).
    Autopilot,
    /// Motors stopped: force disarm.
    Killed,
}

pub use crate::operator::command::Reason;

/// The gate's decision for one tick.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Verdict {
    pub authority: Authority,
    /// `None` while the policy flies normally.
    pub reason: Option<Reason>,
}

impl Verdict {
    pub const NOMINAL: Verdict = Verdict {
        authority: Authority::Policy,
        reason: None,
    };

    /// Human-readable reason, `"nominal"` when none.
    pub fn describe(&self) -> String {
        match self.reason {
            None => "nominal".to_string(),
            Some(r) => r.to_string(),
        }
    }
}

/// What the daemon knows at one tick.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Evidence {
    /// Age of the newest state sample, s (`f64::INFINITY` if none yet).
    pub state_age_s: f64,
    /// Age beyond which the state is stale now, s ([`SafetyConfig::stale_after_s`]).
    pub state_limit_s: f64,
    /// The newest state is finite.
    pub state_finite: bool,
    /// Age of the autopilot's newest HEARTBEAT, s.
    pub autopilot_age_s: f64,
    /// The policy's action this tick is finite (true when no policy ran).
    pub action_finite: bool,
    /// Control ticks in a row that missed their deadline.
    pub consecutive_overruns: u32,
    /// Position, world ENU, m.
    pub position: Vector3<f64>,
    /// Angle between body z and world z, rad.
    pub tilt_rad: f64,
    /// An agile task (racing, stabilize) is flying: `agile_tilt_max_deg` bounds the tilt
    /// instead of `tilt_max_deg`.
    pub agile: bool,
    /// The vehicle is descending to land or is on the ground disarming: the geofence's floor
    /// does not apply (the ground is where it goes; an estimate whose height drifted puts
    /// that ground below the floor, as PX4 SIH's does by ~0.5 m in 20 s).
    pub landing: bool,
    /// The operator asked for a kill.
    pub operator_kill: bool,
}

impl Evidence {
    /// Evidence of a healthy vehicle hovering at `p` (a starting point for tests and replays).
    pub fn healthy(p: Vector3<f64>) -> Self {
        Self {
            state_age_s: 0.0,
            state_limit_s: f64::INFINITY,
            state_finite: true,
            autopilot_age_s: 0.0,
            action_finite: true,
            consecutive_overruns: 0,
            position: p,
            tilt_rad: 0.0,
            agile: false,
            landing: false,
            operator_kill: false,
        }
    }
}

/// `[safety]` of `config/quadpilot.toml`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SafetyConfig {
    /// Newest state older than this many measured stream periods is stale.
    pub state_timeout_periods: f64,
    /// ... and never older than this, s (the limit until the period is measured).
    pub state_timeout_s: f64,
    pub state_stale_action: FailsafeAction,
    /// No frame from the autopilot for this long means the link is lost, s.
    pub autopilot_timeout_s: f64,
    pub action_non_finite_action: FailsafeAction,
    /// Ticks in a row past their deadline before the failsafe acts.
    pub max_consecutive_overruns: u32,
    pub overrun_action: FailsafeAction,
    /// Geofence box, world ENU, m.
    pub geofence_min_m: [f64; 3],
    pub geofence_max_m: [f64; 3],
    pub geofence_action: FailsafeAction,
    /// Tilt limit of hover, land, track and the handshake phases, deg.
    pub tilt_max_deg: f64,
    /// Tilt limit while racing or stabilize flies (their policies bank past 90 deg through
    /// turns and hard braking by design), deg. At least `tilt_max_deg`.
    pub agile_tilt_max_deg: f64,
    pub tilt_action: FailsafeAction,
    /// What state can be true ([`super::plausible`]).
    pub plausible: super::plausible::PlausibleConfig,
}

impl Default for SafetyConfig {
    fn default() -> Self {
        Self {
            state_timeout_periods: 8.0,
            state_timeout_s: 0.3,
            state_stale_action: FailsafeAction::Handover,
            autopilot_timeout_s: 1.5,
            action_non_finite_action: FailsafeAction::Hover,
            max_consecutive_overruns: 5,
            overrun_action: FailsafeAction::Hover,
            geofence_min_m: [-30.0, -30.0, -0.5],
            geofence_max_m: [30.0, 30.0, 20.0],
            geofence_action: FailsafeAction::Land,
            tilt_max_deg: 80.0,
            agile_tilt_max_deg: 120.0,
            tilt_action: FailsafeAction::Hover,
            plausible: super::plausible::PlausibleConfig::default(),
        }
    }
}

impl SafetyConfig {
    /// How old the state may be given the measured stream period (`NaN` or `None`: unknown).
    pub fn stale_after_s(&self, period_s: f64) -> f64 {
        crate::link::streams::stale_after_s(
            Some(period_s).filter(|p| p.is_finite()),
            self.state_timeout_periods,
            self.state_timeout_s,
        )
    }
}

impl Validate for SafetyConfig {
    fn validate(&self, c: &mut Checker, prefix: &str) {
        self.plausible
            .validate(c, &crate::config::join_key(prefix, "plausible"));
        c.range(prefix, "state_timeout_s", self.state_timeout_s, 0.005, 5.0);
        c.range(
            prefix,
            "state_timeout_periods",
            self.state_timeout_periods,
            1.0,
            100.0,
        );
        c.range(
            prefix,
            "autopilot_timeout_s",
            self.autopilot_timeout_s,
            0.1,
            30.0,
        );
        c.range_u(
            prefix,
            "max_consecutive_overruns",
            self.max_consecutive_overruns as u64,
            1,
            1000,
        );
        c.range(prefix, "tilt_max_deg", self.tilt_max_deg, 5.0, 180.0);
        c.range(
            prefix,
            "agile_tilt_max_deg",
            self.agile_tilt_max_deg,
            5.0,
            180.0,
        );
        if self.agile_tilt_max_deg < self.tilt_max_deg {
            c.fail(
                prefix,
                "agile_tilt_max_deg",
                format!(
                    "{} deg is below tilt_max_deg {} deg; allowed: >= tilt_max_deg",
                    self.agile_tilt_max_deg, self.tilt_max_deg
                ),
            );
        }
        c.range_all(
            prefix,
            "geofence_min_m",
            &self.geofence_min_m,
            -10_000.0,
            10_000.0,
        );
        c.range_all(
            prefix,
            "geofence_max_m",
            &self.geofence_max_m,
            -10_000.0,
            10_000.0,
        );
        for i in 0..3 {
            if !(self.geofence_min_m[i] < self.geofence_max_m[i]) {
                c.fail(
                    prefix,
                    &format!("geofence_max_m[{i}]"),
                    format!(
                        "{} is not above geofence_min_m[{i}] = {}; allowed: a box with min < max on every axis",
                        self.geofence_max_m[i], self.geofence_min_m[i]
                    ),
                );
            }
        }
        if self.state_stale_action != FailsafeAction::Handover {
            c.fail(
                prefix,
                "state_stale_action",
                "without state the daemon cannot fly the classical controller either; allowed: handover",
            );
        }
    }
}

/// The gate: configuration plus the latched verdict.
#[derive(Debug, Clone)]
pub struct SafetyGate {
    cfg: SafetyConfig,
    latched: Verdict,
}

fn authority_of(a: FailsafeAction) -> Authority {
    match a {
        FailsafeAction::Hover => Authority::Hover,
        FailsafeAction::Land => Authority::Land,
        FailsafeAction::Handover => Authority::Autopilot,
    }
}

/// How severe an authority is: a failsafe never steps down to a less severe one by itself.
fn severity(a: Authority) -> u8 {
    match a {
        Authority::Policy => 0,
        Authority::Hover => 1,
        Authority::Land => 2,
        Authority::Autopilot => 3,
        Authority::Killed => 4,
    }
}

impl SafetyGate {
    pub fn new(cfg: SafetyConfig) -> Self {
        Self {
            cfg,
            latched: Verdict::NOMINAL,
        }
    }

    pub fn config(&self) -> &SafetyConfig {
        &self.cfg
    }

    /// The verdict now in force.
    pub fn verdict(&self) -> Verdict {
        self.latched
    }

    /// What the evidence alone demands this tick, most severe first; `None` if all is well.
    pub fn check(&self, e: &Evidence) -> Option<(Authority, Reason)> {
        let c = &self.cfg;
        if e.operator_kill {
            return Some((Authority::Killed, Reason::OperatorKill));
        }
        if !(e.autopilot_age_s <= c.autopilot_timeout_s) {
            return Some((
                Authority::Autopilot,
                Reason::AutopilotLinkLost {
                    age_s: e.autopilot_age_s,
                },
            ));
        }
        if !(e.state_age_s <= e.state_limit_s.min(c.state_timeout_s)) {
            return Some((
                authority_of(c.state_stale_action),
                Reason::StateStale {
                    age_s: e.state_age_s,
                },
            ));
        }
        if !e.state_finite {
            return Some((Authority::Autopilot, Reason::StateNonFinite));
        }
        let p = e.position;
        let floor = if e.landing {
            f64::NEG_INFINITY
        } else {
            c.geofence_min_m[2]
        };
        let min = [c.geofence_min_m[0], c.geofence_min_m[1], floor];
        let inside = (0..3).all(|i| p[i] >= min[i] && p[i] <= c.geofence_max_m[i]);
        if !inside {
            return Some((
                authority_of(c.geofence_action),
                Reason::Geofence {
                    position: [p.x, p.y, p.z],
                },
            ));
        }
        let tilt_max = if e.agile {
            c.agile_tilt_max_deg
        } else {
            c.tilt_max_deg
        };
        if !(e.tilt_rad.to_degrees() <= tilt_max) {
            return Some((
                authority_of(c.tilt_action),
                Reason::Tilt {
                    tilt_deg: e.tilt_rad.to_degrees(),
                },
            ));
        }
        if !e.action_finite {
            return Some((
                authority_of(c.action_non_finite_action),
                Reason::ActionNonFinite,
            ));
        }
        if e.consecutive_overruns >= c.max_consecutive_overruns {
            return Some((
                authority_of(c.overrun_action),
                Reason::DeadlineOverrun {
                    consecutive: e.consecutive_overruns,
                },
            ));
        }
        None
    }

    /// Assess one tick. A failsafe latches: once the policy lost authority it stays with the
    /// failsafe (escalating if something worse happens) until [`Self::reset`].
    pub fn assess(&mut self, e: &Evidence) -> Verdict {
        if let Some((authority, reason)) = self.check(e) {
            if severity(authority) > severity(self.latched.authority) {
                self.latched = Verdict {
                    authority,
                    reason: Some(reason),
                };
            }
        }
        self.latched
    }

    /// The operator asks for hover or land on purpose (not a fault); never lowers a failsafe.
    pub fn request(&mut self, authority: Authority) {
        if severity(authority) > severity(self.latched.authority) {
            self.latched = Verdict {
                authority,
                reason: Some(Reason::OperatorRequest),
            };
        }
    }

    /// The autopilot took control by leaving the offboard mode: the verdict says so (status and
    /// log agree), whatever the gate had decided before.
    pub fn autopilot_took_over(&mut self, mode: &'static str) {
        self.latched = Verdict {
            authority: Authority::Autopilot,
            reason: Some(Reason::AutopilotTookOver { mode }),
        };
    }

    /// The operator hands control back to the policy. Refused (returns the reason) while the
    /// evidence still demands a failsafe, or after a kill or a handover.
    pub fn reset(&mut self, e: &Evidence) -> Result<(), String> {
        if matches!(
            self.latched.authority,
            Authority::Killed | Authority::Autopilot
        ) {
            return Err(format!(
                "cannot resume after {}: {}",
                match self.latched.authority {
                    Authority::Killed => "a kill",
                    _ => "handing control to the autopilot",
                },
                self.latched.describe()
            ));
        }
        if let Some((_, reason)) = self.check(e) {
            return Err(format!("cannot resume: {reason}"));
        }
        self.latched = Verdict::NOMINAL;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn gate() -> SafetyGate {
        SafetyGate::new(SafetyConfig::default())
    }

    fn healthy() -> Evidence {
        Evidence::healthy(Vector3::new(0.0, 0.0, 2.0))
    }

    #[test]
    fn each_failsafe_maps_to_its_authority_and_reason() {
        type Case = (&'static str, fn(&mut Evidence), Authority, &'static str);
        let cases: [Case; 9] = [
            ("nominal", |_| {}, Authority::Policy, "nominal"),
            (
                "kill",
                |e| e.operator_kill = true,
                Authority::Killed,
                "operator kill",
            ),
            (
                "link",
                |e| e.autopilot_age_s = 2.0,
                Authority::Autopilot,
                "autopilot link lost",
            ),
            (
                "stale",
                |e| e.state_age_s = 0.5,
                Authority::Autopilot,
                "state stale",
            ),
            (
                "no state yet",
                |e| e.state_age_s = f64::INFINITY,
                Authority::Autopilot,
                "state stale",
            ),
            (
                "nan action",
                |e| e.action_finite = false,
                Authority::Hover,
                "policy output not finite",
            ),
            (
                "overrun",
                |e| e.consecutive_overruns = 5,
                Authority::Hover,
                "deadline overrun",
            ),
            (
                "fence",
                |e| e.position.z = 25.0,
                Authority::Land,
                "geofence breach",
            ),
            (
                "tilt",
                |e| e.tilt_rad = 1.5,
                Authority::Hover,
                "tilt 85.9 deg",
            ),
        ];
        for (name, mutate, authority, reason) in cases {
            let mut e = healthy();
            mutate(&mut e);
            let mut g = gate();
            let v = g.assess(&e);
            assert_eq!(v.authority, authority, "{name}");
            assert!(v.describe().contains(reason), "{name}: {}", v.describe());
        }
    }

    #[test]
    fn below_thresholds_nothing_triggers() {
        let mut e = healthy();
        e.state_age_s = 0.09;
        e.autopilot_age_s = 1.4;
        e.consecutive_overruns = 4;
        e.tilt_rad = 79f64.to_radians();
        e.position = Vector3::new(29.9, -29.9, 19.9);
        assert_eq!(gate().assess(&e), Verdict::NOMINAL);
    }

    #[test]
    fn stale_is_judged_in_measured_stream_periods_within_the_bound() {
        let cfg = SafetyConfig::default();
        // 50 Hz measured: 8 periods = 0.16 s; one or three late samples are not a failsafe.
        let limit = cfg.stale_after_s(0.02);
        assert!((limit - 0.16).abs() < 1e-12, "{limit}");
        let mut e = healthy();
        e.state_limit_s = limit;
        e.state_age_s = 0.07;
        assert_eq!(gate().assess(&e), Verdict::NOMINAL);
        e.state_age_s = 0.17;
        assert_eq!(gate().assess(&e).authority, Authority::Autopilot);
        // A 10 Hz stream would allow 0.8 s: the bound holds it to state_timeout_s.
        assert_eq!(cfg.stale_after_s(0.1), cfg.state_timeout_s);
        // Unmeasured: the bound.
        assert_eq!(cfg.stale_after_s(f64::NAN), cfg.state_timeout_s);
        e.state_limit_s = cfg.stale_after_s(f64::NAN);
        e.state_age_s = 0.29;
        assert_eq!(gate().assess(&e), Verdict::NOMINAL);
    }

    #[test]
    fn agile_tasks_have_their_own_tilt_limit() {
        let mut e = healthy();
        e.tilt_rad = 100f64.to_radians();
        assert_eq!(gate().assess(&e).authority, Authority::Hover, "hover limit");
        e.agile = true;
        assert_eq!(
            gate().assess(&e),
            Verdict::NOMINAL,
            "racing banks at 100 deg"
        );
        e.tilt_rad = 121f64.to_radians();
        let v = gate().assess(&e);
        assert_eq!(v.authority, Authority::Hover);
        assert!(v.describe().contains("tilt 121.0 deg"), "{}", v.describe());
    }

    #[test]
    fn nan_evidence_fails_safe() {
        let mut e = healthy();
        e.state_age_s = f64::NAN;
        assert_eq!(gate().assess(&e).authority, Authority::Autopilot);
        let mut e = healthy();
        e.tilt_rad = f64::NAN;
        assert_eq!(gate().assess(&e).authority, Authority::Hover);
    }

    #[test]
    fn failsafe_latches_escalates_and_resets_only_when_clear() {
        let mut g = gate();
        let mut e = healthy();
        e.action_finite = false;
        assert_eq!(g.assess(&e).authority, Authority::Hover);
        // evidence clears, the failsafe stays
        assert_eq!(g.assess(&healthy()).authority, Authority::Hover);
        // a worse problem escalates
        let mut fence = healthy();
        fence.position.x = 40.0;
        assert_eq!(g.assess(&fence).authority, Authority::Land);
        // a milder one does not step down
        assert_eq!(g.assess(&e).authority, Authority::Land);
        // reset refused while the fence is still breached
        assert!(g.reset(&fence).unwrap_err().contains("geofence"));
        g.reset(&healthy()).unwrap();
        assert_eq!(g.verdict(), Verdict::NOMINAL);
    }

    #[test]
    fn kill_and_handover_cannot_be_reset() {
        let mut g = gate();
        let mut e = healthy();
        e.operator_kill = true;
        g.assess(&e);
        assert!(g.reset(&healthy()).is_err());
        let mut g = gate();
        let mut e = healthy();
        e.autopilot_age_s = 10.0;
        g.assess(&e);
        assert!(g.reset(&healthy()).unwrap_err().contains("autopilot"));
    }

    #[test]
    fn the_geofence_floor_does_not_apply_while_landing_but_its_walls_do() {
        let g = gate();
        let mut e = healthy();
        e.position = Vector3::new(1.0, 1.0, -0.6);
        assert!(
            matches!(g.check(&e), Some((_, Reason::Geofence { .. }))),
            "flying: below the floor"
        );
        e.landing = true;
        assert_eq!(g.check(&e), None, "landing: the ground is where it goes");
        e.position = Vector3::new(31.0, 1.0, -0.6);
        assert!(
            matches!(g.check(&e), Some((_, Reason::Geofence { .. }))),
            "landing: a wall"
        );
    }

    #[test]
    fn operator_requests_do_not_lower_a_failsafe() {
        let mut g = gate();
        g.request(Authority::Hover);
        assert_eq!(g.verdict().authority, Authority::Hover);
        g.request(Authority::Land);
        assert_eq!(g.verdict().authority, Authority::Land);
        g.request(Authority::Hover);
        assert_eq!(g.verdict().authority, Authority::Land);
        assert_eq!(g.verdict().describe(), "operator request");
    }

    #[test]
    fn config_rejects_inverted_fence_and_non_handover_stale_action() {
        let mut cfg = SafetyConfig::default();
        cfg.geofence_min_m[2] = 30.0;
        let mut c = Checker::new();
        cfg.validate(&mut c, "safety");
        let err = c.into_result(std::path::Path::new("q.toml")).unwrap_err();
        assert_eq!(err.key, "safety.geofence_max_m[2]");
        let mut cfg = SafetyConfig::default();
        cfg.state_stale_action = FailsafeAction::Hover;
        let mut c = Checker::new();
        cfg.validate(&mut c, "safety");
        let err = c.into_result(std::path::Path::new("q.toml")).unwrap_err();
        assert!(err.message.contains("allowed: handover"));
    }
}
