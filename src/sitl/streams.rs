//! The emulator's telemetry streams and their schedule in simulated time: which messages it
//! streams (PX4's onboard-link set, `[sitl.rates]` of `config/quadpilot.toml`), at what
//! interval, and what a client changes with MAV_CMD_SET_MESSAGE_INTERVAL. Pure: no messages are
//! built here, [`super::core`] builds what [`Streams::due`] says is due.
//!
//! A stream is due at a step when the step's time has reached its next send time; it is sent
//! at most once per step, so an interval shorter than the step interval means "every step"
//! (lockstep: every control period, 20 ms; realtime: every step of [`realtime_step`]). After a
//! late step the schedule restarts from now rather than sending a catch-up burst.
//!
//! Lockstep exceptions (see the module docs of [`super`]): SYSTEM_TIME ends every step's burst
//! whatever its interval (it is the lockstep client's clock), so it is not scheduled here; and
//! ODOMETRY goes out in every burst until a client sets its interval, so a lockstep client that
//! never asked for a rate still gets the state of every step it pays for with a setpoint.
//!
//! The ArduPilot profile streams as ArduCopter does on a serial port whose stream-rate
//! parameters are 0 (checked on ArduCopter's SITL): nothing but HEARTBEAT and a TIMESYNC every
//! 10 s until a client asks, by SET_MESSAGE_INTERVAL for one message or REQUEST_DATA_STREAM for
//! a stream group, which sets every message of the group to the group's rate (over any interval
//! set before). It has no ODOMETRY. `[sitl.rates]` are PX4's defaults and do not apply.

use super::settings::RatesConfig;
use crate::link::mavlink::modes::AutopilotKind;
use mavlink::dialects::common::*;
use mavlink::MessageData;

/// Telemetry the emulator streams, in the order a step's burst carries them.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StreamKind {
    Heartbeat,
    SysStatus,
    ExtendedSysState,
    BatteryStatus,
    EstimatorStatus,
    Altitude,
    Timesync,
    Attitude,
    AttitudeQuaternion,
    LocalPositionNed,
    HighresImu,
    Odometry,
    SystemTime,
}

impl StreamKind {
    pub const ALL: [StreamKind; 13] = [
        StreamKind::Heartbeat,
        StreamKind::SysStatus,
        StreamKind::ExtendedSysState,
        StreamKind::BatteryStatus,
        StreamKind::EstimatorStatus,
        StreamKind::Altitude,
        StreamKind::Timesync,
        StreamKind::Attitude,
        StreamKind::AttitudeQuaternion,
        StreamKind::LocalPositionNed,
        StreamKind::HighresImu,
        StreamKind::Odometry,
        StreamKind::SystemTime,
    ];

    /// The MAVLink message id.
    pub fn message_id(self) -> u32 {
        match self {
            StreamKind::Heartbeat => HEARTBEAT_DATA::ID,
            StreamKind::SysStatus => SYS_STATUS_DATA::ID,
            StreamKind::ExtendedSysState => EXTENDED_SYS_STATE_DATA::ID,
            StreamKind::BatteryStatus => BATTERY_STATUS_DATA::ID,
            StreamKind::EstimatorStatus => ESTIMATOR_STATUS_DATA::ID,
            StreamKind::Altitude => ALTITUDE_DATA::ID,
            StreamKind::Timesync => TIMESYNC_DATA::ID,
            StreamKind::Attitude => ATTITUDE_DATA::ID,
            StreamKind::AttitudeQuaternion => ATTITUDE_QUATERNION_DATA::ID,
            StreamKind::LocalPositionNed => LOCAL_POSITION_NED_DATA::ID,
            StreamKind::HighresImu => HIGHRES_IMU_DATA::ID,
            StreamKind::Odometry => ODOMETRY_DATA::ID,
            StreamKind::SystemTime => SYSTEM_TIME_DATA::ID,
        }
    }

    /// The stream that sends message `id`, if the emulator has one.
    pub fn from_message_id(id: u32) -> Option<Self> {
        Self::ALL.into_iter().find(|k| k.message_id() == id)
    }

    /// ArduPilot's stream group (REQUEST_DATA_STREAM's `req_stream_id`, its MAV<n>_ rate
    /// parameters) carrying this message, as its GCS_MAVLink_Parameters.cpp lists them; `None`
    /// for a message in no group (set only by SET_MESSAGE_INTERVAL).
    #[allow(deprecated)]
    pub fn ardupilot_group(self) -> Option<MavDataStream> {
        match self {
            StreamKind::SysStatus => Some(MavDataStream::MAV_DATA_STREAM_EXTENDED_STATUS),
            StreamKind::LocalPositionNed => Some(MavDataStream::MAV_DATA_STREAM_POSITION),
            StreamKind::Attitude => Some(MavDataStream::MAV_DATA_STREAM_EXTRA1),
            StreamKind::SystemTime | StreamKind::BatteryStatus => {
                Some(MavDataStream::MAV_DATA_STREAM_EXTRA3)
            }
            _ => None,
        }
    }

    /// State telemetry: what the downlink delay applies to (and a scenario's `drop_state`).
    pub fn is_state(self) -> bool {
        matches!(
            self,
            StreamKind::Attitude
                | StreamKind::AttitudeQuaternion
                | StreamKind::LocalPositionNed
                | StreamKind::HighresImu
                | StreamKind::Odometry
        )
    }

    /// The configured rate, Hz (0 = off).
    fn configured_hz(self, r: &RatesConfig) -> f64 {
        match self {
            StreamKind::Heartbeat => r.heartbeat_hz,
            StreamKind::SysStatus => r.sys_status_hz,
            StreamKind::ExtendedSysState => r.extended_sys_state_hz,
            StreamKind::BatteryStatus => r.battery_status_hz,
            StreamKind::EstimatorStatus => r.estimator_status_hz,
            StreamKind::Altitude => r.altitude_hz,
            StreamKind::Timesync => r.timesync_hz,
            StreamKind::Attitude => r.attitude_hz,
            StreamKind::AttitudeQuaternion => r.attitude_quaternion_hz,
            StreamKind::LocalPositionNed => r.local_position_ned_hz,
            StreamKind::HighresImu => r.highres_imu_hz,
            StreamKind::Odometry => r.odometry_hz,
            StreamKind::SystemTime => r.system_time_hz,
        }
    }
}

/// Why a SET_MESSAGE_INTERVAL was refused (PX4 answers both MAV_RESULT_FAILED).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum IntervalError {
    /// No stream of that message here (or HEARTBEAT, whose rate PX4 never changes).
    NoSuchStream,
    /// The interval is not a number.
    BadInterval,
}

#[derive(Debug, Clone, Copy)]
struct Stream {
    kind: StreamKind,
    /// From the configuration; `None` = off.
    default_period: Option<f64>,
    /// Now; `None` = off.
    period: Option<f64>,
    next_t: f64,
    /// A client set this stream's interval (SET_MESSAGE_INTERVAL, including "default").
    requested: bool,
}

/// Every stream's interval and next send time.
#[derive(Debug, Clone)]
pub struct Streams {
    list: Vec<Stream>,
    kind: AutopilotKind,
}

/// ArduCopter's own TIMESYNC, sent unasked on every link, Hz (one in 10 s on its SITL).
pub const ARDUPILOT_TIMESYNC_HZ: f64 = 0.1;

fn period_of(hz: f64) -> Option<f64> {
    (hz > 0.0 && hz.is_finite()).then(|| 1.0 / hz)
}

impl Streams {
    /// The streams of the `profile`: PX4's at `rates`, or ArduPilot's (HEARTBEAT at
    /// `rates.heartbeat_hz` and TIMESYNC, nothing else until asked).
    pub fn new(rates: &RatesConfig, profile: AutopilotKind) -> Self {
        let list = StreamKind::ALL
            .into_iter()
            .map(|kind| {
                let hz = match (profile, kind) {
                    (AutopilotKind::Px4, _) | (_, StreamKind::Heartbeat) => {
                        kind.configured_hz(rates)
                    }
                    (AutopilotKind::Ardupilot, StreamKind::Timesync) => ARDUPILOT_TIMESYNC_HZ,
                    (AutopilotKind::Ardupilot, _) => 0.0,
                };
                let p = period_of(hz);
                Stream {
                    kind,
                    default_period: p,
                    period: p,
                    next_t: 0.0,
                    requested: false,
                }
            })
            .collect();
        Self {
            list,
            kind: profile,
        }
    }

    /// Does the profile have this message at all (ArduPilot has no ODOMETRY)?
    pub fn has(&self, kind: StreamKind) -> bool {
        !(self.kind == AutopilotKind::Ardupilot && kind == StreamKind::Odometry)
    }

    /// ArduPilot's REQUEST_DATA_STREAM at simulated time `t`: every message of `group`
    /// (MAV_DATA_STREAM_ALL: of every group) at `hz`, or off when `hz` is 0 or `start` false.
    /// Returns how many of the emulator's streams the group holds.
    #[allow(deprecated)]
    pub fn request_group(&mut self, group: MavDataStream, hz: u16, start: bool, t: f64) -> usize {
        let period = (start && hz > 0).then(|| 1.0 / hz as f64);
        let mut n = 0;
        for s in &mut self.list {
            let Some(g) = s.kind.ardupilot_group() else {
                continue;
            };
            if g == group || group == MavDataStream::MAV_DATA_STREAM_ALL {
                s.period = period;
                s.requested = true;
                s.next_t = t;
                n += 1;
            }
        }
        n
    }

    fn get(&self, kind: StreamKind) -> &Stream {
        // Every kind is in the list (built from ALL).
        self.list
            .iter()
            .find(|s| s.kind == kind)
            .expect("every stream kind is scheduled")
    }

    /// MAV_CMD_SET_MESSAGE_INTERVAL at simulated time `t`: `interval_us` > 0 sets the interval,
    /// negative (PX4: below -1e-5) stops the stream, 0 restores the configured rate. A changed
    /// stream is next due at once.
    pub fn set_interval(
        &mut self,
        message_id: u32,
        interval_us: f32,
        t: f64,
    ) -> Result<(), IntervalError> {
        let kind = StreamKind::from_message_id(message_id)
            .filter(|k| self.has(*k))
            .ok_or(IntervalError::NoSuchStream)?;
        if kind == StreamKind::Heartbeat {
            return Err(IntervalError::NoSuchStream);
        }
        if !interval_us.is_finite() {
            return Err(IntervalError::BadInterval);
        }
        let s = self
            .list
            .iter_mut()
            .find(|s| s.kind == kind)
            .expect("every stream kind is scheduled");
        s.period = if interval_us < -1e-5 {
            None
        } else if interval_us > 1e-5 {
            Some(interval_us as f64 * 1e-6)
        } else {
            s.default_period
        };
        s.requested = true;
        s.next_t = t;
        Ok(())
    }

    /// The interval MAV_CMD_GET_MESSAGE_INTERVAL reports, us: -1 = off, 0 = no such stream.
    pub fn interval_us(&self, message_id: u32) -> i32 {
        match StreamKind::from_message_id(message_id).filter(|k| self.has(*k)) {
            None => 0,
            Some(k) => match self.get(k).period {
                None => -1,
                Some(p) => (p * 1e6).round().clamp(1.0, i32::MAX as f64) as i32,
            },
        }
    }

    /// The current interval of `kind`, s (`None` = off).
    pub fn period(&self, kind: StreamKind) -> Option<f64> {
        self.get(kind).period
    }

    /// Has a client set the interval of `kind`?
    pub fn requested(&self, kind: StreamKind) -> bool {
        self.get(kind).requested
    }

    /// The streams due at the step ending at `t`, in burst order, into `out` (cleared first).
    /// `lockstep` applies the two lockstep exceptions of the module docs.
    pub fn due(&mut self, t: f64, lockstep: bool, out: &mut Vec<StreamKind>) {
        out.clear();
        const EPS: f64 = 1e-9;
        for s in &mut self.list {
            if lockstep && s.kind == StreamKind::SystemTime {
                continue;
            }
            let every_step = lockstep && s.kind == StreamKind::Odometry && !s.requested;
            let Some(period) = s.period else { continue };
            let on_time = t + EPS >= s.next_t;
            if on_time {
                let mut next = s.next_t + period;
                if next <= t + EPS {
                    next = t + period;
                }
                s.next_t = next;
            }
            if on_time || every_step {
                out.push(s.kind);
            }
        }
    }
}

/// The step of the realtime clock: the control period cut into the fewest equal whole numbers
/// of physics sub-steps no longer than [`REALTIME_STEP_MAX_S`] (20 ms / 1 ms sub-steps: 5 ms),
/// so a stream can reach the 100 Hz PX4 sends ATTITUDE at (and up to 200 Hz) while the setpoint
/// still applies for whole control periods.
pub fn realtime_step(control_dt: f64, substep: f64) -> f64 {
    let n = crate::physics::substeps_per(control_dt, substep);
    let max = ((REALTIME_STEP_MAX_S / substep).round() as usize).max(1);
    let per = (1..=n.min(max))
        .rev()
        .find(|d| n.is_multiple_of(*d))
        .unwrap_or(1);
    per as f64 * substep
}

/// The longest realtime step, s.
pub const REALTIME_STEP_MAX_S: f64 = 0.005;

#[cfg(test)]
mod tests {
    use super::*;

    fn rates() -> RatesConfig {
        crate::program::ProgramFile::load_default()
            .expect("config/quadpilot.toml")
            .sitl
            .rates
    }

    /// How often each kind goes out over `steps` steps of `dt`.
    fn counts(s: &mut Streams, dt: f64, steps: usize, lockstep: bool) -> Vec<(StreamKind, usize)> {
        let mut n = vec![0usize; StreamKind::ALL.len()];
        let mut due = Vec::new();
        for k in 1..=steps {
            s.due(k as f64 * dt, lockstep, &mut due);
            for d in &due {
                n[StreamKind::ALL.iter().position(|x| x == d).unwrap()] += 1;
            }
        }
        StreamKind::ALL.into_iter().zip(n).collect()
    }

    fn count(c: &[(StreamKind, usize)], k: StreamKind) -> usize {
        c.iter().find(|(x, _)| *x == k).unwrap().1
    }

    #[test]
    fn default_rates_over_ten_seconds_in_realtime_steps() {
        let mut s = Streams::new(&rates(), AutopilotKind::Px4);
        let c = counts(&mut s, 0.005, 2000, false);
        for (k, want) in [
            (StreamKind::Attitude, 1000),
            (StreamKind::AttitudeQuaternion, 500),
            (StreamKind::HighresImu, 500),
            (StreamKind::LocalPositionNed, 300),
            (StreamKind::Odometry, 300),
            (StreamKind::Timesync, 100),
            (StreamKind::SysStatus, 50),
            (StreamKind::Heartbeat, 10),
            (StreamKind::SystemTime, 10),
        ] {
            let got = count(&c, k) as i64;
            assert!((got - want).abs() <= 1, "{k:?}: {got} in 10 s, want {want}");
        }
    }

    #[test]
    fn lockstep_caps_at_the_step_and_odometry_is_in_every_burst_until_asked() {
        let mut s = Streams::new(&rates(), AutopilotKind::Px4);
        // 100 Hz ATTITUDE at 50 Hz steps: every step, never twice in one.
        let c = counts(&mut s, 0.02, 500, true);
        assert_eq!(count(&c, StreamKind::Attitude), 500);
        assert_eq!(count(&c, StreamKind::Odometry), 500, "every burst");
        assert_eq!(
            count(&c, StreamKind::SystemTime),
            0,
            "the step marker is not a stream"
        );
        let lpn = count(&c, StreamKind::LocalPositionNed) as i64;
        assert!((lpn - 300).abs() <= 1, "30 Hz: {lpn}");
        // Asked for 10 Hz, ODOMETRY follows the rate it was given.
        s.set_interval(ODOMETRY_DATA::ID, 100_000.0, 10.0).unwrap();
        let mut due = Vec::new();
        let mut n = 0;
        for k in 1..=500 {
            s.due(10.0 + k as f64 * 0.02, true, &mut due);
            n += due.contains(&StreamKind::Odometry) as usize;
        }
        assert!((n as i64 - 100).abs() <= 1, "{n}");
    }

    #[test]
    fn set_interval_stop_default_and_refusals() {
        let mut s = Streams::new(&rates(), AutopilotKind::Px4);
        let id = HIGHRES_IMU_DATA::ID;
        s.set_interval(id, 10_000.0, 1.0).unwrap();
        assert_eq!(s.interval_us(id), 10_000);
        assert!(s.requested(StreamKind::HighresImu));
        s.set_interval(id, -1.0, 1.0).unwrap();
        assert_eq!(s.interval_us(id), -1);
        let mut due = Vec::new();
        s.due(1.5, false, &mut due);
        assert!(!due.contains(&StreamKind::HighresImu), "stopped");
        s.set_interval(id, 0.0, 2.0).unwrap();
        assert_eq!(s.interval_us(id), 20_000, "back to the configured 50 Hz");
        assert_eq!(
            s.set_interval(HEARTBEAT_DATA::ID, 100_000.0, 0.0),
            Err(IntervalError::NoSuchStream)
        );
        assert_eq!(
            s.set_interval(GLOBAL_POSITION_INT_DATA::ID, 100_000.0, 0.0),
            Err(IntervalError::NoSuchStream)
        );
        assert_eq!(
            s.set_interval(id, f32::NAN, 0.0),
            Err(IntervalError::BadInterval)
        );
        assert_eq!(s.interval_us(GLOBAL_POSITION_INT_DATA::ID), 0);
        assert_eq!(s.interval_us(u32::MAX), 0);
    }

    #[test]
    #[allow(deprecated)]
    fn ardupilot_streams_nothing_until_asked_and_groups_set_every_member() {
        let mut s = Streams::new(&rates(), AutopilotKind::Ardupilot);
        let c = counts(&mut s, 0.005, 4000, false);
        for (k, n) in c {
            let want = match k {
                StreamKind::Heartbeat => 20,
                StreamKind::Timesync => 2,
                _ => 0,
            };
            assert!((n as i64 - want).abs() <= 1, "{k:?}: {n} in 20 s unasked");
        }
        assert_eq!(
            s.set_interval(ODOMETRY_DATA::ID, 20_000.0, 0.0),
            Err(IntervalError::NoSuchStream),
            "ArduPilot has no ODOMETRY"
        );
        assert_eq!(s.interval_us(ODOMETRY_DATA::ID), 0);
        // One message by interval, then its group at 2 Hz sets it (and only its group).
        s.set_interval(LOCAL_POSITION_NED_DATA::ID, 20_000.0, 20.0)
            .unwrap();
        s.set_interval(ATTITUDE_QUATERNION_DATA::ID, 20_000.0, 20.0)
            .unwrap();
        let n = s.request_group(MavDataStream::MAV_DATA_STREAM_POSITION, 2, true, 20.0);
        assert_eq!(n, 1);
        assert_eq!(s.interval_us(LOCAL_POSITION_NED_DATA::ID), 500_000);
        assert_eq!(
            s.interval_us(ATTITUDE_QUATERNION_DATA::ID),
            20_000,
            "in no group"
        );
        assert_eq!(s.interval_us(ATTITUDE_DATA::ID), -1, "EXTRA1 not asked");
        s.request_group(MavDataStream::MAV_DATA_STREAM_ALL, 4, true, 21.0);
        assert_eq!(s.interval_us(ATTITUDE_DATA::ID), 250_000);
        assert_eq!(s.interval_us(SYS_STATUS_DATA::ID), 250_000);
        s.request_group(MavDataStream::MAV_DATA_STREAM_ALL, 4, false, 22.0);
        assert_eq!(s.interval_us(LOCAL_POSITION_NED_DATA::ID), -1, "stopped");
        assert_eq!(s.interval_us(ATTITUDE_QUATERNION_DATA::ID), 20_000);
    }

    #[test]
    fn realtime_step_divides_the_control_period() {
        assert!((realtime_step(0.02, 0.001) - 0.005).abs() < 1e-12);
        assert!((realtime_step(0.01, 0.001) - 0.005).abs() < 1e-12);
        assert!((realtime_step(0.004, 0.001) - 0.004).abs() < 1e-12);
        // 7 sub-steps have no divisor up to 5 but 1.
        assert!((realtime_step(0.007, 0.001) - 0.001).abs() < 1e-12);
        assert!((realtime_step(0.02, 0.002) - 0.004).abs() < 1e-12);
    }
}
