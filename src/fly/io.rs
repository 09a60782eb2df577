//! The daemon's I/O side: one tokio task that owns the MAVLink connection (and the Vicon socket
//! when motion capture is the state source) and does everything that waits on the outside:
//! receives and stamps state, watches the autopilot's HEARTBEAT, sends our 1 Hz HEARTBEAT,
//! streams the control loop's setpoints, carries its commands to the autopilot with
//! acknowledgement and retries ([`Commander`]), forwards the mocap pose, and reports the
//! autopilot's STATUSTEXT to the log.
//!
//! It meets the control thread only through lock-free triple buffers (state, status, command
//! reports: written here) and bounded channels (setpoints, requests: read here), so nothing the
//! network does can stall a tick.

use super::commander::{Commander, Outcome};
use super::config::MocapForward;
use super::pilot::{AckOutcome, AutopilotCommand, CommandReport, Request, Setpoint};
use super::profile::{AutopilotStatus, NotOurs, Profile};
use super::source::{Input, MocapPose, StateSource};
use crate::flightlog::LogSender;
use crate::frames;
use crate::link::codec::Frame;
use crate::link::connection::{Endpoint, MavConnection};
use crate::link::mavlink::status::statustext_str;
use crate::link::mavlink::{command, modes, setpoint, state, status};
use crate::link::streams::{self, Readiness, StreamMonitor};
use crate::link::vicon;
use crate::link::LinkConfig;
use crate::operator::latest;
use crate::physics::QuadState;
use mavlink::dialects::common::*;
use std::time::{Duration, Instant};
use tokio::net::UdpSocket;
use tokio::sync::{mpsc, watch};

/// What the I/O task is set up with.
pub struct IoSetup {
    pub link: LinkConfig,
    pub profile: Profile,
    pub source: Box<dyn StateSource>,
    /// Receive the Vicon stream (object name, world frame) on this socket.
    pub vicon: Option<(UdpSocket, String, frames::MocapWorld)>,
    pub forward: MocapForward,
    /// Publish the autopilot's state only when its lockstep burst ends (SYSTEM_TIME), so one
    /// burst is one tick.
    pub publish_on_system_time: bool,
    /// The state streams to ask for and check.
    pub streams: StreamMonitor,
    /// What state can be true (`[safety.plausible]`).
    pub plausible: super::plausible::PlausibleConfig,
    /// Vicon camera rate, Hz: frame numbers / this is the motion-capture sample time.
    pub mocap_rate_hz: f64,
    /// MAVLink 2 signing of the autopilot link (`[link] signing_key`).
    pub signer: Option<std::sync::Arc<crate::link::signing::Signer>>,
    pub epoch: Instant,
}

/// The I/O task's ends of the channels.
pub struct IoEnds {
    pub state: latest::Writer<Option<QuadState>>,
    pub autopilot: latest::Writer<AutopilotStatus>,
    pub report: latest::Writer<CommandReport>,
    pub setpoints: mpsc::Receiver<Setpoint>,
    pub requests: mpsc::Receiver<Request>,
    pub log: LogSender,
    /// Turns true when the control loop has ended: flush and stop.
    pub stop: watch::Receiver<bool>,
    /// Told once whether the link opened (the daemon refuses to start when it did not).
    pub opened: std::sync::mpsc::Sender<Result<(), String>>,
}

/// What the I/O task measured.
#[derive(Debug, Clone, Default)]
pub struct IoStats {
    /// State receive to setpoint on the wire, µs, one per setpoint sent (capped).
    pub latency_us: Vec<f32>,
    pub setpoints_sent: u64,
    pub state_samples: u64,
    pub mocap_bad: u64,
    pub link_bad_frames: u64,
    /// Frames the link's signing refused.
    pub refused_signing: crate::link::signing::SigningStats,
    /// The autopilot's clock minus ours, ns, from the last TIMESYNC round trip.
    pub timesync_offset_ns: Option<i64>,
    /// Round trip of that TIMESYNC, ns.
    pub timesync_rtt_ns: Option<i64>,
    /// TIMESYNC requests of the autopilot answered.
    pub timesync_answered: u64,
    /// Frames from anyone but the autopilot (another system or component, or another address
    /// on UDP): ignored.
    pub foreign_frames: u64,
    /// Commands addressed to the daemon, answered MAV_RESULT_UNSUPPORTED.
    pub commands_answered: u64,
    /// State samples refused as implausible (`[safety.plausible]`).
    pub implausible_states: u64,
}

const LATENCY_SAMPLES: usize = 1 << 20;

/// Whether an event's handling goes on to the housekeeping after it ([`IoTask::tend`]): a
/// frame that is not the autopilot's, a refused state sample or a setpoint not streamed does
/// not.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum AfterEvent {
    Tend,
    Skip,
}

/// Run until `stop` turns true. Errors only when the link cannot be used at all.
pub async fn run(s: IoSetup, e: IoEnds) -> crate::Result<IoStats> {
    let mut io = IoTask::open(s, e).await?;
    let mut vicon_buf = vec![0u8; 2048];
    let hb_period = Duration::from_secs_f64(1.0 / io.s.link.heartbeat_hz.max(0.1));
    let mut heartbeat = tokio::time::interval(hb_period);
    heartbeat.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let mut poll = tokio::time::interval(Duration::from_millis(20));
    poll.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    loop {
        let after = tokio::select! {
            biased;
            _ = io.e.stop.changed() => break,
            frame = io.conn.recv() => match frame {
                Ok(f) => io.on_frame(f).await,
                Err(err) => {
                    // UDP errors (ICMP port unreachable when the peer is gone) are not
                    // fatal: the heartbeat ages and the gate acts.
                    tracing::debug!("link receive: {err}");
                    AfterEvent::Skip
                }
            },
            got = recv_vicon(&io.s.vicon, &mut vicon_buf) => match got {
                Some(n) => io.on_vicon(vicon_buf.get(..n).unwrap_or(&[])).await,
                None => AfterEvent::Skip,
            },
            Some(sp) = io.e.setpoints.recv() => io.on_setpoint(sp).await,
            Some(r) = io.e.requests.recv() => {
                io.on_request(r);
                AfterEvent::Tend
            }
            _ = heartbeat.tick() => {
                io.on_heartbeat_tick().await;
                AfterEvent::Tend
            }
            _ = poll.tick() => AfterEvent::Tend,
        };
        if after == AfterEvent::Tend {
            io.tend().await;
        }
    }
    Ok(io.close())
}

/// Seconds, milliseconds and nanoseconds since `epoch` (our clock).
fn secs(epoch: Instant) -> f64 {
    epoch.elapsed().as_secs_f64()
}

fn boot_ms(epoch: Instant) -> u32 {
    epoch.elapsed().as_millis() as u32
}

fn now_ns(epoch: Instant) -> i64 {
    epoch.elapsed().as_nanos().min(i64::MAX as u128) as i64
}

/// The I/O task between events: the link, the channels, and what it remembers.
struct IoTask {
    s: IoSetup,
    e: IoEnds,
    conn: MavConnection,
    endpoint: Endpoint,
    /// The autopilot's ids, and ours.
    target: (u8, u8),
    us: (u8, u8),
    signed_link: bool,
    strangers: Strangers,
    plausible: Plausible,
    replies: ReplyBudget,
    commander: Commander,
    stats: IoStats,
    /// Setpoints go out (until a hand-over).
    streaming: bool,
    report: CommandReport,
    wrong_stack_reported: bool,
    /// In lockstep, the state waiting for its burst's SYSTEM_TIME.
    pending_state: Option<QuadState>,
    /// The autopilot's newest HEARTBEAT status, republished every 50 ms with the streams'
    /// verdict and period and the newest frame's time (its `t` stays the HEARTBEAT's).
    last_status: Option<AutopilotStatus>,
    next_period_publish: f64,
    link_t: f64,
    timesync: TimeSync,
    heartbeat_wait: HeartbeatWait,
    refusals: SigningRefusals,
    clock_nudged: bool,
    unsigned_told: bool,
    /// REQUEST_DATA_STREAM fallbacks to send.
    fallbacks: Vec<MavMessage>,
}

impl IoTask {
    /// Open the link (telling `e.opened` whether it did), sign it if set up, lock onto the
    /// autopilot.
    async fn open(mut s: IoSetup, e: IoEnds) -> crate::Result<Self> {
        use anyhow::Context;
        let endpoint = s.link.endpoint().map_err(|err| anyhow::anyhow!("{err}"))?;
        let conn = MavConnection::open(&endpoint, s.link.system_id, s.link.component_id)
            .await
            .with_context(|| format!("opening the autopilot link {endpoint}"));
        let mut conn = match conn {
            Ok(c) => {
                let _ = e.opened.send(Ok(()));
                c
            }
            Err(err) => {
                let _ = e.opened.send(Err(format!("{err:#}")));
                return Err(err);
            }
        };
        let signed_link = s.signer.is_some();
        match s.signer.take() {
            Some(signer) => {
                let line = format!(
                    "link {endpoint} open, signed (key {}, link id {}): unsigned frames are refused",
                    crate::link::signing::key_id(&signer.key().0),
                    s.link.signing_link_id
                );
                tracing::info!("{line}");
                e.log.event(&line);
                conn.sign_with(signer);
            }
            None => e.log.event(&format!("link {endpoint} open")),
        }
        let target = (s.link.target_system, s.link.target_component);
        conn.lock_onto(target.0, target.1);
        Ok(Self {
            us: (s.link.system_id, s.link.component_id),
            target,
            signed_link,
            strangers: Strangers::default(),
            plausible: Plausible::new(s.plausible.clone()),
            replies: ReplyBudget::default(),
            commander: Commander::new(s.link.command_timeout_s, s.link.command_retries + 1),
            stats: IoStats {
                latency_us: Vec::with_capacity(LATENCY_SAMPLES.min(1 << 16)),
                ..Default::default()
            },
            streaming: true,
            report: CommandReport::NONE,
            wrong_stack_reported: false,
            pending_state: None,
            last_status: None,
            next_period_publish: 0.0,
            link_t: f64::NEG_INFINITY,
            timesync: TimeSync::default(),
            heartbeat_wait: HeartbeatWait::new(s.link.streams.report_s),
            refusals: SigningRefusals::default(),
            clock_nudged: false,
            unsigned_told: false,
            fallbacks: Vec::new(),
            endpoint,
            conn,
            s,
            e,
        })
    }

    /// A frame from the link: commands addressed to us answered, anyone's but the
    /// autopilot's counted and dropped, the autopilot's taken.
    async fn on_frame(&mut self, f: Frame) -> AfterEvent {
        let t = secs(self.s.epoch);
        let stranger = self.conn.last_stranger();
        let sender = (f.header.system_id as u8, f.header.component_id);
        // A command addressed to us gets its COMMAND_ACK (the command protocol), from
        // whoever it came, at a bounded rate: the daemon takes no commands on the link.
        if let Some(ack) = answer_command(&f.msg, self.us, sender) {
            if self.replies.allow(t) {
                self.stats.commands_answered += 1;
                let _ = match stranger {
                    Some(addr) => self.conn.send_to(&ack, addr).await,
                    None => self.conn.send(&ack).await,
                };
            }
        }
        // Only the autopilot (its system and component, and on UDP the address of its
        // first HEARTBEAT) moves state, mode, armed, ACKs or where setpoints go.
        if stranger.is_some() || sender != self.target {
            self.stats.foreign_frames += 1;
            if let Some(line) = self.strangers.note(&f, sender, stranger, self.target, t) {
                tracing::warn!("{line}");
                self.e.log.event(&line);
            }
            return AfterEvent::Skip;
        }
        self.link_t = t;
        let from_target_system = f.header.system_id == self.target.0 as u32;
        match &f.msg {
            MavMessage::HEARTBEAT(hb) => self.on_heartbeat(&f, hb, t),
            MavMessage::COMMAND_ACK(ack)
                if addressed_to(ack.target_system, ack.target_component, self.us) =>
            {
                if let Some(o) = self.commander.on_ack(ack, t) {
                    self.finished(&o);
                }
            }
            MavMessage::TIMESYNC(ts) if from_target_system => {
                self.on_timesync(ts, f.header.system_id as u8, f.header.component_id)
                    .await
            }
            MavMessage::STATUSTEXT(st) => self.on_statustext(st, from_target_system, t),
            MavMessage::SYSTEM_TIME(_) if self.s.publish_on_system_time => {
                if let Some(st) = self.pending_state.take() {
                    self.stats.state_samples += 1;
                    self.e.state.publish(Some(st));
                }
            }
            msg => return self.on_state_message(msg, from_target_system, t),
        }
        AfterEvent::Tend
    }

    /// The autopilot's HEARTBEAT: its status published, the streams asked for at the first.
    fn on_heartbeat(&mut self, f: &Frame, hb: &HEARTBEAT_DATA, t: f64) {
        if f.signed && !self.signed_link && !self.unsigned_told {
            self.unsigned_told = true;
            let line = "the autopilot signs its frames (MAVLink 2 signing is set up \
                on it), and it refuses unsigned commands: set [link] signing_key to \
                its key (docs/FLY.md, \"Signing\")";
            tracing::warn!("{line}");
            self.e.log.event(line);
        }
        let target = self.target;
        match self
            .s
            .profile
            .status(hb, t, f.header.system_id as u8, f.header.component_id)
        {
            Ok(mut st) if f.header.system_id == target.0 as u32 => {
                for (cmd, label) in self.s.streams.on_heartbeat(t, target) {
                    self.e.log.event(&format!(
                        "asking for {label} at {:.0} Hz (MAV_CMD_SET_MESSAGE_INTERVAL, {:.0} us)",
                        1e6 / cmd.param2.max(1.0) as f64,
                        cmd.param2
                    ));
                    self.commander.submit(cmd, label);
                }
                st.streams = self.s.streams.readiness();
                st.state_period_s = self.s.streams.state_period_s(t).unwrap_or(f64::NAN);
                self.last_status = Some(st);
                self.e.autopilot.publish(st);
            }
            Ok(_) => {}
            Err(NotOurs::OtherStack(k)) if !self.wrong_stack_reported => {
                self.wrong_stack_reported = true;
                let msg = format!(
                    "the autopilot on the link is {} but [link] autopilot = {}; not flying it",
                    k.name(),
                    self.s.profile.kind.name()
                );
                tracing::error!("{msg}");
                self.e.log.event(&msg);
            }
            Err(_) => {}
        }
    }

    /// TIMESYNC: the autopilot's request answered, or the answer to ours measured.
    async fn on_timesync(&mut self, ts: &TIMESYNC_DATA, system: u8, component: u8) {
        let epoch = self.s.epoch;
        if ts.tc1 == 0 {
            // The autopilot's request: answer with our clock, its ts1 echoed.
            let answer = status::timesync(now_ns(epoch), ts.ts1, system, component);
            let _ = self.conn.send(&answer).await;
            self.stats.timesync_answered += 1;
        } else if let Some(line) = self.timesync.on_answer(ts.tc1, ts.ts1, now_ns(epoch)) {
            self.stats.timesync_offset_ns = self.timesync.offset_ns;
            self.stats.timesync_rtt_ns = self.timesync.rtt_ns;
            tracing::info!("{line}");
            self.e.log.event(&line);
        }
    }

    /// STATUSTEXT: to the commander (a refusal's reason), the stream monitor and the log.
    fn on_statustext(&mut self, st: &STATUSTEXT_DATA, from_target_system: bool, t: f64) {
        let text = statustext_str(st);
        self.commander.on_statustext(&text, st.severity, t);
        if from_target_system {
            self.s.streams.on_statustext(&text, t);
        }
        tracing::info!("autopilot says: {text}");
        self.e
            .log
            .event(&format!("autopilot ({:?}): {text}", st.severity));
    }

    /// Any other message of the autopilot's: measured as a stream, and fed to the state
    /// source; a plausible state is published (in lockstep, at its burst's SYSTEM_TIME).
    fn on_state_message(
        &mut self,
        msg: &MavMessage,
        from_target_system: bool,
        t: f64,
    ) -> AfterEvent {
        if from_target_system {
            if let MavMessage::SYS_STATUS(st) = msg {
                self.s.streams.on_sys_status(st);
            }
            self.s.streams.on_message(msg, t);
        }
        let Some(mut st) = self.s.source.feed(Input::Mavlink(msg), t) else {
            return AfterEvent::Tend;
        };
        st.t = t;
        // Judged on the autopilot's own clock: a lockstep SITL's runs faster than the
        // wall, a late datagram's sample is still its own.
        let sample_t = streams::sample_time_s(msg).map_or(t, |(_, at)| at);
        if !self
            .plausible
            .take(&QuadState { t: sample_t, ..st }, &self.e.log)
        {
            return AfterEvent::Skip;
        }
        if self.s.publish_on_system_time {
            self.pending_state = Some(st);
        } else {
            self.stats.state_samples += 1;
            self.e.state.publish(Some(st));
        }
        AfterEvent::Tend
    }

    /// A Vicon datagram: our object's pose fed to the state source, a plausible state
    /// published and forwarded to the autopilot as configured.
    async fn on_vicon(&mut self, datagram: &[u8]) -> AfterEvent {
        let t = secs(self.s.epoch);
        let Some((_, object, world)) = &self.s.vicon else {
            return AfterEvent::Skip;
        };
        let packet = match vicon::decode(datagram) {
            Ok(packet) => packet,
            Err(err) => {
                self.stats.mocap_bad += 1;
                let bad = self.stats.mocap_bad;
                if bad == 1 || bad % 100 == 0 {
                    tracing::warn!("bad Vicon datagram ({bad} so far): {err}");
                }
                return AfterEvent::Tend;
            }
        };
        let Some(o) = packet.find(object) else {
            return AfterEvent::Skip;
        };
        let (p, q) = o.pose_enu_flu(*world);
        let pose = MocapPose {
            frame: packet.frame_number,
            p,
            q,
        };
        let Some(st) = self.s.source.feed(Input::Mocap(&pose), t) else {
            return AfterEvent::Tend;
        };
        let sample_t = packet.frame_number as f64 / self.s.mocap_rate_hz;
        if !self
            .plausible
            .take(&QuadState { t: sample_t, ..st }, &self.e.log)
        {
            return AfterEvent::Skip;
        }
        self.stats.state_samples += 1;
        self.e.state.publish(Some(st));
        if let Some(m) = forward(self.s.forward, &st, self.s.epoch) {
            let _ = self.conn.send(&m).await;
        }
        AfterEvent::Tend
    }

    /// The control loop's setpoint: its wire values (computed once, by the pilot) sent as
    /// SET_ATTITUDE_TARGET, unless handed over.
    async fn on_setpoint(&mut self, sp: Setpoint) -> AfterEvent {
        if !self.streaming {
            return AfterEvent::Skip;
        }
        let epoch = self.s.epoch;
        let (sys, comp) = self.target;
        let msg = setpoint::set_attitude_target(sp.thrust, sp.rates_frd, sys, comp, boot_ms(epoch));
        if let Ok(true) = self.conn.send(&msg).await {
            self.stats.setpoints_sent += 1;
            if sp.state_t.is_finite() && self.stats.latency_us.len() < LATENCY_SAMPLES {
                self.stats
                    .latency_us
                    .push(((secs(epoch) - sp.state_t) * 1e6) as f32);
            }
        }
        AfterEvent::Tend
    }

    fn on_request(&mut self, r: Request) {
        request(
            r,
            &self.s.profile,
            self.target,
            &mut self.commander,
            &mut self.streaming,
            &self.e.log,
        );
    }

    /// Our 1 Hz HEARTBEAT (and a signed one to a sender whose signing clock is behind), and
    /// our TIMESYNC request.
    async fn on_heartbeat_tick(&mut self) {
        let _ = self.conn.send(&modes::onboard_heartbeat()).await;
        // A signed sender whose clock is behind ours: one signed HEARTBEAT moves it on.
        if let Some(addr) = self.conn.clock_behind() {
            if self
                .conn
                .send_to(&modes::onboard_heartbeat(), addr)
                .await
                .is_ok()
            {
                let line = format!(
                    "link signing: {addr} signs with this key but its timestamps are more \
                     than a minute behind ours (an autopilot whose signing clock restarted \
                     from its stored key); sent it a signed HEARTBEAT to move its clock on"
                );
                if !self.clock_nudged {
                    tracing::info!("{line}");
                    self.e.log.event(&line);
                }
                self.clock_nudged = true;
            }
        }
        // Our own TIMESYNC request, at the heartbeat rate: the round trip gives the
        // offset between the autopilot's clock and ours, so the logs line up.
        let ts1 = now_ns(self.s.epoch);
        self.timesync.sent(ts1);
        let (sys, comp) = self.target;
        let _ = self.conn.send(&status::timesync(0, ts1, sys, comp)).await;
    }

    /// After an event: commands due for a (re)send or timed out, then the streams.
    async fn tend(&mut self) {
        let (cmd, outcome) = self.commander.poll(secs(self.s.epoch));
        if let Some(c) = cmd {
            let _ = self.conn.send(&MavMessage::COMMAND_LONG(c)).await;
        }
        for m in self.fallbacks.drain(..) {
            let _ = self.conn.send(&m).await;
        }
        if let Some(o) = outcome {
            self.finished(&o);
        }
        self.tend_streams();
    }

    /// The streams: judged, reported while pending, and their period handed to the loop;
    /// signing refusals and the wait for the first HEARTBEAT said.
    fn tend_streams(&mut self) {
        let t = secs(self.s.epoch);
        if let Some(line) = self.refusals.due(t, self.conn.stats(), false) {
            tracing::warn!("{line}");
            self.e.log.event(&line);
        }
        if self.last_status.is_none() {
            let refused = &self.conn.stats().refused;
            if let Some(line) = self
                .heartbeat_wait
                .due(t, &self.endpoint, self.target.0, refused)
            {
                tracing::info!("{line}");
                self.e.log.event(&line);
            }
        }
        let mut changed = false;
        if let Some((r, lines)) = self.s.streams.update(t) {
            for l in &lines {
                match r {
                    Readiness::Short => tracing::error!("{l}"),
                    _ => tracing::info!("{l}"),
                }
                self.e.log.event(l);
            }
            changed = true;
        }
        if let Some(line) = self.s.streams.progress(t) {
            tracing::info!("{line}");
            self.e.log.event(&line);
        }
        if let Some(st) = &mut self.last_status {
            if changed || t >= self.next_period_publish {
                self.next_period_publish = t + 0.05;
                st.link_t = self.link_t;
                st.streams = self.s.streams.readiness();
                st.state_period_s = self.s.streams.state_period_s(t).unwrap_or(f64::NAN);
                self.e.autopilot.publish(*st);
            }
        }
    }

    /// A finished command: the handshake's go to the control loop, the stream requests' to
    /// the monitor (whose fallback requests are queued on `fallbacks` to send).
    fn finished(&mut self, o: &Outcome) {
        finished(
            o,
            &mut self.report,
            &mut self.s.streams,
            self.target,
            &mut self.fallbacks,
            &mut self.e,
        );
    }

    /// What the rate limits held back, said once at the end; the link's counts.
    fn close(mut self) -> IoStats {
        if let Some(line) = self.strangers.line(secs(self.s.epoch), true) {
            tracing::warn!("{line}");
            self.e.log.event(&line);
        }
        if let Some(line) = self
            .refusals
            .due(secs(self.s.epoch), self.conn.stats(), true)
        {
            tracing::warn!("{line}");
            self.e.log.event(&line);
        }
        self.stats.link_bad_frames = self.conn.stats().bad_frames;
        self.stats.refused_signing = self.conn.stats().refused;
        self.stats.implausible_states = self.plausible.check.refused;
        self.stats
    }
}

async fn recv_vicon(
    v: &Option<(UdpSocket, String, frames::MocapWorld)>,
    buf: &mut [u8],
) -> Option<usize> {
    match v {
        Some((sock, _, _)) => sock.recv(buf).await.ok(),
        None => std::future::pending().await,
    }
}

/// A finished command: the handshake's go to the control loop, the stream requests' to the
/// monitor (whose fallback requests are queued on `fallbacks` to send).
fn finished(
    o: &Outcome,
    report: &mut CommandReport,
    monitor: &mut StreamMonitor,
    target: (u8, u8),
    fallbacks: &mut Vec<MavMessage>,
    e: &mut IoEnds,
) {
    let text = o.describe();
    // SET_MESSAGE_INTERVAL outcomes belong to the stream monitor, not to the handshake.
    if monitor.owns(o.label()) {
        let ack = match o {
            Outcome::Accepted { .. } => streams::Ack::Accepted,
            Outcome::Refused { result, .. } => streams::Ack::Refused(*result),
            Outcome::TimedOut { .. } => streams::Ack::NoAnswer,
        };
        if let Some(fallback) = monitor.on_ack(o.label(), ack, target) {
            e.log.event(&format!(
                "{}: SET_MESSAGE_INTERVAL not honoured; asking with REQUEST_DATA_STREAM",
                o.label()
            ));
            fallbacks.push(fallback);
        }
        let line = format!("SET_MESSAGE_INTERVAL {text}");
        match o {
            Outcome::Accepted { .. } => tracing::info!("{line}"),
            _ => tracing::warn!("{line}"),
        }
        e.log.event(&line);
        return;
    }
    match o {
        Outcome::Accepted { .. } => tracing::info!("{text}"),
        _ => tracing::warn!("{text}"),
    }
    e.log.event(&text);
    report.seq += 1;
    report.command = AutopilotCommand::from_label(o.label());
    report.outcome = match o {
        Outcome::Accepted { .. } => AckOutcome::Accepted,
        Outcome::Refused { .. } | Outcome::TimedOut { .. } => AckOutcome::Refused,
    };
    e.report.publish(*report);
}

fn request(
    r: Request,
    profile: &Profile,
    target: (u8, u8),
    commander: &mut Commander,
    streaming: &mut bool,
    log: &LogSender,
) {
    let label = r.command().label();
    match r {
        Request::Offboard(m) => commander.submit(profile.set_mode(m, target), label),
        Request::Arm => commander.submit(profile.arm(true, false, target), label),
        Request::Disarm => commander.submit(profile.arm(false, false, target), label),
        Request::ForceDisarm => {
            let dropped = commander.preempt(profile.arm(false, true, target), label);
            if !dropped.is_empty() {
                log.event(&format!("kill preempts pending commands {dropped:?}"));
            }
        }
        Request::Handover => {
            *streaming = false;
            match profile.handover_mode() {
                Some(m) => {
                    log.event(&format!("setpoints stopped; requesting {}", m.name()));
                    commander.preempt(profile.set_mode(m, target), label);
                }
                None => log
                    .event("setpoints stopped; the autopilot's offboard-loss failsafe takes over"),
            }
        }
    }
}

/// The mocap pose for the autopilot's estimator, as configured.
fn forward(how: MocapForward, s: &QuadState, epoch: Instant) -> Option<MavMessage> {
    let usec = epoch.elapsed().as_micros() as u64;
    match how {
        MocapForward::None => None,
        MocapForward::Odometry => Some(state::odometry(
            s,
            usec,
            MavEstimatorType::MAV_ESTIMATOR_TYPE_MOCAP,
        )),
        MocapForward::VisionPositionEstimate => Some(state::vision_position_estimate(s, usec)),
    }
}

/// Our TIMESYNC round trips: the newest request's `ts1`, and the offset once answered.
#[derive(Debug, Default)]
struct TimeSync {
    pending_ts1: Option<i64>,
    offset_ns: Option<i64>,
    rtt_ns: Option<i64>,
    /// Offset last logged, and when (ns of our clock).
    logged: Option<(i64, i64)>,
}

impl TimeSync {
    fn sent(&mut self, ts1: i64) {
        self.pending_ts1 = Some(ts1);
    }

    /// An answer (`tc1` = the autopilot's time, `ts1` = ours echoed) arrived at `now`: the line
    /// to log, when this is the first offset or it moved by more than 1 ms (at most every 10 s).
    fn on_answer(&mut self, tc1: i64, ts1: i64, now: i64) -> Option<String> {
        if self.pending_ts1 != Some(ts1) || now < ts1 {
            return None; // someone else's exchange, or a stale answer
        }
        self.pending_ts1 = None;
        let rtt = now - ts1;
        let offset = tc1 - (ts1 + rtt / 2);
        self.offset_ns = Some(offset);
        self.rtt_ns = Some(rtt);
        let due = match self.logged {
            None => true,
            Some((o, at)) => (offset - o).abs() > 1_000_000 && now - at > 10_000_000_000,
        };
        if !due {
            return None;
        }
        self.logged = Some((offset, now));
        Some(format!(
            "timesync: autopilot clock = ours {} {:.3} s (round trip {:.2} ms); our clock is s since the daemon started",
            if offset >= 0 { "+" } else { "-" },
            offset.unsigned_abs() as f64 * 1e-9,
            rtt as f64 * 1e-6
        ))
    }
}

/// The plausibility check of every assembled state, its refusals logged (the first at once,
/// then at most every 2 s with the count).
struct Plausible {
    check: super::plausible::Plausibility,
    next_line: f64,
    since_line: u64,
}

impl Plausible {
    fn new(cfg: super::plausible::PlausibleConfig) -> Self {
        Self {
            check: super::plausible::Plausibility::new(cfg),
            next_line: f64::NEG_INFINITY,
            since_line: 0,
        }
    }

    /// `true` to publish `st`; a refused sample counts as missing.
    fn take(&mut self, st: &QuadState, log: &LogSender) -> bool {
        let Err(why) = self.check.check(st) else {
            return true;
        };
        self.since_line += 1;
        if st.t >= self.next_line {
            self.next_line = st.t + 2.0;
            let line = format!(
                "implausible state refused ({} since the last such line, {} in all): {why}; \
                 the last trusted state stands (p = [{:.2}, {:.2}, {:.2}] in the refused sample)",
                std::mem::take(&mut self.since_line),
                self.check.refused,
                st.p.x,
                st.p.y,
                st.p.z
            );
            tracing::warn!("{line}");
            log.event(&line);
        }
        false
    }
}

/// The COMMAND_ACK for a COMMAND_LONG or COMMAND_INT addressed to the daemon (`us`, or its
/// whole system with component 0): UNSUPPORTED, addressed back to `sender`.
fn answer_command(msg: &MavMessage, us: (u8, u8), sender: (u8, u8)) -> Option<MavMessage> {
    let (command, sys, comp) = match msg {
        MavMessage::COMMAND_LONG(c) => (c.command, c.target_system, c.target_component),
        MavMessage::COMMAND_INT(c) => (c.command, c.target_system, c.target_component),
        _ => return None,
    };
    (sys == us.0 && (comp == us.1 || comp == 0)).then(|| {
        command::command_ack(
            command,
            MavResult::MAV_RESULT_UNSUPPORTED,
            sender.0,
            sender.1,
        )
    })
}

/// An ACK for us: addressed to our system and component, or (older firmware) to nobody.
fn addressed_to(sys: u8, comp: u8, us: (u8, u8)) -> bool {
    (sys == 0 || sys == us.0) && (comp == 0 || comp == us.1)
}

/// Answers to commands, at most [`ReplyBudget::PER_S`] a second (a flood of commands must not
/// become a flood of answers).
#[derive(Debug, Default)]
struct ReplyBudget {
    window: f64,
    used: u32,
}

impl ReplyBudget {
    const PER_S: u32 = 10;

    fn allow(&mut self, t: f64) -> bool {
        if t - self.window >= 1.0 {
            self.window = t;
            self.used = 0;
        }
        self.used += 1;
        self.used <= Self::PER_S
    }
}

/// Frames from anyone but the autopilot: counted, and said at most every
/// [`Strangers::EVERY_S`] (the first at once).
#[derive(Debug, Default)]
struct Strangers {
    since_line: u64,
    /// Of those, frames with the autopilot's own ids from another address (a second autopilot
    /// on the network, or a spoofer; or, if it came first, the link locked onto the wrong one).
    impostors: u64,
    next_line: f64,
    /// The newest such frame: message, sender ids, address.
    newest: Option<(&'static str, (u8, u8), Option<std::net::SocketAddr>)>,
}

impl Strangers {
    const EVERY_S: f64 = 10.0;

    fn note(
        &mut self,
        f: &crate::link::codec::Frame,
        sender: (u8, u8),
        addr: Option<std::net::SocketAddr>,
        target: (u8, u8),
        t: f64,
    ) -> Option<String> {
        self.since_line += 1;
        self.impostors += (sender == target) as u64;
        self.newest = Some((mavlink::Message::message_name(&f.msg), sender, addr));
        self.line(t, false)
    }

    /// The line due at `t` (`flush`: whatever the time, if anything is unsaid).
    fn line(&mut self, t: f64, flush: bool) -> Option<String> {
        if self.since_line == 0 || (t < self.next_line && !flush) {
            return None;
        }
        self.next_line = t + Self::EVERY_S;
        let n = std::mem::take(&mut self.since_line);
        let impostors = match std::mem::take(&mut self.impostors) {
            0 => String::new(),
            k => format!(
                " ({k} of them with the autopilot's system and component ids, from another \
                 address than the one the link locked onto: a second autopilot or a spoofer)"
            ),
        };
        let (name, sender, addr) = self.newest.take()?;
        let from = match addr {
            Some(a) => format!(" at {a}, not the autopilot's address"),
            None => String::new(),
        };
        Some(format!(
            "ignored {n} frame(s) not from the autopilot{impostors} since the last such line; newest: {name} from \
             system {} component {}{from} (frames from others never change state, mode, ACKs or \
             where setpoints go)",
            sender.0,
            sender.1
        ))
    }
}

/// Frames the link's signing refused, in the flight log at most once a second.
#[derive(Debug, Default)]
struct SigningRefusals {
    logged: crate::link::signing::SigningStats,
    next_line: f64,
}

impl SigningRefusals {
    /// The line due at `t`, if any (`flush`: the last one, whatever the time).
    fn due(
        &mut self,
        t: f64,
        link: &crate::link::connection::LinkStats,
        flush: bool,
    ) -> Option<String> {
        let now = link.refused;
        if now == self.logged || (t < self.next_line && !flush) {
            return None;
        }
        let (a, b) = (now, self.logged);
        self.logged = now;
        self.next_line = t + 1.0;
        let kinds: Vec<String> = [
            (a.unsigned - b.unsigned, "unsigned"),
            (
                a.bad_signature - b.bad_signature,
                "badly signed (another key, or altered)",
            ),
            (a.replayed - b.replayed, "replayed"),
        ]
        .into_iter()
        .filter(|(n, _)| *n > 0)
        .map(|(n, what)| format!("{n} {what}"))
        .collect();
        Some(format!(
            "link signing refused {} frame(s) since the last such line; newest: {} (refused \
             frames never change state, mode, ACKs or where setpoints go)",
            kinds.join(", "),
            link.last_error.as_deref().unwrap_or("-")
        ))
    }
}

/// Before the autopilot's first HEARTBEAT: say what the link is waiting for every few seconds.
struct HeartbeatWait {
    every_s: f64,
    next: f64,
}

impl HeartbeatWait {
    fn new(every_s: f64) -> Self {
        Self {
            every_s,
            next: every_s,
        }
    }

    fn due(
        &mut self,
        t: f64,
        endpoint: &crate::link::connection::Endpoint,
        system: u8,
        refused: &crate::link::signing::SigningStats,
    ) -> Option<String> {
        if t < self.next {
            return None;
        }
        self.next = t + self.every_s;
        let mut line = format!(
            "connecting: no HEARTBEAT from the autopilot (system {system}) on {endpoint} after {t:.0} s; \
             check [link] connection, target_system, and that the autopilot sends to this address"
        );
        if refused.total() > 0 {
            line.push_str(&format!(
                "; the link is signed ([link] signing_key) and refused {} unsigned, {} badly signed \
                 and {} replayed frames: ",
                refused.unsigned, refused.bad_signature, refused.replayed
            ));
            line.push_str(if refused.replayed > refused.unsigned + refused.bad_signature {
                "they carry this key's signature with old timestamps, so the autopilot's signing \
                 clock is behind ours (it restarted from its stored key); the daemon sends it \
                 signed HEARTBEATs to move it on"
            } else {
                "is the same key set up on the autopilot?"
            });
        }
        Some(line)
    }
}

#[cfg(test)]
mod tests {
    use super::TimeSync;

    #[test]
    fn timesync_offset_is_the_autopilots_clock_minus_ours_at_mid_round_trip() {
        let mut ts = TimeSync::default();
        ts.sent(1_000_000_000);
        // The autopilot read its clock (5 s) at the middle of a 2 ms round trip.
        assert!(
            ts.on_answer(5_000_000_000, 999, 1_002_000_000).is_none(),
            "not ours"
        );
        let line = ts
            .on_answer(5_000_000_000, 1_000_000_000, 1_002_000_000)
            .unwrap();
        assert_eq!(ts.offset_ns, Some(3_999_000_000));
        assert_eq!(ts.rtt_ns, Some(2_000_000));
        assert!(
            line.contains("+ 3.999 s") && line.contains("2.00 ms"),
            "{line}"
        );
        // Answered once: a repeat is ignored.
        assert!(ts
            .on_answer(5_000_000_000, 1_000_000_000, 1_003_000_000)
            .is_none());
        // The same offset again is not logged again.
        ts.sent(2_000_000_000);
        assert!(ts
            .on_answer(5_999_500_000, 2_000_000_000, 2_001_000_000)
            .is_none());
        assert_eq!(ts.offset_ns, Some(3_999_000_000));
    }
}
