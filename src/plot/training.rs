//! Return curves of training runs (the paper's return-comparison figure): one panel per task,
//! mean episode return over samples, one line per run, read from each run's `train.jsonl`.

use super::flight::{line, series_panel, Area, Line};
use super::{drawing, ensure_parent, PlotStyle};
use plotters::prelude::*;
use std::path::{Path, PathBuf};

/// Mean return per task over samples, from one `train.jsonl`.
pub struct ReturnCurves {
    pub name: String,
    /// Per task name: (samples in millions, mean return) of each update that finished episodes.
    pub tasks: Vec<(String, Vec<(f64, f64)>)>,
}

impl ReturnCurves {
    /// Read a run's log; `path` is the run folder or its `train.jsonl`.
    pub fn read(path: &Path) -> crate::Result<Self> {
        let file = if path.is_dir() {
            path.join("train.jsonl")
        } else {
            path.to_path_buf()
        };
        let name = file.parent().and_then(|p| p.file_name()).map_or_else(
            || file.display().to_string(),
            |n| n.to_string_lossy().into_owned(),
        );
        let tasks = crate::training_log::return_curves(&file)?
            .into_iter()
            .map(|(task, pts)| {
                let pts = pts.into_iter().map(|(x, y)| (x as f64 / 1e6, y)).collect();
                (task, pts)
            })
            .collect();
        Ok(Self { name, tasks })
    }
}

const COLORS: [RGBColor; 6] = [
    RGBColor(31, 119, 180),
    RGBColor(214, 39, 40),
    RGBColor(44, 160, 44),
    RGBColor(148, 103, 189),
    RGBColor(255, 127, 14),
    RGBColor(127, 127, 127),
];

/// Moving average over `w` points, so noisy per-update means read as curves.
fn smooth(points: &[(f64, f64)], w: usize) -> Vec<(f64, f64)> {
    (0..points.len())
        .map(|i| {
            let lo = i.saturating_sub(w - 1);
            let s = &points[lo..=i];
            (
                points[i].0,
                s.iter().map(|p| p.1).sum::<f64>() / s.len() as f64,
            )
        })
        .collect()
}

/// Draw the return curves of `runs` to `out`, one panel per task found.
pub fn plot_returns(runs: &[ReturnCurves], out: &Path, style: &PlotStyle) -> crate::Result<()> {
    let mut names: Vec<String> = Vec::new();
    for r in runs {
        for (t, _) in &r.tasks {
            if !names.contains(t) {
                names.push(t.clone());
            }
        }
    }
    if names.is_empty() {
        anyhow::bail!("the training logs hold no finished episodes to plot");
    }
    ensure_parent(out)?;
    let root = BitMapBackend::new(out, (1000, 320 * names.len() as u32)).into_drawing_area();
    root.fill(&WHITE).map_err(drawing)?;
    let areas: Vec<Area<'_>> = root.split_evenly((names.len(), 1));
    for (area, task) in areas.iter().zip(&names) {
        let lines: Vec<Line> = runs
            .iter()
            .enumerate()
            .filter_map(|(i, r)| {
                let pts = &r.tasks.iter().find(|(n, _)| n == task)?.1;
                Some(line(&r.name, COLORS[i % COLORS.len()], smooth(pts, 5)))
            })
            .collect();
        series_panel(
            area,
            task,
            "samples [M]",
            "mean episode return",
            &lines,
            style,
        )?;
    }
    root.present().map_err(drawing)?;
    Ok(())
}

/// `quadpilot plot training RUN...`.
#[derive(Debug, clap::Args)]
pub struct TrainingArgs {
    /// Run folders (or their train.jsonl), one line each per task panel.
    #[arg(required = true)]
    pub runs: Vec<PathBuf>,
    /// Output PNG.
    #[arg(long, default_value = "returns.png")]
    pub out: PathBuf,
}

pub fn run(args: TrainingArgs) -> crate::Result<()> {
    let runs = args
        .runs
        .iter()
        .map(|p| ReturnCurves::read(p))
        .collect::<crate::Result<Vec<_>>>()?;
    plot_returns(&runs, &args.out, &PlotStyle::detect())?;
    println!("{}", args.out.display());
    Ok(())
}
