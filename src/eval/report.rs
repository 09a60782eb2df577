//! The metrics table for people and the JSON lines for scripts (docs/DESIGN.md §2: one object per
//! task with `task`, `episodes`, `success_rate`, `mean_gate_error_m`, `lap_time_s`, `t_half_s`,
//! `t_full_s`, `velocity_error_mps` as apply; a metric that applies but has no value, such as
//! the lap time when no lap was completed, is `null`).

use super::protocol::{EvalTask, TaskMetrics};
use serde_json::{json, Map, Value};

fn opt(x: Option<f64>) -> Value {
    match x {
        Some(v) if v.is_finite() => json!(v),
        _ => Value::Null,
    }
}

/// One task's metrics as a JSON object.
pub fn to_json(m: &TaskMetrics) -> Value {
    let mut o = Map::new();
    o.insert("task".into(), json!(m.task.name()));
    o.insert("controller".into(), json!(m.controller));
    o.insert("seed".into(), json!(m.seed));
    o.insert("episodes".into(), json!(m.episodes));
    o.insert("success_rate".into(), json!(m.success_rate));
    o.insert("crash_rate".into(), json!(m.crash_rate));
    match m.task {
        EvalTask::Racing => {
            o.insert("mean_gate_error_m".into(), opt(m.mean_gate_error_m));
            o.insert("lap_time_s".into(), opt(m.lap_time_s));
            o.insert("gates_passed_mean".into(), opt(m.gates_passed));
        }
        EvalTask::Stabilize => {
            o.insert("t_half_s".into(), opt(m.t_half_s));
            o.insert("t_full_s".into(), opt(m.t_full_s));
        }
        EvalTask::Track => {
            o.insert("velocity_error_mps".into(), opt(m.velocity_error_mps));
        }
        EvalTask::Hover => {
            o.insert("max_position_error_m".into(), opt(m.max_position_error_m));
        }
        EvalTask::Land => {
            o.insert("touchdown_speed_mps".into(), opt(m.touchdown_speed_mps));
            o.insert(
                "max_touchdown_speed_mps".into(),
                opt(m.max_touchdown_speed_mps),
            );
        }
    }
    Value::Object(o)
}

fn cell(x: Option<f64>, digits: usize) -> String {
    match x {
        Some(v) if v.is_finite() => format!("{v:.digits$}"),
        _ => "-".to_string(),
    }
}

/// The metrics table (the paper's Table "performance" plus the classical scenarios).
pub fn table(ms: &[TaskMetrics]) -> String {
    let mut s = String::new();
    if let Some(m) = ms.first() {
        s.push_str(&format!(
            "controller: {}   seed: {}\n",
            m.controller, m.seed
        ));
    }
    s.push_str(&format!(
        "{:<10} {:>8} {:>8} {:>7} {:>8} {:>8} {:>7} {:>8} {:>8} {:>9} {:>11} {:>11}\n",
        "task",
        "episodes",
        "success",
        "crash",
        "MGE[m]",
        "LT[s]",
        "gates",
        "t_half[s]",
        "t_full[s]",
        "e_v[m/s]",
        "max_err[m]",
        "vz_td[m/s]"
    ));
    for m in ms {
        let td = match (m.touchdown_speed_mps, m.max_touchdown_speed_mps) {
            (Some(a), Some(b)) => format!("{a:.2}/{b:.2}"),
            _ => "-".to_string(),
        };
        s.push_str(&format!(
            "{:<10} {:>8} {:>7.1}% {:>6.1}% {:>8} {:>8} {:>7} {:>8} {:>8} {:>9} {:>11} {:>11}\n",
            m.task.name(),
            m.episodes,
            100.0 * m.success_rate,
            100.0 * m.crash_rate,
            cell(m.mean_gate_error_m, 3),
            cell(m.lap_time_s, 2),
            cell(m.gates_passed, 1),
            cell(m.t_half_s, 2),
            cell(m.t_full_s, 2),
            cell(m.velocity_error_mps, 2),
            cell(m.max_position_error_m, 3),
            td
        ));
    }
    s.push_str(
        "MGE: mean gate error, LT: lap time, gates: gates passed per episode, e_v: mean \
         |v - v_d|, max_err: largest hover position error, vz_td: touchdown speed mean/max\n",
    );
    s
}
