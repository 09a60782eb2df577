//! The one place a tick's flight-log record ([`TickRecord`]) is built: the tick's clocks, the
//! state it saw, the setpoint it streamed, the names of task, phase, authority and controller,
//! and, on a tick a controller flew, the observation, action and thrust. The control loop adds
//! its own timings afterwards.

use super::super::profile::AutopilotStatus;
use super::Setpoint;
use crate::flightlog::TickRecord;
use crate::frames;
use crate::physics::QuadState;

/// The names a record carries.
#[derive(Debug, Clone, Copy)]
pub struct Names {
    pub task: &'static str,
    pub phase: &'static str,
    pub authority: &'static str,
    /// The controller that flew ("none" when none did).
    pub controller: &'static str,
}

/// What a controller did this tick.
#[derive(Debug, Clone, Copy)]
pub struct Control<'a> {
    /// The observation as the policy sees it (the one builder), for every controller.
    pub obs: &'a [f32],
    pub action: [f32; 4],
    /// Collective thrust of the action, N.
    pub thrust_n: f64,
    /// Time the controllers took, µs.
    pub controller_us: f64,
}

/// Everything one record is made of.
#[derive(Debug, Clone, Copy)]
pub struct RecordParts<'a> {
    /// Flight time, s.
    pub t: f64,
    /// Wall time, s since the daemon started.
    pub wall_t: f64,
    pub tick: u64,
    /// The newest state, its `t` its receive time (wall).
    pub state: Option<&'a QuadState>,
    pub setpoint: Option<&'a Setpoint>,
    pub lateness_us: f32,
    pub consecutive_overruns: u32,
    pub autopilot: &'a AutopilotStatus,
    pub names: Names,
    pub control: Option<Control<'a>>,
}

/// The record of one tick.
pub fn build(parts: &RecordParts<'_>) -> TickRecord {
    let mut r = TickRecord::EMPTY;
    r.t = parts.t;
    r.wall_t = parts.wall_t;
    r.tick = parts.tick;
    if let Some(s) = parts.state {
        r.state_t = s.t;
        r.state_age_s = parts.wall_t - s.t;
        r.p = s.p.into();
        r.q = frames::quat_to_wxyz(&s.q);
        r.v = s.v.into();
        r.omega = s.omega.into();
        r.acc = s.acc.into();
    }
    if let Some(c) = &parts.control {
        for (to, from) in r.obs.iter_mut().zip(c.obs) {
            *to = *from;
        }
        r.obs_len = c.obs.len().min(r.obs.len()) as u8;
        r.action = c.action;
        r.thrust_n = c.thrust_n;
        r.controller_us = c.controller_us as f32;
    }
    if let Some(sp) = parts.setpoint {
        r.thrust_norm = sp.thrust;
        r.rates_frd = sp.rates_frd;
    }
    r.lateness_us = parts.lateness_us;
    r.consecutive_overruns = parts.consecutive_overruns;
    r.task = parts.names.task;
    r.phase = parts.names.phase;
    r.authority = parts.names.authority;
    r.controller = parts.names.controller;
    r.armed = parts.autopilot.armed;
    r.autopilot_mode = parts.autopilot.mode_name;
    r
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::physics::Command as FcCommand;
    use nalgebra::{UnitQuaternion, Vector3};

    const NAMES: Names = Names {
        task: "racing",
        phase: "task",
        authority: "policy",
        controller: "policy",
    };

    fn parts<'a>(ap: &'a AutopilotStatus) -> RecordParts<'a> {
        RecordParts {
            t: 1.5,
            wall_t: 2.0,
            tick: 7,
            state: None,
            setpoint: None,
            lateness_us: 12.0,
            consecutive_overruns: 3,
            autopilot: ap,
            names: NAMES,
            control: None,
        }
    }

    #[test]
    fn a_tick_without_state_or_control_keeps_the_empty_fields() {
        let ap = AutopilotStatus {
            armed: true,
            mode_name: "OFFBOARD",
            ..AutopilotStatus::UNKNOWN
        };
        let r = build(&parts(&ap));
        assert_eq!((r.t, r.wall_t, r.tick), (1.5, 2.0, 7));
        assert_eq!((r.lateness_us, r.consecutive_overruns), (12.0, 3));
        assert_eq!((r.task, r.phase, r.authority), ("racing", "task", "policy"));
        assert!(r.armed);
        assert_eq!(r.autopilot_mode, "OFFBOARD");
        assert_eq!(r.state_t, TickRecord::EMPTY.state_t);
        assert_eq!(r.q, [1.0, 0.0, 0.0, 0.0]);
        assert_eq!(r.obs_len, 0);
    }

    #[test]
    fn state_setpoint_and_control_fill_their_fields() {
        let ap = AutopilotStatus::UNKNOWN;
        let mut s = QuadState::at_rest(Vector3::new(1.0, 2.0, 3.0));
        s.t = 1.75;
        s.q = UnitQuaternion::from_euler_angles(0.0, 0.0, 0.5);
        s.v = Vector3::new(0.5, 0.0, -0.5);
        let sp = Setpoint {
            cmd: FcCommand {
                thrust: 6.0,
                rates: [0.0; 3],
            },
            thrust: 0.4,
            rates_frd: [0.1, -0.2, -0.3],
            t: 1.5,
            state_t: 1.75,
        };
        let obs = [0.25f32; 9];
        let mut p = parts(&ap);
        p.state = Some(&s);
        p.setpoint = Some(&sp);
        p.control = Some(Control {
            obs: &obs,
            action: [0.1, 0.2, 0.3, 0.4],
            thrust_n: 6.0,
            controller_us: 40.0,
        });
        let r = build(&p);
        assert_eq!(r.state_t, 1.75);
        assert_eq!(r.state_age_s, 0.25);
        assert_eq!(r.p, [1.0, 2.0, 3.0]);
        assert_eq!(r.v, [0.5, 0.0, -0.5]);
        assert_eq!(r.q, frames::quat_to_wxyz(&s.q));
        assert_eq!(r.obs_len, 9);
        assert_eq!(&r.obs[..9], &obs);
        assert_eq!(r.obs[9], 0.0);
        assert_eq!(r.action, [0.1, 0.2, 0.3, 0.4]);
        assert_eq!((r.thrust_n, r.thrust_norm), (6.0, 0.4));
        assert_eq!(r.rates_frd, [0.1, -0.2, -0.3]);
        assert_eq!(r.controller_us, 40.0);
    }
}
