//! The flight log: one CSV file per flight with every control tick (state, observation, action,
//! setpoint, timings, mode) and every event (mode changes, failsafes, autopilot messages), which
//! `quadpilot plot` draws and the integration tests read back.
//!
//! The control loop must never wait on a disk, so records are small `Copy` values sent through a
//! bounded, preallocated channel to a writer thread; when the channel is full the record is
//! dropped and counted (the count is written at the end of the file), never blocking the loop.
//! Rows are of two kinds: `tick` rows fill every column, `event` rows only `t` and `event`.

use std::fmt::Write as _;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::{sync_channel, Receiver, SyncSender, TrySendError};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// Widest observation logged: shared (19) + the longest task observation (24).
pub const MAX_OBS: usize = 43;
/// Longest event text kept (longer texts are cut at a character boundary): room for the
/// connect diagnostics, which name every stream, its rate and the parameter to change.
pub const EVENT_TEXT: usize = 1024;

/// One control tick, as the loop saw and decided it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TickRecord {
    /// Flight time of the tick, s: wall time since the daemon started, or ticks x period when
    /// the loop runs in lockstep with a simulator.
    pub t: f64,
    /// Wall time of the tick start, s since the daemon started.
    pub wall_t: f64,
    pub tick: u64,
    pub task: &'static str,
    pub phase: &'static str,
    pub authority: &'static str,
    /// Which controller produced the action (`policy`, `classical`, `none`).
    pub controller: &'static str,
    pub armed: bool,
    /// The autopilot's mode name as the profile decodes it.
    pub autopilot_mode: &'static str,
    /// Receive time of the state used, wall s since start; state in world ENU / body FLU.
    pub state_t: f64,
    pub state_age_s: f64,
    pub p: [f64; 3],
    /// Hamilton (w, x, y, z), body to world.
    pub q: [f64; 4],
    pub v: [f64; 3],
    pub omega: [f64; 3],
    pub acc: [f64; 3],
    pub obs: [f32; MAX_OBS],
    pub obs_len: u8,
    pub action: [f32; 4],
    /// Collective thrust commanded, N, and as sent (normalised 0..1 through the thrust curve).
    pub thrust_n: f64,
    pub thrust_norm: f32,
    /// Body rates sent, FRD, rad/s (as on the wire).
    pub rates_frd: [f32; 3],
    /// Tick start minus its scheduled time, µs.
    pub lateness_us: f32,
    /// Tick start to setpoint handed to the I/O side, µs.
    pub compute_us: f32,
    /// Time in the controller (policy inference or classical), µs.
    pub controller_us: f32,
    /// State receive time to setpoint handed to the I/O side, µs.
    pub latency_us: f32,
    pub consecutive_overruns: u32,
}

impl TickRecord {
    /// An all-zero record to fill in (the loop keeps one and overwrites it every tick).
    pub const EMPTY: TickRecord = TickRecord {
        t: 0.0,
        wall_t: 0.0,
        tick: 0,
        task: "",
        phase: "",
        authority: "",
        controller: "",
        armed: false,
        autopilot_mode: "",
        state_t: 0.0,
        state_age_s: 0.0,
        p: [0.0; 3],
        q: [1.0, 0.0, 0.0, 0.0],
        v: [0.0; 3],
        omega: [0.0; 3],
        acc: [0.0; 3],
        obs: [0.0; MAX_OBS],
        obs_len: 0,
        action: [0.0; 4],
        thrust_n: 0.0,
        thrust_norm: 0.0,
        rates_frd: [0.0; 3],
        lateness_us: 0.0,
        compute_us: 0.0,
        controller_us: 0.0,
        latency_us: 0.0,
        consecutive_overruns: 0,
    };
}

/// A short text kept inline so an event is `Copy` and costs no allocation to send.
#[derive(Clone, Copy, PartialEq, Eq)]
pub struct EventText {
    bytes: [u8; EVENT_TEXT],
    len: u16,
}

impl EventText {
    pub fn new(s: &str) -> Self {
        Self::format(format_args!("{s}"))
    }

    /// Format into an inline text without allocating (cut when full).
    pub fn format(args: std::fmt::Arguments<'_>) -> Self {
        let mut t = Self {
            bytes: [0; EVENT_TEXT],
            len: 0,
        };
        let _ = std::fmt::Write::write_fmt(&mut t, args);
        t
    }

    pub fn as_str(&self) -> &str {
        // Built from a `&str` cut at a char boundary, so always valid UTF-8.
        std::str::from_utf8(&self.bytes[..self.len as usize]).unwrap_or("")
    }
}

impl std::fmt::Write for EventText {
    fn write_str(&mut self, s: &str) -> std::fmt::Result {
        let room = EVENT_TEXT - self.len as usize;
        let mut end = s.len().min(room);
        while !s.is_char_boundary(end) {
            end -= 1;
        }
        let at = self.len as usize;
        self.bytes[at..at + end].copy_from_slice(&s.as_bytes()[..end]);
        self.len += end as u16;
        Ok(())
    }
}

impl std::fmt::Debug for EventText {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{:?}", self.as_str())
    }
}

/// What goes down the channel.
#[derive(Debug, Clone, Copy)]
pub enum Record {
    Tick(TickRecord),
    /// `t` is flight time (NaN when the sender does not know it: the I/O side), `wall` wall
    /// time, both s since the daemon started.
    Event {
        t: f64,
        wall: f64,
        text: EventText,
    },
}

/// The sending side: cheap to clone, never blocks.
#[derive(Clone)]
pub struct LogSender {
    tx: Option<SyncSender<Box<Record>>>,
    /// Records lost because the channel was full (or the writer died).
    dropped: Arc<AtomicU64>,
    epoch: Instant,
}

impl LogSender {
    /// A sender that discards everything (no log file), e.g. in unit tests.
    pub fn disabled() -> Self {
        Self {
            tx: None,
            dropped: Arc::new(AtomicU64::new(0)),
            epoch: Instant::now(),
        }
    }

    fn send(&self, r: Box<Record>) {
        let Some(tx) = &self.tx else { return };
        match tx.try_send(r) {
            Ok(()) => {}
            Err(TrySendError::Full(_)) | Err(TrySendError::Disconnected(_)) => {
                self.dropped.fetch_add(1, Ordering::Relaxed);
            }
        }
    }

    /// Log an event at flight time `t` (NaN if unknown) and wall time `wall`. Allocates one
    /// small box: not for the hot path's every tick, only for things that happen (messages
    /// from the autopilot, command outcomes).
    pub fn event_at(&self, t: f64, wall: f64, text: &str) {
        self.send(Box::new(Record::Event {
            t,
            wall,
            text: EventText::new(text),
        }));
    }

    /// Log an event now (wall time; flight time unknown to the sender).
    pub fn event(&self, text: &str) {
        self.event_at(f64::NAN, self.epoch.elapsed().as_secs_f64(), text);
    }

    /// Records dropped so far.
    pub fn dropped(&self) -> u64 {
        self.dropped.load(Ordering::Relaxed)
    }
}

/// The control thread's side of the log: sends ticks and events without allocating, in boxes
/// the writer thread hands back through a pool (the channel moves a pointer, not 600 bytes).
pub struct TickSender {
    tx: Option<SyncSender<Box<Record>>>,
    pool: Option<Receiver<Box<Record>>>,
    dropped: Arc<AtomicU64>,
    /// Wall time stamped on events (the loop sets it every tick).
    wall: f64,
}

impl TickSender {
    pub fn disabled() -> Self {
        Self {
            tx: None,
            pool: None,
            dropped: Arc::new(AtomicU64::new(0)),
            wall: 0.0,
        }
    }

    /// The wall time events of this tick are stamped with.
    pub fn set_wall(&mut self, wall: f64) {
        self.wall = wall;
    }

    /// Send one tick record; drops (and counts) it if no recycled box or no channel slot is free.
    pub fn tick(&mut self, r: &TickRecord) {
        let (Some(tx), Some(pool)) = (&self.tx, &self.pool) else {
            return;
        };
        let Ok(mut b) = pool.try_recv() else {
            self.dropped.fetch_add(1, Ordering::Relaxed);
            return;
        };
        *b = Record::Tick(*r);
        if tx.try_send(b).is_err() {
            self.dropped.fetch_add(1, Ordering::Relaxed);
        }
    }

    /// Log an event from the control thread (a failsafe, a phase change) without allocating:
    /// `log.event(t, format_args!("failsafe: {reason}"))`.
    pub fn event(&mut self, t: f64, text: std::fmt::Arguments<'_>) {
        let (Some(tx), Some(pool)) = (&self.tx, &self.pool) else {
            return;
        };
        let Ok(mut b) = pool.try_recv() else {
            self.dropped.fetch_add(1, Ordering::Relaxed);
            return;
        };
        *b = Record::Event {
            t,
            wall: self.wall,
            text: EventText::format(text),
        };
        if tx.try_send(b).is_err() {
            self.dropped.fetch_add(1, Ordering::Relaxed);
        }
    }

    /// Records dropped so far (ticks and events).
    pub fn dropped(&self) -> u64 {
        self.dropped.load(Ordering::Relaxed)
    }
}

/// A running log: the writer thread plus the handles to feed it.
pub struct FlightLog {
    pub path: PathBuf,
    pub events: LogSender,
    writer: Option<std::thread::JoinHandle<std::io::Result<u64>>>,
}

impl FlightLog {
    /// Create `path` (and its directory) and start the writer thread. `capacity` records can be
    /// in flight at once (at 500 Hz, 4096 is eight seconds of a stalled disk).
    pub fn create(
        path: &Path,
        capacity: usize,
        epoch: Instant,
    ) -> crate::Result<(Self, TickSender)> {
        use anyhow::Context;
        if let Some(dir) = path.parent() {
            if !dir.as_os_str().is_empty() {
                std::fs::create_dir_all(dir).with_context(|| {
                    format!("cannot create flight log directory {}", dir.display())
                })?;
            }
        }
        let file = std::fs::File::create(path)
            .with_context(|| format!("cannot create flight log {}", path.display()))?;
        let (tx, rx) = sync_channel::<Box<Record>>(capacity * 2);
        let (pool_tx, pool_rx) = sync_channel::<Box<Record>>(capacity);
        for _ in 0..capacity {
            let _ = pool_tx.try_send(Box::new(Record::Tick(TickRecord::EMPTY)));
        }
        let dropped = Arc::new(AtomicU64::new(0));
        let d = dropped.clone();
        let writer = std::thread::Builder::new()
            .name("flightlog".into())
            .spawn(move || write_loop(file, rx, pool_tx, d))?;
        Ok((
            Self {
                path: path.to_path_buf(),
                events: LogSender {
                    tx: Some(tx.clone()),
                    dropped: dropped.clone(),
                    epoch,
                },
                writer: Some(writer),
            },
            TickSender {
                tx: Some(tx),
                pool: Some(pool_rx),
                dropped,
                wall: 0.0,
            },
        ))
    }

    /// Wait for the writer to drain and close the file (all senders must be dropped first,
    /// except `self.events`, which this drops). Returns the number of rows written.
    pub fn finish(mut self) -> crate::Result<u64> {
        self.events.tx = None;
        match self.writer.take().map(|w| w.join()) {
            Some(Ok(r)) => Ok(r?),
            Some(Err(_)) => anyhow::bail!("flight log writer thread panicked"),
            None => Ok(0),
        }
    }
}

/// The CSV header, in column order.
pub fn header() -> String {
    let mut h = String::from(
        "kind,t,wall_t,tick,task,phase,authority,controller,armed,autopilot_mode,state_t,state_age_s,\
         px,py,pz,qw,qx,qy,qz,vx,vy,vz,wx,wy,wz,ax,ay,az,obs_len",
    );
    for i in 0..MAX_OBS {
        let _ = write!(h, ",obs{i}");
    }
    h.push_str(
        ",a0,a1,a2,a3,thrust_n,thrust_norm,rate_frd_x,rate_frd_y,rate_frd_z,\
         lateness_us,compute_us,controller_us,latency_us,consecutive_overruns,event",
    );
    h
}

fn write_loop(
    file: std::fs::File,
    rx: Receiver<Box<Record>>,
    pool: SyncSender<Box<Record>>,
    dropped: Arc<AtomicU64>,
) -> std::io::Result<u64> {
    let mut out = BufWriter::with_capacity(1 << 16, file);
    writeln!(out, "{}", header())?;
    let mut line = String::with_capacity(2048);
    let mut rows = 0u64;
    let mut last_flush = Instant::now();
    let mut last_t = 0.0;
    loop {
        match rx.recv_timeout(Duration::from_millis(250)) {
            Ok(r) => {
                line.clear();
                match &*r {
                    Record::Tick(t) => {
                        last_t = t.t;
                        format_tick(&mut line, t);
                    }
                    Record::Event { t, wall, text } => {
                        if t.is_finite() {
                            last_t = *t;
                        }
                        format_event(&mut line, *t, *wall, text.as_str());
                    }
                }
                out.write_all(line.as_bytes())?;
                rows += 1;
                // Back to the pool for the control thread; a surplus box is simply freed.
                let _ = pool.try_send(r);
            }
            Err(std::sync::mpsc::RecvTimeoutError::Timeout) => {}
            Err(std::sync::mpsc::RecvTimeoutError::Disconnected) => break,
        }
        if last_flush.elapsed() > Duration::from_millis(500) {
            out.flush()?;
            last_flush = Instant::now();
        }
    }
    let n = dropped.load(Ordering::Relaxed);
    line.clear();
    format_event(
        &mut line,
        last_t,
        f64::NAN,
        &format!("flight log closed: {rows} rows written, {n} records dropped"),
    );
    out.write_all(line.as_bytes())?;
    out.flush()?;
    Ok(rows + 1)
}

fn format_tick(s: &mut String, r: &TickRecord) {
    let _ = write!(
        s,
        "tick,{:.6},{:.6},{},{},{},{},{},{},{},{:.6},{:.6}",
        r.t,
        r.wall_t,
        r.tick,
        r.task,
        r.phase,
        r.authority,
        r.controller,
        r.armed as u8,
        r.autopilot_mode,
        r.state_t,
        r.state_age_s
    );
    for x in
        r.p.iter()
            .chain(&r.q)
            .chain(&r.v)
            .chain(&r.omega)
            .chain(&r.acc)
    {
        let _ = write!(s, ",{x:.6}");
    }
    let _ = write!(s, ",{}", r.obs_len);
    for (i, x) in r.obs.iter().enumerate() {
        if i < r.obs_len as usize {
            let _ = write!(s, ",{x}");
        } else {
            s.push(',');
        }
    }
    for x in &r.action {
        let _ = write!(s, ",{x}");
    }
    let _ = write!(s, ",{:.5},{}", r.thrust_n, r.thrust_norm);
    for x in &r.rates_frd {
        let _ = write!(s, ",{x}");
    }
    let _ = writeln!(
        s,
        ",{:.1},{:.1},{:.1},{:.1},{},",
        r.lateness_us, r.compute_us, r.controller_us, r.latency_us, r.consecutive_overruns
    );
}

fn format_event(s: &mut String, t: f64, wall: f64, text: &str) {
    let empties = header().matches(',').count() - 3;
    let num = |x: f64| {
        if x.is_finite() {
            format!("{x:.6}")
        } else {
            String::new()
        }
    };
    let _ = write!(s, "event,{},{}", num(t), num(wall));
    for _ in 0..empties {
        s.push(',');
    }
    s.push(',');
    s.push('"');
    for c in text.chars() {
        match c {
            '"' => s.push_str("\"\""),
            '\n' | '\r' => s.push(' '),
            c => s.push(c),
        }
    }
    s.push_str("\"\n");
}

/// A flight log read back: columns by name.
#[derive(Debug, Clone)]
pub struct Table {
    pub columns: Vec<String>,
    /// Tick rows, each as its fields (strings; see [`Table::f64s`]).
    pub ticks: Vec<Vec<String>>,
    /// `(t, text)` of every event row (`t` flight time, or wall time when the sender did not
    /// know the flight time).
    pub events: Vec<(f64, String)>,
}

impl Table {
    pub fn column(&self, name: &str) -> Option<usize> {
        self.columns.iter().position(|c| c == name)
    }

    /// A numeric column of the tick rows (unparsable or empty fields read as NaN).
    pub fn f64s(&self, name: &str) -> crate::Result<Vec<f64>> {
        let i = self
            .column(name)
            .ok_or_else(|| anyhow::anyhow!("flight log has no column {name:?}"))?;
        Ok(self
            .ticks
            .iter()
            .map(|r| r.get(i).and_then(|s| s.parse().ok()).unwrap_or(f64::NAN))
            .collect())
    }

    /// A text column of the tick rows.
    pub fn strs(&self, name: &str) -> crate::Result<Vec<&str>> {
        let i = self
            .column(name)
            .ok_or_else(|| anyhow::anyhow!("flight log has no column {name:?}"))?;
        Ok(self
            .ticks
            .iter()
            .map(|r| r.get(i).map(String::as_str).unwrap_or(""))
            .collect())
    }

    /// Events whose text contains `needle`.
    pub fn events_containing(&self, needle: &str) -> Vec<&(f64, String)> {
        self.events
            .iter()
            .filter(|(_, e)| e.contains(needle))
            .collect()
    }
}

/// Split one CSV line into fields (quoted fields may hold commas and doubled quotes).
fn split_csv(line: &str) -> Vec<String> {
    let mut out = Vec::new();
    let mut cur = String::new();
    let mut quoted = false;
    let mut chars = line.chars().peekable();
    while let Some(c) = chars.next() {
        match (c, quoted) {
            ('"', true) if chars.peek() == Some(&'"') => {
                cur.push('"');
                chars.next();
            }
            ('"', _) => quoted = !quoted,
            (',', false) => out.push(std::mem::take(&mut cur)),
            (c, _) => cur.push(c),
        }
    }
    out.push(cur);
    out
}

/// Read a flight log written by [`FlightLog`].
pub fn read(path: &Path) -> crate::Result<Table> {
    use anyhow::Context;
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("cannot read flight log {}", path.display()))?;
    parse(&text).with_context(|| format!("{} is not a quadpilot flight log", path.display()))
}

/// Parse flight-log CSV text.
pub fn parse(text: &str) -> crate::Result<Table> {
    let mut lines = text.lines();
    let columns = split_csv(lines.next().unwrap_or_default());
    if columns.first().map(String::as_str) != Some("kind")
        || columns.last().map(String::as_str) != Some("event")
    {
        anyhow::bail!("the header must start with `kind` and end with `event`");
    }
    let t_col = 1;
    let mut ticks = Vec::new();
    let mut events = Vec::new();
    for (n, line) in lines.enumerate() {
        if line.is_empty() {
            continue;
        }
        let f = split_csv(line);
        match f.first().map(String::as_str) {
            Some("tick") => ticks.push(f),
            Some("event") => {
                let t = f
                    .get(t_col)
                    .and_then(|s| s.parse().ok())
                    .unwrap_or(f64::NAN);
                events.push((t, f.last().cloned().unwrap_or_default()));
            }
            _ => anyhow::bail!("line {}: unknown row kind (allowed: tick, event)", n + 2),
        }
    }
    Ok(Table {
        columns,
        ticks,
        events,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ticks_and_events_round_trip_through_the_file() {
        let dir = std::env::temp_dir().join(format!("qp-flightlog-{}", std::process::id()));
        let path = dir.join("flight.csv");
        let (log, mut ticks) = FlightLog::create(&path, 64, Instant::now()).unwrap();
        log.events.event_at(0.5, 0.1, "mode OFFBOARD, \"accepted\"");
        ticks.event(0.75, format_args!("failsafe: {}", 42));
        let mut r = TickRecord::EMPTY;
        r.t = 1.25;
        r.tick = 7;
        r.task = "racing";
        r.authority = "policy";
        r.p = [1.0, -2.0, 3.5];
        r.obs_len = 2;
        r.obs[0] = 0.25;
        r.obs[1] = -1.5;
        r.action = [0.1, 0.2, 0.3, -0.4];
        ticks.tick(&r);
        drop(ticks);
        let rows = log.finish().unwrap();
        assert_eq!(rows, 4);
        let t = read(&path).unwrap();
        assert_eq!(t.ticks.len(), 1);
        assert_eq!(t.columns.len(), t.ticks[0].len());
        assert_eq!(t.f64s("pz").unwrap(), vec![3.5]);
        assert_eq!(t.f64s("obs1").unwrap(), vec![-1.5]);
        assert!(t.f64s("obs2").unwrap()[0].is_nan());
        assert_eq!(t.f64s("a3").unwrap(), vec![-0.4]);
        assert_eq!(t.strs("task").unwrap(), vec!["racing"]);
        assert_eq!(
            t.events[0],
            (0.5, "mode OFFBOARD, \"accepted\"".to_string())
        );
        assert_eq!(t.events[1].1, "failsafe: 42");
        assert!(
            t.events[2].1.contains("0 records dropped"),
            "{:?}",
            t.events
        );
        std::fs::remove_dir_all(dir).ok();
    }

    #[test]
    fn a_full_channel_drops_and_counts_instead_of_blocking() {
        let dir = std::env::temp_dir().join(format!("qp-flightlog-full-{}", std::process::id()));
        let (log, mut ticks) = FlightLog::create(&dir.join("f.csv"), 4, Instant::now()).unwrap();
        let start = Instant::now();
        for _ in 0..10_000 {
            ticks.tick(&TickRecord::EMPTY);
        }
        assert!(start.elapsed() < Duration::from_secs(1));
        let dropped = ticks.dropped.load(Ordering::Relaxed);
        drop(ticks);
        let rows = log.finish().unwrap();
        assert_eq!(
            rows - 1 + dropped,
            10_000,
            "every record is written or counted"
        );
        std::fs::remove_dir_all(dir).ok();
    }

    #[test]
    fn event_text_is_cut_at_a_char_boundary() {
        let long = "é".repeat(200);
        let t = EventText::new(&long);
        assert!(t.as_str().len() <= EVENT_TEXT);
        assert!(t.as_str().chars().all(|c| c == 'é'));
    }

    #[test]
    fn a_foreign_csv_is_refused() {
        assert!(parse("a,b,c\n1,2,3\n").is_err());
    }
}
