//! `config/tasks.toml`: reward coefficients, episode lengths, terminations, reset
//! distributions and curricula of the three learned tasks, plus the two evaluation-only
//! scenarios of the classical controller (hover, land). Parsed and range-checked here; the
//! race track file it names is loaded next to it into a [`TasksConfig`].

use super::track::Track;
use super::TaskKind;
use crate::config::{self, join_key, Checker, ConfigError, Validate};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// The whole `tasks.toml`.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct TasksFile {
    pub termination: TerminationConfig,
    pub racing: RacingConfig,
    pub stabilize: StabilizeConfig,
    pub track: TrackTaskConfig,
    pub hover: HoverScenarioConfig,
    pub land: LandScenarioConfig,
    pub training_link: TrainingLinkConfig,
}

/// Training only: the setpoint channel between policy and vehicle ([`super::channel`]). A
/// `share` of the training episodes of `tasks` (drawn per episode) flies over a degraded link:
/// the action reaches the vehicle `delay_steps` control steps late (uniform in the range) and
/// each step's setpoint is lost with `hold_probability` (the vehicle keeps the last one).
/// Evaluation always flies a perfect link (the paper's protocol).
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct TrainingLinkConfig {
    /// The tasks whose episodes may fly a degraded link (the others always fly a perfect one).
    pub tasks: Vec<TaskKind>,
    pub share: f64,
    pub delay_steps: [u32; 2],
    pub hold_probability: f64,
}

/// Terminations shared by every task (each task has its own crash penalty).
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct TerminationConfig {
    pub ground_z_m: f64,
    pub max_body_rate_radps: f64,
}

#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct RacingConfig {
    /// Track file, relative to the directory of `tasks.toml` (or absolute).
    pub track_file: String,
    pub episode_s: f64,
    pub gate_opening_m: f64,
    pub gate_outer_m: f64,
    pub progress: f64,
    pub perception: f64,
    pub perception_exp: f64,
    pub action_change: f64,
    pub body_rate: f64,
    pub gate_pass: f64,
    pub crash: f64,
    /// Training only: the share of episodes that start on the track, in front of a random
    /// gate, instead of in the start box (evaluation always starts in the box, SPEC 4).
    pub track_start_share: f64,
    /// Those starts lie this far in front of the gate, m (uniform in the range), moving
    /// through it at up to `track_start_speed_mps`.
    pub track_start_distance_m: [f64; 2],
    pub track_start_speed_mps: f64,
    /// Training only: further track files (relative like `track_file`); each racing training
    /// episode flies one of `track_file` and these, uniformly. Evaluation flies `track_file`
    /// (or `eval --track`). Empty: only `track_file`.
    pub training_tracks: Vec<String>,
    /// Centring bonus on a gate pass: `gate_centre * (1 - e / (gate_opening_m / 2))`, e the
    /// pass's distance from the gate centre (not in the paper; 0 = the paper's reward).
    pub gate_centre: f64,
}

#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct StabilizeConfig {
    pub episode_s: f64,
    pub height: f64,
    pub attitude: f64,
    pub velocity: f64,
    pub body_rate: f64,
    pub action_change: f64,
    pub success: f64,
    pub crash: f64,
    /// Not in the paper: `ground_approach * max(0, -v_z) * max(0, 1 - h / ground_approach_height_m)`,
    /// h the height above the ground plane: descending fast close to the ground costs before
    /// the crash does (0 = the paper's reward).
    pub ground_approach: f64,
    pub ground_approach_height_m: f64,
    /// Not in the paper: paid every step ‖v‖ < `hover_speed_mps`, at z_d or not (0 = the
    /// paper's reward).
    pub stopped: f64,
    /// Not in the paper: `yaw_rate * |omega_B,z|` (0 = the paper's reward).
    pub yaw_rate: f64,
    /// Training only: a stabilize episode that has hovered this long without a break is
    /// truncated (bootstrapped, not a crash), so that training samples go to the recoveries
    /// rather than to long hovers; 0 = the paper's (every episode runs `episode_s`).
    /// Evaluation always runs `episode_s`.
    pub train_hover_truncate_s: f64,
    pub hover_speed_mps: f64,
    pub hover_height_tol_m: f64,
    pub z_d_range_m: [f64; 2],
    pub start_height_spread_m: f64,
    pub start_xy_m: f64,
    pub start_tilt_max_deg: f64,
    pub start_rate_max_radps: f64,
    pub fall_horizon_s: f64,
    pub fall_margin_m: f64,
    pub arena_min_m: [f64; 3],
    pub arena_max_m: [f64; 3],
    pub curriculum: GrowthCurriculum,
}

/// Initial-speed limits that grow by a factor every `every_samples` (stabilize).
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct GrowthCurriculum {
    pub start_xy_mps: f64,
    pub start_z_mps: f64,
    pub growth: f64,
    pub every_samples: u64,
    pub max_xy_mps: f64,
    pub max_z_mps: f64,
}

#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct TrackTaskConfig {
    pub episode_s: f64,
    pub velocity: f64,
    pub body_rate: f64,
    pub action_change: f64,
    pub crash: f64,
    pub start_xy_m: f64,
    pub start_z_range_m: [f64; 2],
    pub accel_walk_mps2_per_sqrt_s: f64,
    pub accel_max_xy_mps2: f64,
    pub accel_max_z_mps2: f64,
    pub reference_z_range_m: [f64; 2],
    pub arena_min_m: [f64; 3],
    pub arena_max_m: [f64; 3],
    pub curriculum: StepCurriculum,
}

/// Reference-speed limits that grow by a fixed step every `every_samples` (track).
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct StepCurriculum {
    pub start_xy_mps: f64,
    pub start_z_mps: f64,
    pub step_mps: f64,
    pub every_samples: u64,
    pub max_xy_mps: f64,
    pub max_z_mps: f64,
}

/// The classical controller's hover acceptance scenario (evaluation only).
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct HoverScenarioConfig {
    pub duration_s: f64,
    pub tolerance_m: f64,
    pub start_xy_m: f64,
    pub start_z_range_m: [f64; 2],
}

/// The classical controller's landing acceptance scenario (evaluation only).
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct LandScenarioConfig {
    pub timeout_s: f64,
    pub max_touchdown_speed_mps: f64,
    pub start_xy_m: f64,
    pub start_z_range_m: [f64; 2],
}

fn check_interval(c: &mut Checker, p: &str, key: &str, v: [f64; 2], lo: f64, hi: f64) {
    c.range_all(p, key, &v, lo, hi);
    if v[0] > v[1] {
        c.fail(
            p,
            key,
            format!(
                "[{}, {}] is empty; allowed: [low, high] with low <= high",
                v[0], v[1]
            ),
        );
    }
}

fn check_box(c: &mut Checker, p: &str, min: [f64; 3], max: [f64; 3]) {
    c.range_all(p, "arena_min_m", &min, -1e4, 1e4);
    c.range_all(p, "arena_max_m", &max, -1e4, 1e4);
    for k in 0..3 {
        if min[k] >= max[k] {
            c.fail(
                p,
                "arena_max_m",
                format!(
                    "axis {k}: max {} is not above min {}; allowed: max > min",
                    max[k], min[k]
                ),
            );
        }
    }
}

impl Validate for TasksFile {
    fn validate(&self, c: &mut Checker, prefix: &str) {
        let p = join_key(prefix, "termination");
        c.range(&p, "ground_z_m", self.termination.ground_z_m, -100.0, 100.0);
        c.range(
            &p,
            "max_body_rate_radps",
            self.termination.max_body_rate_radps,
            1.0,
            100.0,
        );

        let p = join_key(prefix, "racing");
        let r = &self.racing;
        if r.track_file.trim().is_empty() {
            c.fail(&p, "track_file", "must name a track file");
        }
        c.range(&p, "episode_s", r.episode_s, 0.1, 600.0);
        c.range(&p, "gate_opening_m", r.gate_opening_m, 0.1, 20.0);
        c.range(&p, "gate_outer_m", r.gate_outer_m, 0.1, 30.0);
        c.range(&p, "track_start_share", r.track_start_share, 0.0, 1.0);
        for (i, t) in r.training_tracks.iter().enumerate() {
            if t.trim().is_empty() {
                c.fail(
                    &p,
                    &format!("training_tracks[{i}]"),
                    "must name a track file",
                );
            }
        }
        for (i, d) in r.track_start_distance_m.iter().enumerate() {
            c.range(&p, &format!("track_start_distance_m[{i}]"), *d, 0.0, 100.0);
        }
        if r.track_start_distance_m[0] > r.track_start_distance_m[1] {
            c.fail(
                &p,
                "track_start_distance_m",
                format!(
                    "{:?} is not [low, high]; allowed: low <= high",
                    r.track_start_distance_m
                ),
            );
        }
        c.range(
            &p,
            "track_start_speed_mps",
            r.track_start_speed_mps,
            0.0,
            50.0,
        );
        if r.gate_outer_m < r.gate_opening_m {
            c.fail(
                &p,
                "gate_outer_m",
                format!(
                    "{} m is smaller than the opening {} m; allowed: >= gate_opening_m",
                    r.gate_outer_m, r.gate_opening_m
                ),
            );
        }
        for (k, v) in [
            ("progress", r.progress),
            ("perception", r.perception),
            ("perception_exp", r.perception_exp),
            ("action_change", r.action_change),
            ("body_rate", r.body_rate),
            ("gate_pass", r.gate_pass),
            ("gate_centre", r.gate_centre),
            ("crash", r.crash),
        ] {
            c.range(&p, k, v, -1e4, 1e4);
        }

        let p = join_key(prefix, "stabilize");
        let s = &self.stabilize;
        c.range(&p, "episode_s", s.episode_s, 0.1, 600.0);
        for (k, v) in [
            ("height", s.height),
            ("attitude", s.attitude),
            ("velocity", s.velocity),
            ("body_rate", s.body_rate),
            ("action_change", s.action_change),
            ("success", s.success),
            ("crash", s.crash),
            ("ground_approach", s.ground_approach),
            ("stopped", s.stopped),
            ("yaw_rate", s.yaw_rate),
        ] {
            c.range(&p, k, v, -1e4, 1e4);
        }
        c.range(
            &p,
            "ground_approach_height_m",
            s.ground_approach_height_m,
            0.01,
            100.0,
        );
        c.range(
            &p,
            "train_hover_truncate_s",
            s.train_hover_truncate_s,
            0.0,
            s.episode_s,
        );
        c.range(&p, "hover_speed_mps", s.hover_speed_mps, 0.01, 10.0);
        c.range(&p, "hover_height_tol_m", s.hover_height_tol_m, 0.01, 10.0);
        check_interval(c, &p, "z_d_range_m", s.z_d_range_m, 0.1, 1000.0);
        c.range(
            &p,
            "start_height_spread_m",
            s.start_height_spread_m,
            0.0,
            100.0,
        );
        c.range(&p, "start_xy_m", s.start_xy_m, 0.0, 1000.0);
        c.range(&p, "start_tilt_max_deg", s.start_tilt_max_deg, 0.0, 90.0);
        c.range(
            &p,
            "start_rate_max_radps",
            s.start_rate_max_radps,
            0.0,
            20.0,
        );
        c.range(&p, "fall_horizon_s", s.fall_horizon_s, 0.0, 10.0);
        c.range(&p, "fall_margin_m", s.fall_margin_m, 0.0, 100.0);
        check_box(c, &p, s.arena_min_m, s.arena_max_m);
        let q = join_key(&p, "curriculum");
        let g = &s.curriculum;
        // A growth curriculum starting at zero would stay at zero.
        c.range(&q, "start_xy_mps", g.start_xy_mps, 0.01, 100.0);
        c.range(&q, "start_z_mps", g.start_z_mps, 0.01, 100.0);
        c.range(&q, "growth", g.growth, 0.0, 10.0);
        c.range_u(&q, "every_samples", g.every_samples, 1, u64::MAX);
        c.range(&q, "max_xy_mps", g.max_xy_mps, g.start_xy_mps, 100.0);
        c.range(&q, "max_z_mps", g.max_z_mps, g.start_z_mps, 100.0);

        let p = join_key(prefix, "track");
        let t = &self.track;
        c.range(&p, "episode_s", t.episode_s, 0.1, 600.0);
        for (k, v) in [
            ("velocity", t.velocity),
            ("body_rate", t.body_rate),
            ("action_change", t.action_change),
            ("crash", t.crash),
        ] {
            c.range(&p, k, v, -1e4, 1e4);
        }
        c.range(&p, "start_xy_m", t.start_xy_m, 0.0, 1000.0);
        check_interval(c, &p, "start_z_range_m", t.start_z_range_m, 0.1, 1000.0);
        c.range(
            &p,
            "accel_walk_mps2_per_sqrt_s",
            t.accel_walk_mps2_per_sqrt_s,
            0.0,
            100.0,
        );
        c.range(&p, "accel_max_xy_mps2", t.accel_max_xy_mps2, 0.01, 100.0);
        c.range(&p, "accel_max_z_mps2", t.accel_max_z_mps2, 0.01, 100.0);
        check_interval(
            c,
            &p,
            "reference_z_range_m",
            t.reference_z_range_m,
            0.1,
            1000.0,
        );
        check_box(c, &p, t.arena_min_m, t.arena_max_m);
        let q = join_key(&p, "curriculum");
        let g = &t.curriculum;
        c.range(&q, "start_xy_mps", g.start_xy_mps, 0.0, 100.0);
        c.range(&q, "start_z_mps", g.start_z_mps, 0.0, 100.0);
        c.range(&q, "step_mps", g.step_mps, 0.0, 100.0);
        c.range_u(&q, "every_samples", g.every_samples, 1, u64::MAX);
        c.range(&q, "max_xy_mps", g.max_xy_mps, g.start_xy_mps, 100.0);
        c.range(&q, "max_z_mps", g.max_z_mps, g.start_z_mps, 100.0);

        let p = join_key(prefix, "hover");
        let h = &self.hover;
        c.range(&p, "duration_s", h.duration_s, 0.1, 3600.0);
        c.range(&p, "tolerance_m", h.tolerance_m, 0.001, 100.0);
        c.range(&p, "start_xy_m", h.start_xy_m, 0.0, 1000.0);
        check_interval(c, &p, "start_z_range_m", h.start_z_range_m, 0.1, 1000.0);

        let p = join_key(prefix, "land");
        let l = &self.land;
        c.range(&p, "timeout_s", l.timeout_s, 0.1, 3600.0);
        c.range(
            &p,
            "max_touchdown_speed_mps",
            l.max_touchdown_speed_mps,
            0.01,
            10.0,
        );
        c.range(&p, "start_xy_m", l.start_xy_m, 0.0, 1000.0);
        check_interval(c, &p, "start_z_range_m", l.start_z_range_m, 0.1, 1000.0);

        let p = join_key(prefix, "training_link");
        let k = &self.training_link;
        c.range(&p, "share", k.share, 0.0, 1.0);
        let max = super::channel::MAX_DELAY_STEPS as u64;
        for (i, d) in k.delay_steps.iter().enumerate() {
            c.range_u(&p, &format!("delay_steps[{i}]"), *d as u64, 0, max);
        }
        if k.delay_steps[0] > k.delay_steps[1] {
            c.fail(
                &p,
                "delay_steps",
                format!(
                    "{:?} is not [low, high]; allowed: low <= high",
                    k.delay_steps
                ),
            );
        }
        c.range(&p, "hold_probability", k.hold_probability, 0.0, 0.9);
    }
}

/// `tasks.toml` with its race track loaded: what every task simulation needs.
#[derive(Debug, Clone)]
pub struct TasksConfig {
    pub file: TasksFile,
    /// The track evaluation and flight fly (`racing.track_file`, or the one asked for).
    pub track: Arc<Track>,
    /// The tracks racing training episodes draw from: `track` first, then
    /// `racing.training_tracks` (only `track` when loaded by [`Self::with_track`]).
    pub training_tracks: Vec<Arc<Track>>,
    /// Where the track came from (for messages and plots).
    pub track_path: PathBuf,
}

impl TasksConfig {
    /// Length of a training episode of `task`, s (the clock truncates it there).
    pub fn episode_s(&self, task: TaskKind) -> f64 {
        match task {
            TaskKind::Racing => self.file.racing.episode_s,
            TaskKind::Stabilize => self.file.stabilize.episode_s,
            TaskKind::Track => self.file.track.episode_s,
        }
    }

    /// Load `tasks.toml` and the track it names (relative to the file's directory).
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        let file: TasksFile = config::load(path)?;
        let dir = path.parent().unwrap_or(Path::new("."));
        let track_path = dir.join(&file.racing.track_file);
        let extra: Vec<PathBuf> = file
            .racing
            .training_tracks
            .iter()
            .map(|t| dir.join(t))
            .collect();
        let mut cfg = Self::with_track(file, &track_path)?;
        for p in &extra {
            let t = Track::load(
                p,
                cfg.file.racing.gate_opening_m,
                cfg.file.racing.gate_outer_m,
            )?;
            cfg.training_tracks.push(Arc::new(t));
        }
        Ok(cfg)
    }

    /// `config/tasks.toml` from the default config directory.
    pub fn load_default() -> Result<Self, ConfigError> {
        Self::load(&config::default_config_dir().join("tasks.toml"))
    }

    /// `file` flying the track in `track_path` instead of the one it names.
    pub fn with_track(file: TasksFile, track_path: &Path) -> Result<Self, ConfigError> {
        let track = Track::load(
            track_path,
            file.racing.gate_opening_m,
            file.racing.gate_outer_m,
        )?;
        let track = Arc::new(track);
        Ok(Self {
            file,
            training_tracks: vec![track.clone()],
            track,
            track_path: track_path.to_path_buf(),
        })
    }
}
