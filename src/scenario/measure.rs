//! What a scenario run measured, and its verdict: the figures its thresholds can name (from
//! the daemon's task metrics, its flight log, and the emulator's truth log — what really
//! happened to the vehicle), each threshold checked against them, and the report that says
//! which check failed, by how much, and where the logs and plots are.

use super::format::{Bound, Outcome, Threshold};
use crate::flightlog::Table;
use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

/// A measured figure.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Value {
    Number(f64),
    Flag(bool),
}

/// The emulator's truth log (one row per step; text columns read as NaN).
#[derive(Debug, Clone, Default)]
pub struct Truth {
    pub columns: Vec<String>,
    pub rows: Vec<Vec<f64>>,
}

impl Truth {
    pub fn parse(text: &str) -> Truth {
        let mut lines = text.lines();
        let columns: Vec<String> = lines
            .next()
            .unwrap_or_default()
            .split(',')
            .map(String::from)
            .collect();
        let rows = lines
            .filter(|l| !l.is_empty())
            .map(|l| {
                l.split(',')
                    .map(|x| x.parse::<f64>().unwrap_or(f64::NAN))
                    .collect::<Vec<_>>()
            })
            // A row cut short by a stop mid-write is not a row.
            .filter(|r| r.len() == columns.len())
            .collect();
        Truth { columns, rows }
    }

    /// A column's value in the last row (`None`: no such column, or no rows).
    pub fn last(&self, name: &str) -> Option<f64> {
        let i = self.columns.iter().position(|c| c == name)?;
        Some(self.rows.last()?[i])
    }

    fn col(&self, name: &str) -> Option<Vec<f64>> {
        let i = self.columns.iter().position(|c| c == name)?;
        Some(self.rows.iter().map(|r| r[i]).collect())
    }
}

/// Read a flight log that may end in a half-written line (a daemon killed mid-write).
pub fn read_flight_log(path: &Path) -> Option<Table> {
    let text = std::fs::read_to_string(path).ok()?;
    let complete = match text.rfind('\n') {
        Some(i) => &text[..=i],
        None => "",
    };
    crate::flightlog::parse(complete).ok()
}

/// The daemon's task figures: the JSON line it prints when the flight ends.
fn daemon_figures(out: &str, m: &mut BTreeMap<&'static str, Value>) {
    let Some(v) = out
        .lines()
        .filter_map(|l| l.trim().strip_prefix("{\"task\"").map(|_| l.trim()))
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .last()
    else {
        return;
    };
    for key in [
        "laps",
        "gate_passes",
        "gate_frame_hits",
        "mean_gate_error_m",
        "lap_time_s",
        "initial_speed_mps",
        "t_half_s",
        "t_full_s",
        "velocity_error_mps",
    ] {
        if let Some(x) = v.get(key).and_then(|x| x.as_f64()) {
            m.insert(key, Value::Number(x));
        }
    }
}

fn max_of(v: impl Iterator<Item = f64>) -> Option<f64> {
    v.filter(|x| x.is_finite()).fold(None, |m, x| {
        Some(match m {
            Some(y) if y >= x => y,
            _ => x,
        })
    })
}

/// Figures of the task phase from the daemon's flight log.
fn flight_log_figures(log: &Table, stabilize_height_m: f64, m: &mut BTreeMap<&'static str, Value>) {
    let (Ok(t), Ok(px), Ok(py), Ok(pz), Ok(phase)) = (
        log.f64s("t"),
        log.f64s("px"),
        log.f64s("py"),
        log.f64s("pz"),
        log.strs("phase"),
    ) else {
        return;
    };
    // The takeoff point: the first state the daemon logged (on the ground).
    let Some(ground_z) = pz.iter().copied().find(|z| z.is_finite()) else {
        return;
    };
    let z_d = ground_z + stabilize_height_m;
    let takeoff: Vec<usize> = (0..t.len()).filter(|&i| phase[i] == "takeoff").collect();
    if let (Some(&a), Some(&b)) = (takeoff.first(), takeoff.last()) {
        m.insert("takeoff_time_s", Value::Number(t[b] - t[a]));
    }
    let task: Vec<usize> = (0..t.len())
        .filter(|&i| phase[i] == "task" && pz[i].is_finite())
        .collect();
    let (Some(&first), Some(&last)) = (task.first(), task.last()) else {
        return;
    };
    m.insert("task_time_s", Value::Number(t[last] - t[first]));
    let err: Vec<f64> = task.iter().map(|&i| (pz[i] - z_d).abs()).collect();
    if let Some(x) = max_of(err.iter().copied()) {
        m.insert("hover_height_error_max_m", Value::Number(x));
    }
    m.insert(
        "hover_height_error_mean_m",
        Value::Number(err.iter().sum::<f64>() / err.len() as f64),
    );
    let (x0, y0) = (px[first], py[first]);
    if let Some(d) = max_of(
        task.iter()
            .map(|&i| ((px[i] - x0).powi(2) + (py[i] - y0).powi(2)).sqrt()),
    ) {
        m.insert("hover_drift_max_m", Value::Number(d));
    }
}

/// How much of the end of a segment its "end" figures average over, s.
const SEGMENT_END_S: f64 = 1.0;

/// The last run of consecutive tick rows for which `keep` holds (indices), empty if none.
fn last_segment(n: usize, keep: impl Fn(usize) -> bool) -> Vec<usize> {
    let mut seg = Vec::new();
    let mut open = false;
    for i in 0..n {
        if keep(i) {
            if !open {
                seg.clear();
                open = true;
            }
            seg.push(i);
        } else {
            open = false;
        }
    }
    seg
}

/// The mean of `f` over the rows of `seg` in its last [`SEGMENT_END_S`] (finite values only).
fn end_mean(t: &[f64], seg: &[usize], f: impl Fn(usize) -> f64) -> Option<f64> {
    let end = t[*seg.last()?];
    let xs: Vec<f64> = seg
        .iter()
        .filter(|&&i| t[i] >= end - SEGMENT_END_S)
        .map(|&i| f(i))
        .filter(|x| x.is_finite())
        .collect();
    (!xs.is_empty()).then(|| xs.iter().sum::<f64>() / xs.len() as f64)
}

/// Figures of each mode a flight went through (a flight the operator switches flies several):
/// for the last stretch of each task flown by the task controller, how it ended, judged
/// against the targets the controller was given (read from its logged observation, so an
/// operator's `height` or `vel` counts); and for the last stretch the classical controller
/// held position (authority `hover`), how far it drifted and how still it ended.
fn segment_figures(log: &Table, m: &mut BTreeMap<&'static str, Value>) {
    let cols = (
        log.f64s("t"),
        log.strs("task"),
        log.strs("phase"),
        log.strs("authority"),
        log.f64s("px"),
        log.f64s("py"),
        log.f64s("pz"),
    );
    let (Ok(t), Ok(task), Ok(phase), Ok(auth), Ok(px), Ok(py), Ok(pz)) = cols else {
        return;
    };
    let (Ok(vx), Ok(vy), Ok(vz)) = (log.f64s("vx"), log.f64s("vy"), log.f64s("vz")) else {
        return;
    };
    // Task observations after the shared 19 (tasks::observe): stabilize z_d at 22, track v_d
    // at 19..22. A log without them has no target to judge against.
    let obs = |k: usize| log.f64s(&format!("obs{k}")).unwrap_or_default();
    let (o19, o20, o21, o22) = (obs(19), obs(20), obs(21), obs(22));
    let n = t.len();
    let speed = |i: usize| (vx[i].powi(2) + vy[i].powi(2) + vz[i].powi(2)).sqrt();
    let flying = |i: usize, k: &str| task[i] == k && phase[i] == "task" && auth[i] == "policy";
    let st = last_segment(n, |i| flying(i, "stabilize"));
    if o22.len() == n {
        if let Some(e) = end_mean(&t, &st, |i| (pz[i] - o22[i]).abs()) {
            m.insert("stabilize_height_error_end_m", Value::Number(e));
        }
    }
    let tr = last_segment(n, |i| flying(i, "track"));
    if let Some(s) = end_mean(&t, &tr, speed) {
        m.insert("track_speed_end_mps", Value::Number(s));
    }
    if [&o19, &o20, &o21].iter().all(|o| o.len() == n) {
        let err = |i: usize| {
            ((vx[i] - o19[i]).powi(2) + (vy[i] - o20[i]).powi(2) + (vz[i] - o21[i]).powi(2)).sqrt()
        };
        if let Some(e) = end_mean(&t, &tr, err) {
            m.insert("track_velocity_error_end_mps", Value::Number(e));
        }
    }
    let hold = last_segment(n, |i| auth[i] == "hover" && px[i].is_finite());
    if let Some(&first) = hold.first() {
        let (x0, y0) = (px[first], py[first]);
        if let Some(d) = max_of(
            hold.iter()
                .map(|&i| ((px[i] - x0).powi(2) + (py[i] - y0).powi(2)).sqrt()),
        ) {
            m.insert("hold_drift_max_m", Value::Number(d));
        }
        if let Some(s) = end_mean(&t, &hold, speed) {
            m.insert("hold_speed_end_mps", Value::Number(s));
        }
        let z0 = pz[first];
        if let Some(e) = max_of(hold.iter().map(|&i| (pz[i] - z0).abs())) {
            m.insert("hold_height_error_max_m", Value::Number(e));
        }
        if let Some(&last) = hold.last() {
            m.insert("hold_time_s", Value::Number(t[last] - t[first]));
        }
    }
}

/// Figures of the whole run from the emulator's truth.
fn truth_figures(tr: &Truth, m: &mut BTreeMap<&'static str, Value>) {
    let get = |n: &str| tr.col(n).unwrap_or_default();
    let (t, x, y, z) = (get("t"), get("x"), get("y"), get("z"));
    let (vx, vy, vz) = (get("vx"), get("vy"), get("vz"));
    let (qx, qy) = (get("qx"), get("qy"));
    let (armed, ground, crashed) = (get("armed"), get("on_ground"), get("crashed"));
    let n = t.len();
    m.insert("armed_ever", Value::Flag(armed.iter().any(|a| *a == 1.0)));
    m.insert("crashed", Value::Flag(crashed.iter().any(|c| *c == 1.0)));
    if n == 0 {
        return;
    }
    m.insert(
        "landed_disarmed",
        Value::Flag(armed[n - 1] == 0.0 && ground[n - 1] == 1.0),
    );
    if let Some(h) = max_of(z.iter().copied()) {
        m.insert("max_height_m", Value::Number(h));
    }
    if let Some(s) = max_of((0..n).map(|i| (vx[i] * vx[i] + vy[i] * vy[i] + vz[i] * vz[i]).sqrt()))
    {
        m.insert("max_speed_mps", Value::Number(s));
    }
    // Tilt: the angle of body z from world z; R33 = 1 - 2 (qx^2 + qy^2).
    if let Some(a) = max_of((0..n).map(|i| {
        (1.0 - 2.0 * (qx[i] * qx[i] + qy[i] * qy[i]))
            .clamp(-1.0, 1.0)
            .acos()
    })) {
        m.insert("max_tilt_deg", Value::Number(a.to_degrees()));
    }
    let (x0, y0) = (x[0], y[0]);
    if let Some(d) = max_of((0..n).map(|i| ((x[i] - x0).powi(2) + (y[i] - y0).powi(2)).sqrt())) {
        m.insert("max_distance_m", Value::Number(d));
    }
    let contacts = || (1..n).filter(|&i| ground[i] == 1.0 && ground[i - 1] == 0.0);
    if let Some(s) = max_of(contacts().map(|i| (-vz[i - 1]).max(-vz[i]).max(0.0))) {
        m.insert("touchdown_speed_mps", Value::Number(s));
    }
    let horizontal = |i: usize| (vx[i] * vx[i] + vy[i] * vy[i]).sqrt();
    if let Some(s) = max_of(contacts().map(|i| horizontal(i - 1).max(horizontal(i)))) {
        m.insert("touchdown_horizontal_speed_mps", Value::Number(s));
    }
    let air: f64 = (1..n)
        .filter(|&i| ground[i] == 0.0)
        .map(|i| t[i] - t[i - 1])
        .sum();
    m.insert("airborne_s", Value::Number(air));
}

/// Every figure one run measured, by metric name; a name missing was not measured.
pub fn measure(
    daemon_out: &str,
    log: Option<&Table>,
    truth: &Truth,
    stabilize_height_m: f64,
) -> BTreeMap<&'static str, Value> {
    let mut m = BTreeMap::new();
    daemon_figures(daemon_out, &mut m);
    if let Some(l) = log {
        flight_log_figures(l, stabilize_height_m, &mut m);
        segment_figures(l, &mut m);
    }
    truth_figures(truth, &mut m);
    m
}

/// One line of the verdict.
#[derive(Debug, Clone, PartialEq)]
pub struct Check {
    pub name: String,
    pub pass: bool,
    /// What was measured and what was wanted, and by how much it missed.
    pub detail: String,
}

/// Integers as integers, small values in scientific notation, the rest to 3 decimals.
fn num(x: f64) -> String {
    if x == x.round() && x.abs() < 1e9 {
        format!("{x:.0}")
    } else if x.abs() < 0.01 {
        format!("{x:.2e}")
    } else {
        format!("{x:.3}")
    }
}

/// Check one threshold against what was measured.
pub fn check_threshold(
    name: &str,
    th: Threshold,
    measured: &BTreeMap<&'static str, Value>,
) -> Check {
    let got = measured.get(name).copied();
    let (pass, detail) = match (th, got) {
        (_, None) => (
            false,
            "not measured in this flight (no such figure in its logs)".to_string(),
        ),
        (Threshold::Flag(want), Some(Value::Flag(b))) => {
            (b == want, format!("{b} (expected {want})"))
        }
        (Threshold::Number(Bound { min, max }), Some(Value::Number(x))) => {
            let wanted = match (min, max) {
                (Some(lo), Some(hi)) => format!("min {}, max {}", num(lo), num(hi)),
                (Some(lo), None) => format!("min {}", num(lo)),
                (None, Some(hi)) => format!("max {}", num(hi)),
                (None, None) => "no bound".into(),
            };
            let low = min.filter(|lo| !(x >= *lo));
            let high = max.filter(|hi| !(x <= *hi));
            match (low, high) {
                (Some(lo), _) => (
                    false,
                    format!("{} ({wanted}): short by {}", num(x), num(lo - x)),
                ),
                (_, Some(hi)) => (
                    false,
                    format!("{} ({wanted}): over by {}", num(x), num(x - hi)),
                ),
                _ => (true, format!("{} ({wanted})", num(x))),
            }
        }
        (_, Some(v)) => (
            false,
            format!("{v:?} is not the kind of value the threshold wants"),
        ),
    };
    Check {
        name: name.to_string(),
        pass,
        detail,
    }
}

/// A scenario's result.
#[derive(Debug, Clone)]
pub struct Report {
    pub name: String,
    pub file: PathBuf,
    /// Who flew the task.
    pub controller: String,
    pub outcome: Option<Outcome>,
    pub checks: Vec<Check>,
    pub measured: BTreeMap<&'static str, Value>,
    /// Where the run's files are, and which exist.
    pub out_dir: PathBuf,
    pub files: Vec<String>,
    pub wall_s: f64,
    /// The emulator's clock at the end, s.
    pub sim_s: f64,
    /// Things worth knowing that are not checks (a plot that could not be drawn...).
    pub notes: Vec<String>,
}

impl Report {
    pub fn failed(&self) -> Vec<&Check> {
        self.checks.iter().filter(|c| !c.pass).collect()
    }

    /// Ran, and every check passed.
    pub fn passed(&self) -> bool {
        self.failed().is_empty()
    }

    /// The verdict as printed: a headline, one line per check, where the files are.
    pub fn describe(&self) -> String {
        let mut s = String::new();
        let failed = self.failed().len();
        let _ = writeln!(
            s,
            "{} {} ({}): {}; flown by {}; {:.1} s simulated in {:.1} s",
            if failed == 0 { "PASS" } else { "FAIL" },
            self.name,
            self.file.display(),
            if failed == 0 {
                format!("{} checks passed", self.checks.len())
            } else {
                format!("{failed} of {} checks failed", self.checks.len())
            },
            self.controller,
            self.sim_s,
            self.wall_s
        );
        for c in &self.checks {
            let _ = writeln!(
                s,
                "  {} {} = {}",
                if c.pass { "pass" } else { "FAIL" },
                c.name,
                c.detail
            );
        }
        for n in &self.notes {
            let _ = writeln!(s, "  note: {n}");
        }
        let _ = writeln!(
            s,
            "  logs and plots: {}/ ({})",
            self.out_dir.display(),
            self.files.join(", ")
        );
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn m(pairs: &[(&'static str, Value)]) -> BTreeMap<&'static str, Value> {
        pairs.iter().copied().collect()
    }

    #[test]
    fn a_missed_bound_says_by_how_much() {
        let got = m(&[
            ("laps", Value::Number(2.0)),
            ("crashed", Value::Flag(false)),
        ]);
        let c = check_threshold(
            "laps",
            Threshold::Number(Bound {
                min: Some(3.0),
                max: None,
            }),
            &got,
        );
        assert!(!c.pass);
        assert_eq!(c.detail, "2 (min 3): short by 1");
        let c = check_threshold(
            "laps",
            Threshold::Number(Bound {
                min: None,
                max: Some(1.5),
            }),
            &got,
        );
        assert_eq!(c.detail, "2 (max 1.500): over by 0.500");
        assert!(check_threshold("crashed", Threshold::Flag(false), &got).pass);
        assert!(!check_threshold("crashed", Threshold::Flag(true), &got).pass);
        let c = check_threshold("t_full_s", Threshold::Flag(true), &got);
        assert!(!c.pass && c.detail.contains("not measured"), "{c:?}");
    }

    #[test]
    fn nan_fails_every_bound() {
        let got = m(&[("max_speed_mps", Value::Number(f64::NAN))]);
        let c = check_threshold(
            "max_speed_mps",
            Threshold::Number(Bound {
                min: None,
                max: Some(1.0),
            }),
            &got,
        );
        assert!(!c.pass);
    }

    #[test]
    fn truth_figures_from_a_short_flight() {
        let text = "step,t,x,y,z,qw,qx,qy,qz,vx,vy,vz,wx,wy,wz,m0,m1,m2,m3,cmd_thrust,cmd_wx,cmd_wy,cmd_wz,mode,armed,on_ground,crashed\n\
            1,0.02,0,0,0,1,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,OFFBOARD,1,1,0\n\
            2,0.04,0,0,1,1,0,0,0,0,0,1,0,0,0,0,0,0,0,0,0,0,0,OFFBOARD,1,0,0\n\
            3,0.06,3,4,2,1,0,0,0,0.3,0,-0.4,0,0,0,0,0,0,0,0,0,0,0,OFFBOARD,1,0,0\n\
            4,0.08,3,4,0,1,0,0,0,0,0,-0.3,0,0,0,0,0,0,0,0,0,0,0,OFFBOARD,0,1,0\n\
            5,0.1,3,4";
        let tr = Truth::parse(text);
        assert_eq!(tr.rows.len(), 4, "the cut-off row is dropped");
        let f = measure("", None, &tr, 2.0);
        assert_eq!(f["max_height_m"], Value::Number(2.0));
        assert_eq!(f["max_distance_m"], Value::Number(5.0));
        assert_eq!(f["touchdown_speed_mps"], Value::Number(0.4));
        assert_eq!(f["touchdown_horizontal_speed_mps"], Value::Number(0.3));
        assert_eq!(f["landed_disarmed"], Value::Flag(true));
        assert_eq!(f["crashed"], Value::Flag(false));
        assert!(matches!(f["airborne_s"], Value::Number(a) if (a - 0.04).abs() < 1e-9));
    }

    #[test]
    fn each_mode_is_judged_at_the_end_of_its_last_stretch() {
        // Stabilize at z_d 2 (ends 0.1 m low), track v_d (1, 0, 0) (ends at 0.8 m/s), then a
        // hold that drifts 3 m and comes to rest; obs 19..22 as tasks::observe writes them.
        let mut csv = String::from("kind,t,task,phase,authority,px,py,pz,vx,vy,vz");
        for k in 0..23 {
            csv.push_str(&format!(",obs{k}"));
        }
        csv.push_str(",event\n");
        let mut row = |t: f64, task: &str, auth: &str, p: [f64; 3], v: [f64; 3], o: [f64; 4]| {
            csv.push_str(&format!(
                "tick,{t},{task},task,{auth},{},{},{},{},{},{}",
                p[0], p[1], p[2], v[0], v[1], v[2]
            ));
            for _ in 0..19 {
                csv.push_str(",0");
            }
            csv.push_str(&format!(",{},{},{},{},\n", o[0], o[1], o[2], o[3]));
        };
        // An earlier stabilize stretch that ended badly, within the last second, does not
        // count: only the last stretch.
        row(
            1.25,
            "stabilize",
            "policy",
            [0.0, 0.0, 5.0],
            [0.0; 3],
            [0.0, 0.0, 0.0, 2.0],
        );
        row(
            1.5,
            "track",
            "policy",
            [0.0, 0.0, 2.0],
            [0.0; 3],
            [0.0, 0.0, 0.0, 0.0],
        );
        for t in [1.75, 2.0] {
            row(
                t,
                "stabilize",
                "policy",
                [0.0, 0.0, 1.9],
                [0.0; 3],
                [0.0, 0.0, 0.0, 2.0],
            );
        }
        // Only the last second of the stretch counts: not the start at rest.
        for (t, vx) in [(2.25, 0.0), (2.75, 0.8), (3.0, 0.8), (3.5, 0.8)] {
            row(
                t,
                "track",
                "policy",
                [0.0; 3],
                [vx, 0.0, 0.0],
                [1.0, 0.0, 0.0, 0.0],
            );
        }
        for (t, x, vx) in [
            (4.0, 10.0, 3.0),
            (4.5, 13.0, 0.0),
            (5.0, 12.0, 0.0),
            (5.5, 12.0, 0.0),
        ] {
            row(
                t,
                "racing",
                "hover",
                [x, 0.0, 2.0],
                [vx, 0.0, 0.0],
                [0.0; 4],
            );
        }
        let log = crate::flightlog::parse(&csv).unwrap();
        let f = measure("", Some(&log), &Truth::default(), 2.0);
        let near = |k: &str, want: f64| match f.get(k) {
            Some(Value::Number(x)) => (x - want).abs() < 1e-9,
            _ => false,
        };
        assert!(near("stabilize_height_error_end_m", 0.1), "{f:?}");
        assert!(near("track_speed_end_mps", 0.8), "{f:?}");
        assert!(near("track_velocity_error_end_mps", 0.2), "{f:?}");
        assert!(near("hold_drift_max_m", 3.0), "{f:?}");
        assert!(near("hold_speed_end_mps", 0.0), "{f:?}");
        assert!(near("hold_height_error_max_m", 0.0), "{f:?}");
        assert!(f.contains_key("hold_time_s"), "{f:?}");
        // A flight that never held position has no hold figures (a threshold on them fails).
        let none = measure("", None, &Truth::default(), 2.0);
        assert!(!none.contains_key("hold_drift_max_m"));
    }
}
