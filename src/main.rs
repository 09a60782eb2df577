//! The `quadpilot` command line: parse, set up logging, dispatch. Nothing else lives here.

use clap::{Parser, Subcommand};
#[cfg(feature = "plot")]
use quadpilot::plot;
#[cfg(feature = "train")]
use quadpilot::train;
use quadpilot::{eval, fly, operator, scenario, sim, sitl};

/// Fly quadrotors with one learned multi-task controller: train it, evaluate it, emulate the
/// flight controller, and fly it on real hardware over MAVLink.
#[derive(Debug, Parser)]
#[command(name = "quadpilot", version, about)]
struct Cli {
    /// Log filter (tracing's EnvFilter syntax), e.g. `info` or `quadpilot=debug`.
    #[arg(long, global = true, default_value = "info", env = "QUADPILOT_LOG")]
    log: String,
    /// Log lines as text (colour only on a terminal, never with NO_COLOR set) or as JSON
    /// objects, one a line (for journald and log shippers).
    #[arg(
        long,
        global = true,
        value_enum,
        default_value = "text",
        env = "QUADPILOT_LOG_FORMAT"
    )]
    log_format: LogFormat,
    /// The config directory (quadpilot.toml, quadrotor.toml, tasks.toml, classical.toml,
    /// train.toml). Without it: QUADPILOT_CONFIG_DIR, then ./config, then /etc/quadpilot.
    #[arg(long, global = true, value_name = "DIR")]
    config_dir: Option<std::path::PathBuf>,
    /// Say which config directory and files would be read (and whether each exists), then exit.
    #[arg(long)]
    print_config_paths: bool,
    #[command(subcommand)]
    command: Option<Command>,
}

#[derive(Debug, Clone, Copy, clap::ValueEnum)]
enum LogFormat {
    Text,
    Json,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Offboard controller daemon: state in, policy, SET_ATTITUDE_TARGET out.
    Fly(fly::Args),
    /// Emulated flight controller (PX4 or ArduPilot) over MAVLink, flying the shared physics.
    Sitl(SitlCli),
    /// Train a multi-task policy with PPO.
    #[cfg(feature = "train")]
    Train(train::Args),
    /// Write a training checkpoint's actor as a policy file (ONNX).
    #[cfg(feature = "train")]
    Export(train::ExportArgs),
    /// Not in this build (no `train` feature).
    #[cfg(not(feature = "train"))]
    #[command(hide = true)]
    Train(Absent),
    /// Not in this build (no `train` feature).
    #[cfg(not(feature = "train"))]
    #[command(hide = true)]
    Export(Absent),
    /// Evaluate a policy or the classical controller with the paper's metrics.
    Eval(eval::Args),
    /// Operator client of a running daemon: task switch, references, kill, status.
    Ctl(operator::Args),
    /// Draw flight logs and training curves to PNG.
    #[cfg(feature = "plot")]
    Plot(plot::Args),
    /// Not in this build (no `plot` feature).
    #[cfg(not(feature = "plot"))]
    #[command(hide = true)]
    Plot(Absent),
    /// A short open-loop simulated flight printed as a table.
    Sim(sim::Args),
    /// Train and evaluate a grid of architectures x seeds x budgets (resumable, or as a Slurm
    /// array job) and write its comparison table and figure into the results file.
    Sweep(quadpilot::sweep::Args),
}

/// `quadpilot sitl`: the emulator's flags, or `run` and scenarios.
#[derive(Debug, clap::Args)]
#[command(args_conflicts_with_subcommands = true)]
struct SitlCli {
    #[command(subcommand)]
    command: Option<SitlCommand>,
    #[command(flatten)]
    emulator: sitl::Args,
}

/// What `quadpilot sitl` does besides emulating.
#[derive(Debug, Subcommand)]
enum SitlCommand {
    /// Fly regression scenarios (sitl/scenarios/*.toml) with the daemon and the emulator as
    /// real processes, and print a verdict per threshold.
    Run(scenario::RunArgs),
}

/// The arguments of a subcommand this build leaves out: taken as they come, so the user hears
/// that the subcommand is missing rather than that an option is unknown.
#[allow(dead_code)]
#[derive(Debug, clap::Args)]
struct Absent {
    #[arg(trailing_var_arg = true, allow_hyphen_values = true)]
    args: Vec<String>,
}

fn main() {
    let cli = Cli::parse();
    let filter = tracing_subscriber::EnvFilter::try_new(&cli.log).unwrap_or_else(|e| {
        eprintln!("error: --log {:?}: {e}", cli.log);
        std::process::exit(2);
    });
    // ANSI colour codes only for a person at a terminal (journald would store them).
    let ansi = std::io::IsTerminal::is_terminal(&std::io::stderr())
        && std::env::var_os("NO_COLOR").is_none();
    let logs = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_ansi(ansi);
    match cli.log_format {
        LogFormat::Text => logs.init(),
        LogFormat::Json => logs.json().init(),
    }
    if let Some(d) = cli.config_dir {
        quadpilot::config::set_config_dir(d);
    }
    if cli.print_config_paths {
        print!("{}", quadpilot::program::config_paths_report());
        return;
    }
    let Some(command) = cli.command else {
        eprintln!("error: a subcommand is required\n");
        let _ = <Cli as clap::CommandFactory>::command().print_help();
        std::process::exit(2);
    };
    let result = match command {
        Command::Fly(a) => quadpilot::program::fly(a),
        Command::Sitl(SitlCli {
            command: Some(SitlCommand::Run(a)),
            ..
        }) => scenario::run_cli(a),
        Command::Sitl(a) => quadpilot::program::sitl(a.emulator),
        #[cfg(feature = "train")]
        Command::Train(a) => train::run(a),
        #[cfg(feature = "train")]
        Command::Export(a) => train::export_checkpoint(a),
        #[cfg(not(feature = "train"))]
        Command::Train(_) => Err(quadpilot::not_in_this_build("quadpilot train", "train")),
        #[cfg(not(feature = "train"))]
        Command::Export(_) => Err(quadpilot::not_in_this_build("quadpilot export", "train")),
        Command::Eval(a) => quadpilot::program::eval(a),
        Command::Ctl(a) => quadpilot::program::ctl(a),
        #[cfg(feature = "plot")]
        Command::Plot(a) => plot::run(a),
        #[cfg(not(feature = "plot"))]
        Command::Plot(_) => Err(quadpilot::not_in_this_build("quadpilot plot", "plot")),
        Command::Sim(a) => sim::run(a),
        Command::Sweep(a) => quadpilot::sweep::run(a),
    };
    if let Err(e) = result {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}
