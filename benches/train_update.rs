//! Training engine throughput (issue 4): samples per second of one PPO update step — forward
//! through actor and critics, backward, global-norm clip, Adam — on a minibatch of 8192 rows
//! mixing the three tasks, `mtrl` architecture, 2 threads; and the actor forward pass at batch
//! 4096 (the rollout's policy evaluation). Goal: update step >= 55,000 samples/s on the
//! project's 2-core machine.
//!
//! FLOP rate: the shared notes count 1.235 MFLOP of matrix products per sample for the update
//! step and 0.267 MFLOP for the actor forward; GFLOP/s = samples/s x that / 1e9 (printed at the
//! end of each benchmark group).
//!
//! The ceiling those rates are measured against (`dense ceiling` below): the three products of
//! the engine's widest layer (256 -> 256, a dense layer's forward, weight gradient and input
//! gradient) on chunks of the engine's 512 rows, one chunk per thread on both threads, with
//! nothing else between them. No elementwise pass, no gather, no loss: what the matrix
//! products alone reach on this machine, so the update step's GFLOP/s reads as a share of it.

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use quadpilot::policy::network::{pack_input, ACTION_DIM, INPUT_WIDTH, SHARED_OBS};
use quadpilot::tasks::TaskKind;
use quadpilot::train::engine::{Batch, Learner};
use quadpilot::train::init::Rng;
use quadpilot::train::net::Arch;
use quadpilot::train::ppo::PpoConfig;
use std::hint::black_box;
use std::time::Instant;

const MINIBATCH: usize = 8192;
const FORWARD_BATCH: usize = 4096;
const THREADS: usize = 2;
const UPDATE_MFLOP: f64 = 1.235;
const FORWARD_MFLOP: f64 = 0.267;

fn config() -> PpoConfig {
    let text = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/config/train.toml"))
        .expect("config/train.toml");
    let mut cfg: PpoConfig =
        quadpilot::config::parse(std::path::Path::new("config/train.toml"), &text).expect("valid");
    cfg.threads = THREADS;
    cfg
}

/// Input rows of all three tasks (in an interleaved order, as a rollout stores them).
fn rows(n: usize, rng: &mut Rng) -> Vec<f32> {
    let mut out = Vec::with_capacity(n * INPUT_WIDTH);
    for i in 0..n {
        let task = i % 3;
        let d = TaskKind::LEARNED[task].obs_dim();
        let obs: Vec<f32> = (0..SHARED_OBS + d).map(|_| rng.normal() as f32).collect();
        let mut row = [0.0f32; INPUT_WIDTH];
        pack_input(task, &obs, &mut row);
        out.extend_from_slice(&row);
    }
    out
}

struct Data {
    obs: Vec<f32>,
    actions: Vec<f32>,
    logprobs: Vec<f32>,
    advantages: Vec<f32>,
    returns: Vec<f32>,
    values: Vec<f32>,
}

fn data(learner: &mut Learner, n: usize) -> Data {
    let mut rng = Rng::new(11);
    let obs = rows(n, &mut rng);
    let mut means = vec![0.0f32; n * ACTION_DIM];
    let mut values = vec![0.0f32; n];
    learner.evaluate(&obs, &mut means, &mut values);
    let actions: Vec<f32> = means
        .iter()
        .map(|m| m + 0.5 * rng.normal() as f32)
        .collect();
    Data {
        obs,
        actions,
        logprobs: (0..n).map(|_| -3.0 + 0.1 * rng.normal() as f32).collect(),
        advantages: (0..n).map(|_| rng.normal() as f32).collect(),
        returns: (0..n).map(|_| rng.normal() as f32).collect(),
        values,
    }
}

fn report(name: &str, samples: usize, mflop: f64, mut step: impl FnMut()) {
    // A plain timing next to criterion's, to print GFLOP/s in one place.
    for _ in 0..3 {
        step();
    }
    let reps = 20;
    let t = Instant::now();
    for _ in 0..reps {
        step();
    }
    let per = t.elapsed().as_secs_f64() / reps as f64;
    let sps = samples as f64 / per;
    println!(
        "{name}: {sps:.0} samples/s, {:.1} GFLOP/s ({:.2} ms per call)",
        sps * mflop / 1e3,
        per * 1e3
    );
}

fn update_step(c: &mut Criterion) {
    let cfg = config();
    let mut learner = Learner::new(Arch::Mtrl, &cfg).expect("learner");
    let d = data(&mut learner, MINIBATCH);
    let idx: Vec<u32> = (0..MINIBATCH as u32).collect();
    let coefs = cfg.loss_coefs();
    let mut step = || {
        let batch = Batch {
            obs: &d.obs,
            actions: &d.actions,
            logprobs: &d.logprobs,
            advantages: &d.advantages,
            returns: &d.returns,
            values: &d.values,
        };
        black_box(learner.loss_and_grad(&batch, &idx, &coefs, true));
        // A tiny learning rate keeps the network (and so the work) the same across iterations.
        black_box(learner.apply_gradient(1e-9.into(), cfg.max_grad_norm as f32));
    };
    report(
        "ppo update step, mtrl, minibatch 8192, 2 threads",
        MINIBATCH,
        UPDATE_MFLOP,
        &mut step,
    );
    let mut g = c.benchmark_group("train");
    g.throughput(Throughput::Elements(MINIBATCH as u64));
    g.sample_size(20);
    g.bench_function("ppo_update_mtrl_8192_2_threads", |b| b.iter(&mut step));
    g.finish();
}

fn actor_forward(c: &mut Criterion) {
    let cfg = config();
    let mut learner = Learner::new(Arch::Mtrl, &cfg).expect("learner");
    let obs = rows(FORWARD_BATCH, &mut Rng::new(5));
    let mut means = vec![0.0f32; FORWARD_BATCH * ACTION_DIM];
    let mut step = || learner.act_deterministic(black_box(&obs), &mut means);
    report(
        "actor forward, mtrl, batch 4096, 2 threads",
        FORWARD_BATCH,
        FORWARD_MFLOP,
        &mut step,
    );
    let mut g = c.benchmark_group("train");
    g.throughput(Throughput::Elements(FORWARD_BATCH as u64));
    g.bench_function("actor_forward_mtrl_4096_2_threads", |b| b.iter(&mut step));
    g.finish();
}

/// The three products of a 256 -> 256 dense layer on a chunk of `CHUNK_ROWS` rows, on each of
/// `THREADS` threads at once.
fn dense_ceiling(c: &mut Criterion) {
    use quadpilot::train::engine::CHUNK_ROWS;
    use quadpilot::train::matmul::{forward, input_grad, weight_grad, View, ViewMut};
    const W: usize = 256;
    struct Lane {
        x: Vec<f32>,
        y: Vec<f32>,
        dz: Vec<f32>,
        dx: Vec<f32>,
        weight: Vec<f32>,
        dweight: Vec<f32>,
    }
    let mut rng = Rng::new(3);
    let mut fill = |n: usize| -> Vec<f32> { (0..n).map(|_| rng.normal() as f32).collect() };
    let mut lanes: Vec<Lane> = (0..THREADS)
        .map(|_| Lane {
            x: fill(CHUNK_ROWS * W),
            y: vec![0.0; CHUNK_ROWS * W],
            dz: fill(CHUNK_ROWS * W),
            dx: vec![0.0; CHUNK_ROWS * W],
            weight: fill(W * W),
            dweight: vec![0.0; W * W],
        })
        .collect();
    let one = |l: &mut Lane| {
        forward(
            ViewMut::new(&mut l.y, CHUNK_ROWS, W),
            View::new(&l.x, CHUNK_ROWS, W),
            &l.weight,
            W,
        );
        weight_grad(
            &mut l.dweight,
            View::new(&l.dz, CHUNK_ROWS, W),
            View::new(&l.x, CHUNK_ROWS, W),
        );
        input_grad(
            ViewMut::new(&mut l.dx, CHUNK_ROWS, W),
            View::new(&l.dz, CHUNK_ROWS, W),
            &l.weight,
            W,
            0,
            false,
        );
    };
    // 16 chunks per thread per call, so thread start-up is a small part of each call.
    let mut step = || {
        std::thread::scope(|s| {
            for l in lanes.iter_mut() {
                s.spawn(move || {
                    for _ in 0..16 {
                        one(black_box(l));
                    }
                });
            }
        })
    };
    let rows = THREADS * 16 * CHUNK_ROWS;
    // 3 products x 2 FLOP per multiply-add x W x W per row.
    let mflop = 3.0 * 2.0 * (W * W) as f64 / 1e6;
    report(
        "dense ceiling, 256 -> 256 forward + both gradients, 512-row chunks, 2 threads",
        rows,
        mflop,
        &mut step,
    );
    let mut g = c.benchmark_group("train");
    g.throughput(Throughput::Elements(rows as u64));
    g.sample_size(20);
    g.bench_function("dense_ceiling_256_2_threads", |b| b.iter(&mut step));
    g.finish();
}

criterion_group!(benches, update_step, actor_forward, dense_ceiling);
criterion_main!(benches);
