//! Rollout side of training without the network: environment steps per second of
//! `tasks::VecEnv` with 1024 environments over the three tasks (task logic, rewards,
//! auto-resets, the batched physics and the policy input rows), on one thread and on all cores.

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use quadpilot::physics::QuadrotorFile;
use quadpilot::policy::network::INPUT_WIDTH;
use quadpilot::tasks::{StepOut, TaskKind, TasksConfig, VecEnv};
use std::hint::black_box;

const ENVS: usize = 1024;

fn vec_env(c: &mut Criterion, threads: usize) {
    let tasks = TasksConfig::load_default().expect("config/tasks.toml");
    let vehicle = QuadrotorFile::load_default().expect("config/quadrotor.toml");
    let mut env = VecEnv::new(&tasks, &vehicle, &TaskKind::LEARNED, ENVS, 1, threads);
    let mut out = StepOut::new(ENVS);
    let mut rows = vec![0.0f32; ENVS * INPUT_WIDTH];
    // Near-hover actions that differ per environment, so episodes run their course and end
    // (crashes, timeouts) at a realistic rate.
    let actions: Vec<[f32; 4]> = (0..ENVS)
        .map(|i| {
            let k = i as f32 / ENVS as f32;
            [
                -0.62 + 0.08 * (k - 0.5),
                0.3 * (k - 0.5),
                -0.2 * (k - 0.5),
                0.1,
            ]
        })
        .collect();
    let mut g = c.benchmark_group("vec_env");
    g.throughput(Throughput::Elements(ENVS as u64));
    g.bench_function(format!("step_observe_{ENVS}_envs_{threads}_threads"), |b| {
        b.iter(|| {
            env.step(black_box(&actions), &mut out);
            env.observe(&mut rows);
            black_box(&rows);
        })
    });
    g.finish();
}

fn one_thread(c: &mut Criterion) {
    vec_env(c, 1);
}

fn all_cores(c: &mut Criterion) {
    vec_env(c, 0);
}

criterion_group!(benches, one_thread, all_cores);
criterion_main!(benches);
