//! The test rig for `quadpilot fly` against `quadpilot sitl`: real processes, real UDP on
//! loopback, a config directory per test, an optional MAVLink proxy in between that can drop
//! the state messages or cut the link on cue, and readers for the flight log and the SITL's
//! truth log. Every wait has a deadline; children are killed when the rig is dropped.

#![allow(dead_code)]

use mavlink::dialects::common::MavMessage;
use quadpilot::flightlog::{self, Table};
use quadpilot::link::codec::{decode_one, Step};
use quadpilot::link::mavlink_map::parse_heartbeat;
use std::net::UdpSocket;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, AtomicU8, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

pub const BIN: &str = env!("CARGO_BIN_EXE_quadpilot");

/// A free UDP port on loopback (bound and released; the race with other tests is negligible).
pub fn free_port() -> u16 {
    UdpSocket::bind("127.0.0.1:0")
        .and_then(|s| s.local_addr())
        .map(|a| a.port())
        .expect("a free UDP port")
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
    fn drop(&mut self) {
        if self.child.try_wait().ok().flatten().is_none() {
            let _ = self.child.kill();
            let _ = self.child.wait();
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
        ConfigDir { dir }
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

/// What the proxy does to traffic.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
pub enum ProxyMode {
    Pass = 0,
    /// Drop the state messages from the autopilot (heartbeats and the rest pass).
    DropState = 1,
    /// Drop everything, both ways.
    Cut = 2,
}

/// What the proxy has seen of the autopilot's own telemetry (even while not forwarding it).
#[derive(Debug, Clone, Copy, Default)]
pub struct Seen {
    pub armed: bool,
    pub z: f64,
    pub heartbeats: u64,
}

/// A UDP relay between the SITL and the daemon with a switch.
pub struct Proxy {
    /// Where the SITL should send telemetry.
    pub sitl_side: u16,
    mode: Arc<AtomicU8>,
    stop: Arc<AtomicBool>,
    pub seen: Arc<Mutex<Seen>>,
    thread: Option<std::thread::JoinHandle<()>>,
    /// Switch to this mode once the autopilot reports z above this height (ENU).
    trigger: Arc<Mutex<Option<(f64, ProxyMode)>>>,
}

fn is_state(m: &MavMessage) -> bool {
    matches!(
        m,
        MavMessage::ODOMETRY(_)
            | MavMessage::LOCAL_POSITION_NED(_)
            | MavMessage::ATTITUDE_QUATERNION(_)
            | MavMessage::ATTITUDE(_)
            | MavMessage::HIGHRES_IMU(_)
    )
}

impl Proxy {
    /// Relay between the SITL at `sitl` (its bind port) and the daemon listening on `daemon`.
    pub fn start(sitl: u16, daemon: u16) -> Proxy {
        let a = UdpSocket::bind("127.0.0.1:0").expect("proxy a");
        let b = UdpSocket::bind("127.0.0.1:0").expect("proxy b");
        a.set_read_timeout(Some(Duration::from_millis(2))).unwrap();
        b.set_read_timeout(Some(Duration::from_millis(2))).unwrap();
        let sitl_side = a.local_addr().unwrap().port();
        let mode = Arc::new(AtomicU8::new(ProxyMode::Pass as u8));
        let stop = Arc::new(AtomicBool::new(false));
        let seen = Arc::new(Mutex::new(Seen::default()));
        let trigger: Arc<Mutex<Option<(f64, ProxyMode)>>> = Arc::new(Mutex::new(None));
        let (m, s, sn, tr) = (mode.clone(), stop.clone(), seen.clone(), trigger.clone());
        let thread = std::thread::spawn(move || {
            let mut buf = [0u8; 4096];
            let sitl_addr = format!("127.0.0.1:{sitl}");
            let daemon_addr = format!("127.0.0.1:{daemon}");
            while !s.load(Ordering::Relaxed) {
                // SITL -> daemon, filtering frame by frame (the SITL packs a burst into one
                // datagram).
                if let Ok(n) = a.recv(&mut buf) {
                    let mut out: Vec<u8> = Vec::with_capacity(n);
                    let mut at = 0;
                    while at < n {
                        match decode_one(&buf[at..n]) {
                            Step::Frame(f, used) => {
                                let mut seen = sn.lock().unwrap();
                                match &f.msg {
                                    MavMessage::HEARTBEAT(h) => {
                                        if let Some(v) = parse_heartbeat(h) {
                                            seen.armed = v.armed;
                                            seen.heartbeats += 1;
                                        }
                                    }
                                    MavMessage::LOCAL_POSITION_NED(p) => seen.z = -(p.z as f64),
                                    _ => {}
                                }
                                let z = seen.z;
                                drop(seen);
                                if let Some((h, next)) = *tr.lock().unwrap() {
                                    if z > h && m.load(Ordering::Relaxed) == ProxyMode::Pass as u8 {
                                        m.store(next as u8, Ordering::Relaxed);
                                    }
                                }
                                let forward = match m.load(Ordering::Relaxed) {
                                    0 => true,
                                    1 => !is_state(&f.msg),
                                    _ => false,
                                };
                                if forward {
                                    out.extend_from_slice(&buf[at..at + used]);
                                }
                                at += used;
                            }
                            Step::Bad(_, used) => at += used.max(1),
                            Step::NeedMore { .. } => break,
                        }
                    }
                    if !out.is_empty() {
                        let _ = b.send_to(&out, &daemon_addr);
                    }
                }
                // daemon -> SITL.
                if let Ok(n) = b.recv(&mut buf) {
                    if m.load(Ordering::Relaxed) != ProxyMode::Cut as u8 {
                        let _ = a.send_to(&buf[..n], &sitl_addr);
                    }
                }
            }
        });
        Proxy {
            sitl_side,
            mode,
            stop,
            seen,
            thread: Some(thread),
            trigger,
        }
    }

    /// Switch to `mode` once the autopilot reports a height above `z` m.
    pub fn when_above(&self, z: f64, mode: ProxyMode) {
        *self.trigger.lock().unwrap() = Some((z, mode));
    }

    pub fn mode(&self) -> ProxyMode {
        match self.mode.load(Ordering::Relaxed) {
            0 => ProxyMode::Pass,
            1 => ProxyMode::DropState,
            _ => ProxyMode::Cut,
        }
    }

    pub fn seen(&self) -> Seen {
        *self.seen.lock().unwrap()
    }
}

impl Drop for Proxy {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// The SITL's truth log (one row per step).
pub struct Truth {
    pub rows: Vec<Vec<String>>,
    pub cols: Vec<String>,
}

impl Truth {
    pub fn read(path: &Path) -> Truth {
        let text = std::fs::read_to_string(path)
            .unwrap_or_else(|e| panic!("truth log {}: {e}", path.display()));
        let mut lines = text.lines();
        let cols: Vec<String> = lines
            .next()
            .unwrap_or_default()
            .split(',')
            .map(String::from)
            .collect();
        let rows = lines
            .filter(|l| !l.is_empty())
            .map(|l| l.split(',').map(String::from).collect())
            .collect();
        Truth { rows, cols }
    }

    pub fn last(&self, col: &str) -> String {
        let i = self
            .cols
            .iter()
            .position(|c| c == col)
            .expect("truth column");
        self.rows.last().expect("truth rows")[i].clone()
    }

    pub fn last_f(&self, col: &str) -> f64 {
        self.last(col).parse().expect("number")
    }

    /// Largest value of a column.
    pub fn max_f(&self, col: &str) -> f64 {
        let i = self
            .cols
            .iter()
            .position(|c| c == col)
            .expect("truth column");
        self.rows
            .iter()
            .filter_map(|r| r[i].parse::<f64>().ok())
            .fold(f64::NEG_INFINITY, f64::max)
    }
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
            truth: Truth::read(&self.cfg.path("truth.csv")),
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
        self.truth.last("armed") == "0" && self.truth.last("on_ground") == "1"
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
    assert_eq!(o.truth.last("crashed"), "0", "{}", o.context());
}
