//! The task's figures for one real (or SITL) flight, in the paper's terms (docs/DESIGN.md §9),
//! accumulated tick by tick while the task runs and printed when the flight ends: racing gate
//! passes, mean gate error and lap time; stabilize t_half and t_full from the speed at hand-over;
//! track e_v, the mean velocity error. Storage is reserved up front, so accumulating never
//! allocates.

use crate::tasks::TaskKind;
use nalgebra::Vector3;
use std::fmt::Write as _;

/// Speed below which a stabilize flight counts as recovered (docs/DESIGN.md §9: t_full).
pub const STABILIZED_SPEED_MPS: f64 = 0.5;

/// Gate passes kept (beyond this only the counts grow).
const MAX_PASSES: usize = 4096;

#[derive(Debug, Clone)]
pub struct FlightMetrics {
    pub task: TaskKind,
    /// When the task started, s (flight time).
    pub start_t: f64,
    pub last_t: f64,
    // racing
    pub gates_per_lap: usize,
    pub passes: u32,
    pub frame_hits: u32,
    pub gate_errors: Vec<f64>,
    pub lap_times: Vec<f64>,
    lap_start_t: f64,
    // stabilize
    pub initial_speed: Option<f64>,
    pub t_half: Option<f64>,
    pub t_full: Option<f64>,
    // track
    pub velocity_error_sum: f64,
    pub velocity_samples: u64,
}

impl FlightMetrics {
    pub fn new(task: TaskKind, start_t: f64, gates_per_lap: usize) -> Self {
        Self {
            task,
            start_t,
            last_t: start_t,
            gates_per_lap: gates_per_lap.max(1),
            passes: 0,
            frame_hits: 0,
            gate_errors: Vec::with_capacity(MAX_PASSES),
            lap_times: Vec::with_capacity(MAX_PASSES),
            lap_start_t: start_t,
            initial_speed: None,
            t_half: None,
            t_full: None,
            velocity_error_sum: 0.0,
            velocity_samples: 0,
        }
    }

    /// Completed laps.
    pub fn laps(&self) -> u32 {
        self.passes / self.gates_per_lap as u32
    }

    pub fn gate_pass(&mut self, t: f64, error: f64) {
        self.passes += 1;
        if self.gate_errors.len() < MAX_PASSES {
            self.gate_errors.push(error);
        }
        if self.passes % self.gates_per_lap as u32 == 0 && self.lap_times.len() < MAX_PASSES {
            self.lap_times.push(t - self.lap_start_t);
            self.lap_start_t = t;
        }
    }

    pub fn gate_frame(&mut self) {
        self.frame_hits += 1;
    }

    /// One stabilize tick with the vehicle's velocity.
    pub fn stabilize(&mut self, t: f64, v: &Vector3<f64>) {
        self.last_t = t;
        let speed = v.norm();
        let s0 = *self.initial_speed.get_or_insert(speed);
        let dt = t - self.start_t;
        if self.t_half.is_none() && speed <= 0.5 * s0 {
            self.t_half = Some(dt);
        }
        if self.t_full.is_none() && speed < STABILIZED_SPEED_MPS {
            self.t_full = Some(dt);
        }
    }

    /// One track tick.
    pub fn track(&mut self, t: f64, v: &Vector3<f64>, v_d: &Vector3<f64>) {
        self.last_t = t;
        let e = (v - v_d).norm();
        if e.is_finite() {
            self.velocity_error_sum += e;
            self.velocity_samples += 1;
        }
    }

    pub fn tick(&mut self, t: f64) {
        self.last_t = t;
    }

    pub fn mean_gate_error(&self) -> Option<f64> {
        (!self.gate_errors.is_empty())
            .then(|| self.gate_errors.iter().sum::<f64>() / self.gate_errors.len() as f64)
    }

    pub fn velocity_error(&self) -> Option<f64> {
        (self.velocity_samples > 0).then(|| self.velocity_error_sum / self.velocity_samples as f64)
    }

    /// One JSON object, keys as `quadpilot eval --format json` names them (docs/DESIGN.md §2).
    pub fn to_json(&self) -> String {
        let num = |x: Option<f64>| match x {
            Some(v) if v.is_finite() => format!("{v:.4}"),
            _ => "null".into(),
        };
        let mut s = format!(
            "{{\"task\":\"{}\",\"duration_s\":{:.3}",
            self.task,
            self.last_t - self.start_t
        );
        match self.task {
            TaskKind::Racing => {
                let _ = write!(
                    s,
                    ",\"laps\":{},\"gate_passes\":{},\"gate_frame_hits\":{},\"mean_gate_error_m\":{},\"lap_time_s\":{}",
                    self.laps(),
                    self.passes,
                    self.frame_hits,
                    num(self.mean_gate_error()),
                    num(self.lap_times.first().copied())
                );
            }
            TaskKind::Stabilize => {
                let _ = write!(
                    s,
                    ",\"initial_speed_mps\":{},\"t_half_s\":{},\"t_full_s\":{}",
                    num(self.initial_speed),
                    num(self.t_half),
                    num(self.t_full)
                );
            }
            TaskKind::Track => {
                let _ = write!(s, ",\"velocity_error_mps\":{}", num(self.velocity_error()));
            }
        }
        s.push('}');
        s
    }

    /// A human-readable block for the terminal.
    pub fn describe(&self) -> String {
        let f = |x: Option<f64>, unit: &str| match x {
            Some(v) => format!("{v:.3} {unit}"),
            None => "n/a".into(),
        };
        match self.task {
            TaskKind::Racing => format!(
                "racing: {} laps, {} gate passes, {} frame hits, mean gate error {}, lap time {}",
                self.laps(),
                self.passes,
                self.frame_hits,
                f(self.mean_gate_error(), "m"),
                f(self.lap_times.first().copied(), "s")
            ),
            TaskKind::Stabilize => format!(
                "stabilize: from {} : t_half {}, t_full {}",
                f(self.initial_speed, "m/s"),
                f(self.t_half, "s"),
                f(self.t_full, "s")
            ),
            TaskKind::Track => format!(
                "track: e_v {} over {:.1} s",
                f(self.velocity_error(), "m/s"),
                self.last_t - self.start_t
            ),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn racing_counts_laps_and_lap_times() {
        let mut m = FlightMetrics::new(TaskKind::Racing, 10.0, 3);
        for (k, t) in [11.0, 12.0, 13.5, 14.0, 15.0, 16.5].iter().enumerate() {
            m.gate_pass(*t, 0.1 * (k + 1) as f64);
        }
        assert_eq!(m.laps(), 2);
        assert_eq!(m.lap_times, vec![3.5, 3.0]);
        assert!((m.mean_gate_error().unwrap() - 0.35).abs() < 1e-12);
        assert!(
            m.to_json().contains("\"lap_time_s\":3.5000"),
            "{}",
            m.to_json()
        );
    }

    #[test]
    fn stabilize_times_are_from_the_handover() {
        let mut m = FlightMetrics::new(TaskKind::Stabilize, 2.0, 1);
        for k in 0..100 {
            let t = 2.0 + 0.02 * k as f64;
            let speed = 4.0 * (-(t - 2.0)).exp();
            m.stabilize(t, &Vector3::new(speed, 0.0, 0.0));
        }
        // speed halves at ln 2 = 0.693 s, falls below 0.5 at ln 8 = 2.08 s (past the 2 s run)
        assert!((m.t_half.unwrap() - 0.70).abs() < 0.011, "{:?}", m.t_half);
        assert_eq!(m.t_full, None);
        assert!(m.to_json().contains("\"t_full_s\":null"));
    }

    #[test]
    fn track_error_is_the_mean_norm() {
        let mut m = FlightMetrics::new(TaskKind::Track, 0.0, 1);
        m.track(0.0, &Vector3::new(1.0, 0.0, 0.0), &Vector3::zeros());
        m.track(0.1, &Vector3::new(0.0, 3.0, 4.0), &Vector3::zeros());
        assert_eq!(m.velocity_error(), Some(3.0));
    }
}
