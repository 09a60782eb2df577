//! Normalised throttle (SET_ATTITUDE_TARGET.thrust, 0..1) <-> collective thrust in newtons.
//!
//! The policy commands newtons; PX4 and ArduPilot take a normalised value that their mixers
//! turn into motor outputs. How many newtons a given value produces depends on the motors,
//! propellers and battery of the real vehicle, so the curve is calibrated from the one number a
//! flight log gives reliably: the hover throttle (PX4's MPC_THR_HOVER), the value that holds
//! altitude. The shape is PX4's motor model (THR_MDL_FAC): thrust is proportional to
//! `k u^2 + (1 - k) u`, with `k = 0` linear (PX4's default, and ArduPilot's thrust after its
//! MOT_THST_EXPO linearisation) and `k = 1` quadratic.

use serde::{Deserialize, Serialize};

/// Normalised throttle <-> thrust, N.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ThrustCurve {
    /// Collective thrust at throttle 1, N.
    thrust_max: f64,
    /// Shape factor k in [0, 1].
    factor: f64,
}

/// `[link.thrust_curve]` / `[sitl]` knobs of a curve.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ThrustCurveConfig {
    /// Throttle that holds altitude, 0..1 (calibrated on the vehicle; the SITL prints its own).
    pub hover_throttle: f64,
    /// Shape factor k of `k u^2 + (1 - k) u` (PX4 THR_MDL_FAC), 0..1.
    pub model_factor: f64,
}

impl ThrustCurve {
    /// A curve reaching `thrust_max` N at throttle 1. Inputs are assumed validated (config);
    /// out-of-range values are clamped so the mapping stays finite and monotonic.
    pub fn new(thrust_max: f64, factor: f64) -> Self {
        Self {
            thrust_max: if thrust_max.is_finite() && thrust_max > 0.0 {
                thrust_max
            } else {
                1.0
            },
            factor: if factor.is_finite() {
                factor.clamp(0.0, 1.0)
            } else {
                0.0
            },
        }
    }

    /// The curve on which `hover_throttle` produces `hover_thrust` N.
    pub fn from_hover(hover_thrust: f64, hover_throttle: f64, factor: f64) -> Self {
        let shape = Self::new(1.0, factor);
        let h = hover_throttle.clamp(1e-3, 1.0);
        Self::new(hover_thrust / shape.shape(h), factor)
    }

    /// From config, for a vehicle whose hover thrust is `hover_thrust` N (m g).
    pub fn from_config(cfg: &ThrustCurveConfig, hover_thrust: f64) -> Self {
        Self::from_hover(hover_thrust, cfg.hover_throttle, cfg.model_factor)
    }

    fn shape(&self, u: f64) -> f64 {
        self.factor * u * u + (1.0 - self.factor) * u
    }

    /// Collective thrust, N, for normalised throttle `u` (clamped to [0, 1]; NaN gives 0).
    pub fn thrust(&self, u: f64) -> f64 {
        let u = if u.is_nan() { 0.0 } else { u.clamp(0.0, 1.0) };
        self.thrust_max * self.shape(u)
    }

    /// Normalised throttle for `thrust` N (clamped to what the curve can give; NaN gives 0).
    pub fn throttle(&self, thrust: f64) -> f64 {
        if thrust.is_nan() {
            return 0.0;
        }
        let y = (thrust / self.thrust_max).clamp(0.0, 1.0);
        let k = self.factor;
        if k < 1e-9 {
            return y;
        }
        // k u^2 + (1 - k) u - y = 0, positive root.
        let b = 1.0 - k;
        ((-b + (b * b + 4.0 * k * y).sqrt()) / (2.0 * k)).clamp(0.0, 1.0)
    }

    /// Thrust at throttle 1, N.
    pub fn thrust_max(&self) -> f64 {
        self.thrust_max
    }

    pub fn factor(&self) -> f64 {
        self.factor
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn linear_curve_of_the_paper_vehicle_hovers_at_0_173() {
        let c = ThrustCurve::new(34.0, 0.0);
        let hover = 0.6 * 9.81;
        assert!((c.throttle(hover) - 0.17312).abs() < 1e-4);
        assert!((c.thrust(0.5) - 17.0).abs() < 1e-12);
    }

    #[test]
    fn hover_calibration_reproduces_hover() {
        for k in [0.0, 0.3, 1.0] {
            let c = ThrustCurve::from_hover(5.886, 0.4, k);
            assert!((c.thrust(0.4) - 5.886).abs() < 1e-9, "k {k}");
            assert!((c.throttle(5.886) - 0.4).abs() < 1e-9, "k {k}");
        }
    }

    #[test]
    fn inverse_and_clamping() {
        let c = ThrustCurve::new(20.0, 0.6);
        for i in 0..=100 {
            let u = i as f64 / 100.0;
            assert!((c.throttle(c.thrust(u)) - u).abs() < 1e-9);
        }
        assert_eq!(c.throttle(-5.0), 0.0);
        assert_eq!(c.throttle(1e9), 1.0);
        assert_eq!(c.thrust(2.0), 20.0);
        assert_eq!(c.thrust(f64::NAN), 0.0);
        assert_eq!(c.throttle(f64::NAN), 0.0);
    }
}
