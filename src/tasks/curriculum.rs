//! The curricula of docs/DESIGN.md §7 as pure functions of the total number of training samples
//! (every environment step of every task counts one): stabilize's initial-speed limits grow by a
//! factor, track's reference-speed limits by a fixed step, every `every_samples`, each capped
//! at its maximum. Evaluation does not use them: it always draws from the maxima.

use super::config::{GrowthCurriculum, StepCurriculum};

/// Speed limits of one curriculum level: per horizontal axis (x and y each) and vertical, m/s.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SpeedLimits {
    pub xy: f64,
    pub z: f64,
}

/// Completed curriculum steps after `samples` samples.
fn steps(samples: u64, every: u64) -> u64 {
    samples / every.max(1)
}

/// Stabilize: `start * (1 + growth)^k`, capped, `k` = completed steps.
pub fn stabilize_limits(c: &GrowthCurriculum, samples: u64) -> SpeedLimits {
    // Past 10,000 steps every sane limit is at its cap; bounding k keeps powi in range.
    let k = steps(samples, c.every_samples).min(10_000) as i32;
    let f = (1.0 + c.growth).powi(k);
    let grow = |start: f64, max: f64| {
        let v = start * f;
        if v.is_finite() {
            v.min(max)
        } else {
            max
        }
    };
    SpeedLimits {
        xy: grow(c.start_xy_mps, c.max_xy_mps),
        z: grow(c.start_z_mps, c.max_z_mps),
    }
}

/// Track: `start + k * step`, capped, `k` = completed steps.
pub fn track_limits(c: &StepCurriculum, samples: u64) -> SpeedLimits {
    let k = steps(samples, c.every_samples) as f64;
    SpeedLimits {
        xy: (c.start_xy_mps + k * c.step_mps).min(c.max_xy_mps),
        z: (c.start_z_mps + k * c.step_mps).min(c.max_z_mps),
    }
}
