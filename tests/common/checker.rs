//! The independent checkers (pymavlink, MAVSDK, onnx, onnxruntime) are installed by
//! `scripts/test`. Where one cannot run, a laptop run says so and moves on; under CI
//! (`CI=true`) that is a failure, so a green CI always means the checker ran.

#![allow(dead_code)]

/// A checker cannot run: fail under CI, else print SKIPPED.
pub fn unavailable(what: &str) {
    if std::env::var("CI").is_ok_and(|v| v == "true") {
        panic!("{what}; under CI every independent checker must run (scripts/test installs them)");
    }
    eprintln!("SKIPPED: {what}");
}

/// `python3 -c "import <module>"` succeeds.
pub fn python_has(module: &str) -> bool {
    std::process::Command::new("python3")
        .args(["-c", &format!("import {module}")])
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .status()
        .map(|s| s.success())
        .unwrap_or(false)
}
