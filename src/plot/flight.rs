//! The paper's flight figures from a [`FlightTrace`]: racing as a 3-D path with the gates,
//! stabilize as speed (and height) over time, track as commanded vs flown velocity per axis;
//! hover and land as position error / height and vertical speed over time.

use super::{drawing, ensure_parent, PlotStyle, FONT};
use crate::tasks::Track;
use crate::trace::FlightTrace;
use anyhow::bail;
use plotters::coord::Shift;
use plotters::prelude::*;
use std::path::Path;

pub(crate) type Area<'a> = DrawingArea<BitMapBackend<'a>, Shift>;

/// One line of a time-series panel.
pub(crate) struct Line {
    label: String,
    color: RGBColor,
    points: Vec<(f64, f64)>,
}

pub(crate) fn line(label: &str, color: RGBColor, points: Vec<(f64, f64)>) -> Line {
    Line {
        label: label.to_string(),
        color,
        points,
    }
}

/// The finite range of `values`, padded; a degenerate range widens to ±1.
fn range(values: impl Iterator<Item = f64>) -> std::ops::Range<f64> {
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for v in values.filter(|v| v.is_finite()) {
        lo = lo.min(v);
        hi = hi.max(v);
    }
    if !lo.is_finite() {
        return -1.0..1.0;
    }
    if hi - lo < 1e-9 {
        return lo - 1.0..hi + 1.0;
    }
    let pad = 0.05 * (hi - lo);
    lo - pad..hi + pad
}

/// A time-series panel of `lines` (NaN points are skipped).
pub(super) fn panel(
    area: &Area<'_>,
    title: &str,
    y_desc: &str,
    lines: &[Line],
    style: &PlotStyle,
) -> crate::Result<()> {
    series_panel(area, title, "t [s]", y_desc, lines, style)
}

/// A panel of `lines` over x from 0 (NaN points are skipped).
pub(crate) fn series_panel(
    area: &Area<'_>,
    title: &str,
    x_desc: &str,
    y_desc: &str,
    lines: &[Line],
    style: &PlotStyle,
) -> crate::Result<()> {
    let t_max = lines
        .iter()
        .flat_map(|l| l.points.iter().map(|p| p.0))
        .fold(0.0f64, f64::max)
        .max(1e-3);
    let yr = range(lines.iter().flat_map(|l| l.points.iter().map(|p| p.1)));
    let mut b = ChartBuilder::on(area);
    b.margin(12);
    if style.text {
        b.caption(title, (FONT, 18))
            .x_label_area_size(35)
            .y_label_area_size(55);
    }
    let mut chart = b.build_cartesian_2d(0.0..t_max, yr).map_err(drawing)?;
    let mut mesh = chart.configure_mesh();
    if style.text {
        mesh.x_desc(x_desc).y_desc(y_desc).label_style((FONT, 13));
    } else {
        mesh.x_labels(0).y_labels(0);
    }
    mesh.draw().map_err(drawing)?;
    for l in lines {
        let pts: Vec<(f64, f64)> = l
            .points
            .iter()
            .copied()
            .filter(|p| p.0.is_finite() && p.1.is_finite())
            .collect();
        let color = l.color;
        let s = chart
            .draw_series(LineSeries::new(pts, color.stroke_width(2)))
            .map_err(drawing)?;
        if style.text {
            s.label(l.label.clone()).legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 18, y)], color.stroke_width(2))
            });
        }
    }
    if style.text && !lines.is_empty() {
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK)
            .label_font((FONT, 13))
            .draw()
            .map_err(drawing)?;
    }
    Ok(())
}

const ORANGE: RGBColor = RGBColor(230, 120, 20);
const GREY: RGBColor = RGBColor(120, 120, 120);

fn stabilize(trace: &FlightTrace, root: &Area<'_>, style: &PlotStyle) -> crate::Result<()> {
    let r = &trace.rows;
    let speed: Vec<(f64, f64)> = r
        .iter()
        .map(|x| {
            (
                x.t,
                (x.v[0].powi(2) + x.v[1].powi(2) + x.v[2].powi(2)).sqrt(),
            )
        })
        .collect();
    let v0 = speed.first().map_or(0.0, |p| p.1);
    let t_end = speed.last().map_or(0.0, |p| p.0);
    let (top, bottom) = root.split_vertically(root.dim_in_pixel().1 * 3 / 5);
    panel(
        &top,
        "stabilize: speed",
        "|v| [m/s]",
        &[
            line("|v|", BLUE, speed),
            line(
                "half of |v0|",
                ORANGE,
                vec![(0.0, 0.5 * v0), (t_end, 0.5 * v0)],
            ),
            line("hover (0.5 m/s)", GREY, vec![(0.0, 0.5), (t_end, 0.5)]),
        ],
        style,
    )?;
    panel(
        &bottom,
        "height",
        "z [m]",
        &[
            line("z", BLUE, r.iter().map(|x| (x.t, x.p[2])).collect()),
            line(
                "z_d",
                RED,
                r.iter().map(|x| (x.t, x.reference[2])).collect(),
            ),
        ],
        style,
    )
}

fn track(trace: &FlightTrace, root: &Area<'_>, style: &PlotStyle) -> crate::Result<()> {
    let r = &trace.rows;
    let panels = root.split_evenly((3, 1));
    for (k, (area, axis)) in panels.iter().zip(["x", "y", "z"]).enumerate() {
        panel(
            area,
            &format!("track: velocity {axis}"),
            &format!("v{axis} [m/s]"),
            &[
                line(
                    "commanded v_d",
                    RED,
                    r.iter().map(|x| (x.t, x.reference[k])).collect(),
                ),
                line("flown v", BLUE, r.iter().map(|x| (x.t, x.v[k])).collect()),
            ],
            style,
        )?;
    }
    Ok(())
}

fn hover(trace: &FlightTrace, root: &Area<'_>, style: &PlotStyle) -> crate::Result<()> {
    let r = &trace.rows;
    let err = |x: &crate::trace::TraceRow| {
        (0..3)
            .map(|k| (x.p[k] - x.reference[k]).powi(2))
            .sum::<f64>()
            .sqrt()
    };
    panel(
        root,
        "hover: position error",
        "|p - p_hold| [m]",
        &[line(
            "error",
            BLUE,
            r.iter().map(|x| (x.t, err(x))).collect(),
        )],
        style,
    )
}

fn land(trace: &FlightTrace, root: &Area<'_>, style: &PlotStyle) -> crate::Result<()> {
    let r = &trace.rows;
    let (top, bottom) = root.split_vertically(root.dim_in_pixel().1 / 2);
    panel(
        &top,
        "land: height",
        "z [m]",
        &[line("z", BLUE, r.iter().map(|x| (x.t, x.p[2])).collect())],
        style,
    )?;
    panel(
        &bottom,
        "vertical speed",
        "vz [m/s]",
        &[line("vz", BLUE, r.iter().map(|x| (x.t, x.v[2])).collect())],
        style,
    )
}

/// The outer square of a gate as a closed loop.
fn outer_loop(g: &crate::tasks::Gate) -> Vec<nalgebra::Vector3<f64>> {
    let h = g.half_outer;
    let v: Vec<_> = [
        (1.0, 1.0),
        (-1.0, 1.0),
        (-1.0, -1.0),
        (1.0, -1.0),
        (1.0, 1.0),
    ]
    .iter()
    .map(|(a, b)| g.centre + h * (*a * g.left + *b * g.up))
    .collect();
    v
}

fn racing(
    trace: &FlightTrace,
    track: Option<&Track>,
    root: &Area<'_>,
    style: &PlotStyle,
) -> crate::Result<()> {
    let path: Vec<[f64; 3]> = trace.rows.iter().map(|r| r.p).collect();
    let mut pts: Vec<[f64; 3]> = path.clone();
    if let Some(t) = track {
        for g in &t.gates {
            pts.extend(outer_loop(g).iter().map(|p| [p.x, p.y, p.z]));
        }
    }
    let xr = range(pts.iter().map(|p| p[0]));
    let yr = range(pts.iter().map(|p| p[1]));
    let zr = range(pts.iter().map(|p| p[2]).chain([0.0]));
    let mut b = ChartBuilder::on(root);
    b.margin(20);
    if style.text {
        let name = track.map_or("racing".to_string(), |t| format!("racing: {}", t.name));
        b.caption(name, (FONT, 20));
    }
    // plotters' 3-D y axis is the vertical one: chart (x, y, z) = world (x, z, y).
    let mut chart = b.build_cartesian_3d(xr, zr, yr).map_err(drawing)?;
    chart.with_projection(|mut p| {
        p.pitch = 0.6;
        p.yaw = 0.5;
        p.scale = 0.85;
        p.into_matrix()
    });
    let mut axes = chart.configure_axes();
    if style.text {
        axes.label_style((FONT, 12));
    } else {
        axes.x_labels(0).y_labels(0).z_labels(0);
    }
    axes.light_grid_style(BLACK.mix(0.1))
        .max_light_lines(3)
        .draw()
        .map_err(drawing)?;
    if let Some(t) = track {
        for (i, g) in t.gates.iter().enumerate() {
            let mut opening: Vec<(f64, f64, f64)> =
                g.corners.iter().map(|c| (c.x, c.z, c.y)).collect();
            opening.push(opening[0]);
            let color = if i == 0 { GREEN } else { RED };
            chart
                .draw_series(LineSeries::new(opening, color.stroke_width(2)))
                .map_err(drawing)?;
            let outer: Vec<(f64, f64, f64)> =
                outer_loop(g).iter().map(|c| (c.x, c.z, c.y)).collect();
            chart
                .draw_series(LineSeries::new(outer, GREY.stroke_width(1)))
                .map_err(drawing)?;
        }
    }
    chart
        .draw_series(LineSeries::new(
            path.iter().map(|p| (p[0], p[2], p[1])),
            BLUE.stroke_width(2),
        ))
        .map_err(drawing)?;
    Ok(())
}

/// Draw `trace` to the PNG `out`; racing needs the `track` to draw its gates.
pub fn plot_trace(
    trace: &FlightTrace,
    track: Option<&Track>,
    out: &Path,
    style: &PlotStyle,
) -> crate::Result<()> {
    if trace.rows.is_empty() {
        bail!("the {} flight trace has no rows to plot", trace.task);
    }
    ensure_parent(out)?;
    let size = match trace.task.as_str() {
        "racing" => (1000, 800),
        "track" => (1000, 900),
        _ => (1000, 700),
    };
    let root = BitMapBackend::new(out, size).into_drawing_area();
    root.fill(&WHITE).map_err(drawing)?;
    match trace.task.as_str() {
        "racing" => racing(trace, track, &root, style)?,
        "stabilize" => stabilize(trace, &root, style)?,
        "track" => self::track(trace, &root, style)?,
        "hover" => hover(trace, &root, style)?,
        "land" => land(trace, &root, style)?,
        other => {
            bail!("flight trace of task {other:?}; allowed: racing, stabilize, track, hover, land")
        }
    }
    root.present().map_err(drawing)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::trace::TraceRow;

    fn trace(task: &str) -> FlightTrace {
        let mut t = FlightTrace::new(task, None);
        for k in 0..50 {
            let s = k as f64 * 0.02;
            t.rows.push(TraceRow {
                t: s,
                p: [s, -s, 2.0 + s.sin()],
                v: [10.0 - 5.0 * s, 1.0, -0.5],
                q: [1.0, 0.0, 0.0, 0.0],
                omega: [0.0; 3],
                action: [0.0; 4],
                reward: -0.01,
                reference: [1.0, 0.0, 2.0],
                next_gate: -1,
            });
        }
        t
    }

    // No test in this binary registers the font, so this exercises the text-free path the
    // way a machine without the font would: every plot must still come out.
    #[test]
    fn plots_draw_without_any_font() {
        let dir = std::env::temp_dir().join(format!("quadpilot-plot-{}", std::process::id()));
        let tf = crate::tasks::TasksConfig::load_default().expect("tasks.toml");
        for task in ["racing", "stabilize", "track", "hover", "land"] {
            let out = dir.join(format!("{task}.png"));
            plot_trace(&trace(task), Some(&tf.track), &out, &PlotStyle::no_text())
                .unwrap_or_else(|e| panic!("{task}: {e:#}"));
            let bytes = std::fs::read(&out).expect("png written");
            assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n", "{task}");
        }
        let _ = std::fs::remove_dir_all(&dir);
    }
}
