//! The link between the emulator and the daemon in a scenario: a UDP relay on loopback that
//! reads every MAVLink frame the autopilot sends (its clock, armed state and height: what the
//! runner times injections and operator steps by, and how it sees the autopilot land after the
//! daemon is gone) and can drop the state messages or cut the link on cue. One thread per
//! direction, each blocked in `recv`, so the relay adds no polling delay to a lockstep step.
//!
//! Cues are kept by the relay itself, on what the autopilot reports: a [`Cue`] takes effect on
//! the first frame stamped at or after its simulated time, or on the first that puts the
//! vehicle above its height (a link change from that frame on, exactly), and the caller is
//! told at once through a channel (for what it does itself: a kill, an operator command), so a
//! lockstep flight that runs 30 times faster than the wall clock still gets its faults on
//! time, and a test can cut the link mid-climb.

use crate::frames;
use crate::link::codec::{decode_one, Frame, Step};
use crate::link::mavlink::modes::parse_heartbeat;
use mavlink::dialects::common::MavMessage;
use nalgebra::Vector3;
use std::net::{SocketAddr, UdpSocket};
use std::sync::atomic::{AtomicBool, AtomicU8, Ordering};
use std::sync::mpsc::{channel, Receiver, Sender};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// What the relay does to traffic.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
pub enum LinkMode {
    Pass = 0,
    /// Drop the autopilot's state messages (heartbeats and command answers pass).
    DropState = 1,
    /// Drop everything, both ways.
    Cut = 2,
    /// The next position sample (ODOMETRY or LOCAL_POSITION_NED) goes on 1 km off in x (a
    /// glitching estimator, a corrupted datagram), then everything passes again.
    GlitchState = 3,
    /// The autopilot's first HEARTBEAT (on the ground, disarmed), its bytes unchanged, goes to
    /// the daemon once more (a replay), then everything passes.
    Replay = 4,
    /// Frames forged in the autopilot's name go to the daemon from the autopilot's address: a
    /// disarmed HEARTBEAT and a position 1 km off, once unsigned and once signed with another
    /// key; then everything passes.
    Forge = 5,
    /// Frames of another system (id [`SPOOF_SYSTEM`]) go to the daemon from the autopilot's
    /// address: a disarmed HEARTBEAT, 5 armed POSCTL ones, a position 1 km off, an IN_PROGRESS
    /// COMMAND_ACK; then everything passes.
    SpoofSystem = 6,
}

/// The system id of [`LinkMode::SpoofSystem`]'s frames.
pub const SPOOF_SYSTEM: u8 = 42;

/// Frames in the autopilot's name (or another system's, by `enc`'s ids): what a spoofer sends.
/// `mode` is the autopilot's flight mode (the disarmed HEARTBEAT claims it); the armed ones
/// claim PX4 POSCTL. Heartbeats are encoded by the one mapping,
/// `link::mavlink::modes::heartbeat`.
pub fn spoofed_frames(
    enc: &mut crate::link::codec::Encoder,
    mode: crate::link::mavlink::modes::FlightMode,
    out: &mut Vec<u8>,
) {
    use crate::link::mavlink::modes::{heartbeat, FlightMode, Px4Mode};
    use mavlink::dialects::common::*;
    enc.encode_into(&heartbeat(mode, false, MavState::MAV_STATE_STANDBY), out);
    let posctl = heartbeat(
        FlightMode::Px4(Px4Mode::Posctl),
        true,
        MavState::MAV_STATE_ACTIVE,
    );
    for _ in 0..5 {
        enc.encode_into(&posctl, out);
    }
    enc.encode_into(
        &MavMessage::LOCAL_POSITION_NED(LOCAL_POSITION_NED_DATA {
            time_boot_ms: u32::MAX / 2,
            x: 1.0e6,
            ..Default::default()
        }),
        out,
    );
    enc.encode_into(
        &crate::link::mavlink::command::command_ack(
            MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
            MavResult::MAV_RESULT_IN_PROGRESS,
            0,
            0,
        ),
        out,
    );
}

/// What the relay has seen of the autopilot (also while not forwarding it).
#[derive(Debug, Clone, Copy, Default)]
pub struct Observed {
    /// The emulator's clock, s (SYSTEM_TIME and the telemetry's time_boot_ms).
    pub sim_t: f64,
    pub armed: bool,
    /// Armed at some point.
    pub armed_ever: bool,
    pub heartbeats: u64,
    /// Height, world ENU z, m.
    pub z: f64,
    /// Wall time of the last frame from the autopilot.
    pub last_frame: Option<Instant>,
}

/// When a [`Cue`] falls due.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Due {
    /// The emulator's clock reaches this, s.
    At(f64),
    /// The autopilot reports a height (world ENU z) above this, m.
    Above(f64),
}

impl Due {
    fn met(self, o: &Observed) -> bool {
        match self {
            Due::At(t) => o.sim_t >= t,
            Due::Above(z) => o.z > z,
        }
    }
}

/// Something due once, on what the autopilot reports.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Cue {
    pub when: Due,
    /// The link changes to this when the cue is due (`None`: only the caller acts).
    pub link: Option<LinkMode>,
    /// The caller's index for it, sent back with the simulated time it fell due at.
    pub id: usize,
    /// Hold the frame it fell due on (and so, in lockstep, the emulator's clock) until the
    /// caller calls [`LinkProxy::release`] (at most [`HOLD_LIMIT`]): what the caller does at
    /// that time (an operator command) then lands on that tick however loaded the machine is.
    pub hold: bool,
}

/// How far [`LinkMode::GlitchState`] moves the sample, m.
pub const GLITCH_M: f32 = 1000.0;

/// Longest a held cue waits for [`LinkProxy::release`].
pub const HOLD_LIMIT: Duration = Duration::from_secs(5);

fn is_state(m: &MavMessage) -> bool {
    matches!(
        m,
        MavMessage::ODOMETRY(_)
            | MavMessage::LOCAL_POSITION_NED(_)
            | MavMessage::ATTITUDE_QUATERNION(_)
            | MavMessage::ATTITUDE(_)
            | MavMessage::HIGHRES_IMU(_)
    )
}

fn observe(o: &mut Observed, m: &MavMessage) {
    let ms = match m {
        MavMessage::HEARTBEAT(h) => {
            if let Some(v) = parse_heartbeat(h) {
                o.armed = v.armed;
                o.armed_ever |= v.armed;
                o.heartbeats += 1;
            }
            None
        }
        MavMessage::SYSTEM_TIME(s) => Some(s.time_boot_ms),
        MavMessage::LOCAL_POSITION_NED(p) => {
            o.z = frames::ned_to_enu(&Vector3::new(p.x as f64, p.y as f64, p.z as f64)).z;
            Some(p.time_boot_ms)
        }
        MavMessage::ATTITUDE(a) => Some(a.time_boot_ms),
        _ => None,
    };
    if let Some(ms) = ms {
        o.sim_t = o.sim_t.max(ms as f64 * 1e-3);
    }
    o.last_frame = Some(Instant::now());
}

/// What [`LinkMode::Replay`], [`LinkMode::Forge`] and [`LinkMode::SpoofSystem`] add to the
/// downlink, given the autopilot's first HEARTBEAT as sent (`bytes`) and as read.
fn inject(mode: u8, bytes: &[u8], first: &Frame, out: &mut Vec<u8>) {
    use crate::link::codec::Encoder;
    use crate::link::signing::{LinkKey, Signer};
    let Some(claimed) = (match &first.msg {
        MavMessage::HEARTBEAT(hb) => parse_heartbeat(hb).map(|v| v.mode),
        _ => None,
    }) else {
        return;
    };
    let (sys, comp) = (first.header.system_id as u8, first.header.component_id);
    match mode {
        4 => out.extend_from_slice(bytes),
        5 => {
            spoofed_frames(&mut Encoder::new(sys, comp), claimed, out);
            let wrong = Arc::new(Signer::new(LinkKey([0x5a; 32]), 0, &[]));
            spoofed_frames(
                &mut Encoder::new(sys, comp).with_signer(wrong),
                claimed,
                out,
            );
        }
        6 => spoofed_frames(&mut Encoder::new(SPOOF_SYSTEM, comp), claimed, out),
        _ => {}
    }
}

/// The relay. The emulator sends to [`LinkProxy::sitl_side`]; the daemon listens on the port
/// given to [`LinkProxy::start`] and is answered from the other socket.
pub struct LinkProxy {
    sitl_side: SocketAddr,
    release: Sender<()>,
    stop: Arc<AtomicBool>,
    observed: Arc<Mutex<Observed>>,
    threads: Vec<std::thread::JoinHandle<()>>,
}

impl LinkProxy {
    /// Relay to the daemon listening on `daemon`; each of `cues` falls due once and is
    /// reported on the returned channel as `(id, simulated time)`. Cues due on the same frame
    /// act, and are reported, in the order given (give timed ones in time order).
    pub fn start(
        daemon: SocketAddr,
        cues: Vec<Cue>,
    ) -> std::io::Result<(LinkProxy, Receiver<(usize, f64)>)> {
        let (due_tx, due_rx): (Sender<(usize, f64)>, _) = channel();
        let (release_tx, release_rx) = channel::<()>();
        let to_sitl = Arc::new(UdpSocket::bind("127.0.0.1:0")?);
        let to_daemon = Arc::new(UdpSocket::bind("127.0.0.1:0")?);
        // The timeouts only bound how long a thread takes to notice `stop`.
        for s in [&to_sitl, &to_daemon] {
            s.set_read_timeout(Some(Duration::from_millis(100)))?;
        }
        let sitl_side = to_sitl.local_addr()?;
        let mode = Arc::new(AtomicU8::new(LinkMode::Pass as u8));
        let stop = Arc::new(AtomicBool::new(false));
        let observed = Arc::new(Mutex::new(Observed::default()));
        // The emulator's address, learned from its first datagram (it binds port 0).
        let sitl_addr: Arc<Mutex<Option<SocketAddr>>> = Arc::new(Mutex::new(None));
        let downlink = Downlink {
            from_sitl: to_sitl.clone(),
            to_daemon: to_daemon.clone(),
            daemon,
            mode: mode.clone(),
            stop: stop.clone(),
            observed: observed.clone(),
            sitl_addr: sitl_addr.clone(),
            cues,
            due: due_tx,
            release: release_rx,
            first_heartbeat: None,
        };
        let down = std::thread::Builder::new()
            .name("scenario-link-down".into())
            .spawn(move || downlink.run())?;
        let up = {
            let stop = stop.clone();
            std::thread::Builder::new()
                .name("scenario-link-up".into())
                .spawn(move || uplink(&to_sitl, &to_daemon, &mode, &stop, &sitl_addr))?
        };
        Ok((
            LinkProxy {
                sitl_side,
                release: release_tx,
                stop,
                observed,
                threads: vec![down, up],
            },
            due_rx,
        ))
    }

    /// Let a held cue's frame go on (see [`Cue::hold`]).
    pub fn release(&self) {
        let _ = self.release.send(());
    }

    /// Where the emulator should send its telemetry.
    pub fn sitl_side(&self) -> SocketAddr {
        self.sitl_side
    }

    pub fn observed(&self) -> Observed {
        self.observed.lock().map(|o| *o).unwrap_or_default()
    }
}

/// The daemon's frames to the emulator (at the address it first sent from), unless the link
/// is cut.
fn uplink(
    to_sitl: &UdpSocket,
    from_daemon: &UdpSocket,
    mode: &AtomicU8,
    stop: &AtomicBool,
    sitl_addr: &Mutex<Option<SocketAddr>>,
) {
    let mut buf = vec![0u8; 65536];
    while !stop.load(Ordering::Relaxed) {
        let Ok(n) = from_daemon.recv(&mut buf) else {
            continue;
        };
        if mode.load(Ordering::Relaxed) == LinkMode::Cut as u8 {
            continue;
        }
        let to = sitl_addr.lock().ok().and_then(|s| *s);
        if let (Some(to), Some(data)) = (to, buf.get(..n)) {
            let _ = to_sitl.send_to(data, to);
        }
    }
}

/// The downlink thread: the autopilot's frames read, watched, cued on and passed to the daemon
/// as the link's mode says.
struct Downlink {
    from_sitl: Arc<UdpSocket>,
    to_daemon: Arc<UdpSocket>,
    daemon: SocketAddr,
    mode: Arc<AtomicU8>,
    stop: Arc<AtomicBool>,
    observed: Arc<Mutex<Observed>>,
    sitl_addr: Arc<Mutex<Option<SocketAddr>>>,
    /// The cues not yet due.
    cues: Vec<Cue>,
    due: Sender<(usize, f64)>,
    release: Receiver<()>,
    /// The autopilot's first HEARTBEAT, as sent (for Replay) and as read (for Forge).
    first_heartbeat: Option<(Vec<u8>, Frame)>,
}

impl Downlink {
    fn run(mut self) {
        let mut buf = vec![0u8; 65536];
        let mut out = Vec::with_capacity(4096);
        while !self.stop.load(Ordering::Relaxed) {
            let Ok((n, from)) = self.from_sitl.recv_from(&mut buf) else {
                continue;
            };
            if let Ok(mut s) = self.sitl_addr.lock() {
                s.get_or_insert(from);
            }
            out.clear();
            self.relay(buf.get(..n).unwrap_or_default(), &mut out);
            if !out.is_empty() {
                let _ = self.to_daemon.send_to(&out, self.daemon);
            }
        }
    }

    /// One datagram's frames, each handled in turn; what goes on to the daemon into `out`.
    fn relay(&mut self, data: &[u8], out: &mut Vec<u8>) {
        let mut m = self.mode.load(Ordering::Relaxed);
        let mut at = 0;
        while let Some(rest) = data.get(at..).filter(|r| !r.is_empty()) {
            match decode_one(rest) {
                Step::Frame(f, used) => {
                    let bytes = rest.get(..used).unwrap_or(rest);
                    m = self.on_frame(&f, bytes, m, out);
                    at += used;
                }
                Step::Bad(_, used) => at += used.max(1),
                Step::NeedMore { .. } => break,
            }
        }
    }

    /// One frame (`bytes` as sent) under link mode `m`: observed, the cues it makes due fired,
    /// then passed on, dropped, glitched or followed by injected frames. Returns the mode the
    /// next frame meets.
    fn on_frame(&mut self, f: &Frame, bytes: &[u8], mut m: u8, out: &mut Vec<u8>) -> u8 {
        let o = match self.observed.lock() {
            Ok(mut o) => {
                observe(&mut o, &f.msg);
                *o
            }
            Err(_) => Observed::default(),
        };
        m = self.fire_due(&o, m);
        if self.first_heartbeat.is_none() && matches!(f.msg, MavMessage::HEARTBEAT(_)) {
            self.first_heartbeat = Some((bytes.to_vec(), f.clone()));
        }
        if let (4..=6, Some((sent, hb))) = (m, &self.first_heartbeat) {
            inject(m, sent, hb, out);
            self.mode.store(LinkMode::Pass as u8, Ordering::Relaxed);
            m = LinkMode::Pass as u8;
        }
        let forward = match m {
            0 | 3..=6 => true,
            1 => !is_state(&f.msg),
            _ => false,
        };
        if let Some(g) = glitched(m, &f.msg) {
            let _ = mavlink::write_versioned_msg(out, mavlink::MavlinkVersion::V2, f.header, &g);
            self.mode.store(LinkMode::Pass as u8, Ordering::Relaxed);
            m = LinkMode::Pass as u8;
        } else if forward {
            out.extend_from_slice(bytes);
        }
        m
    }

    /// Fire the cues `o` makes due, in order: their link change made, the caller told; then
    /// wait for the caller's release of each held one. Returns the link mode after them.
    fn fire_due(&mut self, o: &Observed, mut m: u8) -> u8 {
        let mut held = 0;
        self.cues.retain(|c| {
            if !c.when.met(o) {
                return true;
            }
            if let Some(l) = c.link {
                self.mode.store(l as u8, Ordering::Relaxed);
                m = l as u8;
            }
            held += usize::from(c.hold);
            let _ = self.due.send((c.id, o.sim_t));
            false
        });
        for _ in 0..held {
            let _ = self.release.recv_timeout(HOLD_LIMIT);
        }
        m
    }
}

/// A position sample moved [`GLITCH_M`] in x, under [`LinkMode::GlitchState`] (mode 3).
fn glitched(m: u8, msg: &MavMessage) -> Option<MavMessage> {
    match (m, msg) {
        (3, MavMessage::ODOMETRY(o)) => {
            let mut o = o.clone();
            o.x += GLITCH_M;
            Some(MavMessage::ODOMETRY(o))
        }
        (3, MavMessage::LOCAL_POSITION_NED(p)) => {
            let mut p = p.clone();
            p.x += GLITCH_M;
            Some(MavMessage::LOCAL_POSITION_NED(p))
        }
        _ => None,
    }
}

impl Drop for LinkProxy {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        for t in self.threads.drain(..) {
            let _ = t.join();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use mavlink::dialects::common::{LOCAL_POSITION_NED_DATA, SYSTEM_TIME_DATA};

    /// A glitch moves a position sample 1 km in x and nothing else; outside GlitchState
    /// nothing is glitched.
    #[test]
    fn a_glitch_moves_only_position_samples() {
        let p = MavMessage::LOCAL_POSITION_NED(LOCAL_POSITION_NED_DATA {
            x: 1.0,
            ..Default::default()
        });
        match glitched(LinkMode::GlitchState as u8, &p) {
            Some(MavMessage::LOCAL_POSITION_NED(g)) => assert_eq!(g.x, 1.0 + GLITCH_M),
            other => panic!("{other:?}"),
        }
        assert!(glitched(LinkMode::Pass as u8, &p).is_none());
        let t = MavMessage::SYSTEM_TIME(SYSTEM_TIME_DATA::default());
        assert!(glitched(LinkMode::GlitchState as u8, &t).is_none());
    }
}
