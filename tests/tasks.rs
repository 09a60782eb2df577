//! Issue 3 acceptance, tasks side: observation layouts index by index, reward terms, gate
//! geometry, curricula, velocity references, resets and terminations, and the batched
//! training environment.

use nalgebra::{UnitQuaternion, Vector3};
use quadpilot::physics::{Command, QuadState, Quadrotor, QuadrotorFile};
use quadpilot::policy::network::{pack_input, INPUT_WIDTH};
use quadpilot::tasks::config::TasksFile;
use quadpilot::tasks::curriculum::{stabilize_limits, track_limits};
use quadpilot::tasks::episode::initial_body;
use quadpilot::tasks::reference::{ReferenceLimits, VelocityReference};
use quadpilot::tasks::reward::{self, camera_angle};
use quadpilot::tasks::track::{GateSpec, TrackFile};
use quadpilot::tasks::{
    obs_len, observe, Crash, Crossing, Gate, Protocol, StepOut, TaskContext, TaskEnv, TaskKind,
    TasksConfig, Track, VecEnv,
};
use rand::rngs::StdRng;
use rand::SeedableRng;
use std::f64::consts::PI;
use std::path::Path;
use std::sync::Arc;

fn tasks() -> TasksConfig {
    TasksConfig::load_default().expect("config/tasks.toml")
}

fn vehicle() -> QuadrotorFile {
    QuadrotorFile::load_default().expect("config/quadrotor.toml")
}

fn close(a: f64, b: f64, tol: f64) -> bool {
    (a - b).abs() <= tol
}

/// The hand-built state of the observation tests: the rotation of 120° about (1, 1, 1), which
/// maps body x to world y, body y to world z and body z to world x, so R_WB's first column is
/// (0, 1, 0) and its second (0, 0, 1).
fn hand_state() -> QuadState {
    let mut s = QuadState::at_rest(Vector3::new(1.0, 2.0, 3.0));
    s.q = UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(0.5, 0.5, 0.5, 0.5));
    s.v = Vector3::new(4.0, -5.0, 6.0);
    s.omega = Vector3::new(0.1, -0.2, 0.3);
    s.acc = Vector3::new(0.5, -0.6, 9.0);
    s
}

const A_PREV: [f32; 4] = [0.1, 0.2, -0.3, 0.4];

/// Shared part, written out by hand.
const SHARED: [f32; 19] = [
    1.0, 2.0, 3.0, // p
    0.0, 1.0, 0.0, // R~ column 0
    0.0, 0.0, 1.0, // R~ column 1
    4.0, -5.0, 6.0, // v
    0.1, -0.2, 0.3, // omega
    0.1, 0.2, -0.3, 0.4, // a_prev
];

fn assert_obs(got: &[f32], want: &[f32]) {
    assert_eq!(got.len(), want.len());
    for (i, (g, w)) in got.iter().zip(want).enumerate() {
        assert!((g - w).abs() < 1e-6, "index {i}: got {g}, want {w}");
    }
}

/// Two gates: A at (10, 0, 2) heading +x, B at (10, 10, 3) heading +y; 1.5 m openings.
fn two_gate_track() -> Track {
    let file = TrackFile {
        name: "two".into(),
        start_centre_m: [0.0, 0.0, 2.0],
        start_half_extent_m: [0.5, 0.5, 0.5],
        arena_min_m: [-20.0, -20.0, 0.0],
        arena_max_m: [20.0, 20.0, 10.0],
        gates: vec![
            GateSpec {
                x: 10.0,
                y: 0.0,
                z: 2.0,
                yaw_deg: 0.0,
            },
            GateSpec {
                x: 10.0,
                y: 10.0,
                z: 3.0,
                yaw_deg: 90.0,
            },
        ],
    };
    Track::from_file(&file, 1.5, 2.1).expect("valid track")
}

#[test]
fn racing_observation_matches_hand_values() {
    let track = Arc::new(two_gate_track());
    let ctx = TaskContext::racing(track.clone());
    let mut out = [f32::NAN; 43];
    observe(&ctx, &hand_state(), &A_PREV, &mut out);
    let mut want = SHARED.to_vec();
    // Gate A corners (TL, TR, BR, BL seen along +x; left = +y) minus p = (1, 2, 3).
    want.extend_from_slice(&[
        9.0, -1.25, -0.25, 9.0, -2.75, -0.25, 9.0, -2.75, -1.75, 9.0, -1.25, -1.75,
    ]);
    // Gate B corners (left = -x) minus gate A corners, same order.
    want.extend_from_slice(&[
        -0.75, 9.25, 1.0, 0.75, 10.75, 1.0, 0.75, 10.75, 1.0, -0.75, 9.25, 1.0,
    ]);
    assert_obs(&out, &want);

    // Next gate B: the gate after it wraps to A.
    let ctx = TaskContext::Racing(quadpilot::tasks::RacingContext {
        track,
        next: 1,
        passed: 1,
    });
    observe(&ctx, &hand_state(), &A_PREV, &mut out);
    let mut want = SHARED.to_vec();
    want.extend_from_slice(&[
        8.25, 8.0, 0.75, 9.75, 8.0, 0.75, 9.75, 8.0, -0.75, 8.25, 8.0, -0.75,
    ]);
    want.extend_from_slice(&[
        0.75, -9.25, -1.0, -0.75, -10.75, -1.0, -0.75, -10.75, -1.0, 0.75, -9.25, -1.0,
    ]);
    assert_obs(&out, &want);
}

#[test]
fn stabilize_observation_matches_hand_values() {
    let ctx = TaskContext::Stabilize { z_d: 2.5 };
    let mut out = [f32::NAN; 43];
    observe(&ctx, &hand_state(), &A_PREV, &mut out);
    let mut want = SHARED.to_vec();
    want.extend_from_slice(&[0.5, -0.6, 9.0, 2.5]);
    assert_eq!(obs_len(TaskKind::Stabilize), 23);
    assert_obs(&out[..23], &want);
    assert!(out[23].is_nan(), "wrote past the stabilize observation");
}

#[test]
fn track_observation_matches_hand_values() {
    let ctx = TaskContext::Track {
        v_d: Vector3::new(1.0, -2.0, 0.5),
    };
    let mut out = [f32::NAN; 43];
    observe(&ctx, &hand_state(), &A_PREV, &mut out);
    let mut want = SHARED.to_vec();
    want.extend_from_slice(&[1.0, -2.0, 0.5, 0.5, -0.6, 9.0]);
    assert_obs(&out[..25], &want);
}

#[test]
fn rotation_columns_are_column_major_for_a_yaw() {
    // Yaw 90°: body x -> world y, body y -> world -x.
    let mut s = QuadState::at_rest(Vector3::zeros());
    s.q = UnitQuaternion::from_euler_angles(0.0, 0.0, PI / 2.0);
    let mut out = [0.0f32; 43];
    observe(
        &TaskContext::Stabilize { z_d: 1.0 },
        &s,
        &[0.0; 4],
        &mut out,
    );
    assert_obs(&out[3..9], &[0.0, 1.0, 0.0, -1.0, 0.0, 0.0]);
}

#[test]
fn racing_reward_terms_for_fixed_states() {
    // The formulas with the paper's coefficients (the shipped file tunes some of them).
    let mut cfg = tasks().file.racing;
    (cfg.perception, cfg.gate_centre) = (0.025, 0.0);
    let target = Vector3::new(5.0, 0.0, 2.0);
    let mut s = QuadState::at_rest(Vector3::new(0.0, 0.0, 2.0));
    s.omega = Vector3::new(3.0, 4.0, 0.0);
    let a = [0.3f32, 0.4, 0.0, 0.0];
    let t = reward::racing_terms(&cfg, 5.0, 4.6, &s, &target, &a, &[0.0; 4], Some(0.0), false);
    assert!(close(t.progress, 0.2, 1e-9), "{t:?}");
    assert!(
        close(t.perception, 0.025, 1e-12),
        "camera on the gate: {t:?}"
    );
    assert!(close(t.action_change, -1e-4, 1e-9), "{t:?}");
    assert!(close(t.body_rate, -2.5e-3, 1e-12), "{t:?}");
    assert_eq!(t.pass, 5.0);
    assert_eq!(t.crash, 0.0);
    // The centring bonus (ours, not the paper's): full at the centre, half at half the
    // half-opening, none at the edge.
    cfg.gate_centre = 4.0;
    let half = 0.5 * cfg.gate_opening_m;
    for (e, bonus) in [
        (0.0, 4.0),
        (0.5 * half, 2.0),
        (half, 0.0),
        (2.0 * half, 0.0),
    ] {
        let t = reward::racing_terms(&cfg, 5.0, 4.6, &s, &target, &a, &[0.0; 4], Some(e), false);
        assert!(close(t.pass, 5.0 + bonus, 1e-12), "error {e}: {t:?}");
    }
    cfg.gate_centre = 0.0;
    // Camera 90° off the gate: 0.025 exp(-(pi/2)^4) = 5.6745e-5.
    s.q = UnitQuaternion::from_euler_angles(0.0, 0.0, PI / 2.0);
    assert!(close(camera_angle(&s, &target), PI / 2.0, 1e-12));
    let t = reward::racing_terms(&cfg, 5.0, 5.0, &s, &target, &a, &a, None, true);
    assert!(close(t.perception, 5.6745e-5, 1e-8), "{t:?}");
    assert_eq!(t.progress, 0.0);
    assert_eq!(t.action_change, 0.0);
    assert_eq!(t.pass, 0.0);
    assert_eq!(t.crash, -10.0);
}

#[test]
fn stabilize_reward_terms_for_fixed_states() {
    let mut cfg = tasks().file.stabilize;
    (cfg.height, cfg.velocity) = (-2e-3, -4e-5);
    let mut s = QuadState::at_rest(Vector3::new(0.0, 0.0, 3.0));
    s.q = UnitQuaternion::from_euler_angles(0.5, 0.0, 1.0);
    s.v = Vector3::new(3.0, 4.0, 0.0);
    s.omega = Vector3::new(0.0, 3.0, 4.0);
    let t = reward::stabilize_terms(&cfg, 0.0, &s, 2.0, &[0.6, 0.8, 0.0, 0.0], &[0.0; 4], false);
    assert!(close(t.height, -2e-3, 1e-12), "{t:?}");
    assert!(close(t.attitude, -1e-4, 1e-12), "tilt 0.5 rad: {t:?}");
    assert!(close(t.velocity, -2e-4, 1e-12), "{t:?}");
    assert!(close(t.body_rate, -5e-5, 1e-12), "{t:?}");
    assert!(close(t.action_change, -1e-4, 1e-9), "{t:?}");
    assert_eq!(t.success, 0.0, "moving at 5 m/s is no hover");
    assert_eq!(t.crash, 0.0);
    // Hovering: slow and near z_d.
    let mut h = QuadState::at_rest(Vector3::new(0.0, 0.0, 2.1));
    h.v = Vector3::new(0.3, 0.0, 0.0);
    let t = reward::stabilize_terms(&cfg, 0.0, &h, 2.0, &[0.0; 4], &[0.0; 4], false);
    assert_eq!(t.success, 10.0);
    h.v.x = 0.6;
    assert_eq!(
        reward::stabilize_terms(&cfg, 0.0, &h, 2.0, &[0.0; 4], &[0.0; 4], false).success,
        0.0
    );
    h.v.x = 0.3;
    h.p.z = 2.4;
    assert_eq!(
        reward::stabilize_terms(&cfg, 0.0, &h, 2.0, &[0.0; 4], &[0.0; 4], false).success,
        0.0
    );
    let t = reward::stabilize_terms(&cfg, 0.0, &h, 2.4, &[0.0; 4], &[0.0; 4], true);
    assert_eq!(t.crash, -10.0);
    assert_eq!(t.success, 0.0, "no success on a crash");
    // Stopped: slow at any height (0.4 m off z_d here), paid beside success.
    cfg.stopped = 4.0;
    let t = reward::stabilize_terms(&cfg, 0.0, &h, 2.0, &[0.0; 4], &[0.0; 4], false);
    assert_eq!((t.stopped, t.success), (4.0, 0.0), "{t:?}");
    let t = reward::stabilize_terms(&cfg, 0.0, &h, 2.4, &[0.0; 4], &[0.0; 4], false);
    assert_eq!((t.stopped, t.success), (4.0, 10.0), "{t:?}");
    assert!(
        close(t.total(), 14.0 + t.attitude + t.velocity, 1e-12),
        "{t:?}"
    );
    let t = reward::stabilize_terms(&cfg, 0.0, &h, 2.4, &[0.0; 4], &[0.0; 4], true);
    assert_eq!(t.stopped, 0.0, "not on a crash");
    h.v.x = 0.6;
    let t = reward::stabilize_terms(&cfg, 0.0, &h, 2.4, &[0.0; 4], &[0.0; 4], false);
    assert_eq!(t.stopped, 0.0, "0.6 m/s is moving");
    h.v.x = 0.3;
    cfg.stopped = 0.0;
    // Yaw rate: |omega_z| only (s turns at (0, 3, 4) rad/s).
    cfg.yaw_rate = -2e-2;
    let t = reward::stabilize_terms(&cfg, 0.0, &s, 2.0, &[0.0; 4], &[0.0; 4], false);
    assert!(close(t.yaw_rate, -8e-2, 1e-12), "{t:?}");
    s.omega.z = -4.0;
    let t = reward::stabilize_terms(&cfg, 0.0, &s, 2.0, &[0.0; 4], &[0.0; 4], false);
    assert!(close(t.yaw_rate, -8e-2, 1e-12), "either way: {t:?}");
    cfg.yaw_rate = 0.0;
    // Ground approach: the descent speed, weighted 1 at the ground to 0 at its height.
    (cfg.ground_approach, cfg.ground_approach_height_m) = (-1.0, 2.0);
    let mut d = QuadState::at_rest(Vector3::new(0.0, 0.0, 0.5));
    d.v = Vector3::new(5.0, 0.0, -4.0);
    let t = reward::stabilize_terms(&cfg, 0.0, &d, 2.0, &[0.0; 4], &[0.0; 4], false);
    assert!(close(t.ground_approach, -3.0, 1e-12), "{t:?}");
    let t = reward::stabilize_terms(&cfg, 0.5, &d, 2.0, &[0.0; 4], &[0.0; 4], false);
    assert!(
        close(t.ground_approach, -4.0, 1e-12),
        "at a raised ground plane: {t:?}"
    );
    d.v.z = 4.0;
    let t = reward::stabilize_terms(&cfg, 0.0, &d, 2.0, &[0.0; 4], &[0.0; 4], false);
    assert_eq!(t.ground_approach, 0.0, "climbing costs nothing");
    d.v.z = -4.0;
    d.p.z = 2.5;
    let t = reward::stabilize_terms(&cfg, 0.0, &d, 2.0, &[0.0; 4], &[0.0; 4], false);
    assert_eq!(t.ground_approach, 0.0, "above its height");
}

#[test]
fn track_reward_terms_for_fixed_states() {
    let mut cfg = tasks().file.track;
    cfg.velocity = -2e-4;
    let mut s = QuadState::at_rest(Vector3::new(0.0, 0.0, 3.0));
    s.v = Vector3::new(3.0, 0.0, 0.0);
    s.omega = Vector3::new(0.0, 0.0, 2.0);
    let v_d = Vector3::new(0.0, 4.0, 0.0);
    let t = reward::track_terms(&cfg, &s, &v_d, &[1.0; 4], &[0.0; 4], false);
    assert!(close(t.velocity, -1e-3, 1e-12), "{t:?}");
    assert!(close(t.body_rate, -2.4e-3, 1e-12), "{t:?}");
    assert!(close(t.action_change, -2e-4, 1e-12), "{t:?}");
    assert_eq!(t.crash, 0.0);
    assert_eq!(
        reward::track_terms(&cfg, &s, &v_d, &[0.0; 4], &[0.0; 4], true).crash,
        -10.0
    );
}

fn gate_x() -> Gate {
    // At (0, 0, 2), heading +x: opening half 0.75 m, outer half 1.05 m.
    Gate::new(Vector3::new(0.0, 0.0, 2.0), 0.0, 1.5, 2.1)
}

fn v(x: f64, y: f64, z: f64) -> Vector3<f64> {
    Vector3::new(x, y, z)
}

#[test]
fn gate_pass_inside_the_opening() {
    let g = gate_x();
    match g.crossing(&v(-0.5, 0.2, 2.3), &v(0.5, 0.2, 2.3)) {
        Crossing::Pass { error, point } => {
            assert!(close(error, (0.2f64 * 0.2 + 0.3 * 0.3).sqrt(), 1e-12));
            assert!(close(point.x, 0.0, 1e-12));
        }
        c => panic!("expected a pass, got {c:?}"),
    }
    // Judged where the segment meets the plane, not at its ends: both ends are beside the
    // frame, the crossing is at the centre.
    match g.crossing(&v(-1.0, -1.5, 2.0), &v(1.0, 1.5, 2.0)) {
        Crossing::Pass { error, .. } => assert!(error < 1e-12),
        c => panic!("expected a pass, got {c:?}"),
    }
    // A gate heading +y.
    let gy = Gate::new(v(3.0, 3.0, 1.5), PI / 2.0, 1.5, 2.1);
    assert!(matches!(
        gy.crossing(&v(3.2, 2.9, 1.5), &v(3.2, 3.1, 1.5)),
        Crossing::Pass { .. }
    ));
}

#[test]
fn gate_miss_outside_the_frame() {
    let g = gate_x();
    assert_eq!(
        g.crossing(&v(-0.5, 2.0, 2.0), &v(0.5, 2.0, 2.0)),
        Crossing::None
    );
    assert_eq!(
        g.crossing(&v(-0.5, 0.0, 3.2), &v(0.5, 0.0, 3.2)),
        Crossing::None
    );
    // No crossing at all: both ends in front of the plane.
    assert_eq!(
        g.crossing(&v(-0.5, 0.0, 2.0), &v(-0.1, 0.0, 2.0)),
        Crossing::None
    );
}

#[test]
fn gate_crash_on_the_frame() {
    let g = gate_x();
    for (y, z) in [(0.9, 2.0), (-0.9, 2.0), (0.0, 2.9), (0.0, 1.1), (1.0, 2.95)] {
        assert!(
            matches!(
                g.crossing(&v(-0.5, y, z), &v(0.5, y, z)),
                Crossing::Frame { .. }
            ),
            "({y}, {z}) is on the frame"
        );
        // The frame is solid from behind too.
        assert!(matches!(
            g.crossing(&v(0.5, y, z), &v(-0.5, y, z)),
            Crossing::Frame { .. }
        ));
    }
}

#[test]
fn gate_no_pass_in_the_wrong_direction() {
    let g = gate_x();
    assert_eq!(
        g.crossing(&v(0.5, 0.0, 2.0), &v(-0.5, 0.0, 2.0)),
        Crossing::None
    );
}

#[test]
fn racing_training_starts_in_front_of_gates_and_evaluation_in_the_box() {
    let mut t = tasks();
    t.file.racing.track_start_share = 1.0;
    let cfg = Arc::new(t);
    let [near, far] = cfg.file.racing.track_start_distance_m;
    let mut train = TaskEnv::new(
        cfg.clone(),
        TaskKind::Racing,
        &vehicle(),
        5,
        Protocol::Training,
    );
    // Every gate of every training track is a start.
    let mut seen: Vec<Vec<bool>> = cfg
        .training_tracks
        .iter()
        .map(|t| vec![false; t.gates.len()])
        .collect();
    for _ in 0..256 {
        let s = train.reset();
        let TaskContext::Racing(rc) = train.context() else {
            panic!("racing context")
        };
        let g = &rc.track.gates[rc.next];
        let which = cfg
            .training_tracks
            .iter()
            .position(|t| Arc::ptr_eq(t, &rc.track))
            .expect("a training track");
        seen[which][rc.next] = true;
        let d = g.centre - s.p;
        let along = d.dot(&g.normal);
        assert!(
            along >= near - 1e-9 && along <= far + 1e-9,
            "{along} m before the gate"
        );
        assert!((d - along * g.normal).norm() < 1e-9, "on the centre line");
        let speed = s.v.norm();
        assert!(speed <= cfg.file.racing.track_start_speed_mps + 1e-9);
        assert!(
            (s.v - speed * g.normal).norm() < 1e-9,
            "moving through the gate"
        );
        assert_eq!(rc.passed, 0);
    }
    assert!(
        cfg.training_tracks.len() >= 2,
        "the shipped tasks.toml trains on more than one track"
    );
    assert!(
        seen.iter().flatten().all(|&x| x),
        "every gate is a start: {seen:?}"
    );
    let mut eval = TaskEnv::new(
        cfg.clone(),
        TaskKind::Racing,
        &vehicle(),
        5,
        Protocol::Evaluation,
    );
    let (c, h) = (cfg.track.start_centre, cfg.track.start_half_extent);
    for _ in 0..16 {
        let s = eval.reset();
        assert!(
            (0..3).all(|k| (s.p[k] - c[k]).abs() <= h[k] + 1e-9),
            "{:?}",
            s.p
        );
        assert_eq!(s.v.norm(), 0.0);
        let TaskContext::Racing(rc) = eval.context() else {
            panic!("racing context")
        };
        assert_eq!(rc.next, 0);
        assert!(
            Arc::ptr_eq(&rc.track, &cfg.track),
            "evaluation flies track_file"
        );
    }
}

#[test]
fn racing_episode_counts_passes_and_crashes_on_frames() {
    let mut t = tasks();
    t.file.racing.track_start_share = 0.0; // start box: gate 0 is next
    t.training_tracks.truncate(1); // of track_file
    let cfg = Arc::new(t);
    let mut env = TaskEnv::new(
        cfg.clone(),
        TaskKind::Racing,
        &vehicle(),
        3,
        Protocol::Training,
    );
    env.reset();
    let g = cfg.track.gates[0].clone();
    let before = QuadState::at_rest(g.centre - 0.2 * g.normal + 0.1 * g.up);
    let after = QuadState::at_rest(g.centre + 0.2 * g.normal + 0.1 * g.up);
    let a = *env.a_prev();
    let info = env.step(&before, &after, &a);
    assert_eq!(info.pass.map(|p| p.gate), Some(0));
    assert!(info.reward > 4.9, "pass reward: {}", info.reward);
    assert!(!info.terminated);
    let TaskContext::Racing(rc) = env.context() else {
        panic!()
    };
    assert_eq!((rc.next, rc.passed), (1, 1));

    // Through gate 2's frame: a crash that ends the episode with alpha7.
    let g2 = cfg.track.gates[1].clone();
    let before = QuadState::at_rest(g2.centre - 0.2 * g2.normal + 0.9 * g2.left);
    let after = QuadState::at_rest(g2.centre + 0.2 * g2.normal + 0.9 * g2.left);
    let info = env.step(&before, &after, &a);
    assert_eq!(info.crash, Some(Crash::Gate(1)));
    assert!(info.terminated && !info.truncated);
    assert!(info.pass.is_none());
    assert!(info.reward < -9.0, "crash penalty: {}", info.reward);
}

#[test]
fn every_task_pays_the_crash_penalty_and_times_out_as_truncation() {
    let cfg = Arc::new(tasks());
    for kind in TaskKind::LEARNED {
        let mut env = TaskEnv::new(cfg.clone(), kind, &vehicle(), 5, Protocol::Training);
        let s0 = env.reset();
        let mut ground = s0;
        ground.p.z = -0.01;
        let a = *env.a_prev();
        let info = env.step(&s0, &ground, &a);
        assert_eq!(info.crash, Some(Crash::Ground), "{kind}");
        assert!(info.terminated && !info.truncated, "{kind}");
        assert!(info.reward <= -9.9, "{kind}: {}", info.reward);

        let mut up = s0;
        up.omega = Vector3::new(25.0, 0.0, 0.0);
        up.p.z = 3.0;
        let info = env.step(&s0, &up, &a);
        assert_eq!(info.crash, Some(Crash::Upset), "{kind}");

        // A safe state held to the end: truncated, not terminated.
        let mut env = TaskEnv::new(cfg.clone(), kind, &vehicle(), 5, Protocol::Training);
        let mut safe = env.reset();
        safe.v = Vector3::zeros();
        safe.omega = Vector3::zeros();
        safe.p = Vector3::new(0.0, 0.0, 3.0);
        let mut last = None;
        for _ in 0..env.max_steps() {
            let info = env.step(&safe, &safe, &a);
            assert!(!info.terminated, "{kind}: {info:?}");
            last = Some(info);
        }
        let last = last.unwrap();
        assert!(last.truncated, "{kind}");
        let bad = QuadState {
            p: Vector3::new(f64::NAN, 0.0, 1.0),
            ..safe
        };
        let info = env.step(&safe, &bad, &a);
        assert_eq!(info.crash, Some(Crash::NonFinite));
        assert!(info.reward.is_finite());
    }
}

#[test]
fn curriculum_schedule_at_0_100k_and_1m_samples() {
    let f = tasks().file;
    let s = |n| stabilize_limits(&f.stabilize.curriculum, n);
    let t = |n| track_limits(&f.track.curriculum, n);
    assert!(close(s(0).xy, 2.0, 1e-12) && close(s(0).z, 0.4, 1e-12));
    assert!(close(s(99_999).xy, 2.0, 1e-12), "a step completes at 100k");
    assert!(close(s(100_000).xy, 2.2, 1e-12) && close(s(100_000).z, 0.44, 1e-12));
    // 2 * 1.1^10 = 5.18748..., 0.4 * 1.1^10 = 1.03749...
    assert!(
        close(s(1_000_000).xy, 5.187_484_9, 1e-6),
        "{:?}",
        s(1_000_000)
    );
    assert!(close(s(1_000_000).z, 1.037_497, 1e-6));
    assert_eq!((s(3_000_000).xy, s(3_000_000).z), (20.0, 4.0));
    assert_eq!((s(u64::MAX).xy, s(u64::MAX).z), (20.0, 4.0));

    assert_eq!((t(0).xy, t(0).z), (1.0, 1.0));
    assert_eq!((t(100_000).xy, t(100_000).z), (2.0, 2.0));
    assert_eq!((t(1_000_000).xy, t(1_000_000).z), (11.0, 5.0));
    assert_eq!((t(10_000_000).xy, t(10_000_000).z), (15.0, 5.0));
}

#[test]
fn velocity_reference_stays_inside_its_limits() {
    let l = ReferenceLimits {
        speed_xy: 15.0,
        speed_z: 5.0,
        accel_xy: 6.0,
        accel_z: 3.0,
        walk: 4.0,
        z_range: [1.5, 25.0],
    };
    let (mut peak_xy, mut peak_z, mut min_z) = (0.0f64, 0.0f64, f64::INFINITY);
    for seed in 0..20 {
        let mut rng = StdRng::seed_from_u64(seed);
        let mut r = VelocityReference::new(l, Vector3::new(0.0, 0.0, 2.0));
        for _ in 0..5000 {
            r.step(0.02, &mut rng);
            assert!(
                r.v.x.abs() <= 15.0 && r.v.y.abs() <= 15.0 && r.v.z.abs() <= 5.0,
                "{r:?}"
            );
            assert!(
                r.a.x.abs() <= 6.0 && r.a.y.abs() <= 6.0 && r.a.z.abs() <= 3.0,
                "{r:?}"
            );
            peak_xy = peak_xy.max(r.v.x.abs()).max(r.v.y.abs());
            peak_z = peak_z.max(r.v.z.abs());
            min_z = min_z.min(r.p.z);
        }
    }
    // It is a real random walk that uses its range, and its height band holds.
    assert!(peak_xy > 12.0 && peak_z > 4.0, "peaks {peak_xy} {peak_z}");
    assert!(min_z > 1.2, "reference position went down to {min_z} m");
}

#[test]
fn stabilize_starts_cannot_reach_the_ground_within_1s_uncontrolled() {
    let cfg = Arc::new(tasks());
    let vf = vehicle();
    let params = vf.params();
    let hover = Command {
        thrust: params.hover_thrust(),
        rates: [0.0; 3],
    };
    let mut env = TaskEnv::new(
        cfg.clone(),
        TaskKind::Stabilize,
        &vf,
        11,
        Protocol::Evaluation,
    );
    let (mut fast, mut lowest) = (0.0f64, f64::INFINITY);
    for _ in 0..400 {
        let s0 = env.reset();
        fast = fast.max(s0.v.xy().norm());
        let mut q = Quadrotor::hovering_at(params.clone(), [0.0; 3]);
        q.body = initial_body(&s0, &params);
        for _ in 0..50 {
            q.step(&hover, 0.02);
            lowest = lowest.min(q.state().p.z);
        }
    }
    // fall_margin_m = 0.5 above the ground; the reset's coarser check agrees within 1 cm.
    assert!(
        lowest >= 0.49,
        "an uncontrolled start reached {lowest} m within 1 s"
    );
    assert!(
        fast > 20.0,
        "evaluation uses the full speed range, saw {fast}"
    );
}

#[test]
fn a_training_stabilize_episode_ends_after_hovering_for_train_hover_truncate_s() {
    let cfg = Arc::new(tasks());
    let hold_s = cfg.file.stabilize.train_hover_truncate_s;
    assert!(hold_s > 0.0, "the shipped config truncates long hovers");
    let vf = vehicle();
    let hold = (hold_s / vf.control_dt()).round() as u32;
    let a = [-0.65f32, 0.0, 0.0, 0.0];
    // Steps until the episode ends, hovering at z_d throughout but for one step at `break_at`
    // (2 m off z_d).
    let run = |protocol, break_at: Option<u32>| {
        let mut env = TaskEnv::new(cfg.clone(), TaskKind::Stabilize, &vf, 4, protocol);
        env.reset();
        let TaskContext::Stabilize { z_d } = *env.context() else {
            unreachable!()
        };
        let hover = QuadState::at_rest(Vector3::new(0.0, 0.0, z_d));
        let off = QuadState::at_rest(Vector3::new(0.0, 0.0, z_d + 2.0));
        for n in 1..=env.max_steps() {
            let s = if Some(n) == break_at { &off } else { &hover };
            let info = env.step(s, s, &a);
            assert_eq!(info.hovering, Some(n) != break_at, "step {n}");
            if info.done() {
                assert!(info.truncated && !info.terminated && info.crash.is_none());
                return n;
            }
        }
        panic!("the episode did not end");
    };
    assert_eq!(run(Protocol::Training, None), hold);
    // The hold must be unbroken: one step off z_d starts it again.
    assert_eq!(run(Protocol::Training, Some(10)), 10 + hold);
    // Evaluation flies episode_s whatever the hover.
    let full = (cfg.file.stabilize.episode_s / vf.control_dt()).round() as u32;
    assert_eq!(run(Protocol::Evaluation, None), full);
}

#[test]
fn stabilize_training_starts_follow_the_curriculum() {
    let cfg = Arc::new(tasks());
    let mut env = TaskEnv::new(cfg, TaskKind::Stabilize, &vehicle(), 2, Protocol::Training);
    let max_at = |env: &mut TaskEnv| {
        (0..300)
            .map(|_| {
                let s = env.reset();
                s.v.x.abs().max(s.v.y.abs())
            })
            .fold(0.0f64, f64::max)
    };
    let early = max_at(&mut env);
    assert!(early <= 2.0 && early > 1.5, "{early}");
    env.set_total_samples(1_000_000);
    let later = max_at(&mut env);
    assert!(later <= 5.19 && later > 4.5, "{later}");
}

#[test]
fn config_files_load_and_errors_name_the_key() {
    let t = tasks();
    assert_eq!(t.track.len(), 6);
    assert_eq!(t.track.name, "figure8");
    let g1 = &t.track.gates[0];
    assert!(close(g1.yaw, 30f64.to_radians(), 1e-12));
    let splits = Track::load(Path::new("config/tracks/splits.toml"), 1.5, 2.1).expect("splits");
    assert_eq!(splits.len(), 6);

    let text = std::fs::read_to_string("config/tasks.toml").unwrap();
    let bad = text.replace("gate_outer_m = 2.1", "gate_outer_m = 1.0");
    let e = quadpilot::config::parse::<TasksFile>(Path::new("tasks.toml"), &bad).unwrap_err();
    assert_eq!(e.key, "racing.gate_outer_m", "{e}");
    let bad = text.replace("episode_s = 8.0", "episode_s = 8.0\nbogus = 1");
    let e = quadpilot::config::parse::<TasksFile>(Path::new("tasks.toml"), &bad).unwrap_err();
    assert_eq!(e.key, "stabilize.bogus", "{e}");

    let track = "name = \"x\"\nstart_centre_m = [0.0, 0.0, 2.0]\nstart_half_extent_m = \
                 [1.0, 1.0, 0.5]\narena_min_m = [-5.0, -5.0, 0.0]\narena_max_m = [5.0, 5.0, \
                 5.0]\n[[gates]]\nx = 1.0\ny = 0.0\nz = 2.0\nyaw_deg = 0.0\n";
    let e = quadpilot::config::parse::<TrackFile>(Path::new("t.toml"), track).unwrap_err();
    assert_eq!(e.key, "gates", "{e}");
    assert!(e.message.contains("at least 2"), "{e}");
}

fn small_vec_env(tasks_list: &[TaskKind], n: usize, seed: u64, threads: usize) -> VecEnv {
    VecEnv::new(&tasks(), &vehicle(), tasks_list, n, seed, threads)
}

/// Actions that vary by env and step but stay near hover.
fn wobble(n: usize, k: usize) -> Vec<[f32; 4]> {
    (0..n)
        .map(|i| {
            let p = (i * 7 + k * 3) as f32;
            [
                -0.62 + 0.05 * (p * 0.37).sin(),
                0.2 * (p * 0.11).sin(),
                0.2 * (p * 0.23).cos(),
                0.0,
            ]
        })
        .collect()
}

#[test]
fn vec_env_rows_are_the_one_observation_builder() {
    let env = small_vec_env(&TaskKind::LEARNED, 9, 4, 1);
    let mut rows = vec![0.0; 9 * INPUT_WIDTH];
    env.observe(&mut rows);
    for i in 0..9 {
        assert_eq!(env.task_of(i), TaskKind::LEARNED[i % 3]);
        let e = env.env(i);
        let mut obs = [0.0f32; 43];
        observe(e.context(), env.state(i), e.a_prev(), &mut obs);
        let mut want = [0.0f32; INPUT_WIDTH];
        pack_input(e.kind().index(), &obs[..obs_len(e.kind())], &mut want);
        assert_eq!(
            &rows[i * INPUT_WIDTH..(i + 1) * INPUT_WIDTH],
            &want[..],
            "env {i}"
        );
        assert_eq!(
            rows[i * INPUT_WIDTH + 43 + i % 3],
            1.0,
            "one-hot of env {i}"
        );
    }
}

#[test]
fn vec_env_is_deterministic_for_a_seed_whatever_the_threads() {
    let run = |threads: usize, seed: u64| {
        let mut env = small_vec_env(&TaskKind::LEARNED, 24, seed, threads);
        let mut out = StepOut::new(24);
        let mut rows = vec![0.0; 24 * INPUT_WIDTH];
        let mut acc = Vec::new();
        for k in 0..150 {
            env.step(&wobble(24, k), &mut out);
            acc.extend_from_slice(&out.rewards);
            env.observe(&mut rows);
            acc.extend_from_slice(&rows);
        }
        acc
    };
    let a = run(1, 9);
    assert_eq!(a, run(1, 9));
    assert_eq!(a, run(3, 9));
    assert_ne!(a, run(1, 10), "another seed gives other episodes");
}

#[test]
fn vec_env_auto_resets_and_keeps_the_final_row() {
    // Zero thrust: every vehicle falls and hits the ground.
    let n = 6;
    let mut env = small_vec_env(&[TaskKind::Racing, TaskKind::Track], n, 1, 2);
    let mut out = StepOut::new(n);
    let fall = vec![[-1.0f32, 0.0, 0.0, 0.0]; n];
    let mut done = vec![false; n];
    for _ in 0..200 {
        env.step(&fall, &mut out);
        for (i, d) in done.iter_mut().enumerate() {
            if out.terminated[i] && !*d {
                *d = true;
                let row = &out.final_rows[i * INPUT_WIDTH..(i + 1) * INPUT_WIDTH];
                assert!(
                    row[2] <= 0.0,
                    "final row of env {i} is the crashed state: z {}",
                    row[2]
                );
                assert_eq!(
                    &row[15..19],
                    &[-1.0, 0.0, 0.0, 0.0],
                    "a_prev in the final row"
                );
                assert!(out.rewards[i] <= -9.9, "crash penalty {}", out.rewards[i]);
                // Already reset: a fresh episode above the ground.
                assert_eq!(env.env(i).steps(), 0);
                assert!(env.state(i).p.z > 0.5);
                let f = out
                    .finished
                    .iter()
                    .find(|f| f.env == i)
                    .expect("finished logged");
                assert_eq!(f.task, env.task_of(i));
                assert!(f.crashed && f.length > 10);
            }
        }
        if done.iter().all(|d| *d) {
            break;
        }
    }
    assert!(
        done.iter().all(|d| *d),
        "every env crashed and reset: {done:?}"
    );
}

#[test]
fn vec_env_truncates_at_the_episode_length() {
    // Racing starts level and at rest, so the hover action holds it until time is up.
    let mut env = small_vec_env(&[TaskKind::Racing], 3, 2, 1);
    let hover = *env.env(0).a_prev();
    let steps = env.env(0).max_steps();
    let mut out = StepOut::new(3);
    for k in 0..steps {
        env.step(&[hover; 3], &mut out);
        let last = k + 1 == steps;
        assert_eq!(out.truncated, vec![last; 3], "step {k}");
        assert_eq!(out.terminated, vec![false; 3]);
    }
    assert_eq!(out.finished.len(), 3);
    assert!(out.finished.iter().all(|f| !f.crashed && f.length == steps));
}

#[test]
fn vec_env_curriculum_follows_the_sample_count() {
    let mut env = small_vec_env(&[TaskKind::Stabilize, TaskKind::Track], 4, 1, 1);
    assert_eq!(env.curriculum_level(TaskKind::Stabilize), 2.0);
    assert_eq!(env.curriculum_level(TaskKind::Track), 1.0);
    assert!(env.curriculum_level(TaskKind::Racing).is_nan());
    // two tasks with two environments each: each task's curriculum sees half the samples
    env.set_total_samples(2_000_000);
    assert!(close(
        env.curriculum_level(TaskKind::Stabilize),
        5.187_484_9,
        1e-6
    ));
    assert_eq!(env.curriculum_level(TaskKind::Track), 11.0);
}

#[test]
fn the_one_track_experiment_config_is_the_shipped_one_but_for_the_keys_it_turns_off() {
    // docs/RESULTS.md's architecture comparison trains with config/experiments/one-track:
    // it must not drift from config/tasks.toml in anything but the keys it exists to change.
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("config");
    let shipped = TasksConfig::load(&dir.join("tasks.toml")).unwrap();
    let one = TasksConfig::load(&dir.join("experiments/one-track/tasks.toml")).unwrap();
    assert_eq!(one.training_tracks.len(), 1);
    assert_eq!(one.file.racing.gate_centre, 0.0);
    assert_eq!(*one.track, *shipped.track, "the same track");
    assert_eq!(one.file.stabilize.ground_approach, 0.0);
    assert_eq!(one.file.stabilize.train_hover_truncate_s, 0.0);
    assert_eq!(one.file.stabilize.stopped, 0.0);
    assert_eq!(one.file.stabilize.yaw_rate, 0.0);
    assert_eq!(one.file.training_link.share, 0.0);
    let mut patched = shipped.file.clone();
    patched.racing.training_tracks.clear();
    patched.racing.gate_centre = 0.0;
    patched.stabilize.ground_approach = 0.0;
    patched.stabilize.train_hover_truncate_s = 0.0;
    patched.stabilize.stopped = 0.0;
    patched.stabilize.yaw_rate = 0.0;
    patched.training_link = one.file.training_link.clone();
    assert_eq!(
        one.file.randomisation.share, 0.0,
        "the comparison flies one vehicle"
    );
    patched.randomisation = one.file.randomisation.clone();
    patched.racing.track_file = one.file.racing.track_file.clone();
    assert_eq!(one.file, patched);
}

#[test]
fn the_ablation_configs_are_one_track_but_for_what_they_ablate() {
    // docs/RESULTS.md's ablations of the architecture comparison: each folder is one-track
    // with one thing changed, so a difference in its table is that thing's.
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("config/experiments");
    let one = TasksConfig::load(&dir.join("one-track/tasks.toml")).unwrap();
    let paper = TasksConfig::load(&dir.join("one-track-paper-rewards/tasks.toml")).unwrap();
    let f = &paper.file;
    // The paper's Table "reward parameters": alpha2, beta1, beta3, lambda1.
    assert_eq!(
        (
            f.racing.perception,
            f.stabilize.height,
            f.stabilize.velocity,
            f.track.velocity
        ),
        (0.025, -2e-3, -4e-5, -2e-4)
    );
    let mut patched = one.file.clone();
    assert_ne!(
        patched.stabilize.height, f.stabilize.height,
        "one-track rescales"
    );
    patched.racing.perception = f.racing.perception;
    patched.stabilize.height = f.stabilize.height;
    patched.stabilize.velocity = f.stabilize.velocity;
    patched.track.velocity = f.track.velocity;
    assert_eq!(*f, patched);

    let flat = TasksConfig::load(&dir.join("one-track-no-curriculum/tasks.toml")).unwrap();
    let (s, t) = (&flat.file.stabilize.curriculum, &flat.file.track.curriculum);
    // From the first sample, the starts and references evaluation draws.
    for samples in [0, 1_000_000] {
        let l = stabilize_limits(s, samples);
        assert_eq!(
            (l.xy, l.z),
            (s.max_xy_mps, s.max_z_mps),
            "stabilize at {samples}"
        );
        let l = track_limits(t, samples);
        assert_eq!(
            (l.xy, l.z),
            (t.max_xy_mps, t.max_z_mps),
            "track at {samples}"
        );
    }
    let l = stabilize_limits(&one.file.stabilize.curriculum, 0);
    assert!(l.xy < s.max_xy_mps, "one-track starts slow: {l:?}");
    let mut patched = one.file.clone();
    patched.stabilize.curriculum = s.clone();
    patched.track.curriculum = t.clone();
    assert_eq!(flat.file, patched);

    // The rest of each folder is one-track's (links to it), byte for byte.
    for exp in ["one-track-paper-rewards", "one-track-no-curriculum"] {
        for file in ["classical.toml", "quadrotor.toml", "train.toml"] {
            let read = |d: &str| std::fs::read_to_string(dir.join(d).join(file)).unwrap();
            assert_eq!(read(exp), read("one-track"), "{exp}/{file}");
        }
    }
}

#[test]
fn the_track_off_link_experiment_config_is_the_shipped_one_but_for_the_links_tasks() {
    // docs/RESULTS.md's "Track off the degraded link" trained with this directory; it is
    // the shipped config with track off the training link, and must stay so to mean anything.
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("config");
    let shipped = TasksConfig::load(&dir.join("tasks.toml")).unwrap();
    let exp = TasksConfig::load(&dir.join("experiments/track-off-link/tasks.toml")).unwrap();
    assert!(shipped.file.training_link.tasks.contains(&TaskKind::Track));
    assert_eq!(exp.file.training_link.tasks, vec![TaskKind::Stabilize]);
    assert_eq!(*exp.track, *shipped.track, "the same track");
    assert_eq!(exp.training_tracks.len(), shipped.training_tracks.len());
    for (a, b) in exp.training_tracks.iter().zip(&shipped.training_tracks) {
        assert_eq!(**a, **b, "the same training tracks");
    }
    let mut patched = shipped.file.clone();
    patched.training_link.tasks = vec![TaskKind::Stabilize];
    patched.racing.track_file = exp.file.racing.track_file.clone();
    patched.racing.training_tracks = exp.file.racing.training_tracks.clone();
    assert_eq!(exp.file, patched);
}

#[test]
fn vec_env_delays_the_actions_of_the_tasks_the_training_link_names() {
    // Every stabilize episode 2 steps late, racing and track on a perfect link (the channel's
    // own timing is unit-tested in src/tasks/channel.rs).
    let mut cfg = tasks();
    cfg.file.training_link.tasks = vec![TaskKind::Stabilize];
    (
        cfg.file.training_link.share,
        cfg.file.training_link.delay_steps,
    ) = (1.0, [2, 2]);
    cfg.file.training_link.hold_probability = 0.0;
    let env = VecEnv::new(&cfg, &vehicle(), &TaskKind::LEARNED, 6, 3, 1);
    for i in 0..6 {
        let want = if env.task_of(i) == TaskKind::Stabilize {
            2
        } else {
            0
        };
        assert_eq!(
            env.channel(i).delay_steps(),
            want,
            "env {i} ({})",
            env.task_of(i)
        );
    }
    // A task's own share replaces `share`: track named, but at 0, flies a perfect link.
    cfg.file.training_link.tasks = vec![TaskKind::Stabilize, TaskKind::Track];
    cfg.file.training_link.share_by_task.track = Some(0.0);
    let env = VecEnv::new(&cfg, &vehicle(), &TaskKind::LEARNED, 6, 3, 1);
    for i in 0..6 {
        let want = if env.task_of(i) == TaskKind::Stabilize {
            2
        } else {
            0
        };
        assert_eq!(env.channel(i).delay_steps(), want, "env {i}");
    }
    // The shipped config degrades stabilize and track only.
    let shipped = tasks().file.training_link;
    assert!(!shipped.tasks.contains(&TaskKind::Racing), "{shipped:?}");
    assert!(
        shipped.share > 0.0 && shipped.delay_steps[1] >= 3,
        "{shipped:?}"
    );
}

#[test]
fn vec_env_flies_each_episode_of_the_named_tasks_on_a_drawn_vehicle() {
    // Every stabilize episode on a drawn vehicle, racing and track on the configured one; a
    // new episode draws again. The physics of a drawn vehicle is tests/physics.rs's.
    let mut cfg = tasks();
    let r = &mut cfg.file.randomisation;
    (r.tasks, r.share) = (vec![TaskKind::Stabilize], 1.0);
    let nominal = vehicle().params();
    let mut env = VecEnv::new(&cfg, &vehicle(), &TaskKind::LEARNED, 6, 3, 1);
    let mut first = Vec::new();
    for i in 0..6 {
        let v = env.vehicle(i).clone();
        if env.task_of(i) == TaskKind::Stabilize {
            assert_ne!(v, nominal, "env {i} draws");
            assert!(
                (0.8 * nominal.mass..=1.2 * nominal.mass).contains(&v.mass),
                "{v:?}"
            );
            assert!((0.7..=1.0 / 0.7).contains(&v.thrust_response), "{v:?}");
        } else {
            assert_eq!(v, nominal, "env {i} ({}) flies the config", env.task_of(i));
        }
        first.push(v);
    }
    env.reset_all();
    for i in 0..6 {
        if env.task_of(i) == TaskKind::Stabilize {
            assert_ne!(*env.vehicle(i), first[i], "env {i} draws anew per episode");
        }
    }
    // Shipped and one-track: the comparison setting never randomises.
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("config");
    let one = TasksConfig::load(&dir.join("experiments/one-track/tasks.toml")).unwrap();
    let mut plain = VecEnv::new(&one, &vehicle(), &TaskKind::LEARNED, 6, 3, 1);
    plain.reset_all();
    assert!((0..6).all(|i| *plain.vehicle(i) == nominal));
}

#[test]
fn a_calibrated_thrust_gives_a_drawn_vehicle_the_nominal_acceleration_per_newton() {
    // `[randomisation] thrust_calibrated`: the daemon's converged hover-throttle estimate
    // scales the newtons by mass x hover throttle, so a vehicle 25 % heavier than configured
    // answers a command as the configured one does; without it, it falls behind. The three
    // batches start alike (the draws have their own stream, the starts theirs).
    let with = |share: f64, calibrated: bool| {
        let mut cfg = tasks();
        let r = &mut cfg.file.randomisation;
        (r.tasks, r.share, r.thrust_calibrated) = (vec![TaskKind::Track], share, calibrated);
        (r.mass, r.hover_throttle) = ([1.25, 1.25], [1.0, 1.0]);
        (r.rate_bandwidth, r.motor_tau, r.drag) = ([1.0, 1.0], [1.0, 1.0], [1.0, 1.0]);
        r.px4_rate_loop_share = 0.0;
        VecEnv::new(&cfg, &vehicle(), &[TaskKind::Track], 4, 9, 1)
    };
    let (mut nominal, mut plain, mut calibrated) =
        (with(0.0, false), with(1.0, false), with(1.0, true));
    let map = vehicle().action_map();
    let hover = vehicle().params().hover_thrust();
    let climb = map.action(&quadpilot::physics::Command {
        thrust: 1.3 * hover,
        rates: [0.0; 3],
    });
    let mut out = StepOut::new(4);
    for i in 0..4 {
        assert_eq!(nominal.state(i).v, calibrated.state(i).v, "the same start");
    }
    for _ in 0..10 {
        for env in [&mut nominal, &mut plain, &mut calibrated] {
            env.step(&[climb; 4], &mut out);
        }
    }
    for i in 0..4 {
        let vz = |e: &VecEnv| e.state(i).v.z;
        let behind = (vz(&plain) - vz(&nominal)).abs();
        let off = (vz(&calibrated) - vz(&nominal)).abs();
        assert!(
            behind > 0.1,
            "env {i}: the heavy vehicle falls behind ({behind} m/s)"
        );
        assert!(
            off < 0.1 * behind,
            "env {i}: calibrated {off} m/s off the nominal vehicle, uncalibrated {behind}"
        );
    }
}

#[test]
fn vec_env_widens_its_draws_and_link_with_the_run_samples() {
    // `widen_over`: a run's first episodes fly the configured vehicle over the shortest delay
    // with no loss; once widened, the full ranges. A stabilize-only batch on a drawn vehicle
    // and a degraded link in every episode.
    let mut cfg = tasks();
    let r = &mut cfg.file.randomisation;
    (r.tasks, r.share, r.px4_rate_loop_share) = (vec![TaskKind::Stabilize], 1.0, 0.0);
    r.widen_over = Some("10M".into());
    let l = &mut cfg.file.training_link;
    (l.tasks, l.share, l.delay_steps, l.hold_probability) =
        (vec![TaskKind::Stabilize], 1.0, [1, 4], 0.2);
    l.widen_over = Some("10M".into());
    let nominal = vehicle().params();
    let mut env = VecEnv::new(&cfg, &vehicle(), &[TaskKind::Stabilize], 8, 5, 1);
    for _ in 0..3 {
        for i in 0..8 {
            assert_eq!(*env.vehicle(i), nominal, "env {i} starts on the config");
            let ch = env.channel(i);
            assert_eq!((ch.delay_steps(), ch.hold_probability()), (1, 0.0));
        }
        env.reset_all();
    }
    env.set_run_samples(10_000_000);
    env.reset_all();
    let drawn = (0..8).filter(|&i| *env.vehicle(i) != nominal).count();
    assert_eq!(drawn, 8, "widened, every episode draws");
    assert!((0..8).all(|i| env.channel(i).hold_probability() == 0.2));
    let mut longest = 0;
    for _ in 0..20 {
        env.reset_all();
        longest = longest.max((0..8).map(|i| env.channel(i).delay_steps()).max().unwrap());
    }
    assert_eq!(longest, 4);
}
