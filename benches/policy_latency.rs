//! Policy latency through tract: one batch-1 `OnnxPolicy::act` on the control path, for the
//! paper's `mtrl` network and the largest (`single`) one, plus the reference scalar forward pass
//! for scale. The median is the figure (criterion's `estimates.json`, `median`); the control
//! period is 20 ms at 50 Hz, so anything under a millisecond leaves the loop idle.

use criterion::{criterion_group, criterion_main, Criterion};
use quadpilot::physics::QuadrotorFile;
use quadpilot::policy::network::{pack_input, ActorNetwork, INPUT_WIDTH, SHARED_OBS};
use quadpilot::policy::{export, Expectations, OnnxPolicy, PolicyMetadata, Provenance};
use quadpilot::tasks::TaskKind;
use std::hint::black_box;

fn load(arch: &str, dir: &std::path::Path) -> (ActorNetwork, OnnxPolicy) {
    let q = QuadrotorFile::load_default().expect("config/quadrotor.toml");
    let net = ActorNetwork::random(arch, 1).expect("architecture");
    let meta = PolicyMetadata::new(&net, &q, Provenance::now(arch, 0, 1, "bench"));
    let path = dir.join(format!("{arch}.onnx"));
    export::write(&path, &net, &meta).expect("export");
    let policy = OnnxPolicy::load(&path, &Expectations::for_vehicle(&q)).expect("load");
    (net, policy)
}

fn row() -> [f32; INPUT_WIDTH] {
    let obs: Vec<f32> = (0..SHARED_OBS + TaskKind::Racing.obs_dim())
        .map(|i| ((i as f32) * 0.37).sin())
        .collect();
    let mut row = [0.0; INPUT_WIDTH];
    pack_input(TaskKind::Racing.index(), &obs, &mut row);
    row
}

fn latency(c: &mut Criterion) {
    let dir = tempfile::tempdir().expect("temp dir");
    let row = row();
    let mut g = c.benchmark_group("policy_act_batch1");
    for arch in ["mtrl", "single"] {
        let (net, mut policy) = load(arch, dir.path());
        g.bench_function(format!("tract_{arch}"), |b| {
            b.iter(|| policy.act(black_box(&row)).expect("act"))
        });
        g.bench_function(format!("reference_forward_{arch}"), |b| {
            b.iter(|| net.forward(black_box(&row)))
        });
    }
    g.finish();
}

criterion_group!(benches, latency);
criterion_main!(benches);
