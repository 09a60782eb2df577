//! A training run's log (`train.jsonl`, one JSON line per update, written by `train::run`)
//! read back: its lines with their sample counts, and each task's mean episode return over
//! samples (what `plot training` draws and what `sweep` averages and archives). Its own top-level module (layer 5, beside `trace`):
//! `plot` and `sweep` both read it, and `sweep` builds without `plot`.

use anyhow::Context;
use std::path::Path;

/// One task's (samples, mean episode return) points, in the order logged.
pub type ReturnCurve = Vec<(u64, f64)>;

/// Each line of `file` (a `train.jsonl`, or a sweep archive's thinned copy) with its
/// `samples`, in the order logged: a line that is not JSON or has no `samples` is an error
/// naming the line; blank lines are skipped.
pub fn entries(file: &Path) -> crate::Result<Vec<(u64, serde_json::Value)>> {
    let text = std::fs::read_to_string(file)
        .with_context(|| format!("cannot read training log {}", file.display()))?;
    let mut out = Vec::new();
    for (i, l) in text
        .lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
    {
        let v: serde_json::Value = serde_json::from_str(l)
            .with_context(|| format!("{} line {}: not a JSON object", file.display(), i + 1))?;
        let Some(samples) = v["samples"].as_u64() else {
            anyhow::bail!("{} line {}: no `samples`", file.display(), i + 1);
        };
        out.push((samples, v));
    }
    Ok(out)
}

/// Each task's return curve from `file` ([`entries`]): lines without `tasks` (no episode
/// ended) are skipped.
pub fn return_curves(file: &Path) -> crate::Result<Vec<(String, ReturnCurve)>> {
    let mut tasks: Vec<(String, ReturnCurve)> = Vec::new();
    for (samples, v) in entries(file)? {
        let Some(per_task) = v["tasks"].as_object() else {
            continue;
        };
        for (task, t) in per_task {
            if let Some(r) = t["mean_return"].as_f64() {
                match tasks.iter_mut().find(|(n, _)| n == task) {
                    Some((_, pts)) => pts.push((samples, r)),
                    None => tasks.push((task.clone(), vec![(samples, r)])),
                }
            }
        }
    }
    Ok(tasks)
}
