//! The training loop of `quadpilot train`, top to bottom: rollout on the vectorised
//! environment, GAE, PPO update, diagnostics, checkpoint, and at the end the ONNX export.
//!
//! Output folder (`--out runs/NAME`): `train.jsonl` (one line per update with CleanRL's
//! diagnostics), `checkpoint.bin` (every `checkpoint_interval` updates and at exit),
//! `policy.onnx` (the deployable actor) and `command.txt` (the exact command line).

use super::checkpoint::Checkpoint;
use super::engine::{Learner, Rates};
use super::init::Rng;
use super::net::Arch;
use super::normalize::RewardScaler;
use super::ppo::{ppo_update, Diagnostics, RolloutBuffer};
use super::ppo_config::PpoConfig;
use crate::physics::QuadrotorFile;
use crate::policy::network::{ACTION_DIM, INPUT_WIDTH};
use crate::policy::{export, PolicyMetadata, Provenance};
use crate::tasks::config::TasksConfig;
use crate::tasks::episode::Crash;
use crate::tasks::vec_env::{FinishedEpisode, StepOut, VecEnv};
use crate::tasks::{TaskKind, N_TASKS};
use anyhow::{bail, Context};
use serde_json::json;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Command-line arguments of `quadpilot train`.
#[derive(Debug, Clone, clap::Args)]
pub struct Args {
    /// Tasks to train, comma separated (racing, stabilize, track).
    #[arg(long, value_delimiter = ',', default_value = "racing,stabilize,track")]
    pub tasks: Vec<TaskKind>,
    /// Architecture: mtrl (the paper's), actor, separate or single.
    #[arg(long, default_value = "mtrl")]
    pub arch: Arch,
    /// Samples to collect, e.g. 40M, 500k or 1000000.
    #[arg(long, default_value = "40M", value_parser = parse_samples)]
    pub samples: u64,
    /// Seed (overrides `seed` in train.toml).
    #[arg(long)]
    pub seed: Option<u64>,
    /// Output folder.
    #[arg(long)]
    pub out: PathBuf,
    /// PPO hyperparameters (default: train.toml of the config directory).
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// Folder with quadrotor.toml and tasks.toml (on the command line: the global
    /// `--config-dir`).
    #[arg(skip)]
    pub config_dir: Option<PathBuf>,
    /// Continue from `OUT/checkpoint.bin` (parameters, optimiser, normalisers and generator
    /// are restored bit for bit; the environments restart from fresh episodes).
    #[arg(long)]
    pub resume: bool,
    /// No progress line (the JSONL log is still written).
    #[arg(long)]
    pub quiet: bool,
    /// Also write the actor as `OUT/policy-at-<samples>.onnx` each time the run passes a
    /// multiple of this many samples (e.g. 20M, for the paper's 20M/40M comparison).
    #[arg(long, value_parser = parse_samples, value_name = "SAMPLES")]
    pub snapshot_every: Option<u64>,
    /// Threads of the training engine (overrides train.toml `threads`; the same seed gives the
    /// same run at any count up to 8). 1 ..= 256.
    #[arg(long, value_parser = clap::value_parser!(u64).range(1..=256))]
    pub threads: Option<u64>,
    /// Start from this policy file's actor and observation normalisers (a quadpilot ONNX file
    /// of the same architecture, checked as `fly` checks it) instead of a fresh
    /// initialisation: fine-tuning, e.g. for another vehicle or with randomisation. Critics
    /// and log-std start fresh (train.toml `init_log_std`); see --critic-warmup.
    #[arg(long, value_name = "FILE", conflicts_with = "resume")]
    pub init_policy: Option<PathBuf>,
    /// With --init-policy: for the first this many samples only the critics learn (the
    /// policy's gradient is zeroed), so the first policy updates follow a critic that has
    /// seen the policy fly. E.g. 2M; 0 (the default): none.
    #[arg(long, value_parser = crate::config::parse_samples_or_zero, value_name = "SAMPLES",
          default_value = "0",
          requires = "init_policy")]
    pub critic_warmup: u64,
}

pub use crate::config::parse_samples;

/// Everything one run needs, loaded and checked before anything trains.
pub struct Setup {
    pub ppo: PpoConfig,
    pub vehicle: QuadrotorFile,
    pub tasks_cfg: TasksConfig,
}

impl Setup {
    pub fn load(args: &Args) -> crate::Result<Self> {
        let dir = args
            .config_dir
            .clone()
            .unwrap_or_else(crate::config::default_config_dir);
        let ppo_path = args
            .config
            .clone()
            .unwrap_or_else(|| dir.join("train.toml"));
        let mut ppo: PpoConfig = crate::config::load(&ppo_path)?;
        if let Some(s) = args.seed {
            ppo.seed = s;
        }
        if let Some(t) = args.threads {
            ppo.threads = t as usize;
        }
        let vehicle = QuadrotorFile::load(&dir.join("quadrotor.toml"))?;
        let tasks_cfg = TasksConfig::load(&dir.join("tasks.toml"))?;
        Ok(Self {
            ppo,
            vehicle,
            tasks_cfg,
        })
    }
}

/// Per-update summary of finished episodes per task.
#[derive(Debug, Default, Clone, Copy)]
struct TaskStats {
    episodes: u64,
    return_sum: f64,
    length_sum: u64,
    crashes: u64,
    /// Crashes by cause: ground, arena, upset (body rate), gate frame, non-finite state.
    causes: [u64; 5],
}

impl TaskStats {
    /// Count one finished episode.
    fn count(&mut self, f: &FinishedEpisode) {
        self.episodes += 1;
        self.return_sum += f.ret;
        self.crashes += f.crashed as u64;
        self.length_sum += f.length as u64;
        if let Some(c) = f.crash {
            self.causes[cause_index(c)] += 1;
        }
    }
}

fn cause_index(c: Crash) -> usize {
    match c {
        Crash::Ground => 0,
        Crash::Arena => 1,
        Crash::Upset => 2,
        Crash::Gate(_) => 3,
        Crash::NonFinite => 4,
    }
}

/// Environments per task of the periodic deterministic evaluation (`eval_interval`).
const EVAL_ENVS: usize = 64;

const CAUSE_NAMES: [&str; 5] = ["ground", "arena", "upset", "gate", "non_finite"];

/// Command-line arguments of `quadpilot export`.
#[derive(Debug, Clone, clap::Args)]
pub struct ExportArgs {
    /// A training checkpoint (`RUN/checkpoint.bin`; copy it aside during a run to keep a
    /// sample count's policy).
    pub checkpoint: PathBuf,
    /// The policy file to write.
    #[arg(long)]
    pub out: PathBuf,
    /// Folder with quadrotor.toml, the vehicle recorded in the policy's metadata (on the
    /// command line: the global `--config-dir`).
    #[arg(skip)]
    pub config_dir: Option<PathBuf>,
}

/// `quadpilot export`: a checkpoint's actor as a policy file, with the training run's
/// provenance (samples, seed and command line from the checkpoint, or from the run's
/// `command.txt` beside it for checkpoints that predate those fields).
pub fn export_checkpoint(args: ExportArgs) -> crate::Result<()> {
    let ck = Checkpoint::load(&args.checkpoint)
        .with_context(|| format!("checkpoint {}", args.checkpoint.display()))?;
    let dir = args
        .config_dir
        .clone()
        .unwrap_or_else(crate::config::default_config_dir);
    let vehicle = QuadrotorFile::load(&dir.join("quadrotor.toml"))?;
    let samples = ck.extra["samples"]
        .as_u64()
        .context("the checkpoint records no sample count")?;
    let command_line = match ck.extra["command_line"].as_str() {
        Some(c) => c.to_string(),
        None => {
            let beside = args.checkpoint.with_file_name("command.txt");
            std::fs::read_to_string(&beside)
                .with_context(|| {
                    format!(
                        "the checkpoint records no command line and {} is unreadable",
                        beside.display()
                    )
                })?
                .trim()
                .to_string()
        }
    };
    let seed = match ck.extra["seed"].as_u64() {
        Some(s) => s,
        None => seed_of_command(&command_line).context(
            "the checkpoint records no seed and its command line has no --seed; allowed: a \
             checkpoint written by `quadpilot train`",
        )?,
    };
    let learner = Learner::from_checkpoint(&ck, 1)?;
    let net = learner.to_actor_network();
    let line = format!("{command_line}  # exported at {samples} samples by `quadpilot export`");
    let meta = PolicyMetadata::new(
        &net,
        &vehicle,
        Provenance::now(ck.net.arch.name(), samples, seed, &line),
    );
    export::write(&args.out, &net, &meta)?;
    eprintln!(
        "{}: {} actor at {samples} samples (seed {seed})",
        args.out.display(),
        ck.net.arch.name()
    );
    Ok(())
}

/// The value of `--seed` in a recorded command line.
fn seed_of_command(line: &str) -> Option<u64> {
    let mut words = line.split_whitespace();
    while let Some(w) = words.next() {
        if w == "--seed" {
            return words.next()?.parse().ok();
        }
        if let Some(v) = w.strip_prefix("--seed=") {
            return v.parse().ok();
        }
    }
    None
}

/// The command line a run records (checkpoint, `command.txt`, the policy's provenance), written
/// so that it names no directory of the machine it ran on: the program as `quadpilot`, whatever
/// path started it, and each absolute path under the working directory relative to it (also in
/// `--flag=PATH` form). Paths outside the working directory are kept as given: they are the
/// user's to choose, and rewriting them could point somewhere else.
pub fn recorded_command_line(argv: impl IntoIterator<Item = String>, cwd: Option<&Path>) -> String {
    let relative = |a: &str| -> Option<String> {
        let rest = Path::new(a).strip_prefix(cwd?).ok()?;
        Some(if rest.as_os_str().is_empty() {
            ".".to_string()
        } else {
            rest.to_str()?.to_string()
        })
    };
    let mut out = Vec::new();
    for (i, a) in argv.into_iter().enumerate() {
        if i == 0 {
            out.push("quadpilot".to_string());
            continue;
        }
        let rewritten = match a.split_once('=') {
            Some((flag, value)) if flag.starts_with("--") && value.starts_with('/') => {
                relative(value).map(|r| format!("{flag}={r}"))
            }
            _ if a.starts_with('/') => relative(&a),
            _ => None,
        };
        out.push(rewritten.unwrap_or(a));
    }
    out.join(" ")
}

pub fn run(args: Args) -> crate::Result<()> {
    if args.tasks.is_empty() {
        bail!("--tasks: give at least one of racing, stabilize, track");
    }
    let mut tasks = args.tasks.clone();
    tasks.dedup();
    let setup = Setup::load(&args)?;
    let command_line =
        recorded_command_line(std::env::args(), std::env::current_dir().ok().as_deref());
    let outcome = train(&args, &tasks, &setup, &command_line)?;
    eprintln!(
        "trained {} samples ({} in this run) in {:.0} s ({:.0} samples/s); policy: {}",
        outcome.samples,
        outcome.samples_this_run,
        outcome.wall_s,
        outcome.samples_this_run as f64 / outcome.wall_s.max(1e-9),
        outcome.policy.display()
    );
    Ok(())
}

/// What a finished run produced.
pub struct Outcome {
    /// Samples the run has in all (a resumed run counts its earlier ones too).
    pub samples: u64,
    /// Of those, collected by this invocation (the rate's numerator).
    pub samples_this_run: u64,
    pub wall_s: f64,
    pub policy: PathBuf,
    pub learner: Learner,
}

/// Where a run stands: the learner and everything else a checkpoint restores.
struct RunState {
    learner: Learner,
    /// Minibatch shuffling and exploration noise.
    rng: Rng,
    scaler: RewardScaler,
    /// Samples collected so far (a resumed run counts its earlier ones).
    samples: u64,
    /// PPO updates done so far.
    iteration: u64,
    /// Samples the curricula count before this run's (`--init-policy`: the file's, so they
    /// continue where the policy's own run left them).
    curriculum_offset: u64,
}

impl RunState {
    /// A fresh run, or with `--resume` the one `checkpoint` holds.
    fn start(args: &Args, setup: &Setup, checkpoint: &Path) -> crate::Result<Self> {
        let cfg = &setup.ppo;
        if !args.resume {
            let mut learner = new_learner(args.arch, setup)?;
            let curriculum_offset = match &args.init_policy {
                Some(path) => init_from_policy(&mut learner, path, setup)?,
                None => 0,
            };
            return Ok(Self {
                learner,
                // shuffling and exploration noise get their own stream, apart from initialisation
                rng: Rng::new(cfg.seed ^ 0x5EED_0F_5A3B_1E5u64),
                scaler: RewardScaler {
                    per_task: cfg.norm_per_task,
                    ..RewardScaler::new(cfg.norm_returns, cfg.gamma, cfg.n_envs)
                },
                samples: 0,
                iteration: 0,
                curriculum_offset,
            });
        }
        let ck = Checkpoint::load(checkpoint)
            .with_context(|| format!("--resume: {}", checkpoint.display()))?;
        let learner = Learner::from_checkpoint(&ck, cfg.threads)?;
        tracing::info!(log_std = ?learner.log_std(), "resumed checkpoint's log-std per task");
        let rng = Rng::from_state(ck.rng.context("checkpoint has no generator state")?);
        let mut scaler = ck
            .reward_scaler
            .clone()
            .unwrap_or_else(|| RewardScaler::new(cfg.norm_returns, cfg.gamma, cfg.n_envs));
        scaler.per_task = cfg.norm_per_task;
        Ok(Self {
            learner,
            rng,
            scaler,
            samples: ck.extra["samples"].as_u64().unwrap_or(0),
            iteration: ck.extra["iteration"].as_u64().unwrap_or(0),
            curriculum_offset: ck.extra["curriculum_offset"].as_u64().unwrap_or(0),
        })
    }

    fn save_checkpoint(&self, seed: u64, command_line: &str, path: &Path) -> crate::Result<()> {
        let mut extra = json!({
            "samples": self.samples,
            "iteration": self.iteration,
            "seed": seed,
            "command_line": command_line,
        });
        if self.curriculum_offset > 0 {
            extra["curriculum_offset"] = json!(self.curriculum_offset);
        }
        save_checkpoint(&self.learner, &self.scaler, &self.rng, extra, path)
    }
}

/// The buffers one rollout step works in, allocated once per run.
struct StepBuffers {
    /// Policy input rows of the environments' current observations.
    rows: Vec<f32>,
    actions: Vec<f32>,
    logprobs: Vec<f32>,
    values: Vec<f32>,
    env_actions: Vec<[f32; ACTION_DIM]>,
    out: StepOut,
    /// Final rows of the episodes truncated this step, and their values.
    trunc_rows: Vec<f32>,
    trunc_values: Vec<f32>,
    /// Values of the observations after the rollout's last step (GAE's bootstrap).
    last_values: Vec<f32>,
}

impl StepBuffers {
    fn new(n: usize) -> Self {
        Self {
            rows: vec![0.0; n * INPUT_WIDTH],
            actions: vec![0.0; n * ACTION_DIM],
            logprobs: vec![0.0; n],
            values: vec![0.0; n],
            env_actions: vec![[0.0; ACTION_DIM]; n],
            out: StepOut::new(n),
            trunc_rows: Vec::with_capacity(n * INPUT_WIDTH),
            trunc_values: Vec::with_capacity(n),
            last_values: vec![0.0; n],
        }
    }
}

/// The loop. Public so tests can run real (small) trainings in-process.
pub fn train(
    args: &Args,
    tasks: &[TaskKind],
    setup: &Setup,
    command_line: &str,
) -> crate::Result<Outcome> {
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("cannot create --out {}", args.out.display()))?;
    let cfg = &setup.ppo;
    let n = cfg.n_envs;
    std::fs::write(args.out.join("command.txt"), format!("{command_line}\n"))?;
    let ckpt_path = args.out.join("checkpoint.bin");
    let mut run = RunState::start(args, setup, &ckpt_path)?;
    // The floor holds from the first rollout: a resumed checkpoint (or an init_log_std) below
    // it is raised now; ppo_update keeps it after every step.
    run.learner.floor_log_std(&cfg.log_std_min.by_index());
    let mut env = VecEnv::new(
        &setup.tasks_cfg,
        &setup.vehicle,
        tasks,
        n,
        cfg.seed.wrapping_add(run.iteration),
        cfg.threads,
    );
    let mut log = open_train_log(args)?;
    let mut buf = RolloutBuffer::new(n, cfg.rollout_steps);
    let mut step = StepBuffers::new(n);
    let progress = progress_bar(args, run.samples);
    let start = Instant::now();
    let start_samples = run.samples;
    env.observe(&mut step.rows);
    let mut phase = 0;
    while run.samples < args.samples {
        let iteration_start = run.samples;
        hold_policy_for_critic_warmup(&mut run, args);
        let t_iter = Instant::now();
        env.set_total_samples(run.curriculum_offset + run.samples);
        env.set_run_samples(run.samples);
        let stats = collect_rollout(&mut run, &mut env, &mut buf, &mut step, cfg.rollout_steps);
        let rollout_s = t_iter.elapsed().as_secs_f64();
        run.learner.values(&step.rows, &mut step.last_values);
        buf.compute_gae(&step.last_values, cfg.gamma, cfg.gae_lambda);
        let now = cfg.at(run.samples);
        if now.phase_at(run.samples) != phase {
            phase = now.phase_at(run.samples);
            run.learner.floor_log_std(&now.log_std_min.by_index());
            tracing::info!(
                "schedule: phase {phase} from {} samples: {}",
                run.samples,
                serde_json::to_string(&cfg.schedule[phase - 1]).unwrap_or_default()
            );
        }
        let done = (run.samples as f64 / args.samples as f64).min(1.0);
        let lr = Rates {
            policy: now.learning_rate_at(done) * policy_rate_ramp(&run, args, iteration_start),
            critic: now.critic_learning_rate_at(done),
        };
        let t_update = Instant::now();
        let diag = ppo_update(&mut run.learner, &buf, &now, lr, &mut run.rng);
        run.learner.obs_norm.freeze();
        let update_s = t_update.elapsed().as_secs_f64();
        run.iteration += 1;
        let sps = (run.samples - start_samples) as f64 / start.elapsed().as_secs_f64().max(1e-9);
        let mut line = log_line(
            run.iteration,
            run.samples,
            sps,
            rollout_s,
            update_s,
            tasks,
            &stats,
            &env,
            &diag,
        );
        add_log_std_and_evaluation(&mut line, &mut run, setup, tasks, env.dt());
        writeln!(log, "{line}")?;
        progress.set_position(run.samples.min(args.samples));
        progress.set_message(progress_message(sps, tasks, &stats, &env, &diag));
        save_on_schedule(&run, args, setup, command_line, &ckpt_path)?;
    }
    progress.finish();
    run.save_checkpoint(cfg.seed, command_line, &ckpt_path)?;
    let policy = args.out.join("policy.onnx");
    write_policy(
        &run.learner,
        setup,
        args.arch,
        run.samples,
        cfg.seed,
        command_line,
        &policy,
    )?;
    Ok(Outcome {
        samples: run.samples,
        samples_this_run: run.samples - start_samples,
        wall_s: start.elapsed().as_secs_f64(),
        policy,
        learner: run.learner,
    })
}

/// `--out`'s train.jsonl, appended to on `--resume`.
fn open_train_log(args: &Args) -> std::io::Result<std::fs::File> {
    std::fs::OpenOptions::new()
        .create(true)
        .append(args.resume)
        .write(true)
        .truncate(!args.resume)
        .open(args.out.join("train.jsonl"))
}

/// `--critic-warmup`: the policy (and its observation normalisers) held while the critics
/// learn it, from an `--init-policy` file's first sample to the warm-up's last.
fn hold_policy_for_critic_warmup(run: &mut RunState, args: &Args) {
    let frozen = args.init_policy.is_some() && run.samples < args.critic_warmup;
    if run.learner.actor_frozen && !frozen {
        // The policy's Adam moments are zero after the warm-up while the step count is not:
        // bias correction would then make its first step lr x 3.2 x sign(gradient) on every
        // weight at once (a KL of 0.23 that crashed 98 % of the races). A fresh optimiser
        // instead, and the learning rate ramped up again (`policy_rate_ramp`).
        run.learner.adam.reset();
        tracing::info!(
            "critic warm-up over at {} samples: the policy learns (optimiser restarted, \
             learning rate ramped up over the next {} samples)",
            run.samples,
            args.critic_warmup
        );
    }
    run.learner.actor_frozen = frozen;
}

/// The policy's learning-rate factor for the iteration that started at `iteration_start`:
/// after the critic warm-up it ramps from 0 over as many samples again; 1 otherwise. The
/// critics' rate never ramps (they learn through the warm-up and on at their full rate).
fn policy_rate_ramp(run: &RunState, args: &Args, iteration_start: u64) -> f64 {
    if args.init_policy.is_some() && args.critic_warmup > 0 && !run.learner.actor_frozen {
        let since = iteration_start.saturating_sub(args.critic_warmup) as f64;
        (since / args.critic_warmup as f64).min(1.0)
    } else {
        1.0
    }
}

/// The progress bar on stderr (hidden with `--quiet`), starting at `samples`.
fn progress_bar(args: &Args, samples: u64) -> indicatif::ProgressBar {
    if args.quiet {
        return indicatif::ProgressBar::hidden();
    }
    let pb = indicatif::ProgressBar::new(args.samples);
    if let Ok(style) = indicatif::ProgressStyle::with_template(
        "{elapsed_precise} [{bar:30}] {human_pos}/{human_len} samples, ETA {eta} | {msg}",
    ) {
        pb.set_style(style.progress_chars("=> "));
    }
    pb.set_position(samples);
    pb
}

/// One rollout of `steps` steps of every environment into `buf` (observations, actions,
/// log-probs, values, scaled rewards, episode ends, truncated episodes' bootstrap values),
/// counting the samples in `run`; returns what the finished episodes did, per task.
fn collect_rollout(
    run: &mut RunState,
    env: &mut VecEnv,
    buf: &mut RolloutBuffer,
    step: &mut StepBuffers,
    steps: usize,
) -> [TaskStats; N_TASKS] {
    let n = step.values.len();
    let mut stats = [TaskStats::default(); N_TASKS];
    for t in 0..steps {
        let base = t * n;
        if !run.learner.actor_frozen {
            run.learner.obs_norm.observe(&step.rows);
        }
        run.learner.sample_actions(
            &step.rows,
            &mut run.rng,
            &mut step.actions,
            &mut step.logprobs,
            &mut step.values,
        );
        buf.obs[base * INPUT_WIDTH..(base + n) * INPUT_WIDTH].copy_from_slice(&step.rows);
        buf.actions[base * ACTION_DIM..(base + n) * ACTION_DIM].copy_from_slice(&step.actions);
        buf.logprobs[base..base + n].copy_from_slice(&step.logprobs);
        buf.values[base..base + n].copy_from_slice(&step.values);
        for (a, from) in step
            .env_actions
            .iter_mut()
            .zip(step.actions.chunks_exact(ACTION_DIM))
        {
            a.copy_from_slice(from);
        }
        env.step(&step.env_actions, &mut step.out);
        record_rewards_and_ends(run, env, buf, step, base);
        bootstrap_truncated(&mut run.learner, buf, step, base);
        for f in &step.out.finished {
            stats[f.task.index()].count(f);
        }
        env.observe(&mut step.rows);
        run.samples += n as u64;
    }
    stats
}

/// Scaled rewards and episode ends of the step at `base` into `buf`; the final rows of the
/// episodes it truncated (not terminated) into `step.trunc_rows`.
fn record_rewards_and_ends(
    run: &mut RunState,
    env: &VecEnv,
    buf: &mut RolloutBuffer,
    step: &mut StepBuffers,
    base: usize,
) {
    let out = &step.out;
    step.trunc_rows.clear();
    for i in 0..step.values.len() {
        let k = env.task_of(i).index();
        let done = out.terminated[i] || out.truncated[i];
        buf.rewards[base + i] = run.scaler.scale(i, k, out.rewards[i], done);
        buf.terminated[base + i] = out.terminated[i];
        buf.truncated[base + i] = out.truncated[i] && !out.terminated[i];
        if buf.truncated[base + i] {
            step.trunc_rows
                .extend_from_slice(&out.final_rows[i * INPUT_WIDTH..(i + 1) * INPUT_WIDTH]);
        }
    }
}

/// The critic's values of the truncated episodes' final observations, in `buf.final_values`
/// (a time limit is bootstrapped from the true last state).
fn bootstrap_truncated(
    learner: &mut Learner,
    buf: &mut RolloutBuffer,
    step: &mut StepBuffers,
    base: usize,
) {
    if step.trunc_rows.is_empty() {
        return;
    }
    step.trunc_values
        .resize(step.trunc_rows.len() / INPUT_WIDTH, 0.0);
    learner.values(&step.trunc_rows, &mut step.trunc_values);
    let mut j = 0;
    for i in 0..step.values.len() {
        if buf.truncated[base + i] {
            buf.final_values[base + i] = step.trunc_values[j];
            j += 1;
        }
    }
}

/// Each task's log-std into the update's log line, and every `eval_interval` updates the
/// deterministic policy's return and crash rate.
fn add_log_std_and_evaluation(
    line: &mut serde_json::Value,
    run: &mut RunState,
    setup: &Setup,
    tasks: &[TaskKind],
    dt: f64,
) {
    let cfg = &setup.ppo;
    let log_std = run.learner.log_std();
    for &t in tasks {
        line["tasks"][t.name()]["log_std"] = json!(log_std[t.index()]);
    }
    if cfg.eval_interval == 0 || run.iteration % cfg.eval_interval != 0 {
        return;
    }
    for &t in tasks {
        let episode_steps = (setup.tasks_cfg.episode_s(t) / dt).round() as usize;
        let e = evaluate_deterministic(
            &mut run.learner,
            setup,
            t,
            EVAL_ENVS,
            episode_steps,
            cfg.seed ^ 0xE7A1,
            run.samples,
        );
        let entry = &mut line["tasks"][t.name()];
        entry["eval_return"] = json!(finite(e.mean_return));
        entry["eval_crash_rate"] = json!(finite(e.crash_rate));
    }
}

/// The checkpoint every `checkpoint_interval` updates, and with `--snapshot-every` a policy
/// file each time the sample count passes a multiple of it (but the last: the run's end writes
/// `policy.onnx`).
fn save_on_schedule(
    run: &RunState,
    args: &Args,
    setup: &Setup,
    command_line: &str,
    checkpoint: &Path,
) -> crate::Result<()> {
    let cfg = &setup.ppo;
    if cfg.checkpoint_interval > 0 && run.iteration % cfg.checkpoint_interval as u64 == 0 {
        run.save_checkpoint(cfg.seed, command_line, checkpoint)?;
    }
    if let Some(every) = args.snapshot_every.filter(|&e| e > 0) {
        let (samples, rollout) = (run.samples, cfg.rollout_size() as u64);
        if samples / every > (samples - rollout) / every && samples < args.samples {
            let path = args.out.join(format!("policy-at-{samples}.onnx"));
            write_policy(
                &run.learner,
                setup,
                args.arch,
                samples,
                cfg.seed,
                command_line,
                &path,
            )?;
        }
    }
    Ok(())
}

/// A freshly initialised learner whose untrained policy commands hover thrust and zero rates
/// (Flightmare's mapping puts a = 0 at half of max thrust, 2.9 g on this vehicle; starting at
/// hover spares PPO millions of samples of flying out of the arena).
pub fn new_learner(arch: Arch, setup: &Setup) -> crate::Result<Learner> {
    let mut learner = Learner::new(arch, &setup.ppo)?;
    let hover = crate::physics::Command {
        thrust: setup.vehicle.params().hover_thrust(),
        rates: [0.0; 3],
    };
    learner
        .net
        .set_mean_action(setup.vehicle.action_map().action(&hover));
    Ok(learner)
}

/// `--init-policy`: the file's actor and normalisers into a fresh learner; returns the
/// samples the file was trained on (where the curricula continue).
fn init_from_policy(learner: &mut Learner, path: &Path, setup: &Setup) -> crate::Result<u64> {
    let expected = crate::policy::Expectations::for_vehicle(&setup.vehicle);
    let (net, meta) = crate::policy::import::read_actor_network(path, &expected)?;
    let at = |e: String| anyhow::anyhow!("--init-policy {}: {e}", path.display());
    learner.net.load_actor(&net).map_err(at)?;
    if learner.obs_norm.enabled {
        learner
            .obs_norm
            .seed_from(
                &net.shared_norm,
                &net.task_norm,
                meta.provenance.samples as f64,
            )
            .map_err(at)?;
    } else {
        let identity = |n: &crate::policy::network::Normalizer| {
            n.mean.iter().all(|&m| m == 0.0) && n.inv_std.iter().all(|&s| s == 1.0)
        };
        if !identity(&net.shared_norm) || !net.task_norm.iter().all(identity) {
            return Err(at(
                "the file normalises its observations and train.toml has norm_obs = false".into(),
            ));
        }
    }
    tracing::info!(
        policy = %path.display(),
        samples = meta.provenance.samples,
        "actor and observation normalisers taken from the policy file; the curricula continue \
         from its samples"
    );
    Ok(meta.provenance.samples)
}

/// The learner's deployable actor, with its provenance, as a policy file at `path`.
fn write_policy(
    learner: &Learner,
    setup: &Setup,
    arch: Arch,
    samples: u64,
    seed: u64,
    command_line: &str,
    path: &Path,
) -> crate::Result<()> {
    let net = learner.to_actor_network();
    let mut provenance = Provenance::now(arch.name(), samples, seed, command_line);
    provenance.training = Some(serde_json::to_string(&setup.ppo)?);
    let meta = PolicyMetadata::new(&net, &setup.vehicle, provenance);
    export::write(path, &net, &meta)
}

fn save_checkpoint(
    learner: &Learner,
    scaler: &RewardScaler,
    rng: &Rng,
    extra: serde_json::Value,
    path: &Path,
) -> crate::Result<()> {
    let tmp = path.with_extension("bin.tmp");
    learner
        .checkpoint(Some(scaler), Some(rng), extra)
        .save(&tmp)?;
    std::fs::rename(&tmp, path)?;
    Ok(())
}

#[allow(clippy::too_many_arguments)]
fn log_line(
    iteration: u64,
    samples: u64,
    sps: f64,
    rollout_s: f64,
    update_s: f64,
    tasks: &[TaskKind],
    stats: &[TaskStats; N_TASKS],
    env: &VecEnv,
    d: &Diagnostics,
) -> serde_json::Value {
    let mut per_task = serde_json::Map::new();
    for &t in tasks {
        let s = stats[t.index()];
        per_task.insert(
            t.name().to_string(),
            json!({
                "episodes": s.episodes,
                "mean_return": if s.episodes > 0 { Some(s.return_sum / s.episodes as f64) } else { None },
                "crash_rate": if s.episodes > 0 { Some(s.crashes as f64 / s.episodes as f64) } else { None },
                "mean_length_s": if s.episodes > 0 { Some(s.length_sum as f64 / s.episodes as f64 * env.dt()) } else { None },
                "crashes": CAUSE_NAMES.iter().zip(s.causes).map(|(n, c)| (n.to_string(), json!(c))).collect::<serde_json::Map<_, _>>(),
                "curriculum": finite(env.curriculum_level(t)),
                "explained_variance": finite(d.explained_variance[t.index()]),
            }),
        );
    }
    let mut line = json!({
        "iteration": iteration,
        "samples": samples,
        "sps": sps,
        "rollout_s": rollout_s,
        "update_s": update_s,
        "learning_rate": d.learning_rate,
        "policy_loss": finite(d.policy_loss),
        "value_loss": finite(d.value_loss),
        "entropy": finite(d.entropy),
        "approx_kl": finite(d.approx_kl),
        "clip_fraction": finite(d.clip_fraction),
        "grad_norm": finite(d.grad_norm),
        "epochs": d.epochs,
        "skipped_steps": d.skipped_steps,
        "tasks": per_task,
    });
    // Only where the critics' rate differs (critic_learning_rate, the fine-tune's ramp), so
    // a plain run's log is what it was.
    if d.critic_learning_rate != d.learning_rate {
        line["critic_learning_rate"] = json!(d.critic_learning_rate);
    }
    line
}

fn finite(x: f64) -> Option<f64> {
    x.is_finite().then_some(x)
}

fn progress_message(
    sps: f64,
    tasks: &[TaskKind],
    stats: &[TaskStats; N_TASKS],
    env: &VecEnv,
    d: &Diagnostics,
) -> String {
    let mut m = format!("{sps:.0} sps kl {:.4}", d.approx_kl);
    for &t in tasks {
        let s = stats[t.index()];
        let r = if s.episodes > 0 {
            s.return_sum / s.episodes as f64
        } else {
            f64::NAN
        };
        let c = env.curriculum_level(t);
        if c.is_finite() && c > 0.0 {
            m.push_str(&format!(" | {} R {r:.1} lvl {c:.1}", t.name()));
        } else {
            m.push_str(&format!(" | {} R {r:.1}", t.name()));
        }
    }
    m
}

/// Mean return of the deterministic policy over the first episode of each of `n_envs` fresh
/// environments of `task` (seeded), cut at `steps` control steps: the evaluated return the
/// training test compares before and after training.
pub fn evaluated_return(
    learner: &mut Learner,
    setup: &Setup,
    task: TaskKind,
    n_envs: usize,
    steps: usize,
    seed: u64,
) -> f64 {
    evaluate_deterministic(learner, setup, task, n_envs, steps, seed, 0).mean_return
}

/// What [`evaluate_deterministic`] measured.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DeterministicEval {
    /// Mean undiscounted return of the first episode per environment (episodes still running
    /// after `steps` count with what they collected).
    pub mean_return: f64,
    /// Share of those episodes that ended in a crash.
    pub crash_rate: f64,
}

/// Fly the deterministic policy (the mean action, as deployed) for the first episode of each
/// of `n_envs` fresh environments of `task`, at most `steps` control steps, with the curricula
/// at `curriculum_samples` training samples (0: their easy start).
pub fn evaluate_deterministic(
    learner: &mut Learner,
    setup: &Setup,
    task: TaskKind,
    n_envs: usize,
    steps: usize,
    seed: u64,
    curriculum_samples: u64,
) -> DeterministicEval {
    let mut env = VecEnv::new(&setup.tasks_cfg, &setup.vehicle, &[task], n_envs, seed, 1);
    if curriculum_samples > 0 {
        // the first episodes were drawn at construction: draw them again at this level
        env.set_total_samples(curriculum_samples);
        env.reset_all();
    }
    let mut rows = vec![0.0f32; n_envs * INPUT_WIDTH];
    let mut means = vec![0.0f32; n_envs * ACTION_DIM];
    let mut acts = vec![[0.0f32; 4]; n_envs];
    let mut out = StepOut::new(n_envs);
    let mut running = vec![0.0f64; n_envs];
    let mut first_done = vec![false; n_envs];
    let (mut sum, mut count, mut crashes) = (0.0, 0u64, 0u64);
    env.observe(&mut rows);
    for _ in 0..steps {
        learner.act_deterministic(&rows, &mut means);
        for (i, a) in acts.iter_mut().enumerate() {
            a.copy_from_slice(&means[i * ACTION_DIM..(i + 1) * ACTION_DIM]);
        }
        env.step(&acts, &mut out);
        for i in 0..n_envs {
            if first_done[i] {
                continue;
            }
            running[i] += out.rewards[i] as f64;
            if out.terminated[i] || out.truncated[i] {
                sum += running[i];
                count += 1;
                crashes += out.terminated[i] as u64;
                first_done[i] = true;
            }
        }
        if first_done.iter().all(|&d| d) {
            break;
        }
        env.observe(&mut rows);
    }
    for i in 0..n_envs {
        if !first_done[i] {
            sum += running[i];
            count += 1;
        }
    }
    DeterministicEval {
        mean_return: sum / count.max(1) as f64,
        crash_rate: crashes as f64 / count.max(1) as f64,
    }
}

#[cfg(test)]
mod tests {
    use super::recorded_command_line;
    use std::path::Path;

    fn line(argv: &[&str], cwd: Option<&str>) -> String {
        recorded_command_line(argv.iter().map(|a| a.to_string()), cwd.map(Path::new))
    }

    #[test]
    fn the_recorded_command_names_no_directory_of_this_machine() {
        let cwd = Some("/home/ann/quadpilot");
        assert_eq!(
            line(
                &[
                    "/home/ann/quadpilot/target/release/quadpilot",
                    "train",
                    "--config",
                    "/home/ann/quadpilot/config/train.toml",
                    "--out=/home/ann/quadpilot/runs/s1",
                    "--config-dir",
                    "/home/ann/quadpilot",
                    "--seed",
                    "1",
                ],
                cwd
            ),
            "quadpilot train --config config/train.toml --out=runs/s1 --config-dir . --seed 1"
        );
        // Outside the working directory (or with none known) a path stays as the user gave it;
        // a prefix of a directory name is not the directory.
        assert_eq!(
            line(
                &[
                    "./target/release/quadpilot",
                    "train",
                    "--out",
                    "/data/runs/s1",
                    "--config",
                    "/home/ann/quadpilot2/t.toml"
                ],
                cwd
            ),
            "quadpilot train --out /data/runs/s1 --config /home/ann/quadpilot2/t.toml"
        );
        assert_eq!(
            line(
                &["quadpilot", "train", "--out", "/home/ann/quadpilot/runs"],
                None
            ),
            "quadpilot train --out /home/ann/quadpilot/runs"
        );
    }
}
