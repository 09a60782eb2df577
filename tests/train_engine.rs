//! The training engine end to end (issue 4): finite-difference gradient checks of the full PPO
//! loss through every architecture, module by module; export to `policy::network::ActorNetwork`
//! against the engine's own deterministic actions; determinism for a seed and thread count;
//! checkpoint resume bit for bit; and that an update moves the policy the way the advantages
//! say. Layer-level checks (dense + tanh, identity output, Gaussian head) are unit tests next to
//! their code.

use quadpilot::config::{self, ConfigError};
use quadpilot::policy::network::{pack_input, ACTION_DIM, INPUT_WIDTH, N_TASKS, SHARED_OBS};
use quadpilot::tasks::TaskKind;
use quadpilot::train::checkpoint::Checkpoint;
use quadpilot::train::dense::MlpSpec;
use quadpilot::train::engine::{Batch, Learner};
use quadpilot::train::gaussian;
use quadpilot::train::init::Rng;
use quadpilot::train::net::Arch;
use quadpilot::train::ppo::{ppo_update, LossCoefs, PpoConfig, RolloutBuffer};
use std::path::Path;

fn config() -> PpoConfig {
    config::load(&config::default_config_dir().join("train.toml")).expect("config/train.toml")
}

/// `n` policy input rows, tasks interleaved as a rollout stores them.
fn rows(n: usize, rng: &mut Rng) -> Vec<f32> {
    let mut out = Vec::with_capacity(n * INPUT_WIDTH);
    for i in 0..n {
        let task = (i * 7 + i / 5) % N_TASKS;
        let d = TaskKind::LEARNED[task].obs_dim();
        let obs: Vec<f32> = (0..SHARED_OBS + d)
            .map(|j| (1.0 + j as f32 * 0.1) * rng.normal() as f32 + 0.3 * j as f32)
            .collect();
        let mut row = [0.0f32; INPUT_WIDTH];
        pack_input(task, &obs, &mut row);
        out.extend_from_slice(&row);
    }
    out
}

/// A learner whose parameters are moved away from the initialisation (so actions span the
/// action range and every branch has gradient) and whose observation normalisers are
/// non-trivial.
fn perturbed_learner(arch: Arch, threads: usize, seed: u64) -> Learner {
    let mut cfg = config();
    cfg.threads = threads;
    cfg.seed = seed;
    let mut l = Learner::new(arch, &cfg).unwrap();
    let mut rng = Rng::new(seed + 100);
    for p in l.net.params.iter_mut() {
        *p += 0.05 * rng.normal() as f32;
    }
    let sample = rows(600, &mut rng);
    l.obs_norm.observe(&sample);
    l.obs_norm.freeze();
    l
}

struct Data {
    obs: Vec<f32>,
    actions: Vec<f32>,
    logprobs: Vec<f32>,
    advantages: Vec<f32>,
    returns: Vec<f32>,
    values: Vec<f32>,
}

impl Data {
    fn batch(&self) -> Batch<'_> {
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

/// Samples whose PPO ratios and value changes sit well inside or well outside the clip ranges
/// (log-ratio offsets 0, +-0.05, +-0.6; value offsets +-0.05, +-0.5), so that the small steps
/// of the finite differences never cross a kink of the clipped objective.
fn ppo_data(l: &mut Learner, n: usize, seed: u64) -> Data {
    let mut rng = Rng::new(seed);
    let obs = rows(n, &mut rng);
    let mut means = vec![0.0f32; n * ACTION_DIM];
    let mut values = vec![0.0f32; n];
    l.evaluate(&obs, &mut means, &mut values);
    let mut actions = vec![0.0f32; n * ACTION_DIM];
    let mut logprobs = vec![0.0f32; n];
    let log_ratio = [0.0, 0.05, -0.05, 0.6, -0.6];
    let value_offset = [0.05f32, -0.05, 0.5, -0.5];
    let mut old_values = vec![0.0f32; n];
    for i in 0..n {
        let k = quadpilot::train::normalize::task_of_row(&obs[i * INPUT_WIDTH..]);
        let m = &means[i * ACTION_DIM..(i + 1) * ACTION_DIM];
        let noise: Vec<f32> = (0..ACTION_DIM).map(|_| rng.normal() as f32).collect();
        let a = &mut actions[i * ACTION_DIM..(i + 1) * ACTION_DIM];
        gaussian::sample(m, l.net.log_std(k), &noise, a);
        let lp = gaussian::log_prob(a, m, l.net.log_std(k));
        logprobs[i] = (lp - log_ratio[i % 5]) as f32;
        old_values[i] = values[i] - value_offset[i % 4];
    }
    Data {
        obs,
        actions,
        logprobs,
        advantages: (0..n).map(|_| rng.normal() as f32).collect(),
        returns: values.iter().map(|v| v + rng.normal() as f32).collect(),
        values: old_values,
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

fn mlp_range(m: &MlpSpec) -> std::ops::Range<usize> {
    let last = m.layers.last().unwrap();
    m.layers[0].weight..last.bias + last.outputs
}

/// Named parameter ranges of every module of the learner's network.
fn modules(l: &Learner) -> Vec<(String, std::ops::Range<usize>)> {
    let lay = &l.net.layout;
    let mut v = Vec::new();
    if let Some(s) = &lay.shared {
        v.push(("shared encoder".to_string(), mlp_range(s)));
    }
    for (k, m) in lay.task.iter().enumerate() {
        v.push((format!("task encoder {k}"), mlp_range(m)));
    }
    for (k, m) in lay.actor.iter().enumerate() {
        v.push((format!("actor {k}"), mlp_range(m)));
    }
    for (k, m) in lay.critic.iter().enumerate() {
        v.push((format!("critic {k}"), mlp_range(m)));
    }
    v.push((
        "log-std".into(),
        lay.log_std..lay.log_std + N_TASKS * ACTION_DIM,
    ));
    v
}

/// Central differences of the full PPO loss along two directions per module (the module's
/// gradient direction and a random one), with the exact f32 steps taken.
fn check_full_loss(arch: Arch) {
    let mut l = perturbed_learner(arch, 2, 5);
    let d = ppo_data(&mut l, 150, 9);
    let idx: Vec<u32> = (0..150).collect();
    let c = coefs();
    let sums = l.loss_and_grad(&d.batch(), &idx, &c, true);
    assert_eq!(sums.samples, 150);
    assert!(
        sums.clipped > 0,
        "the data must exercise the clipped branch"
    );
    let grad = l.grad.clone();
    let theta = l.net.params.clone();
    let mut rng = Rng::new(77);
    for (name, range) in modules(&l) {
        let g = &grad[range.clone()];
        let gnorm = g.iter().map(|x| (*x as f64).powi(2)).sum::<f64>().sqrt();
        assert!(gnorm > 1e-6, "{arch} {name}: no gradient at all");
        let random: Vec<f64> = range.clone().map(|_| rng.normal()).collect();
        let rnorm = random.iter().map(|x| x * x).sum::<f64>().sqrt();
        let dirs: [(&str, Vec<f64>); 2] = [
            ("gradient", g.iter().map(|x| *x as f64 / gnorm).collect()),
            ("random", random.iter().map(|x| x / rnorm).collect()),
        ];
        for (dname, dir) in dirs {
            let eps = 1e-3;
            let mut plus = theta.clone();
            let mut minus = theta.clone();
            for (j, i) in range.clone().enumerate() {
                plus[i] = (theta[i] as f64 + eps * dir[j]) as f32;
                minus[i] = (theta[i] as f64 - eps * dir[j]) as f32;
            }
            let analytic: f64 = range
                .clone()
                .map(|i| grad[i] as f64 * (plus[i] as f64 - minus[i] as f64))
                .sum();
            l.net.params.copy_from_slice(&plus);
            let lp = l.loss_and_grad(&d.batch(), &idx, &c, false).total(&c);
            l.net.params.copy_from_slice(&minus);
            let lm = l.loss_and_grad(&d.batch(), &idx, &c, false).total(&c);
            l.net.params.copy_from_slice(&theta);
            let numeric = lp - lm;
            // Relative to the largest directional change along this module (2 eps |g|): f32
            // forward noise is ~1e-7 of the loss, the curvature error ~eps^2; observed errors
            // are below 1e-4, a wrong or missing gradient term is far above 1e-3.
            let scale = 2.0 * eps * gnorm;
            let err = (numeric - analytic).abs() / scale;
            assert!(
                err < 1e-3,
                "{arch} {name} ({dname}): numeric {numeric:e}, analytic {analytic:e}, error {err:e} of {scale:e}"
            );
        }
    }
}

#[test]
fn full_ppo_loss_gradient_mtrl() {
    check_full_loss(Arch::Mtrl);
}

#[test]
fn full_ppo_loss_gradient_actor() {
    check_full_loss(Arch::Actor);
}

#[test]
fn full_ppo_loss_gradient_separate() {
    check_full_loss(Arch::Separate);
}

#[test]
fn full_ppo_loss_gradient_single() {
    check_full_loss(Arch::Single);
}

#[test]
fn exported_actor_network_matches_engine_for_every_arch_and_task() {
    for arch in Arch::ALL {
        let mut l = perturbed_learner(arch, 2, 21);
        let n = 240;
        let obs = rows(n, &mut Rng::new(3));
        let mut means = vec![0.0f32; n * ACTION_DIM];
        l.act_deterministic(&obs, &mut means);
        let net = l.to_actor_network();
        assert_eq!(net.arch.name(), arch.name());
        let mut seen = [0usize; N_TASKS];
        let mut spread = 0.0f32;
        for i in 0..n {
            let row = &obs[i * INPUT_WIDTH..(i + 1) * INPUT_WIDTH];
            seen[quadpilot::train::normalize::task_of_row(row)] += 1;
            let want = net.forward(row);
            for j in 0..ACTION_DIM {
                let got = means[i * ACTION_DIM + j];
                assert!(
                    (got - want[j]).abs() <= 1e-5,
                    "{arch} row {i} action {j}: engine {got}, ActorNetwork {}",
                    want[j]
                );
                spread = spread.max(got.abs());
            }
        }
        assert!(
            seen.iter().all(|&s| s >= 40),
            "{arch}: every task tested {seen:?}"
        );
        // The comparison means something only if actions are not all near zero.
        assert!(spread > 0.5, "{arch}: actions span only +-{spread}");
    }
}

/// A small filled rollout: `n_envs` x `steps`, GAE computed.
fn rollout(l: &mut Learner, n_envs: usize, steps: usize, seed: u64) -> RolloutBuffer {
    let mut rng = Rng::new(seed);
    let mut b = RolloutBuffer::new(n_envs, steps);
    b.obs = rows(n_envs * steps, &mut rng);
    let n = b.len();
    let mut means = vec![0.0f32; n * ACTION_DIM];
    l.evaluate(&b.obs, &mut means, &mut b.values);
    for i in 0..n {
        let k = b.task(i);
        let noise: Vec<f32> = (0..ACTION_DIM).map(|_| rng.normal() as f32).collect();
        let m = &means[i * ACTION_DIM..(i + 1) * ACTION_DIM];
        let a = &mut b.actions[i * ACTION_DIM..(i + 1) * ACTION_DIM];
        gaussian::sample(m, l.net.log_std(k), &noise, a);
        b.logprobs[i] = gaussian::log_prob(a, m, l.net.log_std(k)) as f32;
        // Reward: the first action component, so the advantage says "push action 0 up".
        b.rewards[i] = b.actions[i * ACTION_DIM];
        b.terminated[i] = rng.uniform() < 0.02;
    }
    let last = vec![0.0f32; n_envs];
    b.compute_gae(&last, 0.9, 0.9);
    b
}

fn small_config(threads: usize) -> PpoConfig {
    let mut cfg = config();
    cfg.threads = threads;
    cfg.n_envs = 64;
    cfg.rollout_steps = 12;
    cfg.minibatch_size = 256;
    cfg.epochs = 2;
    cfg
}

#[test]
fn same_seed_gives_bit_identical_parameters_at_any_thread_count() {
    let run = |seed: u64, threads: usize| {
        let mut c = small_config(threads);
        c.seed = seed;
        let mut l = Learner::new(Arch::Mtrl, &c).unwrap();
        let b = rollout(&mut l, c.n_envs, c.rollout_steps, 4);
        let mut rng = Rng::new(c.seed);
        ppo_update(&mut l, &b, &c, 3e-4, &mut rng);
        ppo_update(&mut l, &b, &c, 3e-4, &mut rng);
        l.net
            .params
            .iter()
            .map(|p| p.to_bits())
            .collect::<Vec<u32>>()
    };
    let a = run(1, 2);
    assert_eq!(a, run(1, 2), "same seed and thread count: bit for bit");
    assert_eq!(
        a,
        run(1, 1),
        "the thread count (up to 8) must not change the result"
    );
    assert_eq!(
        a,
        run(1, 3),
        "the thread count (up to 8) must not change the result"
    );
    assert_ne!(
        a,
        run(2, 2),
        "a different seed must give a different network"
    );
}

#[test]
fn normalisation_over_all_tasks_trains_differently_from_per_task() {
    let run = |per_task: bool| {
        let mut c = small_config(2);
        c.norm_per_task = per_task;
        let mut l = Learner::new(Arch::Mtrl, &c).unwrap();
        let b = rollout(&mut l, c.n_envs, c.rollout_steps, 4);
        let mut rng = Rng::new(c.seed);
        ppo_update(&mut l, &b, &c, 3e-4, &mut rng);
        l.net.params.clone()
    };
    let (a, b) = (run(true), run(false));
    assert!(a.iter().chain(&b).all(|p| p.is_finite()));
    assert_ne!(a, b, "norm_per_task = false changed nothing");
}

#[test]
fn resume_from_checkpoint_continues_bit_for_bit() {
    let cfg = small_config(2);
    let dir = std::env::temp_dir().join(format!("quadpilot-ckpt-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("learner.ckpt");

    // Straight through: two updates.
    let mut a = Learner::new(Arch::Actor, &cfg).unwrap();
    let b1 = rollout(&mut a, cfg.n_envs, cfg.rollout_steps, 8);
    let mut rng_a = Rng::new(cfg.seed);
    ppo_update(&mut a, &b1, &cfg, 3e-4, &mut rng_a);
    a.obs_norm.observe(&b1.obs);
    a.obs_norm.freeze();
    let b2 = rollout(&mut a, cfg.n_envs, cfg.rollout_steps, 9);
    ppo_update(&mut a, &b2, &cfg, 2e-4, &mut rng_a);

    // Interrupted after the first update, saved, loaded, continued.
    let mut b = Learner::new(Arch::Actor, &cfg).unwrap();
    let mut rng_b = Rng::new(cfg.seed);
    ppo_update(&mut b, &b1, &cfg, 3e-4, &mut rng_b);
    b.obs_norm.observe(&b1.obs);
    b.obs_norm.freeze();
    b.checkpoint(None, Some(&rng_b), serde_json::json!({"iteration": 1}))
        .save(&path)
        .unwrap();
    drop(b);
    let ck = Checkpoint::load(&path).unwrap();
    assert_eq!(ck.extra["iteration"], 1);
    let mut b = Learner::from_checkpoint(&ck, cfg.threads).unwrap();
    let mut rng_b = Rng::from_state(ck.rng.unwrap());
    let b2_again = rollout(&mut b, cfg.n_envs, cfg.rollout_steps, 9);
    assert_eq!(
        b2_again, b2,
        "the resumed learner evaluates the rollout identically"
    );
    ppo_update(&mut b, &b2_again, &cfg, 2e-4, &mut rng_b);

    let bits = |l: &Learner| {
        l.net
            .params
            .iter()
            .map(|p| p.to_bits())
            .collect::<Vec<u32>>()
    };
    assert_eq!(bits(&a), bits(&b));
    assert_eq!(a.adam, b.adam);
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn update_follows_the_advantages_and_reports_diagnostics() {
    let mut cfg = small_config(2);
    cfg.epochs = 4;
    cfg.ent_coef = 0.0;
    let mut l = Learner::new(Arch::Mtrl, &cfg).unwrap();
    let b = rollout(&mut l, cfg.n_envs, cfg.rollout_steps, 12);
    let mean_action0 = |l: &mut Learner| {
        let mut m = vec![0.0f32; b.len() * ACTION_DIM];
        l.act_deterministic(&b.obs, &mut m);
        m.iter().step_by(ACTION_DIM).map(|&x| x as f64).sum::<f64>() / b.len() as f64
    };
    let before = mean_action0(&mut l);
    let mut rng = Rng::new(1);
    let mut diag = None;
    for _ in 0..3 {
        diag = Some(ppo_update(&mut l, &b, &cfg, 1e-3, &mut rng));
    }
    let diag = diag.unwrap();
    let after = mean_action0(&mut l);
    assert!(
        after > before + 0.05,
        "mean action 0 went {before} -> {after}"
    );
    assert_eq!(diag.epochs, 4);
    assert_eq!(diag.minibatches, 4 * 3);
    assert!(diag.approx_kl > 0.0 && diag.approx_kl.is_finite());
    assert!(diag.clip_fraction > 0.0 && diag.clip_fraction <= 1.0);
    assert!(diag.grad_norm > 0.0);
    assert!(diag.explained_variance.iter().all(|e| e.is_finite()));
    assert_eq!(diag.learning_rate, 1e-3);
    assert_eq!(diag.skipped_steps, 0);

    // target_kl stops early: a tiny threshold ends the update after its first epoch.
    cfg.target_kl = 1e-9;
    let d = ppo_update(&mut l, &b, &cfg, 1e-3, &mut rng);
    assert_eq!(d.epochs, 1);
}

#[test]
fn log_std_floor_holds_per_task_through_updates() {
    let mut cfg = small_config(2);
    cfg.log_std_min.stabilize = -0.5; // above init_log_std (-1.0): the floor must act
    let mut l = Learner::new(Arch::Mtrl, &cfg).unwrap();
    let b = rollout(&mut l, cfg.n_envs, cfg.rollout_steps, 5);
    let before = l.log_std();
    let mut rng = Rng::new(3);
    ppo_update(&mut l, &b, &cfg, 1e-2, &mut rng);
    let after = l.log_std();
    let s = TaskKind::Stabilize.index();
    assert!(
        after[s].iter().all(|&x| x >= -0.5),
        "stabilize {:?}",
        after[s]
    );
    // No floor (-20) for the others: they stay where the gradient takes them.
    let r = TaskKind::Racing.index();
    assert!(after[r].iter().all(|&x| x < -0.5), "racing {:?}", after[r]);
    assert_ne!(
        after[r], before[r],
        "racing's log-std moved with its gradient"
    );
}

/// The model card's phases resume with `config/experiments/*/train.toml`: each must load
/// under today's code and differ from `config/train.toml` only where its README says.
#[test]
fn experiment_train_configs_load_and_differ_only_where_documented() {
    let dir = config::default_config_dir().join("experiments");
    let shipped = config();
    let finetune: PpoConfig = config::load(&dir.join("finetune/train.toml")).unwrap();
    let mut expect = shipped.clone();
    expect.learning_rate = 6e-4;
    expect.log_std_min.stabilize = -20.0;
    assert_eq!(finetune, expect);
    let explore: PpoConfig = config::load(&dir.join("explore/train.toml")).unwrap();
    let mut expect = shipped.clone();
    expect.learning_rate = 1.5e-3;
    expect.log_std_min.stabilize = -1.6;
    assert_eq!(explore, expect);
    let side: PpoConfig = config::load(&dir.join("explore/train-lr2.5e-3.toml")).unwrap();
    expect.learning_rate = 2.5e-3;
    assert_eq!(side, expect);
    let robust: PpoConfig = config::load(&dir.join("robust/train.toml")).unwrap();
    let mut expect = shipped.clone();
    (expect.n_envs, expect.rollout_steps, expect.minibatch_size) = (128, 512, 16384);
    (expect.learning_rate, expect.critic_learning_rate) = (1e-5, Some(3e-4));
    (expect.target_kl, expect.init_log_std) = (0.01, -3.0);
    expect.log_std_min.stabilize = -1.6;
    assert_eq!(robust, expect);
    let joint: PpoConfig = config::load(&dir.join("one-track/train-joint-norm.toml")).unwrap();
    let mut expect = shipped.clone();
    expect.norm_per_task = false;
    assert_eq!(
        joint, expect,
        "the ablation's train.toml differs only in norm_per_task"
    );
}

#[test]
fn train_config_loads_and_bad_values_name_their_key() {
    let cfg = config();
    assert_eq!(cfg.rollout_size() % cfg.minibatch_size, 0);
    let text = std::fs::read_to_string(config::default_config_dir().join("train.toml")).unwrap();
    let line = format!("minibatch_size = {}", cfg.minibatch_size);
    assert!(text.contains(&line), "train.toml has `{line}`");
    let bad = text.replace(&line, "minibatch_size = 5000");
    let e: ConfigError = config::parse::<PpoConfig>(Path::new("train.toml"), &bad).unwrap_err();
    assert_eq!(e.key, "minibatch_size");
    assert!(e.message.contains("does not divide"), "{e}");
    let bad = text.replace("gamma = 0.99", "gamma = 1.5");
    let e = config::parse::<PpoConfig>(Path::new("train.toml"), &bad).unwrap_err();
    assert_eq!(e.key, "gamma");
    let floor = format!("stabilize = {:?}", cfg.log_std_min.stabilize);
    assert!(text.contains(&floor), "train.toml has `{floor}`");
    let bad = text.replace(&floor, "stabilize = 3.0");
    let e = config::parse::<PpoConfig>(Path::new("train.toml"), &bad).unwrap_err();
    assert_eq!(e.key, "log_std_min.stabilize", "{e}");
    assert!(
        text.contains("track = -20.0"),
        "train.toml has `track = -20.0`"
    );
    let bad = text.replace("track = -20.0", "hover = -20.0");
    let e = config::parse::<PpoConfig>(Path::new("train.toml"), &bad).unwrap_err();
    assert!(e.to_string().contains("track"), "{e}");
    let bad = text.replace("lr_schedule = \"linear\"", "lr_schedule = \"cosine\"");
    let e = config::parse::<PpoConfig>(Path::new("train.toml"), &bad).unwrap_err();
    assert!(e.to_string().contains("linear"), "{e}");
}

#[test]
fn sampled_actions_carry_their_log_prob_and_the_critic_value() {
    let mut l = perturbed_learner(Arch::Single, 2, 4);
    let n = 90;
    let obs = rows(n, &mut Rng::new(6));
    let (mut a, mut lp, mut v) = (
        vec![0.0f32; n * ACTION_DIM],
        vec![0.0f32; n],
        vec![0.0f32; n],
    );
    l.sample_actions(&obs, &mut Rng::new(1), &mut a, &mut lp, &mut v);
    let (mut m, mut v2) = (vec![0.0f32; n * ACTION_DIM], vec![0.0f32; n]);
    l.evaluate(&obs, &mut m, &mut v2);
    assert_eq!(v, v2);
    let mut total_dev = 0.0f64;
    for i in 0..n {
        let k = quadpilot::train::normalize::task_of_row(&obs[i * INPUT_WIDTH..]);
        let (ai, mi) = (
            &a[i * ACTION_DIM..(i + 1) * ACTION_DIM],
            &m[i * ACTION_DIM..(i + 1) * ACTION_DIM],
        );
        let want = gaussian::log_prob(ai, mi, l.net.log_std(k));
        assert!((lp[i] as f64 - want).abs() < 1e-5);
        total_dev += ai
            .iter()
            .zip(mi)
            .map(|(x, y)| ((x - y) as f64).abs())
            .sum::<f64>();
    }
    // Exploration noise is there: mean |deviation| = std sqrt(2 / pi) of a Gaussian.
    let std = (config().init_log_std).exp();
    let expected = std * (2.0 / std::f64::consts::PI).sqrt();
    let mean_dev = total_dev / (n * ACTION_DIM) as f64;
    assert!(
        (0.75 * expected..1.25 * expected).contains(&mean_dev),
        "{mean_dev} (expected about {expected})"
    );
    // Same generator state, same actions.
    let mut a2 = vec![0.0f32; n * ACTION_DIM];
    l.sample_actions(&obs, &mut Rng::new(1), &mut a2, &mut lp, &mut v);
    assert_eq!(a, a2);
}
