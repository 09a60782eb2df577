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
pub mod io;
pub mod metrics;
pub mod pilot;
pub mod plausible;
pub mod preflight;
pub mod profile;
pub mod realtime;
pub mod safety;
pub mod source;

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

/// The daemon's sections of the program file (`[link]`, `[fly]`, `[safety]`, `[operator]`),
/// paths resolved ([`crate::program::ProgramFile::daemon`]).
#[derive(Debug, Clone, PartialEq)]
pub struct DaemonConfig {
    pub link: crate::link::LinkConfig,
    pub fly: config::FlyConfig,
    pub safety: safety::SafetyConfig,
    pub operator: crate::operator::config::OperatorConfig,
}

/// Everything `fly` reads from disk, checked before anything opens a socket
/// ([`crate::program::load_fly`] reads it).
pub struct Loaded {
    pub program: DaemonConfig,
    pub program_path: PathBuf,
    pub vehicle: QuadrotorFile,
    pub tasks: TasksConfig,
    pub classical: ClassicalConfig,
}

impl Loaded {
    /// The files as read, with the command line's overrides applied.
    pub fn new(
        mut program: DaemonConfig,
        program_path: PathBuf,
        vehicle: QuadrotorFile,
        tasks: TasksConfig,
        classical: ClassicalConfig,
        args: &Args,
    ) -> crate::Result<Self> {
        apply_overrides(&mut program, args)?;
        Ok(Self {
            program,
            program_path,
            vehicle,
            tasks,
            classical,
        })
    }
}

/// The command line's overrides of the program file (paths on the command line are relative
/// to the working directory).
fn apply_overrides(program: &mut DaemonConfig, args: &Args) -> crate::Result<()> {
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
    Ok(())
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
        .map(Arc::new);
    let f = &l.program.fly;
    let profile = Profile::new(l.program.link.autopilot, f.ardupilot_mode, f.handover_mode);
    let (task, link, stack) = (f.task, &l.program.link.connection, profile.kind.name());
    let (source, trigger) = (f.state_source, f.trigger);
    tracing::info!(
        "flying {task} with {what} at {rate_hz} Hz over {link} ({stack}), state from {source:?}, \
         trigger {trigger:?}"
    );
    let (log, ticks) = FlightLog::create(&log_path, f.log_capacity, epoch)?;
    log.events.event(&format!(
        "quadpilot fly {}: task {task} with {what} at {rate_hz} Hz; link {link} ({stack}); state \
         {source:?}; trigger {trigger:?}",
        env!("CARGO_PKG_VERSION")
    ));
    let (io_ends, loop_io, ends) = wire(f.task, log.events.clone(), ticks);
    let io = spawn_io(io_setup(&l, profile, signer, epoch)?, io_ends)?;
    let io = await_link_open(io, &ends, &l.program.link.connection)?;
    let period = 1.0 / rate_hz;
    let pilot = Pilot::new(pilot_setup(&l, profile, task_ctl, period));
    let metrics_slot = Arc::new(std::sync::Mutex::new(None));
    let control = spawn_control(
        pilot,
        loop_io,
        ControlThread::of(f, period, epoch),
        log.events.clone(),
        metrics_slot.clone(),
    )?;
    let operator = match operator_socket {
        Some(bound) => Some(spawn_operator(
            bound,
            &l,
            ends.commands.clone(),
            ends.operator_status,
            &log,
        )?),
        None => None,
    };
    Ok(Daemon {
        operator,
        commands: ends.commands,
        status: ends.status,
        log_path,
        control,
        io,
        stop: ends.stop,
        log,
        pilot_metrics: metrics_slot,
    })
}

/// The daemon's own ends of the channels between its threads.
struct DaemonEnds {
    commands: CommandSender,
    status: latest::Reader<Status>,
    /// The operator socket's own copy of the status (a triple buffer has one reader).
    operator_status: latest::Reader<Status>,
    stop: tokio::sync::watch::Sender<bool>,
    opened: std::sync::mpsc::Receiver<Result<(), String>>,
}

/// Every channel between the I/O side, the control loop and the daemon, made in one place:
/// state, autopilot status and command reports flow I/O -> loop (newest value wins);
/// setpoints and requests loop -> I/O (bounded queues the loop never waits on); commands
/// operator -> loop; status loop -> daemon and operator socket; stop daemon -> I/O; whether
/// the link opened I/O -> daemon.
fn wire(
    task: TaskKind,
    events: crate::flightlog::LogSender,
    ticks: crate::flightlog::TickSender,
) -> (io::IoEnds, control_loop::LoopIo, DaemonEnds) {
    let (state_w, state_r) = latest::channel::<Option<crate::physics::QuadState>>(None);
    let (ap_w, ap_r) = latest::channel(AutopilotStatus::UNKNOWN);
    let (rep_w, rep_r) = latest::channel(pilot::CommandReport::NONE);
    let status0 = Status::connecting(task);
    let (status_w, status_r) = latest::channel(status0);
    let (op_status_w, op_status_r) = latest::channel(status0);
    let (sp_tx, sp_rx) = tokio::sync::mpsc::channel(8);
    let (req_tx, req_rx) = tokio::sync::mpsc::channel(16);
    let (cmd_tx, cmd_rx) = command::channel(32);
    let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
    let (opened_tx, opened_rx) = std::sync::mpsc::channel::<Result<(), String>>();
    let io = io::IoEnds {
        state: state_w,
        autopilot: ap_w,
        report: rep_w,
        setpoints: sp_rx,
        requests: req_rx,
        log: events,
        stop: stop_rx,
        opened: opened_tx,
    };
    let control = control_loop::LoopIo {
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
    let daemon = DaemonEnds {
        commands: cmd_tx,
        status: status_r,
        operator_status: op_status_r,
        stop: stop_tx,
        opened: opened_rx,
    };
    (io, control, daemon)
}

/// What the I/O side needs: the link, the state source (and the Vicon socket, bound here so
/// a port in use stops the start), the stream checks and the plausibility limits.
fn io_setup(
    l: &Loaded,
    profile: Profile,
    signer: Option<Arc<crate::link::signing::Signer>>,
    epoch: Instant,
) -> crate::Result<(io::IoSetup, Option<std::net::UdpSocket>)> {
    let f = &l.program.fly;
    let gravity = l.vehicle.params().gravity;
    let source: Box<dyn StateSource> = match f.state_source {
        SourceKind::Autopilot => Box::new(AutopilotEstimator::new(gravity)),
        SourceKind::Vicon => Box::new(MocapSource::new(
            f.mocap.rate_hz,
            f.mocap.cutoff_hz,
            f.mocap.derivatives,
            gravity,
        )),
    };
    let from_autopilot = f.state_source == SourceKind::Autopilot;
    let vicon_socket = if from_autopilot {
        None
    } else {
        Some(bind_vicon(&l.program.link.vicon)?)
    };
    let mut streams = crate::link::streams::StreamMonitor::new(
        l.program.link.streams.clone(),
        l.program.link.autopilot,
        from_autopilot,
        from_autopilot || f.mocap.derivatives == source::Derivatives::Imu,
    );
    if !from_autopilot {
        streams = streams.with_state_period(1.0 / f.mocap.rate_hz);
    }
    let setup = io::IoSetup {
        link: l.program.link.clone(),
        profile,
        source,
        vicon: None,
        forward: f.forward_mocap,
        publish_on_system_time: f.trigger == Trigger::Lockstep && from_autopilot,
        streams,
        plausible: l.program.safety.plausible.clone(),
        mocap_rate_hz: f.mocap.rate_hz,
        signer,
        epoch,
    };
    Ok((setup, vicon_socket))
}

/// The Vicon socket (`[link.vicon] listen`), non-blocking, for the I/O side's runtime.
fn bind_vicon(vicon: &crate::link::ViconInputConfig) -> crate::Result<std::net::UdpSocket> {
    let addr = vicon
        .listen_addr()
        .map_err(|e| anyhow::anyhow!("[link.vicon] listen: {e}"))?;
    let sock = std::net::UdpSocket::bind(addr)
        .with_context(|| format!("binding the Vicon socket {addr}"))?;
    sock.set_nonblocking(true)?;
    Ok(sock)
}

/// The I/O side: a thread with a single-threaded tokio runtime that owns the sockets.
fn spawn_io(
    (mut setup, vicon_socket): (io::IoSetup, Option<std::net::UdpSocket>),
    ends: io::IoEnds,
) -> crate::Result<std::thread::JoinHandle<crate::Result<io::IoStats>>> {
    let vicon_object = (setup.link.vicon.object.clone(), setup.link.vicon.world);
    let thread = std::thread::Builder::new().name("fly-io".into()).spawn(
        move || -> crate::Result<io::IoStats> {
            let rt = tokio::runtime::Builder::new_current_thread()
                .enable_all()
                .build()?;
            rt.block_on(async move {
                if let Some(s) = vicon_socket {
                    let (object, world) = vicon_object;
                    setup.vicon = Some((tokio::net::UdpSocket::from_std(s)?, object, world));
                }
                io::run(setup, ends).await
            })
        },
    )?;
    Ok(thread)
}

/// Wait until the I/O side says whether the link opened. A port in use, a missing serial
/// device or a bad address ends the start here, named, instead of a daemon waiting in
/// `connecting` for a link it will never have.
fn await_link_open(
    io: std::thread::JoinHandle<crate::Result<io::IoStats>>,
    ends: &DaemonEnds,
    connection: &str,
) -> crate::Result<std::thread::JoinHandle<crate::Result<io::IoStats>>> {
    match ends.opened.recv_timeout(Duration::from_secs(10)) {
        Ok(Ok(())) => Ok(io),
        Ok(Err(why)) => {
            let _ = io.join();
            anyhow::bail!("{why}");
        }
        Err(std::sync::mpsc::RecvTimeoutError::Disconnected) => Err(match io.join() {
            Ok(Err(e)) => e,
            _ => anyhow::anyhow!("the autopilot link's I/O thread ended before the link opened"),
        }),
        Err(std::sync::mpsc::RecvTimeoutError::Timeout) => {
            let _ = ends.stop.send(true);
            anyhow::bail!("the autopilot link {connection} did not open within 10 s");
        }
    }
}

/// The pilot's parts: the task controller, the classical fallback (hovering), the safety
/// gate, the thrust curve and its in-flight hover-throttle estimate.
fn pilot_setup(
    l: &Loaded,
    profile: Profile,
    task_controller: Box<dyn Controller>,
    period: f64,
) -> PilotSetup {
    let f = &l.program.fly;
    let params = l.vehicle.params();
    let thrust = &l.program.link.thrust_curve;
    let mut fallback = ClassicalController::new(l.classical.clone(), &l.vehicle);
    fallback.set_mode(ClassicalMode::Hover(None));
    PilotSetup {
        cfg: f.clone(),
        profile,
        map: l.vehicle.action_map(),
        curve: ThrustCurve::from_config(thrust, params.hover_thrust()),
        hover: crate::link::hover_throttle::HoverThrottle::for_vehicle(
            f.hover_estimate,
            thrust,
            &params,
        ),
        gate: SafetyGate::new(l.program.safety.clone()),
        task_controller,
        task_controller_kind: f.controller,
        fallback,
        track: l.tasks.track.clone(),
        period,
    }
}

/// How the control thread runs: its period, scheduling and memory locking (`[fly]`).
struct ControlThread {
    period: f64,
    epoch: Instant,
    spin_us: u32,
    trigger: Trigger,
    realtime_priority: u8,
    lock_memory: bool,
}

impl ControlThread {
    fn of(f: &config::FlyConfig, period: f64, epoch: Instant) -> Self {
        Self {
            period,
            epoch,
            spin_us: f.spin_us,
            trigger: f.trigger,
            realtime_priority: f.realtime_priority,
            lock_memory: f.lock_memory,
        }
    }

    /// Lock memory and take SCHED_FIFO as configured (each failure logged, not fatal); the
    /// spin before each deadline, zero under SCHED_FIFO (the kernel wakes the thread on
    /// time: spinning would only burn CPU).
    fn prepare(&self, events: &crate::flightlog::LogSender) -> Duration {
        if self.lock_memory {
            if let Err(e) = realtime::lock_memory() {
                tracing::warn!("{e}");
                events.event(&e);
            }
        }
        let priority = self.realtime_priority;
        if priority == 0 {
            return Duration::from_micros(self.spin_us as u64);
        }
        match realtime::set_fifo_priority(priority) {
            Ok(()) => {
                events.event(&format!("control thread: SCHED_FIFO {priority}"));
                Duration::ZERO
            }
            Err(e) => {
                tracing::warn!("{e}; flying with normal scheduling");
                events.event(&e);
                Duration::from_micros(self.spin_us as u64)
            }
        }
    }
}

/// The control thread: the pilot at the control rate until the flight ends; its metrics
/// leave the thread through `metrics` (the one place they do).
fn spawn_control(
    pilot: Pilot,
    loop_io: control_loop::LoopIo,
    how: ControlThread,
    events: crate::flightlog::LogSender,
    metrics: Arc<std::sync::Mutex<Option<metrics::FlightMetrics>>>,
) -> crate::Result<std::thread::JoinHandle<(Ending, control_loop::LoopStats)>> {
    let thread = std::thread::Builder::new()
        .name("fly-control".into())
        .spawn(move || {
            let spin = how.prepare(&events);
            drop(events);
            let period = Duration::from_secs_f64(how.period);
            let ticker = Ticker::new(how.epoch, period, spin, how.trigger);
            let (ending, stats, pilot) = control_loop::run(pilot, loop_io, ticker, how.epoch);
            if let Ok(mut m) = metrics.lock() {
                *m = pilot.metrics.clone();
            }
            (ending, stats)
        })?;
    Ok(thread)
}

/// The operator socket's server (`[operator] enabled`), on the socket bound at the start.
fn spawn_operator(
    bound: crate::operator::server::Bound,
    l: &Loaded,
    commands: CommandSender,
    status: latest::Reader<Status>,
    log: &FlightLog,
) -> crate::Result<crate::operator::server::Server> {
    let op = &l.program.operator;
    let t = &l.tasks.file.track.curriculum;
    let setup = crate::operator::server::ServerSetup {
        cfg: op.clone(),
        limits: crate::operator::protocol::Limits {
            velocity_max_mps: [t.max_xy_mps, t.max_xy_mps, t.max_z_mps],
            height_range_m: op.height_range_m,
            gates: l.tasks.track.len(),
            max_watch_hz: op.max_watch_hz,
        },
        commands,
        status,
        log: log.events.clone(),
    };
    if bound.replaced_stale {
        log.events.event(&format!(
            "operator socket: replacing the stale operator socket {} (no daemon behind it)",
            op.socket
        ));
    }
    let server = crate::operator::server::spawn(bound, setup)?;
    log.events.event(&format!(
        "operator socket {} (mode {:#o})",
        server.path().display(),
        op.mode
    ));
    tracing::info!("operator socket {}", server.path().display());
    Ok(server)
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

/// `quadpilot fly` with its files read ([`crate::program::fly`]).
pub fn run(args: Args, l: Loaded) -> crate::Result<()> {
    if args.plot && !cfg!(feature = "plot") {
        return Err(crate::not_in_this_build("fly --plot", "plot"));
    }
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
