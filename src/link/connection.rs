//! Connection strings (`udpin:0.0.0.0:14540`, `udpout:127.0.0.1:14550`, `tcpout:HOST:PORT`,
//! `tcpin:HOST:PORT`, `serial:/dev/ttyACM0:921600`) and the tokio transports behind them.
//!
//! Parsing ([`Endpoint`]) is separate from I/O ([`MavConnection`]); the transport only moves
//! bytes and hands them to [`super::codec`], which decides what is a frame. Bad frames are
//! counted in [`LinkStats`] and logged, never fatal. `recv` is cancel-safe, so it can sit in a
//! `tokio::select!` next to timers.

use super::codec::{decode_datagram_signed, DecodeError, Encoder, Frame, StreamDecoder};
use super::signing::Signer;
use mavlink::dialects::common::MavMessage;
use std::collections::VecDeque;
use std::fmt;
use std::io;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::str::FromStr;
use std::sync::Arc;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::{TcpListener, TcpStream, UdpSocket};
use tokio::sync::mpsc;

/// `host:port` as written (resolved when the connection opens, so names like `localhost` work).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct HostPort {
    pub host: String,
    pub port: u16,
}

impl fmt::Display for HostPort {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        if self.host.contains(':') {
            write!(f, "[{}]:{}", self.host, self.port)
        } else {
            write!(f, "{}:{}", self.host, self.port)
        }
    }
}

impl HostPort {
    async fn resolve(&self) -> io::Result<SocketAddr> {
        let mut addrs = tokio::net::lookup_host((self.host.as_str(), self.port)).await?;
        addrs.next().ok_or_else(|| {
            io::Error::new(
                io::ErrorKind::NotFound,
                format!("{} resolves to no address", self),
            )
        })
    }
}

/// Where a MAVLink link goes.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Endpoint {
    /// Listen on a UDP address; reply to whoever sent the last valid frame.
    UdpIn(HostPort),
    /// Send to a UDP address from an ephemeral port; accept replies.
    UdpOut(HostPort),
    /// Listen for one TCP client at a time.
    TcpIn(HostPort),
    /// Connect to a TCP server.
    TcpOut(HostPort),
    /// A serial port at a baud rate.
    Serial { path: PathBuf, baud: u32 },
}

/// A connection string that does not parse.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct EndpointError {
    pub input: String,
    pub problem: String,
}

const FORMS: &str = "udpin:HOST:PORT, udpout:HOST:PORT, tcpin:HOST:PORT, tcpout:HOST:PORT, \
                     serial:/dev/DEVICE:BAUD (e.g. udpin:0.0.0.0:14540, serial:/dev/ttyACM0:921600)";

impl fmt::Display for EndpointError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "connection string {:?}: {}; allowed forms: {FORMS}",
            self.input, self.problem
        )
    }
}

impl std::error::Error for EndpointError {}

fn parse_host_port(input: &str, rest: &str) -> Result<HostPort, EndpointError> {
    let err = |problem: String| EndpointError {
        input: input.to_string(),
        problem,
    };
    let (host, port) = if let Some(v6) = rest.strip_prefix('[') {
        let (h, p) = v6
            .split_once("]:")
            .ok_or_else(|| err("an IPv6 host must be written [ADDR]:PORT".into()))?;
        (h, p)
    } else {
        rest.rsplit_once(':')
            .ok_or_else(|| err(format!("{rest:?} has no :PORT")))?
    };
    if host.is_empty() {
        return Err(err("the host is empty".into()));
    }
    if host.contains(':') && !rest.starts_with('[') {
        return Err(err("an IPv6 host must be written [ADDR]:PORT".into()));
    }
    let port: u16 = port
        .parse()
        .map_err(|_| err(format!("port {port:?} is not a number in 0..=65535")))?;
    Ok(HostPort {
        host: host.to_string(),
        port,
    })
}

impl FromStr for Endpoint {
    type Err = EndpointError;
    fn from_str(s: &str) -> Result<Self, EndpointError> {
        let err = |problem: String| EndpointError {
            input: s.to_string(),
            problem,
        };
        let (scheme, rest) = s
            .split_once(':')
            .ok_or_else(|| err("no scheme before ':'".into()))?;
        match scheme {
            "udpin" => Ok(Endpoint::UdpIn(parse_host_port(s, rest)?)),
            "udpout" | "udp" => Ok(Endpoint::UdpOut(parse_host_port(s, rest)?)),
            "tcpin" => Ok(Endpoint::TcpIn(parse_host_port(s, rest)?)),
            "tcpout" | "tcp" => Ok(Endpoint::TcpOut(parse_host_port(s, rest)?)),
            "serial" => {
                let (path, baud) = rest
                    .rsplit_once(':')
                    .ok_or_else(|| err("serial needs :BAUD after the device".into()))?;
                if path.is_empty() {
                    return Err(err("the serial device path is empty".into()));
                }
                let baud: u32 = baud
                    .parse()
                    .ok()
                    .filter(|b| (300..=20_000_000).contains(b))
                    .ok_or_else(|| {
                        err(format!("baud {baud:?} is not a number in 300..=20000000"))
                    })?;
                Ok(Endpoint::Serial {
                    path: PathBuf::from(path),
                    baud,
                })
            }
            other => Err(err(format!(
                "unknown scheme {other:?} (allowed: udpin, udpout, tcpin, tcpout, serial)"
            ))),
        }
    }
}

impl fmt::Display for Endpoint {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Endpoint::UdpIn(h) => write!(f, "udpin:{h}"),
            Endpoint::UdpOut(h) => write!(f, "udpout:{h}"),
            Endpoint::TcpIn(h) => write!(f, "tcpin:{h}"),
            Endpoint::TcpOut(h) => write!(f, "tcpout:{h}"),
            Endpoint::Serial { path, baud } => write!(f, "serial:{}:{baud}", path.display()),
        }
    }
}

/// Counters of one link, for status output and SYS_STATUS.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct LinkStats {
    pub frames_in: u64,
    pub frames_out: u64,
    pub bad_frames: u64,
    /// Frames of messages the common dialect does not define (PX4 and ArduPilot send a few,
    /// e.g. 514, 441): ignored, counted apart from bad frames.
    pub unknown_messages: u64,
    /// Outgoing frames dropped because no peer is known yet (udpin/tcpin before first contact).
    pub unsent: u64,
    /// UDP frames from an address other than the autopilot's, once the link locked onto it.
    pub stranger_frames: u64,
    /// Frames a signed link refused (unsigned, another key, replayed).
    pub refused: crate::link::signing::SigningStats,
    pub last_error: Option<String>,
}

impl LinkStats {
    fn bad(&mut self, e: &DecodeError) {
        if let DecodeError::UnknownMessage { msgid } = e {
            self.unknown_messages += 1;
            if self.unknown_messages == 1 {
                tracing::info!("ignoring message id {msgid} (not in the common dialect; others are counted, not logged)");
            } else {
                tracing::debug!("ignoring message id {msgid}");
            }
            return;
        }
        if let DecodeError::Refused { verdict, .. } = e {
            // Bounded: the first of each kind, then every 100th.
            if self.refused.count(*verdict) {
                tracing::warn!(
                    unsigned = self.refused.unsigned,
                    bad_signature = self.refused.bad_signature,
                    replayed = self.refused.replayed,
                    "{e}"
                );
            }
            self.last_error = Some(e.to_string());
            return;
        }
        self.bad_frames += 1;
        // The first, then every 100th: a noisy line must not flood the log.
        if self.bad_frames == 1 || self.bad_frames.is_multiple_of(100) {
            tracing::warn!(bad_frames = self.bad_frames, "bad MAVLink frame: {e}");
        } else {
            tracing::debug!("bad MAVLink frame: {e}");
        }
        self.last_error = Some(e.to_string());
    }
}

enum Transport {
    Udp {
        socket: UdpSocket,
        peer: Option<SocketAddr>,
        /// udpout: the peer is fixed; udpin: it is learnt from the autopilot's frames (see
        /// [`MavConnection::lock_onto`]).
        learn_peer: bool,
        /// The autopilot's address once its first HEARTBEAT came (udpout: the peer).
        locked: Option<SocketAddr>,
    },
    TcpIn {
        listener: TcpListener,
        stream: Option<TcpStream>,
    },
    TcpOut(TcpStream),
    Serial {
        rx: mpsc::Receiver<io::Result<Vec<u8>>>,
        tx: mpsc::Sender<Vec<u8>>,
    },
}

/// One MAVLink link over any transport: frames in, messages out (as MAVLink 2 with our ids).
pub struct MavConnection {
    endpoint: Endpoint,
    transport: Transport,
    encoder: Encoder,
    decoder: StreamDecoder,
    /// The link's signing ([`Self::sign_with`]): every frame out signed, every frame in judged.
    signer: Option<Arc<Signer>>,
    /// Frames decoded and not yet returned, each with the stranger's address it came from.
    pending: VecDeque<(Frame, Option<SocketAddr>)>,
    rx_buf: Vec<u8>,
    tx_buf: Vec<u8>,
    stats: LinkStats,
    /// The autopilot's (system, component): its first HEARTBEAT locks a UDP link's address.
    autopilot: Option<(u8, u8)>,
    /// Where the frame [`Self::recv`] returned last came from, when not from the autopilot's
    /// address.
    last_stranger: Option<SocketAddr>,
    /// Before the lock: the newest address whose frames carried this link's signature but an
    /// old timestamp (see [`Self::clock_behind`]).
    clock_behind: Option<SocketAddr>,
}

impl MavConnection {
    /// Open `endpoint`, sending as `system_id`/`component_id`.
    pub async fn open(endpoint: &Endpoint, system_id: u8, component_id: u8) -> io::Result<Self> {
        let ctx = |e: io::Error| io::Error::new(e.kind(), format!("{endpoint}: {e}"));
        let transport = match endpoint {
            Endpoint::UdpIn(h) => {
                let addr = h.resolve().await.map_err(ctx)?;
                Transport::Udp {
                    socket: UdpSocket::bind(addr).await.map_err(ctx)?,
                    peer: None,
                    learn_peer: true,
                    locked: None,
                }
            }
            Endpoint::UdpOut(h) => {
                let peer = h.resolve().await.map_err(ctx)?;
                let any: SocketAddr = if peer.is_ipv4() {
                    (std::net::Ipv4Addr::UNSPECIFIED, 0).into()
                } else {
                    (std::net::Ipv6Addr::UNSPECIFIED, 0).into()
                };
                Transport::Udp {
                    socket: UdpSocket::bind(any).await.map_err(ctx)?,
                    peer: Some(peer),
                    learn_peer: false,
                    locked: Some(peer),
                }
            }
            Endpoint::TcpIn(h) => {
                let addr = h.resolve().await.map_err(ctx)?;
                Transport::TcpIn {
                    listener: TcpListener::bind(addr).await.map_err(ctx)?,
                    stream: None,
                }
            }
            Endpoint::TcpOut(h) => {
                let addr = h.resolve().await.map_err(ctx)?;
                let s = TcpStream::connect(addr).await.map_err(ctx)?;
                s.set_nodelay(true).map_err(ctx)?;
                Transport::TcpOut(s)
            }
            Endpoint::Serial { path, baud } => open_serial(path, *baud).map_err(ctx)?,
        };
        Ok(Self {
            endpoint: endpoint.clone(),
            transport,
            encoder: Encoder::new(system_id, component_id),
            decoder: StreamDecoder::new(),
            signer: None,
            pending: VecDeque::with_capacity(16),
            rx_buf: vec![0u8; 4096],
            tx_buf: Vec::with_capacity(512),
            stats: LinkStats::default(),
            autopilot: None,
            last_stranger: None,
            clock_behind: None,
        })
    }

    pub fn endpoint(&self) -> &Endpoint {
        &self.endpoint
    }

    /// Sign every frame sent with `signer` and refuse every frame received that its signature
    /// does not pass (counted in [`LinkStats::refused`], logged at a bounded rate).
    pub fn sign_with(&mut self, signer: Arc<Signer>) {
        self.encoder = self.encoder.clone().with_signer(signer.clone());
        self.decoder = std::mem::take(&mut self.decoder).with_signer(Some(signer.clone()));
        self.signer = Some(signer);
    }

    /// Trust only the autopilot (`system`, `component`): on udpin, its first HEARTBEAT fixes the
    /// address setpoints go to and frames are taken from; until then replies go to the newest
    /// sender of that system and component. Frames from any other address are still returned
    /// (so a command to us can be answered) but marked by [`Self::last_stranger`], and never
    /// move the peer. TCP and serial links have one peer by nature.
    pub fn lock_onto(&mut self, system: u8, component: u8) {
        self.autopilot = Some((system, component));
    }

    /// Before the link locked: an address that sends frames signed with this link's key but
    /// with timestamps more than a minute behind ours (MAVLink's replay rule for a new
    /// stream). An autopilot whose signing clock restarted from its stored key (PX4 after a
    /// reboot, ArduPilot without GPS time) does that until it hears a newer signed frame, and a
    /// daemon that answers only what it accepted would wait for ever: the caller sends it a
    /// signed HEARTBEAT, which moves its clock up to ours (nothing is taken from it).
    pub fn clock_behind(&mut self) -> Option<SocketAddr> {
        self.clock_behind.take()
    }

    /// The address the last frame [`Self::recv`] returned came from, if that was not the
    /// autopilot's (a stranger on a UDP link).
    pub fn last_stranger(&self) -> Option<SocketAddr> {
        self.last_stranger
    }

    /// Send one message to `addr` (UDP only; the answer to a stranger's command).
    pub async fn send_to(&mut self, msg: &MavMessage, addr: SocketAddr) -> io::Result<bool> {
        let Transport::Udp { socket, .. } = &mut self.transport else {
            return Ok(false);
        };
        self.tx_buf.clear();
        self.encoder.encode_into(msg, &mut self.tx_buf);
        socket.send_to(&self.tx_buf, addr).await?;
        self.stats.frames_out += 1;
        Ok(true)
    }

    pub fn stats(&self) -> &LinkStats {
        &self.stats
    }

    /// The local socket address (UDP and TCP), e.g. to learn an ephemeral port.
    pub fn local_addr(&self) -> Option<SocketAddr> {
        match &self.transport {
            Transport::Udp { socket, .. } => socket.local_addr().ok(),
            Transport::TcpIn { listener, .. } => listener.local_addr().ok(),
            Transport::TcpOut(s) => s.local_addr().ok(),
            Transport::Serial { .. } => None,
        }
    }

    /// Where UDP replies go now (None before the first frame on udpin).
    pub fn peer(&self) -> Option<SocketAddr> {
        match &self.transport {
            Transport::Udp { peer, .. } => *peer,
            Transport::TcpIn { stream, .. } => stream.as_ref().and_then(|s| s.peer_addr().ok()),
            Transport::TcpOut(s) => s.peer_addr().ok(),
            Transport::Serial { .. } => None,
        }
    }

    /// The next valid frame. Bad frames are counted and skipped. Cancel-safe.
    pub async fn recv(&mut self) -> io::Result<Frame> {
        loop {
            if let Some((f, stranger)) = self.pending.pop_front() {
                self.stats.frames_in += 1;
                self.last_stranger = stranger;
                return Ok(f);
            }
            match &mut self.transport {
                Transport::Udp { socket, .. } => {
                    let (n, from) = socket.recv_from(&mut self.rx_buf).await?;
                    self.take_datagram(n, from);
                }
                Transport::TcpIn { listener, stream } => {
                    let s = match stream {
                        Some(s) => s,
                        None => {
                            let (s, from) = listener.accept().await?;
                            s.set_nodelay(true)?;
                            tracing::info!("{}: client {from} connected", self.endpoint);
                            self.decoder = StreamDecoder::new().with_signer(self.signer.clone());
                            stream.insert(s)
                        }
                    };
                    let n = s.read(&mut self.rx_buf).await?;
                    if n == 0 {
                        tracing::info!("{}: client disconnected", self.endpoint);
                        *stream = None;
                        continue;
                    }
                    self.decoder.push(&self.rx_buf[..n]);
                    self.drain_decoder();
                }
                Transport::TcpOut(s) => {
                    let n = s.read(&mut self.rx_buf).await?;
                    if n == 0 {
                        return Err(io::Error::new(
                            io::ErrorKind::UnexpectedEof,
                            format!("{}: connection closed by peer", self.endpoint),
                        ));
                    }
                    self.decoder.push(&self.rx_buf[..n]);
                    self.drain_decoder();
                }
                Transport::Serial { rx, .. } => match rx.recv().await {
                    Some(Ok(bytes)) => {
                        self.decoder.push(&bytes);
                        self.drain_decoder();
                    }
                    Some(Err(e)) => return Err(e),
                    None => {
                        return Err(io::Error::new(
                            io::ErrorKind::BrokenPipe,
                            format!("{}: serial reader stopped", self.endpoint),
                        ))
                    }
                },
            }
        }
    }

    /// One datagram of `n` bytes from `from` (in `rx_buf`): its frames queued, each marked as a
    /// stranger's when the link is locked onto another address; on udpin the peer learned from
    /// the autopilot's frames and locked on its HEARTBEAT; bad frames counted.
    fn take_datagram(&mut self, n: usize, from: SocketAddr) {
        let Transport::Udp {
            peer,
            learn_peer,
            locked,
            ..
        } = &mut self.transport
        else {
            return;
        };
        let stats = &mut self.stats;
        let pending = &mut self.pending;
        let mut from_strangers = 0u64;
        let autopilot = self.autopilot;
        let endpoint = &self.endpoint;
        let unlocked = locked.is_none();
        let clock_behind = &mut self.clock_behind;
        decode_datagram_signed(
            &self.rx_buf[..n],
            self.signer.as_deref(),
            |f| {
                let ids = (f.header.system_id as u8, f.header.component_id);
                let from_autopilot = autopilot.is_none_or(|a| a == ids);
                match *locked {
                    Some(addr) if addr != from => {
                        from_strangers += 1;
                        pending.push_back((f, Some(from)));
                        return;
                    }
                    Some(_) => {}
                    None if *learn_peer && from_autopilot => {
                        *peer = Some(from);
                        if autopilot.is_some() && matches!(f.msg, MavMessage::HEARTBEAT(_)) {
                            *locked = Some(from);
                            tracing::info!(
                                "{endpoint}: locked onto the autopilot (system {}, component {}) at {from}",
                                ids.0, ids.1
                            );
                        }
                    }
                    None => {}
                }
                pending.push_back((f, None));
            },
            |e| {
                if unlocked
                    && matches!(
                        e,
                        DecodeError::Refused {
                            verdict: crate::link::signing::Verdict::Replayed,
                            ..
                        }
                    )
                {
                    *clock_behind = Some(from);
                }
                stats.bad(&e)
            },
        );
        stats.stranger_frames += from_strangers;
    }

    fn drain_decoder(&mut self) {
        while let Some(r) = self.decoder.next_frame() {
            match r {
                Ok(f) => self.pending.push_back((f, None)),
                Err(e) => self.stats.bad(&e),
            }
        }
    }

    /// Send one message. `Ok(false)` when there is nobody to send to yet (udpin before the
    /// first frame, tcpin before a client).
    pub async fn send(&mut self, msg: &MavMessage) -> io::Result<bool> {
        self.tx_buf.clear();
        self.encoder.encode_into(msg, &mut self.tx_buf);
        let sent = match &mut self.transport {
            Transport::Udp { socket, peer, .. } => match peer {
                Some(p) => {
                    socket.send_to(&self.tx_buf, *p).await?;
                    true
                }
                None => false,
            },
            Transport::TcpIn { stream, .. } => match stream {
                Some(s) => {
                    s.write_all(&self.tx_buf).await?;
                    true
                }
                None => false,
            },
            Transport::TcpOut(s) => {
                s.write_all(&self.tx_buf).await?;
                true
            }
            Transport::Serial { tx, .. } => {
                tx.send(self.tx_buf.clone()).await.map_err(|_| {
                    io::Error::new(io::ErrorKind::BrokenPipe, "serial writer stopped")
                })?;
                true
            }
        };
        if sent {
            self.stats.frames_out += 1;
        } else {
            self.stats.unsent += 1;
        }
        Ok(sent)
    }
}

/// Serial ports have no async driver here: a reader and a writer thread bridge the blocking
/// port to channels, so the async side never blocks.
fn open_serial(path: &std::path::Path, baud: u32) -> io::Result<Transport> {
    let port = serialport::new(path.to_string_lossy(), baud)
        .timeout(std::time::Duration::from_millis(100))
        .open()
        .map_err(io::Error::other)?;
    serial_transport(port)
}

fn serial_transport(port: Box<dyn serialport::SerialPort>) -> io::Result<Transport> {
    use std::io::{Read, Write};
    let mut reader = port.try_clone().map_err(io::Error::other)?;
    let mut writer = port;
    let (in_tx, in_rx) = mpsc::channel::<io::Result<Vec<u8>>>(64);
    let (out_tx, mut out_rx) = mpsc::channel::<Vec<u8>>(64);
    std::thread::Builder::new()
        .name("serial-rx".into())
        .spawn(move || {
            let mut buf = [0u8; 1024];
            loop {
                match reader.read(&mut buf) {
                    Ok(0) => {}
                    Ok(n) => {
                        if in_tx.blocking_send(Ok(buf[..n].to_vec())).is_err() {
                            return;
                        }
                    }
                    Err(e) if e.kind() == io::ErrorKind::TimedOut => {
                        if in_tx.is_closed() {
                            return;
                        }
                    }
                    Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
                    Err(e) => {
                        let _ = in_tx.blocking_send(Err(e));
                        return;
                    }
                }
            }
        })?;
    std::thread::Builder::new()
        .name("serial-tx".into())
        .spawn(move || {
            while let Some(bytes) = out_rx.blocking_recv() {
                if writer
                    .write_all(&bytes)
                    .and_then(|_| writer.flush())
                    .is_err()
                {
                    return;
                }
            }
        })?;
    Ok(Transport::Serial {
        rx: in_rx,
        tx: out_tx,
    })
}

#[cfg(unix)]
impl MavConnection {
    /// A serial link over an already-open port (tests use a pseudo-terminal pair).
    pub fn from_serial_port(
        port: Box<dyn serialport::SerialPort>,
        system_id: u8,
        component_id: u8,
    ) -> io::Result<Self> {
        let endpoint = Endpoint::Serial {
            path: PathBuf::from(port.name().unwrap_or_else(|| "pty".into())),
            baud: port.baud_rate().unwrap_or(0),
        };
        Ok(Self {
            endpoint,
            transport: serial_transport(port)?,
            encoder: Encoder::new(system_id, component_id),
            decoder: StreamDecoder::new(),
            signer: None,
            pending: VecDeque::with_capacity(16),
            rx_buf: vec![0u8; 4096],
            tx_buf: Vec::with_capacity(512),
            stats: LinkStats::default(),
            autopilot: None,
            last_stranger: None,
            clock_behind: None,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::link::mavlink::modes;
    use std::time::Duration;

    fn hp(h: &str, p: u16) -> HostPort {
        HostPort {
            host: h.into(),
            port: p,
        }
    }

    #[test]
    fn parses_every_form() {
        assert_eq!(
            "udpin:0.0.0.0:14540".parse::<Endpoint>().unwrap(),
            Endpoint::UdpIn(hp("0.0.0.0", 14540))
        );
        assert_eq!(
            "udpout:localhost:14550".parse::<Endpoint>().unwrap(),
            Endpoint::UdpOut(hp("localhost", 14550))
        );
        assert_eq!(
            "tcpout:[::1]:5760".parse::<Endpoint>().unwrap(),
            Endpoint::TcpOut(hp("::1", 5760))
        );
        assert_eq!(
            "tcpin:127.0.0.1:5760".parse::<Endpoint>().unwrap(),
            Endpoint::TcpIn(hp("127.0.0.1", 5760))
        );
        assert_eq!(
            "serial:/dev/ttyACM0:921600".parse::<Endpoint>().unwrap(),
            Endpoint::Serial {
                path: "/dev/ttyACM0".into(),
                baud: 921600
            }
        );
        for s in [
            "udpin:0.0.0.0:14540",
            "tcpout:[::1]:5760",
            "serial:/dev/ttyUSB0:57600",
        ] {
            assert_eq!(s.parse::<Endpoint>().unwrap().to_string(), s);
        }
    }

    #[test]
    fn errors_say_what_is_wrong_and_what_is_allowed() {
        for (s, needle) in [
            ("14540", "no scheme"),
            ("udp4:1.2.3.4:5", "unknown scheme"),
            ("udpin:0.0.0.0", "no :PORT"),
            ("udpin:0.0.0.0:99999", "port \"99999\""),
            ("udpin::14540", "host is empty"),
            ("tcpout:::1:5760", "IPv6"),
            ("serial:/dev/ttyACM0", "serial needs :BAUD"),
            ("serial:/dev/ttyACM0:fast", "baud \"fast\""),
            ("serial::921600", "path is empty"),
        ] {
            let e = s.parse::<Endpoint>().unwrap_err().to_string();
            assert!(e.contains(needle), "{s}: {e}");
            assert!(e.contains("allowed forms"), "{s}: {e}");
        }
    }

    #[tokio::test(flavor = "current_thread")]
    async fn udp_in_learns_its_peer_and_counts_bad_frames() {
        let mut server = MavConnection::open(&"udpin:127.0.0.1:0".parse().unwrap(), 1, 1)
            .await
            .unwrap();
        let port = server.local_addr().unwrap().port();
        assert!(!server.send(&modes::onboard_heartbeat()).await.unwrap());
        let mut client =
            MavConnection::open(&format!("udpout:127.0.0.1:{port}").parse().unwrap(), 2, 191)
                .await
                .unwrap();
        // Garbage first, then a good frame.
        if let Transport::Udp { socket, .. } = &client.transport {
            socket
                .send_to(&[0xFD, 9, 0, 0, 1, 2, 3], ("127.0.0.1", port))
                .await
                .unwrap();
        }
        client.send(&modes::onboard_heartbeat()).await.unwrap();
        let f = tokio::time::timeout(Duration::from_secs(5), server.recv())
            .await
            .unwrap()
            .unwrap();
        assert_eq!(f.header.system_id, 2);
        assert_eq!(server.stats().bad_frames, 1);
        assert!(server.send(&modes::onboard_heartbeat()).await.unwrap());
        let back = tokio::time::timeout(Duration::from_secs(5), client.recv())
            .await
            .unwrap()
            .unwrap();
        assert_eq!(back.header.system_id, 1);
    }

    #[tokio::test(flavor = "current_thread")]
    async fn udp_in_locks_onto_the_autopilots_first_heartbeat() {
        let mut daemon = MavConnection::open(&"udpin:127.0.0.1:0".parse().unwrap(), 1, 191)
            .await
            .unwrap();
        daemon.lock_onto(1, 1);
        let port = daemon.local_addr().unwrap().port();
        let to = format!("udpout:127.0.0.1:{port}");
        let mut autopilot = MavConnection::open(&to.parse().unwrap(), 1, 1)
            .await
            .unwrap();
        let mut spoofer = MavConnection::open(&to.parse().unwrap(), 1, 1)
            .await
            .unwrap();
        let mut gcs = MavConnection::open(&to.parse().unwrap(), 255, 190)
            .await
            .unwrap();
        let port_of = |c: &MavConnection| c.local_addr().unwrap().port();
        // A ground station before the autopilot: taken in, but no peer learnt from it.
        gcs.send(&modes::onboard_heartbeat()).await.unwrap();
        recv_within_5s(&mut daemon).await;
        assert_eq!(daemon.last_stranger(), None);
        assert!(!daemon.send(&modes::onboard_heartbeat()).await.unwrap());
        // The autopilot's HEARTBEAT locks the link onto its address.
        let hb = modes::heartbeat(
            modes::FlightMode::Px4(modes::Px4Mode::AutoLoiter),
            false,
            mavlink::dialects::common::MavState::MAV_STATE_STANDBY,
        );
        autopilot.send(&hb).await.unwrap();
        recv_within_5s(&mut daemon).await;
        assert_eq!(daemon.last_stranger(), None);
        // The same ids from another port: returned, marked, and the peer does not move.
        spoofer.send(&hb).await.unwrap();
        spoofer.send(&hb).await.unwrap();
        for _ in 0..2 {
            recv_within_5s(&mut daemon).await;
            let from = daemon.last_stranger().map(|a| a.port());
            assert_eq!(from, Some(port_of(&spoofer)));
        }
        assert_eq!(daemon.stats().stranger_frames, 2);
        assert!(daemon.send(&modes::onboard_heartbeat()).await.unwrap());
        let back = recv_within_5s(&mut autopilot).await;
        assert_eq!(
            back.header.component_id, 191,
            "setpoints still go to the autopilot"
        );
        let nothing = tokio::time::timeout(Duration::from_millis(200), spoofer.recv()).await;
        assert!(nothing.is_err(), "nothing goes to the spoofer");
        // A reply to a stranger is possible on purpose (a command's ACK).
        let gcs_addr: std::net::SocketAddr =
            format!("127.0.0.1:{}", port_of(&gcs)).parse().unwrap();
        daemon
            .send_to(&modes::onboard_heartbeat(), gcs_addr)
            .await
            .unwrap();
        assert_eq!(recv_within_5s(&mut gcs).await.header.system_id, 1);
    }

    async fn recv_within_5s(c: &mut MavConnection) -> Frame {
        tokio::time::timeout(Duration::from_secs(5), c.recv())
            .await
            .expect("a frame within 5 s")
            .expect("receive")
    }

    #[tokio::test(flavor = "current_thread")]
    async fn tcp_in_and_out() {
        let mut server = MavConnection::open(&"tcpin:127.0.0.1:0".parse().unwrap(), 1, 1)
            .await
            .unwrap();
        let port = server.local_addr().unwrap().port();
        let mut client =
            MavConnection::open(&format!("tcpout:127.0.0.1:{port}").parse().unwrap(), 2, 191)
                .await
                .unwrap();
        for _ in 0..3 {
            client.send(&modes::onboard_heartbeat()).await.unwrap();
        }
        for _ in 0..3 {
            let f = tokio::time::timeout(Duration::from_secs(5), server.recv())
                .await
                .unwrap()
                .unwrap();
            assert_eq!(f.header.component_id, 191);
        }
        assert!(server.send(&modes::onboard_heartbeat()).await.unwrap());
        let f = tokio::time::timeout(Duration::from_secs(5), client.recv())
            .await
            .unwrap()
            .unwrap();
        assert_eq!(f.header.system_id, 1);
    }

    #[cfg(unix)]
    #[tokio::test(flavor = "current_thread")]
    async fn serial_over_a_pseudo_terminal() {
        let Ok((a, b)) = serialport::TTYPort::pair() else {
            eprintln!("skipped: no pseudo-terminals on this machine");
            return;
        };
        let mut a = MavConnection::from_serial_port(Box::new(a), 1, 1).unwrap();
        let mut b = MavConnection::from_serial_port(Box::new(b), 2, 191).unwrap();
        a.send(&modes::onboard_heartbeat()).await.unwrap();
        let f = tokio::time::timeout(Duration::from_secs(5), b.recv())
            .await
            .unwrap()
            .unwrap();
        assert_eq!(f.header.system_id, 1);
    }
}
