//! Starting a real `quadpilot sitl` process for integration tests: free port (bind :0, read the
//! address it prints), killed on drop, every wait bounded.

#![allow(dead_code)]

use std::io::{BufRead, BufReader};
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::sync::mpsc;
use std::time::Duration;

pub struct Sitl {
    child: Child,
    /// The emulator's MAVLink address, IP:PORT.
    pub addr: String,
    /// The hover throttle it printed.
    pub hover: f64,
    pub banner: Vec<String>,
    pub stderr_path: PathBuf,
}

impl Sitl {
    /// Start with `args` added to `--bind 127.0.0.1:0 --no-peers` (no `--no-peers` when `args`
    /// names `--peer`; `--vicon off` unless `args` names a Vicon target).
    pub fn start(name: &str, args: &[&str]) -> Self {
        let stderr_path = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join(format!("{name}.stderr"));
        let stderr = std::fs::File::create(&stderr_path).expect("stderr file");
        let mut cmd = Command::new(env!("CARGO_BIN_EXE_quadpilot"));
        cmd.current_dir(env!("CARGO_MANIFEST_DIR"))
            .args(["sitl", "--bind", "127.0.0.1:0"]);
        if !args.contains(&"--peer") {
            cmd.arg("--no-peers");
        }
        if !args.contains(&"--vicon") {
            cmd.args(["--vicon", "off"]);
        }
        cmd.args(args)
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::from(stderr));
        let mut child = cmd.spawn().expect("spawn quadpilot sitl");
        let stdout = child.stdout.take().expect("piped stdout");
        let (tx, rx) = mpsc::channel();
        std::thread::spawn(move || {
            for line in BufReader::new(stdout).lines() {
                let Ok(line) = line else { return };
                if tx.send(line).is_err() {
                    return;
                }
            }
        });
        let mut banner = Vec::new();
        let mut addr = None;
        let mut hover = None;
        while hover.is_none() {
            match rx.recv_timeout(Duration::from_secs(20)) {
                Ok(line) => {
                    if let Some(rest) = line.strip_prefix("mavlink udp ") {
                        addr = rest.split_whitespace().next().map(str::to_string);
                    }
                    if let Some(h) = line.strip_prefix("hover throttle ") {
                        hover = h.trim().parse::<f64>().ok();
                    }
                    banner.push(line);
                }
                Err(_) => {
                    let _ = child.kill();
                    let err = std::fs::read_to_string(&stderr_path).unwrap_or_default();
                    panic!("quadpilot sitl did not print its banner: {banner:?}\n{err}");
                }
            }
        }
        Sitl {
            child,
            addr: addr.expect("address line"),
            hover: hover.expect("hover line"),
            banner,
            stderr_path,
        }
    }

    /// Wait (bounded) for the process to exit by itself; its exit code.
    pub fn wait_exit(&mut self, timeout: Duration) -> Option<i32> {
        let end = std::time::Instant::now() + timeout;
        while std::time::Instant::now() < end {
            if let Ok(Some(st)) = self.child.try_wait() {
                return st.code();
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        None
    }

    pub fn stderr(&self) -> String {
        std::fs::read_to_string(&self.stderr_path).unwrap_or_default()
    }
}

impl Drop for Sitl {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}
