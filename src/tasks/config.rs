//! `config/tasks.toml`: reward coefficients, episode lengths, terminations, reset
//! distributions and curricula of the three learned tasks, plus the two evaluation-only
//! scenarios of the classical controller (hover, land). Parsed and range-checked here; the
//! race track file it names is loaded next to it into a [`TasksConfig`].

pub use super::channel::{ShareByTask, TrainingLinkConfig};
pub use super::randomisation::RandomisationConfig;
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
    pub randomisation: RandomisationConfig,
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
    /// gate, instead of in the start box (evaluation always starts in the box, docs/DESIGN.md
    /// §7.2).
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
        self.termination
            .validate(c, &join_key(prefix, "termination"));
        self.racing.validate(c, &join_key(prefix, "racing"));
        self.stabilize.validate(c, &join_key(prefix, "stabilize"));
        self.track.validate(c, &join_key(prefix, "track"));
        self.hover.validate(c, &join_key(prefix, "hover"));
        self.land.validate(c, &join_key(prefix, "land"));
        self.training_link
            .validate(c, &join_key(prefix, "training_link"));
        self.randomisation
            .validate(c, &join_key(prefix, "randomisation"));
    }
}

/// The terminations every task shares.
impl Validate for TerminationConfig {
    fn validate(&self, c: &mut Checker, p: &str) {
        c.range(p, "ground_z_m", self.ground_z_m, -100.0, 100.0);
        c.range(
            p,
            "max_body_rate_radps",
            self.max_body_rate_radps,
            1.0,
            100.0,
        );
    }
}

/// Racing: the track files, start distributions, gate sizes and reward terms.
impl Validate for RacingConfig {
    fn validate(&self, c: &mut Checker, p: &str) {
        if self.track_file.trim().is_empty() {
            c.fail(p, "track_file", "must name a track file");
        }
        c.range(p, "episode_s", self.episode_s, 0.1, 600.0);
        c.range(p, "gate_opening_m", self.gate_opening_m, 0.1, 20.0);
        c.range(p, "gate_outer_m", self.gate_outer_m, 0.1, 30.0);
        c.range(p, "track_start_share", self.track_start_share, 0.0, 1.0);
        for (i, t) in self.training_tracks.iter().enumerate() {
            if t.trim().is_empty() {
                c.fail(
                    p,
                    &format!("training_tracks[{i}]"),
                    "must name a track file",
                );
            }
        }
        for (i, d) in self.track_start_distance_m.iter().enumerate() {
            c.range(p, &format!("track_start_distance_m[{i}]"), *d, 0.0, 100.0);
        }
        if self.track_start_distance_m[0] > self.track_start_distance_m[1] {
            c.fail(
                p,
                "track_start_distance_m",
                format!(
                    "{:?} is not [low, high]; allowed: low <= high",
                    self.track_start_distance_m
                ),
            );
        }
        c.range(
            p,
            "track_start_speed_mps",
            self.track_start_speed_mps,
            0.0,
            50.0,
        );
        if self.gate_outer_m < self.gate_opening_m {
            c.fail(
                p,
                "gate_outer_m",
                format!(
                    "{} m is smaller than the opening {} m; allowed: >= gate_opening_m",
                    self.gate_outer_m, self.gate_opening_m
                ),
            );
        }
        for (k, v) in [
            ("progress", self.progress),
            ("perception", self.perception),
            ("perception_exp", self.perception_exp),
            ("action_change", self.action_change),
            ("body_rate", self.body_rate),
            ("gate_pass", self.gate_pass),
            ("gate_centre", self.gate_centre),
            ("crash", self.crash),
        ] {
            c.range(p, k, v, -1e4, 1e4);
        }
    }
}

/// Stabilize: reward terms, hover judgement, start distribution, arena and curriculum.
impl Validate for StabilizeConfig {
    fn validate(&self, c: &mut Checker, p: &str) {
        c.range(p, "episode_s", self.episode_s, 0.1, 600.0);
        for (k, v) in [
            ("height", self.height),
            ("attitude", self.attitude),
            ("velocity", self.velocity),
            ("body_rate", self.body_rate),
            ("action_change", self.action_change),
            ("success", self.success),
            ("crash", self.crash),
            ("ground_approach", self.ground_approach),
            ("stopped", self.stopped),
            ("yaw_rate", self.yaw_rate),
        ] {
            c.range(p, k, v, -1e4, 1e4);
        }
        c.range(
            p,
            "ground_approach_height_m",
            self.ground_approach_height_m,
            0.01,
            100.0,
        );
        c.range(
            p,
            "train_hover_truncate_s",
            self.train_hover_truncate_s,
            0.0,
            self.episode_s,
        );
        c.range(p, "hover_speed_mps", self.hover_speed_mps, 0.01, 10.0);
        c.range(p, "hover_height_tol_m", self.hover_height_tol_m, 0.01, 10.0);
        check_interval(c, p, "z_d_range_m", self.z_d_range_m, 0.1, 1000.0);
        c.range(
            p,
            "start_height_spread_m",
            self.start_height_spread_m,
            0.0,
            100.0,
        );
        c.range(p, "start_xy_m", self.start_xy_m, 0.0, 1000.0);
        c.range(p, "start_tilt_max_deg", self.start_tilt_max_deg, 0.0, 90.0);
        c.range(
            p,
            "start_rate_max_radps",
            self.start_rate_max_radps,
            0.0,
            20.0,
        );
        c.range(p, "fall_horizon_s", self.fall_horizon_s, 0.0, 10.0);
        c.range(p, "fall_margin_m", self.fall_margin_m, 0.0, 100.0);
        check_box(c, p, self.arena_min_m, self.arena_max_m);
        self.curriculum.validate(c, &join_key(p, "curriculum"));
    }
}

/// Stabilize's curriculum.
impl Validate for GrowthCurriculum {
    fn validate(&self, c: &mut Checker, p: &str) {
        // A growth curriculum starting at zero would stay at zero.
        c.range(p, "start_xy_mps", self.start_xy_mps, 0.01, 100.0);
        c.range(p, "start_z_mps", self.start_z_mps, 0.01, 100.0);
        c.range(p, "growth", self.growth, 0.0, 10.0);
        c.range_u(p, "every_samples", self.every_samples, 1, u64::MAX);
        c.range(p, "max_xy_mps", self.max_xy_mps, self.start_xy_mps, 100.0);
        c.range(p, "max_z_mps", self.max_z_mps, self.start_z_mps, 100.0);
    }
}

/// Track: reward terms, start and reference distributions, arena and curriculum.
impl Validate for TrackTaskConfig {
    fn validate(&self, c: &mut Checker, p: &str) {
        c.range(p, "episode_s", self.episode_s, 0.1, 600.0);
        for (k, v) in [
            ("velocity", self.velocity),
            ("body_rate", self.body_rate),
            ("action_change", self.action_change),
            ("crash", self.crash),
        ] {
            c.range(p, k, v, -1e4, 1e4);
        }
        c.range(p, "start_xy_m", self.start_xy_m, 0.0, 1000.0);
        check_interval(c, p, "start_z_range_m", self.start_z_range_m, 0.1, 1000.0);
        c.range(
            p,
            "accel_walk_mps2_per_sqrt_s",
            self.accel_walk_mps2_per_sqrt_s,
            0.0,
            100.0,
        );
        c.range(p, "accel_max_xy_mps2", self.accel_max_xy_mps2, 0.01, 100.0);
        c.range(p, "accel_max_z_mps2", self.accel_max_z_mps2, 0.01, 100.0);
        check_interval(
            c,
            p,
            "reference_z_range_m",
            self.reference_z_range_m,
            0.1,
            1000.0,
        );
        check_box(c, p, self.arena_min_m, self.arena_max_m);
        self.curriculum.validate(c, &join_key(p, "curriculum"));
    }
}

/// Track's curriculum.
impl Validate for StepCurriculum {
    fn validate(&self, c: &mut Checker, p: &str) {
        c.range(p, "start_xy_mps", self.start_xy_mps, 0.0, 100.0);
        c.range(p, "start_z_mps", self.start_z_mps, 0.0, 100.0);
        c.range(p, "step_mps", self.step_mps, 0.0, 100.0);
        c.range_u(p, "every_samples", self.every_samples, 1, u64::MAX);
        c.range(p, "max_xy_mps", self.max_xy_mps, self.start_xy_mps, 100.0);
        c.range(p, "max_z_mps", self.max_z_mps, self.start_z_mps, 100.0);
    }
}

/// The classical controller's hover scenario.
impl Validate for HoverScenarioConfig {
    fn validate(&self, c: &mut Checker, p: &str) {
        c.range(p, "duration_s", self.duration_s, 0.1, 3600.0);
        c.range(p, "tolerance_m", self.tolerance_m, 0.001, 100.0);
        c.range(p, "start_xy_m", self.start_xy_m, 0.0, 1000.0);
        check_interval(c, p, "start_z_range_m", self.start_z_range_m, 0.1, 1000.0);
    }
}

/// The classical controller's land scenario.
impl Validate for LandScenarioConfig {
    fn validate(&self, c: &mut Checker, p: &str) {
        c.range(p, "timeout_s", self.timeout_s, 0.1, 3600.0);
        c.range(
            p,
            "max_touchdown_speed_mps",
            self.max_touchdown_speed_mps,
            0.01,
            10.0,
        );
        c.range(p, "start_xy_m", self.start_xy_m, 0.0, 1000.0);
        check_interval(c, p, "start_z_range_m", self.start_z_range_m, 0.1, 1000.0);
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

#[cfg(test)]
mod tests {
    use super::*;

    fn shipped() -> TasksFile {
        let path = config::default_config_dir().join("tasks.toml");
        let text = std::fs::read_to_string(&path).unwrap();
        config::parse(&path, &text).unwrap()
    }

    /// The first problem's dotted key, as `config::load` reports it.
    fn first_error(f: &TasksFile) -> Option<String> {
        let mut c = Checker::new();
        f.validate(&mut c, "");
        c.into_result(Path::new("tasks.toml")).err().map(|e| e.key)
    }

    #[test]
    fn each_section_reports_its_own_dotted_key() {
        assert_eq!(first_error(&shipped()), None);
        let mut f = shipped();
        f.stabilize.curriculum.growth = 20.0;
        assert_eq!(
            first_error(&f).as_deref(),
            Some("stabilize.curriculum.growth")
        );
        let mut f = shipped();
        f.track.curriculum.max_z_mps = f.track.curriculum.start_z_mps - 1.0;
        assert_eq!(
            first_error(&f).as_deref(),
            Some("track.curriculum.max_z_mps")
        );
        let mut f = shipped();
        f.training_link.delay_steps = [2, 1];
        assert_eq!(
            first_error(&f).as_deref(),
            Some("training_link.delay_steps")
        );
        let mut f = shipped();
        f.racing.gate_outer_m = f.racing.gate_opening_m - 0.05;
        assert_eq!(first_error(&f).as_deref(), Some("racing.gate_outer_m"));
        // A per-task share out of [0, 1], or for a task the link does not degrade.
        let mut f = shipped();
        f.training_link.share_by_task.track = Some(1.5);
        assert_eq!(
            first_error(&f).as_deref(),
            Some("training_link.share_by_task.track")
        );
        let mut f = shipped();
        f.training_link.share_by_task.racing = Some(0.5);
        assert!(!f.training_link.tasks.contains(&super::TaskKind::Racing));
        assert_eq!(
            first_error(&f).as_deref(),
            Some("training_link.share_by_task.racing")
        );
    }

    #[test]
    fn a_share_by_task_table_parses_and_an_unknown_task_is_named() {
        let base = std::fs::read_to_string(
            Path::new(env!("CARGO_MANIFEST_DIR")).join("config/tasks.toml"),
        )
        .unwrap();
        let with =
            |table: &str| base.replace("[randomisation]", &format!("{table}\n[randomisation]"));
        let f: TasksFile =
            toml::from_str(&with("[training_link.share_by_task]\ntrack = 0.25\n")).unwrap();
        assert_eq!(f.training_link.share_by_task.track, Some(0.25));
        assert_eq!(f.training_link.share_of(super::TaskKind::Track), 0.25);
        assert_eq!(
            f.training_link.share_of(super::TaskKind::Stabilize),
            f.training_link.share
        );
        assert_eq!(f.training_link.share_of(super::TaskKind::Racing), 0.0);
        let e = toml::from_str::<TasksFile>(&with("[training_link.share_by_task]\nhover = 0.5\n"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("hover") && e.contains("track"), "{e}");
        // Absent, the file is what it was: nothing new is written back.
        let shipped: TasksFile = toml::from_str(&base).unwrap();
        assert!(shipped.training_link.share_by_task.is_empty());
        assert!(!toml::to_string(&shipped.training_link)
            .unwrap()
            .contains("share_by_task"));
    }

    #[test]
    fn sections_are_checked_in_file_order() {
        let mut f = shipped();
        f.land.timeout_s = 0.0;
        f.termination.ground_z_m = 1e3;
        assert_eq!(first_error(&f).as_deref(), Some("termination.ground_z_m"));
    }
}
