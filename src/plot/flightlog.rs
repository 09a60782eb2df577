//! A `quadpilot fly` flight log ([`crate::flightlog`]) as one PNG: position, velocity, tilt and
//! who had authority, the action, the setpoint as sent, and the loop's timings, all over flight
//! time, so a failsafe shows up as a step in the authority panel at the moment the path bends.

use super::flight::{line, panel, Line};
use super::{drawing, ensure_parent, PlotStyle};
use crate::flightlog::{self, Table};
use plotters::prelude::*;
use std::path::Path;

const ORANGE: RGBColor = RGBColor(230, 120, 20);
const PURPLE: RGBColor = RGBColor(130, 60, 170);

/// Is the file at `path` a daemon flight log (rather than an eval trace)?
pub fn is_flight_log(path: &Path) -> bool {
    use std::io::BufRead;
    std::fs::File::open(path)
        .ok()
        .and_then(|f| std::io::BufReader::new(f).lines().next())
        .and_then(|l| l.ok())
        .is_some_and(|l| l.starts_with("kind,t,"))
}

fn series(t: &[f64], y: &[f64]) -> Vec<(f64, f64)> {
    t.iter().copied().zip(y.iter().copied()).collect()
}

/// Authority as a level: 0 policy, 1 hover, 2 land, 3 autopilot, 4 killed.
fn authority_level(a: &str) -> f64 {
    match a {
        "policy" => 0.0,
        "hover" => 1.0,
        "land" => 2.0,
        "autopilot" => 3.0,
        "killed" => 4.0,
        _ => f64::NAN,
    }
}

/// A panel: title, unit of the y axis, its lines.
type Panel = (&'static str, &'static str, Vec<Line>);

/// Draw `log` to `png`.
pub fn plot(log: &Table, png: &Path, style: &PlotStyle) -> crate::Result<()> {
    ensure_parent(png)?;
    let t = log.f64s("t")?;
    let tilt = tilt_deg(log)?;
    let authority: Vec<f64> = log
        .strs("authority")?
        .into_iter()
        .map(authority_level)
        .collect();
    let mut panels = state_panels(log, &t, &tilt, &authority)?;
    panels.extend(command_panels(log, &t)?);
    let root = BitMapBackend::new(png, (1400, 1500)).into_drawing_area();
    root.fill(&WHITE).map_err(drawing)?;
    let areas = root.split_evenly((3, 2));
    for (area, (title, unit, lines)) in areas.iter().zip(&panels) {
        panel(area, title, unit, lines, style)?;
    }
    root.present().map_err(drawing)?;
    Ok(())
}

/// Tilt from the quaternion, degrees: body z against world z, R[2][2] = 1 - 2 (x^2 + y^2).
fn tilt_deg(log: &Table) -> crate::Result<Vec<f64>> {
    let (qw, qx, qy) = (log.f64s("qw")?, log.f64s("qx")?, log.f64s("qy")?);
    Ok(qw
        .iter()
        .zip(qx.iter().zip(&qy))
        .map(|(_, (x, y))| {
            (1.0 - 2.0 * (x * x + y * y))
                .clamp(-1.0, 1.0)
                .acos()
                .to_degrees()
        })
        .collect())
}

/// What the vehicle did: position, velocity, tilt with who had authority.
fn state_panels(
    log: &Table,
    t: &[f64],
    tilt: &[f64],
    authority: &[f64],
) -> crate::Result<Vec<Panel>> {
    let s = |n: &str| -> crate::Result<Vec<(f64, f64)>> { Ok(series(t, &log.f64s(n)?)) };
    Ok(vec![
        (
            "position (ENU)",
            "m",
            vec![
                line("x", RED, s("px")?),
                line("y", GREEN, s("py")?),
                line("z", BLUE, s("pz")?),
            ],
        ),
        (
            "velocity (ENU)",
            "m/s",
            vec![
                line("vx", RED, s("vx")?),
                line("vy", GREEN, s("vy")?),
                line("vz", BLUE, s("vz")?),
            ],
        ),
        (
            "tilt and authority (0 policy, 1 hover, 2 land, 3 autopilot, 4 killed)",
            "deg / level",
            vec![
                line(
                    "tilt / 10 deg",
                    ORANGE,
                    series(t, &tilt.iter().map(|x| x / 10.0).collect::<Vec<_>>()),
                ),
                line("authority", BLACK, series(t, authority)),
            ],
        ),
    ])
}

/// What was commanded and how the loop kept time: the action, the setpoint as sent, the
/// timings.
fn command_panels(log: &Table, t: &[f64]) -> crate::Result<Vec<Panel>> {
    let col = |n: &str| log.f64s(n);
    let s = |n: &str| -> crate::Result<Vec<(f64, f64)>> { Ok(series(t, &col(n)?)) };
    Ok(vec![
        (
            "action (policy space)",
            "[-1, 1]",
            vec![
                line("thrust", BLACK, s("a0")?),
                line("roll rate", RED, s("a1")?),
                line("pitch rate", GREEN, s("a2")?),
                line("yaw rate", BLUE, s("a3")?),
            ],
        ),
        (
            "setpoint as sent (thrust 0..1, rates FRD)",
            "- / rad/s",
            vec![
                line(
                    "thrust x 10",
                    BLACK,
                    series(
                        t,
                        &col("thrust_norm")?
                            .iter()
                            .map(|x| x * 10.0)
                            .collect::<Vec<_>>(),
                    ),
                ),
                line("p", RED, s("rate_frd_x")?),
                line("q", GREEN, s("rate_frd_y")?),
                line("r", BLUE, s("rate_frd_z")?),
            ],
        ),
        (
            "timing",
            "us",
            vec![
                line("tick start lateness", ORANGE, s("lateness_us")?),
                line("tick compute", PURPLE, s("compute_us")?),
                line("controller", GREEN, s("controller_us")?),
                line("state to setpoint", BLUE, s("latency_us")?),
            ],
        ),
    ])
}

/// Read the flight log at `csv` and draw it to `png`.
pub fn plot_file(csv: &Path, png: &Path) -> crate::Result<()> {
    let log = flightlog::read(csv)?;
    if log.ticks.is_empty() {
        anyhow::bail!("{}: the flight log has no ticks to draw", csv.display());
    }
    plot(&log, png, &PlotStyle::detect())
}
