//! `quadpilot fly --preflight` against `quadpilot sitl` as real processes over UDP on loopback:
//! the emulator answers each stack's parameters in its own encoding (`--param` sets bad ones),
//! and the preflight reads them, measures the state streams and reports each setting that would
//! stop the flight or make it unsafe, with the value to set, and its exit status says so.

mod fly_rig;

use fly_rig::*;
use std::time::Duration;

/// Run the preflight against a realtime emulator started with `sitl_args`, with the flight
/// config edited by `cfg`; its exit status and output.
fn preflight(
    test: &str,
    sitl_args: &[&str],
    cfg: &[(&str, &str)],
    fly_args: &[&str],
) -> (bool, String, String) {
    let f = Flight::new(test);
    for (k, v) in cfg {
        f.set(k, v);
    }
    let mut args = vec!["--realtime"];
    args.extend_from_slice(sitl_args);
    let _sitl = f.sitl(&args, f.daemon_port);
    let mut a: Vec<String> = vec![
        "fly".into(),
        "--preflight".into(),
        "--config".into(),
        f.cfg.program().display().to_string(),
    ];
    a.extend(fly_args.iter().map(|s| s.to_string()));
    let mut p = Proc::spawn("preflight", &f.cfg.dir, &a);
    let status = p.wait(Duration::from_secs(60));
    let out = p.output();
    let sitl_out = std::fs::read_to_string(f.cfg.path("sitl.out")).unwrap_or_default();
    (status.success(), out, sitl_out)
}

fn line<'a>(out: &'a str, param: &str) -> &'a str {
    out.lines()
        .find(|l| l.split_whitespace().nth(1) == Some(param))
        .unwrap_or_else(|| panic!("no report line for {param} in:\n{out}"))
}

#[test]
fn px4_defaults_pass() {
    let (ok, out, _) = preflight("preflight-px4-ok", &[], &[], &[]);
    assert!(ok, "exit status non-zero:\n{out}");
    assert!(
        out.contains("all checked, nothing stops the flight"),
        "{out}"
    );
    for (p, want) in [
        ("COM_OF_LOSS_T", "ok       COM_OF_LOSS_T = 1:"),
        ("COM_OBL_RC_ACT", "ok       COM_OBL_RC_ACT = 4:"),
        // PX4's default (RC or MAVLink, keep first); the emulated PX4, like SIH, has no RC.
        (
            "COM_RC_IN_MODE",
            "advisory COM_RC_IN_MODE = 3: RC is used, but SYS_STATUS shows no RC",
        ),
        ("stream", "ok       stream ODOMETRY = "),
    ] {
        assert!(out.contains(want), "{p}: no {want:?} in\n{out}");
    }
    // PX4 SITL has no MAV_n_CONFIG: said, not fatal.
    assert!(line(&out, "MAV_1_CONFIG").contains("absent"), "{out}");
    assert!(line(&out, "stream").contains("Hz measured"), "{out}");
}

#[test]
fn px4_bad_parameters_are_named_with_the_value_to_set() {
    let (ok, out, sitl) = preflight(
        "preflight-px4-bad",
        &[
            "--param",
            "COM_RC_IN_MODE=4",
            "--param",
            "COM_OF_LOSS_T=5",
            "--param",
            "MPC_THR_HOVER=0.4",
        ],
        &[],
        &["--state-source", "vicon"],
    );
    assert!(!ok, "a bad configuration passed:\n{out}");
    assert!(
        sitl.contains("parameters set: COM_RC_IN_MODE=4 COM_OF_LOSS_T=5"),
        "{sitl}"
    );
    assert!(
        line(&out, "COM_RC_IN_MODE").starts_with("  UNSAFE   COM_RC_IN_MODE = 4 -> set 0:"),
        "{out}"
    );
    assert!(
        line(&out, "COM_OF_LOSS_T").starts_with("  UNSAFE   COM_OF_LOSS_T = 5 -> set 0.5:"),
        "{out}"
    );
    // Motion capture: PX4's EKF2 must fuse it (the emulator answers PX4's default 0).
    assert!(
        line(&out, "EKF2_EV_CTRL").starts_with("  UNSAFE   EKF2_EV_CTRL = 0 -> set 15:"),
        "{out}"
    );
    assert!(line(&out, "MPC_THR_HOVER").contains("advisory"), "{out}");
    assert!(out.contains("set the values above before flying"), "{out}");
    assert!(out.contains("error: preflight: 3 setting(s)"), "{out}");
    // Nothing was armed or switched: the emulator saw no arm or mode command.
    assert!(!sitl.contains("COMPONENT_ARM_DISARM"), "{sitl}");
    assert!(!sitl.contains("DO_SET_MODE"), "{sitl}");
}

#[test]
fn ardupilot_defaults_pass_and_bad_parameters_fail() {
    let ap = [
        ("link.autopilot", "\"ardupilot\""),
        ("sitl.profile", "\"ardupilot\""),
    ];
    let (ok, out, _) = preflight("preflight-ap-ok", &[], &ap, &[]);
    assert!(ok, "exit status non-zero:\n{out}");
    assert!(
        line(&out, "GUID_OPTIONS").starts_with("  ok       GUID_OPTIONS = 8:"),
        "{out}"
    );
    assert!(
        line(&out, "SERIAL1_PROTOCOL").contains("= 2: MAVLink 2"),
        "{out}"
    );
    assert!(
        out.contains("ok       stream LOCAL_POSITION_NED = "),
        "{out}"
    );

    let (ok, out, _) = preflight(
        "preflight-ap-bad",
        &["--param", "GUID_OPTIONS=0", "--param", "FS_GCS_ENABLE=1"],
        &ap,
        &["--json"],
    );
    assert!(!ok, "a bad configuration passed:\n{out}");
    let json = out
        .lines()
        .find(|l| l.starts_with('{'))
        .unwrap_or_else(|| panic!("no JSON line in\n{out}"));
    let r: serde_json::Value = serde_json::from_str(json).expect("the report is JSON");
    assert_eq!(r["passed"], false);
    assert_eq!(r["autopilot"], "ardupilot");
    assert_eq!(r["parameters"]["GUID_OPTIONS"], 0.0);
    let finding = |p: &str| {
        r["findings"]
            .as_array()
            .and_then(|a| a.iter().find(|f| f["param"] == p))
            .cloned()
            .unwrap_or_else(|| panic!("no finding for {p} in {json}"))
    };
    let g = finding("GUID_OPTIONS");
    assert_eq!(
        (g["severity"].as_str(), g["set"].as_str()),
        (Some("blocks"), Some("8"))
    );
    let fs = finding("FS_GCS_ENABLE");
    assert_eq!(
        (fs["read"].as_str(), fs["set"].as_str()),
        (Some("1"), Some("5"))
    );
}

#[test]
fn no_autopilot_is_a_clear_error() {
    let f = Flight::new("preflight-none");
    f.set("fly.handshake_timeout_s", "1.0");
    let mut p = Proc::spawn(
        "preflight",
        &f.cfg.dir,
        &[
            "fly".into(),
            "--preflight".into(),
            "--config".into(),
            f.cfg.program().display().to_string(),
        ],
    );
    let status = p.wait(Duration::from_secs(20));
    let out = p.output();
    assert!(!status.success(), "{out}");
    assert!(
        out.contains("no HEARTBEAT from the px4 autopilot (system 1, component 1)")
            && out.contains("nothing at all arrived"),
        "{out}"
    );
}

#[test]
fn sitl_param_overrides_are_checked() {
    let cfg = ConfigDir::new("preflight-param-errors");
    let run = |extra: &[&str]| {
        let mut a: Vec<String> = vec![
            "sitl".into(),
            "--config".into(),
            cfg.program().display().to_string(),
            "--vehicle".into(),
            cfg.path("quadrotor.toml").display().to_string(),
            "--bind".into(),
            "127.0.0.1:0".into(),
            "--no-peers".into(),
            "--duration-s".into(),
            "0.1".into(),
            "--realtime".into(),
        ];
        a.extend(extra.iter().map(|s| s.to_string()));
        let mut p = Proc::spawn("sitl", &cfg.dir, &a);
        let s = p.wait(Duration::from_secs(20));
        (s.success(), p.output())
    };
    let (ok, out) = run(&["--param", "NO_SUCH=1"]);
    assert!(
        !ok && out.contains("NO_SUCH") && out.contains("allowed: COM_DISARM_LAND"),
        "{out}"
    );
    let (ok, out) = run(&["--profile", "ardupilot", "--param", "COM_RC_IN_MODE=4"]);
    assert!(!ok && out.contains("allowed: AHRS_EKF_TYPE"), "{out}");
    let (ok, out) = run(&["--param", "COM_RC_IN_MODE=2.5"]);
    assert!(!ok && out.contains("whole number"), "{out}");
    let (ok, out) = run(&["--param", "COM_OF_LOSS_T"]);
    assert!(!ok && out.contains("NAME=VALUE"), "{out}");
    let (ok, out) = run(&["--param", "COM_RC_IN_MODE=4"]);
    assert!(ok, "{out}");
}
