//! The tasks of the paper: observations, rewards, terminations, resets, curricula, race tracks.
//! No I/O here: pure functions of the vehicle state and the task context.

use std::fmt;
use std::str::FromStr;

/// A learned task of the multi-task policy (SPEC 3-4). One-hot order is [`TaskKind::LEARNED`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum TaskKind {
    Racing,
    Stabilize,
    Track,
}

impl TaskKind {
    /// All learned tasks, in one-hot order.
    pub const LEARNED: [TaskKind; 3] = [TaskKind::Racing, TaskKind::Stabilize, TaskKind::Track];

    /// Width of the task-specific observation (SPEC 3).
    pub const fn obs_dim(self) -> usize {
        match self {
            TaskKind::Racing => 24,
            TaskKind::Stabilize => 4,
            TaskKind::Track => 6,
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
