//! Issue 3 acceptance, evaluation side: the classical controller's hover, stabilize and
//! landing in the evaluation protocol, the failsafe properties of its `act`, and the
//! `quadpilot eval` / `quadpilot plot` command lines (real processes).

use nalgebra::{UnitQuaternion, Vector3};
use proptest::prelude::*;
use quadpilot::control::{
    ClassicalConfig, ClassicalController, ClassicalMode, ControlInput, Controller,
};
use quadpilot::eval::{self, EvalSetup, EvalTask, FlightTrace};
use quadpilot::physics::{QuadState, Quadrotor};
use quadpilot::tasks::episode::initial_body;
use quadpilot::tasks::{TaskContext, TaskKind, TasksConfig};
use std::path::PathBuf;
use std::process::Command;
use std::sync::Arc;

fn setup() -> (EvalSetup, ClassicalConfig) {
    eval::load_setup(None, None).expect("config directory")
}

fn classical() -> (EvalSetup, ClassicalController) {
    let (s, c) = setup();
    let ctrl = ClassicalController::new(c, &s.vehicle);
    (s, ctrl)
}

#[test]
fn hover_from_rest_holds_within_10cm_for_30s_with_sensor_noise() {
    let (mut s, c) = setup();
    // The configured sensor noise switched on: the controller sees a noisy state.
    s.vehicle.sensors.noise = true;
    let mut ctrl = ClassicalController::new(c, &s.vehicle);
    assert_eq!(s.tasks.file.hover.duration_s, 30.0);
    let m = eval::evaluate_hover(&s, &mut ctrl, 8, 3, None);
    let err = m.max_position_error_m.expect("hover error");
    assert_eq!(m.success_rate, 1.0, "{m:?}");
    eprintln!("hover with sensor noise: largest error {err} m");
    assert!(err < 0.1 && err > 0.0, "largest error {err} m");
}

#[test]
fn stabilize_protocol_ends_hovering_in_every_episode() {
    let (s, mut ctrl) = classical();
    let m = eval::evaluate_learned(&s, &mut ctrl, TaskKind::Stabilize, 64, 1, None);
    assert_eq!(m.success_rate, 1.0, "{m:?}");
    assert_eq!(m.crash_rate, 0.0);
    let (h, f) = (m.t_half_s.unwrap(), m.t_full_s.unwrap());
    assert!(
        h > 0.05 && h < f && f < s.tasks.file.stabilize.episode_s,
        "t_half {h}, t_full {f}"
    );
}

#[test]
fn a_degraded_link_slows_the_classical_stabilize_but_it_still_hovers() {
    // The eval link is live: 3 steps (60 ms) late and 20 % lost costs time to hover, and the
    // failsafe's controller still ends every episode hovering through it.
    let (mut s, mut ctrl) = classical();
    let clean = eval::evaluate_learned(&s, &mut ctrl, TaskKind::Stabilize, 16, 1, None);
    s.link = EvalSetup::degraded_link(3, 0.2);
    let bad = eval::evaluate_learned(&s, &mut ctrl, TaskKind::Stabilize, 16, 1, None);
    assert_eq!(bad.success_rate, 1.0, "{bad:?}");
    assert_eq!(bad.crash_rate, 0.0, "{bad:?}");
    let (tc, tb) = (clean.t_full_s.unwrap(), bad.t_full_s.unwrap());
    assert!(tb > tc, "t_full clean {tc}, degraded {tb}");
}

#[test]
fn landing_touches_down_below_half_a_metre_per_second() {
    let (s, mut ctrl) = classical();
    let m = eval::evaluate_land(&s, &mut ctrl, 16, 1, None);
    assert_eq!(m.success_rate, 1.0, "{m:?}");
    let vmax = m.max_touchdown_speed_mps.unwrap();
    assert!(vmax < 0.5 && vmax > 0.05, "touchdown at {vmax} m/s");
}

/// Fly the controller's land mode at 50 Hz until the vehicle reaches the ground (or `steps`
/// run out), calling `each` on every state before the controller acts; the last action.
fn land_until_ground(
    ctrl: &mut ClassicalController,
    quad: &mut Quadrotor,
    map: &quadpilot::physics::ActionMap,
    steps: usize,
    mut each: impl FnMut(&QuadState, &ClassicalController),
) -> [f32; 4] {
    let ctx = TaskContext::Stabilize { z_d: 0.0 };
    let mut a_prev = ctrl.hover_action();
    for _ in 0..steps {
        let st = quad.state();
        if st.p.z <= 0.0 {
            break;
        }
        each(&st, ctrl);
        let a = ctrl.act(&ControlInput {
            state: &st,
            task: &ctx,
            a_prev,
        });
        quad.step(&map.command(&a), 0.02);
        a_prev = a;
    }
    a_prev
}

#[test]
fn land_mode_detects_touchdown_and_idles() {
    let (s, mut ctrl) = classical();
    let params = s.vehicle.params();
    let map = s.vehicle.action_map();
    let mut quad = Quadrotor::hovering_at(params.clone(), [1.0, -1.0, 2.0]);
    let ctx = TaskContext::Stabilize { z_d: 0.0 };
    ctrl.set_mode(ClassicalMode::Land);
    let a_prev = land_until_ground(&mut ctrl, &mut quad, &map, 1500, |st, ctrl| {
        assert!(!ctrl.landed(), "touchdown declared at z = {}", st.p.z);
    });
    let st = quad.state();
    assert!(st.p.z <= 0.0, "never reached the ground");
    assert!(
        (st.p.xy() - nalgebra::Vector2::new(1.0, -1.0)).norm() < 0.05,
        "drifted"
    );
    // At the ground's height the height alone is not touchdown (an estimate a few cm low
    // must not cut the thrust in the air): the descent goes on until the ground stops it.
    let a = ctrl.act(&ControlInput {
        state: &st,
        task: &ctx,
        a_prev,
    });
    assert!(!ctrl.landed(), "touchdown on the height alone");
    let mut on_ground = st;
    on_ground.p.z = 0.0;
    on_ground.v = Vector3::zeros();
    let mut a = a;
    for k in 1..=30 {
        on_ground.t = st.t + k as f64 * 0.02;
        a = ctrl.act(&ControlInput {
            state: &on_ground,
            task: &ctx,
            a_prev: a,
        });
    }
    assert!(ctrl.landed(), "stopped by the ground for 0.6 s");
    assert_eq!(a, [-1.0, 0.0, 0.0, 0.0], "idle after touchdown");

    // On real ground the height may never read zero: a stalled descent is touchdown too.
    ctrl.set_mode(ClassicalMode::Land);
    let mut rest = QuadState::at_rest(Vector3::new(0.0, 0.0, 0.05));
    for k in 0..200 {
        rest.t = k as f64 * 0.02;
        ctrl.act(&ControlInput {
            state: &rest,
            task: &ctx,
            a_prev,
        });
        if ctrl.landed() {
            assert!(rest.t >= 1.9, "stall declared after {} s", rest.t);
            return;
        }
    }
    panic!("a stalled descent was never detected");
}

#[test]
fn a_landing_begun_at_racing_speed_brakes_first_and_touches_down_slow() {
    let (s, mut ctrl) = classical();
    let params = s.vehicle.params();
    let map = s.vehicle.action_map();
    let start = QuadState {
        v: Vector3::new(11.0, 3.0, -1.0),
        ..QuadState::at_rest(Vector3::new(0.0, 0.0, 3.0))
    };
    let mut quad = Quadrotor::hovering_at(params.clone(), [0.0, 0.0, 3.0]);
    quad.body = quadpilot::physics::RigidBody::from_quad_state(&start, params.hover_thrust() / 4.0);
    ctrl.set_mode(ClassicalMode::Land);
    let mut lowest_while_fast = f64::INFINITY;
    let mut last = quad.state();
    land_until_ground(&mut ctrl, &mut quad, &map, 2500, |st, _| {
        if st.v.xy().norm() > 1.0 {
            lowest_while_fast = lowest_while_fast.min(st.p.z);
        }
        last = *st;
    });
    assert!(quad.state().p.z <= 0.0, "never reached the ground");
    assert!(
        lowest_while_fast > 1.5,
        "descended to {lowest_while_fast:.2} m while still faster than 1 m/s"
    );
    let (vz, vxy) = (-last.v.z, last.v.xy().norm());
    assert!(vz <= 0.5, "touchdown at {vz:.2} m/s vertical");
    assert!(vxy <= 0.3, "touchdown at {vxy:.2} m/s horizontal");
}

#[test]
fn classical_controller_tracks_and_races() {
    let (s, mut ctrl) = classical();
    let m = eval::evaluate_learned(&s, &mut ctrl, TaskKind::Track, 8, 1, None);
    assert_eq!(m.success_rate, 1.0, "{m:?}");
    assert!(m.velocity_error_mps.unwrap() < 1.0, "{m:?}");
    let m = eval::evaluate_learned(&s, &mut ctrl, TaskKind::Racing, 8, 1, None);
    assert!(m.gates_passed.unwrap() > 3.0, "{m:?}");
}

#[test]
fn non_finite_state_gives_the_hover_action() {
    let (_, mut ctrl) = classical();
    let mut st = QuadState::at_rest(Vector3::new(0.0, 0.0, 1.0));
    st.v.x = f64::NAN;
    let ctx = TaskContext::Track {
        v_d: Vector3::new(f64::INFINITY, 0.0, 0.0),
    };
    for mode in [
        ClassicalMode::FollowTask,
        ClassicalMode::Land,
        ClassicalMode::Hover(None),
    ] {
        ctrl.set_mode(mode);
        let a = ctrl.act(&ControlInput {
            state: &st,
            task: &ctx,
            a_prev: [0.0; 4],
        });
        assert_eq!(a, ctrl.hover_action(), "{mode:?}");
    }
}

fn finite_state() -> impl Strategy<Value = QuadState> {
    let big = -1e4f64..1e4;
    (
        prop::array::uniform3(big.clone()),
        prop::array::uniform3(-3.2f64..3.2),
        prop::array::uniform3(-200.0f64..200.0),
        prop::array::uniform3(-50.0f64..50.0),
        prop::array::uniform3(big),
        0.0f64..1e5,
    )
        .prop_map(|(p, e, v, w, acc, t)| QuadState {
            t,
            p: p.into(),
            q: UnitQuaternion::from_euler_angles(e[0], e[1], e[2]),
            v: v.into(),
            omega: w.into(),
            acc: acc.into(),
        })
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(512))]
    #[test]
    fn classical_output_is_finite_and_in_range_for_any_finite_input(
        s in finite_state(),
        mode in 0usize..5,
        task in 0usize..3,
        target in prop::array::uniform3(-1e3f64..1e3),
    ) {
        let (cfg, mut ctrl) = classical();
        let t = Vector3::from(target);
        let ctx = match task {
            0 => TaskContext::racing(cfg.tasks.track.clone()),
            1 => TaskContext::Stabilize { z_d: t.z },
            _ => TaskContext::Track { v_d: t },
        };
        ctrl.set_mode(match mode {
            0 => ClassicalMode::FollowTask,
            1 => ClassicalMode::Hover(None),
            2 => ClassicalMode::Hover(Some(t)),
            3 => ClassicalMode::Velocity(t),
            _ => ClassicalMode::Land,
        });
        for _ in 0..3 {
            let a = ctrl.act(&ControlInput { state: &s, task: &ctx, a_prev: [0.0; 4] });
            prop_assert!(a.iter().all(|x| x.is_finite() && (-1.0..=1.0).contains(x)), "{a:?}");
        }
    }
}

#[test]
fn stabilize_from_an_upside_down_start_recovers() {
    let (s, mut ctrl) = classical();
    let params = s.vehicle.params();
    let map = s.vehicle.action_map();
    let mut st = QuadState::at_rest(Vector3::new(0.0, 0.0, 20.0));
    st.q = UnitQuaternion::from_euler_angles(3.0, 0.2, 0.0);
    st.v = Vector3::new(5.0, -3.0, 0.0);
    let mut quad = Quadrotor::hovering_at(params.clone(), [0.0; 3]);
    quad.body = initial_body(&st, &params);
    let ctx = TaskContext::Stabilize { z_d: 15.0 };
    let mut a_prev = ctrl.hover_action();
    for _ in 0..400 {
        let now = quad.state();
        let a = ctrl.act(&ControlInput {
            state: &now,
            task: &ctx,
            a_prev,
        });
        quad.step(&map.command(&a), 0.02);
        a_prev = a;
    }
    let end = quad.state();
    assert!(
        end.v.norm() < 0.5 && (end.p.z - 15.0).abs() < 0.3 && end.tilt() < 0.1,
        "{end:?}"
    );
}

/// The JSON lines of a successful run's stdout.
fn json_lines(out: std::process::Output) -> Vec<serde_json::Value> {
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = String::from_utf8(out.stdout).unwrap();
    text.lines()
        .map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("{l:?}: {e}")))
        .collect()
}

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_quadpilot"))
}

fn temp_dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("quadpilot-eval-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

#[test]
fn eval_json_has_the_spec_keys_per_task() {
    let out = bin()
        .args([
            "eval",
            "--controller",
            "classical",
            "--episodes",
            "3",
            "--seed",
            "2",
            "--format",
            "json",
        ])
        .output()
        .expect("run quadpilot eval");
    let lines = json_lines(out);
    let names: Vec<&str> = lines.iter().map(|v| v["task"].as_str().unwrap()).collect();
    assert_eq!(names, ["racing", "stabilize", "track", "hover", "land"]);
    let keys = |task: &str| -> &[&str] {
        match task {
            "racing" => &["mean_gate_error_m", "lap_time_s"],
            "stabilize" => &["t_half_s", "t_full_s"],
            "track" => &["velocity_error_mps"],
            _ => &[],
        }
    };
    for v in &lines {
        let task = v["task"].as_str().unwrap();
        assert_eq!(v["episodes"], 3, "{v}");
        let sr = v["success_rate"].as_f64().expect("success_rate");
        assert!((0.0..=1.0).contains(&sr));
        for k in keys(task) {
            assert!(v.get(*k).is_some(), "{task} lacks {k}: {v}");
        }
        for k in ["t_half_s", "velocity_error_mps", "mean_gate_error_m"] {
            if !keys(task).contains(&k) {
                assert!(
                    v.get(k).is_none(),
                    "{task} has {k}, which does not apply: {v}"
                );
            }
        }
    }
    assert!(lines[1]["t_half_s"].as_f64().unwrap() < lines[1]["t_full_s"].as_f64().unwrap());
}

#[test]
fn eval_table_csv_and_plots_then_plot_flight_from_csv() {
    let dir = temp_dir("files");
    let out = bin()
        .args([
            "eval",
            "--controller",
            "classical",
            "--task",
            "racing,stabilize,track",
            "--episodes",
            "2",
        ])
        .arg("--csv")
        .arg(&dir)
        .arg("--plot")
        .arg(&dir)
        .output()
        .expect("run quadpilot eval");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let table = String::from_utf8(out.stdout).unwrap();
    assert!(
        table.contains("t_half[s]") && table.lines().any(|l| l.starts_with("stabilize")),
        "{table}"
    );
    for task in ["racing", "stabilize", "track"] {
        let png = std::fs::read(dir.join(format!("{task}.png"))).expect("png");
        assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n");
        let trace = FlightTrace::read_csv(&dir.join(format!("{task}.csv"))).expect("csv");
        assert_eq!(trace.task, task);
        assert!(trace.rows.len() > 50);
    }
    let tr = FlightTrace::read_csv(&dir.join("track.csv")).unwrap();
    // The reference column of a track trace is v_d, which moves.
    assert!(tr.rows.iter().any(|r| r.reference[0].abs() > 0.1));
    let again = dir.join("again.png");
    let out = bin()
        .args(["plot", "flight"])
        .arg(dir.join("racing.csv"))
        .arg("--out")
        .arg(&again)
        .output()
        .expect("run quadpilot plot");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(std::fs::metadata(&again).unwrap().len() > 1000);
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn eval_refuses_bad_input_with_clear_errors() {
    let run = |args: &[&str]| {
        let o = bin().args(args).output().unwrap();
        assert!(!o.status.success(), "{args:?} succeeded");
        String::from_utf8_lossy(&o.stderr).to_string()
    };
    let e = run(&["eval", "--policy", "nope.onnx", "--episodes", "1"]);
    assert!(e.contains("nope.onnx") && e.contains("cannot read"), "{e}");
    let e = run(&["eval", "--controller", "classical", "--task", "flip"]);
    assert!(e.contains("flip") && e.contains("stabilize"), "{e}");
    let e = run(&["eval", "--episodes", "2"]);
    assert!(e.contains("--controller") || e.contains("--policy"), "{e}");
    // The classical controller with one bad value: the error names what was wrong and, for a
    // range, what is allowed.
    let cases: [(&[&str], &[&str]); 5] = [
        (&["--episodes", "0"], &["--episodes"]),
        (&["--config", "/nonexistent"], &["/nonexistent"]),
        (
            &["--link-delay-steps", "9"],
            &["--link-delay-steps 9", "0 ..= 8"],
        ),
        (
            &["--episodes", "4", "--trace-episode", "4"],
            &["--trace-episode 4", "0 ..< --episodes (4)"],
        ),
        (&["--link-loss", "0.95"], &["--link-loss 0.95", "0 ..= 0.9"]),
    ];
    for (bad, says) in cases {
        let mut args = vec!["eval", "--controller", "classical"];
        args.extend_from_slice(bad);
        let e = run(&args);
        assert!(says.iter().all(|w| e.contains(w)), "{bad:?}: {e}");
    }
}

#[test]
fn a_trace_records_the_episode_it_is_asked_for() {
    let (s, c) = setup();
    let mut ctrl = ClassicalController::new(c, &s.vehicle);
    let mut first = FlightTrace::new("stabilize", None);
    eval::evaluate_learned(&s, &mut ctrl, TaskKind::Stabilize, 3, 1, Some(&mut first));
    let mut third = FlightTrace::new("stabilize", None);
    third.episode = 2;
    eval::evaluate_learned(&s, &mut ctrl, TaskKind::Stabilize, 3, 1, Some(&mut third));
    assert!(!first.rows.is_empty() && !third.rows.is_empty());
    assert_ne!(
        first.rows[0].v, third.rows[0].v,
        "the same start recorded twice"
    );
    // Episode 2 alone, from a run of three, is episode 2 of a run of five: starts depend on
    // the seed and the episode's index only.
    let mut again = FlightTrace::new("stabilize", None);
    again.episode = 2;
    eval::evaluate_learned(&s, &mut ctrl, TaskKind::Stabilize, 5, 1, Some(&mut again));
    assert_eq!(third.rows[0].v, again.rows[0].v);
    assert_eq!(third.rows.len(), again.rows.len());
}

#[test]
fn another_track_file_flies() {
    let (s, c) = setup();
    let tasks = TasksConfig::with_track(
        s.tasks.file.clone(),
        std::path::Path::new("config/tracks/splits.toml"),
    )
    .expect("splits track");
    let s = EvalSetup {
        vehicle: s.vehicle,
        tasks: Arc::new(tasks),
        link: EvalSetup::PERFECT_LINK,
        plant: s.plant,
        thrust: s.thrust,
    };
    let mut ctrl = ClassicalController::new(c, &s.vehicle);
    let mut trace = FlightTrace::new("racing", None);
    let m = eval::evaluate_learned(&s, &mut ctrl, TaskKind::Racing, 4, 1, Some(&mut trace));
    assert_eq!(m.task, EvalTask::Racing);
    assert!(m.gates_passed.unwrap() >= 1.0, "{m:?}");
    assert!(
        trace.rows.iter().any(|r| r.next_gate == 3),
        "reached the split-S"
    );
    assert_eq!(Controller::name(&ctrl), "classical");
}

#[test]
fn eval_runs_an_onnx_policy_through_the_production_loader() {
    use quadpilot::physics::QuadrotorFile;
    use quadpilot::policy::{export, network::ActorNetwork, PolicyMetadata, Provenance};
    let dir = temp_dir("policy");
    std::fs::create_dir_all(&dir).unwrap();
    let vehicle = QuadrotorFile::load_default().unwrap();
    let net = ActorNetwork::random("mtrl", 5).unwrap();
    let meta = PolicyMetadata::new(&net, &vehicle, Provenance::now("mtrl", 0, 5, "test"));
    let path = dir.join("random.onnx");
    export::write(&path, &net, &meta).unwrap();
    let out = bin()
        .args(["eval", "--policy"])
        .arg(&path)
        .args(["--task", "stabilize", "--episodes", "2", "--format", "json"])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value =
        serde_json::from_str(String::from_utf8(out.stdout).unwrap().trim()).unwrap();
    assert_eq!(v["task"], "stabilize");
    assert_eq!(v["episodes"], 2);
    // A policy trained for another vehicle is refused before anything flies.
    let mut heavy = vehicle.clone();
    heavy.vehicle.mass_kg = 0.72;
    let meta = PolicyMetadata::new(&net, &heavy, Provenance::now("mtrl", 0, 5, "test"));
    let other = dir.join("heavy.onnx");
    export::write(&other, &net, &meta).unwrap();
    let out = bin()
        .args(["eval", "--policy"])
        .arg(&other)
        .args(["--task", "stabilize"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("mass"), "{err}");
}

/// The classical controller following the task (as `eval --controller classical` runs it).
fn following_classical(c: &ClassicalConfig, s: &EvalSetup) -> Box<dyn Controller> {
    let mut k = ClassicalController::new(c.clone(), &s.vehicle);
    k.set_mode(ClassicalMode::FollowTask);
    Box::new(k)
}

/// A sweep row's stabilize metrics.
fn stabilize_of(row: &eval::robustness::SweepRow) -> eval::TaskMetrics {
    row.metrics
        .iter()
        .find(|m| m.task == EvalTask::Stabilize)
        .cloned()
        .expect("stabilize metrics")
}

/// The robustness sweep's point of factor `f` at `value`.
fn sweep_point(
    s: &EvalSetup,
    f: eval::robustness::Factor,
    value: f64,
) -> eval::robustness::SweepPoint {
    *eval::robustness::sweep_points(s.vehicle.control_dt())
        .iter()
        .find(|p| p.factor == f && p.value == value)
        .expect("point")
}

/// `eval --robustness`: the plant changes under a controller that still believes the config.
/// The classical controller's hover thrust is the configured vehicle's, so a vehicle that needs
/// 30 % more throttle than configured sinks when braking, and its stabilize takes longer than
/// on the nominal vehicle; the nominal point is the plain protocol's result exactly.
#[test]
fn a_mismatched_plant_degrades_the_classical_controller_and_nominal_is_the_protocol() {
    use eval::robustness::{run_sweep, Factor};
    let (s, c) = setup();
    let make = || Ok(following_classical(&c, &s));
    let pick = |f: Factor, v: f64| sweep_point(&s, f, v);
    let points = [
        pick(Factor::HoverThrottle, 1.0),
        pick(Factor::HoverThrottle, 1.3),
    ];
    let rows = run_sweep(&s, &[&make], &points, 6, 1, 2, None).expect("sweep");
    assert_eq!(rows.len(), 2);
    let stab = |i: usize| stabilize_of(&rows[i]);
    let mut ctrl = ClassicalController::new(c.clone(), &s.vehicle);
    ctrl.set_mode(quadpilot::control::ClassicalMode::FollowTask);
    let plain = eval::evaluate_learned(&s, &mut ctrl, TaskKind::Stabilize, 6, 1, None);
    assert_eq!(stab(0), plain, "the nominal point is the protocol");
    let (nominal, heavy) = (stab(0), stab(1));
    let later = match (nominal.t_full_s, heavy.t_full_s) {
        (Some(a), Some(b)) => b > a,
        (Some(_), None) => true,
        _ => false,
    };
    assert!(
        later || heavy.success_rate < nominal.success_rate,
        "nominal {nominal:?}\nunder-powered {heavy:?}"
    );
}

/// `eval --robustness --hover-estimate`: the daemon's hover-throttle estimate (the same code
/// `fly` runs) learns each varied vehicle during the calibration hover, and the curve it
/// calibrates gives the classical controller back what the mismatch took: at 1.3 x the
/// configured hover throttle it brakes into a hover again. On the nominal vehicle the estimate
/// stays at the configured value.
#[test]
fn the_daemons_hover_estimate_learns_the_varied_vehicle_and_undoes_its_thrust_error() {
    use eval::robustness::{run_sweep, DaemonThrust, Factor};
    use quadpilot::program::ProgramFile;
    let (s, c) = setup();
    let program = ProgramFile::load_default().expect("config/quadpilot.toml");
    let daemon = DaemonThrust {
        curve: program.link.thrust_curve,
        estimate: program.fly.hover_estimate,
        classical: c.clone(),
    };
    let configured = daemon.curve.hover_throttle;
    let make = || Ok(following_classical(&c, &s));
    let pick = |f: Factor, v: f64| sweep_point(&s, f, v);
    let points = [
        pick(Factor::HoverThrottle, 1.0),
        pick(Factor::HoverThrottle, 1.3),
        pick(Factor::Mass, 0.8),
    ];
    let bare = run_sweep(&s, &[&make], &points, 6, 1, 2, None).expect("sweep");
    let flown = run_sweep(&s, &[&make], &points, 6, 1, 2, Some(&daemon)).expect("sweep");
    let expected = [configured, 1.3 * configured, 0.8 * configured];
    for (row, want) in flown.iter().zip(expected) {
        let got = row.hover_estimate.expect("an estimate per point");
        assert!(
            (got - want).abs() < 0.02 * want,
            "{:?}: estimated {got}, the vehicle hovers at {want}",
            row.point
        );
    }
    assert!(bare.iter().all(|r| r.hover_estimate.is_none()));
    let stab = |rows: &[eval::robustness::SweepRow], i: usize| stabilize_of(&rows[i]);
    assert!(
        stab(&bare, 1).success_rate < 1.0,
        "without the estimate the under-powered vehicle misses its hover: {:?}",
        stab(&bare, 1)
    );
    assert_eq!(
        stab(&flown, 1).success_rate,
        1.0,
        "with it, it hovers: {:?}",
        stab(&flown, 1)
    );
}

#[test]
fn hover_estimate_is_a_robustness_option() {
    let out = bin()
        .args(["eval", "--controller", "classical", "--hover-estimate"])
        .output()
        .expect("run quadpilot eval");
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("--robustness"), "{err}");
}

#[test]
fn eval_robustness_prints_every_point_of_every_factor() {
    let out = bin()
        .args([
            "eval",
            "--controller",
            "classical",
            "--robustness",
            "--episodes",
            "1",
            "--threads",
            "2",
            "--format",
            "json",
        ])
        .output()
        .expect("run quadpilot eval --robustness");
    let lines = json_lines(out);
    assert_eq!(lines.len(), 33 * 3, "33 points x racing, stabilize, track");
    for f in [
        "mass",
        "hover_throttle",
        "rate_bandwidth",
        "px4_rate_loop",
        "motor_tau",
        "latency_ms",
        "drag",
    ] {
        assert!(lines.iter().any(|l| l["factor"] == f), "no {f}");
    }
    let bad = bin()
        .args([
            "eval",
            "--controller",
            "classical",
            "--robustness",
            "--task",
            "hover",
        ])
        .output()
        .expect("run");
    assert!(!bad.status.success());
    assert!(String::from_utf8_lossy(&bad.stderr).contains("--robustness sweeps racing"));
}
