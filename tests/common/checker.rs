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

/// Run `python3 args...` with `env`, at most `limit`; its exit status and output.
pub fn run_python(
    args: &[&str],
    env: &[(&str, &str)],
    limit: std::time::Duration,
) -> (std::process::ExitStatus, String, String) {
    use std::process::{Command, Stdio};
    let mut cmd = Command::new("python3");
    cmd.args(args).stdout(Stdio::piped()).stderr(Stdio::piped());
    for (k, v) in env {
        cmd.env(k, v);
    }
    let mut child = cmd.spawn().expect("run python3");
    let end = std::time::Instant::now() + limit;
    let status = loop {
        if let Some(st) = child.try_wait().expect("wait") {
            break st;
        }
        if std::time::Instant::now() > end {
            let _ = child.kill();
            panic!("python3 {args:?} did not finish in {limit:?}");
        }
        std::thread::sleep(std::time::Duration::from_millis(50));
    };
    let out = child.wait_with_output().expect("output");
    (
        status,
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}
