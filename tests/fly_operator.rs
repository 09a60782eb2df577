//! The operator seam (what issue 8's socket will drive), exercised in-process: the daemon is
//! started with `fly::start` in this test, the SITL is a real `quadpilot sitl` process over
//! UDP, and commands go in through `Daemon::send` while the flight runs: a task switch with a
//! velocity reference, hover and resume, land; and a kill in flight.

mod fly_rig;

use fly_rig::*;
use quadpilot::fly::{self, Daemon};
use quadpilot::operator::command::Command;
use quadpilot::tasks::TaskKind;
use std::time::Duration;

fn start(f: &Flight) -> Daemon {
    let args = fly::Args {
        config: Some(f.cfg.program()),
        ..fly::Args::default()
    };
    let loaded = quadpilot::program::load_fly(&args).expect("config");
    fly::start(loaded, f.log_path()).expect("daemon starts")
}

fn flight(test: &str) -> Flight {
    let f = Flight::new(test);
    // The task runs until told otherwise; a hover never times out by itself.
    f.set("fly.task_duration_s", "0.0")
        .set("fly.hover_timeout_s", "0.0")
        .set("fly.track_speed_mps", "[0.0, 0.0]");
    f
}

#[test]
fn task_switch_velocity_hover_resume_and_land_through_the_seam() {
    let f = flight("op-switch");
    let mut sitl = f.sitl(&["--lockstep"], f.daemon_port);
    let mut d = start(&f);
    let limit = Duration::from_secs(20);
    wait_for(&mut d, "the task", limit, |s| s.phase == "task");
    d.send(Command::Task(TaskKind::Track)).unwrap();
    d.send(Command::Velocity([1.0, 0.0, 0.0])).unwrap();
    let s0 = wait_for(&mut d, "the track task", limit, |s| {
        s.task == TaskKind::Track
    });
    // Flying east at 1 m/s for a few seconds of flight time.
    let s1 = wait_for(&mut d, "3 s of tracking", limit, |s| s.t > s0.t + 3.0);
    assert!(s1.position[0] - s0.position[0] > 2.0, "{s0:?} -> {s1:?}");
    d.send(Command::Hover).unwrap();
    wait_for(&mut d, "the hover", limit, |s| s.authority == "hover");
    let h = d.status();
    let h2 = wait_for(&mut d, "2 s of hover", limit, |s| s.t > h.t + 2.0);
    assert!(
        (h2.position[0] - h.position[0]).abs() < 1.0,
        "{h:?} -> {h2:?}"
    );
    d.send(Command::Resume).unwrap();
    wait_for(&mut d, "the resume", limit, |s| {
        s.authority == "policy" && s.phase == "task"
    });
    d.send(Command::Land).unwrap();
    let report = d.wait().expect("flight report");
    sitl.terminate(Duration::from_secs(5));
    let log = flight_log(&f.log_path());
    assert!(report.ending.clean, "{:?}\n{}", report.ending, events(&log));
    for e in [
        "operator: Task(Track)",
        "task track started",
        "authority policy -> hover: operator request",
        "operator: Resume",
        "landed and disarmed",
    ] {
        assert!(
            !log.events_containing(e).is_empty(),
            "no {e:?}\n{}",
            events(&log)
        );
    }
    let truth = truth_log(&f.cfg.path("truth.csv"));
    assert_eq!(truth.last("armed"), Some(0.0));
    assert_eq!(truth.last("crashed"), Some(0.0));
}

#[test]
fn operator_kill_stops_the_motors_in_flight() {
    let f = flight("op-kill");
    let mut sitl = f.sitl(&["--lockstep"], f.daemon_port);
    let mut d = start(&f);
    wait_for(&mut d, "the task", Duration::from_secs(20), |s| {
        s.phase == "task"
    });
    let _ = d.send(Command::Kill);
    let report = d.wait().expect("flight report");
    std::thread::sleep(Duration::from_millis(200));
    sitl.terminate(Duration::from_secs(5));
    let log = flight_log(&f.log_path());
    assert!(!report.ending.clean);
    assert_eq!(
        report.ending.why,
        "killed: motors stopped and disarmed",
        "{}",
        events(&log)
    );
    assert!(!log
        .events_containing("authority policy -> killed: operator kill")
        .is_empty());
    assert!(
        !log.events_containing("kill: accepted").is_empty(),
        "{}",
        events(&log)
    );
    let truth = truth_log(&f.cfg.path("truth.csv"));
    assert_eq!(truth.last("armed"), Some(0.0), "motors stopped");
}
