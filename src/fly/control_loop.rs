//! The control thread: ticks on absolute deadlines ([`Ticker`]), takes the newest state and
//! autopilot status from lock-free triple buffers, runs the [`Pilot`], hands the setpoint and
//! any autopilot commands to the I/O side through bounded channels (never waiting), and sends
//! the tick's record to the flight log. This is the hot path: no locks, no blocking I/O, no
//! allocation, no panics.

use super::clock::{Ticker, Trigger};
use super::pilot::{CommandReport, Ending, Inputs, Pilot, Request, Setpoint};
use super::profile::AutopilotStatus;
use crate::flightlog::TickSender;
use crate::operator::command::{CommandReceiver, Status};
use crate::operator::latest;
use crate::physics::QuadState;
use std::time::Instant;
use tokio::sync::mpsc;

/// The control thread's ends of every channel.
pub struct LoopIo {
    pub state: latest::Reader<Option<QuadState>>,
    pub autopilot: latest::Reader<AutopilotStatus>,
    pub report: latest::Reader<CommandReport>,
    pub setpoints: mpsc::Sender<Setpoint>,
    pub requests: mpsc::Sender<Request>,
    pub status: latest::Writer<Status>,
    /// The same status for the operator socket's server.
    pub operator_status: latest::Writer<Status>,
    pub commands: CommandReceiver,
    pub log: TickSender,
}

/// Counters the loop keeps about itself.
#[derive(Debug, Clone, Copy, Default)]
pub struct LoopStats {
    pub ticks: u64,
    pub skipped_deadlines: u64,
    pub overruns: u64,
    pub setpoints_dropped: u64,
    pub requests_dropped: u64,
}

/// Run the flight to its end on the calling thread; the pilot comes back for its metrics.
pub fn run(
    mut pilot: Pilot,
    mut io: LoopIo,
    mut ticker: Ticker,
    epoch: Instant,
) -> (Ending, LoopStats, Pilot) {
    io.state.wake_me();
    let period = ticker.period().as_secs_f64();
    let lockstep = ticker.trigger() == Trigger::Lockstep;
    let mut stats = LoopStats::default();
    let mut consecutive = 0u32;
    let mut rate_hz = 0.0;
    let mut last_start: Option<Instant> = None;
    loop {
        let tick = {
            let state = &io.state;
            ticker.wait_or(|| state.has_new())
        };
        if let Some(prev) = last_start {
            let dt = (tick.started - prev).as_secs_f64();
            if dt > 0.0 {
                rate_hz = if rate_hz == 0.0 {
                    1.0 / dt
                } else {
                    0.95 * rate_hz + 0.05 / dt
                };
            }
        }
        last_start = Some(tick.started);
        stats.ticks += 1;
        stats.skipped_deadlines += tick.skipped;
        let t = (tick.started - epoch).as_secs_f64();
        let (state, _) = io.state.latest();
        let (autopilot, _) = io.autopilot.latest();
        let (report, _) = io.report.latest();
        let inputs = Inputs {
            t,
            flight_t: if lockstep {
                tick.index as f64 * period
            } else {
                t
            },
            state,
            autopilot,
            report,
            consecutive_overruns: consecutive,
            lateness_us: (tick.lateness() * 1e6) as f32,
        };
        io.log.set_wall(t);
        let out = pilot.tick(&inputs, &io.commands, &mut io.log);
        if let Some(sp) = out.setpoint {
            if io.setpoints.try_send(sp).is_err() {
                stats.setpoints_dropped += 1;
            }
        }
        for r in out.requests.iter().flatten() {
            if io.requests.try_send(*r).is_err() {
                stats.requests_dropped += 1;
            }
        }
        let handed = Instant::now();
        let rec = pilot.record_mut();
        rec.compute_us = ((handed - tick.started).as_secs_f64() * 1e6) as f32;
        if let Some(s) = state {
            let handed_t = (handed - epoch).as_secs_f64();
            rec.latency_us = ((handed_t - s.t) * 1e6) as f32;
        }
        io.log.tick(rec);
        let status = pilot.status(inputs.flight_t, &autopilot, rate_hz);
        io.status.publish(status);
        io.operator_status.publish(status);
        if ticker.overran(Instant::now()) {
            consecutive = consecutive.saturating_add(1);
            stats.overruns += 1;
        } else {
            consecutive = 0;
        }
        if let Some(e) = out.ending {
            return (e, stats, pilot);
        }
    }
}
