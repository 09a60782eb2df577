//! PNG plots of flights and training curves: `quadpilot plot`.
//!
//! - [`training`]: return curves per task from training logs (the paper's return figure).
//! - [`flight`]: the paper's flight figures from a flight trace (racing: 3-D path with the
//!   gates; stabilize: speed over time; track: commanded vs flown velocity).
//! - [`panels`]: a grid of line panels from plain numbers (eval's robustness figure).
//!
//! Text: plotters is built with `ab_glyph` (no system font lookup), so the one font is loaded
//! at run time from [`FONT_PATH`] and registered as `sans-serif`. Without it the plots are
//! still drawn, without any text; plotting never fails for want of a font.

pub mod flight;
pub mod flightlog;
pub mod panels;
pub mod training;

use crate::tasks::Track;
use crate::trace::FlightTrace;
use anyhow::Context;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

/// The font plots use for their text.
pub const FONT_PATH: &str = "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf";
/// The family name the font is registered under.
pub const FONT: &str = "sans-serif";

/// How plots are drawn.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PlotStyle {
    /// Draw captions, axis labels and legends (only when the font loaded).
    pub text: bool,
}

impl PlotStyle {
    /// Load and register the font once; text when it loaded.
    pub fn detect() -> Self {
        static LOADED: OnceLock<bool> = OnceLock::new();
        let text = *LOADED.get_or_init(|| match std::fs::read(FONT_PATH) {
            Ok(bytes) => {
                // plotters keeps a 'static reference; the font lives as long as the process.
                let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
                let ok =
                    plotters::style::register_font(FONT, plotters::style::FontStyle::Normal, bytes)
                        .is_ok();
                if !ok {
                    tracing::warn!("{FONT_PATH} is not a usable font; plots have no text");
                }
                ok
            }
            Err(e) => {
                tracing::warn!("cannot read {FONT_PATH} ({e}); plots have no text");
                false
            }
        });
        Self { text }
    }

    /// No text at all.
    pub fn no_text() -> Self {
        Self { text: false }
    }
}

/// Turn a plotters error into ours.
pub(crate) fn drawing<E: std::fmt::Display>(e: E) -> anyhow::Error {
    anyhow::anyhow!("drawing the plot: {e}")
}

/// Command-line arguments of `quadpilot plot`.
#[derive(Debug, clap::Args)]
pub struct Args {
    #[command(subcommand)]
    pub what: What,
}

#[derive(Debug, clap::Subcommand)]
pub enum What {
    /// Draw a flight trace (a CSV from `quadpilot eval --csv`) or a `quadpilot fly` flight log
    /// to PNG.
    Flight(FlightArgs),
    /// Draw the return curves of training runs (their train.jsonl) to PNG, one panel per task.
    Training(training::TrainingArgs),
}

#[derive(Debug, clap::Args)]
pub struct FlightArgs {
    /// The flight trace CSV.
    pub csv: PathBuf,
    /// Output PNG (default: the CSV's path with .png).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Racing: the track to draw (default: the one the trace names).
    #[arg(long, value_name = "FILE")]
    pub track: Option<PathBuf>,
    /// tasks.toml for the gate sizes (default: the config directory's).
    #[arg(long, value_name = "FILE")]
    pub tasks: Option<PathBuf>,
}

fn flight(args: FlightArgs) -> crate::Result<()> {
    // A `quadpilot fly` flight log rather than an eval trace.
    if flightlog::is_flight_log(&args.csv) {
        let out = args.out.unwrap_or_else(|| args.csv.with_extension("png"));
        flightlog::plot_file(&args.csv, &out)?;
        println!("{}", out.display());
        return Ok(());
    }
    let trace = FlightTrace::read_csv(&args.csv)?;
    let track = if trace.task == "racing" {
        let path = args.track.clone().or_else(|| trace.track.clone()).context(
            "a racing trace needs its track: the trace names none, so pass --track FILE",
        )?;
        let tasks_path = args
            .tasks
            .clone()
            .unwrap_or_else(|| crate::config::default_config_dir().join("tasks.toml"));
        let tasks: crate::tasks::TasksFile = crate::config::load(&tasks_path)?;
        Some(Track::load(
            &path,
            tasks.racing.gate_opening_m,
            tasks.racing.gate_outer_m,
        )?)
    } else {
        None
    };
    let out = args
        .out
        .clone()
        .unwrap_or_else(|| args.csv.with_extension("png"));
    flight::plot_trace(&trace, track.as_ref(), &out, &PlotStyle::detect())?;
    println!("{}", out.display());
    Ok(())
}

pub fn run(args: Args) -> crate::Result<()> {
    match args.what {
        What::Flight(a) => flight(a),
        What::Training(a) => training::run(a),
    }
}

/// `path`'s parent exists (plotters does not create directories).
pub(crate) fn ensure_parent(path: &Path) -> crate::Result<()> {
    if let Some(d) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(d).with_context(|| format!("creating {}", d.display()))?;
    }
    Ok(())
}
