//! `config/quadrotor.toml`: the vehicle, the model switches, the rate loop, the action mapping
//! and the simulated sensors. Parsed and range-checked here, resolved into [`VehicleParams`].

use super::{ActionMap, VehicleParams};
use crate::config::{self, join_key, Checker, ConfigError, Validate};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// The whole `quadrotor.toml`.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct QuadrotorFile {
    pub vehicle: VehicleConfig,
    pub model: ModelConfig,
    pub rate_controller: RateControllerConfig,
    pub action: ActionConfig,
    pub sensors: SensorConfig,
}

#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct VehicleConfig {
    pub name: String,
    pub mass_kg: f64,
    pub inertia_kg_m2: [f64; 3],
    pub arm_length_m: f64,
    pub motor_thrust_max_n: f64,
    pub motor_time_constant_s: f64,
    pub yaw_torque_per_thrust_m: f64,
    pub gravity_mps2: f64,
    pub drag_coefficients_n_per_mps: [f64; 3],
}

#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct ModelConfig {
    pub motor_lag: bool,
    pub drag: bool,
    pub rate_controller: bool,
    pub substep_s: f64,
}

#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct RateControllerConfig {
    pub kp_per_s: [f64; 3],
    pub ki_per_s2: [f64; 3],
    pub integral_limit_rad: f64,
}

#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct ActionConfig {
    pub body_rate_max_radps: [f64; 3],
    pub control_rate_hz: f64,
}

#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct SensorConfig {
    pub noise: bool,
    pub position_std_m: f64,
    pub velocity_std_mps: f64,
    pub attitude_std_rad: f64,
    pub rate_std_radps: f64,
    pub acceleration_std_mps2: f64,
    pub latency_s: f64,
}

impl Validate for QuadrotorFile {
    fn validate(&self, c: &mut Checker, prefix: &str) {
        self.vehicle.validate(c, &join_key(prefix, "vehicle"));
        self.model.validate(c, &join_key(prefix, "model"));
        self.rate_controller
            .validate(c, &join_key(prefix, "rate_controller"));
        self.action
            .validate_with_substep(c, &join_key(prefix, "action"), self.model.substep_s);
        self.sensors.validate(c, &join_key(prefix, "sensors"));
    }
}

/// The vehicle's numbers, and that its motors can lift it.
impl Validate for VehicleConfig {
    fn validate(&self, c: &mut Checker, p: &str) {
        if self.name.trim().is_empty() {
            c.fail(p, "name", "must not be empty");
        }
        c.range(p, "mass_kg", self.mass_kg, 0.05, 50.0);
        c.range_all(p, "inertia_kg_m2", &self.inertia_kg_m2, 1e-5, 1.0);
        c.range(p, "arm_length_m", self.arm_length_m, 0.03, 2.0);
        c.range(p, "motor_thrust_max_n", self.motor_thrust_max_n, 0.1, 500.0);
        c.range(
            p,
            "motor_time_constant_s",
            self.motor_time_constant_s,
            0.001,
            0.5,
        );
        c.range(
            p,
            "yaw_torque_per_thrust_m",
            self.yaw_torque_per_thrust_m,
            1e-4,
            0.2,
        );
        c.range(p, "gravity_mps2", self.gravity_mps2, 9.0, 10.0);
        c.range_all(
            p,
            "drag_coefficients_n_per_mps",
            &self.drag_coefficients_n_per_mps,
            0.0,
            10.0,
        );
        if 4.0 * self.motor_thrust_max_n <= self.mass_kg * self.gravity_mps2 {
            c.fail(
                p,
                "motor_thrust_max_n",
                format!(
                    "{} N per motor cannot lift {} kg; allowed: more than {:.3} N",
                    self.motor_thrust_max_n,
                    self.mass_kg,
                    self.mass_kg * self.gravity_mps2 / 4.0
                ),
            );
        }
    }
}

impl Validate for ModelConfig {
    fn validate(&self, c: &mut Checker, p: &str) {
        c.range(p, "substep_s", self.substep_s, 1e-4, 0.0025);
    }
}

impl Validate for RateControllerConfig {
    fn validate(&self, c: &mut Checker, p: &str) {
        c.range_all(p, "kp_per_s", &self.kp_per_s, 0.0, 200.0);
        c.range_all(p, "ki_per_s2", &self.ki_per_s2, 0.0, 1000.0);
        c.range(p, "integral_limit_rad", self.integral_limit_rad, 0.0, 10.0);
    }
}

impl ActionConfig {
    /// The action's ranges, and that the control period is a whole number of the model's
    /// `substep_s` sub-steps.
    fn validate_with_substep(&self, c: &mut Checker, p: &str, substep_s: f64) {
        c.range_all(
            p,
            "body_rate_max_radps",
            &self.body_rate_max_radps,
            0.1,
            30.0,
        );
        c.range(p, "control_rate_hz", self.control_rate_hz, 10.0, 1000.0);
        let steps = 1.0 / (self.control_rate_hz * substep_s);
        if (steps - steps.round()).abs() > 1e-6 {
            c.fail(
                p,
                "control_rate_hz",
                format!(
                    "{} Hz is not a whole number of {} s sub-steps; allowed: rates whose period \
                     divides by model.substep_s",
                    self.control_rate_hz, substep_s
                ),
            );
        }
    }
}

/// The simulated sensors' noise and latency.
impl Validate for SensorConfig {
    fn validate(&self, c: &mut Checker, p: &str) {
        c.range(p, "position_std_m", self.position_std_m, 0.0, 1.0);
        c.range(p, "velocity_std_mps", self.velocity_std_mps, 0.0, 5.0);
        c.range(p, "attitude_std_rad", self.attitude_std_rad, 0.0, 0.5);
        c.range(p, "rate_std_radps", self.rate_std_radps, 0.0, 5.0);
        c.range(
            p,
            "acceleration_std_mps2",
            self.acceleration_std_mps2,
            0.0,
            20.0,
        );
        c.range(p, "latency_s", self.latency_s, 0.0, 0.2);
    }
}

impl QuadrotorFile {
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        config::load(path)
    }

    /// `config/quadrotor.toml` from the default config directory.
    pub fn load_default() -> Result<Self, ConfigError> {
        Self::load(&config::default_config_dir().join("quadrotor.toml"))
    }

    pub fn params(&self) -> VehicleParams {
        let v = &self.vehicle;
        VehicleParams {
            mass: v.mass_kg,
            inertia: v.inertia_kg_m2,
            arm_length: v.arm_length_m,
            motor_thrust_max: v.motor_thrust_max_n,
            motor_max_scale: [1.0; 4],
            motor_time_constant: v.motor_time_constant_s,
            yaw_torque_per_thrust: v.yaw_torque_per_thrust_m,
            gravity: v.gravity_mps2,
            drag_coefficients: v.drag_coefficients_n_per_mps,
            motor_lag: self.model.motor_lag,
            drag: self.model.drag,
            rate_controller: self.model.rate_controller,
            rate_kp: self.rate_controller.kp_per_s,
            rate_ki: self.rate_controller.ki_per_s2,
            rate_integral_limit: self.rate_controller.integral_limit_rad,
            rate_loop: super::model::RateLoopKind::Pi,
            thrust_response: 1.0,
            substep: self.model.substep_s,
        }
    }

    pub fn action_map(&self) -> ActionMap {
        ActionMap {
            thrust_max: 4.0 * self.vehicle.motor_thrust_max_n,
            rate_max: self.action.body_rate_max_radps,
        }
    }

    /// Control period, s.
    pub fn control_dt(&self) -> f64 {
        1.0 / self.action.control_rate_hz
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn shipped() -> QuadrotorFile {
        QuadrotorFile::load(&config::default_config_dir().join("quadrotor.toml")).unwrap()
    }

    fn first_error(f: &QuadrotorFile) -> Option<String> {
        let mut c = Checker::new();
        f.validate(&mut c, "");
        c.into_result(Path::new("quadrotor.toml"))
            .err()
            .map(|e| e.key)
    }

    #[test]
    fn each_section_reports_its_own_dotted_key() {
        assert_eq!(first_error(&shipped()), None);
        let mut f = shipped();
        f.vehicle.motor_thrust_max_n = 0.5;
        assert_eq!(
            first_error(&f).as_deref(),
            Some("vehicle.motor_thrust_max_n")
        );
        let mut f = shipped();
        f.action.control_rate_hz = 33.0;
        assert_eq!(first_error(&f).as_deref(), Some("action.control_rate_hz"));
        let mut f = shipped();
        f.sensors.latency_s = 1.0;
        assert_eq!(first_error(&f).as_deref(), Some("sensors.latency_s"));
        let mut f = shipped();
        f.rate_controller.ki_per_s2[2] = -1.0;
        assert_eq!(
            first_error(&f).as_deref(),
            Some("rate_controller.ki_per_s2[2]")
        );
    }
}
