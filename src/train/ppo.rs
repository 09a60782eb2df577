//! PPO, readable top to bottom (after CleanRL's `ppo_continuous_action.py`): the
//! hyperparameters, the rollout storage, GAE, the per-sample loss (clipped surrogate, value loss,
//! entropy) with its gradient, and one full update (epochs x shuffled minibatches) returning
//! the diagnostics that say whether training is healthy.
//!
//! Multi-task specifics: every sample carries its task in the one-hot of its input row; each
//! task has its own critic, its own reward scale (`normalize::RewardScaler`) and its own
//! advantage normalisation inside a minibatch, so a task with large rewards cannot drown the
//! others' policy gradient.

use super::engine::{Batch, Learner};
use super::gaussian;
use super::init::Rng;
use super::normalize::task_of_row;
use crate::config::{Checker, Validate};
use crate::policy::network::{ACTION_DIM, INPUT_WIDTH, N_TASKS};
use crate::tasks::TaskKind;
use serde::{Deserialize, Serialize};

/// How the learning rate changes over the run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum LrSchedule {
    /// `learning_rate` throughout.
    Constant,
    /// From `learning_rate` down to 0 at the end of the run (CleanRL's `anneal_lr`).
    Linear,
}

/// PPO hyperparameters: `config/train.toml` (every key documented there).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PpoConfig {
    /// Seed of initialisation, minibatch shuffling and exploration noise.
    pub seed: u64,
    /// Threads of the training engine (results are bit-identical for a seed at any thread
    /// count up to 8; above 8, for the same thread count).
    pub threads: usize,
    /// Environments stepped in parallel.
    pub n_envs: usize,
    /// Steps per environment per rollout; a rollout holds `n_envs * rollout_steps` samples.
    pub rollout_steps: usize,
    /// Passes over the rollout per update.
    pub epochs: usize,
    /// Samples per minibatch; must divide the rollout size.
    pub minibatch_size: usize,
    /// Adam learning rate (at the start of the run for the linear schedule).
    pub learning_rate: f64,
    /// Learning-rate schedule.
    pub lr_schedule: LrSchedule,
    /// Discount factor.
    pub gamma: f64,
    /// GAE lambda.
    pub gae_lambda: f64,
    /// PPO ratio clip (also the value clip when `clip_value_loss`).
    pub clip_coef: f64,
    /// Clip the value loss around the rollout's values (CleanRL's `clip_vloss`).
    pub clip_value_loss: bool,
    /// Entropy bonus coefficient.
    pub ent_coef: f64,
    /// Value loss coefficient.
    pub vf_coef: f64,
    /// Global gradient-norm clip over all parameters.
    pub max_grad_norm: f64,
    /// Stop the epochs early when an epoch's mean approximate KL exceeds this; 0 disables.
    pub target_kl: f64,
    /// Normalise advantages per task within each minibatch.
    pub norm_adv: bool,
    /// Normalise observations by running statistics (shared part and each task's part).
    pub norm_obs: bool,
    /// Scale rewards per task by the running std of the discounted return.
    pub norm_returns: bool,
    /// Normalised observations are clipped to +- this.
    pub obs_clip: f64,
    /// Initial log standard deviation of the Gaussian policy (every task and action).
    pub init_log_std: f64,
    /// Floor of each task's learned log standard deviation, held after every Adam step and
    /// on a resumed checkpoint; -20 = no floor.
    pub log_std_min: PerTask,
    /// Adam epsilon.
    pub adam_eps: f64,
    /// Write a checkpoint every this many updates; 0 writes one only at the end.
    pub checkpoint_interval: u64,
    /// Every this many updates, fly the deterministic policy (the mean action, as deployed)
    /// on fresh episodes of each task and log its return and crash rate; 0 never.
    pub eval_interval: u64,
}

impl Validate for PpoConfig {
    fn validate(&self, c: &mut Checker, p: &str) {
        c.range_u(p, "threads", self.threads as u64, 1, 256);
        c.range_u(p, "n_envs", self.n_envs as u64, 1, 1 << 20);
        c.range_u(p, "rollout_steps", self.rollout_steps as u64, 1, 1 << 20);
        c.range_u(p, "epochs", self.epochs as u64, 1, 1000);
        let samples = (self.n_envs * self.rollout_steps) as u64;
        c.range_u(
            p,
            "minibatch_size",
            self.minibatch_size as u64,
            1,
            samples.max(1),
        );
        if self.minibatch_size > 0 && !samples.is_multiple_of(self.minibatch_size as u64) {
            c.fail(
                p,
                "minibatch_size",
                format!(
                    "{} does not divide the rollout size n_envs * rollout_steps = {samples}",
                    self.minibatch_size
                ),
            );
        }
        c.range(p, "learning_rate", self.learning_rate, 1e-9, 1.0);
        c.range(p, "gamma", self.gamma, 0.0, 1.0);
        c.range(p, "gae_lambda", self.gae_lambda, 0.0, 1.0);
        c.range(p, "clip_coef", self.clip_coef, 1e-6, 10.0);
        c.range(p, "ent_coef", self.ent_coef, 0.0, 1.0);
        c.range(p, "vf_coef", self.vf_coef, 0.0, 100.0);
        c.range(p, "max_grad_norm", self.max_grad_norm, 1e-6, 1e6);
        c.range(p, "target_kl", self.target_kl, 0.0, 10.0);
        c.range(p, "obs_clip", self.obs_clip, 1e-3, 1e6);
        c.range(p, "init_log_std", self.init_log_std, -5.0, 2.0);
        for task in TaskKind::LEARNED {
            let key = format!("log_std_min.{}", task.name());
            c.range(p, &key, self.log_std_min.get(task), -20.0, 2.0);
        }
        c.range(p, "adam_eps", self.adam_eps, 1e-12, 1e-2);
        c.range_u(
            p,
            "checkpoint_interval",
            self.checkpoint_interval,
            0,
            1 << 40,
        );
        c.range_u(p, "eval_interval", self.eval_interval, 0, 1 << 40);
    }
}

/// One value per learned task (a `[table]` with keys racing, stabilize, track).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PerTask {
    pub racing: f64,
    pub stabilize: f64,
    pub track: f64,
}

impl PerTask {
    pub fn get(&self, task: TaskKind) -> f64 {
        match task {
            TaskKind::Racing => self.racing,
            TaskKind::Stabilize => self.stabilize,
            TaskKind::Track => self.track,
        }
    }

    /// The values in one-hot order, as f32.
    pub fn by_index(&self) -> [f32; N_TASKS] {
        TaskKind::LEARNED.map(|t| self.get(t) as f32)
    }
}

impl PpoConfig {
    /// Samples per rollout.
    pub fn rollout_size(&self) -> usize {
        self.n_envs * self.rollout_steps
    }

    /// Learning rate for the update that starts after `progress` (0 at the first update, the
    /// fraction of the run's updates already done).
    pub fn learning_rate_at(&self, progress: f64) -> f64 {
        match self.lr_schedule {
            LrSchedule::Constant => self.learning_rate,
            LrSchedule::Linear => self.learning_rate * (1.0 - progress.clamp(0.0, 1.0)),
        }
    }

    /// The loss coefficients of the update.
    pub fn loss_coefs(&self) -> LossCoefs {
        LossCoefs {
            clip_coef: self.clip_coef,
            clip_value_loss: self.clip_value_loss,
            ent_coef: self.ent_coef,
            vf_coef: self.vf_coef,
            adv_norm: [(0.0, 1.0); N_TASKS],
        }
    }
}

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
// The loss of one sample
// ---------------------------------------------------------------------------------------------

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
    pub learning_rate: f64,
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
/// per minibatch: loss and gradient, global-norm clip, Adam step at learning rate `lr`. Stops
/// after an epoch whose mean approximate KL exceeds `cfg.target_kl` (when set).
pub fn ppo_update(
    learner: &mut Learner,
    buf: &RolloutBuffer,
    cfg: &PpoConfig,
    lr: f64,
    rng: &mut Rng,
) -> Diagnostics {
    let n = buf.len();
    let mb = cfg.minibatch_size.clamp(1, n.max(1));
    let tasks: Vec<u8> = (0..n).map(|i| buf.task(i) as u8).collect();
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
                coefs.adv_norm = advantage_moments(&buf.advantages, &tasks, mb_idx);
            }
            let sums = learner.loss_and_grad(&batch, mb_idx, &coefs, true);
            let norm = learner.apply_gradient(lr as f32, cfg.max_grad_norm as f32);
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
        learning_rate: lr,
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

    #[test]
    fn linear_schedule_anneals_to_zero() {
        let text = std::fs::read_to_string(crate::config::default_config_dir().join("train.toml"))
            .unwrap();
        let mut cfg: PpoConfig =
            crate::config::parse(std::path::Path::new("train.toml"), &text).unwrap();
        cfg.lr_schedule = LrSchedule::Linear;
        assert_eq!(cfg.learning_rate_at(0.0), cfg.learning_rate);
        assert!((cfg.learning_rate_at(0.75) - 0.25 * cfg.learning_rate).abs() < 1e-15);
        assert_eq!(cfg.learning_rate_at(1.0), 0.0);
    }
}
