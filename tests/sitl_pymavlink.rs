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
