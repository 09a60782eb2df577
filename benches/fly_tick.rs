//! The cost of one `quadpilot fly` control tick, measured apart from sockets and scheduling:
//! `Pilot::tick` in the task phase (newest state -> gate -> observation -> controller ->
//! action map -> thrust curve -> setpoint -> log record) with the ONNX policy through tract and
//! with the classical controller. The real-time figures (latency, jitter, CPU, memory) are
//! `benches/fly_realtime.rs`.

use criterion::{criterion_group, criterion_main, Criterion};
use nalgebra::Vector3;
use quadpilot::control::{ClassicalConfig, ClassicalController, ClassicalMode, Controller};
use quadpilot::flightlog::TickSender;
use quadpilot::fly::config::{ControllerKind, FlyConfig};
use quadpilot::fly::pilot::{CommandReport, Inputs, Phase, Pilot, PilotSetup};
use quadpilot::fly::profile::{AutopilotStatus, Profile};
use quadpilot::fly::safety::{SafetyConfig, SafetyGate};
use quadpilot::link::hover_throttle::HoverThrottle;
use quadpilot::link::mavlink::modes::{FlightMode, Px4Mode};
use quadpilot::link::streams::Readiness;
use quadpilot::link::thrust_curve::ThrustCurve;
use quadpilot::operator::command;
use quadpilot::physics::{QuadState, QuadrotorFile};
use quadpilot::policy::network::ActorNetwork;
use quadpilot::policy::{
    export, Expectations, OnnxPolicy, PolicyController, PolicyMetadata, Provenance,
};
use quadpilot::tasks::TasksConfig;
use std::hint::black_box;

/// A pilot flown through the handshake and takeoff with synthetic inputs, now in the task.
fn pilot_in_task(controller: Box<dyn Controller>, kind: ControllerKind) -> (Pilot, f64) {
    let q = QuadrotorFile::load_default().unwrap();
    let tasks = TasksConfig::load_default().unwrap();
    let mut cfg = FlyConfig::default();
    cfg.controller = kind;
    cfg.stabilize_entry_s = 0.0;
    cfg.task_duration_s = 0.0;
    cfg.takeoff_settle_s = 0.1;
    let params = q.params();
    let mut fallback = ClassicalController::new(ClassicalConfig::load_default().unwrap(), &q);
    fallback.set_mode(ClassicalMode::Hover(None));
    let hover = HoverThrottle::new(
        cfg.hover_estimate,
        params.hover_thrust() / params.thrust_max(),
        0.0,
        params.hover_thrust(),
        params.gravity,
        0.0,
    );
    let mut pilot = Pilot::new(PilotSetup {
        cfg,
        profile: Profile::px4(),
        map: q.action_map(),
        curve: ThrustCurve::new(params.thrust_max(), 0.0),
        hover,
        gate: SafetyGate::new(SafetyConfig::default()),
        task_controller: controller,
        task_controller_kind: kind,
        fallback,
        track: tasks.track.clone(),
        period: 0.02,
    });
    let (_tx, rx) = command::channel(4);
    let mut log = TickSender::disabled();
    let mut t = 0.0;
    for _ in 0..2000 {
        let armed = matches!(pilot.phase(), Phase::Takeoff { .. } | Phase::Task { .. });
        let z = if armed { 2.0 } else { 0.0 };
        let mut s = QuadState::at_rest(Vector3::new(0.0, 0.0, z));
        s.t = t;
        let offboard = !matches!(pilot.phase(), Phase::Connecting | Phase::Streaming { .. });
        let ap = AutopilotStatus {
            armed: matches!(pilot.phase(), Phase::Arming { .. }) || armed,
            mode: Some(FlightMode::Px4(Px4Mode::Offboard)),
            offboard,
            mode_name: "OFFBOARD",
            t,
            link_t: t,
            system: 1,
            component: 1,
            streams: Readiness::Ready,
            state_period_s: 0.02,
        };
        pilot.tick(&inputs(t, s, ap), &rx, &mut log);
        if matches!(pilot.phase(), Phase::Task { .. }) {
            return (pilot, t);
        }
        t += 0.02;
    }
    panic!("never reached the task: {:?}", pilot.phase());
}

fn inputs(t: f64, s: QuadState, ap: AutopilotStatus) -> Inputs {
    Inputs {
        t,
        flight_t: t,
        state: Some(s),
        autopilot: ap,
        report: CommandReport::NONE,
        consecutive_overruns: 0,
        lateness_us: 0.0,
    }
}

fn tick(c: &mut Criterion) {
    let dir = std::env::temp_dir().join(format!("quadpilot-fly-tick-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let q = QuadrotorFile::load_default().unwrap();
    let net = ActorNetwork::random("mtrl", 1).unwrap();
    let path = dir.join("mtrl.onnx");
    export::write(
        &path,
        &net,
        &PolicyMetadata::new(&net, &q, Provenance::now("mtrl", 0, 1, "bench")),
    )
    .unwrap();
    let policy = OnnxPolicy::load(&path, &Expectations::for_vehicle(&q)).unwrap();
    let classical = {
        let mut c = ClassicalController::new(ClassicalConfig::load_default().unwrap(), &q);
        c.set_mode(ClassicalMode::FollowTask);
        c
    };
    let mut g = c.benchmark_group("fly_tick");
    for (name, ctl, kind) in [
        (
            "policy_mtrl",
            Box::new(PolicyController::new(policy)) as Box<dyn Controller>,
            ControllerKind::Policy,
        ),
        (
            "classical",
            Box::new(classical) as Box<dyn Controller>,
            ControllerKind::Classical,
        ),
    ] {
        let (mut pilot, t0) = pilot_in_task(ctl, kind);
        let (_tx, rx) = command::channel(4);
        let mut log = TickSender::disabled();
        let mut t = t0;
        g.bench_function(name, |b| {
            b.iter(|| {
                t += 0.02;
                let mut s = QuadState::at_rest(Vector3::new(0.1, -0.2, 2.0));
                s.t = t;
                let ap = AutopilotStatus {
                    armed: true,
                    mode: Some(FlightMode::Px4(Px4Mode::Offboard)),
                    offboard: true,
                    mode_name: "OFFBOARD",
                    t,
                    link_t: t,
                    system: 1,
                    component: 1,
                    streams: Readiness::Ready,
                    state_period_s: 0.02,
                };
                black_box(pilot.tick(black_box(&inputs(t, s, ap)), &rx, &mut log))
            })
        });
        assert!(
            matches!(pilot.phase(), Phase::Task { .. }),
            "{:?}",
            pilot.phase()
        );
    }
    g.finish();
    let _ = std::fs::remove_dir_all(&dir);
}

criterion_group!(benches, tick);
criterion_main!(benches);
