//! What a controller sees of the true state: seeded Gaussian noise and a pure delay, as
//! configured in `[sensors]` of `quadrotor.toml`. Used by the simulators (eval, SITL); the
//! true state stays untouched for metrics.

use super::vehicle_config::SensorConfig;
use super::QuadState;
use nalgebra::{UnitQuaternion, Vector3};
use rand::rngs::StdRng;
use rand::SeedableRng;
use rand_distr::{Distribution, Normal};
use std::collections::VecDeque;

/// Seeded noise and latency on state samples.
#[derive(Debug, Clone)]
pub struct SensorModel {
    cfg: SensorConfig,
    rng: StdRng,
    delay_line: VecDeque<QuadState>,
}

impl SensorModel {
    pub fn new(cfg: SensorConfig, seed: u64) -> Self {
        Self {
            cfg,
            rng: StdRng::seed_from_u64(seed),
            delay_line: VecDeque::with_capacity(64),
        }
    }

    fn gauss3(&mut self, std: f64) -> Vector3<f64> {
        if std <= 0.0 {
            return Vector3::zeros();
        }
        let n = Normal::new(0.0, std).expect("std checked positive");
        Vector3::new(
            n.sample(&mut self.rng),
            n.sample(&mut self.rng),
            n.sample(&mut self.rng),
        )
    }

    /// Noise applied to one sample (no delay).
    pub fn corrupt(&mut self, s: &QuadState) -> QuadState {
        if !self.cfg.noise {
            return *s;
        }
        let mut o = *s;
        o.p += self.gauss3(self.cfg.position_std_m);
        o.v += self.gauss3(self.cfg.velocity_std_mps);
        o.omega += self.gauss3(self.cfg.rate_std_radps);
        o.acc += self.gauss3(self.cfg.acceleration_std_mps2);
        let d = self.gauss3(self.cfg.attitude_std_rad);
        o.q = UnitQuaternion::from_scaled_axis(d) * o.q;
        o
    }

    /// Push the true state at time `s.t`; returns the (noisy) sample from `latency_s` ago, or
    /// the oldest one held while the delay line fills.
    pub fn observe(&mut self, s: &QuadState) -> QuadState {
        let noisy = self.corrupt(s);
        if self.cfg.latency_s <= 0.0 {
            return noisy;
        }
        self.delay_line.push_back(noisy);
        while self.delay_line.len() > 1 && s.t - self.delay_line[1].t >= self.cfg.latency_s - 1e-9 {
            self.delay_line.pop_front();
        }
        self.delay_line[0]
    }
}
