//! The tasks of the paper: observations, rewards, terminations, resets, curricula, race tracks.
//! No I/O here (beyond reading the config files at start-up): pure functions of the vehicle
//! state and the task context.
//!
//! - [`observe`]: THE observation builder. Training, evaluation, SITL and `fly` all call it;
//!   nothing else in the program builds observations (train/deploy skew crashes real drones).
//! - [`TaskContext`]: what a task adds to the vehicle state (the gates, `z_d`, `v_d`).
//! - [`episode::TaskEnv`]: one episode of one task (rewards, terminations, resets, curricula),
//!   the one code path that evaluation (one vehicle) and training ([`vec_env::VecEnv`]) share.
//! - [`track`]: race tracks as data and gate geometry; [`reference`]: velocity references;
//!   [`curriculum`]: the schedules; [`channel`]: the training link's delay and loss;
//!   [`reward`]: the reward terms; [`config`]: `tasks.toml`; [`randomisation`]: training's
//!   per-episode vehicle draws.
//! - [`observation_layout`]: the widths of the observation and the policy input row made of
//!   it ([`pack_input`]); the one owner of those numbers.

pub mod channel;
pub mod config;
pub mod curriculum;
pub mod episode;
pub mod observation_layout;
pub mod randomisation;
pub mod reference;
pub mod reward;
pub mod track;
pub mod vec_env;

pub use config::{TasksConfig, TasksFile};
pub use episode::{Crash, Protocol, StepInfo, TaskEnv};
pub use observation_layout::{
    pack_input, INPUT_WIDTH, MAX_OBS_LEN, MAX_TASK_OBS, N_TASKS, SHARED_OBS,
};
pub use track::{Crossing, Gate, Track};
pub use vec_env::{FinishedEpisode, StepOut, VecEnv};

use crate::physics::QuadState;
use nalgebra::Vector3;
use std::fmt;
use std::str::FromStr;
use std::sync::Arc;

/// A learned task of the multi-task policy (docs/DESIGN.md §5, §7). One-hot order is
/// [`TaskKind::LEARNED`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum TaskKind {
    Racing,
    Stabilize,
    Track,
}

impl TaskKind {
    /// All learned tasks, in one-hot order.
    pub const LEARNED: [TaskKind; N_TASKS] =
        [TaskKind::Racing, TaskKind::Stabilize, TaskKind::Track];

    /// Width of the task-specific observation (docs/DESIGN.md §5).
    pub const fn obs_dim(self) -> usize {
        match self {
            TaskKind::Racing => observation_layout::RACING_OBS,
            TaskKind::Stabilize => observation_layout::STABILIZE_OBS,
            TaskKind::Track => observation_layout::TRACK_OBS,
        }
    }

    /// Position in the one-hot.
    pub fn index(self) -> usize {
        self as usize
    }

    pub fn name(self) -> &'static str {
        match self {
            TaskKind::Racing => "racing",
            TaskKind::Stabilize => "stabilize",
            TaskKind::Track => "track",
        }
    }
}

/// Some of the per-task values of a config key (a TOML table keyed by task name), each
/// replacing the key's value for its task: `[training_link.share_by_task]`, a schedule
/// phase's `log_std_min`.
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PerTaskOverride {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub racing: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub stabilize: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub track: Option<f64>,
}

impl PerTaskOverride {
    /// None set.
    pub const NONE: Self = Self {
        racing: None,
        stabilize: None,
        track: None,
    };

    pub fn is_empty(&self) -> bool {
        *self == Self::NONE
    }

    /// The value for `task`, if one is set.
    pub fn get(&self, task: TaskKind) -> Option<f64> {
        match task {
            TaskKind::Racing => self.racing,
            TaskKind::Stabilize => self.stabilize,
            TaskKind::Track => self.track,
        }
    }
}

impl fmt::Display for TaskKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for TaskKind {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "racing" => Ok(TaskKind::Racing),
            "stabilize" => Ok(TaskKind::Stabilize),
            "track" | "tracking" => Ok(TaskKind::Track),
            _ => Err(format!(
                "unknown task {s:?}; allowed: racing, stabilize, track"
            )),
        }
    }
}

/// Length of the observation [`observe`] writes for `kind`: the shared part + the task's own.
pub const fn obs_len(kind: TaskKind) -> usize {
    SHARED_OBS + kind.obs_dim()
}

/// Where a racing vehicle is on its track.
#[derive(Debug, Clone, PartialEq)]
pub struct RacingContext {
    pub track: Arc<Track>,
    /// Index of the next gate to pass.
    pub next: usize,
    /// Gates passed since the episode started (laps = passed / gates).
    pub passed: u32,
}

impl RacingContext {
    pub fn laps(&self) -> u32 {
        self.passed / (self.track.len().max(1) as u32)
    }
}

/// What a task adds to the vehicle state: everything its observation and reward need besides
/// the state itself.
#[derive(Debug, Clone, PartialEq)]
pub enum TaskContext {
    Racing(RacingContext),
    /// Stabilize from high speed and hover at height `z_d`, m.
    Stabilize {
        z_d: f64,
    },
    /// Track the world-frame velocity `v_d`, m/s.
    Track {
        v_d: Vector3<f64>,
    },
}

impl TaskContext {
    /// Race `track` from its first gate.
    pub fn racing(track: Arc<Track>) -> Self {
        TaskContext::Racing(RacingContext {
            track,
            next: 0,
            passed: 0,
        })
    }

    pub fn kind(&self) -> TaskKind {
        match self {
            TaskContext::Racing(_) => TaskKind::Racing,
            TaskContext::Stabilize { .. } => TaskKind::Stabilize,
            TaskContext::Track { .. } => TaskKind::Track,
        }
    }
}

fn put3(out: &mut [f32], at: usize, v: &Vector3<f64>) {
    out[at] = v.x as f32;
    out[at + 1] = v.y as f32;
    out[at + 2] = v.z as f32;
}

/// Write the observation of `state` for the task in `ctx` into `out[..obs_len(kind)]`
/// (docs/DESIGN.md §5, f32, world ENU / body FLU):
///
/// | index | value |
/// |---|---|
/// | 0..3 | p |
/// | 3..9 | R~: first two columns of R_WB, column-major (R00, R10, R20, R01, R11, R21) |
/// | 9..12 | v |
/// | 12..15 | omega_B |
/// | 15..19 | a_prev |
/// | racing 19..31 | the 4 corners of the next gate minus p (corner 0 xyz, corner 1 xyz, ...) |
/// | racing 31..43 | corners of the gate after next minus those of the next gate |
/// | stabilize 19..22, 22 | p_ddot_W (`state.acc`), z_d |
/// | track 19..22, 22..25 | v_d, p_ddot_W |
///
/// Corner order: top-left, top-right, bottom-right, bottom-left as seen flying through the
/// gate ([`Gate::corners`]). No allocation. `out` shorter than [`obs_len`] is a programming
/// error and panics.
pub fn observe(ctx: &TaskContext, state: &QuadState, a_prev: &[f32; 4], out: &mut [f32]) {
    let n = obs_len(ctx.kind());
    let out = &mut out[..n];
    let r = state.rotation();
    put3(out, 0, &state.p);
    for col in 0..2 {
        for row in 0..3 {
            out[3 + 3 * col + row] = r[(row, col)] as f32;
        }
    }
    put3(out, 9, &state.v);
    put3(out, 12, &state.omega);
    out[15..SHARED_OBS].copy_from_slice(a_prev);
    let t = &mut out[SHARED_OBS..];
    match ctx {
        TaskContext::Racing(rc) => {
            let gates = &rc.track.gates;
            if gates.is_empty() {
                t.fill(0.0);
                return;
            }
            let g1 = &gates[rc.next % gates.len()];
            let g2 = &gates[rc.track.after(rc.next % gates.len())];
            for k in 0..4 {
                put3(t, 3 * k, &(g1.corners[k] - state.p));
                put3(t, 12 + 3 * k, &(g2.corners[k] - g1.corners[k]));
            }
        }
        TaskContext::Stabilize { z_d } => {
            put3(t, 0, &state.acc);
            t[3] = *z_d as f32;
        }
        TaskContext::Track { v_d } => {
            put3(t, 0, v_d);
            put3(t, 3, &state.acc);
        }
    }
}

/// A well-mixed 64-bit seed for stream `index` of `seed` (SplitMix64 finaliser), so that
/// environments, episodes and tasks get independent random streams from one user seed.
pub fn derive_seed(seed: u64, index: u64) -> u64 {
    let mut z = seed ^ index.wrapping_add(1).wrapping_mul(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}
