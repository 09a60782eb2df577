//! One scenario flown for real: a config folder written from the scenario, `quadpilot sitl`
//! and `quadpilot fly` started as child processes of the given executable, the link between
//! them relayed through [`LinkProxy`] (which also tells the runner the emulator's clock), the
//! injections fired and the operator steps sent (through the daemon's own operator socket, by
//! the `quadpilot ctl` client) at their simulated times, the autopilot watched until
//! it has landed and disarmed, then the logs measured and the flight log plotted. Every wait
//! has a deadline and children are killed when the runner is done with them.

use super::format::{FaultKind, Outcome, ResolvedController, Scenario};
use super::measure::{self, Check, Report, Truth};
use super::proxy::{Cue, Due, LinkMode, LinkProxy};
use crate::fly::clock::Trigger;
use crate::fly::config::ControllerKind;
use crate::fly::source::SourceKind;
use crate::operator::client::{error_text, Action, Connection};
use crate::operator::command::Command as OperatorCommand;
use crate::program::ProgramFile;
use crate::sitl::ClockMode;
use anyhow::Context;
use std::net::{SocketAddr, UdpSocket};
use std::path::{Path, PathBuf};
use std::process::{Child, ExitStatus, Stdio};
use std::time::{Duration, Instant};

/// How the runner runs.
#[derive(Debug, Clone)]
pub struct RunOptions {
    /// The `quadpilot` executable both processes are started from.
    pub exe: PathBuf,
    /// Each scenario writes into `out/NAME/` (emptied first).
    pub out: PathBuf,
    /// Draw the flight log to PNG.
    pub plot: bool,
}

/// After the daemon is gone, how long the autopilot may take to land and disarm by itself.
const SETTLE_LIMIT: Duration = Duration::from_secs(60);

/// How long an operator step may take: connecting (the daemon may still be binding its socket
/// when the first step is due), sending, and the daemon's answer.
const OPERATOR_TIMEOUT: Duration = Duration::from_secs(3);

/// The `quadpilot ctl` request for a daemon command (protocol v1, docs/OPERATOR.md).
fn operator_action(cmd: &OperatorCommand) -> crate::Result<Action> {
    Ok(match *cmd {
        OperatorCommand::Task(k) => Action::Task {
            task: k.to_string(),
        },
        // The daemon's gates are 0-based, the protocol's 1-based.
        OperatorCommand::RaceFrom(g) => Action::Race {
            gate: i64::from(g) + 1,
        },
        OperatorCommand::Velocity([vx, vy, vz]) => Action::Vel { vx, vy, vz },
        OperatorCommand::Height(z) => Action::Height { z },
        OperatorCommand::Hover => Action::Hover,
        OperatorCommand::Land => Action::Land,
        OperatorCommand::Kill => Action::Kill,
        OperatorCommand::Resume => Action::Resume,
        OperatorCommand::Shutdown => anyhow::bail!(
            "Shutdown is not an operator socket command (SIGINT/SIGTERM only); allowed: task, \
             race, vel, height, hover, land, kill, resume"
        ),
    })
}

/// Send `cmd` (with `reason`, logged by the daemon, at most 64 bytes) to the daemon's operator
/// socket at `socket` through the `quadpilot ctl` client and return the daemon's answer line.
/// A refusal (`{"ok":false,...}`) is an error naming the command and the daemon's error.
pub fn send_operator_command(
    socket: &Path,
    cmd: &OperatorCommand,
    reason: Option<&str>,
) -> crate::Result<String> {
    let mut req = operator_action(cmd)?.request();
    if let Some(r) = reason {
        req.insert("reason".into(), r.into());
    }
    let end = Instant::now() + OPERATOR_TIMEOUT;
    // A socket that is not there yet (or not yet listening) is tried again until the deadline.
    let mut c = loop {
        match Connection::open(socket, OPERATOR_TIMEOUT) {
            Ok(c) => break c,
            Err(_) if Instant::now() < end => std::thread::sleep(Duration::from_millis(20)),
            Err(e) => {
                return Err(e.context(format!(
                    "operator {cmd:?}: no daemon answered within {:.0} s",
                    OPERATOR_TIMEOUT.as_secs_f64()
                )))
            }
        }
    };
    let sent = c.send(&serde_json::Value::Object(req));
    // A refused client is answered and closed at once: its send may fail, the answer is there.
    let answer = match c.answer() {
        Ok(a) => a,
        Err(e) => {
            return Err(sent
                .err()
                .unwrap_or(e)
                .context(format!("operator {cmd:?} via {}", socket.display())))
        }
    };
    if answer["ok"] != true {
        anyhow::bail!("operator {cmd:?}: {}", error_text(&answer));
    }
    Ok(answer.to_string())
}

/// Where the run's daemon serves its operator socket: `operator.sock` in the run's folder, or,
/// when that path is too long for a Unix socket, a file in the system's temporary directory.
fn operator_socket_path(dir: &Path, name: &str) -> PathBuf {
    let p = dir.join("operator.sock");
    if p.as_os_str().len() <= MAX_SOCKET_PATH {
        return p;
    }
    let short: String = name.chars().take(32).collect();
    std::env::temp_dir().join(format!("quadpilot-{}-{short}.sock", std::process::id()))
}

/// Longest socket path `[operator] socket` allows, bytes.
const MAX_SOCKET_PATH: usize = 100;

/// A child process, SIGKILLed on drop unless it already exited.
struct Proc {
    child: Child,
}

impl Proc {
    fn spawn(exe: &Path, args: &[String], out: &Path) -> crate::Result<Proc> {
        let f =
            std::fs::File::create(out).with_context(|| format!("creating {}", out.display()))?;
        let child = std::process::Command::new(exe)
            .args(args)
            .env("QUADPILOT_LOG", "info")
            // Plain text in the log files.
            .env("NO_COLOR", "1")
            .stdin(Stdio::null())
            .stdout(f.try_clone()?)
            .stderr(f)
            .spawn()
            .with_context(|| format!("starting {} {}", exe.display(), args[0]))?;
        Ok(Proc { child })
    }

    fn exited(&mut self) -> Option<ExitStatus> {
        self.child.try_wait().ok().flatten()
    }

    fn kill(&mut self) -> Option<ExitStatus> {
        let _ = self.child.kill();
        self.child.wait().ok()
    }

    /// SIGTERM (the emulator flushes its truth log), then SIGKILL after `limit`.
    fn terminate(&mut self, limit: Duration) {
        if self.exited().is_some() {
            return;
        }
        if let Ok(pid) = i32::try_from(self.child.id()) {
            // SAFETY: kill(2) on our own child's pid; no memory is involved.
            unsafe {
                libc::kill(pid, libc::SIGTERM);
            }
        }
        let end = Instant::now() + limit;
        while Instant::now() < end {
            if self.exited().is_some() {
                return;
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        self.kill();
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        if self.exited().is_none() {
            self.kill();
        }
    }
}

/// A free UDP port on loopback for another process to take (the daemon must be told a fixed
/// port), chosen below the kernel's ephemeral range: a port from `bind(:0)`, once released, can
/// be handed to any socket that sends before binding (an auto-bind) in the window before the
/// daemon binds it, and the daemon then rightly refuses to start. Never the same port twice in
/// one process.
pub fn free_udp_port() -> std::io::Result<u16> {
    use std::sync::atomic::{AtomicU32, Ordering};
    static NEXT: AtomicU32 = AtomicU32::new(0);
    // Linux's default ephemeral range starts at 32768; read the real one where there is one.
    let low = std::fs::read_to_string("/proc/sys/net/ipv4/ip_local_port_range")
        .ok()
        .and_then(|t| t.split_whitespace().next()?.parse::<u32>().ok())
        .unwrap_or(32768)
        .clamp(2048, 65535);
    let (first, span) = (1024u32, low - 1024);
    let start = std::process::id().wrapping_mul(7919) % span;
    for _ in 0..span {
        let k = NEXT.fetch_add(1, Ordering::Relaxed);
        let port = (first + (start + k * 13) % span) as u16;
        if UdpSocket::bind(("127.0.0.1", port)).is_ok() {
            return Ok(port);
        }
    }
    // Nothing free below the ephemeral range: take any.
    Ok(UdpSocket::bind("127.0.0.1:0")?.local_addr()?.port())
}

/// A fresh random signing key for one run, owner-only (`link.key` in the run's folder).
fn write_run_key(dir: &Path) -> crate::Result<PathBuf> {
    use rand::Rng;
    use std::io::Write;
    let key: [u8; 32] = rand::rng().random();
    let hex: String = key.iter().map(|b| format!("{b:02x}")).collect();
    let path = dir.join("link.key");
    let mut o = std::fs::OpenOptions::new();
    o.write(true).create(true).truncate(true);
    #[cfg(unix)]
    std::os::unix::fs::OpenOptionsExt::mode(&mut o, 0o600);
    o.open(&path)
        .and_then(|mut f| writeln!(f, "{hex}"))
        .with_context(|| format!("writing {}", path.display()))?;
    Ok(path)
}

/// The autopilot's ids from a port that is not the autopilot's (see [`FaultKind::Spoof`]).
fn spoof_from_another_port(daemon: SocketAddr) -> crate::Result<()> {
    use crate::link::mavlink::modes::{FlightMode, Px4Mode};
    let mut out = Vec::new();
    super::proxy::spoofed_frames(
        &mut crate::link::codec::Encoder::new(1, 1),
        FlightMode::Px4(Px4Mode::Offboard),
        &mut out,
    );
    let s = UdpSocket::bind("127.0.0.1:0")?;
    s.send_to(&out, daemon)?;
    Ok(())
}

/// A ground station flooding the daemon from its own port for 1 s (see [`FaultKind::GcsFlood`]).
fn gcs_flood(daemon: SocketAddr) -> std::thread::JoinHandle<()> {
    std::thread::spawn(move || {
        use mavlink::dialects::common::*;
        let Ok(s) = UdpSocket::bind("127.0.0.1:0") else {
            return;
        };
        let mut enc = crate::link::codec::Encoder::new(255, 190);
        let hb = MavMessage::HEARTBEAT(HEARTBEAT_DATA {
            custom_mode: 0,
            mavtype: MavType::MAV_TYPE_GCS,
            autopilot: MavAutopilot::MAV_AUTOPILOT_INVALID,
            base_mode: MavModeFlag::empty(),
            system_status: MavState::MAV_STATE_ACTIVE,
            mavlink_version: 3,
        });
        let cmd = crate::link::mavlink::command::command_long(
            MavCmd::MAV_CMD_REQUEST_MESSAGE,
            [0.0; 7],
            1,
            191,
            0,
        );
        let end = Instant::now() + Duration::from_secs(1);
        let mut out = Vec::with_capacity(512);
        while Instant::now() < end {
            out.clear();
            for _ in 0..5 {
                enc.encode_into(&hb, &mut out);
            }
            enc.encode_into(&cmd, &mut out);
            let _ = s.send_to(&out, daemon);
            std::thread::sleep(Duration::from_millis(1));
        }
    })
}

/// The run's program file: the scenario's, with the runner's addresses (link, mocap, operator
/// socket) and the scenario's own keys set.
fn program_for_run(
    s: &Scenario,
    daemon: u16,
    vicon: u16,
    proxy: SocketAddr,
    socket: &Path,
) -> ProgramFile {
    let f = &s.file;
    let mut p = s.program.clone();
    p.link.connection = format!("udpin:127.0.0.1:{daemon}");
    p.link.autopilot = f.sitl.profile;
    p.link.vicon.listen = format!("127.0.0.1:{vicon}");
    p.sitl.profile = f.sitl.profile;
    p.sitl.clock = f.sitl.clock;
    p.sitl.seed = f.sitl.seed;
    p.sitl.start_xy_m = f.vehicle.start_xy_m;
    p.sitl.start_yaw_deg = f.vehicle.start_yaw_deg;
    p.sitl.bind = "127.0.0.1:0".into();
    p.sitl.peers = vec![proxy.to_string()];
    p.sitl.log_path = None;
    // Each run its own socket, so runs never meet each other's (or a real) daemon; the allowed
    // users stay the scenario's (by default the daemon's own, which the runner is).
    p.operator.socket = socket.display().to_string();
    if p.fly.state_source == SourceKind::Vicon {
        p.sitl.vicon.target = format!("127.0.0.1:{vicon}");
    } else {
        p.sitl.vicon.rate_hz = 0.0;
    }
    p.fly.trigger = match f.sitl.clock {
        ClockMode::Lockstep => Trigger::Lockstep,
        ClockMode::Realtime => Trigger::Clock,
    };
    match &s.controller {
        ResolvedController::Classical => p.fly.controller = ControllerKind::Classical,
        ResolvedController::Policy(path) => {
            p.fly.controller = ControllerKind::Policy;
            // `[fly] policy_sha256` pins the configured file; a scenario's own file is not it.
            let pinned =
                crate::config::resolve_path(&crate::config::default_config_dir(), &p.fly.policy);
            if !crate::fly::same_file(path, std::path::Path::new(&pinned)) {
                p.fly.policy_sha256.clear();
            }
            p.fly.policy = path.display().to_string();
        }
    }
    p.fly.task = f.flight.task;
    p.fly.task_duration_s = f.flight.duration_s;
    p.fly.racing_laps = f.flight.racing_laps;
    p
}

/// Write the run's config folder (program, vehicle, tasks with the scenario's track, classical
/// controller); returns the program file's path.
fn write_config(s: &Scenario, dir: &Path, program: &ProgramFile) -> crate::Result<PathBuf> {
    let cfg = dir.join("config");
    std::fs::create_dir_all(&cfg)?;
    let src = crate::config::default_config_dir();
    let program_path = cfg.join("quadpilot.toml");
    std::fs::write(
        &program_path,
        format!(
            "# Written by `quadpilot sitl run` for {} (config/quadpilot.toml + the scenario).\n{}",
            s.path.display(),
            toml::to_string(program).context("serialising the program file")?
        ),
    )?;
    std::fs::copy(&s.vehicle_path, cfg.join("quadrotor.toml"))
        .with_context(|| format!("copying {}", s.vehicle_path.display()))?;
    std::fs::copy(src.join("classical.toml"), cfg.join("classical.toml"))?;
    let tasks_text = std::fs::read_to_string(src.join("tasks.toml"))?;
    let mut tasks: toml::Table = toml::from_str(&tasks_text).context("config/tasks.toml")?;
    let track = match &s.track_path {
        Some(t) => t.clone(),
        None => {
            let named = tasks
                .get("racing")
                .and_then(|r| r.get("track_file"))
                .and_then(|t| t.as_str())
                .unwrap_or("tracks/figure8.toml");
            src.join(named)
        }
    };
    let track =
        std::fs::canonicalize(&track).with_context(|| format!("track file {}", track.display()))?;
    if let Some(toml::Value::Table(r)) = tasks.get_mut("racing") {
        r.insert(
            "track_file".into(),
            toml::Value::String(track.display().to_string()),
        );
        // Training tracks are named relative to config/; the copy lives elsewhere.
        if let Some(toml::Value::Array(ts)) = r.get_mut("training_tracks") {
            for t in ts.iter_mut() {
                if let Some(name) = t.as_str() {
                    let p =
                        std::fs::canonicalize(src.join(name)).unwrap_or_else(|_| src.join(name));
                    *t = toml::Value::String(p.display().to_string());
                }
            }
        }
    }
    std::fs::write(cfg.join("tasks.toml"), toml::to_string(&tasks)?)?;
    Ok(program_path)
}

/// One step of the timeline: `(what, wanted at, done at, the reply or what went wrong)`,
/// simulated seconds.
type Fired = (String, f64, Option<f64>, Option<String>);

/// What happened during the flight, for the verdict.
struct Timeline {
    fired: Vec<Fired>,
    killed: bool,
    timed_out: bool,
    exit: Option<ExitStatus>,
}

/// Fly one scenario and judge it.
pub fn run(s: &Scenario, opts: &RunOptions) -> crate::Result<Report> {
    let started = Instant::now();
    let dir = opts.out.join(&s.name);
    let mut report = empty_report(s, &dir);
    fresh_dir(&dir)?;
    let daemon_port = free_udp_port()?;
    let vicon_port = free_udp_port()?;
    let daemon_addr: SocketAddr = format!("127.0.0.1:{daemon_port}").parse()?;
    let steps = timeline_steps(s);
    let (proxy, due) =
        LinkProxy::start(daemon_addr, cues_of(&steps)).context("starting the link relay")?;
    let socket = operator_socket_path(&dir, &s.name);
    let mut program = program_for_run(s, daemon_port, vicon_port, proxy.sitl_side(), &socket);
    if s.file.sitl.signed {
        let key = write_run_key(&dir)?;
        program.link.signing_key = key.display().to_string();
        program.sitl.signing_key = key.display().to_string();
    }
    let files = RunFiles::in_dir(&dir);
    let program_path = write_config(s, &dir, &program)?;
    let mut sitl = spawn_emulator(&opts.exe, &program_path, &program, &files)?;
    let fly = spawn_daemon(&opts.exe, &program_path, &files)?;
    let deadline = started + Duration::from_secs_f64(s.file.timeout_s);
    let mut flight = Flight {
        fly,
        daemon_addr,
        socket,
        idle_clients: Vec::new(),
        floods: Vec::new(),
    };
    let tl = flight.fly_steps(&steps, &due, deadline, &proxy);
    flight.end_faults();
    settle(&proxy, &tl, &mut report);
    report.sim_s = proxy.observed().sim_t;
    sitl.terminate(Duration::from_secs(5));
    drop(proxy);
    let log = measure::read_flight_log(&files.flight_csv);
    judge(s, &program, &files, log.as_ref(), &tl, &mut report);
    plot_flight(opts, log.as_ref(), &dir, &mut report);
    report.wall_s = started.elapsed().as_secs_f64();
    report.files = files_in(&dir)?;
    std::fs::write(dir.join("verdict.txt"), report.describe())?;
    Ok(report)
}

/// The report before anything was flown.
fn empty_report(s: &Scenario, dir: &Path) -> Report {
    Report {
        name: s.name.clone(),
        file: s.path.clone(),
        controller: s.controller.describe(),
        outcome: None,
        checks: Vec::new(),
        measured: Default::default(),
        out_dir: dir.to_path_buf(),
        files: Vec::new(),
        wall_s: 0.0,
        sim_s: 0.0,
        notes: Vec::new(),
    }
}

/// `dir`, emptied (or created).
fn fresh_dir(dir: &Path) -> crate::Result<()> {
    if dir.exists() {
        std::fs::remove_dir_all(dir).with_context(|| format!("emptying {}", dir.display()))?;
    }
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    Ok(())
}

/// The flight's timeline: injections and operator steps, due on the emulator's clock, in time
/// order.
fn timeline_steps(s: &Scenario) -> Vec<(f64, Step)> {
    let mut steps: Vec<(f64, Step)> = s
        .file
        .inject
        .iter()
        .map(|i| (i.at_s, Step::Inject(i.fault)))
        .chain(
            s.file
                .operator
                .iter()
                .enumerate()
                .filter_map(|(k, o)| Some((o.at_s, Step::Operator(k, o.command()?)))),
        )
        .collect();
    steps.sort_by(|a, b| a.0.total_cmp(&b.0));
    steps
}

/// The relay's cues for the timeline, one per step (its index is the cue's id).
fn cues_of(steps: &[(f64, Step)]) -> Vec<Cue> {
    steps
        .iter()
        .enumerate()
        .map(|(id, (at_s, st))| Cue {
            when: Due::At(*at_s),
            id,
            link: link_mode_of(st),
            // An operator step lands on its tick: the relay holds the clock until it is sent.
            hold: matches!(st, Step::Operator(..)),
        })
        .collect()
}

/// What the relay does to the link at a step (`None`: the runner acts, the link is left).
fn link_mode_of(st: &Step) -> Option<LinkMode> {
    match st {
        Step::Inject(FaultKind::DropState) => Some(LinkMode::DropState),
        Step::Inject(FaultKind::CutLink) => Some(LinkMode::Cut),
        Step::Inject(FaultKind::RestoreLink) => Some(LinkMode::Pass),
        Step::Inject(FaultKind::GlitchState) => Some(LinkMode::GlitchState),
        Step::Inject(FaultKind::Replay) => Some(LinkMode::Replay),
        Step::Inject(FaultKind::Forge) => Some(LinkMode::Forge),
        Step::Inject(FaultKind::Spoof) => Some(LinkMode::SpoofSystem),
        Step::Inject(FaultKind::GcsFlood | FaultKind::IdleClients) => None,
        // Cut at the exact time, so the kill that follows acts then too.
        Step::Inject(FaultKind::KillDaemon) => Some(LinkMode::Cut),
        Step::Operator(..) => None,
    }
}

/// The files one run writes in its folder.
struct RunFiles {
    flight_csv: PathBuf,
    truth_csv: PathBuf,
    fly_out: PathBuf,
    sitl_out: PathBuf,
}

impl RunFiles {
    fn in_dir(dir: &Path) -> Self {
        RunFiles {
            flight_csv: dir.join("flight.csv"),
            truth_csv: dir.join("truth.csv"),
            fly_out: dir.join("fly.log"),
            sitl_out: dir.join("sitl.log"),
        }
    }
}

fn path_arg(p: &Path) -> String {
    p.display().to_string()
}

/// `quadpilot sitl` on the run's config, writing the truth log.
fn spawn_emulator(
    exe: &Path,
    program_path: &Path,
    program: &ProgramFile,
    files: &RunFiles,
) -> crate::Result<Proc> {
    let mut args = vec![
        "sitl".to_string(),
        "--config".into(),
        path_arg(program_path),
        "--vehicle".into(),
        path_arg(&program_path.with_file_name("quadrotor.toml")),
        "--truth-log".into(),
        path_arg(&files.truth_csv),
    ];
    if program.sitl.vicon.rate_hz <= 0.0 {
        args.extend(["--vicon".to_string(), "off".to_string()]);
    }
    Proc::spawn(exe, &args, &files.sitl_out)
}

/// `quadpilot fly` on the run's config, writing the flight log.
fn spawn_daemon(exe: &Path, program_path: &Path, files: &RunFiles) -> crate::Result<Proc> {
    let args = vec![
        "fly".to_string(),
        "--config".into(),
        path_arg(program_path),
        "--flight-log".into(),
        path_arg(&files.flight_csv),
    ];
    Proc::spawn(exe, &args, &files.fly_out)
}

/// The flight under way: the daemon, and what the runner's own faults hold.
struct Flight {
    fly: Proc,
    daemon_addr: SocketAddr,
    socket: PathBuf,
    /// Operator clients that connect and say nothing (IdleClients), held to the end.
    idle_clients: Vec<std::os::unix::net::UnixStream>,
    floods: Vec<std::thread::JoinHandle<()>>,
}

impl Flight {
    /// Act on each step as the relay reports it due, until the daemon exits, is killed or the
    /// run's deadline passes.
    fn fly_steps(
        &mut self,
        steps: &[(f64, Step)],
        due: &std::sync::mpsc::Receiver<(usize, f64)>,
        deadline: Instant,
        proxy: &LinkProxy,
    ) -> Timeline {
        let mut tl = Timeline {
            fired: steps
                .iter()
                .map(|(at, st)| (st.name(), *at, None, None))
                .collect(),
            killed: false,
            timed_out: false,
            exit: None,
        };
        loop {
            if let Some(st) = self.fly.exited() {
                tl.exit = Some(st);
                break;
            }
            if Instant::now() > deadline {
                tl.timed_out = true;
                tl.exit = self.fly.kill();
                break;
            }
            let Ok((id, sim_t)) = due.recv_timeout(Duration::from_millis(5)) else {
                continue;
            };
            let (Some((_, step)), Some(fired)) = (steps.get(id), tl.fired.get_mut(id)) else {
                continue;
            };
            fired.2 = Some(sim_t);
            if let Step::Inject(FaultKind::KillDaemon) = step {
                tl.exit = self.fly.kill();
                tl.killed = true;
                break;
            }
            self.act(step, fired, proxy);
        }
        tl
    }

    /// Carry out one due step (all but the daemon's kill); what it came to goes in `fired`.
    fn act(&mut self, step: &Step, fired: &mut Fired, proxy: &LinkProxy) {
        match step {
            Step::Inject(FaultKind::Spoof) => {
                // The proxy sent the other system's half; the other port's half is ours.
                if let Err(e) = spoof_from_another_port(self.daemon_addr) {
                    fired.3 = Some(format!("{e:#}"));
                }
            }
            Step::Inject(FaultKind::GcsFlood) => self.floods.push(gcs_flood(self.daemon_addr)),
            Step::Inject(FaultKind::IdleClients) => {
                for _ in 0..8 {
                    match std::os::unix::net::UnixStream::connect(&self.socket) {
                        Ok(c) => self.idle_clients.push(c),
                        Err(e) => fired.3 = Some(format!("operator socket: {e}")),
                    }
                }
            }
            Step::Inject(_) => {}
            // The reason names the step as errors in the file do, for the flight log.
            Step::Operator(k, c) => {
                let sent = send_operator_command(
                    &self.socket,
                    c,
                    Some(&format!("scenario operator[{k}]")),
                );
                proxy.release();
                match sent {
                    Ok(r) => fired.3 = Some(r),
                    Err(e) => {
                        fired.2 = None;
                        fired.3 = Some(format!("{e:#}"));
                    }
                }
            }
        }
    }

    /// The idle clients let go and the floods finished.
    fn end_faults(&mut self) {
        self.idle_clients.clear();
        for f in self.floods.drain(..) {
            let _ = f.join();
        }
    }
}

/// The daemon is gone: wait for the autopilot to be down and disarmed (its own failsafe may
/// still be landing), then let the truth log record a few steps on the ground.
fn settle(proxy: &LinkProxy, tl: &Timeline, report: &mut Report) {
    let settle_end = Instant::now() + SETTLE_LIMIT;
    loop {
        let o = proxy.observed();
        if !o.armed_ever || !o.armed || tl.timed_out {
            break;
        }
        if Instant::now() > settle_end {
            report.notes.push(format!(
                "the autopilot was still armed {:.0} s after the daemon ended",
                SETTLE_LIMIT.as_secs_f64()
            ));
            break;
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    if proxy.observed().armed_ever && !tl.timed_out {
        let t0 = proxy.observed().sim_t;
        let end = Instant::now() + Duration::from_secs(3);
        while proxy.observed().sim_t < t0 + 0.2 && Instant::now() < end {
            std::thread::sleep(Duration::from_millis(10));
        }
    }
}

/// The verdict: the logs measured, the outcome and every expectation checked.
fn judge(
    s: &Scenario,
    program: &ProgramFile,
    files: &RunFiles,
    log: Option<&crate::flightlog::Table>,
    tl: &Timeline,
    report: &mut Report,
) {
    let daemon_out = std::fs::read_to_string(&files.fly_out).unwrap_or_default();
    let truth = Truth::parse(&std::fs::read_to_string(&files.truth_csv).unwrap_or_default());
    let measured = measure::measure(&daemon_out, log, &truth, program.fly.stabilize_height_m);
    let armed = matches!(measured.get("armed_ever"), Some(measure::Value::Flag(true)));
    let outcome = outcome_of(tl, armed);
    report.outcome = Some(outcome);
    let want = &s.file.expect;
    report.checks.push(outcome_check(
        outcome,
        want.outcome,
        s.file.timeout_s,
        &daemon_out,
    ));
    if let Some(r) = &want.reason {
        report.checks.push(reason_check(r, &daemon_out));
    }
    for e in &want.events {
        report.checks.push(event_check(e, log));
    }
    for (what, at, done, reply) in &tl.fired {
        report.checks.push(Check {
            name: what.clone(),
            pass: done.is_some(),
            detail: match (done, reply) {
                (Some(d), None) => format!("at {d:.2} s (wanted {at:.2} s)"),
                (Some(d), Some(r)) => format!("at {d:.2} s (wanted {at:.2} s), reply {r}"),
                (None, Some(e)) => format!("not delivered at {at:.2} s: {e}"),
                (None, None) => format!(
                    "never happened: wanted at {at:.2} s, the flight ended at {:.2} s",
                    report.sim_s
                ),
            },
        });
    }
    for (name, th) in s.file.thresholds.set() {
        report
            .checks
            .push(measure::check_threshold(name, th, &measured));
    }
    report.measured = measured;
}

/// How the flight ended, from the timeline and whether the vehicle ever armed.
fn outcome_of(tl: &Timeline, armed: bool) -> Outcome {
    if tl.timed_out {
        Outcome::TimedOut
    } else if tl.killed {
        Outcome::Killed
    } else if tl.exit.is_some_and(|e| e.success()) {
        Outcome::Clean
    } else if armed {
        Outcome::Failsafe
    } else {
        Outcome::Refused
    }
}

/// The outcome against the expected one, with the daemon's last word when they differ.
fn outcome_check(outcome: Outcome, want: Outcome, timeout_s: f64, daemon_out: &str) -> Check {
    Check {
        name: "outcome".into(),
        pass: outcome == want,
        detail: format!(
            "{} (expected {}){}",
            outcome.name(),
            want.name(),
            match outcome {
                Outcome::TimedOut =>
                    format!(": the run did not end within timeout_s = {} s", timeout_s),
                _ => match last_line_with(daemon_out, &["flight ended", "error:"]) {
                    Some(l) if outcome != want => format!("; the daemon said: {l}"),
                    _ => String::new(),
                },
            }
        ),
    }
}

/// The expected reason in the daemon's output.
fn reason_check(r: &str, daemon_out: &str) -> Check {
    let found = daemon_out.contains(r);
    Check {
        name: "reason".into(),
        pass: found,
        detail: format!(
            "{r:?} {} the daemon's output{}",
            if found { "in" } else { "NOT in" },
            match last_line_with(daemon_out, &["flight ended", "error:"]) {
                Some(l) if !found => format!(" (it said: {l})"),
                _ => String::new(),
            }
        ),
    }
}

/// An expected event in the flight log.
fn event_check(e: &str, log: Option<&crate::flightlog::Table>) -> Check {
    let found = log
        .map(|l| !l.events_containing(e).is_empty())
        .unwrap_or(false);
    Check {
        name: "event".into(),
        pass: found,
        detail: format!(
            "{e:?} {}",
            match (log, found) {
                (_, true) => "in the flight log's events",
                (Some(_), false) => "NOT in the flight log's events",
                (None, false) => "NOT found: there is no flight log",
            }
        ),
    }
}

/// The flight log drawn to `flight.png` (with the `plot` feature), or a note why not.
#[cfg_attr(not(feature = "plot"), allow(unused_variables))]
fn plot_flight(
    opts: &RunOptions,
    log: Option<&crate::flightlog::Table>,
    dir: &Path,
    report: &mut Report,
) {
    #[cfg(not(feature = "plot"))]
    if opts.plot {
        report
            .notes
            .push("no plot: this build has no plots (the `plot` feature)".into());
    }
    #[cfg(feature = "plot")]
    if opts.plot {
        match log {
            Some(l) if !l.ticks.is_empty() => {
                let png = dir.join("flight.png");
                if let Err(e) =
                    crate::plot::flightlog::plot(l, &png, &crate::plot::PlotStyle::detect())
                {
                    report.notes.push(format!("plot failed: {e:#}"));
                }
            }
            _ => report
                .notes
                .push("no flight log ticks, so no plot (nothing flew)".into()),
        }
    }
}

/// The run folder's files, with the verdict about to be written, sorted.
fn files_in(dir: &Path) -> crate::Result<Vec<String>> {
    let mut files: Vec<String> = std::fs::read_dir(dir)?
        .filter_map(|e| e.ok())
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .collect();
    files.push("verdict.txt".into());
    files.sort();
    Ok(files)
}

/// A step of the flight's timeline.
enum Step {
    Inject(FaultKind),
    /// Its index in the file's `[[operator]]` list, and the command.
    Operator(usize, OperatorCommand),
}

impl Step {
    fn name(&self) -> String {
        match self {
            Step::Inject(f) => format!("inject {}", f.name()),
            Step::Operator(_, c) => format!("operator {c:?}"),
        }
    }
}

/// The last line of `text` containing any of `needles`, trimmed.
fn last_line_with<'a>(text: &'a str, needles: &[&str]) -> Option<&'a str> {
    text.lines()
        .rev()
        .find(|l| needles.iter().any(|n| l.contains(n)))
        .map(str::trim)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::operator::command::{channel, Caller, Status};
    use crate::operator::protocol::Limits;
    use crate::operator::server::{self, ServerSetup};
    use crate::tasks::TaskKind;

    /// Every scenario command goes through the daemon's real socket server and reaches the
    /// control loop's queue as itself, with the peer's credentials and the reason; a refusal is
    /// an error naming the command and the daemon's words.
    #[test]
    fn operator_steps_reach_the_loop_through_the_real_socket() {
        let dir = std::env::temp_dir().join(format!("qp-scenario-op-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let mut cfg = crate::program::ProgramFile::load_default()
            .unwrap()
            .operator;
        cfg.socket = operator_socket_path(&dir, "unit").display().to_string();
        let (tx, rx) = channel(16);
        let status = Status {
            t: 1.0,
            task: TaskKind::Stabilize,
            phase: "task",
            authority: "policy",
            reason: None,
            armed: true,
            autopilot_mode: "OFFBOARD",
            loop_rate_hz: 50.0,
            last_latency_us: 10.0,
            position: [0.0, 0.0, 2.0],
            z_d: 2.0,
            v_d: [0.0; 3],
            next_gate: 0,
            done: false,
        };
        let (_w, r) = crate::operator::latest::channel(status);
        let limits = Limits {
            velocity_max_mps: [15.0, 15.0, 5.0],
            height_range_m: cfg.height_range_m,
            gates: 6,
            max_watch_hz: cfg.max_watch_hz,
        };
        let bound = server::bind(&cfg).unwrap();
        let srv = server::spawn(
            bound,
            ServerSetup {
                cfg: cfg.clone(),
                limits,
                commands: tx,
                status: r,
                log: crate::flightlog::LogSender::disabled(),
            },
        )
        .unwrap();
        let sock = PathBuf::from(&cfg.socket);
        for c in [
            OperatorCommand::Task(TaskKind::Track),
            OperatorCommand::Task(TaskKind::Racing),
            OperatorCommand::RaceFrom(3),
            OperatorCommand::Velocity([1.0, -0.5, 0.25]),
            OperatorCommand::Height(3.5),
            OperatorCommand::Hover,
            OperatorCommand::Resume,
            OperatorCommand::Land,
            OperatorCommand::Kill,
        ] {
            let answer = send_operator_command(&sock, &c, Some("unit step")).unwrap();
            let v: serde_json::Value = serde_json::from_str(&answer).unwrap();
            assert_eq!(v["ok"], true, "{c:?}: {answer}");
            let end = Instant::now() + Duration::from_secs(2);
            let e = loop {
                if let Some(e) = rx.next() {
                    break e;
                }
                assert!(Instant::now() < end, "{c:?} never reached the loop");
                std::thread::sleep(Duration::from_millis(2));
            };
            assert_eq!(e.command, c);
            assert_eq!(e.reason.as_str(), "unit step");
            assert!(matches!(e.caller, Caller::Peer { .. }), "{:?}", e.caller);
        }
        let e = send_operator_command(&sock, &OperatorCommand::Height(40.0), None)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("Height(40.0)") && e.contains("0.5 ..= 15") && e.contains("out_of_range"),
            "{e}"
        );
        let e = send_operator_command(&sock, &OperatorCommand::RaceFrom(6), None)
            .unwrap_err()
            .to_string();
        assert!(e.contains("RaceFrom(6)") && e.contains("1 ..= 6"), "{e}");
        let e = send_operator_command(&sock, &OperatorCommand::Shutdown, None)
            .unwrap_err()
            .to_string();
        assert!(e.contains("not an operator socket command"), "{e}");
        srv.stop();
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn a_socket_path_too_long_for_unix_moves_to_the_temporary_directory() {
        let short = operator_socket_path(Path::new("/tmp/out/hover"), "hover");
        assert_eq!(short, Path::new("/tmp/out/hover/operator.sock"));
        let deep = PathBuf::from("/tmp").join("d".repeat(120)).join("hover");
        let p = operator_socket_path(&deep, "hover");
        assert!(p.as_os_str().len() <= MAX_SOCKET_PATH && p.starts_with(std::env::temp_dir()));
    }

    fn timeline(timed_out: bool, killed: bool, exit: Option<i32>) -> Timeline {
        use std::os::unix::process::ExitStatusExt;
        Timeline {
            fired: Vec::new(),
            killed,
            timed_out,
            exit: exit.map(ExitStatus::from_raw),
        }
    }

    /// A run past its deadline is timed out whatever else happened; a kill is a kill; then the
    /// daemon's exit status and whether it ever armed decide.
    #[test]
    fn the_outcome_follows_the_timeline() {
        assert_eq!(
            outcome_of(&timeline(true, true, Some(0)), true),
            Outcome::TimedOut
        );
        assert_eq!(
            outcome_of(&timeline(false, true, Some(0)), true),
            Outcome::Killed
        );
        assert_eq!(
            outcome_of(&timeline(false, false, Some(0)), false),
            Outcome::Clean
        );
        // Exit code 1 (a raw wait status of 1 << 8).
        assert_eq!(
            outcome_of(&timeline(false, false, Some(256)), true),
            Outcome::Failsafe
        );
        assert_eq!(
            outcome_of(&timeline(false, false, Some(256)), false),
            Outcome::Refused
        );
        assert_eq!(
            outcome_of(&timeline(false, false, None), false),
            Outcome::Refused
        );
    }

    /// Only operator steps hold the relayed clock; a daemon kill cuts the link at its time; the
    /// runner's own faults leave the link alone; each cue's id is its step's index.
    #[test]
    fn cues_follow_the_steps() {
        let steps = vec![
            (1.0, Step::Inject(FaultKind::KillDaemon)),
            (2.0, Step::Operator(0, OperatorCommand::Land)),
            (3.0, Step::Inject(FaultKind::GcsFlood)),
            (4.0, Step::Inject(FaultKind::DropState)),
        ];
        let cues = cues_of(&steps);
        let got: Vec<(usize, Option<LinkMode>, bool)> =
            cues.iter().map(|c| (c.id, c.link, c.hold)).collect();
        assert_eq!(
            got,
            vec![
                (0, Some(LinkMode::Cut), false),
                (1, None, true),
                (2, None, false),
                (3, Some(LinkMode::DropState), false),
            ]
        );
        assert_eq!(cues[3].when, Due::At(4.0));
    }
}
