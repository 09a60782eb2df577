//! A grid of line panels from plain numbers (the robustness sweep's figure): each panel a
//! title, axis labels and named series of (x, y) points; the same series name has the same
//! colour in every panel.

use super::flight::{line, series_panel, Area, Line};
use super::{drawing, ensure_parent, PlotStyle};
use plotters::prelude::*;
use std::path::Path;

/// One panel of the grid.
#[derive(Debug, Clone, PartialEq)]
pub struct Panel {
    pub title: String,
    pub x_label: String,
    pub y_label: String,
    /// (series name, points); points with a non-finite y are left out.
    pub series: Vec<(String, Vec<(f64, f64)>)>,
}

const COLORS: [RGBColor; 4] = [
    RGBColor(31, 119, 180),
    RGBColor(214, 39, 40),
    RGBColor(44, 160, 44),
    RGBColor(148, 103, 189),
];

/// Draw `panels` row by row, `columns` per row, to the PNG `out`.
pub fn plot_panels(
    panels: &[Panel],
    columns: usize,
    out: &Path,
    style: &PlotStyle,
) -> crate::Result<()> {
    if panels.is_empty() || columns == 0 {
        anyhow::bail!("nothing to plot: no panels");
    }
    let rows = panels.len().div_ceil(columns);
    let mut names: Vec<&str> = Vec::new();
    for p in panels {
        for (n, _) in &p.series {
            if !names.contains(&n.as_str()) {
                names.push(n);
            }
        }
    }
    ensure_parent(out)?;
    let root =
        BitMapBackend::new(out, (320 * columns as u32, 230 * rows as u32)).into_drawing_area();
    root.fill(&WHITE).map_err(drawing)?;
    let areas: Vec<Area<'_>> = root.split_evenly((rows, columns));
    for (area, p) in areas.iter().zip(panels) {
        let lines: Vec<Line> = p
            .series
            .iter()
            .map(|(n, pts)| {
                let i = names.iter().position(|x| x == n).unwrap_or(0);
                let pts = pts.iter().copied().filter(|(_, y)| y.is_finite()).collect();
                line(n, COLORS[i % COLORS.len()], pts)
            })
            .collect();
        series_panel(area, &p.title, &p.x_label, &p.y_label, &lines, style)?;
    }
    root.present().map_err(drawing)?;
    Ok(())
}
