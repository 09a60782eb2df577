//! The emulator's I/O and clock: one UDP socket for MAVLink (to the configured peers and to
//! every address that sends a valid frame), one for the Vicon stream, and the loop that decides
//! when [`SitlCore`] steps — per setpoint in lockstep, on the wall clock in real time. A
//! graceful stop (SIGINT, SIGTERM, `--duration-s`) flushes the truth log.

use super::core::{Intake, Outbox, SitlCore};
use super::settings::ClockMode;
use super::signing::{EmulatorSigning, SetupOutcome};
use crate::link::codec::{decode_datagram_signed, DecodeError, Encoder, Frame};
use crate::link::signing::key_id;
use mavlink::dialects::common::MavMessage;
use std::net::SocketAddr;
use std::time::{Duration, Instant};
use tokio::net::UdpSocket;

/// At most this many peers learned from incoming traffic (a GCS, a daemon, a test client).
const MAX_LEARNED_PEERS: usize = 8;
/// Frames are packed into datagrams up to this size.
const DATAGRAM_MAX: usize = 1200;

pub struct Server {
    pub core: SitlCore,
    socket: UdpSocket,
    vicon_socket: Option<(UdpSocket, SocketAddr)>,
    peers: Vec<SocketAddr>,
    static_peers: usize,
    encoder: Encoder,
    signing: EmulatorSigning,
    rx: Vec<u8>,
    tx: Vec<u8>,
    duration_s: Option<f64>,
}

impl Server {
    pub async fn bind(
        core: SitlCore,
        bind: SocketAddr,
        peers: Vec<SocketAddr>,
        vicon_target: Option<SocketAddr>,
        duration_s: Option<f64>,
        signing: EmulatorSigning,
    ) -> std::io::Result<Self> {
        let socket = UdpSocket::bind(bind)
            .await
            .map_err(|e| std::io::Error::new(e.kind(), format!("binding {bind}: {e}")))?;
        let vicon_socket = match vicon_target {
            Some(t) => {
                let any: SocketAddr = if t.is_ipv4() {
                    (std::net::Ipv4Addr::UNSPECIFIED, 0).into()
                } else {
                    (std::net::Ipv6Addr::UNSPECIFIED, 0).into()
                };
                Some((UdpSocket::bind(any).await?, t))
            }
            None => None,
        };
        let mut encoder = Encoder::new(core.cfg.system_id, core.cfg.component_id);
        encoder.set_signer(signing.signer().cloned());
        if let Some(s) = signing.signer() {
            tracing::info!("MAVLink 2 signing on (key {})", key_id(&s.key().0));
        }
        Ok(Self {
            signing,
            core,
            socket,
            vicon_socket,
            static_peers: peers.len(),
            peers,
            encoder,
            rx: vec![0u8; 65536],
            tx: Vec::with_capacity(2 * DATAGRAM_MAX),
            duration_s,
        })
    }

    pub fn local_addr(&self) -> std::io::Result<SocketAddr> {
        self.socket.local_addr()
    }

    /// The signing key's id while signing is on.
    pub fn signing_key_id(&self) -> Option<String> {
        self.signing.signer().map(|s| key_id(&s.key().0))
    }

    pub fn peers(&self) -> &[SocketAddr] {
        &self.peers
    }

    fn learn(&mut self, from: SocketAddr) {
        if self.peers.contains(&from) {
            return;
        }
        if self.peers.len() >= self.static_peers + MAX_LEARNED_PEERS {
            self.peers.remove(self.static_peers);
        }
        tracing::info!("new MAVLink peer {from}");
        self.peers.push(from);
    }

    async fn flush(&mut self, out: &mut Outbox) {
        if let (Some(bytes), Some((sock, target))) = (out.vicon.take(), &self.vicon_socket) {
            if let Err(e) = sock.send_to(&bytes, *target).await {
                tracing::debug!("vicon send to {target}: {e}");
            }
        }
        if out.mavlink.is_empty() {
            return;
        }
        let mut start = 0;
        self.tx.clear();
        let msgs = std::mem::take(&mut out.mavlink);
        for m in &msgs {
            self.encoder.encode_into(m, &mut self.tx);
            if self.tx.len() - start >= DATAGRAM_MAX {
                self.send_datagram(start, self.tx.len()).await;
                start = self.tx.len();
            }
        }
        if self.tx.len() > start {
            self.send_datagram(start, self.tx.len()).await;
        }
        out.mavlink = msgs;
        out.mavlink.clear();
    }

    async fn send_datagram(&self, a: usize, b: usize) {
        for p in &self.peers {
            // A peer that is not listening (yet) is normal for UDP; never fatal.
            if let Err(e) = self.socket.send_to(&self.tx[a..b], p).await {
                tracing::debug!("send to {p}: {e}");
            }
        }
    }

    /// SETUP_SIGNING, answered as the profile's stack does.
    fn setup_signing(
        &mut self,
        m: &mavlink::dialects::common::SETUP_SIGNING_DATA,
        from: SocketAddr,
    ) {
        let c = &self.core.cfg;
        let for_us = (m.target_system == c.system_id || m.target_system == 0)
            && (m.target_component == c.component_id || m.target_component == 0);
        match self.signing.on_setup(m, for_us, self.core.autopilot.armed) {
            SetupOutcome::NotForUs => {}
            SetupOutcome::Refused { text } => {
                tracing::warn!("SETUP_SIGNING from {from} refused");
                if let Some((sev, t)) = text {
                    self.core.autopilot.statustext(sev, t);
                }
            }
            SetupOutcome::KeySet(id, text) => {
                tracing::info!("SETUP_SIGNING from {from}: signing on (key {id})");
                self.encoder.set_signer(self.signing.signer().cloned());
                if let Some((sev, t)) = text {
                    self.core.autopilot.statustext(sev, t);
                }
            }
            SetupOutcome::Off => {
                tracing::info!("SETUP_SIGNING from {from}: signing off");
                self.encoder.set_signer(None);
            }
        }
    }

    /// Frames refused for their signature so far.
    pub fn signing_refused(&self) -> crate::link::signing::SigningStats {
        self.signing.refused
    }

    fn log_events(&mut self) {
        for e in self.core.drain_events() {
            tracing::info!(t = format!("{:.3}", self.core.t), "{e}");
        }
    }

    fn done(&self) -> bool {
        self.duration_s
            .map(|d| self.core.t >= d - 1e-9)
            .unwrap_or(false)
    }

    /// Run until a stop signal or the duration limit.
    pub async fn run(mut self) -> std::io::Result<SitlCore> {
        let mut pacing = Pacing::new(&self.core);
        let mut tick = tokio::time::interval(Duration::from_secs_f64(self.core.dt));
        tick.set_missed_tick_behavior(if pacing.lockstep {
            tokio::time::MissedTickBehavior::Delay
        } else {
            tokio::time::MissedTickBehavior::Burst
        });
        let mut out = Outbox::default();
        let mut stop = Box::pin(shutdown_signal());
        loop {
            if self.done() {
                break;
            }
            tokio::select! {
                r = self.socket.recv_from(&mut self.rx) => {
                    let (n, from) = match r {
                        Ok(x) => x,
                        Err(e) => {
                            // ICMP "port unreachable" from a peer that went away, on some
                            // systems; not a reason to stop.
                            tracing::debug!("recv: {e}");
                            continue;
                        }
                    };
                    self.on_datagram(n, from, &mut out, &mut pacing);
                    self.flush(&mut out).await;
                    self.log_events();
                }
                _ = tick.tick() => {
                    self.on_tick(&mut out, &mut pacing);
                    self.flush(&mut out).await;
                    self.log_events();
                    if self.core.steps.is_multiple_of(50) {
                        let _ = self.core.flush_log();
                    }
                }
                _ = &mut stop => {
                    tracing::info!("stop signal");
                    break;
                }
            }
        }
        self.log_events();
        let r = self.signing.refused;
        if r.total() > 0 {
            tracing::info!(
                unsigned = r.unsigned,
                bad_signature = r.bad_signature,
                replayed = r.replayed,
                "frames refused by MAVLink signing"
            );
        }
        self.core.flush_log()?;
        Ok(self.core)
    }

    /// The `n` bytes received from `from`: each frame taken in; in lockstep a setpoint steps
    /// the simulation.
    fn on_datagram(&mut self, n: usize, from: SocketAddr, out: &mut Outbox, pacing: &mut Pacing) {
        let frames = self.decode(n, from);
        if !frames.is_empty() {
            self.learn(from);
        }
        for f in &frames {
            if let MavMessage::SETUP_SIGNING(m) = &f.msg {
                self.setup_signing(m, from);
                self.core.drain_responses(out);
                continue;
            }
            let intake = self.core.intake(f);
            self.core.drain_responses(out);
            if intake == Intake::Setpoint {
                pacing.last_setpoint_wall = Some(Instant::now());
                if pacing.lockstep && !self.done() {
                    self.core.step(out);
                }
            }
        }
    }

    /// The frames of the `n` bytes received from `from`; those refused for their signature
    /// and those that do not decode are counted and logged.
    fn decode(&mut self, n: usize, from: SocketAddr) -> Vec<Frame> {
        let mut frames = Vec::new();
        let mut bad = 0u64;
        let mut refused = Vec::new();
        let signer = self.signing.signer().cloned();
        let data = self.rx.get(..n).unwrap_or_default();
        decode_datagram_signed(
            data,
            signer.as_deref(),
            |f| frames.push(f),
            |e| {
                if let DecodeError::Refused { verdict, .. } = e {
                    refused.push((verdict, e));
                    return;
                }
                bad += 1;
                tracing::debug!("bad frame from {from}: {e}");
            },
        );
        for (v, e) in refused {
            if self.signing.refused.count(v) {
                tracing::warn!(
                    unsigned = self.signing.refused.unsigned,
                    bad_signature = self.signing.refused.bad_signature,
                    replayed = self.signing.refused.replayed,
                    "from {from}: {e}"
                );
            }
        }
        if bad > 0 {
            self.core.stats.bad_frames += bad;
            if self.core.stats.bad_frames == bad || self.core.stats.bad_frames.is_multiple_of(100) {
                tracing::warn!(
                    total = self.core.stats.bad_frames,
                    "bad MAVLink frames from {from}"
                );
            }
        }
        frames
    }

    /// A wall-clock tick: in real time (or in lockstep once setpoints stopped) the simulation
    /// steps; in lockstep heartbeats go out on the wall clock when simulated time sent none.
    fn on_tick(&mut self, out: &mut Outbox, pacing: &mut Pacing) {
        let idle = pacing
            .last_setpoint_wall
            .map(|w| w.elapsed() >= pacing.idle_timeout)
            .unwrap_or(false);
        if !pacing.lockstep || idle {
            self.core.step(out);
        }
        // Heartbeats on the wall clock when simulated time did not send one.
        if pacing.lockstep && pacing.last_status_wall.elapsed() >= pacing.hb_period {
            if self.core.steps == pacing.last_hb_steps
                || pacing.last_setpoint_wall.is_none()
                || idle
            {
                self.core.wall_status(out);
            }
            pacing.last_hb_steps = self.core.steps;
            pacing.last_status_wall = Instant::now();
        }
    }
}

/// What the wall clock decides in the emulator's loop: whether setpoints still come (lockstep
/// runs on in real time when they stop) and when heartbeats last went out.
struct Pacing {
    lockstep: bool,
    /// Setpoints stopped this long ago: the simulation runs on in real time.
    idle_timeout: Duration,
    hb_period: Duration,
    last_setpoint_wall: Option<Instant>,
    last_status_wall: Instant,
    /// The step count at the last wall-clock heartbeat check.
    last_hb_steps: u64,
}

impl Pacing {
    fn new(core: &SitlCore) -> Self {
        let hb_period = Duration::from_secs_f64(1.0 / core.cfg.rates.heartbeat_hz);
        let now = Instant::now();
        Pacing {
            lockstep: core.cfg.clock == ClockMode::Lockstep,
            idle_timeout: Duration::from_secs_f64(core.cfg.lockstep_idle_timeout_s),
            hb_period,
            last_setpoint_wall: None,
            last_status_wall: now.checked_sub(hb_period).unwrap_or(now),
            last_hb_steps: u64::MAX,
        }
    }
}

async fn shutdown_signal() {
    #[cfg(unix)]
    {
        use tokio::signal::unix::{signal, SignalKind};
        match signal(SignalKind::terminate()) {
            Ok(mut term) => {
                tokio::select! {
                    _ = tokio::signal::ctrl_c() => {}
                    _ = term.recv() => {}
                }
            }
            Err(_) => {
                let _ = tokio::signal::ctrl_c().await;
            }
        }
    }
    #[cfg(not(unix))]
    {
        let _ = tokio::signal::ctrl_c().await;
    }
}
