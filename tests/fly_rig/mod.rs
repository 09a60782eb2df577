//! The test rig for `quadpilot fly` against `quadpilot sitl`: real processes, real UDP on
//! loopback, a config directory per test, an optional MAVLink relay in between that can drop
//! the state messages or cut the link on cue (the scenario runner's `LinkProxy`), and readers
//! for the flight log and the SITL's truth log (the runner's `Truth`). Every wait has a deadline; children are killed when the rig is dropped.

#![allow(dead_code)]

use quadpilot::flightlog::{self, Table};
use quadpilot::scenario::measure::Truth;
use quadpilot::scenario::proxy::{Cue, LinkProxy};
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::mpsc::Receiver;
use std::time::{Duration, Instant};

pub const BIN: &str = env!("CARGO_BIN_EXE_quadpilot");

/// A free UDP port on loopback for a process under test (below the ephemeral range, never the
/// same twice in this test binary).
pub fn free_port() -> u16 {
    quadpilot::scenario::runner::free_udp_port().expect("a free UDP port")
}

/// A child process killed (SIGKILL) on drop unless it already exited.
pub struct Proc {
    pub name: &'static str,
    pub child: Child,
    pub out: PathBuf,
}

impl Proc {
    pub fn spawn(name: &'static str, dir: &Path, args: &[String]) -> Proc {
        let out = dir.join(format!("{name}.out"));
        let f = std::fs::File::create(&out).expect("output file");
        let child = Command::new(BIN)
            .args(args)
            .env("QUADPILOT_LOG", "info")
            .stdin(Stdio::null())
            .stdout(f.try_clone().expect("clone"))
            .stderr(f)
            .spawn()
            .unwrap_or_else(|e| panic!("spawning {name}: {e}"));
        Proc { name, child, out }
    }

    /// Wait for exit, at most `limit`; on timeout the child is killed and the test fails with
    /// its output.
    pub fn wait(&mut self, limit: Duration) -> std::process::ExitStatus {
        let end = Instant::now() + limit;
        loop {
            if let Some(s) = self.child.try_wait().expect("try_wait") {
                return s;
            }
            if Instant::now() > end {
                let _ = self.child.kill();
                let _ = self.child.wait();
                panic!(
                    "{} did not exit within {limit:?}; its output:\n{}",
                    self.name,
                    self.output()
                );
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    pub fn output(&self) -> String {
        std::fs::read_to_string(&self.out).unwrap_or_default()
    }

    /// SIGTERM (graceful stop: the SITL flushes its truth log), then wait.
    pub fn terminate(&mut self, limit: Duration) {
        if self.child.try_wait().ok().flatten().is_some() {
            return;
        }
        let _ = Command::new("kill")
            .arg("-TERM")
            .arg(self.child.id().to_string())
            .status();
        let end = Instant::now() + limit;
        while Instant::now() < end {
            if self.child.try_wait().ok().flatten().is_some() {
                return;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        let _ = self.child.kill();
        let _ = self.child.wait();
    }

    pub fn signal(&self, sig: &str) {
        let _ = Command::new("kill")
            .arg(format!("-{sig}"))
            .arg(self.child.id().to_string())
            .status();
    }
}

impl Drop for Proc {
    /// A failing test shows how each of its processes ended and the tail of its output, so a
    /// failure seen only in CI can be read from the CI log.
    fn drop(&mut self) {
        let exited = self.child.try_wait().ok().flatten();
        if exited.is_none() {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
        if std::thread::panicking() {
            let out = self.output();
            let tail: Vec<&str> = out.lines().rev().take(40).collect();
            let how = match exited {
                Some(s) => format!("had exited ({s})"),
                None => "was still running (killed)".to_string(),
            };
            eprintln!(
                "--- {} {how}; the last {} lines of its output:\n{}",
                self.name,
                tail.len(),
                tail.into_iter().rev().collect::<Vec<_>>().join("\n")
            );
        }
    }
}

/// A per-test directory holding copies of the config files, edited with `set`.
pub struct ConfigDir {
    pub dir: PathBuf,
}

impl ConfigDir {
    pub fn new(test: &str) -> ConfigDir {
        let dir = std::env::temp_dir().join(format!("quadpilot-fly-{test}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(dir.join("tracks")).expect("temp dir");
        let src = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("config");
        for f in [
            "quadpilot.toml",
            "quadrotor.toml",
            "tasks.toml",
            "classical.toml",
        ] {
            std::fs::copy(src.join(f), dir.join(f)).unwrap_or_else(|e| panic!("copy {f}: {e}"));
        }
        for e in std::fs::read_dir(src.join("tracks")).expect("tracks") {
            let e = e.expect("entry");
            std::fs::copy(e.path(), dir.join("tracks").join(e.file_name())).expect("track");
        }
        let c = ConfigDir { dir };
        // The copy's relative paths would resolve against its own folder: the policy stays
        // the checkout's, flight logs stay in the test's folder.
        let policy = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("policies/mtrl.onnx");
        c.set(
            "quadpilot.toml",
            "fly.policy",
            &format!("{:?}", policy.display().to_string()),
        )
        .set("quadpilot.toml", "fly.log_dir", "\"flights\"");
        c
    }

    pub fn program(&self) -> PathBuf {
        self.dir.join("quadpilot.toml")
    }

    /// Set `key` (dotted, e.g. `fly.task_duration_s`) in `file` to the TOML value `value`.
    pub fn set(&self, file: &str, key: &str, value: &str) -> &Self {
        let path = self.dir.join(file);
        let text = std::fs::read_to_string(&path).expect("config");
        let mut doc: toml::Table = toml::from_str(&text).expect("toml");
        let v: toml::Value = toml::from_str::<toml::Table>(&format!("x = {value}"))
            .expect("value")
            .remove("x")
            .expect("x");
        let mut parts: Vec<&str> = key.split('.').collect();
        let last = parts.pop().expect("key");
        let mut t = &mut doc;
        for p in parts {
            t = t
                .get_mut(p)
                .and_then(|x| x.as_table_mut())
                .unwrap_or_else(|| panic!("{file}: no table {p} in {key}"));
        }
        assert!(t.contains_key(last), "{file}: no key {key}");
        t.insert(last.to_string(), v);
        std::fs::write(&path, toml::to_string(&doc).expect("serialise")).expect("write");
        self
    }

    pub fn path(&self, name: &str) -> PathBuf {
        self.dir.join(name)
    }
}

impl Drop for ConfigDir {
    /// A passing test leaves nothing behind; a failing one keeps its logs for a look.
    fn drop(&mut self) {
        if !std::thread::panicking() {
            let _ = std::fs::remove_dir_all(&self.dir);
        }
    }
}

/// Read the SITL's truth log.
pub fn truth_log(path: &Path) -> Truth {
    let text = std::fs::read_to_string(path)
        .unwrap_or_else(|e| panic!("truth log {}: {e}", path.display()));
    Truth::parse(&text)
}

/// Read the daemon's flight log.
pub fn flight_log(path: &Path) -> Table {
    flightlog::read(path).unwrap_or_else(|e| panic!("flight log {}: {e:#}", path.display()))
}

/// The events of a flight log, one per line (for failure messages).
pub fn events(t: &Table) -> String {
    t.events
        .iter()
        .map(|(t, e)| format!("{t:8.3} {e}"))
        .collect::<Vec<_>>()
        .join("\n")
}

/// Mean of the tick column `col` over rows where `phase` is `task`.
pub fn mean_in_phase(t: &Table, col: &str, phase: &str) -> f64 {
    let v = t.f64s(col).expect("column");
    let p = t.strs("phase").expect("phase");
    let (s, n) = v
        .iter()
        .zip(&p)
        .filter(|(x, ph)| **ph == phase && x.is_finite())
        .fold((0.0, 0usize), |(s, n), (x, _)| (s + x, n + 1));
    assert!(n > 0, "no ticks in phase {phase}");
    s / n as f64
}

/// A SITL + config for one test. `peer` is where the SITL sends telemetry (the daemon's port,
/// or a proxy's).
pub struct Flight {
    pub cfg: ConfigDir,
    pub daemon_port: u16,
    pub sitl_port: u16,
    pub vicon_port: u16,
}

impl Flight {
    pub fn new(test: &str) -> Flight {
        let cfg = ConfigDir::new(test);
        let daemon_port = free_port();
        let sitl_port = free_port();
        let vicon_port = free_port();
        cfg.set(
            "quadpilot.toml",
            "link.connection",
            &format!("\"udpin:127.0.0.1:{daemon_port}\""),
        )
        .set(
            "quadpilot.toml",
            "link.vicon.listen",
            &format!("\"127.0.0.1:{vicon_port}\""),
        )
        .set("quadpilot.toml", "fly.trigger", "\"lockstep\"")
        .set("quadpilot.toml", "fly.controller", "\"classical\"")
        .set("quadpilot.toml", "fly.task", "\"stabilize\"")
        .set("quadpilot.toml", "fly.stabilize_entry_s", "0.0")
        .set("quadpilot.toml", "fly.task_duration_s", "3.0")
        .set("quadpilot.toml", "fly.stream_before_mode_s", "1.2")
        .set("quadpilot.toml", "fly.takeoff_settle_s", "0.5")
        .set("quadpilot.toml", "fly.hover_timeout_s", "1.0")
        .set("quadpilot.toml", "fly.handover_wait_s", "20.0");
        // Each daemon its own operator socket (tests fly side by side).
        let sock = cfg.path("ctl.sock");
        cfg.set(
            "quadpilot.toml",
            "operator.socket",
            &format!("\"{}\"", sock.display()),
        );
        Flight {
            cfg,
            daemon_port,
            sitl_port,
            vicon_port,
        }
    }

    pub fn set(&self, key: &str, value: &str) -> &Self {
        self.cfg.set("quadpilot.toml", key, value);
        self
    }

    /// A relay (the library's, as scenarios use it) to this flight's daemon; the SITL sends to
    /// its `sitl_side()`, and `cues` fall due as [`LinkProxy::start`] says.
    pub fn relay(&self, cues: Vec<Cue>) -> (LinkProxy, Receiver<(usize, f64)>) {
        let daemon = SocketAddr::from(([127, 0, 0, 1], self.daemon_port));
        LinkProxy::start(daemon, cues).expect("starting the link relay")
    }

    pub fn sitl(&self, extra: &[&str], peer: u16) -> Proc {
        let mut args: Vec<String> = vec![
            "sitl".into(),
            "--config".into(),
            self.cfg.program().display().to_string(),
            "--vehicle".into(),
            self.cfg.path("quadrotor.toml").display().to_string(),
            "--bind".into(),
            format!("127.0.0.1:{}", self.sitl_port),
            "--peer".into(),
            format!("127.0.0.1:{peer}"),
            "--truth-log".into(),
            self.cfg.path("truth.csv").display().to_string(),
        ];
        if !extra.iter().any(|a| a.starts_with("--vicon")) {
            args.push("--vicon".into());
            args.push("off".into());
        }
        args.extend(extra.iter().map(|s| s.to_string()));
        Proc::spawn("sitl", &self.cfg.dir, &args)
    }

    pub fn fly(&self, extra: &[&str]) -> Proc {
        let mut args: Vec<String> = vec![
            "fly".into(),
            "--config".into(),
            self.cfg.program().display().to_string(),
            "--flight-log".into(),
            self.log_path().display().to_string(),
        ];
        args.extend(extra.iter().map(|s| s.to_string()));
        Proc::spawn("fly", &self.cfg.dir, &args)
    }

    pub fn log_path(&self) -> std::path::PathBuf {
        self.cfg.path("flight.csv")
    }

    /// The daemon's operator socket.
    pub fn socket(&self) -> std::path::PathBuf {
        self.cfg.path("ctl.sock")
    }

    /// Run the daemon to its end against a SITL sending straight to it; the flight log, the
    /// truth log and the daemon's exit status.
    pub fn run(&self, sitl_args: &[&str], fly_args: &[&str], limit: Duration) -> Outcome {
        let mut sitl = self.sitl(sitl_args, self.daemon_port);
        let mut fly = self.fly(fly_args);
        let status = fly.wait(limit);
        sitl.terminate(Duration::from_secs(5));
        self.outcome(status, &fly, &sitl)
    }

    pub fn outcome(&self, status: std::process::ExitStatus, fly: &Proc, sitl: &Proc) -> Outcome {
        Outcome {
            ok: status.success(),
            fly_out: fly.output(),
            sitl_out: sitl.output(),
            log: flight_log(&self.log_path()),
            truth: truth_log(&self.cfg.path("truth.csv")),
        }
    }
}

pub struct Outcome {
    pub ok: bool,
    pub fly_out: String,
    pub sitl_out: String,
    pub log: quadpilot::flightlog::Table,
    pub truth: Truth,
}

impl Outcome {
    pub fn context(&self) -> String {
        format!(
            "--- fly output ---\n{}\n--- events ---\n{}\n--- sitl output (tail) ---\n{}",
            self.fly_out,
            events(&self.log),
            tail(&self.sitl_out, 30)
        )
    }

    pub fn event(&self, needle: &str) -> bool {
        !self.log.events_containing(needle).is_empty()
    }

    /// The vehicle ended disarmed on the ground (SITL truth).
    pub fn landed_and_disarmed(&self) -> bool {
        self.truth.last("armed") == Some(0.0) && self.truth.last("on_ground") == Some(1.0)
    }

    pub fn assert_event(&self, needle: &str) {
        assert!(
            self.event(needle),
            "no event containing {needle:?}\n{}",
            self.context()
        );
    }
}

pub fn tail(s: &str, n: usize) -> String {
    let lines: Vec<&str> = s.lines().collect();
    lines[lines.len().saturating_sub(n)..].join("\n")
}

/// A hover flight ends well: took off, held the task height, landed, disarmed.
pub fn assert_clean_hover(o: &Outcome) {
    assert!(o.ok, "the daemon did not end cleanly\n{}", o.context());
    o.assert_event("takeoff complete");
    o.assert_event("landed and disarmed");
    let z = mean_in_phase(&o.log, "pz", "task");
    assert!(
        (z - 2.0).abs() < 0.15,
        "hover height {z:.3}\n{}",
        o.context()
    );
    assert!(
        o.landed_and_disarmed(),
        "SITL truth does not end landed and disarmed\n{}",
        o.context()
    );
    assert_eq!(o.truth.last("crashed"), Some(0.0), "{}", o.context());
}

/// Poll an in-process daemon's status until `ok` holds (or fail after `limit`, or when the
/// flight ends first).
pub fn wait_for(
    d: &mut quadpilot::fly::Daemon,
    what: &str,
    limit: Duration,
    ok: impl Fn(&quadpilot::operator::command::Status) -> bool,
) -> quadpilot::operator::command::Status {
    let end = Instant::now() + limit;
    loop {
        let s = d.status();
        if ok(&s) {
            return s;
        }
        assert!(!s.done, "the flight ended while waiting for {what}: {s:?}");
        assert!(Instant::now() < end, "timed out waiting for {what}: {s:?}");
        std::thread::sleep(Duration::from_micros(500));
    }
}
