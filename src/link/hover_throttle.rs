//! In-flight estimate of the hover throttle, as PX4's hover thrust estimator does it: the real
//! vehicle's thrust curve is never exactly `[link.thrust_curve] hover_throttle` (battery sag,
//! another propeller, a payload), and every newton the controllers command goes through that
//! number. Each airborne tick compares the throttle sent with the vertical acceleration it
//! produced; a first-order filter of the implied hover throttle, bounded to a band around the
//! configured value, re-calibrates the curve that both the policy's and the classical
//! controller's thrust go through.
//!
//! Model: the throttle `u` gives `T(u) = T_max shape(u)` along body z, so
//! `T(u) cos(tilt) = m (a_z + g)` and hover is `T(u_h) = m g`, hence
//! `shape(u_h) = shape(u) cos(tilt) g / (a_z + g + d v_z)`, with `d` the vehicle file's vertical
//! linear drag per kilogram. Samples are taken only where that model holds: in the air (above
//! the takeoff point), tilted less than 35 deg, not falling, vertical speed under 4 m/s.
//! Pure, no allocation.

use crate::link::thrust_curve::ThrustCurve;
use crate::physics::QuadState;
use serde::{Deserialize, Serialize};

/// `[link.thrust_curve.estimate]`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HoverEstimateConfig {
    /// Estimate in flight (false: fly the configured hover throttle as it is).
    pub enabled: bool,
    /// Time constant of the filter, s.
    pub time_constant_s: f64,
    /// The estimate stays within these factors of the configured hover throttle.
    pub range: [f64; 2],
}

impl crate::config::Validate for HoverEstimateConfig {
    fn validate(&self, c: &mut crate::config::Checker, prefix: &str) {
        c.range(prefix, "time_constant_s", self.time_constant_s, 0.1, 60.0);
        c.range(prefix, "range[0]", self.range[0], 0.2, 1.0);
        c.range(prefix, "range[1]", self.range[1], 1.0, 5.0);
    }
}

/// Largest tilt at which a sample is taken, rad.
const MAX_TILT_RAD: f64 = 35.0 * std::f64::consts::PI / 180.0;
/// Samples are taken this far above the takeoff point, m (ground contact carries weight).
const MIN_HEIGHT_M: f64 = 0.3;
/// ... and while slower than this vertically, m/s.
const MAX_VERTICAL_SPEED_MPS: f64 = 4.0;

/// The estimator and the curve it calibrates.
#[derive(Debug, Clone, Copy)]
pub struct HoverThrottle {
    cfg: HoverEstimateConfig,
    /// The configured value and the band around it.
    configured: f64,
    bounds: [f64; 2],
    estimate: f64,
    /// Collective thrust that holds the vehicle up, N (m g), and the curve's shape factor.
    hover_thrust_n: f64,
    factor: f64,
    gravity: f64,
    /// Vertical linear drag per kilogram, 1/s (0 without drag).
    drag_z_per_kg: f64,
    /// Samples taken.
    pub samples: u64,
    /// The estimate last reported (log lines are sent when it moves).
    reported: f64,
}

impl HoverThrottle {
    pub fn new(
        cfg: HoverEstimateConfig,
        configured: f64,
        factor: f64,
        hover_thrust_n: f64,
        gravity: f64,
        drag_z_per_kg: f64,
    ) -> Self {
        let bounds = [
            (configured * cfg.range[0]).max(0.01),
            (configured * cfg.range[1]).min(1.0),
        ];
        Self {
            cfg,
            configured,
            bounds,
            estimate: configured,
            hover_thrust_n,
            factor,
            gravity,
            drag_z_per_kg,
            samples: 0,
            reported: configured,
        }
    }

    /// The estimator the daemon flies for `vehicle` (the configured one) with its thrust curve
    /// `curve`: the one constructor of `fly` and `eval --robustness --hover-estimate`.
    pub fn for_vehicle(
        cfg: HoverEstimateConfig,
        curve: &crate::link::thrust_curve::ThrustCurveConfig,
        vehicle: &crate::physics::VehicleParams,
    ) -> Self {
        let drag_z_per_kg = if vehicle.drag {
            vehicle.drag_coefficients[2] / vehicle.mass
        } else {
            0.0
        };
        Self::new(
            cfg,
            curve.hover_throttle,
            curve.model_factor,
            vehicle.hover_thrust(),
            vehicle.gravity,
            drag_z_per_kg,
        )
    }

    pub fn configured(&self) -> f64 {
        self.configured
    }

    /// The hover throttle flown now.
    pub fn estimate(&self) -> f64 {
        self.estimate
    }

    /// The thrust curve calibrated at the current estimate.
    pub fn curve(&self) -> ThrustCurve {
        ThrustCurve::from_hover(self.hover_thrust_n, self.estimate, self.factor)
    }

    /// One tick: `throttle` was sent last tick and `s` (fresh, with its acceleration) is what
    /// followed; `ground_z` is the takeoff point's height. Returns whether a sample was taken.
    pub fn update(&mut self, throttle: f64, s: &QuadState, ground_z: f64, dt: f64) -> bool {
        if !self.cfg.enabled || !(dt > 0.0) || !s.is_finite() || !throttle.is_finite() {
            return false;
        }
        let tilt = s.tilt();
        let lift = s.acc.z + self.gravity + self.drag_z_per_kg * s.v.z;
        if s.p.z - ground_z < MIN_HEIGHT_M
            || tilt > MAX_TILT_RAD
            || s.v.z.abs() > MAX_VERTICAL_SPEED_MPS
            || lift < 0.3 * self.gravity
            || throttle <= 0.0
        {
            return false;
        }
        let unit = ThrustCurve::new(1.0, self.factor);
        let implied = unit.throttle(unit.thrust(throttle) * tilt.cos() * self.gravity / lift);
        if !implied.is_finite() {
            return false;
        }
        let implied = implied.clamp(self.bounds[0], self.bounds[1]);
        let alpha = (dt / self.cfg.time_constant_s).min(1.0);
        self.estimate += alpha * (implied - self.estimate);
        self.estimate = self.estimate.clamp(self.bounds[0], self.bounds[1]);
        self.samples += 1;
        true
    }

    /// `Some(estimate)` when it moved more than 5 % from the value last reported.
    pub fn report(&mut self) -> Option<f64> {
        if (self.estimate - self.reported).abs() > 0.05 * self.reported {
            self.reported = self.estimate;
            Some(self.estimate)
        } else {
            None
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector3;

    fn cfg() -> HoverEstimateConfig {
        HoverEstimateConfig {
            enabled: true,
            time_constant_s: 1.0,
            range: [0.6, 1.6],
        }
    }

    /// A vehicle whose true hover throttle is `true_hover`, flown at `throttle`: its vertical
    /// acceleration.
    fn hovering(true_hover: f64, throttle: f64) -> QuadState {
        let g = 9.81;
        let mut s = QuadState::at_rest(Vector3::new(0.0, 0.0, 2.0));
        s.acc.z = g * throttle / true_hover - g;
        s
    }

    #[test]
    fn converges_to_the_true_hover_throttle_within_a_few_time_constants() {
        let mut h = HoverThrottle::new(cfg(), 0.173, 0.0, 0.6 * 9.81, 9.81, 0.0);
        let true_hover = 0.173 * 1.3;
        for _ in 0..250 {
            // Flying the current estimate, as the controllers would.
            let u = h.estimate();
            assert!(h.update(u, &hovering(true_hover, u), 0.0, 0.02));
        }
        assert!(
            (h.estimate() - true_hover).abs() < 0.002,
            "{}",
            h.estimate()
        );
        // The curve now maps the hover thrust to the true hover throttle.
        let u = h.curve().throttle(0.6 * 9.81);
        assert!((u - h.estimate()).abs() < 1e-9);
        assert!(h.report().is_some());
        assert!(h.report().is_none(), "reported once");
    }

    #[test]
    fn bounded_and_only_sampled_where_the_model_holds() {
        let mut h = HoverThrottle::new(cfg(), 0.2, 0.0, 5.9, 9.81, 0.0);
        // A wildly wrong implied value is held to the band.
        for _ in 0..1000 {
            h.update(0.9, &hovering(0.2, 0.2), 0.0, 0.02);
        }
        assert!((h.estimate() - 0.32).abs() < 1e-9, "{}", h.estimate());
        let mut h = HoverThrottle::new(cfg(), 0.2, 0.0, 5.9, 9.81, 0.0);
        let mut on_ground = hovering(0.3, 0.2);
        on_ground.p.z = 0.1;
        assert!(!h.update(0.2, &on_ground, 0.0, 0.02), "on the ground");
        let mut banked = hovering(0.3, 0.2);
        banked.q = nalgebra::UnitQuaternion::from_euler_angles(0.8, 0.0, 0.0);
        assert!(!h.update(0.2, &banked, 0.0, 0.02), "banked 46 deg");
        let mut falling = hovering(0.3, 0.2);
        falling.acc.z = -9.0;
        assert!(!h.update(0.2, &falling, 0.0, 0.02), "free fall");
        let off = HoverEstimateConfig {
            enabled: false,
            ..cfg()
        };
        let mut h = HoverThrottle::new(off, 0.2, 0.0, 5.9, 9.81, 0.0);
        assert!(!h.update(0.25, &hovering(0.3, 0.25), 0.0, 0.02));
        assert_eq!(h.estimate(), 0.2);
    }

    #[test]
    fn vertical_drag_is_part_of_the_lift_in_a_climb() {
        // Climbing at 3 m/s against 0.2 N s/m on 0.6 kg, at exactly the true hover throttle
        // plus what the drag takes: the estimate stays at the true value.
        let (g, d) = (9.81, 0.2 / 0.6);
        let mut h = HoverThrottle::new(cfg(), 0.2, 0.0, 0.6 * g, g, d);
        let mut s = QuadState::at_rest(Vector3::new(0.0, 0.0, 2.0));
        s.v.z = 3.0;
        let u = 0.2 * (g + d * 3.0) / g;
        for _ in 0..200 {
            assert!(h.update(u, &s, 0.0, 0.02));
        }
        assert!((h.estimate() - 0.2).abs() < 1e-9, "{}", h.estimate());
    }

    #[test]
    fn a_quadratic_curve_is_inverted_through_its_shape() {
        // k = 1: thrust ~ u^2, so the hover throttle scales with sqrt of the thrust ratio.
        let mut h = HoverThrottle::new(cfg(), 0.4, 1.0, 5.9, 9.81, 0.0);
        let g = 9.81;
        for _ in 0..500 {
            let u = h.estimate();
            let mut s = QuadState::at_rest(Vector3::new(0.0, 0.0, 2.0));
            let true_hover: f64 = 0.48;
            s.acc.z = g * (u * u) / (true_hover * true_hover) - g;
            h.update(u, &s, 0.0, 0.02);
        }
        assert!((h.estimate() - 0.48).abs() < 0.002, "{}", h.estimate());
    }
}
