//! Issue 6 acceptance with an independent MAVLink implementation: pymavlink (the library behind
//! MAVProxy) drives the real `quadpilot sitl` process over loopback UDP, while a second
//! pymavlink connection watches as a ground station. The checks live in
//! `tests/py/sitl_offboard.py`; this test starts the emulator, runs the script with a bounded
//! time, and fails on any failed check. Without python3 or pymavlink it says so and passes
//! (`scripts/test` installs pymavlink; under CI a missing checker fails).

#[path = "common/checker.rs"]
mod checker;
#[path = "common/sitl_harness.rs"]
mod harness;

use std::time::Duration;

#[test]
fn pymavlink_drives_the_px4_profile_and_a_gcs_watches() {
    if !checker::python_has("pymavlink") {
        checker::unavailable("python3 with pymavlink not found (pip install pymavlink)");
        return;
    }
    let sitl = harness::Sitl::start("pymavlink", &[]);
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/py/sitl_offboard.py");
    let hover = format!("{}", sitl.hover);
    let (status, stdout, stderr) = checker::run_python(
        &[script, "--sitl", &sitl.addr, "--hover", &hover],
        &[("MAVLINK20", "1")],
        Duration::from_secs(120),
    );
    if status.code() == Some(77) {
        checker::unavailable(&stdout);
        return;
    }
    assert!(
        status.success(),
        "pymavlink checks failed:\n{stdout}\n{stderr}\n--- sitl ---\n{}",
        sitl.stderr()
    );
    assert!(stdout.contains("PASS: all pymavlink checks"), "{stdout}");
    println!("{stdout}");
}

/// MAVLink 2 signing as a ground station sets it up on PX4, checked by pymavlink's own signing
/// (tests/py/sitl_signing.py): SETUP_SIGNING, signed frames both ways, unsigned / wrong-key /
/// replayed commands not answered, signing off again.
#[test]
fn pymavlink_sets_up_signing_and_the_emulator_refuses_what_is_not_signed() {
    if !checker::python_has("pymavlink") {
        checker::unavailable("python3 with pymavlink not found (pip install pymavlink)");
        return;
    }
    let sitl = harness::Sitl::start("pymavlink-signing", &["--realtime"]);
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/py/sitl_signing.py");
    let (status, stdout, stderr) = checker::run_python(
        &[script, "--sitl", &sitl.addr],
        &[("MAVLINK20", "1")],
        Duration::from_secs(60),
    );
    if status.code() == Some(77) {
        checker::unavailable(&stdout);
        return;
    }
    let emulator = sitl.stderr();
    assert!(
        status.success(),
        "pymavlink signing checks failed:\n{stdout}\n{stderr}\n--- sitl ---\n{emulator}"
    );
    assert!(stdout.contains("PASS: all signing checks"), "{stdout}");
    // The emulator said why it refused each kind.
    for what in [
        "signing on (key",
        "not signed",
        "signed with another key",
        "a replay",
    ] {
        assert!(
            emulator.contains(what),
            "no {what:?} in the emulator's log:\n{emulator}"
        );
    }
    println!("{stdout}");
}

/// Each profile's parameters as pymavlink reads them, held to what real PX4 SIH and ArduCopter
/// SITL answered the same reads (tests/py/sitl_params.py): PX4's INT32 bytewise, ArduPilot's
/// numbers as floats with their own types and index -1.
#[test]
fn pymavlink_reads_each_profiles_parameters_as_the_real_stack_answers() {
    if !checker::python_has("pymavlink") {
        checker::unavailable("python3 with pymavlink not found (pip install pymavlink)");
        return;
    }
    for profile in ["px4", "ardupilot"] {
        let sitl = harness::Sitl::start(
            &format!("pymavlink-params-{profile}"),
            &["--realtime", "--profile", profile],
        );
        let script = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/py/sitl_params.py");
        let (status, stdout, stderr) = checker::run_python(
            &[script, "--sitl", &sitl.addr, "--profile", profile],
            &[("MAVLINK20", "1")],
            Duration::from_secs(60),
        );
        if status.code() == Some(77) {
            checker::unavailable(&stdout);
            return;
        }
        assert!(
            status.success(),
            "{profile}: pymavlink parameter checks failed:\n{stdout}\n{stderr}\n--- sitl ---\n{}",
            sitl.stderr()
        );
        assert!(stdout.contains("PASS: all parameter checks"), "{stdout}");
    }
}
