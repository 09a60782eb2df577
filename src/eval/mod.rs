//! Evaluation with the paper's metrics (docs/DESIGN.md §9): `quadpilot eval`.
//!
//! - [`protocol`]: the episodes and the metrics (one code path with training: `TaskEnv`).
//! - [`report`]: the table and the JSON lines.
//! - [`robustness`]: `--robustness`, the same protocol over a vehicle that differs from its
//!   config one factor at a time.
//!
//! A recorded episode is a [`crate::trace::FlightTrace`] (re-exported here).

pub mod protocol;
pub mod report;
pub mod robustness;

pub use crate::trace::FlightTrace;
pub use protocol::{
    evaluate_hover, evaluate_land, evaluate_learned, EvalSetup, EvalTask, TaskMetrics,
};

use crate::control::{ClassicalConfig, ClassicalController, Controller};
use crate::physics::QuadrotorFile;
use crate::policy::{Expectations, OnnxPolicy, PolicyController};
use crate::tasks::TasksConfig;
use anyhow::{bail, Context};
use std::path::{Path, PathBuf};
use std::sync::Arc;

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum ControllerChoice {
    /// The built-in classical controller (the daemon's failsafe).
    Classical,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Format {
    Table,
    /// One JSON object per task per line.
    Json,
}

/// Command-line arguments of `quadpilot eval`.
#[derive(Debug, clap::Args)]
#[command(group(clap::ArgGroup::new("who").required(true).args(["controller", "policy"])))]
pub struct Args {
    /// Evaluate the built-in classical controller.
    #[arg(long, value_enum)]
    pub controller: Option<ControllerChoice>,
    /// Evaluate a policy file (ONNX).
    #[arg(long)]
    pub policy: Option<PathBuf>,
    /// Tasks to evaluate, comma separated. Default: racing, stabilize, track, plus hover and land
    /// for the classical controller.
    #[arg(long, value_enum, value_delimiter = ',')]
    pub task: Vec<EvalTask>,
    /// Episodes per task (the paper: 64 racing starts).
    #[arg(long, default_value_t = 64)]
    pub episodes: usize,
    /// Seed of the start states (the same seed gives every controller the same starts).
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    #[arg(long, value_enum, default_value = "table")]
    pub format: Format,
    /// Write one episode of each task (`--trace-episode`, default the first) as CSV to
    /// DIR/<task>.csv.
    #[arg(long, value_name = "DIR")]
    pub csv: Option<PathBuf>,
    /// Plot one episode of each task (`--trace-episode`) to DIR/<task>.png.
    #[arg(long, value_name = "DIR")]
    pub plot: Option<PathBuf>,
    /// The episode that --csv and --plot record, 0-based (0 ..< --episodes): with the same
    /// seed, episode N starts the same for every controller.
    #[arg(long, value_name = "N", default_value_t = 0)]
    pub trace_episode: usize,
    /// Directory holding quadrotor.toml, tasks.toml and classical.toml.
    /// (Default: the config directory, see the global `--config-dir`.)
    #[arg(long, value_name = "DIR")]
    pub config: Option<PathBuf>,
    /// Race this track file instead of the one tasks.toml names.
    #[arg(long, value_name = "FILE")]
    pub track: Option<PathBuf>,
    /// Deliver every setpoint this many control steps late (0 ..= 8; 1 step = 1 / control
    /// rate), the loop's round trip over a slow link. Default 0: the paper's protocol.
    #[arg(long, value_name = "STEPS", default_value_t = 0)]
    pub link_delay_steps: u32,
    /// Lose each setpoint with this probability (0 ..= 0.9); the vehicle keeps the last one
    /// it received. Default 0.
    #[arg(long, value_name = "P", default_value_t = 0.0)]
    pub link_loss: f64,
    /// Sweep the vehicle one factor at a time (mass, hover throttle, rate-loop bandwidth, PX4's
    /// PID rate loop, motor time constant, latency, drag; docs/DESIGN.md §15) and print each
    /// point's racing, stabilize and track metrics; a policy is swept together with the
    /// classical controller. With --plot DIR the figure goes to DIR/robustness.png.
    #[arg(long)]
    pub robustness: bool,
    /// With --robustness: fly each point as `quadpilot fly` does, through the daemon's thrust
    /// curve (`[link.thrust_curve]`) re-calibrated by its in-flight hover-throttle estimate
    /// (`[fly.hover_estimate]`) during a 10 s hover on the varied vehicle before the episodes.
    /// Reads quadpilot.toml from the --config directory (default: the config directory).
    #[arg(long, requires = "robustness")]
    pub hover_estimate: bool,
    /// Worker threads of --robustness (0 = all cores).
    #[arg(long, default_value_t = 0)]
    pub threads: usize,
}

/// THE place where `--policy FILE` becomes a controller: the production loader checks the
/// file's metadata against this build's layouts and `vehicle` before anything runs.
pub fn load_policy_controller(
    path: &Path,
    vehicle: &QuadrotorFile,
) -> crate::Result<Box<dyn Controller>> {
    let policy = OnnxPolicy::load(path, &Expectations::for_vehicle(vehicle))?;
    Ok(Box::new(PolicyController::new(policy)))
}

/// Load the configs eval needs from `dir` (default: the config directory).
pub fn load_setup(
    dir: Option<&Path>,
    track: Option<&Path>,
) -> crate::Result<(EvalSetup, ClassicalConfig)> {
    let dir = dir
        .map(Path::to_path_buf)
        .unwrap_or_else(crate::config::default_config_dir);
    let vehicle = QuadrotorFile::load(&dir.join("quadrotor.toml"))?;
    let tasks_path = dir.join("tasks.toml");
    let tasks = match track {
        None => TasksConfig::load(&tasks_path)?,
        Some(t) => {
            let file = crate::config::load(&tasks_path)?;
            TasksConfig::with_track(file, t)?
        }
    };
    let classical = ClassicalConfig::load(&dir.join("classical.toml"))?;
    Ok((
        EvalSetup {
            vehicle,
            tasks: Arc::new(tasks),
            link: EvalSetup::PERFECT_LINK,
            plant: crate::physics::Variation::NOMINAL,
            thrust: None,
        },
        classical,
    ))
}

/// `[link.thrust_curve]` and `[fly.hover_estimate]` of the program file, for `--hover-estimate`
/// (read by `program::eval`, which owns the file).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DaemonCurve {
    pub curve: crate::link::thrust_curve::ThrustCurveConfig,
    pub estimate: crate::link::hover_throttle::HoverEstimateConfig,
}

pub fn run(args: Args, daemon: Option<DaemonCurve>) -> crate::Result<()> {
    if args.plot.is_some() && !cfg!(feature = "plot") {
        return Err(crate::not_in_this_build("eval --plot", "plot"));
    }
    if args.episodes == 0 || args.episodes > 100_000 {
        bail!("--episodes {}: allowed 1 ..= 100000", args.episodes);
    }
    if args.trace_episode >= args.episodes {
        bail!(
            "--trace-episode {}: allowed 0 ..< --episodes ({})",
            args.trace_episode,
            args.episodes
        );
    }
    let max_delay = crate::tasks::channel::MAX_DELAY_STEPS;
    if args.link_delay_steps > max_delay {
        bail!(
            "--link-delay-steps {}: allowed 0 ..= {max_delay}",
            args.link_delay_steps
        );
    }
    if !(0.0..=0.9).contains(&args.link_loss) {
        bail!("--link-loss {}: allowed 0 ..= 0.9", args.link_loss);
    }
    let (mut setup, classical_cfg) = load_setup(args.config.as_deref(), args.track.as_deref())?;
    if args.robustness {
        return run_robustness(&args, &setup, &classical_cfg, daemon);
    }
    if args.link_delay_steps > 0 || args.link_loss > 0.0 {
        setup.link = EvalSetup::degraded_link(args.link_delay_steps, args.link_loss);
    }
    let mut classical = ClassicalController::new(classical_cfg, &setup.vehicle);
    let mut policy = match &args.policy {
        Some(p) => Some(load_policy_controller(p, &setup.vehicle)?),
        None => None,
    };
    let tasks: Vec<EvalTask> = if !args.task.is_empty() {
        args.task.clone()
    } else if policy.is_some() {
        vec![EvalTask::Racing, EvalTask::Stabilize, EvalTask::Track]
    } else {
        EvalTask::ALL.to_vec()
    };
    if policy.is_some() {
        if let Some(t) = tasks.iter().find(|t| t.learned().is_none()) {
            bail!(
                "--task {}: a scenario of the classical controller; a policy is evaluated on \
                 racing, stabilize and track",
                t.name()
            );
        }
    }
    for dir in [&args.csv, &args.plot].into_iter().flatten() {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    let want_trace = args.csv.is_some() || args.plot.is_some();
    let mut all = Vec::new();
    for task in tasks {
        let track = (task == EvalTask::Racing).then(|| setup.tasks.track_path.clone());
        let mut trace = FlightTrace::new(task.name(), track);
        trace.episode = args.trace_episode;
        let tr = want_trace.then_some(&mut trace);
        let m = match (task.learned(), policy.as_mut()) {
            (Some(kind), Some(p)) => {
                evaluate_learned(&setup, p.as_mut(), kind, args.episodes, args.seed, tr)
            }
            (Some(kind), None) => {
                classical.set_mode(crate::control::ClassicalMode::FollowTask);
                evaluate_learned(&setup, &mut classical, kind, args.episodes, args.seed, tr)
            }
            (None, _) if task == EvalTask::Hover => {
                evaluate_hover(&setup, &mut classical, args.episodes, args.seed, tr)
            }
            (None, _) => evaluate_land(&setup, &mut classical, args.episodes, args.seed, tr),
        };
        if let Some(dir) = &args.csv {
            trace.write_csv(&dir.join(format!("{}.csv", task.name())))?;
        }
        #[cfg(feature = "plot")]
        if let Some(dir) = &args.plot {
            let out = dir.join(format!("{}.png", task.name()));
            let track = (task == EvalTask::Racing).then(|| setup.tasks.track.as_ref());
            crate::plot::flight::plot_trace(
                &trace,
                track,
                &out,
                &crate::plot::PlotStyle::detect(),
            )?;
        }
        if args.format == Format::Json {
            println!("{}", report::to_json(&m));
        }
        all.push(m);
    }
    if args.format == Format::Table {
        print!("{}", report::table(&all));
    }
    Ok(())
}

/// `eval --robustness`: the sweep, its table (or JSON lines), the envelope and the figure.
fn run_robustness(
    args: &Args,
    setup: &EvalSetup,
    classical: &ClassicalConfig,
    daemon: Option<DaemonCurve>,
) -> crate::Result<()> {
    if !args.task.is_empty()
        || args.csv.is_some()
        || args.link_delay_steps > 0
        || args.link_loss > 0.0
    {
        bail!(
            "--robustness sweeps racing, stabilize and track over a perfect link (latency is one \
             of its factors): drop --task, --csv, --link-delay-steps and --link-loss"
        );
    }
    let vehicle = &setup.vehicle;
    let make_classical = || -> crate::Result<Box<dyn Controller>> {
        let mut c = ClassicalController::new(classical.clone(), vehicle);
        c.set_mode(crate::control::ClassicalMode::FollowTask);
        Ok(Box::new(c))
    };
    let make_policy = |path: &Path| {
        let path = path.to_path_buf();
        move || load_policy_controller(&path, vehicle)
    };
    let policy_maker = args.policy.as_deref().map(make_policy);
    let mut makers: Vec<&robustness::ControllerFactory<'_>> = Vec::new();
    if let Some(m) = &policy_maker {
        m()?; // a bad file fails here, once, with the loader's message
        makers.push(m);
    }
    makers.push(&make_classical);
    let threads = if args.threads == 0 {
        std::thread::available_parallelism().map_or(1, |n| n.get())
    } else {
        args.threads
    };
    let points = robustness::sweep_points(setup.vehicle.control_dt());
    let daemon = match (args.hover_estimate, daemon) {
        (false, _) => None,
        (true, Some(d)) => Some(robustness::DaemonThrust {
            curve: d.curve,
            estimate: d.estimate,
            classical: classical.clone(),
        }),
        (true, None) => {
            bail!("--hover-estimate: no [link.thrust_curve] / [fly.hover_estimate] given")
        }
    };
    let rows = robustness::run_sweep(
        setup,
        &makers,
        &points,
        args.episodes,
        args.seed,
        threads,
        daemon.as_ref(),
    )?;
    match args.format {
        Format::Json => {
            for v in robustness::json_lines(&rows) {
                println!("{v}");
            }
        }
        Format::Table => {
            print!("{}", robustness::table(&rows));
            print!(
                "{}",
                robustness::envelope_text(&robustness::envelopes(&rows))
            );
        }
    }
    #[cfg(feature = "plot")]
    if let Some(dir) = &args.plot {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        let out = dir.join("robustness.png");
        crate::plot::panels::plot_panels(
            &robustness::panels(&rows),
            4,
            &out,
            &crate::plot::PlotStyle::detect(),
        )?;
        eprintln!("wrote {}", out.display());
    }
    Ok(())
}
