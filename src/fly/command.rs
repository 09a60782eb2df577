//! The seam between the outside world and the control loop: operator commands (the socket of
//! `quadpilot ctl`, issue 8) and the process's own signals arrive as small `Copy` values on a
//! bounded channel that the loop drains at the start of every tick, without blocking. What the
//! loop reports back (for `ctl status`) is a [`Status`] published through a
//! [`super::latest`] triple buffer.
//!
//! A sender that finds the channel full gets the command back as an error (the operator sees
//! "busy"), so nothing ever waits on the control thread. A kill does not queue at all: it also
//! raises an atomic flag that the loop reads first thing every tick, so it cannot be lost
//! behind a full queue.

use crate::tasks::TaskKind;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{sync_channel, Receiver, SyncSender, TrySendError};
use std::sync::Arc;

/// A request to the control loop.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Command {
    /// Switch the task the policy flies (its context starts afresh: next gate 0, current z_d
    /// and v_d kept).
    Task(TaskKind),
    /// Hold position with the classical controller (not a fault; `Resume` undoes it).
    Hover,
    /// Land with the classical controller, then disarm.
    Land,
    /// Stop the motors now (force disarm, even in flight).
    Kill,
    /// Give control back to the policy after a hover/land request or a cleared failsafe.
    Resume,
    /// Track task's reference velocity, world ENU, m/s.
    Velocity([f64; 3]),
    /// Stabilize task's target height, world ENU z, m.
    Height(f64),
    /// SIGINT/SIGTERM: hover, land, disarm, exit.
    Shutdown,
}

/// Where commands come from (all senders are equal; the loop sees one stream).
#[derive(Clone)]
pub struct CommandSender {
    tx: SyncSender<Command>,
    kill: Arc<AtomicBool>,
}

impl CommandSender {
    /// Queue `c`; `Err(c)` if the loop's queue is full or the loop has ended. A kill is also
    /// latched in the kill flag, so it takes effect even when this returns `Err`.
    pub fn send(&self, c: Command) -> Result<(), Command> {
        if c == Command::Kill {
            self.kill.store(true, Ordering::Release);
        }
        self.tx.try_send(c).map_err(|e| match e {
            TrySendError::Full(c) | TrySendError::Disconnected(c) => c,
        })
    }
}

/// The loop's end: drained every tick.
pub struct CommandReceiver {
    rx: Receiver<Command>,
    kill: Arc<AtomicBool>,
}

impl CommandReceiver {
    /// The next queued command, if any. Never blocks.
    pub fn next(&self) -> Option<Command> {
        self.rx.try_recv().ok()
    }

    /// A kill was requested (latched; never cleared).
    pub fn killed(&self) -> bool {
        self.kill.load(Ordering::Acquire)
    }
}

/// A command channel holding at most `capacity` queued commands.
pub fn channel(capacity: usize) -> (CommandSender, CommandReceiver) {
    let (tx, rx) = sync_channel(capacity.max(1));
    let kill = Arc::new(AtomicBool::new(false));
    (
        CommandSender {
            tx,
            kill: kill.clone(),
        },
        CommandReceiver { rx, kill },
    )
}

/// What the loop publishes every tick for `quadpilot ctl status` and the operator socket.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Status {
    /// Flight time of the tick, s.
    pub t: f64,
    pub task: TaskKind,
    pub phase: &'static str,
    pub authority: &'static str,
    /// The failsafe (or operator request) in force, if any.
    pub reason: Option<crate::fly::safety::Reason>,
    pub armed: bool,
    pub autopilot_mode: &'static str,
    /// Measured tick rate over the last second, Hz.
    pub loop_rate_hz: f64,
    /// Newest state-arrival-to-setpoint latency, µs.
    pub last_latency_us: f64,
    pub position: [f64; 3],
    /// The flight has ended (the loop exits).
    pub done: bool,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_full_queue_hands_the_command_back() {
        let (tx, rx) = channel(2);
        tx.send(Command::Hover).unwrap();
        tx.send(Command::Height(3.0)).unwrap();
        assert!(!rx.killed());
        assert_eq!(tx.send(Command::Kill), Err(Command::Kill));
        assert!(rx.killed(), "a kill gets through a full queue");
        assert_eq!(rx.next(), Some(Command::Hover));
        assert_eq!(rx.next(), Some(Command::Height(3.0)));
        assert_eq!(rx.next(), None);
        tx.send(Command::Kill).unwrap();
        assert_eq!(rx.next(), Some(Command::Kill));
    }
}
