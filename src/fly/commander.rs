//! MAVLink commands that must be acknowledged: each COMMAND_LONG is resent (with its
//! `confirmation` counter raised, as the protocol asks) until its COMMAND_ACK arrives or the
//! attempts run out, one command in flight at a time. A refusal is reported with the autopilot's
//! most recent STATUSTEXT, because "DENIED" alone never tells an operator why PX4 would not arm.
//!
//! Pure state machine: the I/O side feeds it time, acks and status texts, and sends what
//! [`Commander::poll`] hands out.

use mavlink::dialects::common::{
    MavCmd, MavResult, MavSeverity, COMMAND_ACK_DATA, COMMAND_LONG_DATA,
};
use std::collections::VecDeque;

/// How a command ended.
#[derive(Debug, Clone, PartialEq)]
pub enum Outcome {
    Accepted {
        label: &'static str,
    },
    Refused {
        label: &'static str,
        result: MavResult,
        /// The autopilot's explanation (its last STATUSTEXT, if a recent one exists).
        text: Option<String>,
    },
    TimedOut {
        label: &'static str,
        attempts: u32,
    },
}

impl Outcome {
    pub fn label(&self) -> &'static str {
        match self {
            Outcome::Accepted { label }
            | Outcome::Refused { label, .. }
            | Outcome::TimedOut { label, .. } => label,
        }
    }

    pub fn describe(&self) -> String {
        match self {
            Outcome::Accepted { label } => format!("{label}: accepted"),
            Outcome::Refused {
                label,
                result,
                text,
            } => match text {
                Some(t) => format!("{label}: refused ({result:?}): autopilot says {t:?}"),
                None => format!("{label}: refused ({result:?})"),
            },
            Outcome::TimedOut { label, attempts } => {
                format!("{label}: no COMMAND_ACK after {attempts} attempts")
            }
        }
    }
}

#[derive(Debug, Clone)]
struct Pending {
    cmd: COMMAND_LONG_DATA,
    label: &'static str,
    attempts: u32,
    last_sent: f64,
    /// When an IN_PROGRESS ack arrived: keep waiting, do not resend, for up to
    /// [`IN_PROGRESS_TIMEOUT_S`].
    in_progress_since: Option<f64>,
}

/// How long a command the autopilot answered IN_PROGRESS may take to finish, s: then it counts
/// as unanswered (none of the daemon's commands takes more than a fraction of a second).
pub const IN_PROGRESS_TIMEOUT_S: f64 = 5.0;

/// Retry policy and the queue of commands.
#[derive(Debug, Clone)]
pub struct Commander {
    retry_s: f64,
    max_attempts: u32,
    queue: VecDeque<Pending>,
    last_text: Option<(f64, String)>,
    /// How long a STATUSTEXT stays the explanation of a refusal, s.
    text_window_s: f64,
}

impl Commander {
    pub fn new(retry_s: f64, max_attempts: u32) -> Self {
        Self {
            retry_s,
            max_attempts: max_attempts.max(1),
            queue: VecDeque::new(),
            last_text: None,
            text_window_s: 2.0,
        }
    }

    /// Queue a command behind those already waiting.
    pub fn submit(&mut self, cmd: COMMAND_LONG_DATA, label: &'static str) {
        self.queue.push_back(Pending {
            cmd,
            label,
            attempts: 0,
            last_sent: f64::NEG_INFINITY,
            in_progress_since: None,
        });
    }

    /// Drop everything queued and send `cmd` next (a kill does not wait behind a mode change).
    /// Returns the labels of the commands dropped.
    pub fn preempt(&mut self, cmd: COMMAND_LONG_DATA, label: &'static str) -> Vec<&'static str> {
        let dropped = self.queue.drain(..).map(|p| p.label).collect();
        self.submit(cmd, label);
        dropped
    }

    /// Nothing queued or in flight.
    pub fn idle(&self) -> bool {
        self.queue.is_empty()
    }

    /// The label of the command in flight, if any.
    pub fn in_flight(&self) -> Option<&'static str> {
        self.queue.front().map(|p| p.label)
    }

    /// What to send now (a first send or a resend), or a timeout to report.
    pub fn poll(&mut self, now: f64) -> (Option<COMMAND_LONG_DATA>, Option<Outcome>) {
        let Some(p) = self.queue.front_mut() else {
            return (None, None);
        };
        if let Some(since) = p.in_progress_since {
            if now - since <= IN_PROGRESS_TIMEOUT_S {
                return (None, None);
            }
            // IN_PROGRESS and then nothing: the command's outcome never came.
            return (None, self.give_up());
        }
        if now - p.last_sent < self.retry_s {
            return (None, None);
        }
        if p.attempts >= self.max_attempts {
            return (None, self.give_up());
        }
        let mut cmd = p.cmd.clone();
        cmd.confirmation = p.attempts.min(255) as u8;
        p.attempts += 1;
        p.last_sent = now;
        (Some(cmd), None)
    }

    /// The command in flight timed out: dropped, the next one goes.
    fn give_up(&mut self) -> Option<Outcome> {
        let p = self.queue.pop_front()?;
        Some(Outcome::TimedOut {
            label: p.label,
            attempts: p.attempts,
        })
    }

    /// A COMMAND_ACK arrived. Acks for other commands (or for nobody) are ignored.
    pub fn on_ack(&mut self, ack: &COMMAND_ACK_DATA, now: f64) -> Option<Outcome> {
        let p = self.queue.front_mut()?;
        if ack.command != p.cmd.command || p.attempts == 0 {
            return None;
        }
        match ack.result {
            MavResult::MAV_RESULT_ACCEPTED => {
                let p = self.queue.pop_front()?;
                Some(Outcome::Accepted { label: p.label })
            }
            MavResult::MAV_RESULT_IN_PROGRESS => {
                p.in_progress_since.get_or_insert(now);
                None
            }
            // "Try again later": resend on the normal schedule.
            MavResult::MAV_RESULT_TEMPORARILY_REJECTED => None,
            result => {
                let p = self.queue.pop_front()?;
                let text = self
                    .last_text
                    .as_ref()
                    .filter(|(t, _)| now - t <= self.text_window_s)
                    .map(|(_, s)| s.clone());
                Some(Outcome::Refused {
                    label: p.label,
                    result,
                    text,
                })
            }
        }
    }

    /// A STATUSTEXT arrived: kept to explain the next refusal when it is a warning or worse
    /// (PX4's "Arming denied: ..." and ArduPilot's "Arm: ..." are CRITICAL; an INFO such as
    /// ArduPilot SITL's "SIM Hit ground at 0.5 m/s" explains nothing).
    pub fn on_statustext(&mut self, text: &str, severity: MavSeverity, now: f64) {
        if (severity as u8) <= MavSeverity::MAV_SEVERITY_WARNING as u8 {
            self.last_text = Some((now, text.to_string()));
        }
    }

    /// The command id of the one in flight (to match acks in logs).
    pub fn in_flight_command(&self) -> Option<MavCmd> {
        self.queue.front().map(|p| p.cmd.command)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fly::profile::Profile;

    fn ack(cmd: MavCmd, result: MavResult) -> COMMAND_ACK_DATA {
        COMMAND_ACK_DATA {
            command: cmd,
            result,
            progress: 0,
            result_param2: 0,
            target_system: 255,
            target_component: 191,
        }
    }

    #[test]
    fn resends_with_rising_confirmation_until_acked() {
        let mut c = Commander::new(0.5, 5);
        c.submit(Profile::px4().arm(true, false, (1, 1)), "arm");
        let (a, _) = c.poll(0.0);
        assert_eq!(a.unwrap().confirmation, 0);
        assert_eq!(c.poll(0.2), (None, None), "not before the retry interval");
        let (b, _) = c.poll(0.6);
        assert_eq!(b.unwrap().confirmation, 1);
        let cmd = MavCmd::MAV_CMD_COMPONENT_ARM_DISARM;
        assert_eq!(
            c.on_ack(
                &ack(MavCmd::MAV_CMD_DO_SET_MODE, MavResult::MAV_RESULT_ACCEPTED),
                0.7
            ),
            None
        );
        assert_eq!(
            c.on_ack(&ack(cmd, MavResult::MAV_RESULT_ACCEPTED), 0.7),
            Some(Outcome::Accepted { label: "arm" })
        );
        assert!(c.idle());
    }

    #[test]
    fn a_refusal_carries_the_autopilots_statustext() {
        let mut c = Commander::new(0.5, 5);
        c.submit(Profile::px4().arm(true, false, (1, 1)), "arm");
        c.poll(0.0);
        c.on_statustext(
            "Arming denied: Resolve system health failures first",
            MavSeverity::MAV_SEVERITY_CRITICAL,
            0.1,
        );
        let out = c
            .on_ack(
                &ack(
                    MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
                    MavResult::MAV_RESULT_DENIED,
                ),
                0.2,
            )
            .unwrap();
        let d = out.describe();
        assert!(d.contains("refused") && d.contains("Arming denied"), "{d}");
        // An unrelated INFO just before a refusal with no text of its own explains nothing.
        c.submit(Profile::px4().arm(false, false, (1, 1)), "disarm");
        c.poll(1.0);
        c.on_statustext(
            "SIM Hit ground at 0.5 m/s",
            MavSeverity::MAV_SEVERITY_INFO,
            1.01,
        );
        let out = c
            .on_ack(
                &ack(
                    MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
                    MavResult::MAV_RESULT_FAILED,
                ),
                1.02,
            )
            .unwrap();
        assert!(
            !out.describe().contains("SIM Hit ground"),
            "{}",
            out.describe()
        );
    }

    #[test]
    fn gives_up_after_the_last_attempt_and_moves_on() {
        let mut c = Commander::new(0.1, 3);
        c.submit(
            Profile::px4().set_mode(Profile::px4().offboard_mode(), (1, 1)),
            "mode",
        );
        c.submit(Profile::px4().arm(true, false, (1, 1)), "arm");
        let mut sent = 0;
        let mut outcome = None;
        for i in 0..10 {
            let (s, o) = c.poll(i as f64 * 0.2);
            sent += s.is_some() as u32;
            if o.is_some() {
                outcome = o;
                break;
            }
        }
        assert_eq!(sent, 3);
        assert_eq!(
            outcome,
            Some(Outcome::TimedOut {
                label: "mode",
                attempts: 3
            })
        );
        assert_eq!(c.in_flight(), Some("arm"));
    }

    #[test]
    fn in_progress_waits_and_preempt_jumps_the_queue() {
        let mut c = Commander::new(0.1, 3);
        c.submit(
            Profile::px4().set_mode(Profile::px4().offboard_mode(), (1, 1)),
            "mode",
        );
        c.poll(0.0);
        c.on_ack(
            &ack(
                MavCmd::MAV_CMD_DO_SET_MODE,
                MavResult::MAV_RESULT_IN_PROGRESS,
            ),
            0.05,
        );
        assert_eq!(c.poll(1.0), (None, None), "no resend while in progress");
        let mut waiting = c.clone();
        assert_eq!(waiting.poll(5.0), (None, None));
        assert_eq!(
            waiting.poll(5.1),
            (
                None,
                Some(Outcome::TimedOut {
                    label: "mode",
                    attempts: 1
                })
            ),
            "IN_PROGRESS is not forever"
        );
        let dropped = c.preempt(Profile::px4().arm(false, true, (1, 1)), "kill");
        assert_eq!(dropped, vec!["mode"]);
        let (k, _) = c.poll(1.0);
        assert_eq!(k.unwrap().param2, 21196.0);
    }
}
