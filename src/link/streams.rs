//! The state streams the daemon needs from the autopilot, asked for and measured.
//!
//! PX4 streams LOCAL_POSITION_NED and ODOMETRY at 30 Hz on its onboard link by default, and
//! ArduPilot streams nothing on a serial port until asked, so at connect the daemon asks for
//! each stream it flies on with MAV_CMD_SET_MESSAGE_INTERVAL at `[link.streams]` rates, checks
//! each COMMAND_ACK, then measures every stream's rate on the autopilot's own timestamps
//! (so a lockstep SITL, whose clock runs faster than the wall, measures right, and lost
//! datagrams lower the figure). Arming waits until every stream has run at least
//! `min_rate_hz` for `check_s`; a stream still short after `wait_s` stops the flight before
//! arming with a message that names the stream, its rate and the autopilot parameter that
//! sets it. In the air the measured period of the state stream sets how old a sample may be
//! before the stale-state failsafe acts (`[safety] state_timeout_periods`).
//!
//! Pure: the I/O side feeds it messages, acks and times, and sends what it hands out.

use crate::link::mavlink::modes::AutopilotKind;
#[allow(deprecated)] // MAV_DATA_STREAM: the groups of ArduPilot's REQUEST_DATA_STREAM fallback
use mavlink::dialects::common::MavDataStream;
use mavlink::dialects::common::{
    MavCmd, MavMessage, MavResult, MavSysStatusSensor, COMMAND_LONG_DATA, SYS_STATUS_DATA,
};
use serde::{Deserialize, Serialize};

/// Which messages carry the state (`[link.streams] state`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum StateMessages {
    /// ODOMETRY on PX4, LOCAL_POSITION_NED + ATTITUDE_QUATERNION on ArduPilot.
    Auto,
    /// ODOMETRY (position, velocity, attitude and body rates in one message).
    Odometry,
    /// LOCAL_POSITION_NED + ATTITUDE_QUATERNION.
    LocalPosition,
}

/// `[link.streams]` of `config/quadpilot.toml`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StreamsConfig {
    /// Send MAV_CMD_SET_MESSAGE_INTERVAL for every stream at connect (false: take what the
    /// autopilot sends; the rates are still measured and checked).
    pub request: bool,
    pub state: StateMessages,
    /// Rate asked for the state messages, Hz.
    pub state_rate_hz: f64,
    /// Rate asked for HIGHRES_IMU (acceleration), Hz.
    pub imu_rate_hz: f64,
    /// A stream measured below this does not fly, Hz.
    pub min_rate_hz: f64,
    /// Autopilot seconds of every stream at rate before the daemon asks for the offboard mode.
    pub check_s: f64,
    /// Wall seconds after a stream's first message before it must be at rate, or the flight
    /// stops before arming.
    pub wait_s: f64,
    /// Wall seconds after the first HEARTBEAT the autopilot may take to start its estimate (the
    /// first message of each stream: ArduPilot sends no LOCAL_POSITION_NED before its EKF has
    /// an origin, about 35 s after boot in its SITL).
    pub estimate_wait_s: f64,
    /// While connecting, say what has and has not arrived this often, s.
    pub report_s: f64,
}

impl Default for StreamsConfig {
    fn default() -> Self {
        Self {
            request: true,
            state: StateMessages::Auto,
            state_rate_hz: 50.0,
            imu_rate_hz: 50.0,
            min_rate_hz: 40.0,
            check_s: 1.0,
            wait_s: 10.0,
            estimate_wait_s: 60.0,
            report_s: 3.0,
        }
    }
}

impl crate::config::Validate for StreamsConfig {
    fn validate(&self, c: &mut crate::config::Checker, prefix: &str) {
        c.range(prefix, "state_rate_hz", self.state_rate_hz, 1.0, 1000.0);
        c.range(prefix, "imu_rate_hz", self.imu_rate_hz, 1.0, 1000.0);
        c.range(prefix, "min_rate_hz", self.min_rate_hz, 0.0, 1000.0);
        c.range(prefix, "check_s", self.check_s, 0.1, 30.0);
        c.range(prefix, "wait_s", self.wait_s, 0.5, 600.0);
        c.range(prefix, "estimate_wait_s", self.estimate_wait_s, 0.5, 3600.0);
        c.range(prefix, "report_s", self.report_s, 0.5, 600.0);
        if self.min_rate_hz > self.state_rate_hz.min(self.imu_rate_hz) {
            c.fail(
                prefix,
                "min_rate_hz",
                format!(
                    "{} Hz is above the rates asked for (state_rate_hz {}, imu_rate_hz {}); \
                     allowed: at most both",
                    self.min_rate_hz, self.state_rate_hz, self.imu_rate_hz
                ),
            );
        }
    }
}

/// MAVLink message ids of the streams.
pub const ODOMETRY: u32 = 331;
pub const LOCAL_POSITION_NED: u32 = 32;
pub const ATTITUDE_QUATERNION: u32 = 31;
pub const HIGHRES_IMU: u32 = 105;

/// What the autopilot answered to our SET_MESSAGE_INTERVAL.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Ack {
    /// Not asked (`request = false`).
    NotAsked,
    Waiting,
    Accepted,
    Refused(MavResult),
    /// No COMMAND_ACK after every resend.
    NoAnswer,
}

/// Samples kept per stream: at 50 Hz about 0.6 s, at 5 Hz 6 s.
const WINDOW: usize = 32;

/// One stream: what was asked, what came back, and its recent autopilot timestamps.
#[derive(Debug, Clone)]
pub struct Stream {
    pub id: u32,
    pub name: &'static str,
    pub asked_hz: f64,
    pub ack: Ack,
    /// Messages received.
    pub count: u64,
    times: [f64; WINDOW],
    len: usize,
    head: usize,
    /// Wall time of the newest message, s (`-inf` before the first).
    last_wall: f64,
    /// Autopilot time since which the rate has stayed at or above the minimum.
    good_since: Option<f64>,
    /// Wall time of the first message.
    first_wall: Option<f64>,
}

impl Stream {
    fn new(id: u32, name: &'static str, asked_hz: f64) -> Self {
        Self {
            id,
            name,
            asked_hz,
            ack: Ack::Waiting,
            count: 0,
            times: [0.0; WINDOW],
            len: 0,
            head: 0,
            last_wall: f64::NEG_INFINITY,
            good_since: None,
            first_wall: None,
        }
    }

    fn newest(&self) -> Option<f64> {
        (self.len > 0).then(|| self.times[(self.head + WINDOW - 1) % WINDOW])
    }

    fn oldest(&self) -> Option<f64> {
        (self.len > 0).then(|| self.times[(self.head + WINDOW - self.len) % WINDOW])
    }

    fn push(&mut self, t_autopilot: f64, wall: f64) {
        self.count += 1;
        self.first_wall.get_or_insert(wall);
        self.last_wall = wall;
        match self.newest() {
            // A repeat of the same sample says nothing about the rate.
            Some(n) if t_autopilot == n => return,
            // The autopilot's clock went back (a reboot): start over.
            Some(n) if t_autopilot < n => self.len = 0,
            _ => {}
        }
        self.times[self.head] = t_autopilot;
        self.head = (self.head + 1) % WINDOW;
        self.len = (self.len + 1).min(WINDOW);
    }

    /// Autopilot seconds the window spans.
    pub fn span_s(&self) -> f64 {
        match (self.oldest(), self.newest()) {
            (Some(a), Some(b)) => b - a,
            _ => 0.0,
        }
    }

    /// Measured rate over the window, Hz; 0 when nothing arrived for a second of wall time.
    pub fn rate_hz(&self, wall: f64) -> f64 {
        let span = self.span_s();
        if self.len < 2 || span <= 0.0 || wall - self.last_wall > 1.0 {
            return 0.0;
        }
        (self.len - 1) as f64 / span
    }

    /// One line for the log: "ODOMETRY: asked 50 Hz (accepted), 49.9 Hz measured".
    pub fn describe(&self, wall: f64) -> String {
        let ack = match self.ack {
            Ack::NotAsked => "not asked".to_string(),
            Ack::Waiting => "ack pending".to_string(),
            Ack::Accepted => "accepted".to_string(),
            Ack::Refused(r) => format!("refused: {r:?}"),
            Ack::NoAnswer => "no COMMAND_ACK".to_string(),
        };
        if self.count == 0 {
            format!(
                "{}: asked {:.0} Hz ({ack}), nothing received yet (no estimate?)",
                self.name, self.asked_hz
            )
        } else {
            format!(
                "{}: asked {:.0} Hz ({ack}), {:.1} Hz measured",
                self.name,
                self.asked_hz,
                self.rate_hz(wall)
            )
        }
    }
}

/// Whether the streams are good enough to fly on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Readiness {
    /// Still measuring (or waiting for the first HEARTBEAT).
    Pending,
    /// Every stream ran at least `min_rate_hz` for `check_s`.
    Ready,
    /// A stream was still short `wait_s` after the first HEARTBEAT: do not arm.
    Short,
}

/// The streams of one flight.
#[derive(Debug, Clone)]
pub struct StreamMonitor {
    cfg: StreamsConfig,
    kind: AutopilotKind,
    pub streams: Vec<Stream>,
    /// Wall time of the autopilot's first HEARTBEAT (`None` before).
    started: Option<f64>,
    readiness: Readiness,
    next_report: f64,
    /// The state's period when it does not come from these streams (motion capture), s.
    known_period_s: Option<f64>,
    estimator: EstimatorNote,
}

/// What the autopilot has said about its estimator (for the connecting progress lines).
#[derive(Debug, Clone, Default)]
struct EstimatorNote {
    /// SYS_STATUS's AHRS health bit, when the autopilot reports the AHRS.
    ahrs: Option<bool>,
    /// Its newest STATUSTEXT about the estimator, and the wall time it came.
    text: Option<(String, f64)>,
}

/// SYS_STATUS's message id and the rate the daemon asks ArduPilot for it at, Hz.
pub const SYS_STATUS: u32 = 1;
pub const SYS_STATUS_RATE_HZ: f64 = 1.0;

impl StreamMonitor {
    /// The streams an autopilot estimator source needs (`imu`: HIGHRES_IMU too); with
    /// `state = false` (motion capture) only the IMU, if asked.
    pub fn new(cfg: StreamsConfig, kind: AutopilotKind, state: bool, imu: bool) -> Self {
        let mut streams = Vec::new();
        if state {
            let odometry = match cfg.state {
                StateMessages::Odometry => true,
                StateMessages::LocalPosition => false,
                StateMessages::Auto => kind == AutopilotKind::Px4,
            };
            if odometry {
                streams.push(Stream::new(ODOMETRY, "ODOMETRY", cfg.state_rate_hz));
            } else {
                streams.push(Stream::new(
                    LOCAL_POSITION_NED,
                    "LOCAL_POSITION_NED",
                    cfg.state_rate_hz,
                ));
                streams.push(Stream::new(
                    ATTITUDE_QUATERNION,
                    "ATTITUDE_QUATERNION",
                    cfg.state_rate_hz,
                ));
            }
        }
        if imu {
            streams.push(Stream::new(HIGHRES_IMU, "HIGHRES_IMU", cfg.imu_rate_hz));
        }
        if !cfg.request {
            for s in &mut streams {
                s.ack = Ack::NotAsked;
            }
        }
        let readiness = if streams.is_empty() {
            Readiness::Ready
        } else {
            Readiness::Pending
        };
        Self {
            cfg,
            kind,
            streams,
            started: None,
            readiness,
            next_report: f64::NEG_INFINITY,
            known_period_s: None,
            estimator: EstimatorNote::default(),
        }
    }

    /// The state comes from elsewhere (motion capture) at this known period, s.
    pub fn with_state_period(mut self, period_s: f64) -> Self {
        self.known_period_s = Some(period_s).filter(|p| p.is_finite() && *p > 0.0);
        self
    }

    pub fn readiness(&self) -> Readiness {
        self.readiness
    }

    /// The autopilot's first HEARTBEAT arrived at `wall`: the SET_MESSAGE_INTERVAL commands to
    /// send (empty on later calls, or with `request = false`).
    pub fn on_heartbeat(
        &mut self,
        wall: f64,
        target: (u8, u8),
    ) -> Vec<(COMMAND_LONG_DATA, &'static str)> {
        if self.started.is_some() {
            return Vec::new();
        }
        self.started = Some(wall);
        self.next_report = wall + self.cfg.report_s;
        if !self.cfg.request {
            return Vec::new();
        }
        let mut cmds: Vec<_> = self
            .streams
            .iter()
            .map(|s| {
                (
                    crate::link::mavlink::command::set_message_interval(
                        s.id, s.asked_hz, target.0, target.1,
                    ),
                    s.name,
                )
            })
            .collect();
        if self.kind == AutopilotKind::Ardupilot && !self.streams.is_empty() {
            // Its estimator's health (not measured, not needed to fly): PX4 streams SYS_STATUS
            // on its onboard link, ArduPilot only when asked.
            cmds.push((
                crate::link::mavlink::command::set_message_interval(
                    SYS_STATUS,
                    SYS_STATUS_RATE_HZ,
                    target.0,
                    target.1,
                ),
                "SYS_STATUS",
            ));
        }
        cmds
    }

    /// Is `label` one of the commands this monitor sent (a stream's, or SYS_STATUS's)?
    pub fn owns(&self, label: &str) -> bool {
        label == "SYS_STATUS" || self.streams.iter().any(|s| s.name == label)
    }

    /// SYS_STATUS from the autopilot: the AHRS bit says whether its estimator runs.
    pub fn on_sys_status(&mut self, m: &SYS_STATUS_DATA) {
        let ahrs = MavSysStatusSensor::MAV_SYS_STATUS_AHRS;
        self.estimator.ahrs = m
            .onboard_control_sensors_present
            .contains(ahrs)
            .then(|| m.onboard_control_sensors_health.contains(ahrs));
    }

    /// A STATUSTEXT from the autopilot at `wall`: the newest one about its estimator is kept
    /// for the progress lines.
    pub fn on_statustext(&mut self, text: &str, wall: f64) {
        if ["EKF", "AHRS", "estimator", "GPS"]
            .iter()
            .any(|k| text.contains(k))
        {
            self.estimator.text = Some((text.to_string(), wall));
        }
    }

    /// The estimator's part of a progress line.
    fn describe_estimator(&self, wall: f64) -> String {
        let ahrs = match self.estimator.ahrs {
            Some(true) => "AHRS healthy (SYS_STATUS)",
            Some(false) => "AHRS not healthy yet (SYS_STATUS)",
            None => "no AHRS health yet (no SYS_STATUS)",
        };
        match &self.estimator.text {
            Some((text, at)) => format!(
                "estimator: {ahrs}, last said {text:?} {:.0} s ago",
                (wall - at).max(0.0)
            ),
            None => format!("estimator: {ahrs}, nothing said about it yet"),
        }
    }

    /// The outcome of the SET_MESSAGE_INTERVAL for the stream called `name`. On ArduPilot a
    /// refusal or no answer (older firmware) falls back to REQUEST_DATA_STREAM for the stream
    /// group that carries the message: the message to send, if any.
    pub fn on_ack(&mut self, name: &str, ack: Ack, target: (u8, u8)) -> Option<MavMessage> {
        let s = self.streams.iter_mut().find(|s| s.name == name)?;
        s.ack = ack;
        let group = ardupilot_group(s.id)?;
        match (self.kind, ack) {
            (AutopilotKind::Ardupilot, Ack::Refused(_) | Ack::NoAnswer) => {
                Some(crate::link::mavlink::command::request_data_stream(
                    group, s.asked_hz, target.0, target.1,
                ))
            }
            _ => None,
        }
    }

    /// A message from the autopilot arrived at `wall`; `true` if it is one of ours.
    pub fn on_message(&mut self, msg: &MavMessage, wall: f64) -> bool {
        let Some((id, t)) = sample_time_s(msg) else {
            return false;
        };
        match self.streams.iter_mut().find(|s| s.id == id) {
            Some(s) => {
                s.push(t, wall);
                true
            }
            None => false,
        }
    }

    /// Measured period of the state stream (the slowest of its messages), s; `None` until
    /// measured.
    pub fn state_period_s(&self, wall: f64) -> Option<f64> {
        if self.known_period_s.is_some() {
            return self.known_period_s;
        }
        self.streams
            .iter()
            .filter(|s| s.id != HIGHRES_IMU)
            .map(|s| s.rate_hz(wall))
            .fold(None, |acc: Option<f64>, r| {
                Some(acc.map_or(r, |a| a.min(r)))
            })
            .filter(|r| *r > 0.0)
            .map(|r| 1.0 / r)
    }

    /// Streams not yet at `min_rate_hz` for `check_s` of autopilot time.
    fn short(&self) -> impl Iterator<Item = &Stream> {
        let check = self.cfg.check_s;
        self.streams.iter().filter(move |s| {
            !matches!((s.good_since, s.newest()), (Some(g), Some(n)) if n - g >= check - 1e-9)
        })
    }

    /// Re-judge at `wall`. Returns the new readiness when it changed, with the lines to log.
    pub fn update(&mut self, wall: f64) -> Option<(Readiness, Vec<String>)> {
        let started = self.started?;
        if self.readiness != Readiness::Pending {
            return None;
        }
        let min = self.cfg.min_rate_hz;
        for s in &mut self.streams {
            if s.rate_hz(wall) >= min && s.count > 0 {
                if s.good_since.is_none() {
                    s.good_since = s.newest();
                }
            } else {
                s.good_since = None;
            }
        }
        if self.short().next().is_none() {
            self.readiness = Readiness::Ready;
            let mut lines = vec!["state streams ready:".to_string()];
            lines.extend(
                self.streams
                    .iter()
                    .map(|s| format!("  {}", s.describe(wall))),
            );
            return Some((Readiness::Ready, lines));
        }
        let (wait, estimate_wait) = (self.cfg.wait_s, self.cfg.estimate_wait_s);
        let given_up = |s: &Stream| match s.first_wall {
            None => wall - started >= estimate_wait,
            Some(first) => wall - first >= wait,
        };
        if self.short().any(given_up) {
            self.readiness = Readiness::Short;
            let lines = self
                .short()
                .filter(|s| given_up(s))
                .map(|s| {
                    if s.count == 0 {
                        format!(
                            "not arming: no {} at all {:.0} s after the first HEARTBEAT \
                             ([link.streams] estimate_wait_s): the autopilot has no estimate yet \
                             (EKF not started, no GPS or motion capture fused) or does not send it \
                             ({}); {}",
                            s.name,
                            estimate_wait,
                            s.describe(wall),
                            stream_hint(self.kind, s.id)
                        )
                    } else {
                        format!(
                            "not arming: {} runs at {:.1} Hz {:.0} s after its first message, under \
                             [link.streams] min_rate_hz = {} Hz ({}); {}",
                            s.name,
                            s.rate_hz(wall),
                            wait,
                            self.cfg.min_rate_hz,
                            s.describe(wall),
                            stream_hint(self.kind, s.id)
                        )
                    }
                })
                .collect();
            return Some((Readiness::Short, lines));
        }
        None
    }

    /// While streams are pending: every `report_s`, one line of what has and has not arrived.
    pub fn progress(&mut self, wall: f64) -> Option<String> {
        if self.readiness != Readiness::Pending || self.started.is_none() || wall < self.next_report
        {
            return None;
        }
        self.next_report = wall + self.cfg.report_s;
        let parts: Vec<String> = self.streams.iter().map(|s| s.describe(wall)).collect();
        Some(format!(
            "waiting for the state streams (each at >= {} Hz for {} s): {}; {}",
            self.cfg.min_rate_hz,
            self.cfg.check_s,
            parts.join("; "),
            self.describe_estimator(wall)
        ))
    }
}

/// A state message's id and the time it carries, s on the autopilot's clock (what stream rates
/// and state plausibility are judged on); `None` for any other message.
pub fn sample_time_s(msg: &MavMessage) -> Option<(u32, f64)> {
    Some(match msg {
        MavMessage::ODOMETRY(m) => (ODOMETRY, m.time_usec as f64 * 1e-6),
        MavMessage::LOCAL_POSITION_NED(m) => (LOCAL_POSITION_NED, m.time_boot_ms as f64 * 1e-3),
        MavMessage::ATTITUDE_QUATERNION(m) => (ATTITUDE_QUATERNION, m.time_boot_ms as f64 * 1e-3),
        MavMessage::HIGHRES_IMU(m) => (HIGHRES_IMU, m.time_usec as f64 * 1e-6),
        _ => return None,
    })
}

/// ArduPilot's stream group (REQUEST_DATA_STREAM, and its MAV<n>_ / SR<n>_ parameter) of a
/// message. ATTITUDE_QUATERNION and HIGHRES_IMU are in no group (ArduCopter master, checked on
/// its SITL): only SET_MESSAGE_INTERVAL streams them, and asking for a group would reset every
/// message in it.
#[allow(deprecated)]
pub fn ardupilot_group(id: u32) -> Option<MavDataStream> {
    match id {
        LOCAL_POSITION_NED => Some(MavDataStream::MAV_DATA_STREAM_POSITION),
        _ => None,
    }
}

/// Where a user raises a stream's rate on the autopilot.
pub fn stream_hint(kind: AutopilotKind, id: u32) -> String {
    match kind {
        AutopilotKind::Px4 => {
            let name = match id {
                ODOMETRY => "ODOMETRY",
                LOCAL_POSITION_NED => "LOCAL_POSITION_NED",
                ATTITUDE_QUATERNION => "ATTITUDE_QUATERNION",
                _ => "HIGHRES_IMU",
            };
            format!(
                "on PX4 raise MAV_<n>_RATE (bytes/s, 0 = half the link's capacity) of the MAVLink \
                 instance this link uses (MAV_<n>_MODE Onboard), or stream it from etc/extras.txt \
                 with `mavlink stream -d <dev or -u port> -s {name} -r <Hz>`"
            )
        }
        AutopilotKind::Ardupilot => match id {
            LOCAL_POSITION_NED => "on ArduPilot raise MAV<n>_POSITION (SR<n>_POSITION before 4.7; \
                 Hz) of the serial port this link uses (SERIAL<n>_PROTOCOL 2), and check its \
                 SERIAL<n>_BAUD carries the rate"
                .to_string(),
            ODOMETRY => "ArduPilot does not send ODOMETRY: set [link.streams] state = \
                 \"local_position\" (or \"auto\")"
                .to_string(),
            _ => {
                "on ArduPilot this message is in no stream group: only SET_MESSAGE_INTERVAL (or a \
                 message-intervals file on the SD card) streams it; check the firmware sends it \
                 and SERIAL<n>_BAUD carries the rate"
                    .to_string()
            }
        },
    }
}

/// The age beyond which a state sample is stale: `periods` measured stream periods, but never
/// more than `bound_s` (and `bound_s` until the period is measured).
pub fn stale_after_s(period_s: Option<f64>, periods: f64, bound_s: f64) -> f64 {
    match period_s {
        Some(p) if p.is_finite() && p > 0.0 => (p * periods).min(bound_s),
        _ => bound_s,
    }
}

/// The COMMAND_ACK for a SET_MESSAGE_INTERVAL, as a stream's [`Ack`].
pub fn ack_of(result: Option<MavResult>) -> Ack {
    match result {
        Some(MavResult::MAV_RESULT_ACCEPTED) => Ack::Accepted,
        Some(r) => Ack::Refused(r),
        None => Ack::NoAnswer,
    }
}

/// `true` for the command this module sends.
pub fn is_interval_command(c: MavCmd) -> bool {
    c == MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL
}

#[cfg(test)]
mod tests {
    use super::*;
    use mavlink::dialects::common::{LOCAL_POSITION_NED_DATA, ODOMETRY_DATA};

    fn odometry(t_s: f64) -> MavMessage {
        MavMessage::ODOMETRY(ODOMETRY_DATA {
            time_usec: (t_s * 1e6).round() as u64,
            ..Default::default()
        })
    }

    fn monitor(kind: AutopilotKind) -> StreamMonitor {
        StreamMonitor::new(StreamsConfig::default(), kind, true, true)
    }

    #[test]
    fn px4_asks_for_odometry_and_the_imu_ardupilot_for_position_and_attitude() {
        let mut m = monitor(AutopilotKind::Px4);
        let cmds = m.on_heartbeat(0.0, (1, 1));
        let asked: Vec<(f32, f32)> = cmds.iter().map(|(c, _)| (c.param1, c.param2)).collect();
        assert_eq!(asked, vec![(331.0, 20_000.0), (105.0, 20_000.0)]);
        assert!(cmds
            .iter()
            .all(|(c, _)| c.command == MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL));
        assert!(m.on_heartbeat(1.0, (1, 1)).is_empty(), "asked once");
        let a = monitor(AutopilotKind::Ardupilot);
        let ids: Vec<u32> = a.streams.iter().map(|s| s.id).collect();
        assert_eq!(
            ids,
            vec![LOCAL_POSITION_NED, ATTITUDE_QUATERNION, HIGHRES_IMU]
        );
    }

    #[test]
    fn rate_is_measured_on_the_autopilots_clock_not_on_arrival() {
        let mut m = monitor(AutopilotKind::Px4);
        m.on_heartbeat(0.0, (1, 1));
        // 30 Hz of autopilot time, all arriving within 0.1 s of wall time (a lockstep SITL).
        for i in 0..40 {
            m.on_message(&odometry(10.0 + i as f64 / 30.0), 0.0025 * i as f64);
        }
        let r = m.streams[0].rate_hz(0.1);
        assert!((r - 30.0).abs() < 1e-3, "{r}");
        assert!((m.state_period_s(0.1).unwrap() - 1.0 / 30.0).abs() < 1e-6);
        // Nothing for more than a second of wall time: the stream has stopped.
        assert_eq!(m.streams[0].rate_hz(1.2), 0.0);
        assert_eq!(m.state_period_s(1.2), None);
    }

    #[test]
    fn ready_once_every_stream_ran_at_rate_for_check_s() {
        let mut m = monitor(AutopilotKind::Px4);
        m.on_heartbeat(0.0, (1, 1));
        let imu = |t: f64| {
            MavMessage::HIGHRES_IMU(mavlink::dialects::common::HIGHRES_IMU_DATA {
                time_usec: (t * 1e6) as u64,
                ..Default::default()
            })
        };
        let mut readiness = None;
        for i in 0..60 {
            let t = i as f64 / 50.0;
            m.on_message(&odometry(t), t);
            m.on_message(&imu(t), t);
            if let Some((r, lines)) = m.update(t) {
                readiness = Some((r, i, lines));
                break;
            }
        }
        let (r, i, lines) = readiness.expect("became ready");
        assert_eq!(r, Readiness::Ready);
        assert!((48..=53).contains(&i), "after check_s at rate, at {i}");
        assert!(lines.iter().any(|l| l.contains("ODOMETRY")), "{lines:?}");
    }

    #[test]
    fn a_slow_stream_stops_the_flight_naming_it_its_rate_and_the_parameter() {
        let mut m = monitor(AutopilotKind::Px4);
        m.on_heartbeat(0.0, (1, 1));
        assert!(m
            .on_ack(
                "ODOMETRY",
                ack_of(Some(MavResult::MAV_RESULT_ACCEPTED)),
                (1, 1)
            )
            .is_none());
        assert!(
            m.on_ack(
                "HIGHRES_IMU",
                ack_of(Some(MavResult::MAV_RESULT_UNSUPPORTED)),
                (1, 1)
            )
            .is_none(),
            "PX4 has no REQUEST_DATA_STREAM"
        );
        let mut out = None;
        let mut progress = 0;
        for i in 0..400 {
            let t = i as f64 / 30.0; // 30 Hz, under the 40 Hz minimum
            m.on_message(&odometry(t), t);
            progress += m.progress(t).is_some() as u32;
            if let Some(x) = m.update(t) {
                out = Some(x);
                break;
            }
        }
        let (r, lines) = out.expect("judged");
        assert_eq!(r, Readiness::Short);
        assert!(progress >= 2, "said what it waits for every report_s");
        let all = lines.join("\n");
        assert!(all.contains("ODOMETRY runs at 30.0 Hz"), "{all}");
        assert!(all.contains("MAV_<n>_RATE"), "{all}");
        assert!(
            !all.contains("no HIGHRES_IMU at all"),
            "a stream with no message at all waits estimate_wait_s: {all}"
        );
        assert_eq!(m.update(20.0), None, "judged once");
    }

    #[test]
    fn no_estimate_waits_estimate_wait_s_and_says_why() {
        let mut m = monitor(AutopilotKind::Ardupilot);
        m.on_heartbeat(0.0, (1, 1));
        assert_eq!(m.update(59.0), None, "the EKF may take a minute");
        let (r, lines) = m.update(60.5).expect("judged");
        assert_eq!(r, Readiness::Short);
        let all = lines.join("\n");
        assert!(all.contains("no LOCAL_POSITION_NED at all 60 s"), "{all}");
        assert!(all.contains("MAV<n>_POSITION"), "{all}");
    }

    #[test]
    #[allow(deprecated)]
    fn ardupilot_falls_back_to_request_data_stream() {
        let mut m = monitor(AutopilotKind::Ardupilot);
        m.on_heartbeat(0.0, (1, 1));
        let msg = m
            .on_ack("LOCAL_POSITION_NED", Ack::NoAnswer, (1, 1))
            .expect("a fallback");
        let MavMessage::REQUEST_DATA_STREAM(r) = msg else {
            panic!("{msg:?}")
        };
        assert_eq!(r.req_stream_id, MavDataStream::MAV_DATA_STREAM_POSITION);
        assert_eq!((r.req_message_rate, r.start_stop), (50, 1));
        assert!(m.on_ack("HIGHRES_IMU", Ack::Accepted, (1, 1)).is_none());
        assert!(
            m.on_ack("ATTITUDE_QUATERNION", Ack::NoAnswer, (1, 1))
                .is_none(),
            "in no group: a group request would only reset others"
        );
    }

    #[test]
    fn motion_capture_needs_no_state_stream() {
        let m = StreamMonitor::new(StreamsConfig::default(), AutopilotKind::Px4, false, false);
        assert_eq!(m.readiness(), Readiness::Ready);
    }

    #[test]
    fn a_clock_reset_restarts_the_window_and_repeats_do_not_count() {
        let mut m = monitor(AutopilotKind::Ardupilot);
        let lpn = |ms: u32| {
            MavMessage::LOCAL_POSITION_NED(LOCAL_POSITION_NED_DATA {
                time_boot_ms: ms,
                ..Default::default()
            })
        };
        for i in 0..10 {
            m.on_message(&lpn(5000 + 20 * i), 0.0);
            m.on_message(&lpn(5000 + 20 * i), 0.0);
        }
        assert!((m.streams[0].rate_hz(0.0) - 50.0).abs() < 1e-6);
        m.on_message(&lpn(100), 0.0);
        assert_eq!(m.streams[0].rate_hz(0.0), 0.0, "one sample after the reset");
    }

    #[test]
    fn stale_after_follows_the_measured_period_up_to_the_bound() {
        assert!((stale_after_s(Some(0.02), 8.0, 0.3) - 0.16).abs() < 1e-12);
        assert_eq!(stale_after_s(Some(1.0 / 30.0), 8.0, 0.25), 0.25);
        assert_eq!(stale_after_s(None, 8.0, 0.3), 0.3);
    }
}
