//! `quadpilot fly --preflight`: connect to the autopilot as the daemon does, read the
//! parameters the flight depends on, ask for and measure the state streams, and report each
//! setting that would stop the flight or make it unsafe, with the value to set. It never arms,
//! never changes the mode and sends no setpoint (docs/HARDWARE.md, "The preflight check").
//!
//! The link is the daemon's: [`fly::load`](super::load)'s configuration, the same connection,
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
use crate::link::connection::{Endpoint, MavConnection};
use crate::link::mavlink::modes;
use crate::link::mavlink::modes::AutopilotKind;
use crate::link::mavlink::status::statustext_str;
use crate::link::params::{name_of, request_read, ParamValue};
use crate::link::streams::{self, Readiness, StreamMonitor};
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
    use anyhow::Context as _;
    let link = &l.program.link;
    let f = &l.program.fly;
    let kind = link.autopilot;
    let endpoint = link.endpoint().map_err(|e| anyhow::anyhow!("{e}"))?;
    let signer = link.signer().map_err(|e| anyhow::anyhow!("{e}"))?;
    let mut conn = MavConnection::open(&endpoint, link.system_id, link.component_id)
        .await
        .with_context(|| format!("opening the autopilot link {endpoint}"))?;
    if let Some(s) = signer {
        conn.sign_with(std::sync::Arc::new(s));
    }
    let target = (link.target_system, link.target_component);
    let us = (link.system_id, link.component_id);
    conn.lock_onto(target.0, target.1);
    let profile = Profile::new(kind, f.ardupilot_mode, f.handover_mode);
    let vicon = f.state_source == super::source::SourceKind::Vicon;
    let sc = &link.streams;
    let mut ctx = Context {
        kind,
        vicon,
        forward: f.forward_mocap,
        serial: matches!(endpoint, Endpoint::Serial { .. }),
        control_period_s: l.vehicle.control_dt(),
        stream_bytes_per_s: judge::stream_bytes_per_s(kind, sc.state_rate_hz, sc.imu_rate_hz),
        hover_throttle: link.thrust_curve.hover_throttle,
        rc_signal: None,
    };
    // The streams the daemon would fly on, asked for and measured as it does.
    let mut monitor = StreamMonitor::new(
        sc.clone(),
        kind,
        !vicon,
        !vicon || f.mocap.derivatives == super::source::Derivatives::Imu,
    );
    if vicon {
        monitor = monitor.with_state_period(1.0 / f.mocap.rate_hz);
    }
    let mut commander = Commander::new(link.command_timeout_s, link.command_retries + 1);
    let epoch = Instant::now();
    let now = || epoch.elapsed().as_secs_f64();
    let mut values: Values = BTreeMap::new();
    let mut pending: BTreeMap<String, Pending> = BTreeMap::new();
    let mut first: Option<(String, bool)> = None;
    let mut texts: Vec<String> = Vec::new();
    // What arrived from others while no HEARTBEAT came (for the timeout's message).
    let mut heard: BTreeMap<String, u64> = BTreeMap::new();
    let mut wrong_stack: Option<AutopilotKind> = None;
    let mut streams_done: Option<Vec<Finding>> = None;
    let mut heartbeat = tokio::time::interval(Duration::from_secs(1));
    let mut poll = tokio::time::interval(Duration::from_millis(20));
    poll.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    let heartbeat_wait_s = f.handshake_timeout_s;
    tracing::info!(
        "preflight: waiting for the {} autopilot (system {}, component {}) on {endpoint}",
        kind.name(),
        target.0,
        target.1
    );
    loop {
        tokio::select! {
            frame = conn.recv() => {
                let Ok(fr) = frame else { continue };
                let sender = (fr.header.system_id as u8, fr.header.component_id);
                if conn.last_stranger().is_some() || sender != target {
                    if first.is_none() {
                        let from = match conn.last_stranger() {
                            Some(a) => format!(" from {a}"),
                            None => String::new(),
                        };
                        *heard
                            .entry(format!(
                                "{} (system {}, component {}{from})",
                                mavlink::Message::message_name(&fr.msg),
                                sender.0,
                                sender.1
                            ))
                            .or_default() += 1;
                    }
                    continue;
                }
                let t = now();
                match &fr.msg {
                    MavMessage::HEARTBEAT(hb) => match profile.status(hb, t, sender.0, sender.1) {
                        Ok(st) => {
                            if first.is_none() {
                                first = Some((st.mode_name.to_string(), st.armed));
                                tracing::info!(
                                    "preflight: {} in {}{}; reading parameters, measuring streams",
                                    kind.name(),
                                    st.mode_name,
                                    if st.armed { ", ARMED" } else { "" }
                                );
                                for (cmd, label) in monitor.on_heartbeat(t, target) {
                                    commander.submit(cmd, label);
                                }
                            }
                        }
                        Err(NotOurs::OtherStack(k)) => wrong_stack = Some(k),
                        Err(_) => {}
                    },
                    MavMessage::COMMAND_ACK(ack)
                        if (ack.target_system == 0 || ack.target_system == us.0)
                            && (ack.target_component == 0 || ack.target_component == us.1) =>
                    {
                        if let Some(o) = commander.on_ack(ack, t) {
                            stream_outcome(&o, &mut monitor, target, &mut conn).await;
                        }
                    }
                    MavMessage::PARAM_VALUE(v) => {
                        let name = name_of(&v.param_id);
                        // Only what was asked for (a ground station's PARAM_REQUEST_LIST
                        // makes the autopilot send every parameter on every link); a late
                        // answer after the last resend still counts.
                        if pending.remove(&name).is_some() || values.get(&name) == Some(&None) {
                            values.insert(name, Some(param_number(v, kind)));
                        }
                    }
                    MavMessage::STATUSTEXT(st) => {
                        let text = statustext_str(st);
                        commander.on_statustext(&text, st.severity, t);
                        monitor.on_statustext(&text, t);
                        if texts.len() < 64 {
                            texts.push(text);
                        }
                    }
                    msg => {
                        if let MavMessage::SYS_STATUS(s) = msg {
                            monitor.on_sys_status(s);
                            let rc = MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_RC_RECEIVER;
                            ctx.rc_signal = Some(s.onboard_control_sensors_health.contains(rc));
                        }
                        monitor.on_message(msg, t);
                    }
                }
            }
            _ = heartbeat.tick() => {
                // Our HEARTBEAT: ArduPilot sends STATUSTEXT only to links it has heard from.
                let _ = conn.send(&modes::onboard_heartbeat()).await;
            }
            _ = poll.tick() => {}
        }
        let t = now();
        if let Some(k) = wrong_stack {
            anyhow::bail!(
                "the autopilot on {endpoint} is {} but [link] autopilot = {}; not checking it",
                k.name(),
                kind.name()
            );
        }
        if first.is_none() {
            if t >= heartbeat_wait_s {
                anyhow::bail!(
                    "preflight: no HEARTBEAT from the {} autopilot (system {}, component {}) on \
                     {endpoint} in {heartbeat_wait_s} s ([fly] handshake_timeout_s); {}{}",
                    kind.name(),
                    target.0,
                    target.1,
                    describe_heard(&heard),
                    refused(&conn)
                );
            }
            continue;
        }
        // Parameters: what is wanted given what was read, WINDOW at a time, resent, then absent.
        let attempts = link.command_retries + 1;
        for name in judge::wanted(&ctx, &values) {
            if values.contains_key(&name) {
                continue;
            }
            let due = match pending.get(&name) {
                None => pending.len() < WINDOW,
                Some(p) => t - p.sent_at >= link.command_timeout_s,
            };
            if !due {
                continue;
            }
            let p = pending.entry(name.clone()).or_insert(Pending {
                sent_at: t,
                attempts: 0,
            });
            if p.attempts >= attempts {
                pending.remove(&name);
                values.insert(name, None);
                continue;
            }
            p.attempts += 1;
            p.sent_at = t;
            let _ = conn.send(&request_read(&name, target)).await;
        }
        let (cmd, outcome) = commander.poll(t);
        if let Some(c) = cmd {
            let _ = conn.send(&MavMessage::COMMAND_LONG(c)).await;
        }
        if let Some(o) = outcome {
            stream_outcome(&o, &mut monitor, target, &mut conn).await;
        }
        if streams_done.is_none() {
            if let Some((r, lines)) = monitor.update(t) {
                for line in &lines {
                    tracing::info!("{line}");
                }
                streams_done = Some(stream_findings(&monitor, r, sc.min_rate_hz, kind, t));
            } else if monitor.readiness() != Readiness::Pending {
                // Nothing to measure (motion capture without the IMU stream).
                streams_done = Some(Vec::new());
            } else if let Some(line) = monitor.progress(t) {
                tracing::info!("{line}");
            }
        }
        let params_done = judge::wanted(&ctx, &values)
            .iter()
            .all(|n| values.contains_key(n));
        if params_done && streams_done.is_some() {
            break;
        }
    }
    let (mode, armed) = first.unwrap_or_default();
    let mut findings = judge::judge(&ctx, &values);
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
    findings.extend(streams_done.unwrap_or_default());
    let worst = judge::worst(&findings);
    Ok(Report {
        autopilot: kind.name(),
        connection: link.connection.clone(),
        system: target.0,
        component: target.1,
        mode,
        armed,
        findings,
        parameters: values,
        statustext: texts,
        worst,
        passed: worst < Severity::Unsafe,
    })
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
