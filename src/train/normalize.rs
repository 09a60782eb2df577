//! Running statistics for observation and return normalisation.
//!
//! Observations: one normaliser over the shared part (statistics from every task's rows) and
//! one per task over that task's own observation, as `policy::network::ActorNetwork` carries
//! them. The running statistics update during the rollout; the forward passes use a frozen copy
//! that is refreshed only after each PPO update ([`ObsNormalizer::freeze`]), so the update sees
//! exactly the inputs the rollout's log-probabilities were computed with.
//!
//! Returns: per-task reward scaling (the `NormalizeReward` wrapper of gym / CleanRL): each
//! reward is divided by the running standard deviation of its task's discounted return, so
//! every task's critic trains on its own, roughly unit scale, whatever its reward magnitude.

use crate::policy::network::{Normalizer, MAX_TASK_OBS, N_TASKS, SHARED_OBS};
use crate::tasks::TaskKind;

/// Added to the variance before the square root (gym's epsilon).
const VAR_EPS: f64 = 1e-8;

/// Running mean and variance per column (Chan et al. parallel update, f64).
#[derive(Debug, Clone, PartialEq)]
pub struct RunningMeanStd {
    /// Samples seen; before the first, mean 0 and variance 1 (the identity normaliser).
    pub count: f64,
    pub mean: Vec<f64>,
    pub var: Vec<f64>,
}

impl RunningMeanStd {
    pub fn new(n: usize) -> Self {
        Self {
            count: 0.0,
            mean: vec![0.0; n],
            var: vec![1.0; n],
        }
    }

    pub fn len(&self) -> usize {
        self.mean.len()
    }
    pub fn is_empty(&self) -> bool {
        self.mean.is_empty()
    }

    /// Merge a batch given by its per-column mean, (population) variance and size.
    pub fn update_moments(&mut self, mean: &[f64], var: &[f64], count: f64) {
        if count <= 0.0 {
            return;
        }
        if self.count == 0.0 {
            // The first batch replaces the placeholder moments outright (gym instead starts
            // from a count of 1e-4, which leaks mean^2 * 1e-4 into the variance).
            self.mean.copy_from_slice(mean);
            self.var.copy_from_slice(var);
            self.count = count;
            return;
        }
        let total = self.count + count;
        for j in 0..self.len() {
            let delta = mean[j] - self.mean[j];
            let m_a = self.var[j] * self.count;
            let m_b = var[j] * count;
            let m2 = m_a + m_b + delta * delta * self.count * count / total;
            self.mean[j] += delta * count / total;
            self.var[j] = m2 / total;
        }
        self.count = total;
    }

    /// Merge one value per column.
    pub fn update_one(&mut self, x: &[f64]) {
        let zeros = [0.0; 64];
        if x.len() <= zeros.len() {
            self.update_moments(x, &zeros[..x.len()], 1.0);
        } else {
            self.update_moments(x, &vec![0.0; x.len()], 1.0);
        }
    }

    /// The frozen f32 normaliser `clamp((x - mean) / sqrt(var + eps), -clip, clip)`.
    pub fn to_normalizer(&self, clip: f32) -> Normalizer {
        Normalizer {
            mean: self.mean.iter().map(|&m| m as f32).collect(),
            inv_std: self
                .var
                .iter()
                .map(|&v| (1.0 / (v + VAR_EPS).sqrt()) as f32)
                .collect(),
            clip,
        }
    }
}

/// Observation normalisation of policy input rows: running statistics and the frozen copy the
/// networks read.
#[derive(Debug, Clone, PartialEq)]
pub struct ObsNormalizer {
    /// When false, `observe` does nothing and the frozen normalisers stay the identity.
    pub enabled: bool,
    /// Clip of the normalised values (`f32::MAX` when disabled).
    pub clip: f32,
    pub shared: RunningMeanStd,
    /// Per task (one-hot order), over that task's own observation width.
    pub tasks: Vec<RunningMeanStd>,
    pub frozen_shared: Normalizer,
    pub frozen_tasks: Vec<Normalizer>,
}

impl ObsNormalizer {
    /// Normalisation with running statistics and clip `clip`, or (`enabled = false`) the
    /// identity: mean 0, scale 1 and no clipping, whatever the observations do.
    pub fn new(enabled: bool, clip: f32) -> Self {
        let dims: Vec<usize> = TaskKind::LEARNED.iter().map(|t| t.obs_dim()).collect();
        let clip = if enabled { clip } else { f32::MAX };
        let identity = |d: usize| Normalizer {
            clip,
            ..Normalizer::identity(d)
        };
        Self {
            enabled,
            clip,
            shared: RunningMeanStd::new(SHARED_OBS),
            tasks: dims.iter().map(|&d| RunningMeanStd::new(d)).collect(),
            frozen_shared: identity(SHARED_OBS),
            frozen_tasks: dims.iter().map(|&d| identity(d)).collect(),
        }
    }

    /// Add a batch of policy input rows (`[rows][INPUT_WIDTH]`) to the running statistics:
    /// every row to the shared part, each row's task observation to its task's.
    pub fn observe(&mut self, rows: &[f32]) {
        use crate::policy::network::INPUT_WIDTH;
        if !self.enabled || rows.is_empty() {
            return;
        }
        let n = rows.len() / INPUT_WIDTH;
        let mut sum = [[0.0f64; SHARED_OBS + MAX_TASK_OBS]; N_TASKS];
        let mut count = [0usize; N_TASKS];
        for r in rows.chunks_exact(INPUT_WIDTH) {
            let k = task_of_row(r);
            count[k] += 1;
            for (s, x) in sum[k].iter_mut().zip(r) {
                *s += *x as f64;
            }
        }
        // Shared part: all rows together.
        let mut mean = [0.0f64; SHARED_OBS];
        for (j, m) in mean.iter_mut().enumerate() {
            *m = (0..N_TASKS).map(|k| sum[k][j]).sum::<f64>() / n as f64;
        }
        let mut var = [0.0f64; SHARED_OBS];
        for r in rows.chunks_exact(INPUT_WIDTH) {
            for (j, v) in var.iter_mut().enumerate() {
                let d = r[j] as f64 - mean[j];
                *v += d * d;
            }
        }
        var.iter_mut().for_each(|v| *v /= n as f64);
        self.shared.update_moments(&mean, &var, n as f64);
        // Task parts.
        for k in 0..N_TASKS {
            if count[k] == 0 {
                continue;
            }
            let d = self.tasks[k].len();
            let c = count[k] as f64;
            let tmean: Vec<f64> = (0..d).map(|j| sum[k][SHARED_OBS + j] / c).collect();
            let mut tvar = vec![0.0f64; d];
            for r in rows.chunks_exact(INPUT_WIDTH) {
                if task_of_row(r) != k {
                    continue;
                }
                for j in 0..d {
                    let e = r[SHARED_OBS + j] as f64 - tmean[j];
                    tvar[j] += e * e;
                }
            }
            tvar.iter_mut().for_each(|v| *v /= c);
            self.tasks[k].update_moments(&tmean, &tvar, c);
        }
    }

    /// Start from a policy file's normalisers (`train --init-policy`): running statistics
    /// whose mean and variance reproduce `shared` and `tasks` (variance `1 / inv_std^2 - eps`),
    /// weighted as `count` samples so the new run's observations move them as they would have
    /// moved the old run's, and frozen at once. Refuses widths that do not fit.
    pub fn seed_from(
        &mut self,
        shared: &Normalizer,
        tasks: &[Normalizer],
        count: f64,
    ) -> Result<(), String> {
        let fit = |r: &mut RunningMeanStd, n: &Normalizer, what: &str| -> Result<(), String> {
            if n.mean.len() != r.len() || n.inv_std.len() != r.len() {
                return Err(format!(
                    "{what} normaliser is {} wide, this build's {}",
                    n.mean.len(),
                    r.len()
                ));
            }
            for j in 0..r.len() {
                let s = n.inv_std[j] as f64;
                if !(s > 0.0 && s.is_finite()) {
                    return Err(format!("{what} normaliser column {j}: inverse std {s}"));
                }
                r.mean[j] = n.mean[j] as f64;
                r.var[j] = (1.0 / (s * s) - VAR_EPS).max(0.0);
            }
            r.count = count.max(1.0);
            Ok(())
        };
        if tasks.len() != self.tasks.len() {
            return Err(format!(
                "{} task normalisers, this build has {}",
                tasks.len(),
                self.tasks.len()
            ));
        }
        fit(&mut self.shared, shared, "the shared")?;
        for (k, (r, n)) in self.tasks.iter_mut().zip(tasks).enumerate() {
            fit(r, n, TaskKind::LEARNED[k].name())?;
        }
        self.freeze();
        Ok(())
    }

    /// Copy the running statistics into the normalisers the networks use.
    pub fn freeze(&mut self) {
        if !self.enabled {
            return;
        }
        self.frozen_shared = self.shared.to_normalizer(self.clip);
        self.frozen_tasks = self
            .tasks
            .iter()
            .map(|t| t.to_normalizer(self.clip))
            .collect();
    }

    /// Normalise one policy input row of task `task` into `out` (`[shared | task obs | zero
    /// padding]`, `SHARED_OBS + MAX_TASK_OBS` wide) with the frozen normalisers; the same
    /// formula, in the same f32 operations, as `policy::network::Normalizer::apply`.
    #[inline]
    pub fn normalize_row(&self, row: &[f32], task: usize, out: &mut [f32]) {
        let apply = |n: &Normalizer, x: &[f32], o: &mut [f32]| {
            for (((o, x), m), s) in o.iter_mut().zip(x).zip(&n.mean).zip(&n.inv_std) {
                *o = ((x - m) * s).clamp(-n.clip, n.clip);
            }
        };
        apply(
            &self.frozen_shared,
            &row[..SHARED_OBS],
            &mut out[..SHARED_OBS],
        );
        let tn = &self.frozen_tasks[task];
        let d = tn.mean.len();
        apply(
            tn,
            &row[SHARED_OBS..SHARED_OBS + d],
            &mut out[SHARED_OBS..SHARED_OBS + d],
        );
        out[SHARED_OBS + d..SHARED_OBS + MAX_TASK_OBS].fill(0.0);
    }
}

/// The task slot of a policy input row: the position of the largest one-hot entry.
#[inline]
pub fn task_of_row(row: &[f32]) -> usize {
    let oh = &row[SHARED_OBS + MAX_TASK_OBS..SHARED_OBS + MAX_TASK_OBS + N_TASKS];
    let mut k = 0;
    for j in 1..N_TASKS {
        if oh[j] > oh[k] {
            k = j;
        }
    }
    k
}

/// Per-task reward scaling by the running standard deviation of the discounted return.
#[derive(Debug, Clone, PartialEq)]
pub struct RewardScaler {
    /// When false, rewards pass through unchanged.
    pub enabled: bool,
    pub gamma: f64,
    /// Discounted return so far of each environment's current episode.
    pub returns: Vec<f64>,
    /// Per task, over the discounted returns of its environments.
    pub stats: Vec<RunningMeanStd>,
    /// One scale per task (true) or the first task's statistics for every task, over all
    /// environments (`norm_per_task = false`; set from the config, not checkpointed).
    pub per_task: bool,
}

impl RewardScaler {
    pub fn new(enabled: bool, gamma: f64, n_envs: usize) -> Self {
        Self {
            enabled,
            gamma,
            returns: vec![0.0; n_envs],
            stats: (0..N_TASKS).map(|_| RunningMeanStd::new(1)).collect(),
            per_task: true,
        }
    }

    /// Scale the reward environment `env` (running task `task`) just received; `done` ends
    /// its episode (terminated or truncated), resetting its discounted return.
    pub fn scale(&mut self, env: usize, task: usize, reward: f32, done: bool) -> f32 {
        if !self.enabled {
            return reward;
        }
        let g = self.returns[env] * self.gamma + reward as f64;
        let group = if self.per_task { task } else { 0 };
        self.stats[group].update_one(&[g]);
        self.returns[env] = if done { 0.0 } else { g };
        (reward as f64 / (self.stats[group].var[0] + VAR_EPS).sqrt()) as f32
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::policy::network::{pack_input, INPUT_WIDTH};

    #[test]
    fn running_moments_match_direct_computation() {
        let data: Vec<f64> = (0..1000)
            .map(|i| ((i * 37) % 101) as f64 * 0.3 - 4.0)
            .collect();
        let mut r = RunningMeanStd::new(1);
        for chunk in data.chunks(77) {
            let m = chunk.iter().sum::<f64>() / chunk.len() as f64;
            let v = chunk.iter().map(|x| (x - m) * (x - m)).sum::<f64>() / chunk.len() as f64;
            r.update_moments(&[m], &[v], chunk.len() as f64);
        }
        let m = data.iter().sum::<f64>() / data.len() as f64;
        let v = data.iter().map(|x| (x - m) * (x - m)).sum::<f64>() / data.len() as f64;
        assert!((r.mean[0] - m).abs() < 1e-9, "{} {}", r.mean[0], m);
        assert!((r.var[0] - v).abs() < 1e-9 * v, "{} {}", r.var[0], v);
    }

    #[test]
    fn observation_statistics_are_per_part() {
        let mut n = ObsNormalizer::new(true, 10.0);
        let mut rows = Vec::new();
        // 600 rows: 200 per task, alternating parity within each task.
        for i in 0..600 {
            let task = i % 3;
            let d = TaskKind::LEARNED[task].obs_dim();
            let mut obs = vec![0.0f32; SHARED_OBS + d];
            obs[0] = i as f32; // shared column: all tasks
            obs[SHARED_OBS] = 100.0 * task as f32 + (i % 2) as f32; // task column
            let mut row = [0.0f32; INPUT_WIDTH];
            pack_input(task, &obs, &mut row);
            rows.extend_from_slice(&row);
        }
        n.observe(&rows);
        n.freeze();
        assert!((n.shared.mean[0] - 299.5).abs() < 1e-9);
        for k in 0..3 {
            assert!((n.tasks[k].mean[0] - (100.0 * k as f64 + 0.5)).abs() < 1e-9);
            assert!((n.tasks[k].var[0] - 0.25).abs() < 1e-9);
        }
        let mut out = [0.0f32; SHARED_OBS + MAX_TASK_OBS];
        n.normalize_row(&rows[INPUT_WIDTH..2 * INPUT_WIDTH], 1, &mut out);
        // Row 1 is task 1 with task value 101 -> (101 - 100.5) / 0.5 = 1.
        assert!((out[SHARED_OBS] - 1.0).abs() < 1e-6, "{}", out[SHARED_OBS]);
        assert!(out[SHARED_OBS + 4..].iter().all(|&v| v == 0.0));
    }

    #[test]
    fn disabled_normalisation_is_the_identity() {
        let mut n = ObsNormalizer::new(false, 10.0);
        let mut row = [0.0f32; INPUT_WIDTH];
        let obs: Vec<f32> = (0..SHARED_OBS + 24)
            .map(|i| 50.0 * i as f32 - 300.0)
            .collect();
        pack_input(0, &obs, &mut row);
        n.observe(&row);
        n.freeze();
        let mut out = [0.0f32; SHARED_OBS + MAX_TASK_OBS];
        n.normalize_row(&row, 0, &mut out);
        assert_eq!(&out[..], &obs[..]);
    }

    #[test]
    fn reward_scale_is_per_task() {
        let mut s = RewardScaler::new(true, 0.9, 2);
        let mut last = [0.0f32; 2];
        for _ in 0..2000 {
            last[0] = s.scale(0, 0, 1000.0, false);
            last[1] = s.scale(1, 2, 0.1, false);
        }
        // Constant rewards r: discounted return tends to r / (1 - gamma), its spread is set by
        // the warm-up; both tasks end on the same scale although the rewards differ by 1e4.
        let ratio = last[0] / last[1];
        assert!((ratio - 1.0).abs() < 1e-3, "{ratio}");
    }

    #[test]
    fn reward_scale_over_all_tasks_keeps_their_ratio() {
        let mut s = RewardScaler::new(true, 0.9, 2);
        s.per_task = false;
        let mut last = [0.0f32; 2];
        for _ in 0..2000 {
            last[0] = s.scale(0, 0, 1000.0, false);
            last[1] = s.scale(1, 2, 0.1, false);
        }
        // One scale for both: the rewards keep the 1e4 between them.
        let ratio = last[0] / last[1];
        assert!((ratio / 1e4 - 1.0).abs() < 1e-3, "{ratio}");
        assert_eq!(s.stats[2].count, 0.0, "task 2's own statistics were used");
    }
}
