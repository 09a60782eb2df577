//! A simulated flight as a table: one row per control step (true state, action, reward, the
//! task's reference), written to and read from CSV so `quadpilot plot flight` can draw what
//! `quadpilot eval --csv` recorded.
//! Its own top-level module (layer 5): `eval` records it and `plot` draws it, and `plot` never
//! uses `eval`.
//!
//! CSV: one `# quadpilot flight trace; task=T[; track=PATH]` line, a header line, then rows.
//! `ref_x, ref_y, ref_z` hold the task's reference: racing the next gate's centre, stabilize
//! `(nan, nan, z_d)`, track v_d, hover the held position, land the touchdown point.

use anyhow::{bail, Context};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

/// One control step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TraceRow {
    pub t: f64,
    pub p: [f64; 3],
    pub v: [f64; 3],
    pub q: [f64; 4],
    pub omega: [f64; 3],
    pub action: [f32; 4],
    pub reward: f64,
    pub reference: [f64; 3],
    /// Racing: index of the next gate; -1 otherwise.
    pub next_gate: i64,
}

/// One flight.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct FlightTrace {
    /// `racing`, `stabilize`, `track`, `hover` or `land`.
    pub task: String,
    /// Racing: the track file flown.
    pub track: Option<PathBuf>,
    /// Which episode of the evaluation to record (0 = the first).
    pub episode: usize,
    pub rows: Vec<TraceRow>,
}

const HEADER: &str =
    "t,x,y,z,vx,vy,vz,qw,qx,qy,qz,wx,wy,wz,a0,a1,a2,a3,reward,ref_x,ref_y,ref_z,next_gate";

impl FlightTrace {
    pub fn new(task: &str, track: Option<PathBuf>) -> Self {
        Self {
            task: task.to_string(),
            track,
            episode: 0,
            rows: Vec::new(),
        }
    }

    pub fn to_csv(&self) -> String {
        let mut s = format!("# quadpilot flight trace; task={}", self.task);
        if let Some(t) = &self.track {
            let _ = write!(s, "; track={}", t.display());
        }
        s.push('\n');
        s.push_str(HEADER);
        s.push('\n');
        for r in &self.rows {
            let mut cols: Vec<String> = Vec::with_capacity(23);
            cols.push(format!("{:.3}", r.t));
            cols.extend(r.p.iter().chain(&r.v).map(|x| format!("{x:.6}")));
            cols.extend(r.q.iter().map(|x| format!("{x:.7}")));
            cols.extend(r.omega.iter().map(|x| format!("{x:.6}")));
            cols.extend(r.action.iter().map(|x| format!("{x:.6}")));
            cols.push(format!("{:.8}", r.reward));
            cols.extend(r.reference.iter().map(|x| format!("{x:.6}")));
            cols.push(r.next_gate.to_string());
            s.push_str(&cols.join(","));
            s.push('\n');
        }
        s
    }

    pub fn write_csv(&self, path: &Path) -> crate::Result<()> {
        std::fs::write(path, self.to_csv()).with_context(|| format!("writing {}", path.display()))
    }

    pub fn read_csv(path: &Path) -> crate::Result<Self> {
        let text =
            std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
        Self::parse_csv(&text)
            .with_context(|| format!("{}: not a quadpilot flight trace", path.display()))
    }

    pub fn parse_csv(text: &str) -> crate::Result<Self> {
        let mut lines = text.lines();
        let first = lines.next().unwrap_or_default();
        let Some(meta) = first.strip_prefix("# quadpilot flight trace") else {
            bail!("line 1 must start with `# quadpilot flight trace`");
        };
        let mut trace = FlightTrace::default();
        for part in meta.split(';').map(str::trim).filter(|p| !p.is_empty()) {
            if let Some(t) = part.strip_prefix("task=") {
                trace.task = t.to_string();
            } else if let Some(t) = part.strip_prefix("track=") {
                trace.track = Some(PathBuf::from(t));
            }
        }
        if trace.task.is_empty() {
            bail!("line 1 names no task (`task=...`)");
        }
        if lines.next() != Some(HEADER) {
            bail!("line 2 must be the header `{HEADER}`");
        }
        for (i, line) in lines.enumerate() {
            if line.trim().is_empty() {
                continue;
            }
            let f: Vec<&str> = line.split(',').collect();
            if f.len() != 23 {
                bail!("line {}: {} columns; allowed: 23", i + 3, f.len());
            }
            let num = |k: usize| -> crate::Result<f64> {
                f[k].trim().parse::<f64>().with_context(|| {
                    format!(
                        "line {}, column {}: {:?} is not a number",
                        i + 3,
                        k + 1,
                        f[k]
                    )
                })
            };
            let a3 =
                |k: usize| -> crate::Result<[f64; 3]> { Ok([num(k)?, num(k + 1)?, num(k + 2)?]) };
            trace.rows.push(TraceRow {
                t: num(0)?,
                p: a3(1)?,
                v: a3(4)?,
                q: [num(7)?, num(8)?, num(9)?, num(10)?],
                omega: a3(11)?,
                action: [
                    num(14)? as f32,
                    num(15)? as f32,
                    num(16)? as f32,
                    num(17)? as f32,
                ],
                reward: num(18)?,
                reference: a3(19)?,
                next_gate: num(22)? as i64,
            });
        }
        Ok(trace)
    }
}
