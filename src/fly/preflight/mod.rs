//! `quadpilot fly --preflight`: connect to the autopilot as the daemon does, read the
//! parameters the flight depends on, ask for and measure the state streams, and report each
//! setting that would stop the flight or make it unsafe, with the value to set. It never arms,
//! never changes the mode and sends no setpoint (docs/HARDWARE.md, "The preflight check").
//!
//! The link is the daemon's: [`program::load_fly`](crate::program::load_fly)'s configuration, the same connection,
//! signing and lock onto the autopilot's first HEARTBEAT (`link::connection`), the same stream
//! requests and rate measurement ([`crate::link::streams::StreamMonitor`], with the
//! [`super::commander::Commander`]'s acknowledged SET_MESSAGE_INTERVAL). Parameters are read
//! by name with PARAM_REQUEST_READ, at most [`WINDOW`] outstanding, each resent after
//! `[link] command_timeout_s` up to `command_retries` times; one never answered is reported
//! absent. What the values mean is [`judge`].

pub mod judge;

use super::commander::{Commander, Outcome};
use super::profile::{NotOurs, Profile};
use super::Loaded;
use crate::link::codec::Frame;
use crate::link::connection::{Endpoint, MavConnection};
use crate::link::mavlink::modes;
use crate::link::mavlink::modes::AutopilotKind;
use crate::link::mavlink::status::statustext_str;
use crate::link::params::{name_of, request_read, ParamValue};
use crate::link::streams::{self, Readiness, StreamMonitor};
use crate::link::LinkConfig;
use judge::{Context, Finding, Severity, Values};
use mavlink::dialects::common::*;
use serde::Serialize;
use std::collections::BTreeMap;
use std::time::{Duration, Instant};

/// Parameter reads in flight at once (ArduPilot queues 20 requests per link).
pub const WINDOW: usize = 8;

/// What the preflight found.
#[derive(Debug, Clone, Serialize)]
pub struct Report {
    pub autopilot: &'static str,
    pub connection: String,
    pub system: u8,
    pub component: u8,
    /// The autopilot's mode and armed state at the first HEARTBEAT.
    pub mode: String,
    pub armed: bool,
    pub findings: Vec<Finding>,
    /// Parameters read (`null`: the autopilot has no such parameter).
    pub parameters: Values,
    /// The autopilot's STATUSTEXTs while the check ran.
    pub statustext: Vec<String>,
    pub worst: Severity,
    /// No blocking or unsafe finding.
    pub passed: bool,
}

/// One parameter read in flight.
struct Pending {
    sent_at: f64,
    attempts: u32,
}

/// Decode a PARAM_VALUE's number as `kind` encodes it (PX4 bytewise INT32, ArduPilot the
/// number as a float).
pub fn param_number(v: &PARAM_VALUE_DATA, kind: AutopilotKind) -> f64 {
    match ParamValue::decode(v.param_value, v.param_type, kind) {
        Some(p) => p.as_f64(),
        // PX4 uses INT32 and REAL32 only; anything else is read as its bits, as PX4 would.
        None if kind == AutopilotKind::Px4 => v.param_value.to_bits() as i32 as f64,
        None => v.param_value as f64,
    }
}

/// Run the check on `l`'s link; `Ok(report)` whatever it found, `Err` when the autopilot could
/// not be reached or is another stack.
pub fn check(l: &Loaded) -> crate::Result<Report> {
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()?;
    rt.block_on(check_async(l))
}

async fn check_async(l: &Loaded) -> crate::Result<Report> {
    let (mut conn, endpoint) = open_link(&l.program.link).await?;
    let mut s = Session::new(l, &endpoint);
    let mut heartbeat = tokio::time::interval(Duration::from_secs(1));
    let mut poll = tokio::time::interval(Duration::from_millis(20));
    poll.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    tracing::info!(
        "preflight: waiting for the {} autopilot (system {}, component {}) on {endpoint}",
        s.kind.name(),
        s.target.0,
        s.target.1
    );
    loop {
        tokio::select! {
            frame = conn.recv() => {
                let Ok(fr) = frame else { continue };
                if !s.on_frame(&fr, &mut conn).await {
                    continue;
                }
            }
            _ = heartbeat.tick() => {
                // Our HEARTBEAT: ArduPilot sends STATUSTEXT only to links it has heard from.
                let _ = conn.send(&modes::onboard_heartbeat()).await;
            }
            _ = poll.tick() => {}
        }
        let t = s.now();
        if !s.autopilot_found(t, &endpoint, &conn)? {
            continue;
        }
        s.request_parameters(t, &mut conn).await;
        s.poll_commander(t, &mut conn).await;
        s.measure_streams(t);
        if s.finished() {
            break;
        }
    }
    Ok(s.report(&l.program.link.connection))
}

/// The daemon's link to the autopilot: opened, signed as configured, locked onto the target.
async fn open_link(link: &LinkConfig) -> crate::Result<(MavConnection, Endpoint)> {
    use anyhow::Context as _;
    let endpoint = link.endpoint().map_err(|e| anyhow::anyhow!("{e}"))?;
    let signer = link.signer().map_err(|e| anyhow::anyhow!("{e}"))?;
    let mut conn = MavConnection::open(&endpoint, link.system_id, link.component_id)
        .await
        .with_context(|| format!("opening the autopilot link {endpoint}"))?;
    if let Some(s) = signer {
        conn.sign_with(std::sync::Arc::new(s));
    }
    conn.lock_onto(link.target_system, link.target_component);
    Ok((conn, endpoint))
}

/// What the judge needs to know of the set-up besides the parameters (the RC signal comes
/// later, from SYS_STATUS).
fn judge_context(l: &Loaded, endpoint: &Endpoint) -> Context {
    let link = &l.program.link;
    let f = &l.program.fly;
    let sc = &link.streams;
    Context {
        kind: link.autopilot,
        vicon: f.state_source == super::source::SourceKind::Vicon,
        forward: f.forward_mocap,
        serial: matches!(endpoint, Endpoint::Serial { .. }),
        control_period_s: l.vehicle.control_dt(),
        stream_bytes_per_s: judge::stream_bytes_per_s(
            link.autopilot,
            sc.state_rate_hz,
            sc.imu_rate_hz,
        ),
        hover_throttle: link.thrust_curve.hover_throttle,
        rc_signal: None,
    }
}

/// The streams the daemon would fly on, asked for and measured as it does.
fn stream_monitor(l: &Loaded) -> StreamMonitor {
    let link = &l.program.link;
    let f = &l.program.fly;
    let vicon = f.state_source == super::source::SourceKind::Vicon;
    let monitor = StreamMonitor::new(
        link.streams.clone(),
        link.autopilot,
        !vicon,
        !vicon || f.mocap.derivatives == super::source::Derivatives::Imu,
    );
    if vicon {
        monitor.with_state_period(1.0 / f.mocap.rate_hz)
    } else {
        monitor
    }
}

/// One preflight check under way: what has been read and measured so far, and the parameter
/// reads and stream requests in flight.
struct Session<'a> {
    link: &'a LinkConfig,
    kind: AutopilotKind,
    /// The autopilot (system, component).
    target: (u8, u8),
    /// The daemon's own (system, component).
    us: (u8, u8),
    profile: Profile,
    ctx: Context,
    monitor: StreamMonitor,
    commander: Commander,
    epoch: Instant,
    /// How long to wait for the first HEARTBEAT, s (`[fly] handshake_timeout_s`).
    heartbeat_wait_s: f64,
    values: Values,
    pending: BTreeMap<String, Pending>,
    /// The autopilot's mode and armed state at its first HEARTBEAT.
    first: Option<(String, bool)>,
    texts: Vec<String>,
    /// What arrived from others while no HEARTBEAT came (for the timeout's message).
    heard: BTreeMap<String, u64>,
    wrong_stack: Option<AutopilotKind>,
    /// The streams' findings once measured.
    streams_done: Option<Vec<Finding>>,
}

impl<'a> Session<'a> {
    fn new(l: &'a Loaded, endpoint: &Endpoint) -> Self {
        let link = &l.program.link;
        let f = &l.program.fly;
        Session {
            link,
            kind: link.autopilot,
            target: (link.target_system, link.target_component),
            us: (link.system_id, link.component_id),
            profile: Profile::new(link.autopilot, f.ardupilot_mode, f.handover_mode),
            ctx: judge_context(l, endpoint),
            monitor: stream_monitor(l),
            commander: Commander::new(link.command_timeout_s, link.command_retries + 1),
            epoch: Instant::now(),
            heartbeat_wait_s: f.handshake_timeout_s,
            values: BTreeMap::new(),
            pending: BTreeMap::new(),
            first: None,
            texts: Vec::new(),
            heard: BTreeMap::new(),
            wrong_stack: None,
            streams_done: None,
        }
    }

    /// Seconds since the check began.
    fn now(&self) -> f64 {
        self.epoch.elapsed().as_secs_f64()
    }

    /// Take in one frame; `false` when it came from anyone but the autopilot (then it is only
    /// counted for the no-HEARTBEAT message).
    async fn on_frame(&mut self, fr: &Frame, conn: &mut MavConnection) -> bool {
        let sender = (fr.header.system_id as u8, fr.header.component_id);
        if conn.last_stranger().is_some() || sender != self.target {
            if self.first.is_none() {
                self.count_stranger(fr, sender, conn);
            }
            return false;
        }
        let t = self.now();
        match &fr.msg {
            MavMessage::HEARTBEAT(hb) => self.on_heartbeat(hb, t, sender),
            MavMessage::COMMAND_ACK(ack)
                if (ack.target_system == 0 || ack.target_system == self.us.0)
                    && (ack.target_component == 0 || ack.target_component == self.us.1) =>
            {
                if let Some(o) = self.commander.on_ack(ack, t) {
                    stream_outcome(&o, &mut self.monitor, self.target, conn).await;
                }
            }
            MavMessage::PARAM_VALUE(v) => self.on_param_value(v),
            MavMessage::STATUSTEXT(st) => {
                let text = statustext_str(st);
                self.commander.on_statustext(&text, st.severity, t);
                self.monitor.on_statustext(&text, t);
                if self.texts.len() < 64 {
                    self.texts.push(text);
                }
            }
            msg => {
                if let MavMessage::SYS_STATUS(s) = msg {
                    self.monitor.on_sys_status(s);
                    let rc = MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_RC_RECEIVER;
                    self.ctx.rc_signal = Some(s.onboard_control_sensors_health.contains(rc));
                }
                self.monitor.on_message(msg, t);
            }
        }
        true
    }

    /// Count a frame from someone else, by message, sender and address.
    fn count_stranger(&mut self, fr: &Frame, sender: (u8, u8), conn: &MavConnection) {
        let from = match conn.last_stranger() {
            Some(a) => format!(" from {a}"),
            None => String::new(),
        };
        *self
            .heard
            .entry(format!(
                "{} (system {}, component {}{from})",
                mavlink::Message::message_name(&fr.msg),
                sender.0,
                sender.1
            ))
            .or_default() += 1;
    }

    /// The autopilot's HEARTBEAT: the first one starts the stream requests; another stack's is
    /// remembered (the check then stops).
    fn on_heartbeat(&mut self, hb: &HEARTBEAT_DATA, t: f64, sender: (u8, u8)) {
        match self.profile.status(hb, t, sender.0, sender.1) {
            Ok(st) => {
                if self.first.is_none() {
                    self.first = Some((st.mode_name.to_string(), st.armed));
                    tracing::info!(
                        "preflight: {} in {}{}; reading parameters, measuring streams",
                        self.kind.name(),
                        st.mode_name,
                        if st.armed { ", ARMED" } else { "" }
                    );
                    for (cmd, label) in self.monitor.on_heartbeat(t, self.target) {
                        self.commander.submit(cmd, label);
                    }
                }
            }
            Err(NotOurs::OtherStack(k)) => self.wrong_stack = Some(k),
            Err(_) => {}
        }
    }

    fn on_param_value(&mut self, v: &PARAM_VALUE_DATA) {
        let name = name_of(&v.param_id);
        // Only what was asked for (a ground station's PARAM_REQUEST_LIST makes the autopilot
        // send every parameter on every link); a late answer after the last resend still
        // counts.
        if self.pending.remove(&name).is_some() || self.values.get(&name) == Some(&None) {
            self.values.insert(name, Some(param_number(v, self.kind)));
        }
    }

    /// `Ok(true)` once the autopilot's first HEARTBEAT came; `Err` when it is another stack or
    /// no HEARTBEAT came in time.
    fn autopilot_found(
        &self,
        t: f64,
        endpoint: &Endpoint,
        conn: &MavConnection,
    ) -> crate::Result<bool> {
        if let Some(k) = self.wrong_stack {
            anyhow::bail!(
                "the autopilot on {endpoint} is {} but [link] autopilot = {}; not checking it",
                k.name(),
                self.kind.name()
            );
        }
        if self.first.is_some() {
            return Ok(true);
        }
        if t >= self.heartbeat_wait_s {
            anyhow::bail!(
                "preflight: no HEARTBEAT from the {} autopilot (system {}, component {}) on \
                 {endpoint} in {} s ([fly] handshake_timeout_s); {}{}",
                self.kind.name(),
                self.target.0,
                self.target.1,
                self.heartbeat_wait_s,
                describe_heard(&self.heard),
                refused(conn)
            );
        }
        Ok(false)
    }

    /// Parameters: what is wanted given what was read, WINDOW at a time, resent, then absent.
    async fn request_parameters(&mut self, t: f64, conn: &mut MavConnection) {
        let attempts = self.link.command_retries + 1;
        for name in judge::wanted(&self.ctx, &self.values) {
            if self.values.contains_key(&name) {
                continue;
            }
            let due = match self.pending.get(&name) {
                None => self.pending.len() < WINDOW,
                Some(p) => t - p.sent_at >= self.link.command_timeout_s,
            };
            if !due {
                continue;
            }
            let p = self.pending.entry(name.clone()).or_insert(Pending {
                sent_at: t,
                attempts: 0,
            });
            if p.attempts >= attempts {
                self.pending.remove(&name);
                self.values.insert(name, None);
                continue;
            }
            p.attempts += 1;
            p.sent_at = t;
            let _ = conn.send(&request_read(&name, self.target)).await;
        }
    }

    /// The stream requests' resends and outcomes.
    async fn poll_commander(&mut self, t: f64, conn: &mut MavConnection) {
        let (cmd, outcome) = self.commander.poll(t);
        if let Some(c) = cmd {
            let _ = conn.send(&MavMessage::COMMAND_LONG(c)).await;
        }
        if let Some(o) = outcome {
            stream_outcome(&o, &mut self.monitor, self.target, conn).await;
        }
    }

    /// The streams' findings, once the monitor has judged them.
    fn measure_streams(&mut self, t: f64) {
        if self.streams_done.is_some() {
            return;
        }
        if let Some((r, lines)) = self.monitor.update(t) {
            for line in &lines {
                tracing::info!("{line}");
            }
            let min_rate_hz = self.link.streams.min_rate_hz;
            self.streams_done = Some(stream_findings(&self.monitor, r, min_rate_hz, self.kind, t));
        } else if self.monitor.readiness() != Readiness::Pending {
            // Nothing to measure (motion capture without the IMU stream).
            self.streams_done = Some(Vec::new());
        } else if let Some(line) = self.monitor.progress(t) {
            tracing::info!("{line}");
        }
    }

    /// Every wanted parameter read (or found absent) and the streams judged.
    fn finished(&self) -> bool {
        let params_done = judge::wanted(&self.ctx, &self.values)
            .iter()
            .all(|n| self.values.contains_key(n));
        params_done && self.streams_done.is_some()
    }

    /// The findings: an armed vehicle first, then the parameters', then the streams'.
    fn report(self, connection: &str) -> Report {
        let (mode, armed) = self.first.unwrap_or_default();
        let mut findings = judge::judge(&self.ctx, &self.values);
        if armed {
            findings.insert(
                0,
                Finding {
                    severity: Severity::Blocks,
                    param: "armed".into(),
                    read: "armed".into(),
                    set: "disarmed".into(),
                    why: "the daemon refuses to start on a vehicle that is already armed".into(),
                },
            );
        }
        findings.extend(self.streams_done.unwrap_or_default());
        let worst = judge::worst(&findings);
        Report {
            autopilot: self.kind.name(),
            connection: connection.to_string(),
            system: self.target.0,
            component: self.target.1,
            mode,
            armed,
            findings,
            parameters: self.values,
            statustext: self.texts,
            worst,
            passed: worst < Severity::Unsafe,
        }
    }
}

/// A finished stream request: its outcome to the monitor, and ArduPilot's fallback sent.
async fn stream_outcome(
    o: &Outcome,
    monitor: &mut StreamMonitor,
    target: (u8, u8),
    conn: &mut MavConnection,
) {
    if !monitor.owns(o.label()) {
        return;
    }
    let ack = match o {
        Outcome::Accepted { .. } => streams::Ack::Accepted,
        Outcome::Refused { result, .. } => streams::Ack::Refused(*result),
        Outcome::TimedOut { .. } => streams::Ack::NoAnswer,
    };
    tracing::info!("SET_MESSAGE_INTERVAL {}", o.describe());
    if let Some(fallback) = monitor.on_ack(o.label(), ack, target) {
        let _ = conn.send(&fallback).await;
    }
}

/// The streams' verdicts once the monitor has judged them.
fn stream_findings(
    m: &StreamMonitor,
    r: Readiness,
    min_rate_hz: f64,
    kind: AutopilotKind,
    wall: f64,
) -> Vec<Finding> {
    m.streams
        .iter()
        .map(|s| {
            let rate = s.rate_hz(wall);
            let good = r == Readiness::Ready || (s.count > 0 && rate >= min_rate_hz);
            Finding {
                severity: if good { Severity::Ok } else { Severity::Blocks },
                param: format!("stream {}", s.name),
                read: format!("{rate:.1} Hz"),
                set: if good {
                    String::new()
                } else {
                    format!(">= {min_rate_hz} Hz")
                },
                why: if good {
                    s.describe(wall)
                } else {
                    format!(
                        "{}; the daemon refuses to arm; {}",
                        s.describe(wall),
                        streams::stream_hint(kind, s.id)
                    )
                },
            }
        })
        .collect()
}

fn describe_heard(heard: &BTreeMap<String, u64>) -> String {
    if heard.is_empty() {
        return "nothing at all arrived (is the autopilot on, sending to this address, and \
                [link] connection right?)"
            .into();
    }
    let parts: Vec<String> = heard.iter().map(|(k, n)| format!("{n} x {k}")).collect();
    format!(
        "received only from others: {} (check [link] target_system / target_component)",
        parts.join(", ")
    )
}

fn refused(conn: &MavConnection) -> String {
    let r = conn.stats().refused;
    if r.total() == 0 {
        return String::new();
    }
    format!(
        "; link signing refused {} unsigned, {} badly signed, {} replayed frames (is the same \
         key set up on the autopilot?)",
        r.unsigned, r.bad_signature, r.replayed
    )
}

/// The report as text, one line per finding.
pub fn describe(r: &Report) -> String {
    let mut s = format!(
        "preflight: {} (system {}, component {}) on {}, {}{}\n",
        r.autopilot,
        r.system,
        r.component,
        r.connection,
        r.mode,
        if r.armed { ", ARMED" } else { ", disarmed" }
    );
    for f in &r.findings {
        let set = if f.set.is_empty() {
            String::new()
        } else {
            format!(" -> set {}", f.set)
        };
        s.push_str(&format!(
            "  {:<8} {} = {}{set}: {}\n",
            f.severity.label(),
            f.param,
            f.read,
            f.why
        ));
    }
    let count = |sev| r.findings.iter().filter(|f| f.severity == sev).count();
    let absent = r.parameters.values().filter(|v| v.is_none()).count();
    s.push_str(&format!(
        "preflight: {} parameters read ({} absent), {} findings: {} blocking, {} unsafe, {} \
         advisory, {} ok; {}",
        r.parameters.len(),
        absent,
        r.findings.len(),
        count(Severity::Blocks),
        count(Severity::Unsafe),
        count(Severity::Advisory),
        count(Severity::Ok),
        if r.passed {
            "all checked, nothing stops the flight or makes it unsafe"
        } else {
            "set the values above before flying"
        }
    ));
    s
}
