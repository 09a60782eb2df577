//! A real PX4 client flies the emulator: MAVSDK (PyPI `mavsdk`, the library PX4 users fly
//! offboard with, here its Python binding with the bundled server) connects to a real
//! `quadpilot sitl --realtime` process over loopback UDP, arms, starts offboard with
//! attitude-rate setpoints, climbs, descends and lands (`tests/py/mavsdk_offboard.py`, the
//! same script flown against real PX4 SITL). Under CI a missing MAVSDK fails the run.

#[path = "common/checker.rs"]
mod checker;
#[path = "common/sitl_harness.rs"]
mod harness;

use std::time::Duration;

#[test]
fn mavsdk_arms_flies_offboard_and_lands_the_emulated_px4() {
    if !checker::python_has("mavsdk") {
        checker::unavailable(
            "python3 with mavsdk not found (pip install -r tests/py/requirements.txt)",
        );
        return;
    }
    // MAVSDK listens (udpin) on a port of its own; the emulator streams to it from the start,
    // as PX4 SITL streams to 14540.
    let port = quadpilot::scenario::runner::free_udp_port().expect("a free UDP port");
    let peer = format!("127.0.0.1:{port}");
    let sitl = harness::Sitl::start("mavsdk", &["--realtime", "--peer", &peer]);
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/py/mavsdk_offboard.py");
    let climb = format!("{:.3}", sitl.hover * 1.45);
    let descend = format!("{:.3}", sitl.hover * 0.85);
    let url = format!("udpin://127.0.0.1:{port}");
    let (status, stdout, stderr) = checker::run_python(
        &[
            script,
            "--url",
            &url,
            "--climb-thrust",
            &climb,
            "--descend-thrust",
            &descend,
            "--timeout",
            "100",
        ],
        &[],
        Duration::from_secs(130),
    );
    assert!(
        status.success(),
        "MAVSDK flight failed:\n{stdout}\n{stderr}\n--- sitl ---\n{}",
        sitl.stderr()
    );
    for step in [
        "connect", "ready", "arm", "offboard", "climb", "descend", "land",
    ] {
        assert!(
            stdout.lines().any(|l| l.contains(&format!("[{step}] OK"))),
            "step {step} not reported done:\n{stdout}"
        );
    }
    assert!(stdout.contains("PASS:"), "{stdout}");
    println!("{stdout}");
}
