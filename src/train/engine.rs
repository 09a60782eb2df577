//! The CPU training engine: batched forward passes for the rollout, and the loss gradient of
//! a PPO minibatch, spread over a fixed number of threads.
//!
//! How the work is cut: the rows of a batch are sorted by task (a stable counting sort) and
//! the sorted list is cut into a fixed number of contiguous groups ([`Learner::groups`]). Any
//! free thread takes the next group and walks it in chunks of [`CHUNK_ROWS`] rows through the
//! whole network — gather and normalise, forward, per-sample loss, backward — accumulating
//! the group's gradient in the group's own vector. Chunks keep the activations in cache and
//! make every buffer a fixed size, allocated once; splitting the batch (rather than each
//! matrix product) spreads the elementwise passes over the cores too, and more groups than
//! threads keep both cores busy when other processes take turns on one of them.
//!
//! Determinism: what a group computes depends only on its rows, and the group gradients are
//! summed in group order, so results are bit-identical for a seed whichever thread ran which
//! group — and, since the group count is `max(8, threads rounded up to a power of two)`, the
//! same for every thread count up to 8.

use super::adam::{clip_global_norm, Adam};
use super::checkpoint::Checkpoint;
use super::gaussian;
use super::init::Rng;
use super::loss::{sample_loss, LossCoefs, LossSums, Sample};
use super::net::{ActorCritic, Arch, Heads, Segments, Workspace, OBS_WIDTH};
use super::normalize::{task_of_row, ObsNormalizer, RewardScaler};
use super::ppo_config::PpoConfig;
use crate::policy::network::{ActorNetwork, ACTION_DIM, INPUT_WIDTH, N_TASKS};
use std::sync::Mutex;

/// Rows a thread pushes through the network at once.
pub const CHUNK_ROWS: usize = 512;

/// One PPO training batch as parallel arrays over samples (a rollout buffer's storage).
#[derive(Debug, Clone, Copy)]
pub struct Batch<'a> {
    /// Raw policy input rows, `[n][INPUT_WIDTH]` (normalised inside the engine).
    pub obs: &'a [f32],
    /// Actions as sampled, `[n][ACTION_DIM]`.
    pub actions: &'a [f32],
    /// Log-probabilities of the actions under the rollout policy.
    pub logprobs: &'a [f32],
    /// GAE advantages (normalised per task and minibatch via [`LossCoefs::adv_norm`]).
    pub advantages: &'a [f32],
    /// Value targets (advantage + value).
    pub returns: &'a [f32],
    /// Values predicted during the rollout (for value clipping).
    pub values: &'a [f32],
}

impl Batch<'_> {
    pub fn len(&self) -> usize {
        self.logprobs.len()
    }
    pub fn is_empty(&self) -> bool {
        self.logprobs.is_empty()
    }
}

/// Per-thread scratch: a workspace and the current chunk's task slots.
#[derive(Debug)]
struct Scratch {
    ws: Workspace,
    tasks: Vec<u8>,
}

/// Per-group results: its gradient sum, loss sums and (for inference) outputs.
#[derive(Debug, Default)]
struct Group {
    grad: Vec<f32>,
    sums: LossSums,
    means: Vec<f32>,
    values: Vec<f32>,
}

/// The networks, their optimiser and normalisers, and the threads that run them.
pub struct Learner {
    pub net: ActorCritic,
    pub adam: Adam,
    pub obs_norm: ObsNormalizer,
    /// Mean loss gradient of the last [`Learner::loss_and_grad`] with `backward`, laid out like
    /// `net.params`.
    pub grad: Vec<f32>,
    threads: usize,
    pool: Option<rayon::ThreadPool>,
    scratch: Vec<Mutex<Scratch>>,
    groups: Vec<Group>,
    /// Row order (sorted by task) of the current batch.
    order: Vec<u32>,
    /// Means of the last `sample_actions` (kept to avoid allocating per step).
    means: Vec<f32>,
    /// While true, [`Learner::apply_gradient`] moves only the critics (`train --init-policy`'s
    /// critic warm-up): the policy's gradient is zeroed before the clip and Adam.
    pub actor_frozen: bool,
}

impl std::fmt::Debug for Learner {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Learner")
            .field("arch", &self.net.arch)
            .field("params", &self.net.params.len())
            .field("threads", &self.threads)
            .field("adam_step", &self.adam.step)
            .finish()
    }
}

impl Learner {
    /// A freshly initialised learner for `arch` with the seed, thread count, log-std,
    /// normalisation and Adam settings of `cfg`.
    pub fn new(arch: Arch, cfg: &PpoConfig) -> crate::Result<Self> {
        let net = ActorCritic::new(arch, cfg.init_log_std as f32, cfg.seed);
        let adam = Adam::new(net.params.len(), 0.9, 0.999, cfg.adam_eps as f32);
        let obs_norm = ObsNormalizer::new(cfg.norm_obs, cfg.obs_clip as f32);
        Self::from_parts(net, adam, obs_norm, cfg.threads)
    }

    /// A learner around existing state (a checkpoint), running on `threads` threads.
    pub fn from_parts(
        net: ActorCritic,
        adam: Adam,
        obs_norm: ObsNormalizer,
        threads: usize,
    ) -> crate::Result<Self> {
        anyhow::ensure!(
            (1..=256).contains(&threads),
            "engine threads must be 1 ..= 256, got {threads}"
        );
        anyhow::ensure!(
            adam.m.len() == net.params.len() && adam.v.len() == net.params.len(),
            "optimiser state has {} values for {} parameters",
            adam.m.len(),
            net.params.len()
        );
        let pool = if threads > 1 {
            Some(
                rayon::ThreadPoolBuilder::new()
                    .num_threads(threads)
                    .thread_name(|i| format!("train-{i}"))
                    .build()?,
            )
        } else {
            None
        };
        let scratch = (0..threads)
            .map(|_| {
                Mutex::new(Scratch {
                    ws: net.workspace(CHUNK_ROWS, true),
                    tasks: vec![0; CHUNK_ROWS],
                })
            })
            .collect();
        let groups = (0..8.max(threads.next_power_of_two()))
            .map(|_| Group {
                grad: vec![0.0; net.params.len()],
                ..Group::default()
            })
            .collect();
        Ok(Self {
            grad: vec![0.0; net.params.len()],
            net,
            adam,
            obs_norm,
            threads,
            pool,
            scratch,
            groups,
            order: Vec::new(),
            means: Vec::new(),
            actor_frozen: false,
        })
    }

    pub fn threads(&self) -> usize {
        self.threads
    }

    /// Number of gradient groups a batch is cut into (fixes the summation order).
    pub fn groups(&self) -> usize {
        self.groups.len()
    }

    /// A snapshot of the learner's state plus the loop's parts, for [`Checkpoint::save`].
    pub fn checkpoint(
        &self,
        reward_scaler: Option<&RewardScaler>,
        rng: Option<&Rng>,
        extra: serde_json::Value,
    ) -> Checkpoint {
        Checkpoint {
            net: self.net.clone(),
            adam: self.adam.clone(),
            obs_norm: self.obs_norm.clone(),
            reward_scaler: reward_scaler.cloned(),
            rng: rng.map(Rng::state),
            extra,
        }
    }

    /// A learner that continues from a checkpoint on `threads` threads (bit for bit when both
    /// thread counts are at most 8, or equal; see the module comment).
    pub fn from_checkpoint(c: &Checkpoint, threads: usize) -> crate::Result<Self> {
        Self::from_parts(c.net.clone(), c.adam.clone(), c.obs_norm.clone(), threads)
    }

    /// The deployable actor: current weights and the frozen observation normalisers.
    pub fn to_actor_network(&self) -> ActorNetwork {
        self.net.to_actor_network(&self.obs_norm)
    }

    /// Action means (deterministic actions) and values of policy input rows (`[n][INPUT_WIDTH]`
    /// in any task order) into `means` (`[n][ACTION_DIM]`) and `values` (`[n]`).
    pub fn evaluate(&mut self, rows: &[f32], means: &mut [f32], values: &mut [f32]) {
        self.forward_rows(rows, Heads::BOTH, means, values);
    }

    /// One rollout step of the policy over `rows` (`[n][INPUT_WIDTH]`): each row's value, an
    /// action drawn from the Gaussian around its mean (standard-normal noise from `rng`, row
    /// after row), and that action's log-probability. Actions come out unclamped.
    pub fn sample_actions(
        &mut self,
        rows: &[f32],
        rng: &mut Rng,
        actions: &mut [f32],
        logprobs: &mut [f32],
        values: &mut [f32],
    ) {
        let n = rows.len() / INPUT_WIDTH;
        assert_eq!(actions.len(), n * ACTION_DIM, "actions: one per row");
        assert_eq!(logprobs.len(), n, "logprobs: one per row");
        let mut means = std::mem::take(&mut self.means);
        means.resize(n * ACTION_DIM, 0.0);
        self.forward_rows(rows, Heads::BOTH, &mut means, values);
        for i in 0..n {
            let k = task_of_row(&rows[i * INPUT_WIDTH..(i + 1) * INPUT_WIDTH]);
            let mut noise = [0.0f32; ACTION_DIM];
            noise.iter_mut().for_each(|z| *z = rng.normal() as f32);
            let m = &means[i * ACTION_DIM..(i + 1) * ACTION_DIM];
            let a = &mut actions[i * ACTION_DIM..(i + 1) * ACTION_DIM];
            gaussian::sample(m, self.net.log_std(k), &noise, a);
            logprobs[i] = gaussian::log_prob(a, m, self.net.log_std(k)) as f32;
        }
        self.means = means;
    }

    /// Deterministic actions (the means) only.
    pub fn act_deterministic(&mut self, rows: &[f32], means: &mut [f32]) {
        self.forward_rows(rows, Heads::ACTOR, means, &mut []);
    }

    /// Values only (e.g. of the final observations of truncated episodes).
    pub fn values(&mut self, rows: &[f32], values: &mut [f32]) {
        self.forward_rows(rows, Heads::CRITIC, &mut [], values);
    }

    fn forward_rows(&mut self, rows: &[f32], heads: Heads, means: &mut [f32], values: &mut [f32]) {
        let n = rows.len() / INPUT_WIDTH;
        assert_eq!(rows.len(), n * INPUT_WIDTH, "rows must be INPUT_WIDTH wide");
        if heads.actor {
            assert_eq!(means.len(), n * ACTION_DIM, "means: one action per row");
        }
        if heads.critic {
            assert_eq!(values.len(), n, "values: one per row");
        }
        sort_by_task(rows, None, &mut self.order);
        let (net, norm, order) = (&self.net, &self.obs_norm, &self.order);
        let n_groups = self.groups.len();
        run_groups(&self.pool, &self.scratch, &mut self.groups, |g, grp, sc| {
            let share = share(order.len(), n_groups, g);
            grp.means.resize(share.len() * ACTION_DIM, 0.0);
            grp.values.resize(share.len(), 0.0);
            let mut done = 0;
            for chunk in order[share].chunks(CHUNK_ROWS) {
                let seg = gather(sc, norm, rows, chunk);
                let m = chunk.len();
                net.forward(&mut sc.ws, m, &seg, heads);
                if heads.actor {
                    grp.means[done * ACTION_DIM..(done + m) * ACTION_DIM]
                        .copy_from_slice(sc.ws.mean(0, m));
                }
                if heads.critic {
                    grp.values[done..done + m].copy_from_slice(sc.ws.value(0, m));
                }
                done += m;
            }
        });
        for (g, grp) in self.groups.iter().enumerate() {
            let s = share(self.order.len(), n_groups, g);
            for (j, &i) in self.order[s].iter().enumerate() {
                let i = i as usize;
                if heads.actor {
                    means[i * ACTION_DIM..(i + 1) * ACTION_DIM]
                        .copy_from_slice(&grp.means[j * ACTION_DIM..(j + 1) * ACTION_DIM]);
                }
                if heads.critic {
                    values[i] = grp.values[j];
                }
            }
        }
    }

    /// The PPO loss over the samples `indices` of `batch` (any order), and with `backward` its
    /// gradient (mean over the samples) into [`Learner::grad`]. Returns the loss terms summed
    /// over the samples.
    pub fn loss_and_grad(
        &mut self,
        batch: &Batch<'_>,
        indices: &[u32],
        coefs: &LossCoefs,
        backward: bool,
    ) -> LossSums {
        let n = indices.len();
        if n == 0 {
            self.grad.fill(0.0);
            return LossSums::default();
        }
        sort_by_task(batch.obs, Some(indices), &mut self.order);
        let inv_n = 1.0 / n as f64;
        let (net, norm, order) = (&self.net, &self.obs_norm, &self.order);
        let n_groups = self.groups.len();
        run_groups(&self.pool, &self.scratch, &mut self.groups, |g, grp, sc| {
            grp.sums = LossSums::default();
            if backward {
                grp.grad.fill(0.0);
            }
            let mut d_log_std = [[0.0f64; ACTION_DIM]; N_TASKS];
            for chunk in order[share(order.len(), n_groups, g)].chunks(CHUNK_ROWS) {
                let seg = gather(sc, norm, batch.obs, chunk);
                let m = chunk.len();
                net.forward(&mut sc.ws, m, &seg, Heads::BOTH);
                let (mean, d_mean, value, d_value) = sc.ws.heads_mut(m);
                for (r, &i) in chunk.iter().enumerate() {
                    let i = i as usize;
                    let k = sc.tasks[r] as usize;
                    let a = ACTION_DIM;
                    let s = Sample {
                        mean: &mean[r * a..(r + 1) * a],
                        log_std: net.log_std(k),
                        action: &batch.actions[i * a..(i + 1) * a],
                        old_logprob: batch.logprobs[i],
                        advantage: coefs.normalized_advantage(k, batch.advantages[i]),
                        ret: batch.returns[i],
                        old_value: batch.values[i],
                        value: value[r],
                    };
                    let (terms, grad) = sample_loss(&s, coefs);
                    grp.sums.add(&terms);
                    if backward {
                        for j in 0..a {
                            d_mean[r * a + j] = (grad.d_mean[j] * inv_n) as f32;
                            d_log_std[k][j] += grad.d_log_std[j];
                        }
                        d_value[r] = (grad.d_value * inv_n) as f32;
                    }
                }
                if backward {
                    net.backward(&mut sc.ws, m, &seg, &mut grp.grad);
                }
            }
            if backward {
                let o = net.layout.log_std;
                let dst = &mut grp.grad[o..o + N_TASKS * ACTION_DIM];
                for (g, d) in dst.iter_mut().zip(d_log_std.iter().flatten()) {
                    *g = (d * inv_n) as f32;
                }
            }
        });
        let mut sums = LossSums::default();
        for grp in &self.groups {
            sums.merge(&grp.sums);
        }
        if backward {
            self.grad.copy_from_slice(&self.groups[0].grad);
            for grp in &self.groups[1..] {
                super::activation::add_assign(&mut self.grad, &grp.grad);
            }
        }
        sums
    }

    /// Raise every task's log-std to at least `min[task]` (`PpoConfig::log_std_min`).
    pub fn floor_log_std(&mut self, min: &[f32; N_TASKS]) {
        let o = self.net.layout.log_std;
        let log_std = &mut self.net.params[o..o + N_TASKS * ACTION_DIM];
        for (k, task) in log_std.chunks_exact_mut(ACTION_DIM).enumerate() {
            for s in task {
                *s = s.max(min[k]);
            }
        }
    }

    /// The log-std of every task, in one-hot order.
    pub fn log_std(&self) -> [[f32; ACTION_DIM]; N_TASKS] {
        std::array::from_fn(|k| {
            let mut out = [0.0; ACTION_DIM];
            out.copy_from_slice(self.net.log_std(k));
            out
        })
    }

    /// Clip [`Learner::grad`] to global norm `max_grad_norm` and take one Adam step, the
    /// policy's parameters (actor, log-std) at `lr.policy`, the critics' at `lr.critic`.
    /// Returns the gradient norm before clipping; a non-finite norm skips the step (the
    /// parameters stay as they were) so one bad batch cannot destroy the run.
    pub fn apply_gradient(&mut self, lr: Rates, max_grad_norm: f32) -> f64 {
        let actor = self.net.actor_ranges();
        if self.actor_frozen {
            for r in actor.clone() {
                self.grad[r].fill(0.0);
            }
        }
        let norm = clip_global_norm(&mut self.grad, max_grad_norm);
        if norm.is_finite() {
            let [head, log_std] = actor;
            let (policy, critic) = (lr.policy as f32, lr.critic as f32);
            let critics = head.end..log_std.start;
            let parts = [(head, policy), (critics, critic), (log_std, policy)];
            self.adam
                .update_parts(&mut self.net.params, &self.grad, &parts);
        }
        norm
    }
}

/// The learning rates of one update: the policy's (actor and log-std) and the critics'.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Rates {
    pub policy: f64,
    pub critic: f64,
}

impl From<f64> for Rates {
    /// One rate for everything.
    fn from(lr: f64) -> Self {
        Rates {
            policy: lr,
            critic: lr,
        }
    }
}

/// Contiguous share `t` of `n` items cut into `parts` parts.
fn share(n: usize, parts: usize, t: usize) -> std::ops::Range<usize> {
    (n * t / parts)..(n * (t + 1) / parts)
}

/// Run `f(group index, group, scratch of the running thread)` for every group: on the pool's
/// threads, each taking the next group when free, or in order without a pool.
fn run_groups<F>(
    pool: &Option<rayon::ThreadPool>,
    scratch: &[Mutex<Scratch>],
    groups: &mut [Group],
    f: F,
) where
    F: Fn(usize, &mut Group, &mut Scratch) + Sync,
{
    // A panic inside `f` (a bug) poisons nothing worth refusing: the scratch is overwritten
    // before every use.
    let lock = |t: usize| scratch[t].lock().unwrap_or_else(|e| e.into_inner());
    match pool {
        None => {
            let mut sc = lock(0);
            for (g, grp) in groups.iter_mut().enumerate() {
                f(g, grp, &mut sc);
            }
        }
        Some(pool) => pool.scope(|s| {
            let (f, lock) = (&f, &lock);
            for (g, grp) in groups.iter_mut().enumerate() {
                s.spawn(move |_| {
                    // Each pool thread has its own scratch, so the lock is never contended.
                    let t = rayon::current_thread_index().unwrap_or(0);
                    f(g, grp, &mut lock(t))
                });
            }
        }),
    }
}

/// Stable counting sort of rows (all of `rows`, or the given `indices` into it) by task.
fn sort_by_task(rows: &[f32], indices: Option<&[u32]>, order: &mut Vec<u32>) {
    let n = indices.map_or(rows.len() / INPUT_WIDTH, |i| i.len());
    let index = |j: usize| indices.map_or(j as u32, |i| i[j]);
    let task =
        |i: u32| task_of_row(&rows[i as usize * INPUT_WIDTH..(i as usize + 1) * INPUT_WIDTH]);
    let mut start = [0usize; N_TASKS + 1];
    for j in 0..n {
        start[task(index(j)) + 1] += 1;
    }
    for k in 0..N_TASKS {
        start[k + 1] += start[k];
    }
    order.clear();
    order.resize(n, 0);
    for j in 0..n {
        let i = index(j);
        let k = task(i);
        order[start[k]] = i;
        start[k] += 1;
    }
}

/// Normalise the rows `chunk` (sorted by task) into the worker's workspace; returns the task
/// segments of the chunk.
fn gather(sc: &mut Scratch, norm: &ObsNormalizer, rows: &[f32], chunk: &[u32]) -> Segments {
    let mut counts = [0usize; N_TASKS];
    for (r, &i) in chunk.iter().enumerate() {
        let row = &rows[i as usize * INPUT_WIDTH..(i as usize + 1) * INPUT_WIDTH];
        let k = task_of_row(row);
        norm.normalize_row(row, k, &mut sc.ws.x[r * OBS_WIDTH..(r + 1) * OBS_WIDTH]);
        sc.tasks[r] = k as u8;
        counts[k] += 1;
    }
    let mut seg: Segments = Default::default();
    let mut s = 0;
    for k in 0..N_TASKS {
        seg[k] = s..s + counts[k];
        s += counts[k];
    }
    seg
}
