//! When the control loop ticks: absolute deadlines at the policy's rate, never drifting.
//!
//! Tick `k` is scheduled at `start + k * period` (not "period after the last tick", which would
//! accumulate every wake-up delay). The thread sleeps until shortly before the deadline and spins
//! the last stretch, because the kernel's sleep alone wakes 50-100 µs late and a loaded machine
//! later still. A tick that starts after its successor's deadline is a missed deadline: the
//! schedule skips ahead to the next deadline in the future rather than firing a burst of catch-up
//! ticks, and the miss is reported so the safety gate can count overruns.
//!
//! With [`Trigger::State`] the loop also ticks as soon as a new state sample arrives (a
//! motion-capture stream that should be acted on the moment it lands), keeping the deadline as a
//! watchdog so a silent source still produces ticks and trips the stale-state failsafe. With
//! [`Trigger::Lockstep`] (a SITL that advances one control period per setpoint) every sample
//! starts a tick at once and the watchdog runs one period after the previous tick, because there
//! wall-clock time and flight time are unrelated.

use serde::{Deserialize, Serialize};
use std::time::{Duration, Instant};

/// What starts a control tick.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Trigger {
    /// Absolute deadlines at the control rate; each tick takes the newest state.
    Clock,
    /// A tick per new state sample, at most one per `period / 2`, and a tick at the deadline
    /// if none arrived.
    State,
    /// A tick per new state sample with no minimum spacing; a tick one period after the last
    /// one if none arrived. For a lockstep simulator only.
    Lockstep,
}

/// The timing of one tick.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Tick {
    /// Tick number since start (counts skipped deadlines too, so `index * period` is time).
    pub index: u64,
    /// When it was due.
    pub scheduled: Instant,
    /// When it started.
    pub started: Instant,
    /// Deadlines skipped because the previous tick ran past them.
    pub skipped: u64,
    /// Started by a new state sample rather than by the clock.
    pub by_state: bool,
}

impl Tick {
    /// How late the tick started, s (never negative).
    pub fn lateness(&self) -> f64 {
        self.started
            .saturating_duration_since(self.scheduled)
            .as_secs_f64()
    }
}

/// The schedule of the control loop.
#[derive(Debug)]
pub struct Ticker {
    start: Instant,
    period: Duration,
    spin: Duration,
    trigger: Trigger,
    next: u64,
    last_start: Option<Instant>,
}

impl Ticker {
    /// Ticks at `start + k * period`; the last `spin` before each deadline is spent spinning.
    pub fn new(start: Instant, period: Duration, spin: Duration, trigger: Trigger) -> Self {
        Self {
            start,
            period,
            spin: spin.min(period / 2),
            trigger,
            next: 0,
            last_start: None,
        }
    }

    pub fn period(&self) -> Duration {
        self.period
    }

    fn deadline(&self, k: u64) -> Instant {
        match (self.trigger, self.last_start) {
            (Trigger::Lockstep, Some(last)) => last + self.period * (k + 1 - self.next) as u32,
            _ => self.start + self.period.mul_f64(k as f64),
        }
    }

    pub fn trigger(&self) -> Trigger {
        self.trigger
    }

    /// Deadline of the tick that [`Self::wait`] will return next.
    pub fn next_deadline(&self) -> Instant {
        self.deadline(self.next)
    }

    /// Block (sleep, then spin) until the next deadline.
    pub fn wait(&mut self) -> Tick {
        self.wait_or(|| false)
    }

    /// Block until the next deadline, or (state and lockstep triggers) until `ready()` turns true
    /// (checked after every wake-up; the caller arranges to be unparked when it may have
    /// changed). The state trigger never starts two ticks less than half a period apart.
    pub fn wait_or(&mut self, ready: impl Fn() -> bool) -> Tick {
        let mut skipped = 0;
        let now = Instant::now();
        // Skip deadlines already passed by more than one period (a stall): fire once, late.
        // (Lockstep deadlines are relative to the last tick: nothing to skip.)
        while self.trigger != Trigger::Lockstep && self.deadline(self.next + 1) <= now {
            self.next += 1;
            skipped += 1;
        }
        let deadline = self.deadline(self.next);
        let earliest = match (self.trigger, self.last_start) {
            (Trigger::Clock, _) => deadline,
            (Trigger::Lockstep, _) | (Trigger::State, None) => self.start,
            (Trigger::State, Some(s)) => s + self.period / 2,
        };
        let mut by_state = false;
        loop {
            let now = Instant::now();
            if now >= deadline {
                break;
            }
            if now >= earliest && ready() {
                by_state = true;
                break;
            }
            let left = deadline - now;
            if left > self.spin {
                // park_timeout returns early on unpark (a new sample) or spuriously; both loop.
                let nap = left - self.spin;
                let nap = if now < earliest {
                    nap.min(earliest - now)
                } else {
                    nap
                };
                std::thread::park_timeout(nap);
            } else {
                std::hint::spin_loop();
            }
        }
        let started = Instant::now();
        // A state-triggered tick early in its period still takes this deadline's slot.
        let tick = Tick {
            index: self.next,
            scheduled: if by_state { started } else { deadline },
            started,
            skipped,
            by_state,
        };
        self.next += 1;
        self.last_start = Some(started);
        tick
    }

    /// The tick's work ran past the next deadline (a deadline overrun): for the lockstep
    /// trigger, took longer than a period.
    pub fn overran(&self, finished: Instant) -> bool {
        finished > self.deadline(self.next)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::atomic::{AtomicBool, Ordering};
    use std::sync::Arc;

    #[test]
    fn deadlines_are_absolute_and_do_not_drift() {
        let period = Duration::from_millis(2);
        let start = Instant::now();
        let mut t = Ticker::new(start, period, Duration::from_micros(200), Trigger::Clock);
        let mut next_index = 0;
        for _ in 0..50 {
            let tick = t.wait();
            // A wake-up later than a whole period (a loaded host) skips ticks instead of
            // bursting; either way every deadline is the start plus a whole number of periods.
            assert_eq!(tick.index, next_index + tick.skipped, "{tick:?}");
            assert_eq!(
                tick.scheduled - start,
                period * tick.index as u32,
                "{tick:?}"
            );
            assert!(tick.started >= tick.scheduled);
            next_index = tick.index + 1;
        }
    }

    #[test]
    fn a_stall_skips_ahead_instead_of_bursting() {
        let period = Duration::from_millis(5);
        let mut t = Ticker::new(Instant::now(), period, Duration::ZERO, Trigger::Clock);
        t.wait();
        std::thread::sleep(Duration::from_millis(23));
        assert!(t.overran(Instant::now()));
        let tick = t.wait();
        assert!(tick.skipped >= 3, "{tick:?}");
        let next = t.wait();
        assert_eq!(next.skipped, 0);
        assert_eq!(next.index, tick.index + 1);
    }

    #[test]
    fn a_new_sample_starts_the_tick_early() {
        let period = Duration::from_millis(200);
        let mut t = Ticker::new(Instant::now(), period, Duration::ZERO, Trigger::State);
        t.wait();
        let flag = Arc::new(AtomicBool::new(false));
        let f = flag.clone();
        let me = std::thread::current();
        let start = Instant::now();
        let poker = std::thread::spawn(move || {
            std::thread::sleep(Duration::from_millis(120));
            f.store(true, Ordering::Release);
            me.unpark();
        });
        let tick = t.wait_or(|| flag.load(Ordering::Acquire));
        poker.join().unwrap();
        assert!(tick.by_state);
        let waited = start.elapsed();
        assert!(waited >= Duration::from_millis(100), "{waited:?}");
        assert!(waited < Duration::from_millis(190), "{waited:?}");
    }

    #[test]
    fn the_clock_trigger_ignores_samples_and_lockstep_ticks_back_to_back() {
        let period = Duration::from_millis(50);
        let mut t = Ticker::new(Instant::now(), period, Duration::ZERO, Trigger::Clock);
        t.wait();
        let tick = t.wait_or(|| true);
        assert!(!tick.by_state);
        let mut t = Ticker::new(Instant::now(), period, Duration::ZERO, Trigger::Lockstep);
        t.wait();
        let start = Instant::now();
        for _ in 0..20 {
            assert!(t.wait_or(|| true).by_state);
        }
        assert!(
            start.elapsed() < period,
            "lockstep ticks do not wait for the clock"
        );
        // and a silent source still gets a watchdog tick one period after the last
        let before = Instant::now();
        let tick = t.wait_or(|| false);
        assert!(!tick.by_state);
        assert!(before.elapsed() >= period * 9 / 10);
    }
}
