//! How a real vehicle differs from the one in `config/quadrotor.toml`: one factor per thing
//! every vehicle gets a little wrong (docs/DESIGN.md §15). Applied to [`VehicleParams`] to give
//! the plant a controller flies while it still believes the configured numbers; used by
//! `eval --robustness` (one factor at a time) and by training's per-episode randomisation
//! (`config/tasks.toml` `[randomisation]`). The control latency is the setpoint link's, not the
//! vehicle's: [`crate::tasks::channel`].

use super::model::{Px4RateGains, RateLoopKind, VehicleParams};

/// Factors on the configured vehicle; [`Variation::NOMINAL`] changes nothing.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Variation {
    /// Mass factor (inertia unchanged).
    pub mass: f64,
    /// The vehicle needs this factor times the configured hover throttle to hover: its
    /// motors make 1 / this of the thrust the controller asks for.
    pub hover_throttle: f64,
    /// Rate-loop bandwidth factor: the PI's kp times this and ki times its square; PX4's
    /// PID has its MC_*RATE_K times this.
    pub rate_bandwidth: f64,
    /// Motor time constant factor.
    pub motor_tau: f64,
    /// Linear drag factor (0 = no drag).
    pub drag: f64,
    /// Fly PX4's rate controller with these gains instead of the configured PI.
    pub px4_rate_loop: Option<Px4RateGains>,
}

impl Variation {
    pub const NOMINAL: Self = Self {
        mass: 1.0,
        hover_throttle: 1.0,
        rate_bandwidth: 1.0,
        motor_tau: 1.0,
        drag: 1.0,
        px4_rate_loop: None,
    };

    pub fn is_nominal(&self) -> bool {
        *self == Self::NOMINAL
    }

    /// The plant: `base` with these factors applied. Each factor multiplies, so 1 leaves the
    /// number bit for bit as it was.
    pub fn apply(&self, base: &VehicleParams) -> VehicleParams {
        let mut p = base.clone();
        p.mass *= self.mass;
        p.thrust_response = base.thrust_response / self.hover_throttle;
        p.motor_time_constant *= self.motor_tau;
        for c in &mut p.drag_coefficients {
            *c *= self.drag;
        }
        let s = self.rate_bandwidth;
        match self.px4_rate_loop {
            Some(mut g) => {
                for a in &mut g.axes {
                    a.k *= s;
                }
                p.rate_loop = RateLoopKind::Px4(g);
            }
            None => {
                for i in 0..3 {
                    p.rate_kp[i] *= s;
                    p.rate_ki[i] *= s * s;
                }
            }
        }
        p
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nominal_changes_nothing_and_each_factor_its_own_number() {
        let base = VehicleParams::paper();
        assert_eq!(Variation::NOMINAL.apply(&base), base);
        let v = Variation {
            mass: 1.2,
            hover_throttle: 1.3,
            rate_bandwidth: 2.0,
            motor_tau: 0.5,
            drag: 3.0,
            ..Variation::NOMINAL
        };
        let p = v.apply(&base);
        assert!((p.mass - 0.72).abs() < 1e-12);
        assert!((p.thrust_response - 1.0 / 1.3).abs() < 1e-12);
        assert_eq!(p.rate_kp, [30.0, 30.0, 16.0]);
        assert_eq!(p.rate_ki, [20.0, 20.0, 8.0]);
        assert!((p.motor_time_constant - 0.0165).abs() < 1e-12);
        assert!((p.drag_coefficients[2] - 0.6).abs() < 1e-12);
        assert_eq!(p.inertia, base.inertia);
        let px4 = Variation {
            px4_rate_loop: Some(Px4RateGains::DEFAULTS),
            rate_bandwidth: 0.5,
            ..Variation::NOMINAL
        }
        .apply(&base);
        match px4.rate_loop {
            RateLoopKind::Px4(g) => assert_eq!(g.axes[0].k, 0.5),
            RateLoopKind::Pi => panic!("PX4 loop expected"),
        }
        assert_eq!(
            px4.rate_kp, base.rate_kp,
            "the PI's gains are not the PID's"
        );
    }
}
