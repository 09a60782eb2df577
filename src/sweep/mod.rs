//! `quadpilot sweep GRID.toml`: a grid of architectures x seeds x sample budgets trained and
//! evaluated as independent `quadpilot train` / `quadpilot eval` processes, at most `--jobs`
//! at a time, resumable, and its comparison table (mean, std, n per cell) and return-curve
//! figure written into the results file by itself (docs/DESIGN.md §16).
//!
//! - [`grid`]: the grid file and the cells it makes.
//! - [`jobs`]: one cell's train-then-eval steps, each skipped when its output is there.
//! - [`results`]: the eval outputs gathered into the table and the figure.
//! - [`slurm`]: the same grid as a Slurm array job.
//! - [`archive`]: finished cells' evaluations and curves kept where run folders are not.

pub mod archive;
pub mod grid;
pub mod jobs;
pub mod results;
pub mod slurm;

use anyhow::{bail, Context};
use std::path::PathBuf;

/// Command-line arguments of `quadpilot sweep`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// The grid file (TOML; e.g. config/experiments/one-track/sweep.toml).
    pub grid: PathBuf,
    /// Cells trained at once, each its own `quadpilot train` process.
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u64).range(1..=256))]
    pub jobs: u64,
    /// Only this cell, ARCH:SEED (what each task of the Slurm array runs).
    #[arg(long, value_name = "ARCH:SEED")]
    pub cell: Option<String>,
    /// Train and evaluate nothing: gather what is there into the table and figure.
    #[arg(long)]
    pub collect_only: bool,
    /// Write the grid as a Slurm array job to FILE (`sbatch FILE`), then exit.
    #[arg(long, value_name = "FILE")]
    pub emit_slurm: Option<PathBuf>,
}

pub fn run(args: Args) -> crate::Result<()> {
    let grid = grid::Grid::load(&args.grid)?;
    let exe = std::env::current_exe().context("finding the quadpilot binary")?;
    if let Some(out) = &args.emit_slurm {
        let script = slurm::script(&grid, &args.grid, &exe, args.jobs);
        if let Some(dir) = out.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir)?;
        }
        std::fs::write(out, script).with_context(|| format!("writing {}", out.display()))?;
        println!(
            "wrote {} ({} array tasks; after them: quadpilot sweep {} --collect-only)",
            out.display(),
            grid.cells().len(),
            args.grid.display()
        );
        return Ok(());
    }
    let cells = match &args.cell {
        None => grid.cells(),
        Some(spec) => {
            let c = grid::Cell::parse(spec)?;
            if !grid.cells().contains(&c) {
                bail!(
                    "--cell {spec}: not in the grid {} (archs {:?}, seeds {:?})",
                    args.grid.display(),
                    grid.archs,
                    grid.seeds
                );
            }
            vec![c]
        }
    };
    let ran = if args.collect_only {
        Ok(())
    } else {
        jobs::run_cells(&grid, &cells, &exe, args.jobs as usize)
    };
    if args.cell.is_none() || args.collect_only {
        let report = results::collect(&grid)?;
        results::write(&grid, &args.grid, &report)?;
        println!(
            "{} of {} cells evaluated; table in {}",
            report.complete_cells(),
            grid.cells().len(),
            grid.results.display()
        );
    }
    ran
}
