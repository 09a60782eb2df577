//! `quadpilot eval --robustness`: how a controller degrades when the vehicle is not the one in
//! `config/quadrotor.toml` (docs/DESIGN.md §15). One factor at a time, the others nominal:
//! mass, hover throttle (the thrust curve), the rate loop's bandwidth, PX4's PID rate loop in
//! place of the emulator's PI, the motor time constant, control latency and drag. Each point is
//! the paper's protocol (`evaluate_learned`, the same starts for every controller) on a plant
//! changed by a [`Variation`] while the controller still believes the configured vehicle.
//!
//! With [`DaemonThrust`] (`--hover-estimate`) each point flies as `quadpilot fly` flies it:
//! the daemon's in-flight hover-throttle estimate (`link::hover_throttle`, the same code) first
//! calibrates its thrust curve on the varied vehicle during a hover of the classical controller
//! ([`super::protocol::calibrate_hover_throttle`]), as the daemon's takeoff and hover do before a
//! task; every episode of the point then flies through that curve, held (the daemon holds it
//! while racing, and keeps learning in the other tasks: holding it is the harder case).

use super::protocol::{
    calibrate_hover_throttle, evaluate_learned, EvalSetup, EvalTask, FlownThrust, TaskMetrics,
};
use crate::control::{ClassicalConfig, ClassicalController, Controller};
use crate::link::hover_throttle::{HoverEstimateConfig, HoverThrottle};
use crate::link::thrust_curve::{ThrustCurve, ThrustCurveConfig};
use crate::physics::{Px4RateGains, Variation};
use crate::tasks::TaskKind;
use serde_json::{json, Value};

/// What one sweep varies.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Factor {
    Mass,
    HoverThrottle,
    RateBandwidth,
    Px4RateLoop,
    MotorTau,
    Latency,
    Drag,
}

impl Factor {
    pub const ALL: [Factor; 7] = [
        Factor::Mass,
        Factor::HoverThrottle,
        Factor::RateBandwidth,
        Factor::Px4RateLoop,
        Factor::MotorTau,
        Factor::Latency,
        Factor::Drag,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Factor::Mass => "mass",
            Factor::HoverThrottle => "hover_throttle",
            Factor::RateBandwidth => "rate_bandwidth",
            Factor::Px4RateLoop => "px4_rate_loop",
            Factor::MotorTau => "motor_tau",
            Factor::Latency => "latency_ms",
            Factor::Drag => "drag",
        }
    }

    /// What the value on the x axis is.
    pub fn axis(self) -> &'static str {
        match self {
            Factor::Mass => "mass x nominal",
            Factor::HoverThrottle => "hover throttle x configured",
            Factor::RateBandwidth => "PI rate-loop bandwidth x nominal",
            Factor::Px4RateLoop => "PX4 PID, MC_*RATE_K",
            Factor::MotorTau => "motor time constant x nominal",
            Factor::Latency => "control latency [ms]",
            Factor::Drag => "drag x nominal",
        }
    }

    /// The values swept: the ranges, nominal included.
    pub fn values(self) -> &'static [f64] {
        match self {
            Factor::Mass => &[0.8, 0.9, 1.0, 1.1, 1.2],
            Factor::HoverThrottle => &[0.7, 0.85, 1.0, 1.15, 1.3],
            Factor::RateBandwidth | Factor::MotorTau => &[0.5, 0.71, 1.0, 1.41, 2.0],
            Factor::Px4RateLoop => &[0.5, 0.71, 1.0, 1.41, 2.0],
            Factor::Latency => &[0.0, 20.0, 40.0, 60.0],
            Factor::Drag => &[0.0, 1.0, 2.0, 3.0],
        }
    }
}

/// One point of a sweep: the plant and the link's delay, control steps.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SweepPoint {
    pub factor: Factor,
    pub value: f64,
    pub plant: Variation,
    pub delay_steps: u32,
}

/// Every point of every factor; a latency becomes whole control periods of `control_dt` s.
pub fn sweep_points(control_dt: f64) -> Vec<SweepPoint> {
    let mut out = Vec::new();
    for f in Factor::ALL {
        for &value in f.values() {
            let mut plant = Variation::NOMINAL;
            let mut delay_steps = 0;
            match f {
                Factor::Mass => plant.mass = value,
                Factor::HoverThrottle => plant.hover_throttle = value,
                Factor::RateBandwidth => plant.rate_bandwidth = value,
                Factor::Px4RateLoop => {
                    plant.px4_rate_loop = Some(Px4RateGains::DEFAULTS);
                    plant.rate_bandwidth = value;
                }
                Factor::MotorTau => plant.motor_tau = value,
                Factor::Latency => delay_steps = (value / 1000.0 / control_dt).round() as u32,
                Factor::Drag => plant.drag = value,
            }
            out.push(SweepPoint {
                factor: f,
                value,
                plant,
                delay_steps,
            });
        }
    }
    out
}

/// What `--hover-estimate` flies: the daemon's thrust curve (`[link.thrust_curve]`), its
/// in-flight estimate (`[fly.hover_estimate]`), and the classical controller that hovers while
/// the estimate learns.
#[derive(Debug, Clone)]
pub struct DaemonThrust {
    pub curve: ThrustCurveConfig,
    pub estimate: HoverEstimateConfig,
    pub classical: ClassicalConfig,
}

impl DaemonThrust {
    /// The curve the daemon flies on `setup.plant` after the calibration hover, and the hover
    /// throttle it estimated.
    pub fn calibrate(&self, setup: &EvalSetup, seed: u64) -> (FlownThrust, f64) {
        let params = setup.vehicle.params();
        let configured = ThrustCurve::from_config(&self.curve, params.hover_thrust());
        let mut hover = ClassicalController::new(self.classical.clone(), &setup.vehicle);
        let estimate = calibrate_hover_throttle(
            setup,
            &mut hover,
            configured,
            HoverThrottle::for_vehicle(self.estimate, &self.curve, &params),
            seed,
        );
        (
            FlownThrust {
                configured,
                calibrated: estimate.curve(),
            },
            estimate.estimate(),
        )
    }
}

/// One controller at one point: its racing, stabilize and track metrics.
#[derive(Debug, Clone, PartialEq)]
pub struct SweepRow {
    pub point: SweepPoint,
    pub controller: String,
    pub metrics: Vec<TaskMetrics>,
    /// With [`DaemonThrust`]: the hover throttle the calibration hover estimated.
    pub hover_estimate: Option<f64>,
}

impl SweepRow {
    fn task(&self, t: EvalTask) -> Option<&TaskMetrics> {
        self.metrics.iter().find(|m| m.task == t)
    }
}

/// Makes a fresh controller (one per worker thread).
pub type ControllerFactory<'a> = dyn Fn() -> crate::Result<Box<dyn Controller>> + Sync + 'a;

/// Evaluate each controller `make` gives at every point, `episodes` per task, the points shared
/// out over `threads` workers; with `daemon`, through the thrust curve its estimate calibrates
/// on each point's plant. Rows come back in point order, controllers in `makers` order.
pub fn run_sweep(
    base: &EvalSetup,
    makers: &[&ControllerFactory<'_>],
    points: &[SweepPoint],
    episodes: usize,
    seed: u64,
    threads: usize,
    daemon: Option<&DaemonThrust>,
) -> crate::Result<Vec<SweepRow>> {
    let jobs: Vec<(usize, usize)> = (0..points.len())
        .flat_map(|p| (0..makers.len()).map(move |c| (p, c)))
        .collect();
    let next = std::sync::atomic::AtomicUsize::new(0);
    let results = std::sync::Mutex::new(Vec::with_capacity(jobs.len()));
    let worker = || -> crate::Result<()> {
        let mut controllers: Vec<Option<Box<dyn Controller>>> =
            (0..makers.len()).map(|_| None).collect();
        loop {
            let j = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
            let Some(&(p, c)) = jobs.get(j) else {
                return Ok(());
            };
            let ctrl = match &mut controllers[c] {
                Some(x) => x,
                slot => slot.insert(makers[c]()?),
            };
            let point = points[p];
            let mut setup = base.clone();
            setup.plant = point.plant;
            let hover_estimate = daemon.map(|d| {
                let (thrust, estimate) = d.calibrate(&setup, seed);
                setup.thrust = Some(thrust);
                estimate
            });
            if point.delay_steps > 0 {
                setup.link = EvalSetup::degraded_link(point.delay_steps, 0.0);
            }
            let metrics = TaskKind::LEARNED
                .iter()
                .map(|&k| evaluate_learned(&setup, ctrl.as_mut(), k, episodes, seed, None))
                .collect::<Vec<_>>();
            let row = SweepRow {
                point,
                controller: ctrl.name(),
                metrics,
                hover_estimate,
            };
            if let Ok(mut r) = results.lock() {
                r.push((j, row));
            }
        }
    };
    let outcomes: Vec<crate::Result<()>> = std::thread::scope(|s| {
        let handles: Vec<_> = (0..threads.max(1)).map(|_| s.spawn(&worker)).collect();
        handles
            .into_iter()
            .map(|h| {
                h.join()
                    .unwrap_or_else(|_| Err(anyhow::anyhow!("a sweep worker panicked")))
            })
            .collect()
    });
    for o in outcomes {
        o?;
    }
    let mut rows = results
        .into_inner()
        .map_err(|_| anyhow::anyhow!("a sweep worker panicked"))?;
    rows.sort_by_key(|(j, _)| *j);
    Ok(rows.into_iter().map(|(_, r)| r).collect())
}

fn cell(x: Option<f64>, digits: usize) -> String {
    match x {
        Some(v) if v.is_finite() => format!("{v:.digits$}"),
        _ => "-".to_string(),
    }
}

/// The sweep as a table, one line per point and controller.
pub fn table(rows: &[SweepRow]) -> String {
    let mut s = format!(
        "{:<15} {:>6} {:<34} {:>8} {:>7} {:>9} {:>9} {:>9} {:>9}\n",
        "factor",
        "value",
        "controller",
        "race SR",
        "MGE[m]",
        "stab SR",
        "t_half[s]",
        "t_full[s]",
        "e_v[m/s]"
    );
    let estimated = rows.iter().any(|r| r.hover_estimate.is_some());
    if estimated {
        s.insert_str(s.len() - 1, &format!(" {:>9}", "hover_est"));
    }
    for r in rows {
        let race = r.task(EvalTask::Racing);
        let stab = r.task(EvalTask::Stabilize);
        let track = r.task(EvalTask::Track);
        let pct = |m: Option<&TaskMetrics>| {
            m.map_or("-".into(), |m| format!("{:.1}%", 100.0 * m.success_rate))
        };
        let mut name = r.controller.clone();
        name.truncate(34);
        s.push_str(&format!(
            "{:<15} {:>6} {:<34} {:>8} {:>7} {:>9} {:>9} {:>9} {:>9}\n",
            r.point.factor.name(),
            format!("{}", r.point.value),
            name,
            pct(race),
            cell(race.and_then(|m| m.mean_gate_error_m), 3),
            pct(stab),
            cell(stab.and_then(|m| m.t_half_s), 2),
            cell(stab.and_then(|m| m.t_full_s), 2),
            cell(track.and_then(|m| m.velocity_error_mps), 2),
        ));
        if estimated {
            s.insert_str(s.len() - 1, &format!(" {:>9}", cell(r.hover_estimate, 3)));
        }
    }
    s
}

/// One JSON object per point, controller and task: the eval object with `factor` and `value`.
pub fn json_lines(rows: &[SweepRow]) -> Vec<Value> {
    let mut out = Vec::new();
    for r in rows {
        for m in &r.metrics {
            let mut v = super::report::to_json(m);
            if let Value::Object(o) = &mut v {
                o.insert("factor".into(), json!(r.point.factor.name()));
                o.insert("value".into(), json!(r.point.value));
                if let Some(u) = r.hover_estimate {
                    o.insert("hover_throttle_estimate".into(), json!(u));
                }
            }
            out.push(v);
        }
    }
    out
}

/// The worst a controller does over the whole envelope against its own nominal point, per
/// metric the randomisation aims at: lowest racing success, lowest stabilize success, largest
/// t_full over nominal t_full, largest track error; each with the point where it happened.
#[derive(Debug, Clone, PartialEq)]
pub struct Envelope {
    pub controller: String,
    pub racing_sr: (f64, String),
    pub stabilize_sr: (f64, String),
    pub t_full_ratio: (f64, String),
    pub track_e_v: (f64, String),
}

pub fn envelopes(rows: &[SweepRow]) -> Vec<Envelope> {
    let mut names: Vec<&str> = Vec::new();
    for r in rows {
        if !names.contains(&r.controller.as_str()) {
            names.push(&r.controller);
        }
    }
    names
        .iter()
        .map(|name| {
            let mine: Vec<&SweepRow> = rows.iter().filter(|r| r.controller == *name).collect();
            let nominal_t_full = mine
                .iter()
                .find(|r| r.point.plant.is_nominal() && r.point.delay_steps == 0)
                .and_then(|r| r.task(EvalTask::Stabilize))
                .and_then(|m| m.t_full_s);
            let at = |r: &SweepRow| format!("{}={}", r.point.factor.name(), r.point.value);
            let mut e = Envelope {
                controller: name.to_string(),
                racing_sr: (f64::INFINITY, String::new()),
                stabilize_sr: (f64::INFINITY, String::new()),
                t_full_ratio: (f64::NEG_INFINITY, String::new()),
                track_e_v: (f64::NEG_INFINITY, String::new()),
            };
            for r in &mine {
                if let Some(m) = r.task(EvalTask::Racing) {
                    if m.success_rate < e.racing_sr.0 {
                        e.racing_sr = (m.success_rate, at(r));
                    }
                }
                if let Some(m) = r.task(EvalTask::Stabilize) {
                    if m.success_rate < e.stabilize_sr.0 {
                        e.stabilize_sr = (m.success_rate, at(r));
                    }
                    let ratio = match (m.t_full_s, nominal_t_full) {
                        (Some(t), Some(n)) if n > 0.0 => t / n,
                        _ => f64::INFINITY,
                    };
                    if ratio > e.t_full_ratio.0 {
                        e.t_full_ratio = (ratio, at(r));
                    }
                }
                if let Some(m) = r.task(EvalTask::Track) {
                    let ev = m.velocity_error_mps.unwrap_or(f64::INFINITY);
                    if ev > e.track_e_v.0 {
                        e.track_e_v = (ev, at(r));
                    }
                }
            }
            e
        })
        .collect()
}

/// The envelope lines printed under the table.
pub fn envelope_text(envs: &[Envelope]) -> String {
    let mut s = String::from("worst over the envelope (at):\n");
    let finite = |x: f64, digits: usize, unit: &str| {
        if x.is_finite() {
            format!("{x:.digits$}{unit}")
        } else {
            "none".to_string()
        }
    };
    for e in envs {
        s.push_str(&format!(
            "  {}: racing SR {:.1}% ({}), stabilize SR {:.1}% ({}), t_full {} nominal ({}), \
             track e_v {} ({})\n",
            e.controller,
            100.0 * e.racing_sr.0,
            e.racing_sr.1,
            100.0 * e.stabilize_sr.0,
            e.stabilize_sr.1,
            finite(e.t_full_ratio.0, 2, "x"),
            e.t_full_ratio.1,
            finite(e.track_e_v.0, 2, " m/s"),
            e.track_e_v.1
        ));
    }
    s
}

/// The figure's panels: one row per factor, columns racing SR, MGE, stabilize t_full and
/// track e_v, one line per controller.
#[cfg(feature = "plot")]
pub fn panels(rows: &[SweepRow]) -> Vec<crate::plot::panels::Panel> {
    type Pick = fn(&SweepRow) -> Option<f64>;
    let metrics: [(&str, Pick); 4] = [
        ("racing success", |r| {
            r.task(EvalTask::Racing).map(|m| m.success_rate)
        }),
        ("racing MGE [m]", |r| {
            r.task(EvalTask::Racing).and_then(|m| m.mean_gate_error_m)
        }),
        ("stabilize t_full [s]", |r| {
            r.task(EvalTask::Stabilize).and_then(|m| m.t_full_s)
        }),
        ("track e_v [m/s]", |r| {
            r.task(EvalTask::Track).and_then(|m| m.velocity_error_mps)
        }),
    ];
    let mut names: Vec<&str> = Vec::new();
    for r in rows {
        if !names.contains(&r.controller.as_str()) {
            names.push(&r.controller);
        }
    }
    let mut out = Vec::new();
    for f in Factor::ALL {
        for (label, pick) in &metrics {
            let series = names
                .iter()
                .map(|n| {
                    let pts = rows
                        .iter()
                        .filter(|r| r.point.factor == f && r.controller == *n)
                        .map(|r| (r.point.value, pick(r).unwrap_or(f64::NAN)))
                        .collect();
                    (n.to_string(), pts)
                })
                .collect();
            out.push(crate::plot::panels::Panel {
                title: format!("{}: {label}", f.name()),
                x_label: f.axis().to_string(),
                y_label: label.to_string(),
                series,
            });
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_grid_covers_the_ranges_and_only_the_factor_moves() {
        let pts = sweep_points(0.02);
        assert_eq!(pts.len(), 33);
        for p in &pts {
            let nominal_elsewhere = match p.factor {
                Factor::Mass => Variation {
                    mass: 1.0,
                    ..p.plant
                },
                Factor::HoverThrottle => Variation {
                    hover_throttle: 1.0,
                    ..p.plant
                },
                Factor::RateBandwidth => Variation {
                    rate_bandwidth: 1.0,
                    ..p.plant
                },
                Factor::Px4RateLoop => Variation {
                    rate_bandwidth: 1.0,
                    px4_rate_loop: None,
                    ..p.plant
                },
                Factor::MotorTau => Variation {
                    motor_tau: 1.0,
                    ..p.plant
                },
                Factor::Latency | Factor::Drag => Variation {
                    drag: 1.0,
                    ..p.plant
                },
            };
            assert!(nominal_elsewhere.is_nominal(), "{p:?}");
            assert_eq!(
                p.delay_steps > 0,
                p.factor == Factor::Latency && p.value > 0.0
            );
        }
        let lat: Vec<u32> = pts
            .iter()
            .filter(|p| p.factor == Factor::Latency)
            .map(|p| p.delay_steps)
            .collect();
        assert_eq!(lat, [0, 1, 2, 3], "20 ms control steps");
        let m: Vec<f64> = pts
            .iter()
            .filter(|p| p.factor == Factor::Mass)
            .map(|p| p.plant.mass)
            .collect();
        assert_eq!(m, [0.8, 0.9, 1.0, 1.1, 1.2]);
    }
}
