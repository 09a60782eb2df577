//! The grid as a Slurm array job: one array task per cell, each running
//! `quadpilot sweep GRID --cell ARCH:SEED` (the same resumable train-then-eval steps as a
//! local sweep, so a requeued or failed task picks up where it was), at most `--jobs` at once
//! (the array's `%` throttle). After the array: `quadpilot sweep GRID --collect-only` writes the
//! table and figure. Outside Slurm the script runs one cell per `SLURM_ARRAY_TASK_ID` given in
//! the environment (how the tests run it).

use super::grid::Grid;
use std::path::Path;

/// Quote for bash: single quotes, with embedded single quotes closed and escaped.
fn quote(s: &str) -> String {
    format!("'{}'", s.replace('\'', r"'\''"))
}

/// The sbatch script of `grid` (read from `grid_file`), calling `exe`.
pub fn script(grid: &Grid, grid_file: &Path, exe: &Path, jobs: u64) -> String {
    let cells = grid.cells();
    let workdir = std::env::current_dir()
        .map(|d| d.display().to_string())
        .unwrap_or_else(|_| ".".into());
    // Slurm opens the log before the script runs, relative to where sbatch was called.
    let log_dir = std::path::Path::new(&workdir).join(&grid.out);
    let list: Vec<String> = cells
        .iter()
        .map(|c| quote(&format!("{}:{}", c.arch, c.seed)))
        .collect();
    format!(
        r#"#!/bin/bash
# Slurm array job of the quadpilot sweep grid {grid_file} ({n} cells), written by
# `quadpilot sweep {grid_file} --emit-slurm`. Submit with `sbatch` from anywhere (the folder
# {out_raw} must exist: Slurm opens the logs before the script runs); after the
# array has run: `quadpilot sweep {grid_file} --collect-only` (table and figure).
#SBATCH --job-name=quadpilot-{name}
#SBATCH --array=0-{last}%{jobs}
#SBATCH --cpus-per-task={threads}
#SBATCH --ntasks=1
#SBATCH --output={out_raw}/slurm-%A_%a.log
set -euo pipefail
cd {workdir}
QUADPILOT=${{QUADPILOT:-{exe}}}
CELLS=({cells})
TASK=${{SLURM_ARRAY_TASK_ID:?not set: run under sbatch, or set it to 0..{last}}}
if (( TASK < 0 || TASK >= ${{#CELLS[@]}} )); then
  echo "SLURM_ARRAY_TASK_ID $TASK: allowed 0..{last}" >&2
  exit 2
fi
mkdir -p {out}
exec "$QUADPILOT" sweep {grid_q} --cell "${{CELLS[$TASK]}}"
"#,
        grid_file = grid_file.display(),
        n = cells.len(),
        name = grid.name,
        last = cells.len().saturating_sub(1),
        threads = grid.threads,
        out = quote(&grid.out.display().to_string()),
        out_raw = log_dir.display(),
        jobs = jobs.max(1),
        workdir = quote(&workdir),
        exe = quote(&exe.display().to_string()),
        cells = list.join(" "),
        grid_q = quote(&grid_file.display().to_string()),
    )
}

#[cfg(test)]
mod tests {
    #[test]
    fn quoting_survives_single_quotes() {
        assert_eq!(super::quote("a'b"), r"'a'\''b'");
    }
}
