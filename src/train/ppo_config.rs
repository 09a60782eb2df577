//! PPO's hyperparameters: `config/train.toml` (every key documented there), checked when
//! loaded, and what they derive (rollout size, the learning rate of an update, the loss
//! coefficients). Read by the training engine (`engine::Learner::new`), the PPO update and the
//! training run.

use super::loss::LossCoefs;
use crate::config::{join_key, Checker, Validate};
use crate::tasks::{TaskKind, N_TASKS};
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

fn per_task_default() -> bool {
    true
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
    /// The critics' Adam rate, on the same schedule (optional; without it the critics learn
    /// at `learning_rate`, one rate for everything as CleanRL). Set for a fine-tune: a fresh
    /// critic must fit a converged policy's returns while its policy moves little.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub critic_learning_rate: Option<f64>,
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
    /// Whether `norm_adv` and `norm_returns` keep one group per task (true, the default) or
    /// one over all tasks together (false: a minibatch's advantages share one mean and std,
    /// and every task's rewards one return scale, as single-task CleanRL does): the
    /// ablation of what per-task normalisation does to the benefit of sharing.
    #[serde(default = "per_task_default")]
    pub norm_per_task: bool,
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
    /// Phases of the run (`[[schedule]]`, optional): from each phase's sample count on, its
    /// keys replace the ones above. Ascending `at`.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub schedule: Vec<SchedulePhase>,
}

/// One `[[schedule]]` entry: the keys that change from `at` samples on (the run's total,
/// resumes included). With the linear schedule a phase's `learning_rate` is the value the
/// anneal starts from, so the rate at progress p is `learning_rate * (1 - p)`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SchedulePhase {
    /// A sample count such as "100M".
    pub at: String,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub learning_rate: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ent_coef: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub clip_coef: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub epochs: Option<usize>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub target_kl: Option<f64>,
    /// Per task; a task left out keeps its floor.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub log_std_min: Option<PerTaskChange>,
}

/// Some of the per-task values (a task left out keeps its value).
pub type PerTaskChange = crate::tasks::PerTaskOverride;

impl SchedulePhase {
    /// The phase's start, samples (0 when `at` does not parse; validation refuses that).
    pub fn start(&self) -> u64 {
        crate::config::parse_samples(&self.at).unwrap_or(0)
    }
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
        if let Some(x) = self.critic_learning_rate {
            c.range(p, "critic_learning_rate", x, 1e-9, 1.0);
        }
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
        let mut last = 0;
        for (i, ph) in self.schedule.iter().enumerate() {
            let key = format!("schedule[{i}]");
            match crate::config::parse_samples(&ph.at) {
                Err(e) => c.fail(p, &format!("{key}.at"), e),
                Ok(n) if n <= last && i > 0 => c.fail(
                    p,
                    &format!("{key}.at"),
                    format!(
                        "{:?} is not after the phase before; allowed: ascending",
                        ph.at
                    ),
                ),
                Ok(n) => {
                    last = n;
                    // Each phase's values in the ranges above (the phase applied to the base).
                    let mut now = self.at(n);
                    now.schedule.clear();
                    now.validate(c, &join_key(p, &key));
                }
            }
        }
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
    /// The settings in force at `samples`: these with every `[[schedule]]` phase that has
    /// begun applied in order.
    pub fn at(&self, samples: u64) -> PpoConfig {
        let mut c = self.clone();
        for ph in self.schedule.iter().filter(|ph| ph.start() <= samples) {
            if let Some(x) = ph.learning_rate {
                c.learning_rate = x;
            }
            if let Some(x) = ph.ent_coef {
                c.ent_coef = x;
            }
            if let Some(x) = ph.clip_coef {
                c.clip_coef = x;
            }
            if let Some(x) = ph.epochs {
                c.epochs = x;
            }
            if let Some(x) = ph.target_kl {
                c.target_kl = x;
            }
            if let Some(f) = ph.log_std_min {
                c.log_std_min.racing = f.racing.unwrap_or(c.log_std_min.racing);
                c.log_std_min.stabilize = f.stabilize.unwrap_or(c.log_std_min.stabilize);
                c.log_std_min.track = f.track.unwrap_or(c.log_std_min.track);
            }
        }
        c
    }

    /// How many phases have begun at `samples`.
    pub fn phase_at(&self, samples: u64) -> usize {
        self.schedule
            .iter()
            .filter(|ph| ph.start() <= samples)
            .count()
    }

    /// Samples per rollout.
    pub fn rollout_size(&self) -> usize {
        self.n_envs * self.rollout_steps
    }

    /// Learning rate for the update that starts after `progress` (0 at the first update, the
    /// fraction of the run's updates already done).
    pub fn learning_rate_at(&self, progress: f64) -> f64 {
        self.scheduled(self.learning_rate, progress)
    }

    /// The critics' rate for the update that starts after `progress`: `critic_learning_rate`
    /// (or `learning_rate`) on the same schedule.
    pub fn critic_learning_rate_at(&self, progress: f64) -> f64 {
        let base = self.critic_learning_rate.unwrap_or(self.learning_rate);
        self.scheduled(base, progress)
    }

    /// A rate that starts at `base`, after `progress` of the run under `lr_schedule`.
    fn scheduled(&self, base: f64, progress: f64) -> f64 {
        match self.lr_schedule {
            LrSchedule::Constant => base,
            LrSchedule::Linear => base * (1.0 - progress.clamp(0.0, 1.0)),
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

#[cfg(test)]
mod tests {
    use super::*;

    fn shipped() -> PpoConfig {
        crate::config::load(&crate::config::default_config_dir().join("train.toml")).unwrap()
    }

    #[test]
    fn normalisation_is_per_task_unless_the_file_says_otherwise() {
        assert!(shipped().norm_per_task);
        let path = crate::config::default_config_dir().join("train.toml");
        let text = std::fs::read_to_string(path).unwrap();
        let without: String = text
            .lines()
            .filter(|l| !l.starts_with("norm_per_task"))
            .map(|l| format!("{l}\n"))
            .collect();
        let c: PpoConfig = toml::from_str(&without).unwrap();
        assert!(c.norm_per_task, "a file without the key is per task");
        let c: PpoConfig =
            toml::from_str(&text.replace("norm_per_task = true", "norm_per_task = false")).unwrap();
        assert!(!c.norm_per_task);
    }

    #[test]
    fn a_schedule_changes_its_keys_from_its_sample_count_on() {
        let mut c = shipped();
        c.schedule = vec![
            SchedulePhase {
                at: "100M".into(),
                learning_rate: Some(1.5e-3),
                ent_coef: None,
                clip_coef: None,
                epochs: None,
                target_kl: None,
                log_std_min: Some(PerTaskChange {
                    racing: None,
                    stabilize: Some(-1.6),
                    track: None,
                }),
            },
            SchedulePhase {
                at: "200M".into(),
                learning_rate: None,
                ent_coef: Some(0.01),
                clip_coef: None,
                epochs: Some(3),
                target_kl: None,
                log_std_min: None,
            },
        ];
        let early = c.at(99_999_999);
        assert_eq!(
            (early.learning_rate, early.phase_at(99_999_999)),
            (c.learning_rate, 0)
        );
        let mid = c.at(100_000_000);
        assert_eq!(mid.learning_rate, 1.5e-3);
        assert_eq!(mid.log_std_min.stabilize, -1.6);
        assert_eq!(mid.log_std_min.racing, c.log_std_min.racing);
        assert_eq!(mid.epochs, c.epochs);
        let late = c.at(250_000_000);
        assert_eq!(
            (late.learning_rate, late.ent_coef, late.epochs),
            (1.5e-3, 0.01, 3)
        );
        assert_eq!(c.phase_at(250_000_000), 2);
        let mut k = Checker::new();
        c.validate(&mut k, "");
        assert!(k.into_result(std::path::Path::new("t.toml")).is_ok());
        // Out of order, and out of range in a phase: refused by name.
        c.schedule[1].at = "50M".into();
        let mut k = Checker::new();
        c.validate(&mut k, "");
        assert_eq!(
            k.into_result(std::path::Path::new("t.toml"))
                .unwrap_err()
                .key,
            "schedule[1].at"
        );
        c.schedule[1].at = "300M".into();
        c.schedule[1].ent_coef = Some(5.0);
        let mut k = Checker::new();
        c.validate(&mut k, "");
        assert_eq!(
            k.into_result(std::path::Path::new("t.toml"))
                .unwrap_err()
                .key,
            "schedule[1].ent_coef"
        );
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
        // The critics follow the policy's rate unless they have their own, on the schedule.
        assert_eq!(
            cfg.critic_learning_rate_at(0.75),
            cfg.learning_rate_at(0.75)
        );
        cfg.critic_learning_rate = Some(1e-3);
        assert!((cfg.critic_learning_rate_at(0.75) - 2.5e-4).abs() < 1e-15);
        assert_eq!(cfg.critic_learning_rate_at(1.0), 0.0);
        cfg.critic_learning_rate = Some(2.0);
        let mut k = Checker::new();
        cfg.validate(&mut k, "");
        let e = k.into_result(std::path::Path::new("t.toml")).unwrap_err();
        assert_eq!(e.key, "critic_learning_rate");
    }
}
