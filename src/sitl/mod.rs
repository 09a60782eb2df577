//! `quadpilot sitl`: an emulated flight controller on MAVLink, so every flight path can be
//! tested without a drone. It acts as PX4 (or, with `--profile ardupilot`, ArduCopter) does for
//! the offboard subset, flying the shared `physics::Quadrotor` of `config/quadrotor.toml`. The
//! PX4 profile answers an onboard controller as real PX4 does on its onboard link (UDP 14540),
//! checked against a recording of real PX4 SIH (`../shared/data/px4_sih_offboard_link.jsonl.gz`,
//! `tests/sitl_px4_recording.rs`): the same stream set and default rates, SET_MESSAGE_INTERVAL
//! and REQUEST_MESSAGE, TIMESYNC, the parameter protocol, OFFBOARD on the first setpoint.
//! The ArduPilot profile answers as ArduCopter (master of 2025-09) does on a serial port, as
//! checked on its own SITL: nothing but HEARTBEAT (and a TIMESYNC every 10 s) until asked;
//! SET_MESSAGE_INTERVAL per message and REQUEST_DATA_STREAM per stream group; no ODOMETRY
//! ("No ap_message for mavlink id (331)", DENIED); the EKF's boot, arming refused with
//! "Arm: AHRS: EKF3 still initialising" before `[sitl.ardupilot] arming_ready_s` and no
//! LOCAL_POSITION_NED before `ekf_position_s`; GUIDED / GUIDED_NOGPS with GUID_OPTIONS and
//! GUID_TIMEOUT; DISARM_DELAY's auto-disarm of a vehicle left on the ground; LAND disarming on
//! touchdown. `message_interval = false` answers as firmware before 4.0 (UNSUPPORTED).
//!
//! - [`autopilot`]: the flight controller's state machine (arming, modes, offboard proof of
//!   life and loss, land detector, auto-disarm, ACKs and STATUSTEXTs, parameters).
//! - [`params`]: the parameters it answers for, as PX4 and as ArduPilot name and encode them.
//! - [`streams`]: which messages it streams, at what interval, and what clients change.
//! - [`messages`]: the messages only the emulator builds (TIMESYNC, AUTOPILOT_VERSION, ...).
//! - [`fc_control`]: the autopilot's own hold / land / attitude loops.
//! - [`vehicle`]: physics plus ground contact, crash detection and airframe faults.
//! - [`core`]: one deterministic step: setpoints in, physics, telemetry and truth log out.
//! - [`server`]: sockets and the clock.
//! (`quadpilot sitl run`, the regression flights of `sitl/scenarios/`, is [`crate::scenario`].)
//!
//! Clock. `lockstep`: simulated time advances exactly one control period (`action.
//! control_rate_hz` of `quadrotor.toml`, 20 ms) per SET_ATTITUDE_TARGET received — a lost one
//! (fault injection) still ticks — and each step answers at once with a burst: what the
//! autopilot announced, the telemetry due at the new simulated time, then SYSTEM_TIME as the
//! step's end marker (never lost or delayed, whatever SYSTEM_TIME's interval). Rates are in
//! simulated time and a stream goes out at most once per step, so any rate at or above the
//! control rate (50 Hz: ATTITUDE's 100 Hz, or a client's request for 50 Hz or more) means every
//! step. ODOMETRY, the state a lockstep client acts on, is in every burst whatever its
//! configured rate until a client sets its interval with SET_MESSAGE_INTERVAL; from then on it
//! follows the interval asked for (so a daemon that requests its state streams at the control
//! rate or faster gets them every step, and one that never asks still gets a state per step).
//! Commands are answered on arrival without advancing time. Before the first setpoint time
//! stands still while HEARTBEAT, SYS_STATUS and EXTENDED_SYS_STATE flow on the wall clock, so a
//! client can connect, arm and switch modes. When setpoints stop for
//! `lockstep_idle_timeout_s` of wall time, simulated time runs on at real-time pace (offboard
//! loss, failsafe landing and disarm happen as they would), until setpoints resume. A client
//! that answers every burst with one setpoint gets a deterministic flight: same seed and same
//! inputs, byte-identical truth log. `realtime`: simulated time follows the wall clock in steps
//! of a quarter control period (5 ms, [`streams::realtime_step`]), so streams keep PX4's rates
//! up to 200 Hz; the latest setpoint is held.

pub mod autopilot;
pub mod core;
pub mod fc_control;
pub mod messages;
pub mod params;
pub mod rate_pid;
pub mod server;
mod settings;
pub mod signing;
pub mod streams;
pub mod vehicle;

pub use settings::{
    ArduPilotParams, ClockMode, FaultConfig, GroundConfig, LossAction, Px4Params, RatesConfig,
    SitlConfig, SitlRateLoop, ViconOutputConfig,
};

use crate::config::{Checker, Validate};
use crate::link::mavlink::modes::AutopilotKind;
use crate::physics::QuadrotorFile;
use anyhow::Context;
use std::io::Write;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};

/// Command-line arguments of `quadpilot sitl` (the emulator; `sitl run` is
/// [`crate::scenario`]'s).
#[derive(Debug, Clone, clap::Args)]
pub struct Args {
    /// Program file ([sitl] section; default: quadpilot.toml of the config directory).
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// Vehicle file, the emulated vehicle before faults (default: quadrotor.toml of the
    /// config directory).
    #[arg(long, value_name = "FILE")]
    pub vehicle: Option<PathBuf>,
    /// Flight stack to emulate: px4 or ardupilot.
    #[arg(long, value_parser = parse_profile)]
    pub profile: Option<AutopilotKind>,
    /// Simulated time advances one control period per setpoint received.
    #[arg(long, conflicts_with = "realtime")]
    pub lockstep: bool,
    /// Simulated time follows the wall clock.
    #[arg(long)]
    pub realtime: bool,
    /// UDP address to listen on (overrides sitl.bind); port 0 picks a free one.
    #[arg(long)]
    pub bind: Option<String>,
    /// Send telemetry to this address from the start (repeatable; replaces sitl.peers).
    #[arg(long = "peer")]
    pub peers: Vec<String>,
    /// Send only to addresses that contact the emulator (ignore sitl.peers).
    #[arg(long, conflicts_with = "peers")]
    pub no_peers: bool,
    /// Seed of every random draw (overrides sitl.seed).
    #[arg(long)]
    pub seed: Option<u64>,
    /// Write the true state at every step to this CSV file (overrides sitl.log_path).
    #[arg(long, value_name = "PATH")]
    pub truth_log: Option<PathBuf>,
    /// Vicon Object Stream target IP:PORT, or `off`.
    #[arg(long)]
    pub vicon: Option<String>,
    /// Offboard-loss failsafe: land or hold (overrides sitl.px4.offboard_loss_action).
    #[arg(long, value_parser = parse_loss_action)]
    pub offboard_loss: Option<LossAction>,
    /// The emulated vehicle's rate loop: vehicle (config/quadrotor.toml's PI) or px4 (PX4's
    /// PID with [sitl.px4.rate_pid]; overrides sitl.rate_loop).
    #[arg(long, value_enum)]
    pub rate_loop: Option<SitlRateLoop>,
    /// Fault injection, KEY=VALUE of [sitl.faults] (repeatable), e.g. loss_uplink=0.1,
    /// motor_failure=2, mass_scale=1.2, wind_n=[1.0,0.0,0.0].
    #[arg(long = "fault", value_name = "KEY=VALUE")]
    pub faults: Vec<String>,
    /// Set an autopilot parameter at start, NAME=VALUE in the emulated stack's own name
    /// (repeatable), e.g. COM_RC_IN_MODE=4 or, with --profile ardupilot, GUID_OPTIONS=0; as a
    /// PARAM_SET would, but a value the emulator cannot take is an error here.
    #[arg(long = "param", value_name = "NAME=VALUE")]
    pub params: Vec<String>,
    /// Stop after this many simulated seconds (the truth log is flushed).
    #[arg(long)]
    pub duration_s: Option<f64>,
    /// MAVLink 2 signing key file, as if set up on the vehicle (overrides sitl.signing_key).
    #[arg(long, value_name = "PATH")]
    pub signing_key: Option<PathBuf>,
    /// The signing clock starts this many seconds behind the wall clock, as a PX4 rebooted
    /// with a stored key signs (default 0: the wall clock).
    #[arg(long, value_name = "S", default_value_t = 0.0)]
    pub signing_clock_behind_s: f64,
}

fn parse_profile(s: &str) -> Result<AutopilotKind, String> {
    s.parse()
}

fn parse_loss_action(s: &str) -> Result<LossAction, String> {
    match s {
        "land" => Ok(LossAction::Land),
        "hold" => Ok(LossAction::Hold),
        _ => Err(format!("{s:?}: allowed land, hold")),
    }
}

/// The [sitl] configuration (`program`: the program file's, paths resolved against its folder
/// by [`crate::program::sitl`]) after the command line's overrides (paths relative to the
/// working directory), validated; and the vehicle file.
pub fn resolve_config(
    args: &Args,
    program: SitlConfig,
) -> crate::Result<(SitlConfig, QuadrotorFile)> {
    let vehicle_path = args
        .vehicle
        .clone()
        .unwrap_or_else(|| crate::config::default_config_dir().join("quadrotor.toml"));
    let vehicle = QuadrotorFile::load(&vehicle_path)?;
    let mut cfg = program;
    if let Some(p) = args.profile {
        cfg.profile = p;
    }
    if args.lockstep {
        cfg.clock = ClockMode::Lockstep;
    }
    if args.realtime {
        cfg.clock = ClockMode::Realtime;
    }
    if let Some(b) = &args.bind {
        cfg.bind = b.clone();
    }
    if !args.peers.is_empty() {
        cfg.peers = args.peers.clone();
    }
    if args.no_peers {
        cfg.peers.clear();
    }
    if let Some(s) = args.seed {
        cfg.seed = s;
    }
    if let Some(l) = &args.truth_log {
        cfg.log_path = Some(l.clone());
    }
    match args.vicon.as_deref() {
        Some("off") => cfg.vicon.rate_hz = 0.0,
        Some(t) => cfg.vicon.target = t.to_string(),
        None => {}
    }
    if let Some(r) = args.rate_loop {
        cfg.rate_loop = r;
    }
    if let Some(a) = args.offboard_loss {
        cfg.px4.offboard_loss_action = a;
    }
    if let Some(k) = &args.signing_key {
        cfg.signing_key = k.to_string_lossy().into_owned();
    }
    for f in &args.faults {
        cfg.apply_fault_override(f).map_err(anyhow::Error::msg)?;
    }
    for spec in &args.params {
        let o = params::parse_override(spec).map_err(anyhow::Error::msg)?;
        cfg.param_overrides.push(o);
    }
    if let Some(d) = args.duration_s {
        if !(d > 0.0 && d.is_finite()) {
            anyhow::bail!("--duration-s {d}: allowed a positive number of seconds");
        }
    }
    let mut c = Checker::new();
    cfg.validate(&mut c, "sitl");
    c.into_result(Path::new("quadpilot sitl (config and command line)"))?;
    if !cfg.param_overrides.is_empty() {
        // Checked on copies: the emulator applies them itself when it starts.
        let (mut px4, mut ap) = (cfg.px4.clone(), cfg.ardupilot.clone());
        autopilot::check_param_overrides(cfg.profile, 0.0, &mut px4, &mut ap, &cfg.param_overrides)
            .map_err(anyhow::Error::msg)?;
    }
    Ok((cfg, vehicle))
}

fn describe_faults(f: &FaultConfig) -> String {
    let mut parts = Vec::new();
    if f.loss_uplink > 0.0 || f.loss_downlink > 0.0 {
        parts.push(format!(
            "loss up {} down {}",
            f.loss_uplink, f.loss_downlink
        ));
    }
    if f.delay_uplink_s > 0.0 || f.delay_downlink_s > 0.0 {
        parts.push(format!(
            "delay up {} s down {} s",
            f.delay_uplink_s, f.delay_downlink_s
        ));
    }
    if f.sensor_noise {
        parts.push("sensor noise".into());
    }
    if f.mass_scale != 1.0 || f.thrust_scale != 1.0 || f.inertia_scale != 1.0 {
        parts.push(format!(
            "mass x{} thrust x{} inertia x{}",
            f.mass_scale, f.thrust_scale, f.inertia_scale
        ));
    }
    if f.motor_failure > 0 {
        parts.push(format!(
            "motor {} x{} from {} s",
            f.motor_failure, f.motor_failure_scale, f.motor_failure_at_s
        ));
    }
    if f.wind_n.iter().any(|x| *x != 0.0) || f.gust_n > 0.0 {
        parts.push(format!("wind {:?} N, gusts {} N", f.wind_n, f.gust_n));
    }
    if parts.is_empty() {
        "none".into()
    } else {
        parts.join(", ")
    }
}

/// `quadpilot sitl`: the emulator with the program file's `[sitl]` section (`program`).
pub fn run(args: Args, program: SitlConfig) -> crate::Result<()> {
    let (cfg, vehicle_file) = resolve_config(&args, program)?;
    let (bind, peers, vicon_target) = addresses(&cfg)?;
    let signing = emulator_signing(&cfg, &args)?;
    let core = emulator_core(&cfg, &vehicle_file)?;
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()?;
    rt.block_on(async move {
        let server =
            server::Server::bind(core, bind, peers, vicon_target, args.duration_s, signing).await?;
        print_banner(&server, &cfg, vicon_target)?;
        let core = server.run().await?;
        tracing::info!(
            t = core.t,
            steps = core.steps,
            frames_in = core.stats.frames_in,
            bad_frames = core.stats.bad_frames,
            dropped_up = core.stats.dropped_uplink,
            dropped_down = core.stats.dropped_downlink,
            "sitl stopped"
        );
        Ok::<(), anyhow::Error>(())
    })
}

/// The emulator's MAVLink address, its configured peers and the Vicon stream's target (none
/// when the stream is off).
fn addresses(cfg: &SitlConfig) -> crate::Result<(SocketAddr, Vec<SocketAddr>, Option<SocketAddr>)> {
    let bind: SocketAddr = cfg.bind.parse().context("sitl.bind")?;
    let peers: Vec<SocketAddr> = cfg
        .peers
        .iter()
        .map(|p| p.parse())
        .collect::<Result<_, _>>()
        .context("sitl.peers")?;
    let vicon_target: Option<SocketAddr> = if cfg.vicon.rate_hz > 0.0 {
        Some(cfg.vicon.target.parse().context("sitl.vicon.target")?)
    } else {
        None
    };
    Ok((bind, peers, vicon_target))
}

/// MAVLink 2 signing as the configured stack does it, with `sitl.signing_key` if set.
fn emulator_signing(cfg: &SitlConfig, args: &Args) -> crate::Result<signing::EmulatorSigning> {
    let key = if cfg.signing_key.is_empty() {
        None
    } else {
        Some(
            crate::link::signing::LinkKey::load(Path::new(&cfg.signing_key))
                .map_err(|e| anyhow::anyhow!("sitl.signing_key: {e}"))?,
        )
    };
    if !(0.0..=1e9).contains(&args.signing_clock_behind_s) {
        anyhow::bail!(
            "--signing-clock-behind-s {}: allowed 0 ..= 1e9 seconds",
            args.signing_clock_behind_s
        );
    }
    Ok(signing::EmulatorSigning::new(cfg.profile, key)
        .with_clock_behind(args.signing_clock_behind_s))
}

/// The emulated vehicle and autopilot, writing the truth log where one is asked for.
fn emulator_core(cfg: &SitlConfig, vehicle_file: &QuadrotorFile) -> crate::Result<core::SitlCore> {
    let mut core = core::SitlCore::new(cfg.clone(), vehicle_file);
    if let Some(path) = &cfg.log_path {
        let f = std::fs::File::create(path)
            .with_context(|| format!("creating truth log {}", path.display()))?;
        core.set_log(Box::new(std::io::BufWriter::new(f)))?;
    }
    Ok(core)
}

/// What the emulator is, on standard output: profile and clock, addresses, the vehicle, its
/// faults, parameters set and signing.
fn print_banner(
    server: &server::Server,
    cfg: &SitlConfig,
    vicon_target: Option<SocketAddr>,
) -> crate::Result<()> {
    let addr = server.local_addr()?;
    let mut o = std::io::stdout().lock();
    let c = &server.core;
    writeln!(
        o,
        "quadpilot sitl: profile {}, clock {}, control period {:.3} s, step {:.3} s, seed {}",
        cfg.profile.name(),
        cfg.clock.name(),
        c.control_dt,
        c.dt,
        cfg.seed
    )?;
    let peers: Vec<String> = server.peers().iter().map(|p| p.to_string()).collect();
    writeln!(
        o,
        "mavlink udp {addr} -> {} (and every address that sends to it)",
        if peers.is_empty() {
            "-".to_string()
        } else {
            peers.join(" ")
        }
    )?;
    match vicon_target {
        Some(t) => writeln!(
            o,
            "vicon udp -> {t} (object {:?}, {} Hz, world {})",
            cfg.vicon.object,
            cfg.vicon.rate_hz,
            cfg.vicon.world.name()
        )?,
        None => writeln!(o, "vicon off")?,
    }
    writeln!(
        o,
        "emulated vehicle: mass {:.3} kg, max thrust {:.2} N, faults: {}",
        c.vehicle.params().mass,
        c.vehicle.thrust_max(),
        describe_faults(&cfg.faults)
    )?;
    if cfg.profile == AutopilotKind::Ardupilot && !cfg.ardupilot.thrust_is_thrust() {
        writeln!(
            o,
            "GUID_OPTIONS bit 3 unset: thrust is a climb rate, 0.5 holds altitude"
        )?;
    }
    match cfg.rate_loop {
        settings::SitlRateLoop::Vehicle => writeln!(o, "rate loop: the vehicle's PI")?,
        settings::SitlRateLoop::Px4 => {
            let g = &cfg.px4.rate_pid;
            writeln!(
                o,
                "rate loop: PX4 PID, MC_ROLLRATE_P {} I {} D {} K {}, MC_YAWRATE_P {} I {}, \
                 IMU_GYRO_CUTOFF {} Hz, IMU_GYRO_RATEMAX {} Hz",
                g.mc_rollrate_p,
                g.mc_rollrate_i,
                g.mc_rollrate_d,
                g.mc_rollrate_k,
                g.mc_yawrate_p,
                g.mc_yawrate_i,
                g.imu_gyro_cutoff,
                g.imu_gyro_ratemax
            )?
        }
    }
    writeln!(o, "hover throttle {:.3}", c.hover_throttle)?;
    if !cfg.param_overrides.is_empty() {
        let set: Vec<String> = cfg
            .param_overrides
            .iter()
            .map(|(n, x)| format!("{n}={x}"))
            .collect();
        writeln!(o, "parameters set: {}", set.join(" "))?;
    }
    match server.signing_key_id() {
        Some(id) => writeln!(o, "mavlink signing on (key {id}): unsigned frames refused")?,
        None => writeln!(o, "mavlink signing off (a SETUP_SIGNING can set a key)")?,
    }
    o.flush()?;
    Ok(())
}
