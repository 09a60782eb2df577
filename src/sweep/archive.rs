//! A sweep's lasting record (the grid's optional `archive` folder, meant to be committed with
//! the results it feeds). When a cell has an evaluation at every budget, its small outputs are
//! copied there, under `ARCH-sSEED/`: each `eval-<budget>.jsonl`, the return curve thinned to
//! about [`CURVE_POINTS`] points (`returns.jsonl`, the lines of `train.jsonl` with only
//! `samples` and each task's `mean_return`), the update diagnostics at the same points
//! (`updates.jsonl`: approx KL, clip fraction, entropy, gradient norm, each task's log-std and
//! explained variance), the training command (`command.txt`) and
//! `cell.toml` (the code revision that archived it). A cell whose archive holds every
//! evaluation is not trained again, and the table and the figure read the archive where the
//! run folder is gone: run folders hold checkpoints and policies (megabytes per cell) on a
//! disk that is wiped (a cluster's scratch, a machine that is reset), so the sweep can be run
//! piecewise, on different machines, and its table rebuilt from the record alone.

use super::grid::{budget_name, eval_file, Cell, Grid};
use anyhow::Context;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// About this many points of each archived return curve (one every target / CURVE_POINTS
/// samples): enough for the figure, whose curves are smoothed over more than that.
pub const CURVE_POINTS: u64 = 400;

/// The archived return curve's name in a cell's archive folder.
pub const RETURNS: &str = "returns.jsonl";

/// A cell's folder in the archive, if the grid keeps one.
pub fn cell_dir(grid: &Grid, cell: &Cell) -> Option<PathBuf> {
    grid.archive
        .as_ref()
        .map(|a| a.join(format!("{}-s{}", cell.arch, cell.seed)))
}

/// The evaluation of `cell` at `budget`: the run folder's, else the archive's.
pub fn eval_path(grid: &Grid, cell: &Cell, budget: u64) -> Option<PathBuf> {
    let live = eval_file(&cell.dir(grid), budget);
    if live.exists() {
        return Some(live);
    }
    let kept = eval_file(&cell_dir(grid, cell)?, budget);
    kept.exists().then_some(kept)
}

/// Whether the archive holds an evaluation of `cell` at every budget.
pub fn has_all(grid: &Grid, cell: &Cell) -> bool {
    cell_dir(grid, cell).is_some_and(|d| grid.budgets.iter().all(|&b| eval_file(&d, b).exists()))
}

/// The curve's sample spacing for a grid: points kept at the first update at or past each
/// multiple of it.
pub fn curve_step(grid: &Grid) -> u64 {
    (grid.target() / CURVE_POINTS).max(1)
}

/// Keep the first point at or past each multiple of `step` (x in samples). Applying it to its
/// own output gives the same points, so archived and live curves thin alike.
pub fn thin<T: Clone>(points: &[(u64, T)], step: u64) -> Vec<(u64, T)> {
    let step = step.max(1);
    let mut next = 0u64;
    let mut out = Vec::new();
    for (x, y) in points {
        if *x >= next {
            out.push((*x, y.clone()));
            next = (x / step + 1) * step;
        }
    }
    out
}

/// The archived update diagnostics' name in a cell's archive folder.
pub const UPDATES: &str = "updates.jsonl";

/// What `updates.jsonl` keeps of each kept line of `train.jsonl`: the update's own figures...
const UPDATE_KEYS: [&str; 4] = ["approx_kl", "clip_fraction", "entropy", "grad_norm"];
/// ...and each task's.
const TASK_UPDATE_KEYS: [&str; 2] = ["log_std", "explained_variance"];

/// One update's diagnostics, thinned like the return curves: (samples, the kept fields).
pub fn update_lines(log: &Path, step: u64) -> crate::Result<Vec<(u64, serde_json::Value)>> {
    let mut all = Vec::new();
    for (samples, v) in crate::training_log::entries(log)? {
        let mut kept = serde_json::Map::new();
        kept.insert("samples".into(), samples.into());
        for k in UPDATE_KEYS {
            if !v[k].is_null() {
                kept.insert(k.into(), v[k].clone());
            }
        }
        let mut tasks = serde_json::Map::new();
        for (task, t) in v["tasks"].as_object().into_iter().flatten() {
            let mut one = serde_json::Map::new();
            for k in TASK_UPDATE_KEYS {
                if !t[k].is_null() {
                    one.insert(k.into(), t[k].clone());
                }
            }
            tasks.insert(task.clone(), one.into());
        }
        kept.insert("tasks".into(), tasks.into());
        all.push((samples, serde_json::Value::Object(kept)));
    }
    Ok(thin(&all, step))
}

/// A cell's update diagnostics: the run folder's `train.jsonl` thinned, else the archive's.
pub fn updates_of(grid: &Grid, cell: &Cell) -> Option<Vec<(u64, serde_json::Value)>> {
    let live = cell.dir(grid).join("train.jsonl");
    let file = if live.exists() {
        live
    } else {
        cell_dir(grid, cell)?.join(UPDATES)
    };
    if !file.exists() {
        return None;
    }
    update_lines(&file, curve_step(grid)).ok()
}

/// The training log of `cell`: the run folder's `train.jsonl`, else the archived curve.
pub fn curve_file(grid: &Grid, cell: &Cell) -> Option<PathBuf> {
    let live = cell.dir(grid).join("train.jsonl");
    if live.exists() {
        return Some(live);
    }
    let kept = cell_dir(grid, cell)?.join(RETURNS);
    kept.exists().then_some(kept)
}

/// Copy a finished cell's record into the archive (nothing when the grid keeps none).
pub fn store(grid: &Grid, cell: &Cell) -> crate::Result<()> {
    let Some(to) = cell_dir(grid, cell) else {
        return Ok(());
    };
    let from = cell.dir(grid);
    std::fs::create_dir_all(&to).with_context(|| format!("creating {}", to.display()))?;
    for &b in &grid.budgets {
        let src = eval_file(&from, b);
        std::fs::copy(&src, eval_file(&to, b))
            .with_context(|| format!("archiving {}", src.display()))?;
    }
    let log = from.join("train.jsonl");
    if log.exists() {
        let step = curve_step(grid);
        let mut by_samples: BTreeMap<u64, serde_json::Map<String, serde_json::Value>> =
            BTreeMap::new();
        for (task, pts) in crate::training_log::return_curves(&log)? {
            for (x, y) in thin(&pts, step) {
                by_samples
                    .entry(x)
                    .or_default()
                    .insert(task.clone(), serde_json::json!({ "mean_return": y }));
            }
        }
        let mut text = String::new();
        for (x, tasks) in by_samples {
            text.push_str(&serde_json::json!({ "samples": x, "tasks": tasks }).to_string());
            text.push('\n');
        }
        write_whole(&to.join(RETURNS), &text)?;
        write_updates(&log, &to, step)?;
    }
    let command = from.join("command.txt");
    if command.exists() {
        std::fs::copy(&command, to.join("command.txt"))
            .with_context(|| format!("archiving {}", command.display()))?;
    }
    let record = CellRecord {
        arch: &cell.arch,
        seed: cell.seed,
        budgets: grid.budgets.iter().map(|b| budget_name(*b)).collect(),
        episodes: grid.episodes,
        archived_by: crate::policy::metadata::code_revision(),
        archived_utc: crate::policy::metadata::rfc3339_utc(std::time::SystemTime::now()),
    };
    let meta = format!(
        "# Archived by `quadpilot sweep` when this cell's evaluations were all there.\n{}",
        toml::to_string(&record).context("writing cell.toml")?
    );
    write_whole(&to.join("cell.toml"), &meta)
}

fn write_updates(log: &Path, to: &Path, step: u64) -> crate::Result<()> {
    let mut text = String::new();
    for (_, line) in update_lines(log, step)? {
        text.push_str(&line.to_string());
        text.push('\n');
    }
    write_whole(&to.join(UPDATES), &text)
}

/// An archived cell's `updates.jsonl`, written from its run folder's log when the cell was
/// archived before the archive kept one (and the run folder is still there); nothing else
/// of the record changes.
pub fn backfill_updates(grid: &Grid, cell: &Cell) -> crate::Result<()> {
    let Some(to) = cell_dir(grid, cell) else {
        return Ok(());
    };
    let log = cell.dir(grid).join("train.jsonl");
    if !log.exists() || !to.is_dir() || to.join(UPDATES).exists() {
        return Ok(());
    }
    write_updates(&log, &to, curve_step(grid))
}

/// `cell.toml`: what was archived and by which build.
#[derive(serde::Serialize)]
struct CellRecord<'a> {
    arch: &'a str,
    seed: u64,
    budgets: Vec<String>,
    episodes: u64,
    archived_by: String,
    archived_utc: String,
}

fn write_whole(path: &Path, text: &str) -> crate::Result<()> {
    let partial = path.with_extension("partial");
    std::fs::write(&partial, text).with_context(|| format!("writing {}", partial.display()))?;
    std::fs::rename(&partial, path).with_context(|| format!("writing {}", path.display()))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn thinning_keeps_the_first_point_past_each_step_and_is_idempotent() {
        let pts: Vec<(u64, f64)> = (1..=20).map(|i| (i * 3, i as f64)).collect();
        let once = thin(&pts, 10);
        let xs: Vec<u64> = once.iter().map(|p| p.0).collect();
        assert_eq!(xs, [3, 12, 21, 30, 42, 51, 60]);
        assert_eq!(thin(&once, 10), once);
    }

    #[test]
    fn update_lines_keep_the_diagnostics_and_thin_like_the_curves() {
        let dir = std::env::temp_dir().join(format!("qp-updates-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let log = dir.join("train.jsonl");
        let mut text = String::new();
        for i in 1..=20u64 {
            text.push_str(&format!(
                "{{\"samples\":{},\"approx_kl\":{},\"clip_fraction\":0.1,\"sps\":9,\
                 \"tasks\":{{\"racing\":{{\"log_std\":[-1,-1,-1,-1],\"mean_return\":3,\
                 \"explained_variance\":0.5}}}}}}\n",
                i * 3,
                i as f64 / 100.0
            ));
        }
        std::fs::write(&log, text).unwrap();
        let kept = update_lines(&log, 10).unwrap();
        let xs: Vec<u64> = kept.iter().map(|p| p.0).collect();
        assert_eq!(xs, [3, 12, 21, 30, 42, 51, 60]);
        let first = &kept[1].1;
        assert_eq!(first["approx_kl"], 0.04);
        assert!(first["sps"].is_null(), "only the diagnostics: {first}");
        assert_eq!(first["tasks"]["racing"]["log_std"][0], -1);
        assert!(first["tasks"]["racing"]["mean_return"].is_null());
        // Its own output, read back, thins to itself.
        let again: String = kept.iter().map(|(_, v)| format!("{v}\n")).collect();
        std::fs::write(&log, again).unwrap();
        assert_eq!(update_lines(&log, 10).unwrap(), kept);
        std::fs::write(&log, "{\"approx_kl\":1}\n").unwrap();
        let e = update_lines(&log, 10).unwrap_err().to_string();
        assert!(e.contains("line 1") && e.contains("samples"), "{e}");
    }
}
