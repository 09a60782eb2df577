//! The seam between the outside world and the control loop: operator commands (the socket of
//! `quadpilot ctl`, issue 8) and the process's own signals arrive as small `Copy` values on a
//! bounded channel that the loop drains at the start of every tick, without blocking. What the
//! loop reports back (for `ctl status`) is a [`Status`] published through a
//! [`super::latest`] triple buffer. This module and [`super::latest`] are the operator's
//! contract with the control loop (`fly` uses them; they use nothing of `fly`).
//!
//! A sender that finds the channel full gets the command back as an error (the operator sees
//! "busy"), so nothing ever waits on the control thread. A kill does not queue at all: it also
//! raises an atomic flag that the loop reads first thing every tick, so it cannot be lost
//! behind a full queue.
//!
//! Every command travels with who sent it ([`Caller`]: the operator socket's peer credentials,
//! a signal, or the in-process API) and an optional short reason, both inline so the loop logs
//! them without allocating.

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
    /// Switch to racing with gate `n` (0-based index into the track) as the next gate.
    RaceFrom(u16),
    /// SIGINT/SIGTERM: hover, land, disarm, exit.
    Shutdown,
}

/// Who sent a command (logged with it).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Caller {
    /// The in-process API (the daemon's `Daemon::send`).
    Process,
    /// SIGINT / SIGTERM.
    Signal,
    /// A client of the operator socket, by its peer credentials (SO_PEERCRED).
    Peer { uid: u32, gid: u32, pid: i32 },
}

impl std::fmt::Display for Caller {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Caller::Process => f.write_str("in-process"),
            Caller::Signal => f.write_str("signal"),
            Caller::Peer { uid, gid, pid } => write!(f, "uid {uid} gid {gid} pid {pid}"),
        }
    }
}

/// Longest reason a command carries, bytes (longer ones are cut at a char boundary).
pub const NOTE_BYTES: usize = 64;

/// A short text kept inline, so a command stays `Copy` and the loop never allocates for it.
#[derive(Clone, Copy, PartialEq, Eq)]
pub struct Note {
    bytes: [u8; NOTE_BYTES],
    len: u8,
}

impl Note {
    pub const EMPTY: Note = Note {
        bytes: [0; NOTE_BYTES],
        len: 0,
    };

    /// `s`, cut to [`NOTE_BYTES`] at a char boundary.
    pub fn new(s: &str) -> Note {
        let mut end = s.len().min(NOTE_BYTES);
        while !s.is_char_boundary(end) {
            end -= 1;
        }
        let mut n = Note::EMPTY;
        n.bytes[..end].copy_from_slice(&s.as_bytes()[..end]);
        n.len = end as u8;
        n
    }

    pub fn as_str(&self) -> &str {
        // Always cut at a char boundary of a `&str`, so valid UTF-8.
        std::str::from_utf8(&self.bytes[..self.len as usize]).unwrap_or("")
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }
}

impl std::fmt::Debug for Note {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{:?}", self.as_str())
    }
}

/// A command as the loop receives it: what, from whom, why.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Envelope {
    pub command: Command,
    pub caller: Caller,
    pub reason: Note,
}

/// Where commands come from (all senders are equal; the loop sees one stream).
#[derive(Clone)]
pub struct CommandSender {
    tx: SyncSender<Envelope>,
    kill: Arc<AtomicBool>,
}

impl CommandSender {
    /// Queue `c` from the in-process API; `Err(c)` if the loop's queue is full or the loop has
    /// ended. A kill is also latched in the kill flag, so it takes effect even when this
    /// returns `Err`.
    pub fn send(&self, c: Command) -> Result<(), Command> {
        self.send_from(c, Caller::Process, Note::EMPTY)
    }

    /// [`Self::send`] with the caller and reason the loop logs.
    pub fn send_from(&self, c: Command, caller: Caller, reason: Note) -> Result<(), Command> {
        if c == Command::Kill {
            self.kill.store(true, Ordering::Release);
        }
        let e = Envelope {
            command: c,
            caller,
            reason,
        };
        self.tx.try_send(e).map_err(|e| match e {
            TrySendError::Full(e) | TrySendError::Disconnected(e) => e.command,
        })
    }
}

/// The loop's end: drained every tick.
pub struct CommandReceiver {
    rx: Receiver<Envelope>,
    kill: Arc<AtomicBool>,
}

impl CommandReceiver {
    /// The next queued command, if any. Never blocks.
    pub fn next(&self) -> Option<Envelope> {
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

/// Why the safety gate (`fly::safety`) took control away from the policy; [`Status`] carries
/// it to the operator, whose `status` shows its text.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Reason {
    OperatorKill,
    AutopilotLinkLost {
        age_s: f64,
    },
    StateStale {
        age_s: f64,
    },
    StateNonFinite,
    ActionNonFinite,
    DeadlineOverrun {
        consecutive: u32,
    },
    Geofence {
        position: [f64; 3],
    },
    Tilt {
        tilt_deg: f64,
    },
    /// The operator asked for hover or land (not a fault).
    OperatorRequest,
    /// The autopilot left the offboard mode by itself (a pilot's switch, its own failsafe).
    AutopilotTookOver {
        mode: &'static str,
    },
}

impl std::fmt::Display for Reason {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Reason::OperatorKill => write!(f, "operator kill"),
            Reason::AutopilotLinkLost { age_s } => {
                write!(f, "autopilot link lost: nothing from it for {age_s:.2} s")
            }
            Reason::StateStale { age_s } => {
                write!(f, "state stale: newest sample {age_s:.3} s old")
            }
            Reason::StateNonFinite => write!(f, "state not finite"),
            Reason::ActionNonFinite => write!(f, "policy output not finite"),
            Reason::DeadlineOverrun { consecutive } => {
                write!(f, "control deadline overrun {consecutive} ticks in a row")
            }
            Reason::Geofence { position: p } => write!(
                f,
                "geofence breach at ({:.2}, {:.2}, {:.2}) m ENU",
                p[0], p[1], p[2]
            ),
            Reason::Tilt { tilt_deg } => write!(f, "tilt {tilt_deg:.1} deg over the limit"),
            Reason::OperatorRequest => write!(f, "operator request"),
            Reason::AutopilotTookOver { mode } => {
                write!(
                    f,
                    "the autopilot left offboard (now {mode}) and has control"
                )
            }
        }
    }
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
    pub reason: Option<Reason>,
    pub armed: bool,
    pub autopilot_mode: &'static str,
    /// Measured tick rate over the last second, Hz.
    pub loop_rate_hz: f64,
    /// Newest state-arrival-to-setpoint latency, µs.
    pub last_latency_us: f64,
    pub position: [f64; 3],
    /// Stabilize's target height z_d (world ENU z, m), kept across task switches.
    pub z_d: f64,
    /// Track's reference velocity v_d (world ENU, m/s) while the track task is selected.
    pub v_d: [f64; 3],
    /// Racing's next gate, 1-based (0 when not racing).
    pub next_gate: u16,
    /// The flight has ended (the loop exits).
    pub done: bool,
}

impl Status {
    /// What is known before the loop's first tick: flying `task`, still connecting.
    pub const fn connecting(task: TaskKind) -> Self {
        Self {
            t: 0.0,
            task,
            phase: "connecting",
            authority: "policy",
            reason: None,
            armed: false,
            autopilot_mode: "unknown",
            loop_rate_hz: 0.0,
            last_latency_us: 0.0,
            position: [0.0; 3],
            z_d: 0.0,
            v_d: [0.0; 3],
            next_gate: 0,
            done: false,
        }
    }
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
        let next = || rx.next().map(|e| e.command);
        assert_eq!(next(), Some(Command::Hover));
        assert_eq!(next(), Some(Command::Height(3.0)));
        assert_eq!(next(), None);
        let who = Caller::Peer {
            uid: 1000,
            gid: 100,
            pid: 42,
        };
        tx.send_from(Command::Kill, who, Note::new("gusts"))
            .unwrap();
        let e = rx.next().unwrap();
        assert_eq!((e.command, e.caller), (Command::Kill, who));
        assert_eq!(e.reason.as_str(), "gusts");
    }

    #[test]
    fn a_note_is_cut_at_a_char_boundary() {
        let long = "é".repeat(40); // 80 bytes
        let n = Note::new(&long);
        assert_eq!(n.as_str().len(), NOTE_BYTES);
        assert!(long.starts_with(n.as_str()));
        assert!(Note::new("").is_empty());
    }
}
