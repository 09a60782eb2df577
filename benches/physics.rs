//! Physics throughput: vehicle sub-steps per second for the batch stepper (one thread = per
//! core, and all cores) and for the single-vehicle `f64` path, same process, same model.
//! Goal (issue 2): at least 20 million vehicle sub-steps per second per core for the batch.

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use quadpilot::physics::batch::BatchSim;
use quadpilot::physics::model::{self, Actuation, Command, VehicleParams};
use quadpilot::physics::Quadrotor;
use std::hint::black_box;

const VEHICLES: usize = 4096;
const SUBSTEPS: usize = 20;

fn batch(c: &mut Criterion, threads: usize) {
    let params = VehicleParams::paper();
    let mut sim = BatchSim::new(params.clone(), VEHICLES, threads);
    for i in 0..VEHICLES {
        let k = i as f64 / VEHICLES as f64;
        sim.set_command(
            i,
            &Command {
                thrust: params.hover_thrust() * (0.9 + 0.2 * k),
                rates: [0.5 * k, -0.3 * k, 0.1],
            },
        );
    }
    let mut g = c.benchmark_group("physics");
    g.throughput(Throughput::Elements((VEHICLES * SUBSTEPS) as u64));
    g.bench_function(
        format!("batch_{VEHICLES}_vehicles_{threads}_threads"),
        |b| b.iter(|| sim.advance(black_box(SUBSTEPS))),
    );
    g.finish();
}

fn batch_one_core(c: &mut Criterion) {
    batch(c, 1);
}

fn batch_all_cores(c: &mut Criterion) {
    batch(c, 0);
}

fn single(c: &mut Criterion) {
    let params = VehicleParams::paper();
    let mut quad = Quadrotor::hovering_at(params.clone(), [0.0, 0.0, 5.0]);
    let act = Actuation::Rates(Command {
        thrust: params.hover_thrust(),
        rates: [0.3, -0.2, 0.1],
    });
    let mut g = c.benchmark_group("physics");
    g.throughput(Throughput::Elements(SUBSTEPS as u64));
    // The vehicle's coefficients built once, as `Quadrotor::advance` does.
    let k = model::Coefficients::of(&quad.params);
    g.bench_function("single_vehicle_f64", |b| {
        b.iter(|| {
            for _ in 0..SUBSTEPS {
                model::substep_with(&quad.params, &k, black_box(&mut quad.body), &act);
            }
        })
    });
    g.finish();
}

criterion_group!(benches, batch_one_core, batch_all_cores, single);
criterion_main!(benches);
