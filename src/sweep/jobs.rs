//! One cell of a sweep: `quadpilot train` to the grid's largest budget (resumed from its
//! checkpoint when one is there), then `quadpilot eval --format json` of the policy at each
//! budget. Each step is skipped when its output exists, so a stopped sweep picks up where it
//! was: a finished run leaves `train.done`, an evaluation `eval-<budget>.jsonl` (written
//! whole, then renamed). Cells run as separate processes, `jobs` at a time.

use super::grid::{budget_name, eval_file, Cell, Grid};
use anyhow::{bail, Context};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;

/// Marker of a finished training run in a cell's folder.
pub const TRAIN_DONE: &str = "train.done";

/// The policy a budget is evaluated with: the final one for the target, else the first
/// snapshot at or past the budget.
pub fn policy_for(dir: &Path, budget: u64, target: u64) -> Option<PathBuf> {
    if budget >= target {
        let p = dir.join("policy.onnx");
        return p.exists().then_some(p);
    }
    let mut best: Option<(u64, PathBuf)> = None;
    for e in std::fs::read_dir(dir).ok()?.flatten() {
        let name = e.file_name().to_string_lossy().into_owned();
        let Some(n) = name
            .strip_prefix("policy-at-")
            .and_then(|r| r.strip_suffix(".onnx"))
            .and_then(|n| n.parse::<u64>().ok())
        else {
            continue;
        };
        if n >= budget && best.as_ref().is_none_or(|(b, _)| n < *b) {
            best = Some((n, e.path()));
        }
    }
    best.map(|(_, p)| p)
}

fn run_logged(mut cmd: Command, log: &Path, what: &str) -> crate::Result<()> {
    let file = std::fs::File::create(log).with_context(|| format!("creating {}", log.display()))?;
    let err = file.try_clone()?;
    let status = cmd
        .stdout(Stdio::from(file))
        .stderr(Stdio::from(err))
        .status()
        .with_context(|| format!("starting {what}"))?;
    if !status.success() {
        let tail = std::fs::read_to_string(log).unwrap_or_default();
        let tail: Vec<&str> = tail.lines().rev().take(3).collect();
        bail!(
            "{what} failed ({status}); {}: {}",
            log.display(),
            tail.join(" | ")
        );
    }
    Ok(())
}

/// Train and evaluate one cell, skipping what is done.
pub fn run_cell(grid: &Grid, cell: &Cell, exe: &Path) -> crate::Result<()> {
    if super::archive::has_all(grid, cell) {
        eprintln!(
            "sweep {}: {}:{} is in the archive; not run again",
            grid.name, cell.arch, cell.seed
        );
        return super::archive::backfill_updates(grid, cell);
    }
    let dir = cell.dir(grid);
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    let target = grid.target();
    if !dir.join(TRAIN_DONE).exists() {
        let mut cmd = Command::new(exe);
        cmd.arg("--config-dir").arg(&grid.config_dir).args([
            "train",
            "--arch",
            &cell.arch,
            "--seed",
            &cell.seed.to_string(),
            "--samples",
            &target.to_string(),
            "--threads",
            &grid.threads.to_string(),
            "--quiet",
        ]);
        cmd.arg("--out").arg(&dir);
        if let Some(tc) = &grid.train_config {
            cmd.arg("--config").arg(tc);
        }
        if let Some(every) = grid.snapshot_every() {
            cmd.args(["--snapshot-every", &every.to_string()]);
        }
        if dir.join("checkpoint.bin").exists() {
            cmd.arg("--resume");
        }
        let what = format!("training {}:{}", cell.arch, cell.seed);
        run_logged(cmd, &dir.join("train.log"), &what)?;
        std::fs::write(dir.join(TRAIN_DONE), format!("{target}\n"))?;
    }
    for &b in &grid.budgets {
        let out = eval_file(&dir, b);
        if out.exists() {
            continue;
        }
        let Some(policy) = policy_for(&dir, b, target) else {
            bail!(
                "{}: no policy for the {} budget (policy.onnx or a policy-at-N.onnx with N >= {b})",
                dir.display(),
                budget_name(b)
            );
        };
        let mut cmd = Command::new(exe);
        cmd.arg("--config-dir").arg(&grid.config_dir);
        cmd.args([
            "eval",
            "--format",
            "json",
            "--episodes",
            &grid.episodes.to_string(),
        ]);
        cmd.arg("--policy").arg(&policy);
        let partial = out.with_extension("jsonl.partial");
        let what = format!(
            "evaluating {}:{} at {}",
            cell.arch,
            cell.seed,
            budget_name(b)
        );
        run_logged(cmd, &partial, &what)?;
        std::fs::rename(&partial, &out)?;
    }
    super::archive::store(grid, cell)
}

/// Run `cells`, `jobs` at a time; every cell is tried, the failures reported together.
pub fn run_cells(grid: &Grid, cells: &[Cell], exe: &Path, jobs: usize) -> crate::Result<()> {
    let next = AtomicUsize::new(0);
    let failures = Mutex::new(Vec::new());
    std::thread::scope(|s| {
        for _ in 0..jobs.max(1).min(cells.len().max(1)) {
            s.spawn(|| loop {
                let i = next.fetch_add(1, Ordering::Relaxed);
                let Some(cell) = cells.get(i) else { return };
                eprintln!("sweep {}: {}:{} ...", grid.name, cell.arch, cell.seed);
                match run_cell(grid, cell, exe) {
                    Ok(()) => eprintln!("sweep {}: {}:{} done", grid.name, cell.arch, cell.seed),
                    Err(e) => {
                        eprintln!(
                            "sweep {}: {}:{} failed: {e:#}",
                            grid.name, cell.arch, cell.seed
                        );
                        if let Ok(mut f) = failures.lock() {
                            f.push(format!("{}:{}: {e:#}", cell.arch, cell.seed));
                        }
                    }
                }
            });
        }
    });
    let failures = failures.into_inner().unwrap_or_default();
    if !failures.is_empty() {
        bail!(
            "{} of {} cells failed (run the sweep again to retry them):\n  {}",
            failures.len(),
            cells.len(),
            failures.join("\n  ")
        );
    }
    Ok(())
}
