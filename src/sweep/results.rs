//! A sweep's evaluations gathered into its section of the results file: per budget, a table
//! of each architecture's mean, standard deviation (over seeds, n - 1) and n per metric, the
//! first architecture against each other paired by seed, the seed-by-seed rows, and the
//! return-curve figure (each architecture's mean over its seeds). The section sits between `<!-- sweep:NAME -->` and `<!-- /sweep:NAME -->` and is
//! rewritten whole each time; the rest of the file is left as it is.

use super::grid::{budget_name, Grid};
use anyhow::Context;
use std::path::Path;

/// The metrics of one evaluation (`quadpilot eval --format json`, racing, stabilize, track).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct CellMetrics {
    pub racing_sr: Option<f64>,
    pub mge: Option<f64>,
    pub stabilize_sr: Option<f64>,
    pub t_half: Option<f64>,
    pub t_full: Option<f64>,
    pub track_e_v: Option<f64>,
}

impl CellMetrics {
    /// Parse the JSON lines of one evaluation.
    pub fn parse(text: &str) -> crate::Result<Self> {
        let mut m = Self::default();
        for (i, line) in text
            .lines()
            .enumerate()
            .filter(|(_, l)| !l.trim().is_empty())
        {
            let v: serde_json::Value = serde_json::from_str(line)
                .with_context(|| format!("line {}: not a JSON object", i + 1))?;
            let f = |k: &str| v[k].as_f64();
            match v["task"].as_str() {
                Some("racing") => {
                    m.racing_sr = f("success_rate");
                    m.mge = f("mean_gate_error_m");
                }
                Some("stabilize") => {
                    m.stabilize_sr = f("success_rate");
                    m.t_half = f("t_half_s");
                    m.t_full = f("t_full_s");
                }
                Some("track") => m.track_e_v = f("velocity_error_mps"),
                _ => {}
            }
        }
        Ok(m)
    }

    fn columns(&self) -> [Option<f64>; 6] {
        [
            self.racing_sr,
            self.mge,
            self.stabilize_sr,
            self.t_half,
            self.t_full,
            self.track_e_v,
        ]
    }
}

/// Every evaluation found: (arch, budget, seed, metrics).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Report {
    pub rows: Vec<(String, u64, u64, CellMetrics)>,
    cells_complete: usize,
}

impl Report {
    /// Cells with an evaluation at every budget.
    pub fn complete_cells(&self) -> usize {
        self.cells_complete
    }
}

pub fn collect(grid: &Grid) -> crate::Result<Report> {
    let mut r = Report::default();
    for cell in grid.cells() {
        let mut all = true;
        for &b in &grid.budgets {
            let Some(f) = super::archive::eval_path(grid, &cell, b) else {
                all = false;
                continue;
            };
            match std::fs::read_to_string(&f) {
                Ok(text) => {
                    let m = CellMetrics::parse(&text)
                        .with_context(|| format!("reading {}", f.display()))?;
                    r.rows.push((cell.arch.clone(), b, cell.seed, m));
                }
                Err(_) => all = false,
            }
        }
        r.cells_complete += all as usize;
    }
    Ok(r)
}

/// Mean, sample standard deviation and count of the values present.
pub fn spread(xs: &[Option<f64>]) -> Option<(f64, f64, usize)> {
    let v: Vec<f64> = xs
        .iter()
        .flatten()
        .copied()
        .filter(|x| x.is_finite())
        .collect();
    if v.is_empty() {
        return None;
    }
    let n = v.len();
    let mean = v.iter().sum::<f64>() / n as f64;
    let std = if n > 1 {
        (v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1) as f64).sqrt()
    } else {
        0.0
    };
    Some((mean, std, n))
}

const HEADER: &str =
    "| racing SR | MGE [m] | stabilize SR | t_half [s] | t_full [s] | track e_v [m/s] |";
const DIGITS: [usize; 6] = [2, 3, 2, 2, 2, 2];

/// The section's markdown (without its markers).
pub fn section(grid: &Grid, grid_path_note: &str, r: &Report) -> String {
    let mut s = format!(
        "Written by `quadpilot sweep {grid_path_note}` (archs {}, seeds {:?}, budgets {}, {} \
         evaluation episodes per task; mean ± standard deviation over seeds (n - 1), n = seeds \
         with the figure). {} of {} cells evaluated.\n",
        grid.archs.join(", "),
        grid.seeds,
        grid.budgets
            .iter()
            .map(|b| budget_name(*b))
            .collect::<Vec<_>>()
            .join(", "),
        grid.episodes,
        r.complete_cells(),
        grid.cells().len()
    );
    for &b in &grid.budgets {
        s.push_str(&format!(
            "\n**{}**\n\n| architecture | seeds {HEADER}\n",
            budget_name(b)
        ));
        s.push_str("|---|---|---|---|---|---|---|---|\n");
        for arch in &grid.archs {
            let rows: Vec<&CellMetrics> = r
                .rows
                .iter()
                .filter(|(a, bb, _, _)| a == arch && *bb == b)
                .map(|(_, _, _, m)| m)
                .collect();
            let mut line = format!("| {arch} | {} |", rows.len());
            for (k, d) in DIGITS.iter().enumerate() {
                let col: Vec<Option<f64>> = rows.iter().map(|m| m.columns()[k]).collect();
                match spread(&col) {
                    Some((m, sd, n)) => {
                        line.push_str(&format!(" {m:.d$} ± {sd:.d$} (n={n}) |", d = *d))
                    }
                    None => line.push_str(" - |"),
                }
            }
            s.push_str(&line);
            s.push('\n');
        }
    }
    s.push_str(&paired(grid, r));
    s.push_str(&diagnostics(grid));
    s.push_str("\nSeed by seed:\n\n| architecture | budget | seed ");
    s.push_str(HEADER);
    s.push_str("\n|---|---|---|---|---|---|---|---|---|\n");
    for (arch, b, seed, m) in &r.rows {
        let mut line = format!("| {arch} | {} | {seed} |", budget_name(*b));
        for (k, d) in DIGITS.iter().enumerate() {
            match m.columns()[k] {
                Some(x) if x.is_finite() => line.push_str(&format!(" {x:.d$} |", d = *d)),
                _ => line.push_str(" - |"),
            }
        }
        s.push_str(&line);
        s.push('\n');
    }
    s
}

/// Whether a larger value of column k is better (success rates) or a smaller (errors, times).
const HIGHER_IS_BETTER: [bool; 6] = [true, false, true, false, false, false];

/// Two-sided 95 % quantile of Student's t with `df` degrees of freedom (df >= 1): the table
/// for df <= 30, beyond it 1.96 + 2.5 / df (within 0.002 of the quantile).
pub fn t95(df: usize) -> f64 {
    const T: [f64; 30] = [
        12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179, 2.160,
        2.145, 2.131, 2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064, 2.060, 2.056,
        2.052, 2.048, 2.045, 2.042,
    ];
    match df {
        0 => f64::NAN,
        1..=30 => T[df - 1],
        _ => 1.96 + 2.5 / df as f64,
    }
}

/// The grid's first architecture against each other one, seed by seed: per budget and metric,
/// the mean and standard deviation of (first - other) over the seeds both have the metric for,
/// the mean's 95 % Student-t interval (with two seeds or more), and on how many of those seeds
/// the first is better (and how many tie). Empty with one architecture.
pub fn paired(grid: &Grid, r: &Report) -> String {
    let Some((base, others)) = grid.archs.split_first().filter(|(_, o)| !o.is_empty()) else {
        return String::new();
    };
    let mut s = format!(
        "\n**{base} against each other architecture, seed by seed**: {base} - other, mean ± \
         standard deviation over the seeds both have (n - 1), the mean's 95 % Student-t \
         interval in brackets (an interval that holds 0: no difference beyond the seeds' \
         spread), then on how many of them {base} is better (higher success rate; lower gate \
         error, times and velocity error) and, if any, on how many the two are equal.\n\n\
         | budget | {base} against {HEADER}\n|---|---|---|---|---|---|---|---|\n"
    );
    let metrics = |arch: &str, b: u64, seed: u64| {
        r.rows
            .iter()
            .find(|(a, bb, sd, _)| a == arch && *bb == b && *sd == seed)
            .map(|(_, _, _, m)| m.columns())
    };
    for &b in &grid.budgets {
        for other in others {
            let mut line = format!("| {} | {other} |", budget_name(b));
            for (k, d) in DIGITS.iter().enumerate() {
                let pairs: Vec<(f64, f64)> = grid
                    .seeds
                    .iter()
                    .filter_map(|&seed| {
                        let x = metrics(base, b, seed)?[k]?;
                        let y = metrics(other, b, seed)?[k]?;
                        (x.is_finite() && y.is_finite()).then_some((x, y))
                    })
                    .collect();
                let diffs: Vec<Option<f64>> = pairs.iter().map(|(x, y)| Some(x - y)).collect();
                let better = pairs
                    .iter()
                    .filter(|(x, y)| if HIGHER_IS_BETTER[k] { x > y } else { x < y })
                    .count();
                let tied = pairs.iter().filter(|(x, y)| x == y).count();
                let tied = match tied {
                    0 => String::new(),
                    t => format!(", {t} tied"),
                };
                match spread(&diffs) {
                    Some((m, sd, n)) => {
                        let interval = if n > 1 {
                            let h = t95(n - 1) * sd / (n as f64).sqrt();
                            format!(" [{:+.d$}, {:+.d$}]", m - h, m + h, d = *d)
                        } else {
                            String::new()
                        };
                        line.push_str(&format!(
                            " {m:+.d$} ± {sd:.d$}{interval} ({better}/{n} better{tied}) |",
                            d = *d
                        ))
                    }
                    None => line.push_str(" - |"),
                }
            }
            s.push_str(&line);
            s.push('\n');
        }
    }
    s
}

/// The cells of `arch` with an evaluation at every budget (the table's).
fn evaluated_cells(grid: &Grid, arch: &str) -> Vec<super::grid::Cell> {
    grid.cells()
        .into_iter()
        .filter(|c| c.arch == arch)
        .filter(|c| {
            grid.budgets
                .iter()
                .all(|&b| super::archive::eval_path(grid, c, b).is_some())
        })
        .collect()
}

/// The tasks of the diagnostics table, in its column order.
const DIAGNOSED_TASKS: [&str; 3] = ["racing", "stabilize", "track"];

/// One run's training diagnostics from its thinned update lines: mean approx KL and clip
/// fraction per update, and each of [`DIAGNOSED_TASKS`]' log-std at the last line that has it
/// (the mean over its actions).
pub fn run_diagnostics(lines: &[(u64, serde_json::Value)]) -> [Option<f64>; 5] {
    let mean_of = |k: &str| {
        let v: Vec<f64> = lines.iter().filter_map(|(_, l)| l[k].as_f64()).collect();
        (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64)
    };
    let last_log_std = |task: &str| {
        lines.iter().rev().find_map(|(_, l)| {
            let a = l["tasks"][task]["log_std"].as_array()?;
            let v: Vec<f64> = a.iter().filter_map(|x| x.as_f64()).collect();
            (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64)
        })
    };
    [
        mean_of("approx_kl"),
        mean_of("clip_fraction"),
        last_log_std(DIAGNOSED_TASKS[0]),
        last_log_std(DIAGNOSED_TASKS[1]),
        last_log_std(DIAGNOSED_TASKS[2]),
    ]
}

/// Per architecture, the table's cells' training diagnostics (mean ± std over the runs whose
/// log is kept): how far each update moved the policy, and how much exploration each task
/// kept. Empty when no run's log is there (cells archived before `updates.jsonl` existed).
pub fn diagnostics(grid: &Grid) -> String {
    let mut rows = String::new();
    for arch in &grid.archs {
        let runs: Vec<[Option<f64>; 5]> = evaluated_cells(grid, arch)
            .iter()
            .filter_map(|c| super::archive::updates_of(grid, c))
            .map(|lines| run_diagnostics(&lines))
            .collect();
        if runs.is_empty() {
            continue;
        }
        let mut line = format!("| {arch} | {} |", runs.len());
        for k in 0..5 {
            let col: Vec<Option<f64>> = runs.iter().map(|d| d[k]).collect();
            let d = if k == 0 { 4 } else { 2 };
            match spread(&col) {
                Some((m, sd, n)) => line.push_str(&format!(" {m:.d$} ± {sd:.d$} (n={n}) |")),
                None => line.push_str(" - |"),
            }
        }
        rows.push_str(&line);
        rows.push('\n');
    }
    if rows.is_empty() {
        return rows;
    }
    format!(
        "\n**Training diagnostics** of the runs whose log is kept (each run's updates thinned as \
         its return curve; mean ± standard deviation over runs): mean approx KL and clip \
         fraction per update, and each task's log-std at the end of the run (the mean over its \
         four actions).\n\n\
         | architecture | runs | approx KL | clip fraction | log-std racing | log-std stabilize \
         | log-std track |\n|---|---|---|---|---|---|---|\n{rows}"
    )
}

/// Put `body` between the section's markers in `text` (appended under a heading if absent).
pub fn splice(text: &str, name: &str, body: &str) -> String {
    let open = format!("<!-- sweep:{name} -->");
    let close = format!("<!-- /sweep:{name} -->");
    if let (Some(a), Some(b)) = (text.find(&open), text.find(&close)) {
        if a < b {
            return format!("{}{open}\n{body}{}", &text[..a], &text[b..]);
        }
    }
    let mut t = text.to_string();
    if !t.is_empty() && !t.ends_with('\n') {
        t.push('\n');
    }
    format!("{t}\n## Sweep `{name}`\n\n{open}\n{body}{close}\n")
}

/// Write the section (and, with plots, the figure) for `r`.
pub fn write(grid: &Grid, grid_file: &Path, r: &Report) -> crate::Result<()> {
    #[cfg_attr(not(feature = "plot"), allow(unused_mut))]
    let mut body = section(grid, &grid_file.display().to_string(), r);
    #[cfg(feature = "plot")]
    if let Some(rel) = figure(grid)? {
        body.push_str(&format!(
            "\nReturn curves (each architecture's mean over its seeds):\n\n![{}]({})\n",
            grid.name, rel
        ));
    }
    let old = std::fs::read_to_string(&grid.results).unwrap_or_default();
    let new = splice(&old, &grid.name, &body);
    if let Some(dir) = grid.results.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir)?;
    }
    std::fs::write(&grid.results, new)
        .with_context(|| format!("writing {}", grid.results.display()))?;
    Ok(())
}

/// The return-curve figure of the evaluated cells; its path relative to the results file,
/// None when no evaluated cell has a log.
#[cfg(feature = "plot")]
fn figure(grid: &Grid) -> crate::Result<Option<String>> {
    use crate::plot::training::ReturnCurves;
    let mut curves = Vec::new();
    for arch in &grid.archs {
        // The cells of the table only: a run still training would stretch the mean.
        let runs: Vec<ReturnCurves> = evaluated_cells(grid, arch)
            .iter()
            .filter_map(|c| read_thinned(grid, c))
            .collect();
        if let Some(mean) = mean_curves(arch, &runs) {
            curves.push(mean);
        }
    }
    if curves.is_empty() {
        return Ok(None);
    }
    crate::plot::training::plot_returns(&curves, &grid.figure, &crate::plot::PlotStyle::detect())?;
    let base = grid.results.parent().unwrap_or(Path::new(""));
    let rel = relative(&grid.figure, base);
    Ok(Some(rel))
}

/// A cell's return curves from its run folder or the archive, thinned alike (the mean is
/// taken point by point), x in millions of samples.
#[cfg(feature = "plot")]
fn read_thinned(
    grid: &Grid,
    cell: &super::grid::Cell,
) -> Option<crate::plot::training::ReturnCurves> {
    use super::archive;
    let file = archive::curve_file(grid, cell)?;
    let step = archive::curve_step(grid);
    let tasks = crate::training_log::return_curves(&file)
        .ok()?
        .into_iter()
        .map(|(task, pts)| {
            let pts = archive::thin(&pts, step)
                .into_iter()
                .map(|(x, y)| (x as f64 / 1e6, y))
                .collect();
            (task, pts)
        })
        .collect();
    Some(crate::plot::training::ReturnCurves {
        name: format!("{}-s{}", cell.arch, cell.seed),
        tasks,
    })
}

/// The seeds' curves averaged point by point (the seeds of one grid log at the same sample
/// counts), as far as the shortest goes.
#[cfg(feature = "plot")]
fn mean_curves(
    arch: &str,
    runs: &[crate::plot::training::ReturnCurves],
) -> Option<crate::plot::training::ReturnCurves> {
    let first = runs.iter().find(|r| !r.tasks.is_empty())?;
    let runs: Vec<&crate::plot::training::ReturnCurves> =
        runs.iter().filter(|r| !r.tasks.is_empty()).collect();
    let mut tasks = Vec::new();
    for (task, _) in &first.tasks {
        let per: Vec<&Vec<(f64, f64)>> = runs
            .iter()
            .filter_map(|r| r.tasks.iter().find(|(t, _)| t == task).map(|(_, p)| p))
            .collect();
        let len = per.iter().map(|p| p.len()).min().unwrap_or(0);
        let pts = (0..len)
            .map(|i| {
                let x = per[0][i].0;
                let y = per.iter().map(|p| p[i].1).sum::<f64>() / per.len() as f64;
                (x, y)
            })
            .collect();
        tasks.push((task.clone(), pts));
    }
    tasks.retain(|(_, p): &(String, Vec<(f64, f64)>)| !p.is_empty());
    if tasks.is_empty() {
        return None;
    }
    Some(crate::plot::training::ReturnCurves {
        name: format!("{arch} (n={})", runs.len()),
        tasks,
    })
}

/// `path` relative to `base` when it lies under it, else as given.
#[cfg(feature = "plot")]
fn relative(path: &Path, base: &Path) -> String {
    path.strip_prefix(base)
        .unwrap_or(path)
        .to_string_lossy()
        .into_owned()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn spread_is_the_sample_standard_deviation_over_what_is_there() {
        let (m, sd, n) = spread(&[Some(1.0), None, Some(3.0)]).unwrap();
        assert_eq!((m, n), (2.0, 2));
        assert!((sd - 2f64.sqrt()).abs() < 1e-12);
        assert_eq!(spread(&[None]), None);
        assert_eq!(spread(&[Some(0.5)]), Some((0.5, 0.0, 1)));
    }

    #[test]
    fn splice_replaces_only_its_own_section() {
        let t = "# R\n\nintro\n";
        let once = splice(t, "a", "one\n");
        assert!(once.starts_with(
            "# R\n\nintro\n\n## Sweep `a`\n\n<!-- sweep:a -->\none\n<!-- /sweep:a -->\n"
        ));
        let twice = splice(&format!("{once}\ntail\n"), "a", "two\n");
        assert!(
            twice.contains("<!-- sweep:a -->\ntwo\n<!-- /sweep:a -->\n\ntail"),
            "{twice}"
        );
        assert!(!twice.contains("one"));
        let other = splice(&twice, "b", "x\n");
        assert!(other.contains("two") && other.contains("<!-- sweep:b -->\nx\n"));
    }

    #[test]
    fn the_first_architecture_is_paired_seed_by_seed_with_each_other() {
        let grid = Grid {
            name: "p".into(),
            out: "runs/p".into(),
            config_dir: "config".into(),
            train_config: None,
            archs: vec!["mtrl".into(), "single".into()],
            seeds: vec![1, 2, 3],
            budgets: vec![40_000_000],
            threads: 1,
            episodes: 8,
            results: "R.md".into(),
            figure: "f.png".into(),
            archive: None,
        };
        let m = |mge: f64, t_full: Option<f64>| CellMetrics {
            mge: Some(mge),
            t_full,
            ..Default::default()
        };
        let b = 40_000_000;
        let mut r = Report::default();
        // Seed 3 of single is missing: only seeds 1 and 2 pair. t_full pairs on seed 1 only.
        r.rows = vec![
            ("mtrl".into(), b, 1, m(0.2, Some(1.0))),
            ("mtrl".into(), b, 2, m(0.5, Some(2.0))),
            ("mtrl".into(), b, 3, m(0.1, None)),
            ("single".into(), b, 1, m(0.3, Some(1.5))),
            ("single".into(), b, 2, m(0.4, None)),
        ];
        let s = paired(&grid, &r);
        let row = s
            .lines()
            .find(|l| l.starts_with("| 40M | single |"))
            .unwrap();
        let cols: Vec<&str> = row.split('|').map(str::trim).collect();
        // MGE: diffs -0.1 and +0.1, mean 0, sd sqrt(0.02); lower is better: seed 1 only. The
        // interval: t(1) 12.706 x sd / sqrt(2) = 12.706 x 0.1. One pair: no interval.
        assert_eq!(
            cols[4], "+0.000 ± 0.141 [-1.271, +1.271] (1/2 better)",
            "{row}"
        );
        assert_eq!(cols[7], "-0.50 ± 0.00 (1/1 better)", "{row}");
        assert_eq!(cols[3], "-", "no success rates: {row}");
        r.rows[1].3.mge = Some(0.4);
        let s = paired(&grid, &r);
        assert!(s.contains("(1/2 better, 1 tied)"), "{s}");
        let one = Grid {
            archs: vec!["mtrl".into()],
            ..grid
        };
        assert_eq!(paired(&one, &r), "");
    }

    #[test]
    fn t95_is_students_quantile() {
        assert_eq!(t95(4), 2.776);
        assert_eq!(t95(30), 2.042);
        // Beyond the table, against the quantiles for 40, 60 and 120 degrees of freedom.
        for (df, q) in [(40, 2.021), (60, 2.000), (120, 1.980)] {
            assert!((t95(df) - q).abs() < 0.002, "df {df}: {} vs {q}", t95(df));
        }
        assert!(t95(0).is_nan());
    }

    #[test]
    fn diagnostics_are_the_mean_update_and_the_last_log_std() {
        let line = |kl: f64, ls: f64| {
            serde_json::json!({"approx_kl": kl, "clip_fraction": 0.2,
                "tasks": {"racing": {"log_std": [ls, ls, ls + 1.0, ls - 1.0]}, "track": {}}})
        };
        let lines = vec![(1, line(0.01, -1.0)), (2, line(0.03, -2.0))];
        let d = run_diagnostics(&lines);
        assert!((d[0].unwrap() - 0.02).abs() < 1e-12, "{d:?}");
        assert_eq!(d[1], Some(0.2));
        assert_eq!(d[2], Some(-2.0), "racing's last log-std, its actions' mean");
        assert_eq!((d[3], d[4]), (None, None), "no log-std, no figure");
        assert_eq!(run_diagnostics(&[]), [None; 5]);
    }

    #[test]
    fn eval_json_lines_give_the_columns() {
        let text = r#"{"task":"racing","success_rate":1.0,"mean_gate_error_m":0.2}
{"task":"stabilize","success_rate":0.9,"t_half_s":0.5,"t_full_s":null}
{"task":"track","velocity_error_mps":1.1}
"#;
        let m = CellMetrics::parse(text).unwrap();
        assert_eq!(
            m.columns(),
            [Some(1.0), Some(0.2), Some(0.9), Some(0.5), None, Some(1.1)]
        );
        assert!(CellMetrics::parse("not json").is_err());
    }
}
