//! The PPO loss of one sample (clipped surrogate, value loss, entropy) with its gradient, and
//! the sums the diagnostics and the minibatch loss are made of. Used by the training engine
//! (`engine::Learner::loss_and_grad` evaluates it per sample) and by the PPO update
//! (`ppo::ppo_update` sets its coefficients), so neither of those depends on the other for it.

use super::gaussian;
use crate::policy::network::ACTION_DIM;
use crate::tasks::N_TASKS;

/// Coefficients of the PPO loss
/// `L = mean(pg_loss) + vf_coef * mean(value_loss) - ent_coef * mean(entropy)`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LossCoefs {
    pub clip_coef: f64,
    pub clip_value_loss: bool,
    pub ent_coef: f64,
    pub vf_coef: f64,
    /// Per task `(mean, 1 / (std + 1e-8))` of the advantages of the minibatch; `(0, 1)` is no
    /// normalisation.
    pub adv_norm: [(f64, f64); N_TASKS],
}

impl LossCoefs {
    pub fn normalized_advantage(&self, task: usize, adv: f32) -> f64 {
        let (m, s) = self.adv_norm[task];
        (adv as f64 - m) * s
    }
}

/// What the loss of one sample reads.
#[derive(Debug, Clone, Copy)]
pub struct Sample<'a> {
    /// Current action mean (actor output) and log-std of the sample's task.
    pub mean: &'a [f32],
    pub log_std: &'a [f32],
    pub action: &'a [f32],
    pub old_logprob: f32,
    /// Advantage, already normalised.
    pub advantage: f64,
    pub ret: f32,
    pub old_value: f32,
    /// Current critic value.
    pub value: f32,
}

/// The loss terms of one sample, and what the diagnostics count.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SampleTerms {
    pub pg_loss: f64,
    pub value_loss: f64,
    pub entropy: f64,
    /// `(ratio - 1) - ln ratio`, the low-variance KL estimator CleanRL logs.
    pub approx_kl: f64,
    /// `|ratio - 1| > clip_coef`.
    pub clipped: bool,
}

/// Gradient of one sample's weighted loss `pg + vf_coef v - ent_coef H` (not yet divided by
/// the minibatch size).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SampleGrad {
    pub d_mean: [f64; ACTION_DIM],
    pub d_log_std: [f64; ACTION_DIM],
    pub d_value: f64,
}

/// The PPO loss of one sample and its gradient w.r.t. the action mean, the log-std and the
/// value:
///
/// - `ratio = exp(logp_new - logp_old)`;
///   `pg = max(-A ratio, -A clip(ratio, 1 - c, 1 + c))` (the clipped surrogate, negated);
/// - value: `0.5 (V - R)^2`, or with `clip_value_loss`
///   `0.5 max((V - R)^2, (V_old + clip(V - V_old, -c, c) - R)^2)`;
/// - entropy `H` of the Gaussian.
pub fn sample_loss(s: &Sample<'_>, c: &LossCoefs) -> (SampleTerms, SampleGrad) {
    let (logp, dlogp_dmean, dlogp_dlogstd) = gaussian::log_prob_grad(s.action, s.mean, s.log_std);
    let log_ratio = logp - s.old_logprob as f64;
    let ratio = log_ratio.exp();
    let a = s.advantage;

    // Clipped surrogate. When the clipped term is the larger one the ratio is outside the
    // clip range, the term is constant, and the gradient is zero.
    let unclipped = -a * ratio;
    let clipped = -a * ratio.clamp(1.0 - c.clip_coef, 1.0 + c.clip_coef);
    let (pg_loss, d_pg_dlogp) = if unclipped >= clipped {
        (unclipped, -a * ratio)
    } else {
        (clipped, 0.0)
    };

    // Value loss.
    let (v, r, v_old) = (s.value as f64, s.ret as f64, s.old_value as f64);
    let (value_loss, d_value) = if c.clip_value_loss {
        let v_clip = v_old + (v - v_old).clamp(-c.clip_coef, c.clip_coef);
        let (l_unclipped, l_clipped) = ((v - r) * (v - r), (v_clip - r) * (v_clip - r));
        if l_unclipped >= l_clipped {
            (0.5 * l_unclipped, v - r)
        } else {
            let inside = (v - v_old).abs() < c.clip_coef;
            (0.5 * l_clipped, if inside { v_clip - r } else { 0.0 })
        }
    } else {
        (0.5 * (v - r) * (v - r), v - r)
    };

    let entropy = gaussian::entropy(s.log_std);

    let mut g = SampleGrad {
        d_mean: [0.0; ACTION_DIM],
        d_log_std: [0.0; ACTION_DIM],
        d_value: c.vf_coef * d_value,
    };
    for j in 0..ACTION_DIM {
        g.d_mean[j] = d_pg_dlogp * dlogp_dmean[j];
        // d entropy / d log_std_j = 1.
        g.d_log_std[j] = d_pg_dlogp * dlogp_dlogstd[j] - c.ent_coef;
    }
    let terms = SampleTerms {
        pg_loss,
        value_loss,
        entropy,
        approx_kl: (ratio - 1.0) - log_ratio,
        clipped: (ratio - 1.0).abs() > c.clip_coef,
    };
    (terms, g)
}

/// Loss terms summed over samples (f64, merged in a fixed order).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct LossSums {
    pub samples: usize,
    pub pg_loss: f64,
    pub value_loss: f64,
    pub entropy: f64,
    pub approx_kl: f64,
    pub clipped: usize,
}

impl LossSums {
    pub fn add(&mut self, t: &SampleTerms) {
        self.samples += 1;
        self.pg_loss += t.pg_loss;
        self.value_loss += t.value_loss;
        self.entropy += t.entropy;
        self.approx_kl += t.approx_kl;
        self.clipped += t.clipped as usize;
    }

    pub fn merge(&mut self, o: &LossSums) {
        self.samples += o.samples;
        self.pg_loss += o.pg_loss;
        self.value_loss += o.value_loss;
        self.entropy += o.entropy;
        self.approx_kl += o.approx_kl;
        self.clipped += o.clipped;
    }

    /// The minibatch loss `mean(pg) + vf_coef mean(v) - ent_coef mean(H)`.
    pub fn total(&self, c: &LossCoefs) -> f64 {
        let n = self.samples.max(1) as f64;
        (self.pg_loss + c.vf_coef * self.value_loss - c.ent_coef * self.entropy) / n
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn coefs() -> LossCoefs {
        LossCoefs {
            clip_coef: 0.2,
            clip_value_loss: true,
            ent_coef: 0.01,
            vf_coef: 0.5,
            adv_norm: [(0.0, 1.0); N_TASKS],
        }
    }

    /// A sample whose ratio is exactly `ratio` (old log-prob set from the new one).
    fn with_ratio<'a>(
        mean: &'a [f32],
        log_std: &'a [f32],
        action: &'a [f32],
        ratio: f64,
        adv: f64,
    ) -> Sample<'a> {
        let logp = gaussian::log_prob(action, mean, log_std);
        Sample {
            mean,
            log_std,
            action,
            old_logprob: (logp - ratio.ln()) as f32,
            advantage: adv,
            ret: 1.0,
            old_value: 1.0,
            value: 1.0,
        }
    }

    #[test]
    fn clipped_objective_on_fixed_numbers() {
        let mean = [0.1f32, -0.2, 0.3, 0.0];
        let log_std = [0.0f32; 4];
        let action = [0.3f32, -0.1, 0.2, 0.5];
        let c = coefs();
        // (ratio, advantage, expected pg loss, gradient flows?)
        let cases = [
            (1.5, 2.0, -2.4, false), // A > 0, ratio above 1 + c: clipped, no gradient
            (0.5, 2.0, -1.0, true),  // A > 0, ratio below 1 - c: unclipped (pessimistic) term
            (1.5, -1.0, 1.5, true),  // A < 0, ratio above 1 + c: unclipped
            (0.5, -1.0, 0.8, false), // A < 0, ratio below 1 - c: clipped, no gradient
            (1.1, 2.0, -2.2, true),  // inside the range: plain ratio * A
        ];
        for (ratio, adv, want, flows) in cases {
            let s = with_ratio(&mean, &log_std, &action, ratio, adv);
            let (t, g) = sample_loss(&s, &c);
            // The old log-prob is stored in f32, so the ratio is exact to ~1e-7.
            assert!(
                (t.pg_loss - want).abs() < 1e-6,
                "ratio {ratio} adv {adv}: {}",
                t.pg_loss
            );
            assert_eq!(t.clipped, (ratio - 1.0f64).abs() > 0.2);
            assert!((t.approx_kl - ((ratio - 1.0) - ratio.ln())).abs() < 1e-6);
            let dm = g.d_mean[0];
            if flows {
                // d pg / d mean_0 = -A ratio (a_0 - m_0) / sigma^2 = -A ratio 0.2.
                assert!((dm - (-adv * ratio * 0.2)).abs() < 1e-6, "{dm}");
            } else {
                assert!(dm.abs() < 1e-12, "{dm}");
            }
        }
        // Entropy of four unit Gaussians: 4 (0.5 + 0.5 ln 2 pi) = 5.675754...
        let s = with_ratio(&mean, &log_std, &action, 1.0, 1.0);
        let (t, g) = sample_loss(&s, &c);
        assert!((t.entropy - 5.675_754_132_818_691).abs() < 1e-9);
        // With ratio 1 the log-std gradient is -A (z^2 - 1) - ent_coef; z_0 = 0.2.
        assert!((g.d_log_std[0] - (-(0.04 - 1.0) - 0.01)).abs() < 1e-6);
    }

    #[test]
    fn value_loss_clipping_on_fixed_numbers() {
        let mean = [0.0f32; 4];
        let ls = [0.0f32; 4];
        let mut s = with_ratio(&mean, &ls, &mean, 1.0, 0.0);
        let c = coefs();
        // V = 2, R = 1, V_old = 1.5: unclipped (1)^2 = 1, clipped V 1.7 -> 0.49: max = 1.
        s.value = 2.0;
        s.ret = 1.0;
        s.old_value = 1.5;
        let (t, g) = sample_loss(&s, &c);
        assert!((t.value_loss - 0.5).abs() < 1e-12);
        assert!((g.d_value - 0.5 * 1.0).abs() < 1e-12);
        // V = 1.0, R = 0.0, V_old = 1.5: unclipped 1.0, clipped V = 1.3 -> 1.69: clipped wins,
        // V moved more than the clip, so no gradient.
        s.value = 1.0;
        s.ret = 0.0;
        let (t, g) = sample_loss(&s, &c);
        assert!((t.value_loss - 0.5 * 1.69).abs() < 1e-6, "{}", t.value_loss);
        assert_eq!(g.d_value, 0.0);
        // Without clipping: 0.5 (V - R)^2 and gradient vf_coef (V - R).
        let c2 = LossCoefs {
            clip_value_loss: false,
            ..c
        };
        let (t, g) = sample_loss(&s, &c2);
        assert!((t.value_loss - 0.5).abs() < 1e-12);
        assert!((g.d_value - 0.5).abs() < 1e-12);
    }
}
