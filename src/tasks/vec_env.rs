//! The training environment of PPO: `n_envs` [`TaskEnv`]s over one [`BatchSim`], stepped
//! together, each auto-resetting when its episode ends.
//!
//! Environment `i` runs task `tasks[i % tasks.len()]` for its whole life, so every batch holds
//! the tasks in equal shares. Each environment has its own RNG seeded from (seed, i), so a run
//! is reproducible for a seed whatever the thread count. Policy input rows are built only with
//! [`super::observe`] and [`pack_input`], exactly as evaluation and flight build them. Each
//! environment's actions reach its vehicle through a [`CommandChannel`] (`[training_link]`:
//! per-episode delay and lost setpoints; a perfect link where the config says so).

use super::channel::CommandChannel;
use super::config::TasksConfig;
use super::episode::{initial_body, Crash, Protocol, TaskEnv};
use super::randomisation::VehicleDraw;
use super::{derive_seed, pack_input, TaskKind, INPUT_WIDTH, MAX_OBS_LEN, N_TASKS};
use crate::physics::batch::BatchSim;
use crate::physics::{substeps_per, ActionMap, QuadState, QuadrotorFile, VehicleParams};
use std::sync::Arc;

/// An episode that ended during a step (for logging).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FinishedEpisode {
    pub env: usize,
    pub task: TaskKind,
    /// Undiscounted return.
    pub ret: f64,
    /// Control steps.
    pub length: u32,
    /// Ended by a crash (not by the clock or a completed evaluation lap).
    pub crashed: bool,
    /// Which crash, when `crashed`.
    pub crash: Option<Crash>,
}

/// What one [`VecEnv::step`] produced; allocate once with [`StepOut::new`] and reuse.
#[derive(Debug, Clone, PartialEq)]
pub struct StepOut {
    pub rewards: Vec<f32>,
    pub terminated: Vec<bool>,
    pub truncated: Vec<bool>,
    /// `n_envs` rows of [`INPUT_WIDTH`]: the observation row of the state the step reached,
    /// before the auto-reset. Valid where `terminated || truncated` (zeros elsewhere); PPO
    /// bootstraps truncated episodes from it.
    pub final_rows: Vec<f32>,
    /// Episodes that ended in this step.
    pub finished: Vec<FinishedEpisode>,
}

impl StepOut {
    pub fn new(n_envs: usize) -> Self {
        Self {
            rewards: vec![0.0; n_envs],
            terminated: vec![false; n_envs],
            truncated: vec![false; n_envs],
            final_rows: vec![0.0; n_envs * INPUT_WIDTH],
            finished: Vec::with_capacity(n_envs),
        }
    }

    /// The finished episodes of one task.
    pub fn finished_of(&self, task: TaskKind) -> impl Iterator<Item = &FinishedEpisode> {
        self.finished.iter().filter(move |e| e.task == task)
    }
}

/// Build the policy input row of `state` in `env`.
fn write_row(env: &TaskEnv, state: &QuadState, row: &mut [f32]) {
    let mut obs = [0.0f32; MAX_OBS_LEN];
    env.observe(state, &mut obs);
    let row: &mut [f32; INPUT_WIDTH] = row.try_into().expect("row width is INPUT_WIDTH");
    pack_input(env.kind().index(), &obs[..super::obs_len(env.kind())], row);
}

/// Many environments stepped as one batch.
#[derive(Debug)]
pub struct VecEnv {
    envs: Vec<TaskEnv>,
    states: Vec<QuadState>,
    sim: BatchSim,
    map: ActionMap,
    substeps: usize,
    dt: f64,
    threads: usize,
    total_samples: u64,
    /// One environment per task, for curriculum queries.
    task_probe: [Option<usize>; N_TASKS],
    pending_reset: Vec<bool>,
    channels: Vec<CommandChannel>,
    /// Each environment's vehicle draws (`[randomisation]`).
    draws: Vec<VehicleDraw>,
    /// Each environment's factor on the commanded newtons (`[randomisation]
    /// thrust_calibrated`; 1 otherwise).
    thrust_gain: Vec<f64>,
    randomisation: super::randomisation::RandomisationConfig,
    /// The configured vehicle the draws vary.
    base: VehicleParams,
}

/// Seed stream of the channels, apart from the environments' own.
const CHANNEL_SEED: u64 = 0x11A4_C0DE_5EED_0001;
/// Seed stream of the vehicle draws.
const DRAW_SEED: u64 = 0x11A4_C0DE_5EED_0002;

impl VecEnv {
    /// `n_envs` environments; env `i` runs `tasks[i % tasks.len()]`; `threads` workers for the
    /// simulator and the task logic (0 = all cores). `tasks` must not be empty.
    pub fn new(
        tasks_cfg: &TasksConfig,
        vehicle: &QuadrotorFile,
        tasks: &[TaskKind],
        n_envs: usize,
        seed: u64,
        threads: usize,
    ) -> Self {
        assert!(!tasks.is_empty(), "VecEnv needs at least one task");
        let cfg = Arc::new(tasks_cfg.clone());
        let params = vehicle.params();
        let dt = vehicle.control_dt();
        let threads = if threads == 0 {
            std::thread::available_parallelism().map_or(1, |n| n.get())
        } else {
            threads
        };
        let mut envs: Vec<TaskEnv> = (0..n_envs)
            .map(|i| {
                TaskEnv::new(
                    cfg.clone(),
                    tasks[i % tasks.len()],
                    vehicle,
                    derive_seed(seed, i as u64),
                    Protocol::Training,
                )
            })
            .collect();
        let mut sim = BatchSim::new(params.clone(), n_envs, threads);
        let mut states = Vec::with_capacity(n_envs);
        let mut channels = Vec::with_capacity(n_envs);
        let mut draws = Vec::with_capacity(n_envs);
        let mut thrust_gain = Vec::with_capacity(n_envs);
        for (i, env) in envs.iter_mut().enumerate() {
            let mut draw = VehicleDraw::new(
                &cfg.file.randomisation,
                env.kind(),
                derive_seed(seed ^ DRAW_SEED, i as u64),
            );
            let variation = draw.draw();
            thrust_gain.push(cfg.file.randomisation.thrust_gain(&variation));
            let vehicle = variation.apply(&params);
            sim.set_vehicle(i, &vehicle)
                .expect("a variation keeps the batch's switches");
            draws.push(draw);
            let s0 = env.reset();
            sim.set(i, &initial_body(&s0, &vehicle));
            states.push(sim.quad_state(i, 0.0));
            let mut ch = CommandChannel::new(
                &cfg.file.training_link,
                env.kind(),
                derive_seed(seed ^ CHANNEL_SEED, i as u64),
            );
            ch.reset(env.a_prev());
            channels.push(ch);
        }
        let mut task_probe = [None; N_TASKS];
        for (i, env) in envs.iter().enumerate() {
            task_probe[env.kind().index()].get_or_insert(i);
        }
        Self {
            envs,
            states,
            sim,
            map: vehicle.action_map(),
            substeps: substeps_per(dt, params.substep),
            dt,
            threads,
            total_samples: 0,
            task_probe,
            pending_reset: vec![false; n_envs],
            channels,
            draws,
            thrust_gain,
            randomisation: cfg.file.randomisation.clone(),
            base: params,
        }
    }

    pub fn n_envs(&self) -> usize {
        self.envs.len()
    }

    pub fn task_of(&self, i: usize) -> TaskKind {
        self.envs[i].kind()
    }

    /// Control period, s.
    pub fn dt(&self) -> f64 {
        self.dt
    }

    /// The state environment `i` is in now.
    pub fn state(&self, i: usize) -> &QuadState {
        &self.states[i]
    }

    /// The setpoint channel of environment `i` (this episode's delay and loss).
    pub fn channel(&self, i: usize) -> &CommandChannel {
        &self.channels[i]
    }

    /// The vehicle environment `i` flies this episode (the configured one, or its
    /// `[randomisation]` draw).
    pub fn vehicle(&self, i: usize) -> &VehicleParams {
        self.sim.vehicle(i)
    }

    /// Environment `i` (its task context, a_prev, episode counters).
    pub fn env(&self, i: usize) -> &TaskEnv {
        &self.envs[i]
    }

    /// Total training samples so far (all tasks, all environments). Each task's curriculum
    /// advances on that task's own share of them (the environments of a task step together,
    /// so its share is `samples * envs_of_task / n_envs`): the paper defines the curricula per
    /// 100,000 samples of single-task runs, and a task trained alongside two others should not
    /// see its difficulty grow three times as fast.
    pub fn set_total_samples(&mut self, samples: u64) {
        self.total_samples = samples;
        let n = self.envs.len() as u64;
        let mut per_task = [0u64; N_TASKS];
        for e in &self.envs {
            per_task[e.kind().index()] += 1;
        }
        for e in &mut self.envs {
            let share = (samples as u128 * per_task[e.kind().index()] as u128 / n as u128) as u64;
            e.set_total_samples(share);
        }
    }

    /// This run's own samples so far (not an `--init-policy` file's): how far the
    /// `[randomisation]` ranges and the `[training_link]` degradation have widened
    /// (`widen_over`).
    pub fn set_run_samples(&mut self, run_samples: u64) {
        for d in &mut self.draws {
            d.set_run_samples(run_samples);
        }
        for ch in &mut self.channels {
            ch.set_run_samples(run_samples);
        }
    }

    /// The curriculum level of `task` now: stabilize's initial-speed limit and track's
    /// reference-speed limit per horizontal axis, m/s; racing (no curriculum) 0; NaN when no
    /// environment runs `task`.
    pub fn curriculum_level(&self, task: TaskKind) -> f64 {
        match self.task_probe[task.index()] {
            Some(i) => self.envs[i].speed_limits().xy,
            None => f64::NAN,
        }
    }

    /// Start a fresh episode in every environment (drawn at the current curriculum level).
    pub fn reset_all(&mut self) {
        for i in 0..self.envs.len() {
            self.reset_one(i);
        }
    }

    /// Write the policy input row of every environment's current state into `rows`
    /// (`n_envs * INPUT_WIDTH`).
    pub fn observe(&self, rows: &mut [f32]) {
        assert_eq!(rows.len(), self.envs.len() * INPUT_WIDTH, "rows length");
        for ((env, s), row) in self
            .envs
            .iter()
            .zip(&self.states)
            .zip(rows.chunks_exact_mut(INPUT_WIDTH))
        {
            write_row(env, s, row);
        }
    }

    /// Apply one action per environment for one control step, account rewards and ends, and
    /// reset the environments whose episode ended.
    pub fn step(&mut self, actions: &[[f32; 4]], out: &mut StepOut) {
        let n = self.envs.len();
        assert_eq!(actions.len(), n, "one action per environment");
        assert_eq!(out.rewards.len(), n, "StepOut sized for this VecEnv");
        for (i, a) in actions.iter().enumerate() {
            let flown = self.channels[i].transmit(a);
            let mut cmd = self.map.command(&flown);
            let gain = self.thrust_gain[i];
            if gain != 1.0 {
                cmd.thrust = (cmd.thrust * gain).min(self.map.thrust_max);
            }
            self.sim.set_command(i, &cmd);
        }
        self.sim.advance(self.substeps);
        out.finished.clear();

        let sim = &self.sim;
        let dt = self.dt;
        let per = n.div_ceil(self.threads.max(1)).max(1);
        let work = |base: usize,
                    envs: &mut [TaskEnv],
                    states: &mut [QuadState],
                    acts: &[[f32; 4]],
                    rewards: &mut [f32],
                    term: &mut [bool],
                    trunc: &mut [bool],
                    rows: &mut [f32],
                    pending: &mut [bool]| {
            for j in 0..envs.len() {
                let i = base + j;
                let t = (envs[j].steps() + 1) as f64 * dt;
                let next = sim.quad_state(i, t);
                let info = envs[j].step(&states[j], &next, &acts[j]);
                rewards[j] = info.reward as f32;
                term[j] = info.terminated;
                trunc[j] = info.truncated;
                states[j] = next;
                let row = &mut rows[j * INPUT_WIDTH..(j + 1) * INPUT_WIDTH];
                if info.done() {
                    write_row(&envs[j], &next, row);
                } else {
                    row.fill(0.0);
                }
                pending[j] = info.done();
            }
        };
        if self.threads <= 1 || n <= per {
            work(
                0,
                &mut self.envs,
                &mut self.states,
                actions,
                &mut out.rewards,
                &mut out.terminated,
                &mut out.truncated,
                &mut out.final_rows,
                &mut self.pending_reset,
            );
        } else {
            std::thread::scope(|s| {
                let chunks = self
                    .envs
                    .chunks_mut(per)
                    .zip(self.states.chunks_mut(per))
                    .zip(actions.chunks(per))
                    .zip(out.rewards.chunks_mut(per))
                    .zip(out.terminated.chunks_mut(per))
                    .zip(out.truncated.chunks_mut(per))
                    .zip(out.final_rows.chunks_mut(per * INPUT_WIDTH))
                    .zip(self.pending_reset.chunks_mut(per));
                for (c, (((((((envs, states), acts), rw), te), tr), rows), pend)) in
                    chunks.enumerate()
                {
                    let work = &work;
                    s.spawn(move || work(c * per, envs, states, acts, rw, te, tr, rows, pend));
                }
            });
        }

        // Resets write into the simulator, so they run after the parallel section.
        for i in 0..n {
            if !self.pending_reset[i] {
                continue;
            }
            let env = &self.envs[i];
            out.finished.push(FinishedEpisode {
                env: i,
                task: env.kind(),
                ret: env.episode_return(),
                length: env.steps(),
                // In training only a crash terminates.
                crashed: out.terminated[i],
                crash: env.last_crash(),
            });
            self.reset_one(i);
        }
    }

    /// A fresh episode in environment `i`, written into the simulator.
    fn reset_one(&mut self, i: usize) {
        let variation = self.draws[i].draw();
        self.thrust_gain[i] = self.randomisation.thrust_gain(&variation);
        let vehicle = variation.apply(&self.base);
        self.sim
            .set_vehicle(i, &vehicle)
            .expect("a variation keeps the batch's switches");
        let s0 = self.envs[i].reset();
        self.sim.set(i, &initial_body(&s0, &vehicle));
        self.states[i] = self.sim.quad_state(i, 0.0);
        self.channels[i].reset(self.envs[i].a_prev());
        self.pending_reset[i] = false;
    }
}
