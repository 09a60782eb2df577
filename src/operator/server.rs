//! The daemon's end of the operator socket: a Unix domain socket served by a tokio runtime on
//! a thread of its own ("fly-operator", normal scheduling), so no client, however slow or
//! hostile, shares a thread with the control loop or the MAVLink link.
//!
//! The only ways in to the loop are the bounded, non-blocking [`CommandSender`] and a
//! triple-buffered copy of its [`Status`]; neither can make the loop wait. Each client is
//! checked by its peer credentials, counted against `max_clients`, read through a bounded
//! [`LineFramer`] paced by a [`TokenBucket`] (a flood fills its own socket buffer and blocks
//! the flooder, nobody else), and written through a bounded queue with a write timeout.

use super::command::{Caller, Command, CommandSender, Note, Status};
use super::config::OperatorConfig;
use super::latest;
use super::protocol::{
    is_blank, ok_line, parse_request, stream_line, too_long, ErrorCode, Frame, Limits, LineFramer,
    ProtoError, Request, TokenBucket,
};
use crate::flightlog::LogSender;
use anyhow::Context;
use std::os::unix::fs::{FileTypeExt, MetadataExt, PermissionsExt};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::sync::{mpsc, watch};

/// A socket bound at its path with its mode, not yet served.
pub struct Bound {
    listener: std::os::unix::net::UnixListener,
    path: PathBuf,
    /// (device, inode) of the file we created: only that file is removed at the end.
    id: (u64, u64),
    /// A leftover socket (no daemon behind it) was removed to bind this one.
    pub replaced_stale: bool,
}

/// Bind `cfg.socket`: a leftover socket file with no listener is replaced; a live one (another
/// daemon) or a file that is not a socket is refused with an error saying what to do.
pub fn bind(cfg: &OperatorConfig) -> crate::Result<Bound> {
    let path = PathBuf::from(&cfg.socket);
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        if !dir.is_dir() {
            anyhow::bail!(
                "[operator] socket {}: the directory {} does not exist (create it, or choose another path)",
                path.display(),
                dir.display()
            );
        }
    }
    let mut replaced_stale = false;
    match std::fs::symlink_metadata(&path) {
        Ok(m) if !m.file_type().is_socket() => anyhow::bail!(
            "[operator] socket {}: the path exists and is not a socket; not removing it (choose another path or remove it)",
            path.display()
        ),
        Ok(_) => match std::os::unix::net::UnixStream::connect(&path) {
            Ok(_) => anyhow::bail!(
                "[operator] socket {}: another daemon is listening there (is a `quadpilot fly` running?); stop it or set [operator] socket to another path",
                path.display()
            ),
            Err(e) if e.kind() == std::io::ErrorKind::ConnectionRefused => {
                tracing::info!("replacing the stale operator socket {}", path.display());
                std::fs::remove_file(&path).with_context(|| {
                    format!("removing the stale operator socket {}", path.display())
                })?;
                replaced_stale = true;
            }
            Err(e) => {
                return Err(e).with_context(|| {
                    format!(
                        "[operator] socket {}: exists, and connecting to it to see whether a daemon is behind it failed",
                        path.display()
                    )
                })
            }
        },
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
        Err(e) => {
            return Err(e).with_context(|| format!("[operator] socket {}", path.display()))
        }
    }
    let listener = std::os::unix::net::UnixListener::bind(&path)
        .with_context(|| format!("binding the operator socket {}", path.display()))?;
    // Until the chmod the file has the umask's mode; the credential check covers that instant.
    std::fs::set_permissions(&path, std::fs::Permissions::from_mode(cfg.mode))
        .with_context(|| format!("setting mode {:#o} on {}", cfg.mode, path.display()))?;
    listener.set_nonblocking(true)?;
    let m = std::fs::metadata(&path)?;
    Ok(Bound {
        listener,
        path,
        id: (m.dev(), m.ino()),
        replaced_stale,
    })
}

/// Whether a peer with `uid`/`gid` may use the socket (`own_uid`: the daemon's user).
pub fn allowed(cfg: &OperatorConfig, own_uid: u32, uid: u32, gid: u32) -> bool {
    if cfg.allowed_uids.is_empty() && cfg.allowed_gids.is_empty() {
        return uid == own_uid;
    }
    cfg.allowed_uids.contains(&uid) || cfg.allowed_gids.contains(&gid)
}

/// What the server needs from the daemon.
pub struct ServerSetup {
    pub cfg: OperatorConfig,
    pub limits: Limits,
    pub commands: CommandSender,
    pub status: latest::Reader<Status>,
    pub log: LogSender,
}

/// The running server; stopping it (or dropping it) closes every client and removes the socket.
pub struct Server {
    stop: watch::Sender<bool>,
    thread: Option<std::thread::JoinHandle<()>>,
    path: PathBuf,
    id: (u64, u64),
}

impl Server {
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Stop serving, wait for the thread, remove the socket file if it is still ours.
    pub fn stop(mut self) {
        self.shutdown();
    }

    fn shutdown(&mut self) {
        let _ = self.stop.send(true);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
            if let Ok(m) = std::fs::symlink_metadata(&self.path) {
                if (m.dev(), m.ino()) == self.id {
                    let _ = std::fs::remove_file(&self.path);
                }
            }
        }
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        self.shutdown();
    }
}

/// State shared by the accept loop and the clients.
struct Shared {
    cfg: OperatorConfig,
    limits: Limits,
    commands: CommandSender,
    status: Mutex<latest::Reader<Status>>,
    log: LogSender,
    clients: AtomicUsize,
    epoch: Instant,
}

impl Shared {
    fn status(&self) -> Option<Status> {
        self.status.lock().ok().map(|mut r| r.latest().0)
    }
}

/// Serve `bound` on a new thread until [`Server::stop`].
pub fn spawn(bound: Bound, setup: ServerSetup) -> crate::Result<Server> {
    let (stop_tx, stop_rx) = watch::channel(false);
    let path = bound.path.clone();
    let id = bound.id;
    let shared = Arc::new(Shared {
        cfg: setup.cfg,
        limits: setup.limits,
        commands: setup.commands,
        status: Mutex::new(setup.status),
        log: setup.log,
        clients: AtomicUsize::new(0),
        epoch: Instant::now(),
    });
    let listener = bound.listener;
    let thread = std::thread::Builder::new()
        .name("fly-operator".into())
        .spawn(move || {
            let rt = match tokio::runtime::Builder::new_current_thread()
                .enable_all()
                .build()
            {
                Ok(rt) => rt,
                Err(e) => {
                    tracing::error!("operator socket: no runtime: {e}");
                    return;
                }
            };
            rt.block_on(async move {
                match tokio::net::UnixListener::from_std(listener) {
                    Ok(l) => accept_loop(l, shared, stop_rx).await,
                    Err(e) => tracing::error!("operator socket: {e}"),
                }
            });
        })?;
    Ok(Server {
        stop: stop_tx,
        thread: Some(thread),
        path,
        id,
    })
}

/// Refusals are logged, but a storm of them is summarised (the flight log must stay readable).
struct RefusalLog {
    last: Option<Instant>,
    suppressed: u64,
}

impl RefusalLog {
    fn note(&mut self, log: &LogSender, what: &str) {
        let now = Instant::now();
        if self
            .last
            .is_some_and(|l| now - l < Duration::from_millis(200))
        {
            self.suppressed += 1;
            return;
        }
        let more = std::mem::take(&mut self.suppressed);
        let text = if more > 0 {
            format!("operator socket: {what} ({more} more refused before)")
        } else {
            format!("operator socket: {what}")
        };
        tracing::warn!("{text}");
        log.event(&text);
        self.last = Some(now);
    }
}

async fn accept_loop(
    listener: tokio::net::UnixListener,
    shared: Arc<Shared>,
    mut stop: watch::Receiver<bool>,
) {
    // SAFETY: geteuid has no preconditions and cannot fail.
    let own_uid = unsafe { libc::geteuid() };
    let mut refusals = RefusalLog {
        last: None,
        suppressed: 0,
    };
    tracing::info!("operator socket listening");
    loop {
        let stream = tokio::select! {
            _ = stop.changed() => break,
            r = listener.accept() => match r {
                Ok((s, _)) => s,
                Err(e) => {
                    // Out of file descriptors and the like: back off, keep serving.
                    tracing::warn!("operator socket: accept: {e}");
                    tokio::time::sleep(Duration::from_millis(50)).await;
                    continue;
                }
            },
        };
        let caller = match stream.peer_cred() {
            Ok(c) => Caller::Peer {
                uid: c.uid(),
                gid: c.gid(),
                pid: c.pid().unwrap_or(-1),
            },
            Err(e) => {
                refusals.note(
                    &shared.log,
                    &format!("refused a client without peer credentials ({e})"),
                );
                continue;
            }
        };
        let Caller::Peer { uid, gid, .. } = caller else {
            continue;
        };
        if !allowed(&shared.cfg, own_uid, uid, gid) {
            refusals.note(
                &shared.log,
                &format!("refused {caller}: not in [operator] allowed_uids / allowed_gids"),
            );
            let e = ProtoError::new(
                ErrorCode::NotAllowed,
                format!("uid {uid} gid {gid} may not use this daemon's socket ([operator] allowed_uids, allowed_gids)"),
            );
            refuse(stream, &e);
            continue;
        }
        let n = shared.clients.fetch_add(1, Ordering::AcqRel);
        // Past max_clients, RESERVED_SLOTS more connections are taken for kill, hover and land.
        let reserved = n >= shared.cfg.max_clients as usize;
        if n >= shared.cfg.max_clients as usize + RESERVED_SLOTS {
            shared.clients.fetch_sub(1, Ordering::AcqRel);
            refusals.note(
                &shared.log,
                &format!("refused {caller}: {n} clients connected ([operator] max_clients)"),
            );
            let e = ProtoError::new(
                ErrorCode::TooManyClients,
                format!(
                    "{n} clients are connected, the most [operator] max_clients allows; try again later"
                ),
            );
            refuse(stream, &e);
            continue;
        }
        tracing::debug!("operator socket: client {caller} connected");
        let s = shared.clone();
        let stop = stop.clone();
        tokio::spawn(async move {
            client(stream, s.clone(), caller, stop, reserved).await;
            s.clients.fetch_sub(1, Ordering::AcqRel);
        });
    }
}

/// Connections taken beyond `max_clients`, each for one kill, hover or land: a socket full of
/// idle or misbehaving clients never locks the operator out.
pub const RESERVED_SLOTS: usize = 2;

/// How long a connection on a reserved slot may take to send its request, s.
const RESERVED_IDLE_S: f64 = 2.0;

/// Answer a refused client with one error line and close. A fresh socket's send buffer is
/// empty, so the non-blocking write never waits.
fn refuse(stream: tokio::net::UnixStream, e: &ProtoError) {
    if let Ok(mut s) = stream.into_std() {
        let _ = std::io::Write::write(&mut s, e.to_line().as_bytes());
    }
}

/// Write queued lines to the client, each within the write timeout; ends on the first failure.
async fn write_loop(
    mut wr: tokio::net::unix::OwnedWriteHalf,
    mut rx: mpsc::Receiver<String>,
    timeout: Duration,
) {
    while let Some(l) = rx.recv().await {
        match tokio::time::timeout(timeout, wr.write_all(l.as_bytes())).await {
            Ok(Ok(())) => {}
            _ => return,
        }
    }
    let _ = wr.shutdown().await;
}

/// One client: frames in, answers out, until it leaves, misbehaves past its bounds, or the
/// daemon stops.
async fn client(
    stream: tokio::net::UnixStream,
    shared: Arc<Shared>,
    caller: Caller,
    mut stop: watch::Receiver<bool>,
    reserved: bool,
) {
    let cfg = &shared.cfg;
    let idle = Duration::from_secs_f64(if reserved {
        RESERVED_IDLE_S.min(cfg.idle_timeout_s)
    } else {
        cfg.idle_timeout_s
    });
    // One timer for the client's life, pushed back on every read (not one per wake-up).
    let idle_timer = tokio::time::sleep(idle);
    tokio::pin!(idle_timer);
    let (mut rd, wr) = stream.into_split();
    let (tx, rx) = mpsc::channel::<String>(cfg.client_queue as usize);
    let writer = tokio::spawn(write_loop(
        wr,
        rx,
        Duration::from_secs_f64(cfg.write_timeout_s),
    ));
    let mut buf = vec![0u8; cfg.max_line_bytes as usize + 1];
    let mut c = Client::new(shared.clone(), caller, reserved, tx);
    // Whether the client's queued answers still go out (it hung up cleanly, or was answered
    // one last time).
    let flush = loop {
        // Answer what is buffered while the budget lasts.
        let pace = match c.answer_buffered() {
            Answered::Pace(pace) => pace,
            Answered::Close { flush } => break flush,
        };
        let room = c.framer.room();
        // Biased, in this order: a read that is ready always wins over the idle timer, so a
        // daemon thread that was starved for a while (a loaded host) never closes a client
        // whose request is already waiting in the socket.
        tokio::select! {
            biased;
            _ = stop.changed() => break false,
            // The writer gave up (write timeout or a closed socket).
            _ = c.tx.closed() => break false,
            _ = async { tokio::time::sleep(pace.unwrap_or_default()).await }, if pace.is_some() => {}
            r = rd.read(&mut buf[..room]), if pace.is_none() && room > 0 => match r {
                Ok(0) => break true,
                Err(_) => break false,
                Ok(n) => {
                    idle_timer.as_mut().reset(tokio::time::Instant::now() + idle);
                    c.framer.push(&buf[..n]);
                }
            },
            // Not idle while requests wait for the budget (pace) either.
            _ = &mut idle_timer, if c.watch_every.is_none() && pace.is_none() => {
                c.say_idle(idle);
                break true;
            }
            _ = next_tick(&mut c.watch_every), if c.watch_every.is_some() => {
                if !c.stream_status() {
                    break false;
                }
            }
        }
    };
    drop(c);
    if flush {
        // Queued answers go out (bounded by the write timeout), then the socket closes.
        let _ = writer.await;
    } else {
        // Dropped or stopped: its slot is free now, not after a write timeout.
        writer.abort();
    }
}

/// The next tick of a `watch` stream (never, without one).
async fn next_tick(every: &mut Option<tokio::time::Interval>) {
    match every.as_mut() {
        Some(i) => {
            i.tick().await;
        }
        None => std::future::pending::<()>().await,
    }
}

/// One connected client's side of the conversation: its framer, request budget, answer queue
/// and status stream.
struct Client {
    shared: Arc<Shared>,
    caller: Caller,
    /// On a slot kept for kill, hover and land: one of those, then closed.
    reserved: bool,
    /// Answers and status lines to the writer.
    tx: mpsc::Sender<String>,
    framer: LineFramer,
    bucket: TokenBucket,
    /// The `watch` stream's period, while one runs.
    watch_every: Option<tokio::time::Interval>,
    /// Status lines sent, and those a slow reader missed.
    seq: u64,
    dropped: u64,
}

/// What answering the buffered requests came to.
enum Answered {
    /// All answered (`None`), or the request budget allows the next one after `Some(wait)`.
    Pace(Option<Duration>),
    /// The connection ends; `flush`: its queued answers go out first.
    Close { flush: bool },
}

/// One frame's answer.
enum Answer {
    /// Nothing to answer (a blank line, the rest of an over-long one).
    Nothing,
    Line(String),
    /// The answer, and then the connection closes.
    Last(String),
}

impl Client {
    fn new(shared: Arc<Shared>, caller: Caller, reserved: bool, tx: mpsc::Sender<String>) -> Self {
        let cfg = &shared.cfg;
        let framer = LineFramer::new(cfg.max_line_bytes as usize);
        let bucket = TokenBucket::new(
            cfg.max_requests_per_s,
            cfg.burst as f64,
            shared.epoch.elapsed().as_secs_f64(),
        );
        Client {
            shared,
            caller,
            reserved,
            tx,
            framer,
            bucket,
            watch_every: None,
            seq: 0,
            dropped: 0,
        }
    }

    fn now_s(&self) -> f64 {
        self.shared.epoch.elapsed().as_secs_f64()
    }

    /// Answer the buffered requests while the budget lasts.
    fn answer_buffered(&mut self) -> Answered {
        loop {
            let wait = self.bucket.wait_s(self.now_s());
            if wait > 0.0 {
                return Answered::Pace(Some(Duration::from_secs_f64(wait)));
            }
            let Some(frame) = self.framer.next_frame() else {
                return Answered::Pace(None);
            };
            self.bucket.take(self.now_s());
            let line = match self.answer(frame) {
                Answer::Nothing => continue,
                Answer::Line(l) => l,
                Answer::Last(l) => {
                    let _ = self.tx.try_send(l);
                    return Answered::Close { flush: true };
                }
            };
            // A client that lets its answers pile up is not reading: drop it.
            if self.tx.try_send(line).is_err() {
                tracing::debug!(
                    "operator socket: dropping {}: not reading its answers",
                    self.caller
                );
                return Answered::Close { flush: false };
            }
        }
    }

    fn answer(&mut self, frame: Frame) -> Answer {
        let l = match frame {
            Frame::Skipped => return Answer::Nothing,
            Frame::TooLong => return Answer::Line(too_long(self.framer_max()).to_line()),
            Frame::Line(l) if is_blank(&l) => return Answer::Nothing,
            Frame::Line(l) => l,
        };
        match parse_request(&l, &self.shared.limits) {
            Err(e) => Answer::Line(e.to_line()),
            Ok(p) if self.reserved => Answer::Last(self.answer_on_reserved_slot(&p)),
            Ok(p) => {
                if let Request::Watch { hz } = p.request {
                    self.watch_every = watch_interval(hz);
                }
                Answer::Line(carry_out(&self.shared, &p, self.caller))
            }
        }
    }

    fn framer_max(&self) -> usize {
        self.shared.cfg.max_line_bytes as usize
    }

    /// A reserved slot carries out one kill, hover or land; anything else is refused.
    fn answer_on_reserved_slot(&self, p: &super::protocol::Parsed) -> String {
        if matches!(p.request, Request::Kill | Request::Hover | Request::Land) {
            // One safety command on a reserved slot, then the slot is free again.
            return carry_out(&self.shared, p, self.caller);
        }
        ProtoError::new(
            ErrorCode::TooManyClients,
            format!(
                "{} clients are connected, the most [operator] max_clients allows; \
                 this connection is on a slot kept for kill, hover and land",
                self.shared.cfg.max_clients
            ),
        )
        .to_line()
    }

    /// Tell the client it is closed for idling.
    fn say_idle(&self, idle: Duration) {
        let e = ProtoError::new(
            ErrorCode::IdleTimeout,
            format!(
                "nothing received for {:.1} s ([operator] idle_timeout_s); closing",
                idle.as_secs_f64()
            ),
        );
        let _ = self.tx.try_send(e.to_line());
    }

    /// One line of the `watch` stream; `false` once the answer queue is closed.
    fn stream_status(&mut self) -> bool {
        if let Some(s) = self.shared.status() {
            self.seq += 1;
            match self.tx.try_send(stream_line(self.seq, self.dropped, &s)) {
                Ok(()) => {}
                // A slow reader misses lines, counted in the next one it gets.
                Err(mpsc::error::TrySendError::Full(_)) => self.dropped += 1,
                Err(mpsc::error::TrySendError::Closed(_)) => return false,
            }
        }
        true
    }
}

/// A `watch` stream's timer at `hz` (`None`: 0 stops the stream).
fn watch_interval(hz: f64) -> Option<tokio::time::Interval> {
    // The parser bounds hz; a period that still cannot be a Duration stops the stream instead
    // of panicking.
    let period = Duration::try_from_secs_f64(1.0 / hz).ok();
    period.filter(|_| hz > 0.0).map(|p| {
        let mut i = tokio::time::interval(p);
        i.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
        i
    })
}

/// Hand a parsed request to the loop (or answer it here) and build its answer line.
fn carry_out(shared: &Shared, p: &super::protocol::Parsed, caller: Caller) -> String {
    let status = shared.status();
    let Some(cmd) = p.request.command() else {
        return ok_line(p, &shared.limits, &status.unwrap_or(EMPTY_STATUS), false);
    };
    let status = status.unwrap_or(EMPTY_STATUS);
    if status.done {
        let mut e = ProtoError::new(
            ErrorCode::NotFlying,
            "the flight has ended; only status and watch are answered",
        );
        e.id = p.id.clone();
        return e.to_line();
    }
    let reason = p.reason.as_deref().unwrap_or("");
    let sent = shared.commands.send_from(cmd, caller, Note::new(reason));
    let what = describe(&cmd);
    match sent {
        Ok(()) => {
            // Logged after the loop holds it: every tick that starts later flies with it.
            let text = if reason.is_empty() {
                format!("operator socket: {what} from {caller}; queued")
            } else {
                format!("operator socket: {what} from {caller} ({reason}); queued")
            };
            tracing::info!("{text}");
            shared.log.event(&text);
            ok_line(p, &shared.limits, &status, false)
        }
        Err(Command::Kill) => {
            let text =
                format!("operator socket: kill from {caller}; queue full, kill flag latched");
            tracing::warn!("{text}");
            shared.log.event(&text);
            ok_line(p, &shared.limits, &status, true)
        }
        Err(_) => {
            let mut e = ProtoError::new(
                ErrorCode::Busy,
                "the control loop's command queue is full; send again",
            );
            e.id = p.id.clone();
            e.to_line()
        }
    }
}

fn describe(c: &Command) -> String {
    match c {
        Command::Task(k) => format!("task {k}"),
        Command::RaceFrom(g) => format!("race from gate {}", g + 1),
        Command::Velocity(v) => format!("vel [{:.2}, {:.2}, {:.2}]", v[0], v[1], v[2]),
        Command::Height(z) => format!("height {z:.2}"),
        other => format!("{other:?}").to_lowercase(),
    }
}

/// What `status` says before the loop's first tick.
const EMPTY_STATUS: Status = Status::connecting(crate::tasks::TaskKind::Stabilize);

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg(dir: &Path) -> OperatorConfig {
        OperatorConfig {
            enabled: true,
            socket: dir.join("ctl.sock").display().to_string(),
            mode: 0o600,
            allowed_uids: vec![],
            allowed_gids: vec![],
            max_clients: 2,
            max_line_bytes: 256,
            max_requests_per_s: 1000.0,
            burst: 100,
            client_queue: 8,
            write_timeout_s: 0.5,
            idle_timeout_s: 30.0,
            max_watch_hz: 50.0,
            height_range_m: [0.5, 15.0],
        }
    }

    #[test]
    fn credentials_are_checked_against_the_lists() {
        let dir = std::env::temp_dir();
        let mut c = cfg(&dir);
        assert!(allowed(&c, 1000, 1000, 5));
        assert!(
            !allowed(&c, 1000, 0, 0),
            "empty lists: only the daemon's user"
        );
        c.allowed_uids = vec![1001];
        assert!(!allowed(&c, 1000, 1000, 5), "a list replaces the default");
        assert!(allowed(&c, 1000, 1001, 5));
        c.allowed_gids = vec![20];
        assert!(allowed(&c, 1000, 4242, 20));
    }

    #[test]
    fn a_stale_socket_is_replaced_and_a_live_one_is_not_stolen() {
        let dir = std::env::temp_dir().join(format!("qp-op-bind-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let c = cfg(&dir);
        // A leftover socket file with nobody listening.
        drop(std::os::unix::net::UnixListener::bind(&c.socket).unwrap());
        assert!(Path::new(&c.socket).exists());
        let b = bind(&c).expect("a stale socket is replaced");
        assert!(b.replaced_stale);
        let mode = std::fs::metadata(&c.socket).unwrap().permissions().mode() & 0o777;
        assert_eq!(mode, 0o600);
        let e = bind(&c)
            .err()
            .expect("a live socket is refused")
            .to_string();
        assert!(e.contains("another daemon is listening"), "{e}");
        drop(b);
        // Not a socket: never removed.
        let f = dir.join("plain");
        std::fs::write(&f, "keep me").unwrap();
        let mut c2 = c.clone();
        c2.socket = f.display().to_string();
        let e = bind(&c2).err().unwrap().to_string();
        assert!(e.contains("is not a socket"), "{e}");
        assert_eq!(std::fs::read_to_string(&f).unwrap(), "keep me");
        c2.socket = dir.join("no/such/dir/s.sock").display().to_string();
        let e = bind(&c2).err().unwrap().to_string();
        assert!(e.contains("does not exist"), "{e}");
        let _ = std::fs::remove_dir_all(&dir);
    }
}
