//! State that cannot be true is refused before the control loop sees it.
//!
//! A sample is checked against the last one taken: its position must lie where the last
//! velocity, and any acceleration up to `accel_mps2`, could have carried the vehicle in the
//! time between them (plus `margin_m` of noise), its velocity within `accel_mps2` of the last
//! one's, and no value may be absurd (position beyond `max_position_m` of the origin, speed
//! beyond `max_speed_mps`, body rate beyond `max_rate_radps`, a quaternion far from unit
//! length). A refused sample counts as missing: the control loop keeps the last trusted state,
//! and the stale-state failsafe acts if no trusted sample follows. As time passes the reachable
//! region grows, so a true jump (an estimator reset) is taken once it is physically possible,
//! while a spoofed or glitched sample a kilometre off never is. Every failsafe landing therefore
//! descends where the vehicle was last trusted to be, not towards an outlier.
//!
//! Pure; the I/O side calls [`Plausibility::check`] on every assembled state.

use crate::physics::QuadState;
use serde::{Deserialize, Serialize};

/// `[safety.plausible]` of config/quadpilot.toml.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PlausibleConfig {
    /// The largest acceleration the vehicle can have, m/s² (the paper's vehicle: thrust-to-
    /// weight 5.8, about 47 m/s² of thrust plus gravity).
    pub accel_mps2: f64,
    /// Position noise allowed on top, m.
    pub margin_m: f64,
    /// Velocity noise allowed on top, m/s.
    pub margin_mps: f64,
    pub max_position_m: f64,
    pub max_speed_mps: f64,
    pub max_rate_radps: f64,
}

impl Default for PlausibleConfig {
    fn default() -> Self {
        Self {
            accel_mps2: 60.0,
            margin_m: 0.3,
            margin_mps: 1.0,
            max_position_m: 1000.0,
            max_speed_mps: 40.0,
            max_rate_radps: 35.0,
        }
    }
}

impl crate::config::Validate for PlausibleConfig {
    fn validate(&self, c: &mut crate::config::Checker, prefix: &str) {
        c.range(prefix, "accel_mps2", self.accel_mps2, 1.0, 1000.0);
        c.range(prefix, "margin_m", self.margin_m, 0.0, 100.0);
        c.range(prefix, "margin_mps", self.margin_mps, 0.0, 100.0);
        c.range(prefix, "max_position_m", self.max_position_m, 1.0, 1e7);
        c.range(prefix, "max_speed_mps", self.max_speed_mps, 1.0, 1000.0);
        c.range(prefix, "max_rate_radps", self.max_rate_radps, 1.0, 1000.0);
    }
}

/// Why a sample was refused.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Implausible {
    /// A value no vehicle state has (non-finite, too far, too fast, not a rotation).
    Absurd(&'static str),
    /// `jump_m` from where the last trusted state could have got to, with `allowed_m` allowed.
    Jump { jump_m: f64, allowed_m: f64 },
    /// A velocity change of `dv_mps` with `allowed_mps` allowed.
    VelocityJump { dv_mps: f64, allowed_mps: f64 },
}

impl std::fmt::Display for Implausible {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Implausible::Absurd(what) => write!(f, "{what}"),
            Implausible::Jump { jump_m, allowed_m } => write!(
                f,
                "position {jump_m:.2} m from where the last trusted state could reach ({allowed_m:.2} m allowed)"
            ),
            Implausible::VelocityJump { dv_mps, allowed_mps } => write!(
                f,
                "velocity changed by {dv_mps:.2} m/s ({allowed_mps:.2} m/s allowed)"
            ),
        }
    }
}

/// The last trusted sample and the counts.
#[derive(Debug, Clone)]
pub struct Plausibility {
    cfg: PlausibleConfig,
    last: Option<QuadState>,
    pub refused: u64,
}

impl Plausibility {
    pub fn new(cfg: PlausibleConfig) -> Self {
        Self {
            cfg,
            last: None,
            refused: 0,
        }
    }

    /// Take `s` (its `t` in seconds, on the clock of the samples before it) or refuse it.
    pub fn check(&mut self, s: &QuadState) -> Result<(), Implausible> {
        let r = self.judge(s);
        match r {
            Ok(()) => self.last = Some(*s),
            Err(_) => self.refused += 1,
        }
        r
    }

    fn judge(&self, s: &QuadState) -> Result<(), Implausible> {
        let c = &self.cfg;
        if !s.is_finite() {
            return Err(Implausible::Absurd("a value is not finite"));
        }
        if s.p.norm() > c.max_position_m {
            return Err(Implausible::Absurd(
                "position beyond [safety.plausible] max_position_m",
            ));
        }
        if s.v.norm() > c.max_speed_mps {
            return Err(Implausible::Absurd(
                "speed beyond [safety.plausible] max_speed_mps",
            ));
        }
        if s.omega.norm() > c.max_rate_radps {
            return Err(Implausible::Absurd(
                "body rate beyond [safety.plausible] max_rate_radps",
            ));
        }
        let qn = s.q.coords.norm();
        if !(0.9..=1.1).contains(&qn) {
            return Err(Implausible::Absurd(
                "attitude quaternion far from unit length",
            ));
        }
        let Some(last) = &self.last else {
            return Ok(());
        };
        let dt = (s.t - last.t).max(0.0);
        let predicted = last.p + last.v * dt;
        let allowed_m = 0.5 * c.accel_mps2 * dt * dt + c.margin_m;
        let jump_m = (s.p - predicted).norm();
        if jump_m > allowed_m {
            return Err(Implausible::Jump { jump_m, allowed_m });
        }
        let allowed_mps = c.accel_mps2 * dt + c.margin_mps;
        let dv_mps = (s.v - last.v).norm();
        if dv_mps > allowed_mps {
            return Err(Implausible::VelocityJump {
                dv_mps,
                allowed_mps,
            });
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector3;

    fn at(t: f64, x: f64, vx: f64) -> QuadState {
        let mut s = QuadState::at_rest(Vector3::new(x, 0.0, 2.0));
        s.t = t;
        s.v.x = vx;
        s
    }

    #[test]
    fn a_sample_a_kilometre_off_is_refused_and_the_next_true_one_taken() {
        let mut p = Plausibility::new(PlausibleConfig::default());
        assert!(p.check(&at(0.0, 0.0, 10.0)).is_ok());
        // 20 ms later at 10 m/s: 0.2 m on, within noise.
        assert!(p.check(&at(0.02, 0.21, 10.0)).is_ok());
        let far = p.check(&at(0.04, 500.0, 10.0));
        assert!(matches!(far, Err(Implausible::Jump { .. })), "{far:?}");
        let absurd = p.check(&at(0.04, 1e6, 10.0));
        assert!(matches!(absurd, Err(Implausible::Absurd(_))), "{absurd:?}");
        // The truth goes on from the last trusted sample.
        assert!(p.check(&at(0.06, 0.61, 10.0)).is_ok());
        assert_eq!(p.refused, 2);
    }

    #[test]
    fn a_true_jump_is_taken_once_it_is_physically_possible() {
        let mut p = Plausibility::new(PlausibleConfig::default());
        assert!(p.check(&at(0.0, 0.0, 0.0)).is_ok());
        // An estimator reset 1 m over: refused at once, taken after about 0.15 s.
        assert!(p.check(&at(0.02, 1.0, 0.0)).is_err());
        assert!(p.check(&at(0.2, 1.0, 0.0)).is_ok());
    }

    #[test]
    fn velocity_jumps_and_broken_attitudes_are_refused() {
        let mut p = Plausibility::new(PlausibleConfig::default());
        assert!(p.check(&at(0.0, 0.0, 0.0)).is_ok());
        let v = p.check(&at(0.02, 0.0, 30.0));
        assert!(matches!(v, Err(Implausible::VelocityJump { .. })), "{v:?}");
        let mut s = at(0.02, 0.0, 0.0);
        s.q =
            nalgebra::UnitQuaternion::new_unchecked(nalgebra::Quaternion::new(2.0, 0.0, 0.0, 0.0));
        assert!(matches!(p.check(&s), Err(Implausible::Absurd(_))));
        let mut s = at(0.02, 0.0, 0.0);
        s.p.z = f64::NAN;
        assert!(matches!(p.check(&s), Err(Implausible::Absurd(_))));
    }
}
