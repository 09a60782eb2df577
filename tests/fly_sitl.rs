//! `quadpilot fly` against `quadpilot sitl`, both real processes talking MAVLink over UDP on
//! loopback (issue 7's acceptance): take off, hover and land on PX4 and ArduPilot, in lockstep
//! and in real time, from the estimator and from Vicon; every failsafe triggered for real
//! (stale state and a lost link through a proxy that drops datagrams, a NaN policy file, the
//! geofence, the tilt limit, an injected deadline overrun, an operator kill), each logging its
//! reason and ending hovering or landed and disarmed; SIGINT landing; the learned policy's
//! tasks when `policies/mtrl.onnx` exists.
//!
//! Most flights run in lockstep (the SITL advances one control period per setpoint), so a
//! 15 s flight takes a second or two of wall time.

mod fly_rig;

use fly_rig::*;
use quadpilot::scenario::proxy::{Cue, Due, LinkMode};
use std::time::Duration;

const LIMIT: Duration = Duration::from_secs(60);

#[test]
fn px4_lockstep_takeoff_hover_land() {
    let f = Flight::new("px4-hover");
    let o = f.run(&["--lockstep"], &[], LIMIT);
    assert_clean_hover(&o);
    // The handshake went in the order PX4 needs: setpoints, then OFFBOARD, then arming.
    let ev = events(&o.log);
    let streaming = ev.find("phase connecting -> streaming").expect("streaming");
    let offboard = ev.find("offboard: accepted").expect("offboard acked");
    let arm = ev.find("arm: accepted").expect("arm acked");
    assert!(streaming < offboard && offboard < arm, "{ev}");
    // Setpoints carry hover-ish thrust in the task: the log's thrust against the curve.
    let thrust = mean_in_phase(&o.log, "thrust_n", "task");
    assert!((thrust - 0.6 * 9.81).abs() < 0.6, "hover thrust {thrust}");
}

#[test]
fn realtime_flight_reaches_the_same_hover_as_lockstep() {
    let lock = Flight::new("hover-lockstep");
    let a = lock.run(&["--lockstep"], &[], LIMIT);
    assert_clean_hover(&a);
    let real = Flight::new("hover-realtime");
    real.set("fly.trigger", "\"clock\"");
    let b = real.run(&["--realtime"], &[], LIMIT);
    assert_clean_hover(&b);
    for c in ["px", "py", "pz"] {
        let (x, y) = (
            mean_in_phase(&a.log, c, "task"),
            mean_in_phase(&b.log, c, "task"),
        );
        assert!(
            (x - y).abs() < 0.05,
            "{c}: lockstep {x:.3} vs realtime {y:.3}"
        );
    }
    // Real time really ran on the wall clock: ticks at the control rate.
    let t = b.log.f64s("t").unwrap();
    let span = t.last().unwrap() - t.first().unwrap();
    let rate = t.len() as f64 / span;
    assert!(
        (rate - 50.0).abs() < 5.0,
        "real-time tick rate {rate:.1} Hz"
    );
}

#[test]
fn vicon_path_flies_the_same_hover() {
    let f = Flight::new("vicon-hover");
    f.set("fly.state_source", "\"vicon\"")
        .set("fly.forward_mocap", "\"vision_position_estimate\"")
        .set("fly.mocap.rate_hz", "50.0");
    f.cfg.set("quadpilot.toml", "sitl.vicon.rate_hz", "50.0");
    let vicon = format!("--vicon=127.0.0.1:{}", f.vicon_port);
    let o = f.run(&["--lockstep", &vicon], &[], LIMIT);
    assert_clean_hover(&o);
    let src = o.log.events_containing("state Vicon");
    assert!(!src.is_empty(), "{}", o.context());
}

#[test]
fn ardupilot_profile_takeoff_hover_land() {
    let f = Flight::new("ardupilot-hover");
    f.set("link.autopilot", "\"ardupilot\"");
    let o = f.run(&["--lockstep", "--profile", "ardupilot"], &[], LIMIT);
    assert_clean_hover(&o);
    o.assert_event("GUIDED_NOGPS");
}

/// An ArduPilot flight in lockstep against `quadpilot sitl --profile ardupilot`.
fn ardupilot_flight(name: &str) -> Flight {
    let f = Flight::new(name);
    f.set("link.autopilot", "\"ardupilot\"");
    f
}

const ARDUPILOT: [&str; 3] = ["--lockstep", "--profile", "ardupilot"];

#[test]
fn ardupilot_waits_for_its_ekf_saying_what_it_lacks() {
    // ArduCopter streams nothing until asked and no LOCAL_POSITION_NED before its EKF has a
    // position (its SITL: 40 s; here 20 s of simulated time).
    let f = ardupilot_flight("ardupilot-ekf-wait");
    f.set("link.streams.report_s", "0.5");
    f.cfg
        .set("quadpilot.toml", "sitl.ardupilot.ekf_position_s", "20.0");
    let o = f.run(&ARDUPILOT, &[], LIMIT);
    assert_clean_hover(&o);
    for asked in [
        "LOCAL_POSITION_NED",
        "ATTITUDE_QUATERNION",
        "HIGHRES_IMU",
        "SYS_STATUS",
    ] {
        o.assert_event(&format!("asking for {asked} at"));
    }
    let waiting = o
        .log
        .events_containing("LOCAL_POSITION_NED: asked 50 Hz (accepted), nothing received yet");
    assert!(!waiting.is_empty(), "{}", o.context());
    let (_, line) = &waiting[waiting.len() - 1];
    assert!(
        line.contains("ATTITUDE_QUATERNION: asked 50 Hz (accepted), ")
            && !line.contains("ATTITUDE_QUATERNION: asked 50 Hz (accepted), nothing")
            && line.contains(
                "estimator: AHRS healthy (SYS_STATUS), last said \"EKF3 IMU0 origin set\""
            ),
        "{line}"
    );
    o.assert_event("EKF3 IMU0 is using GPS");
    o.assert_event("state streams ready");
}

#[test]
fn ardupilot_arming_refused_until_its_ekf_aligns_is_asked_again() {
    let f = ardupilot_flight("ardupilot-prearm");
    f.cfg
        .set("quadpilot.toml", "sitl.ardupilot.arming_ready_s", "12.0");
    let o = f.run(&ARDUPILOT, &[], LIMIT);
    assert_clean_hover(&o);
    o.assert_event("Arm: AHRS: EKF3 still initialising");
    o.assert_event("arming refused; asking again");
    o.assert_event("arm: accepted");
}

#[test]
fn ardupilot_short_disarm_delay_still_takes_off_from_the_arm_ack() {
    // DISARM_DELAY 1 s, the shortest ArduCopter has: thrust follows the arm's COMMAND_ACK, not
    // its HEARTBEAT up to a second later.
    let f = ardupilot_flight("ardupilot-disarm-delay");
    f.cfg
        .set("quadpilot.toml", "sitl.ardupilot.disarm_delay_s", "1.0");
    let o = f.run(&ARDUPILOT, &[], LIMIT);
    assert_clean_hover(&o);
    assert!(
        !o.event("disarmed the vehicle on the ground"),
        "{}",
        o.context()
    );
}

#[test]
fn ardupilot_auto_disarm_of_a_vehicle_that_cannot_lift_is_bounded() {
    // Thrust for a fifth of the weight it flies: it never leaves the ground, ArduCopter
    // disarms it after DISARM_DELAY, the daemon arms again twice, then stops, naming why.
    let f = ardupilot_flight("ardupilot-cannot-lift");
    f.cfg
        .set("quadpilot.toml", "sitl.ardupilot.disarm_delay_s", "1.0")
        .set("quadpilot.toml", "sitl.faults.thrust_scale", "0.2");
    let o = f.run(&ARDUPILOT, &[], LIMIT);
    assert!(!o.ok, "{}", o.context());
    o.assert_event("before lift-off (ArduPilot DISARM_DELAY); arming again (1 of 2)");
    o.assert_event("arming again (2 of 2)");
    o.assert_event("kept disarming the vehicle on the ground");
    assert!(o.landed_and_disarmed(), "{}", o.context());
}

#[test]
fn ardupilot_guided_mode_flies_too() {
    let f = ardupilot_flight("ardupilot-guided");
    f.set("fly.ardupilot_mode", "\"guided\"");
    let o = f.run(&ARDUPILOT, &[], LIMIT);
    assert_clean_hover(&o);
    o.assert_event("requesting GUIDED");
    assert!(!o.event("GUIDED_NOGPS"), "{}", o.context());
}

#[test]
fn ardupilot_without_set_message_interval_falls_back_and_names_what_is_missing() {
    // Firmware before 4.0: SET_MESSAGE_INTERVAL unsupported. LOCAL_POSITION_NED comes by its
    // stream group (REQUEST_DATA_STREAM POSITION); ATTITUDE_QUATERNION is in no group.
    let f = ardupilot_flight("ardupilot-old-firmware");
    f.set("link.streams.estimate_wait_s", "3.0");
    f.cfg
        .set("quadpilot.toml", "sitl.ardupilot.message_interval", "false");
    let o = f.run(&ARDUPILOT, &[], LIMIT);
    assert!(!o.ok, "{}", o.context());
    o.assert_event(
        "LOCAL_POSITION_NED: SET_MESSAGE_INTERVAL not honoured; asking with REQUEST_DATA_STREAM",
    );
    assert!(
        o.sitl_out
            .contains("REQUEST_DATA_STREAM MAV_DATA_STREAM_POSITION at 50 Hz"),
        "{}",
        o.context()
    );
    let short = o
        .log
        .events_containing("not arming: no ATTITUDE_QUATERNION at all");
    assert!(!short.is_empty(), "{}", o.context());
    assert!(short[0].1.contains("in no stream group"), "{}", short[0].1);
    assert!(!o.event("arm: accepted"), "{}", o.context());
}

#[test]
fn wrong_autopilot_kind_is_refused_by_name() {
    let f = Flight::new("wrong-stack");
    f.set("fly.handshake_timeout_s", "2.0");
    let mut sitl = f.sitl(&["--lockstep", "--profile", "ardupilot"], f.daemon_port);
    let mut fly = f.fly(&[]);
    // Never connects: the daemon waits in `connecting`; stop it with SIGINT.
    std::thread::sleep(Duration::from_millis(1500));
    fly.signal("INT");
    let status = fly.wait(Duration::from_secs(10));
    sitl.terminate(Duration::from_secs(5));
    let log = flight_log(&f.log_path());
    assert!(status.success(), "{}", fly.output());
    assert!(
        !log.events_containing("is ardupilot but [link] autopilot = px4")
            .is_empty(),
        "{}",
        events(&log)
    );
    assert!(log
        .events_containing("arm")
        .iter()
        .all(|(_, e)| !e.contains("arm: accepted")));
}

#[test]
fn fly_with_builtin_sitl_flies_the_task_prints_metrics_and_plots() {
    // The README's main job, `quadpilot fly --task racing --sitl`, with the classical
    // controller (the trained policy ships with issue 4) and free ports.
    let f = Flight::new("with-sitl");
    f.set("fly.task_duration_s", "6.0");
    f.cfg
        .set(
            "quadpilot.toml",
            "sitl.bind",
            &format!("\"127.0.0.1:{}\"", f.sitl_port),
        )
        .set(
            "quadpilot.toml",
            "sitl.peers",
            &format!("[\"127.0.0.1:{}\"]", f.daemon_port),
        )
        .set("quadpilot.toml", "sitl.vicon.rate_hz", "0.0");
    let mut fly = f.fly(&["--task", "racing", "--sitl"]);
    let status = fly.wait(LIMIT);
    let out = fly.output();
    assert!(status.success(), "{out}");
    assert!(
        out.contains("quadpilot sitl: profile px4, clock lockstep"),
        "{out}"
    );
    let line = out
        .lines()
        .find(|l| l.starts_with("{\"task\":\"racing\""))
        .expect(&out);
    let v: serde_json::Value = serde_json::from_str(line).unwrap();
    assert!(v["gate_passes"].as_f64().unwrap() >= 1.0, "{line}");
    let png = f.log_path().with_extension("png");
    assert!(
        std::fs::metadata(&png)
            .map(|m| m.len() > 10_000)
            .unwrap_or(false),
        "{out}"
    );
}

#[test]
fn a_policy_for_another_vehicle_is_refused_before_anything_flies() {
    use quadpilot::physics::QuadrotorFile;
    use quadpilot::policy::network::ActorNetwork;
    use quadpilot::policy::{export, PolicyMetadata, Provenance};
    let f = Flight::new("wrong-vehicle");
    let mut q = QuadrotorFile::load_default().unwrap();
    q.vehicle.mass_kg = 0.9;
    let net = ActorNetwork::random("mtrl", 1).unwrap();
    let path = f.cfg.path("heavy.onnx");
    export::write(
        &path,
        &net,
        &PolicyMetadata::new(&net, &q, Provenance::now("mtrl", 0, 1, "test")),
    )
    .unwrap();
    let mut fly = f.fly(&[
        "--controller",
        "policy",
        "--policy",
        &path.display().to_string(),
    ]);
    let status = fly.wait(Duration::from_secs(20));
    let out = fly.output();
    assert!(!status.success());
    assert!(out.contains("heavy.onnx") && out.contains("mass"), "{out}");
    assert!(!f.log_path().exists(), "nothing flew, so no flight log");
    let mut fly = f.fly(&["--controller", "policy", "--policy", "/nonexistent/p.onnx"]);
    assert!(!fly.wait(Duration::from_secs(20)).success());
    assert!(
        fly.output().contains("--controller classical"),
        "{}",
        fly.output()
    );
}

#[test]
fn the_daemon_asks_for_its_streams_and_gets_them_at_its_rate() {
    // Real time against the emulated PX4, whose ODOMETRY runs at PX4's 30 Hz until asked.
    let f = Flight::new("streams-asked");
    f.set("fly.trigger", "\"clock\"");
    let o = f.run(&["--realtime"], &[], LIMIT);
    assert_clean_hover(&o);
    o.assert_event("SET_MESSAGE_INTERVAL ODOMETRY: accepted");
    o.assert_event("SET_MESSAGE_INTERVAL HIGHRES_IMU: accepted");
    let ready = o.log.events_containing("ODOMETRY: asked 50 Hz (accepted),");
    let hz: f64 = ready
        .first()
        .and_then(|e| e.1.split(", ").nth(1))
        .and_then(|s| s.split_whitespace().next())
        .and_then(|s| s.parse().ok())
        .unwrap_or_else(|| panic!("no measured rate in {ready:?}\n{}", o.context()));
    assert!((hz - 50.0).abs() < 3.0, "ODOMETRY measured at {hz} Hz");
    o.assert_event("timesync: autopilot clock = ours");
}

#[test]
fn a_stream_under_its_minimum_rate_refuses_to_arm_naming_it() {
    // The daemon asks for nothing: the emulated PX4 streams ODOMETRY at its default 30 Hz,
    // under the 40 Hz minimum.
    let f = Flight::new("streams-short");
    f.set("fly.trigger", "\"clock\"")
        .set("link.streams.request", "false")
        .set("link.streams.wait_s", "2.0");
    let o = f.run(&["--realtime"], &[], LIMIT);
    assert!(!o.ok, "{}", o.context());
    assert!(
        o.fly_out.contains("not arming: ODOMETRY runs at")
            && o.fly_out.contains("min_rate_hz")
            && o.fly_out.contains("MAV_<n>_RATE"),
        "names the stream, its rate and the parameter:\n{}",
        o.fly_out
    );
    assert!(
        o.truth.last("armed") != Some(1.0) && !o.event("arm: accepted"),
        "never armed\n{}",
        o.context()
    );
}

#[test]
fn a_link_port_in_use_exits_at_once_naming_it() {
    let f = Flight::new("port-in-use");
    let _taken = std::net::UdpSocket::bind(("127.0.0.1", f.daemon_port)).expect("take the port");
    let started = std::time::Instant::now();
    let mut fly = f.fly(&[]);
    let status = fly.wait(Duration::from_secs(20));
    let out = fly.output();
    assert!(!status.success(), "{out}");
    assert!(
        started.elapsed() < Duration::from_secs(5),
        "took {:?}: it must not wait in connecting",
        started.elapsed()
    );
    let port = f.daemon_port.to_string();
    assert!(
        out.contains(&port) && out.contains("in use"),
        "the error names the link: {out}"
    );
}

// ---- failsafes ---------------------------------------------------------------------------------

/// A failsafe flight: the reason is logged and the vehicle ends landed and disarmed.
fn assert_failsafe(o: &Outcome, reason: &str) {
    o.assert_event(reason);
    assert!(!o.ok, "a failsafe flight exits non-zero\n{}", o.context());
    assert!(
        o.fly_out.contains(reason),
        "the daemon's exit message names the reason {reason:?}\n{}",
        o.context()
    );
    assert!(
        o.landed_and_disarmed(),
        "not landed and disarmed\n{}",
        o.context()
    );
    assert_eq!(o.truth.last("crashed"), Some(0.0), "{}", o.context());
}

fn run_with_proxy(f: &Flight, mode: LinkMode, wait_disarm: bool, sitl_args: &[&str]) -> Outcome {
    let (proxy, due) = f.relay(vec![Cue {
        when: Due::Above(1.5),
        link: Some(mode),
        id: 0,
        hold: false,
    }]);
    let mut sitl = f.sitl(sitl_args, proxy.sitl_side().port());
    let mut fly = f.fly(&[]);
    let status = fly.wait(LIMIT);
    if wait_disarm {
        // The autopilot's own failsafe lands on its own clock: watch its heartbeats.
        let end = std::time::Instant::now() + Duration::from_secs(30);
        while proxy.observed().armed && std::time::Instant::now() < end {
            std::thread::sleep(Duration::from_millis(50));
        }
        // ... and let the truth log record a few steps on the ground.
        std::thread::sleep(Duration::from_millis(300));
    }
    sitl.terminate(Duration::from_secs(5));
    assert!(due.try_recv().is_ok(), "the proxy never triggered");
    f.outcome(status, &fly, &sitl)
}

#[test]
fn failsafe_state_stale_hands_over_and_the_autopilot_lands() {
    let f = Flight::new("fs-stale");
    f.set("fly.task_duration_s", "30.0");
    let o = run_with_proxy(&f, LinkMode::DropState, false, &["--lockstep"]);
    assert_failsafe(&o, "state stale");
    o.assert_event("requesting AUTO.LAND");
    o.assert_event("the autopilot landed and disarmed");
}

#[test]
fn failsafe_link_lost_hands_over_and_the_autopilot_lands() {
    // State from Vicon keeps arriving when the MAVLink link dies, so the gate sees the link
    // loss itself (with the autopilot's estimator the state goes stale first: also a
    // handover). Real time: a lockstep SITL would stop its clock, and its Vicon stream, with
    // the setpoints.
    let f = Flight::new("fs-link");
    f.set("fly.task_duration_s", "30.0")
        .set("fly.handover_wait_s", "2.0")
        .set("fly.trigger", "\"clock\"")
        .set("fly.state_source", "\"vicon\"");
    let vicon = format!("--vicon=127.0.0.1:{}", f.vicon_port);
    let o = run_with_proxy(&f, LinkMode::Cut, true, &["--realtime", &vicon]);
    assert_failsafe(&o, "autopilot link lost");
}

#[test]
fn failsafe_nan_policy_output_hovers_then_lands() {
    let f = Flight::new("fs-nan");
    let policy = f.cfg.path("broken.onnx");
    write_nan_policy(&policy);
    f.set("fly.controller", "\"policy\"")
        .set("fly.policy", &format!("{:?}", policy.display().to_string()))
        .set("fly.policy_sha256", "\"\"");
    let o = f.run(&["--lockstep"], &[], LIMIT);
    assert_failsafe(&o, "policy output not finite");
    o.assert_event("authority policy -> hover");
    o.assert_event("landing");
    // The NaN never reached the wire: every logged setpoint is finite.
    for c in ["thrust_norm", "rate_frd_x", "rate_frd_y", "rate_frd_z"] {
        assert!(o.log.f64s(c).unwrap().iter().all(|x| x.is_finite()), "{c}");
    }
}

#[test]
fn failsafe_geofence_lands() {
    let f = Flight::new("fs-fence");
    f.set("fly.stabilize_entry_s", "2.0")
        .set("fly.stabilize_entry_velocity_mps", "[2.0, 0.0, 0.0]")
        .set("safety.geofence_max_m", "[1.0, 30.0, 20.0]");
    let o = f.run(&["--lockstep"], &[], LIMIT);
    assert_failsafe(&o, "geofence breach");
    o.assert_event("authority policy -> land");
}

#[test]
fn failsafe_tilt_hovers_then_lands() {
    let f = Flight::new("fs-tilt");
    f.set("fly.stabilize_entry_s", "1.0")
        .set("fly.stabilize_entry_velocity_mps", "[3.0, 0.0, 0.0]")
        .set("safety.tilt_max_deg", "12.0")
        .set("safety.agile_tilt_max_deg", "12.0");
    let o = f.run(&["--lockstep"], &[], LIMIT);
    assert_failsafe(&o, "tilt");
    o.assert_event("authority policy -> hover");
}

#[test]
fn failsafe_deadline_overrun_hovers_then_lands() {
    let f = Flight::new("fs-overrun");
    // FAULT INJECTION: every task tick sleeps 30 ms (the period is 20 ms) after 0.5 s.
    f.set("fly.fault_injection.tick_delay_ms", "30.0")
        .set("fly.fault_injection.tick_delay_after_s", "0.5")
        .set("fly.task_duration_s", "10.0");
    let o = f.run(&["--lockstep"], &[], LIMIT);
    assert_failsafe(&o, "deadline overrun");
    let overruns = o.log.f64s("consecutive_overruns").unwrap();
    assert!(overruns.iter().any(|&x| x >= 5.0));
}

#[test]
fn sigint_hovers_lands_and_disarms() {
    // Real time, so the signal arrives mid-flight.
    let f = Flight::new("sigint");
    f.set("fly.task_duration_s", "60.0")
        .set("fly.trigger", "\"clock\"");
    let (proxy, _) = f.relay(vec![]);
    let mut sitl = f.sitl(&["--realtime"], proxy.sitl_side().port());
    let mut fly = f.fly(&[]);
    let end = std::time::Instant::now() + Duration::from_secs(30);
    while proxy.observed().z < 1.9 && std::time::Instant::now() < end {
        std::thread::sleep(Duration::from_millis(20));
    }
    std::thread::sleep(Duration::from_millis(300));
    fly.signal("INT");
    let status = fly.wait(LIMIT);
    std::thread::sleep(Duration::from_millis(200));
    sitl.terminate(Duration::from_secs(5));
    let o = f.outcome(status, &fly, &sitl);
    assert!(o.ok, "{}", o.context());
    o.assert_event("operator: Shutdown");
    o.assert_event("authority policy -> hover");
    o.assert_event("landed and disarmed");
    assert!(o.landed_and_disarmed(), "{}", o.context());
}

/// A policy file that outputs NaN in flight but passes the loader's trial run (an all-zero
/// observation). tract's tanh turns a NaN input into a finite, saturated value (its clamp
/// drops NaN), so the NaN must be made after the last tanh: the stabilize branch passes z_d
/// (zero at the trial, about 2 m in flight) through to the actor, whose last two layers are
/// made linear here; the second-to-last overflows to +inf in one unit and -inf in another, and
/// the action layer adds them: inf - inf = NaN.
fn write_nan_policy(path: &std::path::Path) {
    use quadpilot::physics::QuadrotorFile;
    use quadpilot::policy::network::{
        Activation, ActorArch, ActorNetwork, INPUT_WIDTH, SHARED_OBS,
    };
    use quadpilot::policy::{export, Expectations, OnnxPolicy, PolicyMetadata, Provenance};
    use quadpilot::tasks::TaskKind;
    let mut net = ActorNetwork::random("mtrl", 3).unwrap();
    for norm in std::iter::once(&mut net.shared_norm).chain(net.task_norm.iter_mut()) {
        norm.mean.iter_mut().for_each(|m| *m = 0.0);
        norm.inv_std.iter_mut().for_each(|s| *s = 1.0);
    }
    let ActorArch::Mtrl { task, actor, .. } = &mut net.arch else {
        unreachable!()
    };
    // Only unit 0 of each row set is rewired: `only(layer, unit, [(input, weight)])`.
    fn only(l: &mut quadpilot::policy::network::Dense, unit: usize, w: &[(usize, f32)]) {
        let n = l.inputs;
        l.weight[unit * n..(unit + 1) * n].fill(0.0);
        for &(i, x) in w {
            l.weight[unit * n + i] = x;
        }
        l.bias[unit] = 0.0;
    }
    let enc = &mut task[TaskKind::Stabilize.index()];
    let emb = enc.layers[0].inputs - TaskKind::Stabilize.obs_dim();
    only(&mut enc.layers[0], 0, &[(emb + 3, 1.0)]); // z_d
    only(&mut enc.layers[1], 0, &[(0, 1.0)]);
    only(&mut enc.layers[2], 0, &[(0, 1.0)]); // task embedding[0] = tanh(tanh(z_d))
    let se = actor.layers[0].inputs - enc.layers[2].outputs;
    only(&mut actor.layers[0], 0, &[(se, 1.0)]);
    only(&mut actor.layers[0], 1, &[(se, 1.0)]);
    let n = actor.layers.len();
    actor.layers[n - 2].activation = Activation::Identity;
    only(&mut actor.layers[n - 2], 0, &[(0, 3e38), (1, 3e38)]);
    only(&mut actor.layers[n - 2], 1, &[(0, -3e38), (1, -3e38)]);
    let last = &mut actor.layers[n - 1];
    last.activation = Activation::Identity;
    for o in 0..last.outputs {
        let k = last.inputs;
        last.weight[o * k] = 1.0;
        last.weight[o * k + 1] = 1.0;
    }
    let q = QuadrotorFile::load_default().unwrap();
    let meta = PolicyMetadata::new(&net, &q, Provenance::now("mtrl", 0, 3, "test: NaN policy"));
    export::write(path, &net, &meta).unwrap();
    // tract carries it: finite at rest, NaN with z_d = 2.
    let mut p = OnnxPolicy::load(path, &Expectations::for_vehicle(&q)).unwrap();
    let mut row = [0.0f32; INPUT_WIDTH];
    row[3] = 1.0;
    row[7] = 1.0;
    row[INPUT_WIDTH - 3 + TaskKind::Stabilize.index()] = 1.0;
    assert!(p.act(&row).is_ok());
    row[2] = 2.0;
    row[SHARED_OBS + 3] = 2.0;
    assert!(
        net.forward(&row).iter().all(|x| x.is_nan()),
        "reference pass"
    );
    let e = p.act(&row).unwrap_err().to_string();
    assert!(e.contains("NaN"), "{e}");
}

// ---- the learned policy ------------------------------------------------------------------------

fn mtrl() -> Option<std::path::PathBuf> {
    let p = std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("policies/mtrl.onnx");
    if p.is_file() {
        Some(p)
    } else {
        eprintln!("SKIPPED: policies/mtrl.onnx does not exist yet (the trained policy ships with issue 4)");
        None
    }
}

fn fly_task_with_policy(task: &str) -> Option<Outcome> {
    let policy = mtrl()?;
    Some(fly_task(task, "policy", Some(&policy), &[]))
}

/// One lockstep flight of `task` flown by `controller`, with extra `[key, value]` settings.
fn fly_task(
    task: &str,
    controller: &str,
    policy: Option<&std::path::Path>,
    extra: &[(&str, &str)],
) -> Outcome {
    let f = Flight::new(&format!("{controller}-{task}"));
    f.set("fly.controller", &format!("{controller:?}"))
        .set("fly.task", &format!("\"{task}\""))
        .set("fly.task_duration_s", "12.0")
        .set("fly.stabilize_entry_s", "1.0");
    if let Some(p) = policy {
        f.set("fly.policy", &format!("{:?}", p.display().to_string()))
            .set("fly.policy_sha256", "\"\"");
    }
    for (k, v) in extra {
        f.set(k, v);
    }
    f.run(&["--lockstep"], &[], LIMIT)
}

fn metric(o: &Outcome, key: &str) -> f64 {
    let line = o
        .fly_out
        .lines()
        .find(|l| l.starts_with("{\"task\""))
        .unwrap_or_else(|| panic!("no metrics line\n{}", o.context()));
    let v: serde_json::Value = serde_json::from_str(line).unwrap();
    v[key].as_f64().unwrap_or(f64::NAN)
}

/// Issue 5's racing bounds on one SITL flight: a lap (the daemon lines up first), mean gate
/// error at most 0.25 m, no frame touched.
#[test]
fn learned_policy_races_a_lap() {
    let Some(o) = fly_task_with_policy("racing") else {
        return;
    };
    assert!(o.ok, "{}", o.context());
    assert!(metric(&o, "laps") >= 1.0, "{}", o.context());
    assert!(metric(&o, "mean_gate_error_m") <= 0.25, "{}", o.context());
    assert_eq!(metric(&o, "gate_frame_hits"), 0.0, "{}", o.context());
}

/// Issue 5's stabilize bounds on one SITL flight from 20 m/s: the shipped policy reaches a
/// hover with t_full under 4 s, and halves its speed (t_half) and settles (t_full) no later
/// than the classical controller on the same flight (same emulator seed, same entry), to the
/// metrics' resolution of one control period (measured: policy 0.48 s / 0.76 s, classical
/// 0.64 s / 1.48 s).
#[test]
fn learned_policy_stabilizes_from_20_mps_no_later_than_the_classical_controller() {
    let Some(policy) = mtrl() else {
        return;
    };
    let fast = [
        ("sitl.start_xy_m", "[-25.0, 0.0]"),
        ("fly.stabilize_entry_velocity_mps", "[20.0, 0.0, 0.0]"),
        ("fly.stabilize_entry_s", "1.6"),
        ("fly.task_duration_s", "8.0"),
    ];
    let learned = fly_task("stabilize", "policy", Some(&policy), &fast);
    let classical = fly_task("stabilize", "classical", None, &fast);
    for o in [&learned, &classical] {
        assert!(o.ok, "{}", o.context());
        assert!(metric(o, "initial_speed_mps") > 18.0, "{}", o.context());
    }
    let (h, f) = (metric(&learned, "t_half_s"), metric(&learned, "t_full_s"));
    let (ch, cf) = (
        metric(&classical, "t_half_s"),
        metric(&classical, "t_full_s"),
    );
    println!(
        "from 20 m/s: policy t_half {h:.2} s, t_full {f:.2} s; classical {ch:.2} s, {cf:.2} s"
    );
    assert!(f < 4.0, "t_full {f}\n{}", learned.context());
    // Times are whole control periods (20 ms) and the SITL handshake runs on the wall clock,
    // so a flight's times move by a tick from run to run: no worse means within one tick.
    let tick = 0.02 + 1e-9;
    assert!(h <= ch + tick, "t_half: policy {h} s vs classical {ch} s");
    assert!(f <= cf + tick, "t_full: policy {f} s vs classical {cf} s");
}

#[test]
fn learned_policy_tracks_velocity() {
    let Some(o) = fly_task_with_policy("track") else {
        return;
    };
    assert!(o.ok, "{}", o.context());
    assert!(metric(&o, "velocity_error_mps") < 1.5, "{}", o.context());
}

/// One MAVLink 2 frame of `msg` from (`sys`, `comp`).
fn frame(sys: u8, comp: u8, seq: u8, msg: &mavlink::dialects::common::MavMessage) -> Vec<u8> {
    let mut buf = Vec::new();
    let header = mavlink::MavHeader {
        system_id: sys as u32,
        component_id: comp,
        sequence: seq,
    };
    mavlink::write_versioned_msg(&mut buf, mavlink::MavlinkVersion::V2, header, msg)
        .expect("encode");
    buf
}

#[test]
fn spoofed_frames_from_another_port_and_system_change_nothing() {
    // Issue 18's attacker on the same network, through a whole flight: the autopilot's own
    // ids from another port (a disarmed HEARTBEAT in POSCTL, a position a million metres off,
    // IN_PROGRESS and DENIED acks for what the daemon asks), and a ground station (system 255)
    // flooding HEARTBEATs at 500 Hz and sending the daemon a command.
    use mavlink::dialects::common::*;
    use quadpilot::link::mavlink::modes;
    use quadpilot::link::mavlink::modes::{FlightMode, Px4Mode};
    let f = Flight::new("spoofed");
    // In real time, so the attack runs through the whole flight (a lockstep one is over in
    // about a second).
    f.set("fly.trigger", "\"clock\"");
    let mut sitl = f.sitl(&["--realtime"], f.daemon_port);
    let mut fly = f.fly(&[]);
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let daemon = format!("127.0.0.1:{}", f.daemon_port);
    let attacker = {
        let stop = stop.clone();
        std::thread::spawn(move || {
            let spoof = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
            let gcs = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
            gcs.set_read_timeout(Some(Duration::from_millis(1)))
                .unwrap();
            let posctl = modes::heartbeat(
                FlightMode::Px4(Px4Mode::Posctl),
                false,
                MavState::MAV_STATE_STANDBY,
            );
            let far = MavMessage::LOCAL_POSITION_NED(LOCAL_POSITION_NED_DATA {
                time_boot_ms: 1,
                x: 1e6,
                ..Default::default()
            });
            let ack = |command, result| {
                MavMessage::COMMAND_ACK(COMMAND_ACK_DATA {
                    command,
                    result,
                    target_system: 1,
                    target_component: 191,
                    ..Default::default()
                })
            };
            let spoofs = [
                posctl,
                far,
                ack(
                    MavCmd::MAV_CMD_DO_SET_MODE,
                    MavResult::MAV_RESULT_IN_PROGRESS,
                ),
                ack(
                    MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
                    MavResult::MAV_RESULT_IN_PROGRESS,
                ),
                ack(
                    MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
                    MavResult::MAV_RESULT_DENIED,
                ),
            ];
            let command = MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
                command: MavCmd::MAV_CMD_REQUEST_MESSAGE,
                param1: 148.0,
                target_system: 1,
                target_component: 191,
                ..Default::default()
            });
            let (mut seq, mut acks) = (0u8, 0u32);
            // The spoofer starts once the daemon has locked onto the emulator (its HEARTBEAT
            // comes at once, then every second); the ground station floods from the start.
            let spoof_from = std::time::Instant::now() + Duration::from_millis(1500);
            let mut buf = [0u8; 512];
            while !stop.load(std::sync::atomic::Ordering::Relaxed) {
                seq = seq.wrapping_add(1);
                let hb = modes::onboard_heartbeat();
                let _ = gcs.send_to(&frame(255, 190, seq, &hb), &daemon);
                if seq % 25 == 0 && std::time::Instant::now() > spoof_from {
                    for m in &spoofs {
                        let _ = spoof.send_to(&frame(1, 1, seq, m), &daemon);
                    }
                    let _ = gcs.send_to(&frame(255, 190, seq, &command), &daemon);
                }
                if let Ok(n) = gcs.recv(&mut buf) {
                    quadpilot::link::codec::decode_datagram(
                        &buf[..n],
                        |f| {
                            if let MavMessage::COMMAND_ACK(a) = f.msg {
                                assert_eq!(a.result, MavResult::MAV_RESULT_UNSUPPORTED);
                                assert_eq!((a.target_system, a.target_component), (255, 190));
                                acks += 1;
                            }
                        },
                        |_| {},
                    );
                }
                std::thread::sleep(Duration::from_millis(2));
            }
            acks
        })
    };
    let status = fly.wait(LIMIT);
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    let acks = attacker.join().unwrap();
    sitl.terminate(Duration::from_secs(5));
    let o = f.outcome(status, &fly, &sitl);
    assert_clean_hover(&o);
    let ignored = o.log.events_containing("not from the autopilot");
    assert!(!ignored.is_empty(), "{}", o.context());
    assert!(
        ignored
            .iter()
            .any(|(_, e)| e.contains("with the autopilot's system and component ids")),
        "{}",
        o.context()
    );
    assert!(acks > 0, "the ground station's command was answered");
    assert!(
        o.fly_out
            .contains("locked onto the autopilot (system 1, component 1)"),
        "{}",
        o.context()
    );
}

#[test]
fn a_policy_file_that_is_not_the_pinned_one_is_refused_before_anything_flies() {
    // A copy of the shipped file with one byte changed: [fly] policy_sha256 (the shipped config
    // pins the shipped file) refuses it before it is even parsed.
    let f = Flight::new("pinned");
    let shipped =
        std::fs::read(concat!(env!("CARGO_MANIFEST_DIR"), "/policies/mtrl.onnx")).unwrap();
    let mut tampered = shipped.clone();
    let at = tampered.len() / 2;
    tampered[at] ^= 0x80;
    let path = f.cfg.path("tampered.onnx");
    std::fs::write(&path, &tampered).unwrap();
    f.set("fly.controller", "\"policy\"")
        .set("fly.policy", &format!("{:?}", path.display().to_string()));
    let mut fly = f.fly(&[]);
    let status = fly.wait(Duration::from_secs(20));
    let out = fly.output();
    assert!(!status.success(), "{out}");
    assert!(
        out.contains("is not the one [fly] policy_sha256 names")
            && out.contains(&quadpilot::fly::sha256_hex(&tampered)),
        "{out}"
    );
    assert!(!f.log_path().exists(), "nothing flew, so no flight log");
    // A pin that is not a SHA-256 is a config error naming the key.
    f.set("fly.policy_sha256", "\"abc\"");
    let mut fly = f.fly(&[]);
    assert!(!fly.wait(Duration::from_secs(20)).success());
    assert!(
        fly.output().contains("fly.policy_sha256"),
        "{}",
        fly.output()
    );
}

/// `quadpilot ctl --format json status` on `sock`: the status object, or Null.
fn ctl_status(sock: &std::path::Path) -> serde_json::Value {
    let out = std::process::Command::new(BIN)
        .arg("ctl")
        .arg("--socket")
        .arg(sock)
        .args(["--format", "json", "status"])
        .env("QUADPILOT_LOG", "warn")
        .output()
        .expect("running quadpilot ctl");
    String::from_utf8_lossy(&out.stdout)
        .lines()
        .next()
        .and_then(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .map(|v| v["status"].clone())
        .unwrap_or(serde_json::Value::Null)
}

#[test]
fn status_and_log_agree_when_the_autopilot_takes_over() {
    // A ground station switches PX4 to AUTO.LAND mid-task: the daemon hands over, and `ctl
    // status` says authority autopilot with the reason, as the flight log does.
    use quadpilot::link::mavlink::command;
    use quadpilot::link::mavlink::modes::{FlightMode, Px4Mode};
    let f = Flight::new("taken-over");
    f.set("fly.trigger", "\"clock\"")
        .set("fly.task_duration_s", "30.0");
    let mut sitl = f.sitl(&["--realtime"], f.daemon_port);
    let mut fly = f.fly(&[]);
    let end = std::time::Instant::now() + Duration::from_secs(30);
    while ctl_status(&f.socket())["phase"] != "task" {
        assert!(
            std::time::Instant::now() < end,
            "no task phase\n{}",
            fly.output()
        );
        std::thread::sleep(Duration::from_millis(200));
    }
    let gcs = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
    let land = command::set_mode_command(FlightMode::Px4(Px4Mode::AutoLand), 1, 1);
    gcs.send_to(&frame(255, 190, 1, &land), ("127.0.0.1", f.sitl_port))
        .unwrap();
    let end = std::time::Instant::now() + Duration::from_secs(10);
    let st = loop {
        let st = ctl_status(&f.socket());
        if st["authority"] == "autopilot" || std::time::Instant::now() > end {
            break st;
        }
        std::thread::sleep(Duration::from_millis(100));
    };
    assert_eq!(st["authority"], "autopilot", "{st}");
    assert!(
        st["reason"]
            .as_str()
            .is_some_and(|r| r.contains("left offboard (now AUTO.LAND)")),
        "{st}"
    );
    let status = fly.wait(LIMIT);
    sitl.terminate(Duration::from_secs(5));
    let o = f.outcome(status, &fly, &sitl);
    o.assert_event("authority policy -> autopilot: the autopilot left offboard (now AUTO.LAND)");
    assert!(o.landed_and_disarmed(), "{}", o.context());
}

#[test]
fn logs_are_json_on_request_and_never_coloured_off_a_terminal() {
    // For journald and log shippers: `--log-format json` gives one JSON object a line, and
    // text logs written to a pipe carry no ANSI colour codes.
    let f = Flight::new("log-format");
    for (format, json) in [("json", true), ("text", false)] {
        let mut fly = f.fly(&["--log-format", format]);
        std::thread::sleep(Duration::from_millis(1500));
        fly.signal("INT");
        let status = fly.wait(Duration::from_secs(10));
        let out = fly.output();
        assert!(status.success(), "{out}");
        assert!(!out.contains('\u{1b}'), "ANSI codes in a pipe: {out}");
        let logged: Vec<&str> = out
            .lines()
            .filter(|l| l.contains("flying stabilize"))
            .collect();
        assert_eq!(logged.len(), 1, "{out}");
        let parsed = serde_json::from_str::<serde_json::Value>(logged[0]);
        assert_eq!(parsed.is_ok(), json, "{format}: {}", logged[0]);
        if let Ok(v) = parsed {
            assert_eq!(v["level"], "INFO", "{v}");
            assert!(v["fields"]["message"]
                .as_str()
                .unwrap()
                .starts_with("flying stabilize"));
        }
    }
}

/// A key file, owner-only.
fn write_key(path: &std::path::Path, hex_byte: &str) {
    use std::os::unix::fs::PermissionsExt;
    std::fs::write(path, format!("{}\n", hex_byte.repeat(32))).unwrap();
    std::fs::set_permissions(path, std::fs::Permissions::from_mode(0o600)).unwrap();
}

#[test]
fn a_signed_link_flies_with_the_right_key_and_refuses_an_autopilot_without_it() {
    // MAVLink 2 signing ([link] signing_key): with the emulator holding the same key the flight
    // is the usual one, every frame signed both ways; with an emulator that has no key, or
    // another, the daemon takes nothing from it and says why while it waits; a key file others
    // can read is refused before anything opens.
    let f = Flight::new("signed");
    let key = f.cfg.path("link.key");
    write_key(&key, "a7");
    let other = f.cfg.path("other.key");
    write_key(&other, "3c");
    f.set(
        "link.signing_key",
        &format!("{:?}", key.display().to_string()),
    );
    let key_arg = key.display().to_string();
    let o = f.run(&["--signing-key", &key_arg], &[], LIMIT);
    assert_clean_hover(&o);
    assert!(
        !o.log.events_containing("signed (key").is_empty(),
        "{}",
        o.context()
    );
    assert!(
        o.sitl_out.contains("mavlink signing on (key"),
        "{}",
        o.context()
    );
    assert!(
        !o.fly_out.contains("refused by link signing"),
        "{}",
        o.context()
    );

    // An autopilot whose signing clock is ten minutes behind (PX4 after a reboot signs from its
    // key file's timestamp): its frames are refused as old until the daemon's signed HEARTBEAT
    // moves its clock on; then the flight is the usual one.
    let o = f.run(
        &["--signing-key", &key_arg, "--signing-clock-behind-s", "600"],
        &[],
        LIMIT,
    );
    assert_clean_hover(&o);
    assert!(
        !o.log
            .events_containing("its timestamps are more than a minute behind ours")
            .is_empty(),
        "{}",
        o.context()
    );

    // The autopilot has no key, then another one: nothing is taken from it.
    f.set("link.streams.report_s", "0.5");
    let other_arg = other.display().to_string();
    for (args, what) in [
        (vec![], "unsigned"),
        (vec!["--signing-key", other_arg.as_str()], "badly signed"),
    ] {
        let mut sitl = f.sitl(&args, f.daemon_port);
        let mut fly = f.fly(&[]);
        let end = std::time::Instant::now() + Duration::from_secs(20);
        while !fly
            .output()
            .contains("is the same key set up on the autopilot?")
            && std::time::Instant::now() < end
        {
            std::thread::sleep(Duration::from_millis(50));
        }
        fly.terminate(Duration::from_secs(5));
        sitl.terminate(Duration::from_secs(5));
        let out = fly.output();
        assert!(
            out.contains("is the same key set up on the autopilot?"),
            "{out}"
        );
        assert!(out.contains("no HEARTBEAT from the autopilot"), "{out}");
        assert!(
            out.lines().any(|l| l.contains("refused by link signing")
                && l.contains(if what == "unsigned" {
                    "not signed"
                } else {
                    "another key"
                })),
            "{what}: {out}"
        );
        assert!(!out.contains("locked onto the autopilot"), "{out}");
    }

    // A key file group or others can read is refused, naming the key and the fix.
    use std::os::unix::fs::PermissionsExt;
    std::fs::set_permissions(&key, std::fs::Permissions::from_mode(0o644)).unwrap();
    let mut fly = f.fly(&[]);
    assert!(!fly.wait(Duration::from_secs(20)).success());
    let out = fly.output();
    assert!(
        out.contains("[link] signing_key") && out.contains("chmod 600"),
        "{out}"
    );
}
