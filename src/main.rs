//! The `quadpilot` command line: parse, set up logging, dispatch. Nothing else lives here.

use clap::{Parser, Subcommand};
use quadpilot::{eval, fly, operator, plot, sim, sitl, train};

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
    #[command(subcommand)]
    command: Command,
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
    Sitl(sitl::Args),
    /// Train a multi-task policy with PPO.
    Train(train::Args),
    /// Write a training checkpoint's actor as a policy file (ONNX).
    Export(train::ExportArgs),
    /// Evaluate a policy or the classical controller with the paper's metrics.
    Eval(eval::Args),
    /// Operator client of a running daemon: task switch, references, kill, status.
    Ctl(operator::Args),
    /// Draw flight logs and training curves to PNG.
    Plot(plot::Args),
    /// A short open-loop simulated flight printed as a table.
    Sim(sim::Args),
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
    let result = match cli.command {
        Command::Fly(a) => fly::run(a),
        Command::Sitl(a) => sitl::run(a),
        Command::Train(a) => train::run(a),
        Command::Export(a) => train::export_checkpoint(a),
        Command::Eval(a) => eval::run(a),
        Command::Ctl(a) => operator::run(a),
        Command::Plot(a) => plot::run(a),
        Command::Sim(a) => sim::run(a),
    };
    if let Err(e) = result {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}
