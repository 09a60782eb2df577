//! Training's per-episode vehicle randomisation (`config/tasks.toml` `[randomisation]`,
//! docs/DESIGN.md §15): a share of the training episodes of the named tasks fly a vehicle
//! drawn from ranges of the [`Variation`] factors, so the policy learns what real vehicles
//! vary instead of one set of numbers. Evaluation always flies the configured vehicle (or
//! `eval --robustness`'s). Each environment draws from its own seeded stream.

use super::TaskKind;
use crate::config::{Checker, Validate};
use crate::physics::{Px4RateGains, Variation};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};

/// `[randomisation]`. A range `[1, 1]` (`[1, 1]` for drag too) keeps that factor nominal.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct RandomisationConfig {
    /// Tasks whose episodes may fly a drawn vehicle.
    pub tasks: Vec<TaskKind>,
    /// Share of those tasks' episodes that do (0 = off).
    pub share: f64,
    /// Factor ranges, uniform in `[low, high]`; `rate_bandwidth` and `motor_tau` log-uniform
    /// (x0.5 as likely as x2).
    pub mass: [f64; 2],
    pub hover_throttle: [f64; 2],
    pub rate_bandwidth: [f64; 2],
    pub motor_tau: [f64; 2],
    pub drag: [f64; 2],
    /// Share of the drawn vehicles whose rate loop is PX4's PID (PX4's defaults, MC_*RATE_K
    /// the drawn bandwidth) instead of the configured PI.
    pub px4_rate_loop_share: f64,
    /// Fly the drawn vehicle as `quadpilot fly` flies it: through the thrust curve the
    /// daemon's in-flight hover-throttle estimate calibrates on it (converged), so the
    /// policy's newtons reach the motors scaled by mass x hover throttle, up to the motors'
    /// maximum. Mass and hover throttle then change the thrust headroom and the torque, not
    /// the acceleration per newton (docs/DESIGN.md §15, "As flown").
    pub thrust_calibrated: bool,
    /// The ranges widen from the configured vehicle to the ones above over this run's first
    /// this many samples (a sample count such as "20M"; this run's own samples, not those of
    /// an `--init-policy` file): at a fraction s of it a linear factor is 1 + s (u - 1) and a
    /// log-uniform one u^s, u drawn from the full range. Absent: full from the start. A
    /// policy fine-tuned from one trained on the configured vehicle meets the envelope's far
    /// corners gradually instead of at once (docs/DESIGN.md §15).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub widen_over: Option<String>,
    /// Each drawn vehicle departs from the configured one in one factor only (mass, hover
    /// throttle, rate bandwidth, motor time constant or drag, picked uniformly among those
    /// whose range is not `[1, 1]`; the rate loop is still PX4's in `px4_rate_loop_share` of
    /// them), as `eval --robustness` sweeps the envelope. false: every factor is drawn at
    /// once, and the far corners compound (0.8 x mass with 0.7 x hover throttle and half the
    /// bandwidth).
    pub one_factor: bool,
}

/// How far a range that widens over `widen_over` samples has widened at `run_samples`: 0 at
/// the start, 1 from `widen_over` on (and always 1 without one, or for a count that does not
/// parse: validation refuses that).
pub fn widening(widen_over: Option<&str>, run_samples: u64) -> f64 {
    match widen_over.map(crate::config::parse_samples) {
        Some(Ok(n)) => (run_samples as f64 / n as f64).min(1.0),
        _ => 1.0,
    }
}

impl RandomisationConfig {
    /// Nothing drawn: every episode flies the configured vehicle.
    pub fn off() -> Self {
        Self {
            tasks: Vec::new(),
            share: 0.0,
            mass: [1.0, 1.0],
            hover_throttle: [1.0, 1.0],
            rate_bandwidth: [1.0, 1.0],
            motor_tau: [1.0, 1.0],
            drag: [1.0, 1.0],
            px4_rate_loop_share: 0.0,
            thrust_calibrated: false,
            widen_over: None,
            one_factor: false,
        }
    }

    /// The factor on the commanded newtons of a drawn vehicle `v` (1 unless
    /// `thrust_calibrated`): the converged estimate's curve asks mass x hover throttle of the
    /// configured one.
    pub fn thrust_gain(&self, v: &Variation) -> f64 {
        if self.thrust_calibrated {
            v.mass * v.hover_throttle
        } else {
            1.0
        }
    }
}

impl Validate for RandomisationConfig {
    fn validate(&self, c: &mut Checker, p: &str) {
        c.range(p, "share", self.share, 0.0, 1.0);
        c.range(p, "px4_rate_loop_share", self.px4_rate_loop_share, 0.0, 1.0);
        if let Some(Err(e)) = self.widen_over.as_deref().map(crate::config::parse_samples) {
            c.fail(p, "widen_over", e);
        }
        let ranges: [(&str, [f64; 2], f64, f64); 5] = [
            ("mass", self.mass, 0.5, 2.0),
            ("hover_throttle", self.hover_throttle, 0.5, 2.0),
            ("rate_bandwidth", self.rate_bandwidth, 0.1, 10.0),
            ("motor_tau", self.motor_tau, 0.1, 10.0),
            ("drag", self.drag, 0.0, 10.0),
        ];
        for (name, r, lo, hi) in ranges {
            c.range(p, &format!("{name}[0]"), r[0], lo, hi);
            c.range(p, &format!("{name}[1]"), r[1], lo, hi);
            if r[0] > r[1] {
                c.fail(
                    p,
                    name,
                    format!("{r:?} is not [low, high]; allowed: low <= high"),
                );
            }
        }
    }
}

/// One environment's draws.
#[derive(Debug, Clone)]
pub struct VehicleDraw {
    cfg: RandomisationConfig,
    /// This environment's chance of a drawn vehicle (0 when `tasks` does not name its task).
    share: f64,
    /// How far the ranges have widened (1: the full ranges).
    widening: f64,
    rng: StdRng,
}

impl VehicleDraw {
    pub fn new(cfg: &RandomisationConfig, task: TaskKind, seed: u64) -> Self {
        Self {
            share: if cfg.tasks.contains(&task) {
                cfg.share
            } else {
                0.0
            },
            widening: widening(cfg.widen_over.as_deref(), 0),
            cfg: cfg.clone(),
            rng: StdRng::seed_from_u64(seed),
        }
    }

    /// The widening at `run_samples` of this run (`widen_over`).
    pub fn set_run_samples(&mut self, run_samples: u64) {
        self.widening = widening(self.cfg.widen_over.as_deref(), run_samples);
    }

    /// The vehicle of the next episode. An environment whose draws are off takes nothing from
    /// its stream, so turning randomisation off leaves training as it was.
    pub fn draw(&mut self) -> Variation {
        if self.share <= 0.0 || self.rng.random::<f64>() >= self.share {
            return Variation::NOMINAL;
        }
        let c = &self.cfg;
        let rng = &mut self.rng;
        let mut uniform = |r: [f64; 2]| {
            if r[0] < r[1] {
                rng.random_range(r[0]..=r[1])
            } else {
                r[0]
            }
        };
        let mass = uniform(c.mass);
        let hover_throttle = uniform(c.hover_throttle);
        let drag = uniform(c.drag);
        let bw = uniform([c.rate_bandwidth[0].ln(), c.rate_bandwidth[1].ln()]).exp();
        let tau = uniform([c.motor_tau[0].ln(), c.motor_tau[1].ln()]).exp();
        let px4 = c.px4_rate_loop_share > 0.0 && rng.random::<f64>() < c.px4_rate_loop_share;
        // Narrowed about the configured vehicle while widening (the same draws from the
        // stream either way, so the full ranges fly exactly as without `widen_over`).
        let s = self.widening;
        let (mass, hover_throttle, drag, bw, tau) = if s < 1.0 {
            let lin = |u: f64| 1.0 + s * (u - 1.0);
            (
                lin(mass),
                lin(hover_throttle),
                lin(drag),
                bw.powf(s),
                tau.powf(s),
            )
        } else {
            (mass, hover_throttle, drag, bw, tau)
        };
        // One factor kept, the others nominal: the pick is one more draw after the same ones,
        // so the factors' values are those the joint draw would have had.
        let (mass, hover_throttle, drag, bw, tau) = if c.one_factor {
            let drawn = [mass, hover_throttle, drag, bw, tau];
            let ranges = [
                c.mass,
                c.hover_throttle,
                c.drag,
                c.rate_bandwidth,
                c.motor_tau,
            ];
            let varied: Vec<usize> = (0..5).filter(|&i| ranges[i] != [1.0, 1.0]).collect();
            let mut kept = [1.0; 5];
            if !varied.is_empty() {
                let k = varied[rng.random_range(0..varied.len())];
                kept[k] = drawn[k];
            }
            (kept[0], kept[1], kept[2], kept[3], kept[4])
        } else {
            (mass, hover_throttle, drag, bw, tau)
        };
        Variation {
            mass,
            hover_throttle,
            rate_bandwidth: bw,
            motor_tau: tau,
            drag,
            px4_rate_loop: px4.then_some(Px4RateGains::DEFAULTS),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn on() -> RandomisationConfig {
        RandomisationConfig {
            tasks: vec![TaskKind::Stabilize],
            share: 0.5,
            mass: [0.8, 1.2],
            hover_throttle: [0.7, 1.3],
            rate_bandwidth: [0.5, 2.0],
            motor_tau: [0.5, 2.0],
            drag: [0.0, 3.0],
            px4_rate_loop_share: 0.5,
            thrust_calibrated: false,
            widen_over: None,
            one_factor: false,
        }
    }

    #[test]
    fn one_factor_draws_move_one_factor_each_and_every_factor_in_turn() {
        let mut c = on();
        c.one_factor = true;
        let mut d = VehicleDraw::new(&c, TaskKind::Stabilize, 11);
        let mut moved = [0usize; 5];
        let mut varied = 0;
        for _ in 0..5000 {
            let v = d.draw();
            let off = [
                v.mass != 1.0,
                v.hover_throttle != 1.0,
                v.drag != 1.0,
                v.rate_bandwidth != 1.0,
                v.motor_tau != 1.0,
            ];
            let n = off.iter().filter(|o| **o).count();
            assert!(n <= 1, "more than one factor moved: {v:?}");
            if n == 1 || v.px4_rate_loop.is_some() {
                varied += 1;
            }
            for (m, o) in moved.iter_mut().zip(off) {
                *m += o as usize;
            }
        }
        assert!(
            (varied as f64 / 5000.0 - 0.5).abs() < 0.04,
            "share {varied}"
        );
        // About a fifth of the drawn vehicles each.
        for m in moved {
            assert!((m as f64 / varied as f64 - 0.2).abs() < 0.04, "{moved:?}");
        }
        // A range of [1, 1] is never picked.
        c.drag = [1.0, 1.0];
        let mut d = VehicleDraw::new(&c, TaskKind::Stabilize, 11);
        let picks: Vec<Variation> = (0..2000).map(|_| d.draw()).collect();
        assert!(picks.iter().all(|v| v.drag == 1.0));
        let mass = picks.iter().filter(|v| v.mass != 1.0).count() as f64;
        let drawn = picks.iter().filter(|v| !v.is_nominal()).count() as f64;
        assert!((mass / drawn - 0.25).abs() < 0.05, "{mass} of {drawn}");
    }

    #[test]
    fn draws_stay_in_their_ranges_in_the_share_asked_for() {
        let mut d = VehicleDraw::new(&on(), TaskKind::Stabilize, 7);
        let draws: Vec<Variation> = (0..4000).map(|_| d.draw()).collect();
        let varied: Vec<&Variation> = draws.iter().filter(|v| !v.is_nominal()).collect();
        let share = varied.len() as f64 / draws.len() as f64;
        assert!((share - 0.5).abs() < 0.04, "share {share}");
        for v in &varied {
            assert!((0.8..=1.2).contains(&v.mass), "{v:?}");
            assert!((0.7..=1.3).contains(&v.hover_throttle), "{v:?}");
            assert!((0.5..=2.0).contains(&v.rate_bandwidth), "{v:?}");
            assert!((0.5..=2.0).contains(&v.motor_tau), "{v:?}");
            assert!((0.0..=3.0).contains(&v.drag), "{v:?}");
        }
        let px4 = varied.iter().filter(|v| v.px4_rate_loop.is_some()).count();
        assert!((px4 as f64 / varied.len() as f64 - 0.5).abs() < 0.06);
        let slow = varied.iter().filter(|v| v.motor_tau < 1.0).count() as f64;
        assert!(
            (slow / varied.len() as f64 - 0.5).abs() < 0.06,
            "log-uniform about 1"
        );
    }

    #[test]
    fn widening_ranges_grow_from_the_configured_vehicle_to_the_full_ones() {
        let mut c = on();
        c.widen_over = Some("10M".into());
        let spread = |d: &mut VehicleDraw| {
            let varied: Vec<Variation> = (0..2000)
                .map(|_| d.draw())
                .filter(|v| !v.is_nominal())
                .collect();
            // The largest departure from the configured vehicle.
            let ext =
                |f: fn(&Variation) -> f64| varied.iter().map(|v| f(v).abs()).fold(0.0, f64::max);
            (
                ext(|v| v.mass - 1.0),
                ext(|v| v.drag - 1.0),
                ext(|v| v.motor_tau.ln()),
                varied.len(),
            )
        };
        let mut d = VehicleDraw::new(&c, TaskKind::Stabilize, 7);
        // At the start: the configured vehicle, whatever the draw says (PX4's loop aside).
        let (m0, d0, t0, _) = spread(&mut d);
        assert!(m0 < 1e-12 && d0 < 1e-12 && t0 < 1e-12, "{m0} {d0} {t0}");
        d.set_run_samples(5_000_000);
        let (m, dr, t, _) = spread(&mut d);
        assert!(
            (0.09..=0.1 + 1e-9).contains(&m),
            "half way mass within +-0.1: {m}"
        );
        assert!(
            (0.9..=1.0 + 1e-9).contains(&dr),
            "half way drag within [0.5, 2]: {dr}"
        );
        assert!(
            t <= 0.5 * 2f64.ln() + 1e-9 && t > 0.3,
            "half way tau within 2^+-0.5: {t}"
        );
        d.set_run_samples(30_000_000);
        let (m, _, _, _) = spread(&mut d);
        assert!(m > 0.19, "full range after widen_over: {m}");
        // Widened, the draws are exactly those of the same config without widen_over.
        let mut full = VehicleDraw::new(&on(), TaskKind::Stabilize, 9);
        let mut late = VehicleDraw::new(&c, TaskKind::Stabilize, 9);
        late.set_run_samples(10_000_000);
        for _ in 0..50 {
            assert_eq!(format!("{:?}", full.draw()), format!("{:?}", late.draw()));
        }
        c.widen_over = Some("soon".into());
        assert_eq!(refused_key(&c), "randomisation.widen_over");
    }

    #[test]
    fn other_tasks_and_off_fly_the_configured_vehicle() {
        let mut d = VehicleDraw::new(&on(), TaskKind::Racing, 7);
        assert!((0..100).all(|_| d.draw().is_nominal()));
        let mut d = VehicleDraw::new(&RandomisationConfig::off(), TaskKind::Stabilize, 7);
        assert!((0..100).all(|_| d.draw().is_nominal()));
    }

    #[test]
    fn a_reversed_range_is_refused_by_name() {
        let mut c = on();
        c.motor_tau = [2.0, 0.5];
        assert_eq!(refused_key(&c), "randomisation.motor_tau");
    }

    /// The key validation names for a config it refuses.
    fn refused_key(c: &RandomisationConfig) -> String {
        let mut k = Checker::new();
        c.validate(&mut k, "randomisation");
        k.into_result(std::path::Path::new("tasks.toml"))
            .unwrap_err()
            .key
    }
}
