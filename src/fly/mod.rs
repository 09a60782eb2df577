//! The offboard controller daemon, `quadpilot fly`: state in (the autopilot's estimator or
//! Vicon), the multi-task policy (or the classical controller) at the policy's rate on a
//! dedicated thread, SET_ATTITUDE_TARGET out to PX4 or ArduPilot, behind the safety gate, with
//! a flight log per flight.
//!
//! Cut the way the Agilicious pipeline is (state source -> controller -> bridge, one state
//! type) and the way mini-redis is (one idea per file):
//! - [`source`]: state sources behind [`source::StateSource`] (autopilot estimator, Vicon).
//! - [`pilot`]: the per-tick state machine (handshake, takeoff, task, land; failsafes).
//! - [`safety`]: the safety gate, a pure function with a latch.
//! - [`control_loop`] + [`clock`]: the control thread and its absolute deadlines.
//! - [`io`]: the tokio task that owns the sockets; [`commander`] its acknowledged commands;
//!   [`profile`] what PX4 and ArduPilot differ in.
//! - [`preflight`]: `--preflight`, the autopilot's parameters and streams checked, nothing
//!   flown.
//! - [`latest`]: the lock-free hand-off of newest values between the two sides.
//! - [`command`]: the operator seam, fed by the operator socket ([`crate::operator`], started
//!   here when `[operator] enabled`), [`metrics`] the task's figures, [`config`] `[fly]`.
//!   `command` and `latest` live in `operator` (its contract with the loop) and are used here.

pub mod clock;
pub mod commander;
pub mod config;
pub mod control_loop;
pub mod hover_throttle;
pub mod io;
pub mod metrics;
pub mod pilot;
pub mod plausible;
pub mod preflight;
pub mod profile;
pub mod realtime;
pub mod safety;
pub mod source;

use crate::config::ProgramFile;
use crate::control::{ClassicalConfig, ClassicalController, ClassicalMode, Controller};
use crate::flightlog::FlightLog;
use crate::link::thrust_curve::ThrustCurve;
use crate::operator::command::{self, Command, CommandSender, Status};
use crate::operator::latest;
use crate::physics::QuadrotorFile;
use crate::policy::{Expectations, OnnxPolicy, PolicyController};
use crate::tasks::{TaskKind, TasksConfig};
use anyhow::Context;
use clock::{Ticker, Trigger};
use config::ControllerKind;
use pilot::{Ending, Pilot, PilotSetup};
use profile::{AutopilotStatus, Profile};
use safety::SafetyGate;
use source::{AutopilotEstimator, MocapSource, SourceKind, StateSource};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// Command-line arguments of `quadpilot fly`.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct Args {
    /// Task to fly after takeoff: racing, stabilize, track (default: `[fly] task`).
    #[arg(long)]
    pub task: Option<TaskKind>,
    /// Program file; quadrotor.toml, tasks.toml and classical.toml are read from its directory.
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// Policy file (default: `[fly] policy`).
    #[arg(long, value_name = "FILE")]
    pub policy: Option<PathBuf>,
    /// Who flies the task (default: `[fly] controller`).
    #[arg(long, value_enum)]
    pub controller: Option<ControllerKind>,
    /// Override `[link] connection`, e.g. udpin:0.0.0.0:14540.
    #[arg(long)]
    pub connection: Option<String>,
    /// Override `[fly] trigger`: clock, state or lockstep.
    #[arg(long, value_parser = parse_trigger)]
    pub trigger: Option<Trigger>,
    /// Override `[fly] state_source`: autopilot or vicon.
    #[arg(long, value_parser = parse_source)]
    pub state_source: Option<SourceKind>,
    /// Flight log path (default: `[fly] log_dir`/flight-<unix time>.csv).
    #[arg(long, value_name = "FILE")]
    pub flight_log: Option<PathBuf>,
    /// Also draw the flight log to PNG (next to it) when the flight ends.
    #[arg(long)]
    pub plot: bool,
    /// Start the built-in SITL (`quadpilot sitl`, lockstep) alongside and fly it; implies
    /// --plot and the lockstep trigger.
    #[arg(long)]
    pub sitl: bool,
    /// Check the autopilot instead of flying: connect, read the parameters the flight depends
    /// on and measure the state streams, and report each setting that would stop the flight
    /// or make it unsafe, with the value to set. Never arms, never changes the mode. Exits 0
    /// when nothing blocks the flight or makes it unsafe, 1 otherwise.
    #[arg(long, conflicts_with_all = ["sitl", "plot", "flight_log"])]
    pub preflight: bool,
    /// With --preflight: print the report as one JSON object instead of text.
    #[arg(long, requires = "preflight")]
    pub json: bool,
}

fn parse_trigger(s: &str) -> Result<Trigger, String> {
    match s {
        "clock" => Ok(Trigger::Clock),
        "state" => Ok(Trigger::State),
        "lockstep" => Ok(Trigger::Lockstep),
        _ => Err(format!(
            "unknown trigger {s:?}; allowed: clock, state, lockstep"
        )),
    }
}

fn parse_source(s: &str) -> Result<SourceKind, String> {
    match s {
        "autopilot" => Ok(SourceKind::Autopilot),
        "vicon" => Ok(SourceKind::Vicon),
        _ => Err(format!(
            "unknown state source {s:?}; allowed: autopilot, vicon"
        )),
    }
}

/// Everything `fly` reads from disk, checked before anything opens a socket.
pub struct Loaded {
    pub program: ProgramFile,
    pub program_path: PathBuf,
    pub vehicle: QuadrotorFile,
    pub tasks: TasksConfig,
    pub classical: ClassicalConfig,
}

/// Read the program file and the files next to it, applying the command line's overrides.
pub fn load(args: &Args) -> crate::Result<Loaded> {
    let program_path = args
        .config
        .clone()
        .unwrap_or_else(|| crate::config::default_config_dir().join("quadpilot.toml"));
    let mut program = ProgramFile::load(&program_path)?;
    let dir = crate::config::folder_of(&program_path);
    // Paths in the program file are relative to its folder (so /etc/quadpilot works as well as
    // a checkout's config/); paths on the command line to the working directory.
    let resolve = |p: &mut String| *p = crate::config::resolve_path(&dir, p);
    resolve(&mut program.fly.policy);
    resolve(&mut program.fly.log_dir);
    resolve(&mut program.link.signing_key);
    resolve(&mut program.operator.socket);
    resolve(&mut program.sitl.signing_key);
    let vehicle = QuadrotorFile::load(&dir.join("quadrotor.toml"))?;
    let tasks = TasksConfig::load(&dir.join("tasks.toml"))?;
    let classical = ClassicalConfig::load(&dir.join("classical.toml"))?;
    let f = &mut program.fly;
    if let Some(t) = args.task {
        f.task = t;
    }
    if let Some(p) = &args.policy {
        let same = same_file(Path::new(p), Path::new(&f.policy));
        let p = p.display().to_string();
        if !same && !f.policy_sha256.is_empty() {
            tracing::warn!(
                "--policy {p} overrides [fly] policy {}: its policy_sha256 pin is not checked",
                f.policy
            );
            f.policy_sha256.clear();
        }
        f.policy = p;
    }
    if let Some(c) = args.controller {
        f.controller = c;
    }
    if let Some(t) = args.trigger {
        f.trigger = t;
    }
    if let Some(s) = args.state_source {
        f.state_source = s;
    }
    if args.sitl {
        f.trigger = Trigger::Lockstep;
    }
    if let Some(c) = &args.connection {
        program.link.connection = c.clone();
        program
            .link
            .endpoint()
            .map_err(|e| anyhow::anyhow!("--connection: {e}"))?;
    }
    Ok(Loaded {
        program,
        program_path,
        vehicle,
        tasks,
        classical,
    })
}

/// What `quadpilot --print-config-paths` says: where the config directory was found, each
/// file the daemon, the emulator, eval and train read there, and the files the program file
/// names, each resolved as `fly` resolves it and marked found or missing (and why a file
/// does not load).
pub fn config_paths_report() -> String {
    let dir = crate::config::config_dir();
    let mut out = format!("config directory: {dir}\n");
    let mark = |p: &Path| if p.exists() { "found" } else { "MISSING" };
    let mut line = |what: &str, p: &Path, problem: Option<String>| {
        let status = match problem {
            Some(e) => format!("does not load: {e}"),
            None => mark(p).to_string(),
        };
        out.push_str(&format!("  {what:<22} {}  ({status})\n", p.display()));
    };
    let program_path = dir.path.join("quadpilot.toml");
    for f in [
        "quadrotor.toml",
        "tasks.toml",
        "classical.toml",
        "train.toml",
    ] {
        line(f, &dir.path.join(f), None);
    }
    let args = Args {
        config: Some(program_path.clone()),
        ..Args::default()
    };
    match load(&args) {
        Ok(l) => {
            line("quadpilot.toml", &program_path, None);
            let f = &l.program.fly;
            line("[fly] policy", Path::new(&f.policy), None);
            line("[fly] log_dir", Path::new(&f.log_dir), None);
            let key = &l.program.link.signing_key;
            if !key.is_empty() {
                line("[link] signing_key", Path::new(key), None);
            }
            line("racing track", &l.tasks.track_path, None);
            let socket = Path::new(&l.program.operator.socket);
            let note = if socket.exists() {
                "a daemon's socket is there now"
            } else {
                "made by the daemon when it starts"
            };
            out.push_str(&format!(
                "  {:<22} {}  ({note})\n",
                "[operator] socket",
                socket.display()
            ));
        }
        Err(e) => line("quadpilot.toml", &program_path, Some(format!("{e:#}"))),
    }
    out
}

/// The task controller and the control rate it runs at (the policy file's, checked against the
/// vehicle config; the vehicle config's for the classical controller).
fn task_controller(l: &Loaded) -> crate::Result<(Box<dyn Controller>, f64, String)> {
    let f = &l.program.fly;
    match f.controller {
        ControllerKind::Policy => {
            let path = PathBuf::from(&f.policy);
            if !path.exists() {
                anyhow::bail!(
                    "policy file {} does not exist; train one (`quadpilot train`), pass \
                     --policy FILE, or fly the built-in controller with --controller classical",
                    path.display()
                );
            }
            check_policy_hash(&path, &f.policy_sha256)?;
            let policy = OnnxPolicy::load(&path, &Expectations::for_vehicle(&l.vehicle))?;
            let rate = policy.metadata().control_rate_hz;
            let what = format!(
                "policy {} ({}, {} samples, seed {})",
                path.display(),
                policy.metadata().provenance.architecture,
                policy.metadata().provenance.samples,
                policy.metadata().provenance.seed
            );
            Ok((Box::new(PolicyController::new(policy)), rate, what))
        }
        ControllerKind::Classical => {
            let mut c = ClassicalController::new(l.classical.clone(), &l.vehicle);
            c.set_mode(ClassicalMode::FollowTask);
            Ok((
                Box::new(c),
                l.vehicle.action.control_rate_hz,
                "the classical controller".into(),
            ))
        }
    }
}

/// The policy file is the one `[fly] policy_sha256` names ("" pins nothing).
pub fn check_policy_hash(path: &Path, want: &str) -> crate::Result<()> {
    if want.is_empty() {
        return Ok(());
    }
    let bytes = std::fs::read(path)
        .map_err(|e| anyhow::anyhow!("reading policy file {}: {e}", path.display()))?;
    let got = sha256_hex(&bytes);
    if !got.eq_ignore_ascii_case(want) {
        anyhow::bail!(
            "policy file {} is not the one [fly] policy_sha256 names: its SHA-256 is {got}, the \
             config says {want}; refusing to fly it (the file changed, or it is another file). If \
             this file is intended, set policy_sha256 to its hash (`sha256sum {}`)",
            path.display(),
            path.display()
        );
    }
    tracing::info!("policy file {}: SHA-256 {got} as pinned", path.display());
    Ok(())
}

/// Do `a` and `b` name the same file (as the paths are written, or once resolved)?
pub fn same_file(a: &Path, b: &Path) -> bool {
    a == b
        || matches!(
            (std::fs::canonicalize(a), std::fs::canonicalize(b)),
            (Ok(x), Ok(y)) if x == y
        )
}

/// SHA-256 of `bytes`, lowercase hex.
pub fn sha256_hex(bytes: &[u8]) -> String {
    use sha2::Digest;
    sha2::Sha256::digest(bytes)
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect()
}

/// A running daemon's handles (for tests and the operator socket).
pub struct Daemon {
    /// The operator socket (`[operator] enabled`), stopped when the flight ends.
    operator: Option<crate::operator::server::Server>,
    pub commands: CommandSender,
    pub status: latest::Reader<Status>,
    pub log_path: PathBuf,
    control: std::thread::JoinHandle<(Ending, control_loop::LoopStats)>,
    io: std::thread::JoinHandle<crate::Result<io::IoStats>>,
    stop: tokio::sync::watch::Sender<bool>,
    log: FlightLog,
    pilot_metrics: Arc<std::sync::Mutex<Option<metrics::FlightMetrics>>>,
}

/// How a flight went, with the figures the daemon measured.
pub struct Report {
    pub ending: Ending,
    pub loop_stats: control_loop::LoopStats,
    pub io_stats: io::IoStats,
    pub metrics: Option<metrics::FlightMetrics>,
    pub log_path: PathBuf,
    pub log_rows: u64,
}

/// Start the daemon: load the controller, open the link, start the threads.
pub fn start(l: Loaded, log_path: PathBuf) -> crate::Result<Daemon> {
    let epoch = Instant::now();
    let (task_ctl, rate_hz, what) = task_controller(&l)?;
    // Before anything else opens: a second daemon on the same socket is refused here.
    let operator_socket = if l.program.operator.enabled {
        Some(crate::operator::server::bind(&l.program.operator)?)
    } else {
        None
    };
    // The signing key is read before anything flies: a missing or unsafe key file stops here.
    let signer = l
        .program
        .link
        .signer()
        .map_err(|e| anyhow::anyhow!("{e}"))?
        .map(std::sync::Arc::new);
    let f = l.program.fly.clone();
    let params = l.vehicle.params();
    let map = l.vehicle.action_map();
    let curve = ThrustCurve::from_config(&l.program.link.thrust_curve, params.hover_thrust());
    let profile = Profile::new(l.program.link.autopilot, f.ardupilot_mode, f.handover_mode);
    let period = 1.0 / rate_hz;
    tracing::info!(
        "flying {} with {what} at {rate_hz} Hz over {} ({}), state from {:?}, trigger {:?}",
        f.task,
        l.program.link.connection,
        profile.kind.name(),
        f.state_source,
        f.trigger
    );

    let (log, ticks) = FlightLog::create(&log_path, f.log_capacity, epoch)?;
    log.events.event(&format!(
        "quadpilot fly {}: task {} with {what} at {rate_hz} Hz; link {} ({}); state {:?}; trigger {:?}",
        env!("CARGO_PKG_VERSION"),
        f.task,
        l.program.link.connection,
        profile.kind.name(),
        f.state_source,
        f.trigger
    ));

    let (state_w, state_r) = latest::channel::<Option<crate::physics::QuadState>>(None);
    let (ap_w, ap_r) = latest::channel(AutopilotStatus::UNKNOWN);
    let (rep_w, rep_r) = latest::channel(pilot::CommandReport::NONE);
    let status0 = Status::connecting(f.task);
    let (status_w, status_r) = latest::channel(status0);
    // The operator socket's own copy of the status (a triple buffer has one reader).
    let (op_status_w, op_status_r) = latest::channel(status0);
    let (sp_tx, sp_rx) = tokio::sync::mpsc::channel(8);
    let (req_tx, req_rx) = tokio::sync::mpsc::channel(16);
    let (cmd_tx, cmd_rx) = command::channel(32);
    let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
    let (opened_tx, opened_rx) = std::sync::mpsc::channel::<Result<(), String>>();

    let source: Box<dyn StateSource> = match f.state_source {
        SourceKind::Autopilot => Box::new(AutopilotEstimator::new(params.gravity)),
        SourceKind::Vicon => Box::new(MocapSource::new(
            f.mocap.rate_hz,
            f.mocap.cutoff_hz,
            f.mocap.derivatives,
            params.gravity,
        )),
    };
    let vicon = match f.state_source {
        SourceKind::Vicon => {
            let addr = l
                .program
                .link
                .vicon
                .listen_addr()
                .map_err(|e| anyhow::anyhow!("[link.vicon] listen: {e}"))?;
            let sock = std::net::UdpSocket::bind(addr)
                .with_context(|| format!("binding the Vicon socket {addr}"))?;
            sock.set_nonblocking(true)?;
            Some((
                sock,
                l.program.link.vicon.object.clone(),
                l.program.link.vicon.world,
            ))
        }
        SourceKind::Autopilot => None,
    };
    let mut streams = crate::link::streams::StreamMonitor::new(
        l.program.link.streams.clone(),
        l.program.link.autopilot,
        f.state_source == SourceKind::Autopilot,
        f.state_source == SourceKind::Autopilot || f.mocap.derivatives == source::Derivatives::Imu,
    );
    if f.state_source == SourceKind::Vicon {
        streams = streams.with_state_period(1.0 / f.mocap.rate_hz);
    }
    let io_setup_link = l.program.link.clone();
    let plausible = l.program.safety.plausible.clone();
    let forward = f.forward_mocap;
    let publish_on_system_time =
        f.trigger == Trigger::Lockstep && f.state_source == SourceKind::Autopilot;
    let events = log.events.clone();
    let io = std::thread::Builder::new().name("fly-io".into()).spawn(
        move || -> crate::Result<io::IoStats> {
            let rt = tokio::runtime::Builder::new_current_thread()
                .enable_all()
                .build()?;
            rt.block_on(async move {
                let vicon = match vicon {
                    Some((s, o, w)) => Some((tokio::net::UdpSocket::from_std(s)?, o, w)),
                    None => None,
                };
                io::run(
                    io::IoSetup {
                        link: io_setup_link,
                        profile,
                        source,
                        vicon,
                        forward,
                        publish_on_system_time,
                        streams,
                        plausible,
                        mocap_rate_hz: f.mocap.rate_hz,
                        signer,
                        epoch,
                    },
                    io::IoEnds {
                        state: state_w,
                        autopilot: ap_w,
                        report: rep_w,
                        setpoints: sp_rx,
                        requests: req_rx,
                        log: events,
                        stop: stop_rx,
                        opened: opened_tx,
                    },
                )
                .await
            })
        },
    )?;
    // A port in use, a missing serial device or a bad address ends the start here, named,
    // instead of a daemon waiting in `connecting` for a link it will never have.
    match opened_rx.recv_timeout(Duration::from_secs(10)) {
        Ok(Ok(())) => {}
        Ok(Err(why)) => {
            let _ = io.join();
            anyhow::bail!("{why}");
        }
        Err(std::sync::mpsc::RecvTimeoutError::Disconnected) => {
            return Err(match io.join() {
                Ok(Err(e)) => e,
                _ => {
                    anyhow::anyhow!("the autopilot link's I/O thread ended before the link opened")
                }
            });
        }
        Err(std::sync::mpsc::RecvTimeoutError::Timeout) => {
            let _ = stop_tx.send(true);
            anyhow::bail!(
                "the autopilot link {} did not open within 10 s",
                l.program.link.connection
            );
        }
    }

    let mut fallback = ClassicalController::new(l.classical.clone(), &l.vehicle);
    fallback.set_mode(ClassicalMode::Hover(None));
    let setup = PilotSetup {
        cfg: f.clone(),
        profile,
        map,
        curve,
        hover: hover_throttle::HoverThrottle::new(
            f.hover_estimate,
            l.program.link.thrust_curve.hover_throttle,
            l.program.link.thrust_curve.model_factor,
            params.hover_thrust(),
            params.gravity,
            if params.drag {
                params.drag_coefficients[2] / params.mass
            } else {
                0.0
            },
        ),
        gate: SafetyGate::new(l.program.safety.clone()),
        task_controller: task_ctl,
        task_controller_kind: f.controller,
        fallback,
        track: l.tasks.track.clone(),
        period,
    };
    let pilot = Pilot::new(setup);
    let metrics_slot = Arc::new(std::sync::Mutex::new(None));
    let slot = metrics_slot.clone();
    let (spin_us, trigger) = (f.spin_us, f.trigger);
    let loop_io = control_loop::LoopIo {
        state: state_r,
        autopilot: ap_r,
        report: rep_r,
        setpoints: sp_tx,
        requests: req_tx,
        status: status_w,
        operator_status: op_status_w,
        commands: cmd_rx,
        log: ticks,
    };
    let priority = f.realtime_priority;
    let lock = f.lock_memory;
    let rt_events = log.events.clone();
    let control = std::thread::Builder::new()
        .name("fly-control".into())
        .spawn(move || {
            if lock {
                if let Err(e) = realtime::lock_memory() {
                    tracing::warn!("{e}");
                    rt_events.event(&e);
                }
            }
            // Under SCHED_FIFO the kernel wakes the thread on time: spinning would only burn CPU.
            let mut spin = Duration::from_micros(spin_us as u64);
            if priority > 0 {
                match realtime::set_fifo_priority(priority) {
                    Ok(()) => {
                        spin = Duration::ZERO;
                        rt_events.event(&format!("control thread: SCHED_FIFO {priority}"));
                    }
                    Err(e) => {
                        tracing::warn!("{e}; flying with normal scheduling");
                        rt_events.event(&e);
                    }
                }
            }
            drop(rt_events);
            let ticker = Ticker::new(epoch, Duration::from_secs_f64(period), spin, trigger);
            let (ending, stats, pilot) = control_loop::run(pilot, loop_io, ticker, epoch);
            // After the loop: the one place the pilot's metrics leave the thread.
            if let Ok(mut m) = slot.lock() {
                *m = pilot.metrics.clone();
            }
            (ending, stats)
        })?;
    let operator = match operator_socket {
        Some(bound) => {
            let t = &l.tasks.file.track.curriculum;
            let setup = crate::operator::server::ServerSetup {
                cfg: l.program.operator.clone(),
                limits: crate::operator::protocol::Limits {
                    velocity_max_mps: [t.max_xy_mps, t.max_xy_mps, t.max_z_mps],
                    height_range_m: l.program.operator.height_range_m,
                    gates: l.tasks.track.len(),
                    max_watch_hz: l.program.operator.max_watch_hz,
                },
                commands: cmd_tx.clone(),
                status: op_status_r,
                log: log.events.clone(),
            };
            if bound.replaced_stale {
                log.events.event(&format!(
                    "operator socket: replacing the stale operator socket {} (no daemon behind it)",
                    l.program.operator.socket
                ));
            }
            let server = crate::operator::server::spawn(bound, setup)?;
            log.events.event(&format!(
                "operator socket {} (mode {:#o})",
                server.path().display(),
                l.program.operator.mode
            ));
            tracing::info!("operator socket {}", server.path().display());
            Some(server)
        }
        None => None,
    };
    Ok(Daemon {
        operator,
        commands: cmd_tx,
        status: status_r,
        log_path,
        control,
        io,
        stop: stop_tx,
        log,
        pilot_metrics: metrics_slot,
    })
}

impl Daemon {
    /// What the control loop published last (phase, authority, task, position...).
    pub fn status(&mut self) -> Status {
        self.status.latest().0
    }

    /// Hand a command to the control loop (the operator seam); `Err` gives it back when the
    /// queue is full (a kill still takes effect, see [`command::CommandSender::send`]).
    pub fn send(&self, c: Command) -> Result<(), Command> {
        self.commands.send(c)
    }

    /// Wait for the flight to end, stop the I/O side, close the log.
    pub fn wait(self) -> crate::Result<Report> {
        let (ending, loop_stats) = self
            .control
            .join()
            .map_err(|_| anyhow::anyhow!("the control thread panicked"))?;
        if let Some(op) = self.operator {
            op.stop();
        }
        let _ = self.stop.send(true);
        let io_stats = self
            .io
            .join()
            .map_err(|_| anyhow::anyhow!("the I/O thread panicked"))??;
        let rows = self.log.finish()?;
        let metrics = self.pilot_metrics.lock().ok().and_then(|m| m.clone());
        Ok(Report {
            ending,
            loop_stats,
            io_stats,
            metrics,
            log_path: self.log_path,
            log_rows: rows,
        })
    }
}

/// Default flight-log path: `log_dir/flight-<unix seconds>.csv`.
fn default_log_path(dir: &str) -> PathBuf {
    let secs = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs())
        .unwrap_or(0);
    PathBuf::from(dir).join(format!("flight-{secs}.csv"))
}

/// Median and 99th percentile of `v` (sorted in place).
pub fn median_p99(v: &mut [f32]) -> Option<(f32, f32)> {
    if v.is_empty() {
        return None;
    }
    v.sort_by(|a, b| a.total_cmp(b));
    let at = |q: f64| v[((v.len() - 1) as f64 * q).round() as usize];
    Some((at(0.5), at(0.99)))
}

pub fn run(args: Args) -> crate::Result<()> {
    if args.plot && !cfg!(feature = "plot") {
        return Err(crate::not_in_this_build("fly --plot", "plot"));
    }
    let l = load(&args)?;
    if args.preflight {
        let r = preflight::check(&l)?;
        if args.json {
            println!("{}", serde_json::to_string(&r)?);
        } else {
            println!("{}", preflight::describe(&r));
        }
        if r.passed {
            return Ok(());
        }
        let n = r
            .findings
            .iter()
            .filter(|f| f.severity >= preflight::judge::Severity::Unsafe)
            .count();
        anyhow::bail!(
            "preflight: {n} setting(s) would stop the flight or make it unsafe (the lines marked \
             BLOCKS or UNSAFE above)"
        );
    }
    let log_path = args
        .flight_log
        .clone()
        .unwrap_or_else(|| default_log_path(&l.program.fly.log_dir));
    let sitl = if args.sitl {
        Some(SitlChild::start(&l.program_path)?)
    } else {
        None
    };
    let controller = l.program.fly.controller;
    let daemon = start(l, log_path)?;
    let signals = spawn_signal_handler(daemon.commands.clone())?;
    let report = daemon.wait();
    drop(signals);
    drop(sitl);
    let report = report?;
    print_report(&report, controller);
    #[cfg(feature = "plot")]
    if args.plot || args.sitl {
        let png = report.log_path.with_extension("png");
        crate::plot::flightlog::plot_file(&report.log_path, &png)?;
        println!("plot: {}", png.display());
    }
    if report.ending.clean {
        Ok(())
    } else {
        anyhow::bail!(
            "flight ended: {} ({})",
            report.ending.why,
            report.ending.verdict.describe()
        )
    }
}

fn print_report(r: &Report, controller: config::ControllerKind) {
    println!("flight log: {} ({} rows)", r.log_path.display(), r.log_rows);
    // "Policy" authority is the task controller, whichever flies the task.
    let authority = match (r.ending.verdict.authority, controller) {
        (safety::Authority::Policy, config::ControllerKind::Classical) => {
            "the task's classical controller".to_string()
        }
        (safety::Authority::Policy, config::ControllerKind::Policy) => "the policy".to_string(),
        (a, _) => format!("{a:?}"),
    };
    println!(
        "ended: {} (authority {authority}: {})",
        r.ending.why,
        r.ending.verdict.describe()
    );
    if let Some(m) = &r.metrics {
        println!("{}", m.describe());
        println!("{}", m.to_json());
    }
    let mut lat = r.io_stats.latency_us.clone();
    if let Some((med, p99)) = median_p99(&mut lat) {
        println!(
            "state-to-setpoint latency: median {med:.0} us, p99 {p99:.0} us over {} setpoints",
            lat.len()
        );
    }
    println!(
        "loop: {} ticks, {} overruns, {} skipped deadlines",
        r.loop_stats.ticks, r.loop_stats.overruns, r.loop_stats.skipped_deadlines
    );
    let io = &r.io_stats;
    let rs = io.refused_signing;
    if rs.total() > 0 {
        println!(
            "link signing: refused {} unsigned, {} badly signed, {} replayed frames",
            rs.unsigned, rs.bad_signature, rs.replayed
        );
    }
    if io.implausible_states + io.foreign_frames + io.commands_answered > 0 {
        println!(
            "link: {} state samples refused as implausible, {} frames not from the autopilot \
             ignored, {} commands to the daemon answered UNSUPPORTED",
            io.implausible_states, io.foreign_frames, io.commands_answered
        );
    }
}

/// SIGINT / SIGTERM become `Command::Shutdown` (hover, land, disarm, exit); a second signal
/// is reported and ignored (the landing is already under way).
fn spawn_signal_handler(tx: CommandSender) -> crate::Result<SignalHandler> {
    let (stop_tx, mut stop_rx) = tokio::sync::oneshot::channel::<()>();
    let thread = std::thread::Builder::new()
        .name("fly-signals".into())
        .spawn(move || {
            let Ok(rt) = tokio::runtime::Builder::new_current_thread().enable_all().build() else {
                return;
            };
            rt.block_on(async move {
                let Ok(mut term) =
                    tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate())
                else {
                    return;
                };
                let mut count = 0;
                loop {
                    tokio::select! {
                        _ = &mut stop_rx => return,
                        _ = tokio::signal::ctrl_c() => {}
                        _ = term.recv() => {}
                    }
                    count += 1;
                    if count == 1 {
                        eprintln!("signal: hovering, then landing and disarming (signal again does not skip the landing)");
                        let _ = tx.send_from(Command::Shutdown, command::Caller::Signal, command::Note::EMPTY);
                    } else {
                        eprintln!("signal: already landing");
                    }
                }
            });
        })?;
    Ok(SignalHandler {
        stop: Some(stop_tx),
        thread: Some(thread),
    })
}

struct SignalHandler {
    stop: Option<tokio::sync::oneshot::Sender<()>>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl Drop for SignalHandler {
    fn drop(&mut self) {
        if let Some(s) = self.stop.take() {
            let _ = s.send(());
        }
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// `quadpilot sitl` started by `fly --sitl`, killed when the flight is over.
struct SitlChild(std::process::Child);

impl SitlChild {
    fn start(config: &Path) -> crate::Result<Self> {
        let exe = std::env::current_exe().context("locating the quadpilot binary")?;
        let vehicle = config.with_file_name("quadrotor.toml");
        let child = std::process::Command::new(exe)
            .arg("sitl")
            .arg("--config")
            .arg(config)
            .arg("--vehicle")
            .arg(vehicle)
            .arg("--lockstep")
            .stdin(std::process::Stdio::null())
            .spawn()
            .context("starting `quadpilot sitl`")?;
        Ok(Self(child))
    }
}

impl Drop for SitlChild {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}
