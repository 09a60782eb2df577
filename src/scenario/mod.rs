//! `quadpilot sitl run`: the SITL regression suite. Each scenario file in `sitl/scenarios/`
//! is one flight as data ([`format`]); the runner ([`runner`]) flies it with the daemon and the
//! emulator as real processes over UDP, in lockstep so a minute of flight takes seconds, through
//! a relay that can cut the link ([`proxy`]), and judges it against its thresholds
//! ([`measure`]). CI runs every file through the same runner (tests/scenarios.rs).

pub mod format;
pub mod measure;
pub mod proxy;
pub mod runner;

pub use format::{load, Scenario, ScenarioFile};
pub use measure::Report;
pub use runner::{run, RunOptions};

use anyhow::Context;
use std::path::PathBuf;

/// Command-line arguments of `quadpilot sitl run`.
#[derive(Debug, Clone, clap::Args)]
pub struct RunArgs {
    /// Scenario files, or folders of them (every *.toml inside), e.g. sitl/scenarios.
    #[arg(required = true, value_name = "SCENARIO")]
    pub files: Vec<PathBuf>,
    /// Output folder: each scenario writes its flight log, plot, truth log, process output,
    /// config and verdict into OUT/NAME/ (default: target/scenarios in a source checkout, else
    /// quadpilot-scenarios in the system's temp folder).
    #[arg(long, value_name = "OUT")]
    pub out: Option<PathBuf>,
    /// Do not draw the flight logs.
    #[arg(long)]
    pub no_plot: bool,
}

/// Where runs go by default.
pub fn default_out() -> PathBuf {
    let target = format::project_root().join("target");
    if target.is_dir() {
        target.join("scenarios")
    } else {
        std::env::temp_dir().join("quadpilot-scenarios")
    }
}

/// The scenario files `paths` name (folders give their *.toml files, sorted).
pub fn expand(paths: &[PathBuf]) -> crate::Result<Vec<PathBuf>> {
    let mut out = Vec::new();
    for p in paths {
        if p.is_dir() {
            let mut v: Vec<PathBuf> = std::fs::read_dir(p)
                .with_context(|| format!("reading {}", p.display()))?
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|f| f.extension().is_some_and(|x| x == "toml"))
                .collect();
            v.sort();
            out.extend(v);
        } else {
            out.push(p.clone());
        }
    }
    Ok(out)
}

/// Load every scenario first (so a typo in the fifth file is reported before anything flies),
/// then fly them one after the other.
pub fn run_cli(args: RunArgs) -> crate::Result<()> {
    let files = expand(&args.files)?;
    if files.is_empty() {
        anyhow::bail!("no scenario files in {:?}", args.files);
    }
    let scenarios = files
        .iter()
        .map(|f| load(f).map_err(anyhow::Error::from))
        .collect::<crate::Result<Vec<_>>>()?;
    let out = args.out.clone().unwrap_or_else(default_out);
    let opts = RunOptions {
        exe: std::env::current_exe().context("locating the quadpilot binary")?,
        out: out.clone(),
        plot: !args.no_plot,
    };
    println!(
        "quadpilot sitl run: {} scenario(s), output in {}",
        scenarios.len(),
        out.display()
    );
    let start = std::time::Instant::now();
    let mut failed = Vec::new();
    for s in &scenarios {
        let r = run(s, &opts).with_context(|| format!("running {}", s.path.display()))?;
        print!("{}", r.describe());
        if !r.passed() {
            failed.push(r.name.clone());
        }
    }
    println!(
        "{} passed, {} failed in {:.1} s",
        scenarios.len() - failed.len(),
        failed.len(),
        start.elapsed().as_secs_f64()
    );
    if failed.is_empty() {
        Ok(())
    } else {
        anyhow::bail!("scenarios failed: {}", failed.join(", "))
    }
}
