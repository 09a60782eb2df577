//! The policy's action distribution: a diagonal Gaussian around the actor's output (the mean,
//! already squashed by the actor's final tanh) with a state-independent learned log standard
//! deviation per task and action dimension.
//!
//! Why per task: the tasks want very different exploration (racing at speed vs hovering), and a
//! per-task log-std costs 12 numbers. Deployment uses the mean only, so the log-std never leaves
//! training. Sampled actions are stored unclamped (the log-probability must be of what was
//! sampled); the environment clamps them to [-1, 1] where it turns them into commands.
//!
//! Everything here is f64: it runs once per sample, not per weight, and exact arithmetic keeps
//! the PPO ratio and its gradient free of rounding trouble.

use crate::policy::network::ACTION_DIM;

/// ln(2 pi) / 2.
const HALF_LN_2PI: f64 = 0.918_938_533_204_672_8;

/// log N(action; mean, exp(log_std)^2), summed over the action dimensions.
pub fn log_prob(action: &[f32], mean: &[f32], log_std: &[f32]) -> f64 {
    (0..ACTION_DIM)
        .map(|j| {
            let z = (action[j] as f64 - mean[j] as f64) * (-(log_std[j] as f64)).exp();
            -0.5 * z * z - log_std[j] as f64 - HALF_LN_2PI
        })
        .sum()
}

/// [`log_prob`] and its gradients w.r.t. the mean and the log-std.
pub fn log_prob_grad(
    action: &[f32],
    mean: &[f32],
    log_std: &[f32],
) -> (f64, [f64; ACTION_DIM], [f64; ACTION_DIM]) {
    let mut lp = 0.0;
    let mut d_mean = [0.0; ACTION_DIM];
    let mut d_log_std = [0.0; ACTION_DIM];
    for j in 0..ACTION_DIM {
        let inv_std = (-(log_std[j] as f64)).exp();
        let z = (action[j] as f64 - mean[j] as f64) * inv_std;
        lp += -0.5 * z * z - log_std[j] as f64 - HALF_LN_2PI;
        d_mean[j] = z * inv_std;
        d_log_std[j] = z * z - 1.0;
    }
    (lp, d_mean, d_log_std)
}

/// Differential entropy of the Gaussian, summed over the action dimensions. Its gradient
/// w.r.t. each log-std is exactly 1.
pub fn entropy(log_std: &[f32]) -> f64 {
    (0..ACTION_DIM)
        .map(|j| 0.5 + HALF_LN_2PI + log_std[j] as f64)
        .sum()
}

/// An action drawn as `mean + exp(log_std) * noise`, `noise` standard normal.
pub fn sample(mean: &[f32], log_std: &[f32], noise: &[f32], action: &mut [f32]) {
    for j in 0..ACTION_DIM {
        action[j] = mean[j] + (log_std[j]).exp() * noise[j];
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn log_prob_matches_closed_form_density() {
        // One dimension by hand: N(0.3; 0.1, 0.5^2) = exp(-0.08) / (0.5 sqrt(2 pi)).
        let a = [0.3f32, 0.0, 0.0, 0.0];
        let m = [0.1f32, 0.0, 0.0, 0.0];
        let ls = [(0.5f32).ln(), 0.0, 0.0, 0.0];
        let one = (-0.08f64).exp() / (0.5 * (std::f64::consts::TAU).sqrt());
        let three = 1.0 / (std::f64::consts::TAU).sqrt();
        let want = one.ln() + 3.0 * three.ln();
        // log_std of 0.5 is rounded to f32, so agreement is to f32 rounding of ln 0.5.
        assert!((log_prob(&a, &m, &ls) - want).abs() < 1e-6);
    }

    #[test]
    fn log_prob_and_entropy_gradients_match_finite_differences() {
        let a = [0.3f32, -0.7, 0.05, 1.2];
        let m = [0.1f32, -0.2, 0.4, 0.9];
        let ls = [-0.5f32, 0.2, -1.1, 0.0];
        let (lp, dm, dls) = log_prob_grad(&a, &m, &ls);
        assert!((lp - log_prob(&a, &m, &ls)).abs() < 1e-12);
        let h = 1e-3f32;
        for j in 0..ACTION_DIM {
            let (mut mp, mut mm) = (m, m);
            mp[j] += h;
            mm[j] -= h;
            let step = mp[j] as f64 - mm[j] as f64;
            let num = (log_prob(&a, &mp, &ls) - log_prob(&a, &mm, &ls)) / step;
            assert!(
                (num - dm[j]).abs() < 1e-5 * dm[j].abs().max(1.0),
                "mean {j}"
            );
            let (mut lp_, mut lm) = (ls, ls);
            lp_[j] += h;
            lm[j] -= h;
            let step = lp_[j] as f64 - lm[j] as f64;
            let num = (log_prob(&a, &m, &lp_) - log_prob(&a, &m, &lm)) / step;
            assert!(
                (num - dls[j]).abs() < 1e-5 * dls[j].abs().max(1.0),
                "log_std {j}"
            );
            let num = (entropy(&lp_) - entropy(&lm)) / step;
            assert!((num - 1.0).abs() < 1e-6, "entropy {j}");
        }
    }

    #[test]
    fn sampled_actions_have_the_stated_log_prob() {
        let m = [0.1f32, -0.2, 0.4, 0.9];
        let ls = [-0.5f32, 0.2, -1.1, 0.0];
        let noise = [0.5f32, -1.0, 2.0, 0.0];
        let mut a = [0.0f32; 4];
        sample(&m, &ls, &noise, &mut a);
        let want: f64 = noise
            .iter()
            .zip(&ls)
            .map(|(n, l)| -0.5 * (*n as f64).powi(2) - *l as f64 - HALF_LN_2PI)
            .sum();
        assert!((log_prob(&a, &m, &ls) - want).abs() < 1e-5);
    }
}
