//! Physical-meaning tests of the shared quadrotor model (issue 2 acceptance).

use nalgebra::{Matrix3, Vector3};
use quadpilot::physics::batch::BatchSim;
use quadpilot::physics::model::{self, Actuation, Command, RateFilter, RigidBody, VehicleParams};
use quadpilot::physics::{Px4RateGains, Quadrotor, QuadrotorFile, Variation};
use rand::{Rng, SeedableRng};

fn paper() -> VehicleParams {
    QuadrotorFile::load_default()
        .expect("config/quadrotor.toml")
        .params()
}

fn rigid() -> VehicleParams {
    paper().rigid_body_only()
}

fn wrench(thrust: f64, torque: [f64; 3]) -> Actuation<f64> {
    Actuation::Wrench { thrust, torque }
}

#[test]
fn config_file_is_the_paper_vehicle() {
    let p = paper();
    assert_eq!(p, VehicleParams::paper());
    // thrust-to-weight 5.78
    let twr = p.thrust_max() / (p.mass * p.gravity);
    assert!((twr - 5.78).abs() < 0.01, "thrust to weight {twr}");
}

#[test]
fn hover_holds_position_within_1mm_for_10s() {
    for params in [paper(), rigid()] {
        let hover = params.hover_thrust();
        let mut quad = Quadrotor::hovering_at(params, [1.0, -2.0, 3.0]);
        let cmd = Command {
            thrust: hover,
            rates: [0.0; 3],
        };
        for _ in 0..500 {
            quad.step(&cmd, 0.02);
        }
        let s = quad.state();
        let err = (s.p - Vector3::new(1.0, -2.0, 3.0)).norm();
        assert!((quad.t - 10.0).abs() < 1e-9);
        assert!(err < 1e-3, "drifted {err} m");
    }
}

#[test]
fn free_fall_matches_half_g_t_squared() {
    let params = rigid();
    let mut quad = Quadrotor::hovering_at(params.clone(), [0.0, 0.0, 100.0]);
    quad.advance(&wrench(0.0, [0.0; 3]), 2000);
    let t: f64 = 2.0;
    let expect = 100.0 - 0.5 * params.gravity * t * t;
    assert!(
        (quad.body.p[2] - expect).abs() < 1e-9,
        "z {}",
        quad.body.p[2]
    );
    assert!((quad.body.v[2] + params.gravity * t).abs() < 1e-9);
    // The full model with motors spun down falls the same way (drag is zero at rest, grows).
    let mut full = Quadrotor::hovering_at(paper(), [0.0, 0.0, 100.0]);
    full.body.motors = [0.0; 4];
    full.step(
        &Command {
            thrust: 0.0,
            rates: [0.0; 3],
        },
        0.2,
    );
    // linear drag (0.2 N s/m along z) slows the fall by about 4 mm over 0.2 s
    let expect = 100.0 - 0.5 * 9.81 * 0.04;
    let slowed = full.body.p[2] - expect;
    assert!(
        slowed > 0.002 && slowed < 0.008,
        "drag changed the fall by {slowed} m"
    );
}

fn assert_matrix(a: &Matrix3<f64>, b: &Matrix3<f64>, tol: f64) {
    let d = (a - b).abs().max();
    assert!(d < tol, "\n{a}\n!=\n{b}\n(max diff {d})");
}

#[test]
fn yaw_of_90_degrees_gives_the_hand_computed_rotation() {
    let params = rigid();
    let mut quad = Quadrotor::hovering_at(params, [0.0, 0.0, 5.0]);
    quad.body.w = [0.0, 0.0, std::f64::consts::FRAC_PI_2];
    quad.advance(&wrench(0.0, [0.0; 3]), 1000);
    #[rustfmt::skip]
    let expect = Matrix3::new(
        0.0, -1.0, 0.0,
        1.0,  0.0, 0.0,
        0.0,  0.0, 1.0,
    );
    assert_matrix(&quad.state().rotation(), &expect, 1e-9);
}

#[test]
fn pitch_up_of_30_degrees_gives_the_hand_computed_rotation() {
    // Nose up in FLU is a negative rotation about body y (y points left).
    let params = rigid();
    let mut quad = Quadrotor::hovering_at(params, [0.0, 0.0, 5.0]);
    quad.body.w = [0.0, -std::f64::consts::FRAC_PI_6, 0.0];
    quad.advance(&wrench(0.0, [0.0; 3]), 1000);
    let (c, s) = (3f64.sqrt() / 2.0, 0.5);
    #[rustfmt::skip]
    let expect = Matrix3::new(
        c,   0.0, -s,
        0.0, 1.0, 0.0,
        s,   0.0, c,
    );
    let r = quad.state().rotation();
    assert_matrix(&r, &expect, 1e-9);
    // the nose (body x) points up and forward
    assert!(r[(2, 0)] > 0.49);
    // thrust now has a backward component: a pitched-up quad decelerates when moving forward
    let a = model::rotate(quad.body.q, [0.0, 0.0, 1.0]);
    assert!(a[0] < -0.49, "{a:?}");
}

#[test]
fn torque_free_tumble_conserves_angular_momentum_and_energy() {
    let params = rigid();
    let j = params.inertia;
    let mut quad = Quadrotor::hovering_at(params, [0.0; 3]);
    quad.body.w = [3.0, 0.5, 4.0];
    let momentum = |b: &RigidBody<f64>| {
        let jw = [j[0] * b.w[0], j[1] * b.w[1], j[2] * b.w[2]];
        Vector3::from(model::rotate(b.q, jw))
    };
    let energy = |b: &RigidBody<f64>| 0.5 * (0..3).map(|i| j[i] * b.w[i] * b.w[i]).sum::<f64>();
    let (l0, e0) = (momentum(&quad.body), energy(&quad.body));
    for _ in 0..5 {
        quad.advance(&wrench(0.0, [0.0; 3]), 1000);
        let l = momentum(&quad.body);
        assert!(
            (l - l0).norm() / l0.norm() < 1e-9,
            "L drift {}",
            (l - l0).norm()
        );
        assert!(((energy(&quad.body) - e0) / e0).abs() < 1e-9);
    }
    // and the body rates really did change (gyroscopic coupling is live)
    assert!((quad.body.w[1] - 0.5).abs() > 1e-3);
}

#[test]
fn quaternion_stays_unit() {
    let mut quad = Quadrotor::hovering_at(paper(), [0.0, 0.0, 50.0]);
    let mut rng = rand::rngs::StdRng::seed_from_u64(7);
    for _ in 0..500 {
        let cmd = Command {
            thrust: rng.random_range(0.0..34.0),
            rates: [
                rng.random_range(-6.0..6.0),
                rng.random_range(-6.0..6.0),
                rng.random_range(-2.0..2.0),
            ],
        };
        quad.step(&cmd, 0.02);
        let n: f64 = quad.body.q.iter().map(|x| x * x).sum::<f64>().sqrt();
        assert!((n - 1.0).abs() < 1e-12, "|q| = {n}");
    }
}

#[test]
fn motor_lag_reaches_63_percent_at_one_time_constant() {
    let params = paper();
    let tau = params.motor_time_constant;
    let f0 = params.hover_thrust() / 4.0;
    let mut quad = Quadrotor::hovering_at(params.clone(), [0.0, 0.0, 10.0]);
    let thrust = 2.0 * params.hover_thrust();
    let n = (tau / params.substep).round() as usize;
    quad.advance(
        &Actuation::Rates(Command {
            thrust,
            rates: [0.0; 3],
        }),
        n,
    );
    let f1 = thrust / 4.0;
    for m in quad.body.motors {
        let frac = (m - f0) / (f1 - f0);
        assert!(
            (frac - 0.632).abs() < 0.005,
            "reached {frac} at one time constant"
        );
    }
}

#[test]
fn body_rate_step_is_tracked() {
    let params = paper();
    let dt = params.substep;
    let hover = params.hover_thrust();
    let mut quad = Quadrotor::hovering_at(params, [0.0, 0.0, 10.0]);
    let target = 2.0;
    let act = Actuation::Rates(Command {
        thrust: hover,
        rates: [target, 0.0, 0.0],
    });
    let (mut t10, mut t90, mut peak) = (None, None, 0.0f64);
    let mut at_400ms = 0.0;
    for k in 1..=600 {
        quad.advance(&act, 1);
        let w = quad.body.w[0];
        let t = k as f64 * dt;
        if t10.is_none() && w >= 0.1 * target {
            t10 = Some(t);
        }
        if t90.is_none() && w >= 0.9 * target {
            t90 = Some(t);
        }
        peak = peak.max(w);
        if k == 400 {
            at_400ms = w;
        }
    }
    let rise = t90.expect("reached 90 %") - t10.expect("reached 10 %");
    let overshoot = (peak - target) / target;
    assert!(rise < 0.15, "rise time {rise} s");
    assert!(
        rise > 0.02,
        "rise time {rise} s is faster than the motors allow"
    );
    assert!(overshoot < 0.15, "overshoot {overshoot}");
    assert!(
        (at_400ms - target).abs() < 0.05 * target,
        "not settled: {at_400ms}"
    );
    // the other axes stay quiet
    assert!(quad.body.w[1].abs() < 0.05 && quad.body.w[2].abs() < 0.05);
}

#[test]
fn batch_and_single_stepping_agree_bit_for_bit() {
    let params = paper();
    let n = 37; // not a multiple of the lane count
    let mut rng = rand::rngs::StdRng::seed_from_u64(3);
    let mut batch = BatchSim::new(params.clone(), n, 2);
    let mut singles = Vec::new();
    let mut cmds = Vec::new();
    for i in 0..n {
        let mut q = [
            1.0,
            rng.random_range(-0.3..0.3),
            rng.random_range(-0.3..0.3),
            rng.random_range(-0.3..0.3),
        ];
        let norm = q.iter().map(|x: &f64| x * x).sum::<f64>().sqrt();
        q.iter_mut().for_each(|x| *x /= norm);
        let b = RigidBody {
            p: [
                rng.random_range(-5.0..5.0),
                rng.random_range(-5.0..5.0),
                rng.random_range(1.0..5.0),
            ],
            q,
            v: [
                rng.random_range(-10.0..10.0),
                rng.random_range(-10.0..10.0),
                rng.random_range(-3.0..3.0),
            ],
            w: [
                rng.random_range(-3.0..3.0),
                rng.random_range(-3.0..3.0),
                rng.random_range(-1.0..1.0),
            ],
            motors: [
                rng.random_range(0.0..8.5),
                rng.random_range(0.0..8.5),
                rng.random_range(0.0..8.5),
                rng.random_range(0.0..8.5),
            ],
            rate_integral: [0.0; 3],
            rate_filter: RateFilter::settled([0.0; 3]),
        };
        let cmd = Command {
            thrust: rng.random_range(0.0..34.0),
            rates: [
                rng.random_range(-6.0..6.0),
                rng.random_range(-6.0..6.0),
                rng.random_range(-2.0..2.0),
            ],
        };
        batch.set(i, &b);
        batch.set_command(i, &cmd);
        singles.push(b);
        cmds.push(cmd);
    }
    batch.advance(20);
    for i in 0..n {
        let mut b = singles[i];
        for _ in 0..20 {
            model::substep(&params, &mut b, &Actuation::Rates(cmds[i]));
        }
        assert_eq!(batch.get(i), b, "vehicle {i} differs");
    }
}

/// Each vehicle of a batch may fly its own numbers, PX4's rate loop included, and still
/// follows exactly the trajectory the single-vehicle path gives it.
#[test]
fn batch_vehicles_with_their_own_numbers_step_as_single_vehicles_do() {
    let base = paper();
    let n = 13;
    let mut batch = BatchSim::new(base.clone(), n, 2);
    let mut singles = Vec::new();
    for i in 0..n {
        let v = Variation {
            mass: 0.8 + 0.03 * i as f64,
            hover_throttle: 0.7 + 0.05 * i as f64,
            rate_bandwidth: 0.5 + 0.1 * i as f64,
            motor_tau: 2.0 - 0.1 * i as f64,
            drag: 0.2 * i as f64,
            px4_rate_loop: (i % 3 == 0).then_some(Px4RateGains::DEFAULTS),
        };
        let p = v.apply(&base);
        batch.set_vehicle(i, &p).expect("same switches");
        let mut b = RigidBody::at_rest([0.0, 0.0, 2.0], p.hover_thrust() / 4.0);
        b.w = [0.3 * i as f64, -0.2, 0.1];
        b.rate_filter = RateFilter::settled(b.w);
        let cmd = Command {
            thrust: 4.0 + i as f64,
            rates: [2.0, -1.0 + 0.2 * i as f64, 0.5],
        };
        batch.set(i, &b);
        batch.set_command(i, &cmd);
        singles.push((p, b, cmd));
    }
    batch.advance(50);
    for (i, (p, b, cmd)) in singles.iter_mut().enumerate() {
        for _ in 0..50 {
            model::substep(p, b, &Actuation::Rates(*cmd));
        }
        assert_eq!(batch.get(i), *b, "vehicle {i} differs");
        assert_eq!(batch.vehicle(i), p);
        let s = batch.quad_state(i, 0.05);
        assert_eq!(
            s.acc,
            Vector3::from(model::acceleration(p, b)),
            "acc of {i} uses its own mass"
        );
    }
    let mut other = base.clone();
    other.drag = !other.drag;
    assert!(
        batch.set_vehicle(0, &other).is_err(),
        "the switches are the batch's"
    );
}

/// PX4's PID, with PX4's default gains on the paper's vehicle, holds a rate step as a flight
/// controller must: it gets to the commanded roll rate within 0.1 s, settles there, and the
/// response is faster than the emulator's PI (PX4's defaults are stiff for a 0.6 kg vehicle
/// with thrust-to-weight 5.8).
#[test]
fn px4_rate_loop_follows_a_roll_rate_step() {
    let pi = paper();
    let px4 = Variation {
        px4_rate_loop: Some(Px4RateGains::DEFAULTS),
        ..Variation::NOMINAL
    }
    .apply(&pi);
    let cmd = Command {
        thrust: pi.hover_thrust(),
        rates: [3.0, 0.0, 0.0],
    };
    let reach = |p: &VehicleParams| {
        let mut q = Quadrotor::hovering_at(p.clone(), [0.0, 0.0, 10.0]);
        let mut first = None;
        let mut late_dev = 0.0f64;
        for step in 0..300 {
            q.advance(&Actuation::Rates(cmd), 1);
            let w = q.body.w[0];
            if first.is_none() && w >= 0.9 * 3.0 {
                first = Some(step as f64 * p.substep);
            }
            if step >= 200 {
                late_dev = late_dev.max((w - 3.0).abs());
            }
        }
        (first, late_dev, q.body.w[1].abs())
    };
    let (t_pi, dev_pi, _) = reach(&pi);
    let (t_px4, dev_px4, cross) = reach(&px4);
    let t_px4 = t_px4.expect("PX4 loop reaches 90 % of the step");
    assert!(t_px4 < 0.1, "PX4 loop reaches 2.7 rad/s after {t_px4} s");
    assert!(
        dev_px4 < 0.15,
        "PX4 loop settles: {dev_px4} rad/s off after 0.2 s"
    );
    assert!(cross < 0.2, "pitch stays still: {cross} rad/s");
    assert!(
        t_px4 < t_pi.expect("PI reaches it too"),
        "{t_px4} vs {t_pi:?}"
    );
    eprintln!("90 % of a 3 rad/s roll step: PX4 {t_px4:.3} s, PI {t_pi:?} s; after 0.2 s within {dev_px4:.3} / {dev_pi:.3} rad/s");
}

/// PX4 runs its rate PID at IMU_GYRO_RATEMAX, not at the emulator's 1 kHz sub-step: the motor
/// commands change only when the loop runs (every 4th sub-step at 250 Hz; 2 or 3 apart, 400
/// a second, at PX4's default 400 Hz) and hold in between; at 1 kHz or above, and at 0, it
/// runs every sub-step. A slower loop still follows the step, later and with more overshoot.
#[test]
fn px4_rate_loop_runs_at_imu_gyro_ratemax_and_holds_between() {
    let pi = paper();
    let at = |hz: f64| {
        Variation {
            px4_rate_loop: Some(Px4RateGains {
                loop_rate_hz: hz,
                ..Px4RateGains::DEFAULTS
            }),
            ..Variation::NOMINAL
        }
        .apply(&pi)
    };
    let cmd = Command {
        thrust: pi.hover_thrust(),
        rates: [3.0, 0.0, 0.0],
    };
    // The sub-steps at which the loop ran over 1 s (its phase restarts there); the roll rate's
    // peak; the trajectory. Between runs the motor commands must not move.
    let fly = |p: &VehicleParams| {
        let mut q = Quadrotor::hovering_at(p.clone(), [0.0, 0.0, 10.0]);
        let mut runs = Vec::new();
        let mut peak = 0.0f64;
        let mut trace = Vec::new();
        for step in 0..1000 {
            let (phase, held) = (q.body.rate_filter.phase, q.body.rate_filter.held);
            q.advance(&Actuation::Rates(cmd), 1);
            let f = q.body.rate_filter;
            if f.phase <= phase {
                runs.push(step);
            } else {
                assert_eq!(f.held, held, "step {step}: the motors hold between runs");
            }
            peak = peak.max(q.body.w[0]);
            trace.push(q.body);
        }
        (runs, peak, trace)
    };
    let (c250, peak250, _) = fly(&at(250.0));
    assert_eq!(c250.len(), 250, "250 runs in 1 s");
    assert!(
        c250.windows(2).all(|w| w[1] - w[0] == 4),
        "250 Hz: every 4th sub-step"
    );
    let (c400, peak400, _) = fly(&at(400.0));
    let gaps: std::collections::BTreeSet<usize> = c400.windows(2).map(|w| w[1] - w[0]).collect();
    assert!(
        gaps.iter().all(|g| [2, 3].contains(g)),
        "400 Hz: 2 or 3 sub-steps apart, {gaps:?}"
    );
    assert!((399..=401).contains(&c400.len()), "{} runs", c400.len());
    let (c1k, peak1k, t1k) = fly(&at(1000.0));
    let (_, _, t0) = fly(&at(0.0));
    let (_, _, t8k) = fly(&at(8000.0));
    assert_eq!(c1k.len(), 1000, "1 kHz: every sub-step");
    assert_eq!(t1k, t0, "0 Hz runs the loop every sub-step, as 1 kHz does");
    assert_eq!(t1k, t8k, "above the sub-step's rate: every sub-step");
    // Each follows the step; the slower the loop, the larger the overshoot.
    assert!(peak1k > 2.7 && peak400 > 2.7 && peak250 > 2.7);
    assert!(
        peak250 > peak1k,
        "250 Hz overshoots more: {peak250} vs {peak1k}"
    );
    eprintln!("roll-rate peak of a 3 rad/s step: 1 kHz {peak1k:.3}, 400 Hz {peak400:.3}, 250 Hz {peak250:.3}");
}

#[derive(serde::Deserialize)]
struct Reference {
    mass_kg: f64,
    inertia_kg_m2: [f64; 3],
    gravity: [f64; 3],
    cases: Vec<Case>,
}

#[derive(serde::Deserialize)]
struct Case {
    name: String,
    thrust_n: f64,
    torque_nm: [f64; 3],
    initial_state: Vec<f64>,
    samples: Vec<Sample>,
}

#[derive(serde::Deserialize)]
struct Sample {
    t: f64,
    state: Vec<f64>,
}

#[test]
fn rigid_body_core_reproduces_the_independent_reference() {
    let path = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/data/rigid_body_reference.json"
    );
    let r: Reference = serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
    let params = rigid();
    assert_eq!(r.mass_kg, params.mass);
    assert_eq!(r.inertia_kg_m2, params.inertia);
    assert_eq!(r.gravity, [0.0, 0.0, -params.gravity]);
    assert_eq!(r.cases.len(), 6);
    for case in &r.cases {
        let s = &case.initial_state;
        let mut body = RigidBody {
            p: [s[0], s[1], s[2]],
            q: [s[3], s[4], s[5], s[6]],
            v: [s[7], s[8], s[9]],
            w: [s[10], s[11], s[12]],
            motors: [0.0; 4],
            rate_integral: [0.0; 3],
            rate_filter: RateFilter::settled([0.0; 3]),
        };
        let act = wrench(case.thrust_n, case.torque_nm);
        let mut t = 0.0;
        let (mut worst_p, mut worst_qw) = (0.0f64, 0.0f64);
        for sample in &case.samples {
            let n = ((sample.t - t) / params.substep).round() as usize;
            for _ in 0..n {
                model::substep(&params, &mut body, &act);
            }
            t = sample.t;
            let e = &sample.state;
            for i in 0..3 {
                worst_p = worst_p.max((body.p[i] - e[i]).abs());
                worst_qw = worst_qw.max((body.w[i] - e[10 + i]).abs());
            }
            for i in 0..4 {
                worst_qw = worst_qw.max((body.q[i] - e[3 + i]).abs());
            }
        }
        assert!(
            (t - 2.0).abs() < 1e-9,
            "{}: reference spans {t} s",
            case.name
        );
        assert!(worst_p < 1e-4, "{}: position off by {worst_p} m", case.name);
        assert!(
            worst_qw < 1e-5,
            "{}: quaternion/rates off by {worst_qw}",
            case.name
        );
    }
}
