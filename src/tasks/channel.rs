//! The setpoint channel between a policy and the vehicle in training: a delay of whole control
//! steps and lost setpoints, drawn per episode (`tasks.toml` `[training_link]`, whose
//! [`TrainingLinkConfig`] lives here with its checks).
//!
//! In flight the loop's latency (state telemetry to the companion computer, inference, the
//! setpoint back to the autopilot) and the radio's losses are real; a policy trained on a
//! perfect link oscillates at 30 ms each way (docs/RESULTS.md). The channel models the whole
//! round trip as one delay on the action, which for a memoryless policy is the same closed loop
//! as the same total split between observation and action. A lost setpoint leaves the vehicle
//! on the last one it received, as PX4 and ArduPilot do with SET_ATTITUDE_TARGET.
//!
//! The policy's own output stays what the task sees: its a_prev and the action-change reward
//! are the commanded action, as in `fly`, which only knows what it sent.

use super::TaskKind;
use crate::config::{Checker, Validate};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};

/// Most control steps of delay a channel can hold.
pub const MAX_DELAY_STEPS: u32 = 8;
const RING: usize = MAX_DELAY_STEPS as usize + 1;

/// Training only: the setpoint channel between policy and vehicle (this module's [`CommandChannel`]). A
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
    /// `[training_link.share_by_task]`: a task's own share in place of `share` (only tasks in
    /// `tasks`); absent: `share` for every one of them.
    #[serde(default, skip_serializing_if = "ShareByTask::is_empty")]
    pub share_by_task: ShareByTask,
    pub delay_steps: [u32; 2],
    pub hold_probability: f64,
    /// The degradation grows from `delay_steps[0]` and no loss to the above over this run's
    /// first this many samples (as `[randomisation] widen_over`): at a fraction s of it the
    /// delay is drawn up to `delay_steps[0] + round(s (high - low))` and a setpoint is lost
    /// with s x `hold_probability`. Absent: as configured from the start.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub widen_over: Option<String>,
}

/// Per-task shares of the degraded link (`[training_link.share_by_task]`), each overriding
/// `share` for its task.
pub type ShareByTask = super::PerTaskOverride;

impl TrainingLinkConfig {
    /// The share of `task`'s episodes that fly the degraded link.
    pub fn share_of(&self, task: TaskKind) -> f64 {
        if self.tasks.contains(&task) {
            self.share_by_task.get(task).unwrap_or(self.share)
        } else {
            0.0
        }
    }
}

/// The training link's delay and lost setpoints.
impl Validate for TrainingLinkConfig {
    fn validate(&self, c: &mut Checker, p: &str) {
        c.range(p, "share", self.share, 0.0, 1.0);
        for task in TaskKind::LEARNED {
            let Some(v) = self.share_by_task.get(task) else {
                continue;
            };
            let key = format!("share_by_task.{task}");
            c.range(p, &key, v, 0.0, 1.0);
            if !self.tasks.contains(&task) {
                c.fail(
                    p,
                    &key,
                    format!(
                        "{task} is not in training_link.tasks [{}]; allowed: a share for a task the link degrades",
                        self.tasks.iter().map(|t| t.to_string()).collect::<Vec<_>>().join(", ")
                    ),
                );
            }
        }
        let max = MAX_DELAY_STEPS as u64;
        for (i, d) in self.delay_steps.iter().enumerate() {
            c.range_u(p, &format!("delay_steps[{i}]"), *d as u64, 0, max);
        }
        if self.delay_steps[0] > self.delay_steps[1] {
            c.fail(
                p,
                "delay_steps",
                format!(
                    "{:?} is not [low, high]; allowed: low <= high",
                    self.delay_steps
                ),
            );
        }
        c.range(p, "hold_probability", self.hold_probability, 0.0, 0.9);
        if let Some(Err(e)) = self.widen_over.as_deref().map(crate::config::parse_samples) {
            c.fail(p, "widen_over", e);
        }
    }
}

/// One environment's channel: the actions sent, the one the vehicle flies, this episode's draw.
#[derive(Debug, Clone)]
pub struct CommandChannel {
    /// This environment's chance of a degraded episode (0 when `tasks` does not name its task).
    share: f64,
    delay_range: [u32; 2],
    loss: f64,
    widen_over: Option<String>,
    /// How far the degradation has grown (1: as configured).
    widening: f64,
    rng: StdRng,
    sent: [[f32; 4]; RING],
    head: usize,
    applied: [f32; 4],
    delay: usize,
    hold_probability: f64,
}

impl CommandChannel {
    /// The channel of an environment of `task`, perfect until the first [`Self::reset`]; its
    /// episodes are degraded as `cfg` says when `cfg.tasks` names `task`, never otherwise.
    pub fn new(cfg: &TrainingLinkConfig, task: TaskKind, seed: u64) -> Self {
        Self {
            share: cfg.share_of(task),
            delay_range: cfg.delay_steps,
            loss: cfg.hold_probability,
            widen_over: cfg.widen_over.clone(),
            widening: super::randomisation::widening(cfg.widen_over.as_deref(), 0),
            rng: StdRng::seed_from_u64(seed),
            sent: [[0.0; 4]; RING],
            head: 0,
            applied: [0.0; 4],
            delay: 0,
            hold_probability: 0.0,
        }
    }

    /// The widening at `run_samples` of this run (`widen_over`).
    pub fn set_run_samples(&mut self, run_samples: u64) {
        self.widening = super::randomisation::widening(self.widen_over.as_deref(), run_samples);
    }

    /// A new episode starting on `a_reset` (what the vehicle flies before the first action
    /// arrives): draws whether this episode's link is degraded, its delay and its loss.
    pub fn reset(&mut self, a_reset: &[f32; 4]) {
        self.sent = [*a_reset; RING];
        self.head = 0;
        self.applied = *a_reset;
        let degraded = self.share > 0.0 && self.rng.random::<f64>() < self.share;
        if degraded {
            let [lo, mut hi] = self.delay_range;
            let mut loss = self.loss;
            if self.widening < 1.0 {
                hi = lo + (self.widening * (hi - lo) as f64).round() as u32;
                loss *= self.widening;
            }
            self.delay = self.rng.random_range(lo..=hi).min(MAX_DELAY_STEPS) as usize;
            self.hold_probability = loss;
        } else {
            self.delay = 0;
            self.hold_probability = 0.0;
        }
    }

    /// Send `action`; returns the action the vehicle flies this step.
    pub fn transmit(&mut self, action: &[f32; 4]) -> [f32; 4] {
        self.head = (self.head + 1) % RING;
        self.sent[self.head] = *action;
        let arriving = self.sent[(self.head + RING - self.delay) % RING];
        if self.hold_probability == 0.0 || self.rng.random::<f64>() >= self.hold_probability {
            self.applied = arriving;
        }
        self.applied
    }

    /// This episode's delay, control steps.
    pub fn delay_steps(&self) -> u32 {
        self.delay as u32
    }

    /// This episode's chance that a setpoint is lost.
    pub fn hold_probability(&self) -> f64 {
        self.hold_probability
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::tasks::TaskKind;

    fn cfg(share: f64, delay: [u32; 2], hold: f64) -> TrainingLinkConfig {
        TrainingLinkConfig {
            tasks: TaskKind::LEARNED.to_vec(),
            share,
            share_by_task: ShareByTask::NONE,
            delay_steps: delay,
            hold_probability: hold,
            widen_over: None,
        }
    }

    #[test]
    fn a_widening_link_grows_from_the_shortest_delay_and_no_loss() {
        let mut c = cfg(1.0, [1, 5], 0.2);
        c.widen_over = Some("8M".into());
        let mut ch = CommandChannel::new(&c, TaskKind::Racing, 5);
        let longest = |ch: &mut CommandChannel| {
            (0..400)
                .map(|_| {
                    ch.reset(&[0.0; 4]);
                    (ch.delay_steps(), ch.hold_probability())
                })
                .fold((0, 0.0f64), |(d, h), (d1, h1)| (d.max(d1), h.max(h1)))
        };
        assert_eq!(longest(&mut ch), (1, 0.0));
        ch.set_run_samples(4_000_000);
        let (d, h) = longest(&mut ch);
        assert_eq!(d, 3);
        assert!((h - 0.1).abs() < 1e-12, "{h}");
        ch.set_run_samples(9_000_000);
        assert_eq!(longest(&mut ch), (5, 0.2));
    }

    #[test]
    fn a_task_the_config_does_not_name_flies_a_perfect_link() {
        let mut c = cfg(1.0, [4, 4], 0.5);
        c.tasks = vec![TaskKind::Stabilize];
        let mut racing = CommandChannel::new(&c, TaskKind::Racing, 1);
        let mut stab = CommandChannel::new(&c, TaskKind::Stabilize, 1);
        racing.reset(&[0.0; 4]);
        stab.reset(&[0.0; 4]);
        assert_eq!((racing.delay_steps(), racing.hold_probability()), (0, 0.0));
        assert_eq!((stab.delay_steps(), stab.hold_probability()), (4, 0.5));
    }

    #[test]
    fn a_perfect_channel_passes_every_action_through() {
        let mut ch = CommandChannel::new(&cfg(0.0, [3, 3], 0.5), TaskKind::Racing, 7);
        ch.reset(&[0.1; 4]);
        for k in 0..20 {
            let a = [k as f32; 4];
            assert_eq!(ch.transmit(&a), a);
        }
    }

    #[test]
    fn a_delayed_channel_flies_the_reset_action_then_each_action_delay_steps_late() {
        let mut ch = CommandChannel::new(&cfg(1.0, [3, 3], 0.0), TaskKind::Racing, 7);
        ch.reset(&[-0.5; 4]);
        assert_eq!(ch.delay_steps(), 3);
        let out: Vec<f32> = (0..8).map(|k| ch.transmit(&[k as f32; 4])[0]).collect();
        assert_eq!(out, vec![-0.5, -0.5, -0.5, 0.0, 1.0, 2.0, 3.0, 4.0]);
        // A new episode forgets the old one's actions.
        ch.reset(&[0.25; 4]);
        assert_eq!(ch.transmit(&[9.0; 4])[0], 0.25);
    }

    #[test]
    fn lost_setpoints_hold_the_last_one_at_about_the_configured_rate() {
        let mut ch = CommandChannel::new(&cfg(1.0, [0, 0], 0.2), TaskKind::Racing, 11);
        ch.reset(&[0.0; 4]);
        let n = 20_000;
        let held = (1..=n)
            .filter(|k| ch.transmit(&[*k as f32; 4])[0] != *k as f32)
            .count();
        let rate = held as f64 / n as f64;
        assert!((rate - 0.2).abs() < 0.015, "held {rate}");
    }

    #[test]
    fn the_share_of_degraded_episodes_and_the_delays_follow_the_config() {
        let mut ch = CommandChannel::new(&cfg(0.5, [1, 4], 0.1), TaskKind::Racing, 3);
        let mut degraded = 0;
        let mut seen = [false; 5];
        for _ in 0..4000 {
            ch.reset(&[0.0; 4]);
            if ch.hold_probability() > 0.0 {
                degraded += 1;
                let d = ch.delay_steps();
                assert!((1..=4).contains(&d), "delay {d}");
                seen[d as usize] = true;
            } else {
                assert_eq!(ch.delay_steps(), 0);
            }
        }
        assert!((degraded as f64 / 4000.0 - 0.5).abs() < 0.04, "{degraded}");
        assert_eq!(seen, [false, true, true, true, true]);
    }
}
