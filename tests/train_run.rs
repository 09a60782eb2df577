//! A real (small) training run: PPO on the stabilize task from the curriculum's easy start
//! (initial speeds up to 2 m/s) must raise the deterministic policy's evaluated return clearly
//! above the untrained policy's, with a fixed seed; and its exported ONNX file must load
//! through the production loader and act like the trained engine.

use quadpilot::physics::QuadrotorFile;
use quadpilot::policy::network::{pack_input, INPUT_WIDTH};
use quadpilot::policy::{Expectations, OnnxPolicy};
use quadpilot::tasks::TaskKind;
use quadpilot::train::run::{evaluate_deterministic, new_learner, train, Args, Setup};
use std::path::PathBuf;

/// `train` arguments for a run of `samples` on `tasks` into `out`, with the shipped configs.
fn args(tasks: &[TaskKind], samples: u64, seed: u64, out: &std::path::Path) -> Args {
    Args {
        tasks: tasks.to_vec(),
        arch: "mtrl".parse().unwrap(),
        samples,
        seed: Some(seed),
        out: out.to_path_buf(),
        config: Some(PathBuf::from(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/config/train.toml"
        ))),
        config_dir: Some(PathBuf::from(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/config"
        ))),
        resume: false,
        quiet: true,
        snapshot_every: None,
        threads: None,
        init_policy: None,
        critic_warmup: 0,
    }
}

#[test]
fn stabilize_training_improves_the_evaluated_return() {
    let out = std::env::temp_dir().join(format!("quadpilot-train-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&out);
    let args = args(&[TaskKind::Stabilize], 400_000, 3, &out);
    let mut setup = Setup::load(&args).unwrap();
    setup.ppo.n_envs = 256;
    setup.ppo.rollout_steps = 64;
    setup.ppo.minibatch_size = 4096;
    setup.ppo.checkpoint_interval = 0;
    setup.ppo.eval_interval = 0;
    // More exploration than the long runs' default: 400k samples is a short run.
    setup.ppo.init_log_std = -0.5;
    // The paper's stabilize coefficients: on this short run they teach levelling out and
    // braking sooner than the shipped ones, which are tuned for the 40M-sample runs.
    setup.tasks_cfg.file.stabilize.height = -2e-3;
    setup.tasks_cfg.file.stabilize.velocity = -4e-5;
    // The easy start distribution is the curriculum's first levels (2 m/s at 0 samples, 2.9 m/s
    // at 400k).
    let mut untrained = new_learner(args.arch, &setup).unwrap();
    let before =
        evaluate_deterministic(&mut untrained, &setup, TaskKind::Stabilize, 64, 400, 11, 0);
    let outcome = train(&args, &[TaskKind::Stabilize], &setup, "test").unwrap();
    let mut learner = outcome.learner;
    let after = evaluate_deterministic(&mut learner, &setup, TaskKind::Stabilize, 64, 400, 11, 0);
    eprintln!("deterministic policy on 64 easy starts: untrained {before:?}, trained {after:?}");
    // The untrained policy crashes from most of these starts (-10); training must earn
    // clearly more (hovering pays +10 a step).
    assert!(
        after.mean_return > before.mean_return + 5.0,
        "training did not improve the evaluated return enough: {before:?} -> {after:?}"
    );

    // The exported file flies like the engine.
    let vehicle = QuadrotorFile::load_default().unwrap();
    let mut policy =
        OnnxPolicy::load(&outcome.policy, &Expectations::for_vehicle(&vehicle)).unwrap();
    assert_eq!(policy.metadata().provenance.samples, outcome.samples);
    let mut row = [0.0f32; INPUT_WIDTH];
    let obs: Vec<f32> = (0..23).map(|i| ((i * 7 % 11) as f32 - 5.0) * 0.3).collect();
    pack_input(TaskKind::Stabilize.index(), &obs, &mut row);
    let mut mean = [0.0f32; 4];
    learner.act_deterministic(&row, &mut mean);
    let a = policy.act(&row).unwrap();
    for k in 0..4 {
        assert!(
            (a[k] - mean[k]).abs() < 1e-5,
            "tract {a:?} vs engine {mean:?}"
        );
    }
    assert!(out.join("train.jsonl").exists() && out.join("checkpoint.bin").exists());

    // Every update logged CleanRL's diagnostics, and the return curves plot from the log.
    let log = std::fs::read_to_string(out.join("train.jsonl")).unwrap();
    let last: serde_json::Value = serde_json::from_str(log.lines().last().unwrap()).unwrap();
    for k in [
        "approx_kl",
        "clip_fraction",
        "entropy",
        "learning_rate",
        "sps",
    ] {
        assert!(last[k].as_f64().is_some(), "log lacks {k}: {last}");
    }
    assert!(last["tasks"]["stabilize"]["explained_variance"]
        .as_f64()
        .is_some());
    let png = out.join("returns.png");
    let status = std::process::Command::new(env!("CARGO_BIN_EXE_quadpilot"))
        .args(["plot", "training"])
        .arg(&out)
        .arg("--out")
        .arg(&png)
        .status()
        .unwrap();
    assert!(status.success());
    assert_eq!(&std::fs::read(&png).unwrap()[1..4], b"PNG");
}

#[test]
fn training_is_deterministic_for_a_seed() {
    let run = |name: &str| {
        let out = std::env::temp_dir().join(format!("quadpilot-det-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&out);
        let args = args(&TaskKind::LEARNED, 2 * 64 * 32, 9, &out);
        let mut setup = Setup::load(&args).unwrap();
        setup.ppo.n_envs = 64;
        setup.ppo.rollout_steps = 32;
        setup.ppo.minibatch_size = 512;
        let o = train(&args, &TaskKind::LEARNED, &setup, "test").unwrap();
        (
            o.learner.net.params.clone(),
            std::fs::read(o.policy).unwrap(),
        )
    };
    let (a, fa) = run("a");
    let (b, fb) = run("b");
    assert_eq!(
        a, b,
        "same seed, same thread count: parameters must be identical"
    );
    assert!(fa.len() > 1000 && fb.len() > 1000);
}

/// `[[schedule]]`: a phase's keys take over from its sample count on (the log says so, the
/// learning rate changes there) and the policy file records the settings and schedule it was
/// trained with.
#[test]
fn a_scheduled_phase_takes_over_and_the_policy_records_it() {
    let out = std::env::temp_dir().join(format!("quadpilot-sched-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&out);
    let args = args(&TaskKind::LEARNED, 4 * 64 * 32, 5, &out);
    let mut setup = Setup::load(&args).unwrap();
    setup.ppo.n_envs = 64;
    setup.ppo.rollout_steps = 32;
    setup.ppo.minibatch_size = 512;
    setup.ppo.lr_schedule = quadpilot::train::ppo_config::LrSchedule::Constant;
    setup.ppo.schedule = vec![quadpilot::train::ppo_config::SchedulePhase {
        at: "4096".into(),
        learning_rate: Some(1e-4),
        ent_coef: None,
        clip_coef: None,
        epochs: Some(2),
        target_kl: None,
        log_std_min: None,
    }];
    let o = train(&args, &TaskKind::LEARNED, &setup, "test").unwrap();
    let log = std::fs::read_to_string(out.join("train.jsonl")).unwrap();
    let lines: Vec<serde_json::Value> = log
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    let lr: Vec<(u64, f64, u64)> = lines
        .iter()
        .map(|l| {
            (
                l["samples"].as_u64().unwrap(),
                l["learning_rate"].as_f64().unwrap(),
                l["epochs"].as_u64().unwrap(),
            )
        })
        .collect();
    // The update after 2048 samples is before the phase, the ones after 4096 in it.
    assert_eq!(
        (lr[0].1, lr[0].2),
        (setup.ppo.learning_rate, setup.ppo.epochs as u64),
        "{lr:?}"
    );
    assert!(
        lr[2..].iter().all(|&(_, r, e)| r == 1e-4 && e <= 2),
        "{lr:?}"
    );
    let vehicle = QuadrotorFile::load_default().unwrap();
    let policy = OnnxPolicy::load(&o.policy, &Expectations::for_vehicle(&vehicle)).unwrap();
    let training = policy
        .metadata()
        .provenance
        .training
        .clone()
        .expect("recorded");
    let t: serde_json::Value = serde_json::from_str(&training).unwrap();
    assert_eq!(t["schedule"][0]["at"], "4096");
    assert_eq!(t["schedule"][0]["learning_rate"], 1e-4);
    assert_eq!(t["n_envs"], 64);
}

/// `--init-policy`: a run starts from the shipped policy's actor and normalisers. With the
/// critic warm-up covering the whole run, the policy it writes flies exactly as the file it
/// started from (the actor and normalisers held, only the critics learned); after the
/// warm-up the policy moves. A file of another architecture is refused with both names.
#[test]
fn init_policy_starts_from_the_file_and_the_warm_up_holds_it() {
    let shipped = PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/policies/mtrl.onnx"));
    let vehicle = QuadrotorFile::load_default().unwrap();
    let expect = Expectations::for_vehicle(&vehicle);
    let run = |warmup: u64, tag: &str| {
        let out = std::env::temp_dir().join(format!("quadpilot-init-{tag}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&out);
        let mut args = args(&TaskKind::LEARNED, 2 * 64 * 32, 7, &out);
        args.init_policy = Some(shipped.clone());
        args.critic_warmup = warmup;
        let mut setup = Setup::load(&args).unwrap();
        setup.ppo.n_envs = 64;
        setup.ppo.rollout_steps = 32;
        setup.ppo.minibatch_size = 512;
        setup.ppo.init_log_std = -3.0;
        let o = train(&args, &TaskKind::LEARNED, &setup, "test").unwrap();
        OnnxPolicy::load(&o.policy, &expect).unwrap()
    };
    let mut original = OnnxPolicy::load(&shipped, &expect).unwrap();
    let mut held = run(u64::MAX / 2, "held");
    let mut moved = run(0, "moved");
    let mut rng = quadpilot::train::init::Rng::new(3);
    let (mut same, mut differ) = (0.0f32, 0.0f32);
    for i in 0..64 {
        let task = i % 3;
        let d = TaskKind::LEARNED[task].obs_dim();
        let obs: Vec<f32> = (0..19 + d).map(|_| rng.normal() as f32).collect();
        let mut row = [0.0f32; INPUT_WIDTH];
        pack_input(task, &obs, &mut row);
        let a = original.act(&row).unwrap();
        let b = held.act(&row).unwrap();
        let c = moved.act(&row).unwrap();
        for j in 0..4 {
            same = same.max((a[j] - b[j]).abs());
            differ = differ.max((a[j] - c[j]).abs());
        }
    }
    assert!(
        same < 1e-6,
        "held through the warm-up, yet {same} off the file"
    );
    assert!(
        differ > 1e-4,
        "without a warm-up the policy learns ({differ})"
    );

    // The critics learn at the full rate through the warm-up and after it; the optimiser
    // restarts and the policy's rate ramps from 0 over as many samples again.
    let out = std::env::temp_dir().join(format!("quadpilot-init-ramp-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&out);
    let mut a = args(&TaskKind::LEARNED, 5 * 64 * 32, 7, &out);
    a.init_policy = Some(shipped.clone());
    a.critic_warmup = 2 * 64 * 32;
    let mut setup = Setup::load(&a).unwrap();
    (
        setup.ppo.n_envs,
        setup.ppo.rollout_steps,
        setup.ppo.minibatch_size,
    ) = (64, 32, 512);
    setup.ppo.lr_schedule = quadpilot::train::ppo_config::LrSchedule::Constant;
    train(&a, &TaskKind::LEARNED, &setup, "test").unwrap();
    let log = std::fs::read_to_string(out.join("train.jsonl")).unwrap();
    let first: serde_json::Value = serde_json::from_str(log.lines().next().unwrap()).unwrap();
    let level = first["tasks"]["stabilize"]["curriculum"].as_f64().unwrap();
    assert!(
        level >= 19.9,
        "the curricula continue from the file's 245M samples (their maxima, 20 m/s), not from \
         their first level (2 m/s): {level}"
    );
    let lr: Vec<f64> = std::fs::read_to_string(out.join("train.jsonl"))
        .unwrap()
        .lines()
        .map(|l| {
            serde_json::from_str::<serde_json::Value>(l).unwrap()["learning_rate"]
                .as_f64()
                .unwrap()
        })
        .collect();
    let full = setup.ppo.learning_rate;
    assert_eq!(lr.len(), 5, "{lr:?}");
    assert!(
        lr[..2].iter().all(|&r| (r - full).abs() < 1e-12),
        "warm-up at the full rate: {lr:?}"
    );
    assert_eq!(lr[2], 0.0, "the ramp starts at 0: {lr:?}");
    assert!(
        (lr[3] - 0.5 * full).abs() < 1e-12 && (lr[4] - full).abs() < 1e-12,
        "{lr:?}"
    );
    // The critics' rate does not ramp: it is logged where it differs from the policy's.
    let critic: Vec<Option<f64>> = log
        .lines()
        .map(|l| {
            serde_json::from_str::<serde_json::Value>(l).unwrap()["critic_learning_rate"].as_f64()
        })
        .collect();
    assert_eq!(
        critic,
        [None, None, Some(full), Some(full), None],
        "{critic:?}"
    );

    let out = std::env::temp_dir().join(format!("quadpilot-init-arch-{}", std::process::id()));
    let mut args = args(&TaskKind::LEARNED, 64 * 32, 7, &out);
    args.arch = "single".parse().unwrap();
    args.init_policy = Some(shipped);
    let setup = Setup::load(&args).unwrap();
    let err = format!(
        "{:#}",
        train(&args, &TaskKind::LEARNED, &setup, "test")
            .err()
            .unwrap()
    );
    assert!(err.contains("mtrl") && err.contains("single"), "{err}");
}
