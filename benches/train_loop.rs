//! The full training loop, rollout + update, as `quadpilot train` runs it: mtrl on racing +
//! stabilize + track with `config/train.toml` (512 envs x 64 steps = 32,768 samples per
//! update, 5 epochs), reported as samples/s. The 40M-sample run of the paper takes
//! 40e6 / (this figure) seconds.

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use quadpilot::tasks::TaskKind;
use quadpilot::train::run::{train, Args, Setup};
use std::path::PathBuf;

fn full_loop(c: &mut Criterion) {
    let out = std::env::temp_dir().join(format!("quadpilot-bench-train-{}", std::process::id()));
    let mut args = Args {
        tasks: TaskKind::LEARNED.to_vec(),
        arch: "mtrl".parse().unwrap(),
        samples: 0,
        seed: Some(1),
        out,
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
    };
    let mut setup = Setup::load(&args).unwrap();
    setup.ppo.checkpoint_interval = 0;
    let per_update = setup.ppo.rollout_size() as u64;
    // two updates per iteration: the first rollout's cost is not special
    args.samples = 2 * per_update;
    let mut g = c.benchmark_group("train");
    g.sample_size(10);
    g.throughput(Throughput::Elements(args.samples));
    g.bench_function("full_loop_mtrl_3_tasks_2_updates", |b| {
        b.iter(|| train(&args, &TaskKind::LEARNED, &setup, "bench").unwrap())
    });
    g.finish();
}

criterion_group!(benches, full_loop);
criterion_main!(benches);
