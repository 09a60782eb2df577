//! PPO, readable top to bottom (after CleanRL's `ppo_continuous_action.py`): the rollout
//! storage, GAE, and one full update (epochs x shuffled minibatches) returning the diagnostics
//! that say whether training is healthy. The hyperparameters are in [`super::ppo_config`], the
//! per-sample loss with its gradient in [`super::loss`] (re-exported here).
//!
//! Multi-task specifics: every sample carries its task in the one-hot of its input row; each
//! task has its own critic, its own reward scale (`normalize::RewardScaler`) and its own
//! advantage normalisation inside a minibatch, so a task with large rewards cannot drown the
//! others' policy gradient.

pub use super::loss::{sample_loss, LossCoefs, LossSums, Sample, SampleGrad, SampleTerms};
pub use super::ppo_config::{LrSchedule, PerTask, PpoConfig};

pub use super::engine::Rates;
use super::engine::{Batch, Learner};
use super::init::Rng;
use super::normalize::task_of_row;
use crate::policy::network::{ACTION_DIM, INPUT_WIDTH};
use crate::tasks::N_TASKS;

// ---------------------------------------------------------------------------------------------
// Rollout storage
// ---------------------------------------------------------------------------------------------

/// One rollout: `n_steps` steps of `n_envs` environments, every array step-major (`[step][env]`),
/// sample index `step * n_envs + env`.
#[derive(Debug, Clone, PartialEq)]
pub struct RolloutBuffer {
    pub n_envs: usize,
    pub n_steps: usize,
    /// Raw policy input rows (`policy::network::pack_input`), `[step][env][INPUT_WIDTH]`.
    pub obs: Vec<f32>,
    /// Actions as sampled, before the environment clamps them, `[step][env][ACTION_DIM]`.
    pub actions: Vec<f32>,
    /// Log-probabilities of the actions under the rollout policy.
    pub logprobs: Vec<f32>,
    /// Rewards (already scaled per task when `norm_returns`).
    pub rewards: Vec<f32>,
    /// Critic values of `obs` during the rollout.
    pub values: Vec<f32>,
    /// The step ended the episode in a terminal state (no bootstrap).
    pub terminated: Vec<bool>,
    /// The step ended the episode by a time limit (bootstrap from `final_values`).
    pub truncated: Vec<bool>,
    /// Value of the final observation of a truncated episode (read only where `truncated`).
    pub final_values: Vec<f32>,
    /// Filled by [`RolloutBuffer::compute_gae`].
    pub advantages: Vec<f32>,
    /// Filled by [`RolloutBuffer::compute_gae`]: advantages + values, the critic's targets.
    pub returns: Vec<f32>,
}

impl RolloutBuffer {
    pub fn new(n_envs: usize, n_steps: usize) -> Self {
        let n = n_envs * n_steps;
        Self {
            n_envs,
            n_steps,
            obs: vec![0.0; n * INPUT_WIDTH],
            actions: vec![0.0; n * ACTION_DIM],
            logprobs: vec![0.0; n],
            rewards: vec![0.0; n],
            values: vec![0.0; n],
            terminated: vec![false; n],
            truncated: vec![false; n],
            final_values: vec![0.0; n],
            advantages: vec![0.0; n],
            returns: vec![0.0; n],
        }
    }

    /// Number of samples.
    pub fn len(&self) -> usize {
        self.n_envs * self.n_steps
    }
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Sample index of (`step`, `env`).
    pub fn index(&self, step: usize, env: usize) -> usize {
        step * self.n_envs + env
    }

    /// Task slot of sample `i` (from its input row's one-hot).
    pub fn task(&self, i: usize) -> usize {
        task_of_row(&self.obs[i * INPUT_WIDTH..(i + 1) * INPUT_WIDTH])
    }

    /// Advantages and returns; `last_values[env]` is the value of each environment's
    /// observation after the last step.
    pub fn compute_gae(&mut self, last_values: &[f32], gamma: f64, lambda: f64) {
        gae(
            &GaeInput {
                n_envs: self.n_envs,
                rewards: &self.rewards,
                values: &self.values,
                terminated: &self.terminated,
                truncated: &self.truncated,
                final_values: &self.final_values,
                last_values,
                gamma,
                lambda,
            },
            &mut self.advantages,
            &mut self.returns,
        );
    }

    /// The buffer as the engine's batch.
    pub fn batch(&self) -> Batch<'_> {
        Batch {
            obs: &self.obs,
            actions: &self.actions,
            logprobs: &self.logprobs,
            advantages: &self.advantages,
            returns: &self.returns,
            values: &self.values,
        }
    }
}

/// What GAE reads, `[step][env]` arrays.
#[derive(Debug, Clone, Copy)]
pub struct GaeInput<'a> {
    pub n_envs: usize,
    pub rewards: &'a [f32],
    pub values: &'a [f32],
    pub terminated: &'a [bool],
    pub truncated: &'a [bool],
    pub final_values: &'a [f32],
    pub last_values: &'a [f32],
    pub gamma: f64,
    pub lambda: f64,
}

/// Generalised advantage estimation, per environment backwards in time:
///
/// - terminated step: `delta = r - V(s)`, and the recursion restarts (nothing after a terminal
///   state belongs to this episode);
/// - truncated step: `delta = r + gamma V(final obs) - V(s)`, recursion restarts (the time limit
///   is not part of the MDP, so the cut-off episode is bootstrapped from its true last state,
///   not from the next episode's first);
/// - otherwise `delta = r + gamma V(s') - V(s)` and `A = delta + gamma lambda A'`, `s'` the next
///   step's observation (or `last_values` after the last step).
///
/// `returns = advantages + values`.
pub fn gae(inp: &GaeInput<'_>, advantages: &mut [f32], returns: &mut [f32]) {
    let n = inp.rewards.len();
    let n_envs = inp.n_envs;
    assert!(
        n_envs > 0 && n.is_multiple_of(n_envs),
        "gae: [step][env] arrays"
    );
    assert_eq!(inp.last_values.len(), n_envs, "gae: one last value per env");
    let steps = n / n_envs;
    for e in 0..n_envs {
        let mut next_adv = 0.0f64;
        for t in (0..steps).rev() {
            let i = t * n_envs + e;
            let v = inp.values[i] as f64;
            let r = inp.rewards[i] as f64;
            let next_value = if t + 1 == steps {
                inp.last_values[e]
            } else {
                inp.values[i + n_envs]
            } as f64;
            let adv = if inp.terminated[i] {
                r - v
            } else if inp.truncated[i] {
                r + inp.gamma * inp.final_values[i] as f64 - v
            } else {
                let delta = r + inp.gamma * next_value - v;
                delta + inp.gamma * inp.lambda * next_adv
            };
            next_adv = adv;
            advantages[i] = adv as f32;
            returns[i] = (adv + v) as f32;
        }
    }
}

// ---------------------------------------------------------------------------------------------
// One update
// ---------------------------------------------------------------------------------------------

/// What one PPO update reports (means over its minibatches unless said otherwise).
#[derive(Debug, Clone, PartialEq)]
pub struct Diagnostics {
    pub policy_loss: f64,
    pub value_loss: f64,
    /// Mean policy entropy (nats, summed over the action dimensions).
    pub entropy: f64,
    pub approx_kl: f64,
    /// Fraction of samples whose ratio left the clip range.
    pub clip_fraction: f64,
    /// Per task (one-hot order), `1 - Var(R - V) / Var(R)` of the rollout's values against
    /// its returns; NaN for a task without samples or with constant returns.
    pub explained_variance: [f64; N_TASKS],
    /// The policy's rate.
    pub learning_rate: f64,
    /// The critics' rate.
    pub critic_learning_rate: f64,
    /// Global gradient norm before clipping.
    pub grad_norm: f64,
    /// Epochs completed (fewer than configured when `target_kl` stopped the update).
    pub epochs: usize,
    /// Minibatch steps taken.
    pub minibatches: usize,
    /// Steps whose gradient was not finite and was skipped.
    pub skipped_steps: usize,
}

/// `1 - Var(y - pred) / Var(y)` per task over the buffer.
pub fn explained_variance(buf: &RolloutBuffer) -> [f64; N_TASKS] {
    let mut out = [f64::NAN; N_TASKS];
    for (k, o) in out.iter_mut().enumerate() {
        let idx: Vec<usize> = (0..buf.len()).filter(|&i| buf.task(i) == k).collect();
        if idx.is_empty() {
            continue;
        }
        let n = idx.len() as f64;
        let mean = |f: &dyn Fn(usize) -> f64| idx.iter().map(|&i| f(i)).sum::<f64>() / n;
        let y = |i: usize| buf.returns[i] as f64;
        let d = |i: usize| buf.returns[i] as f64 - buf.values[i] as f64;
        let (my, md) = (mean(&y), mean(&d));
        let var_y = mean(&|i| (y(i) - my).powi(2));
        let var_d = mean(&|i| (d(i) - md).powi(2));
        *o = if var_y == 0.0 {
            f64::NAN
        } else {
            1.0 - var_d / var_y
        };
    }
    out
}

/// One PPO update from a filled rollout buffer (GAE already computed): `cfg.epochs` passes,
/// each over the rollout shuffled by `rng` and cut into minibatches of `cfg.minibatch_size`;
/// per minibatch: loss and gradient, global-norm clip, Adam step at the rates `lr` (one
/// `f64` for policy and critics alike, or [`Rates`]). Stops
/// after an epoch whose mean approximate KL exceeds `cfg.target_kl` (when set).
pub fn ppo_update(
    learner: &mut Learner,
    buf: &RolloutBuffer,
    cfg: &PpoConfig,
    lr: impl Into<Rates>,
    rng: &mut Rng,
) -> Diagnostics {
    let lr: Rates = lr.into();
    let n = buf.len();
    let mb = cfg.minibatch_size.clamp(1, n.max(1));
    // Each sample's normalisation group: its task, or one group for all when not per task.
    let groups: Vec<u8> = (0..n)
        .map(|i| {
            if cfg.norm_per_task {
                buf.task(i) as u8
            } else {
                0
            }
        })
        .collect();
    let mut indices: Vec<u32> = (0..n as u32).collect();
    let batch = buf.batch();
    let log_std_min = cfg.log_std_min.by_index();
    let mut total = LossSums::default();
    let (mut grad_norm, mut minibatches, mut epochs, mut skipped) = (0.0, 0, 0, 0);
    for _ in 0..cfg.epochs {
        rng.shuffle(&mut indices);
        let mut epoch = LossSums::default();
        for mb_idx in indices.chunks(mb) {
            let mut coefs = cfg.loss_coefs();
            if cfg.norm_adv {
                coefs.adv_norm = advantage_moments(&buf.advantages, &groups, mb_idx);
                if !cfg.norm_per_task {
                    coefs.adv_norm = [coefs.adv_norm[0]; N_TASKS];
                }
            }
            let sums = learner.loss_and_grad(&batch, mb_idx, &coefs, true);
            let norm = learner.apply_gradient(lr, cfg.max_grad_norm as f32);
            learner.floor_log_std(&log_std_min);
            if norm.is_finite() {
                grad_norm += norm;
            } else {
                skipped += 1;
            }
            epoch.merge(&sums);
            minibatches += 1;
        }
        total.merge(&epoch);
        epochs += 1;
        let epoch_kl = epoch.approx_kl / epoch.samples.max(1) as f64;
        if cfg.target_kl > 0.0 && epoch_kl > cfg.target_kl {
            break;
        }
    }
    let s = total.samples.max(1) as f64;
    Diagnostics {
        policy_loss: total.pg_loss / s,
        value_loss: total.value_loss / s,
        entropy: total.entropy / s,
        approx_kl: total.approx_kl / s,
        clip_fraction: total.clipped as f64 / s,
        explained_variance: explained_variance(buf),
        learning_rate: lr.policy,
        critic_learning_rate: lr.critic,
        grad_norm: grad_norm / (minibatches - skipped).max(1) as f64,
        epochs,
        minibatches,
        skipped_steps: skipped,
    }
}

/// Per task `(mean, 1 / (std + 1e-8))` of the advantages of a minibatch (std with Bessel's
/// correction, as `torch.std`; 0 for a single sample).
pub fn advantage_moments(adv: &[f32], tasks: &[u8], idx: &[u32]) -> [(f64, f64); N_TASKS] {
    let mut sum = [0.0f64; N_TASKS];
    let mut count = [0usize; N_TASKS];
    for &i in idx {
        let k = tasks[i as usize] as usize;
        sum[k] += adv[i as usize] as f64;
        count[k] += 1;
    }
    let mean: Vec<f64> = (0..N_TASKS)
        .map(|k| sum[k] / count[k].max(1) as f64)
        .collect();
    let mut sq = [0.0f64; N_TASKS];
    for &i in idx {
        let k = tasks[i as usize] as usize;
        sq[k] += (adv[i as usize] as f64 - mean[k]).powi(2);
    }
    let mut out = [(0.0, 1.0); N_TASKS];
    for k in 0..N_TASKS {
        let std = if count[k] > 1 {
            (sq[k] / (count[k] - 1) as f64).sqrt()
        } else {
            0.0
        };
        out[k] = (mean[k], 1.0 / (std + 1e-8));
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// GAE on two 5-step environments (gamma = lambda = 0.5, rewards 1..5, values
    /// 0.5, 1.0, .., 2.5, bootstrap value 3.0 after the last step), worked by hand:
    ///
    /// env 0, terminal at step 2:
    ///   t4: d = 5 + 0.5*3.0 - 2.5 = 4.0                        A = 4.0
    ///   t3: d = 4 + 0.5*2.5 - 2.0 = 3.25                       A = 3.25 + 0.25*4.0 = 4.25
    ///   t2: terminated, d = 3 - 1.5 = 1.5                      A = 1.5
    ///   t1: d = 2 + 0.5*1.5 - 1.0 = 1.75                       A = 1.75 + 0.25*1.5 = 2.125
    ///   t0: d = 1 + 0.5*1.0 - 0.5 = 1.0                        A = 1.0 + 0.25*2.125 = 1.53125
    /// env 1, truncated at step 1 with final-observation value 4.0:
    ///   t4: A = 4.0, t3: A = 4.25 (as env 0)
    ///   t2: d = 3 + 0.5*2.0 - 1.5 = 2.5                        A = 2.5 + 0.25*4.25 = 3.5625
    ///   t1: truncated, d = 2 + 0.5*4.0 - 1.0 = 3.0             A = 3.0
    ///   t0: d = 1.0                                            A = 1.0 + 0.25*3.0 = 1.75
    #[test]
    #[allow(clippy::needless_range_loop)]
    fn gae_matches_hand_computed_example() {
        let n_envs = 2;
        let mut b = RolloutBuffer::new(n_envs, 5);
        for t in 0..5 {
            for e in 0..n_envs {
                let i = b.index(t, e);
                b.rewards[i] = (t + 1) as f32;
                b.values[i] = 0.5 * (t + 1) as f32;
            }
        }
        let i = b.index(2, 0);
        b.terminated[i] = true;
        let i = b.index(1, 1);
        b.truncated[i] = true;
        b.final_values[i] = 4.0;
        // A final value where nothing is truncated must be ignored.
        let i = b.index(3, 0);
        b.final_values[i] = 100.0;
        b.compute_gae(&[3.0, 3.0], 0.5, 0.5);
        let want_adv = [
            [1.53125, 2.125, 1.5, 4.25, 4.0],
            [1.75, 3.0, 3.5625, 4.25, 4.0],
        ];
        for e in 0..n_envs {
            for t in 0..5 {
                let i = b.index(t, e);
                assert_eq!(b.advantages[i], want_adv[e][t], "env {e} step {t}");
                assert_eq!(
                    b.returns[i],
                    want_adv[e][t] + b.values[i],
                    "env {e} step {t}"
                );
            }
        }
    }

    #[test]
    fn advantage_moments_are_per_task() {
        let adv = [1.0f32, 3.0, 10.0, 30.0, 7.0];
        let tasks = [0u8, 0, 1, 1, 2];
        let m = advantage_moments(&adv, &tasks, &[0, 1, 2, 3, 4]);
        assert!((m[0].0 - 2.0).abs() < 1e-12);
        assert!((1.0 / m[0].1 - 2f64.sqrt()).abs() < 1e-6);
        assert!((m[1].0 - 20.0).abs() < 1e-12);
        assert!((1.0 / m[1].1 - 200f64.sqrt()).abs() < 1e-5);
        assert!((m[2].0 - 7.0).abs() < 1e-12);
    }
}
