//! The operator socket's wire format, as pure functions on bytes (no sockets here, so every
//! case is a unit test): line framing with a length bound, request parsing with an error that
//! names the field and its allowed values, and the response lines. docs/OPERATOR.md is the
//! user's description of the same protocol; keep the two in step.
//!
//! One request is one line of JSON, one object with a `cmd`; each gets exactly one response
//! line, `{"ok":true,...}` or `{"ok":false,"error":{...}}`, in order. `watch` also starts a
//! stream of `{"stream":"status",...}` lines between responses.

use super::command::{Command, Status, NOTE_BYTES};
use crate::tasks::TaskKind;
use serde_json::{json, Map, Value};

/// Version of this protocol (in every status).
pub const PROTOCOL_VERSION: u32 = 1;

/// Every `cmd`.
pub const COMMANDS: [&str; 10] = [
    "task", "race", "vel", "height", "hover", "land", "kill", "resume", "status", "watch",
];

/// Values of `task`'s `task` field (`tracking` is accepted for `track`, docs/DESIGN.md §2).
pub const TASK_VALUES: [&str; 6] = ["racing", "stabilize", "track", "tracking", "hover", "land"];

/// Fields every request may carry.
const COMMON_FIELDS: [&str; 3] = ["cmd", "id", "reason"];

/// Longest string `id`, bytes.
pub const ID_BYTES: usize = 64;

/// The slowest `watch` stream, Hz (a line every 10 s).
pub const MIN_WATCH_HZ: f64 = 0.1;

/// What the daemon accepts, from its config and the policy's training.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Limits {
    /// Largest |v_d| per axis the policy was trained on (x, y, z), m/s.
    pub velocity_max_mps: [f64; 3],
    /// Allowed `height` targets, world ENU z, m.
    pub height_range_m: [f64; 2],
    /// Gates on the race track.
    pub gates: usize,
    pub max_watch_hz: f64,
}

/// A request, checked and in range.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Request {
    Task(TaskKind),
    Hover,
    Land,
    Kill,
    Resume,
    /// Racing from gate `gate` (1-based).
    Race {
        gate: u16,
    },
    /// Track's v_d, world ENU, m/s, after the clamp to the trained range.
    Velocity {
        v: [f64; 3],
        requested: [f64; 3],
        clamped: bool,
    },
    /// Stabilize's z_d, world ENU z, m.
    Height(f64),
    Status,
    /// Stream status at `hz` (0 stops the stream).
    Watch {
        hz: f64,
    },
}

impl Request {
    /// What the control loop gets (`None`: answered by the server alone).
    pub fn command(&self) -> Option<Command> {
        Some(match *self {
            Request::Task(k) => Command::Task(k),
            Request::Hover => Command::Hover,
            Request::Land => Command::Land,
            Request::Kill => Command::Kill,
            Request::Resume => Command::Resume,
            Request::Race { gate } => Command::RaceFrom(gate.saturating_sub(1)),
            Request::Velocity { v, .. } => Command::Velocity(v),
            Request::Height(z) => Command::Height(z),
            Request::Status | Request::Watch { .. } => return None,
        })
    }
}

/// A parsed request line.
#[derive(Debug, Clone, PartialEq)]
pub struct Parsed {
    /// The request's `cmd`, echoed in the answer.
    pub cmd: &'static str,
    /// The client's `id`, echoed in the response.
    pub id: Option<Value>,
    /// Why (logged with the command), at most [`NOTE_BYTES`].
    pub reason: Option<String>,
    pub request: Request,
}

/// Why a request was not carried out.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ErrorCode {
    /// Not JSON, or not a JSON object.
    Malformed,
    /// Longer than `[operator] max_line_bytes`.
    TooLong,
    UnknownCommand,
    UnknownField,
    MissingField,
    WrongType,
    OutOfRange,
    /// The control loop's command queue is full; send again.
    Busy,
    /// The flight has ended; only `status` and `watch` are answered.
    NotFlying,
    /// The peer's credentials are not in `allowed_uids` / `allowed_gids`.
    NotAllowed,
    /// `max_clients` are connected.
    TooManyClients,
    /// The client sent nothing for `[operator] idle_timeout_s`.
    IdleTimeout,
}

impl ErrorCode {
    pub fn as_str(self) -> &'static str {
        match self {
            ErrorCode::Malformed => "malformed",
            ErrorCode::TooLong => "too_long",
            ErrorCode::UnknownCommand => "unknown_command",
            ErrorCode::UnknownField => "unknown_field",
            ErrorCode::MissingField => "missing_field",
            ErrorCode::WrongType => "wrong_type",
            ErrorCode::OutOfRange => "out_of_range",
            ErrorCode::Busy => "busy",
            ErrorCode::NotFlying => "not_flying",
            ErrorCode::NotAllowed => "not_allowed",
            ErrorCode::TooManyClients => "too_many_clients",
            ErrorCode::IdleTimeout => "idle_timeout",
        }
    }
}

/// An error response: the code, the field at fault (if one is), a sentence, and what is allowed.
#[derive(Debug, Clone, PartialEq)]
pub struct ProtoError {
    pub id: Option<Value>,
    pub code: ErrorCode,
    pub field: Option<String>,
    pub message: String,
    pub allowed: Option<Value>,
}

impl ProtoError {
    pub fn new(code: ErrorCode, message: impl Into<String>) -> Self {
        Self {
            id: None,
            code,
            field: None,
            message: message.into(),
            allowed: None,
        }
    }

    fn field(mut self, f: &str) -> Self {
        self.field = Some(shown(f));
        self
    }

    fn allowed(mut self, a: Value) -> Self {
        self.allowed = Some(a);
        self
    }

    /// The response line (with its newline).
    pub fn to_line(&self) -> String {
        let mut e = Map::new();
        e.insert("code".into(), self.code.as_str().into());
        if let Some(f) = &self.field {
            e.insert("field".into(), f.clone().into());
        }
        e.insert("message".into(), self.message.clone().into());
        if let Some(a) = &self.allowed {
            e.insert("allowed".into(), a.clone());
        }
        let mut o = Map::new();
        o.insert("ok".into(), false.into());
        if let Some(id) = &self.id {
            o.insert("id".into(), id.clone());
        }
        o.insert("error".into(), Value::Object(e));
        line(Value::Object(o))
    }
}

/// A client-supplied name, cut for echoing (a hostile key can be as long as the line).
fn shown(s: &str) -> String {
    let mut end = s.len().min(64);
    while !s.is_char_boundary(end) {
        end -= 1;
    }
    s[..end].to_string()
}

fn line(v: Value) -> String {
    let mut s = v.to_string();
    s.push('\n');
    s
}

/// Fields a `cmd` takes besides the common ones.
fn fields_of(cmd: &str) -> &'static [&'static str] {
    match cmd {
        "task" => &["task"],
        "race" => &["gate"],
        "vel" => &["v"],
        "height" => &["z"],
        "watch" => &["hz"],
        _ => &[],
    }
}

fn list(items: &[&str]) -> Value {
    Value::Array(items.iter().map(|s| Value::from(*s)).collect())
}

/// Parse one request line (without its newline; a trailing `\r` is fine).
pub fn parse_request(line: &[u8], limits: &Limits) -> Result<Parsed, ProtoError> {
    let o = json_object(line)?;
    let id = request_id(&o)?;
    let with_id = |mut e: ProtoError| {
        e.id = id.clone();
        e
    };
    let cmd = command_of(&o).map_err(with_id)?;
    no_unknown_field(cmd, &o).map_err(with_id)?;
    let reason = reason_of(&o).map_err(with_id)?;
    let request = request_of(cmd, &o, limits).map_err(with_id)?;
    Ok(Parsed {
        cmd,
        id,
        reason,
        request,
    })
}

/// The line as one JSON object.
fn json_object(line: &[u8]) -> Result<Map<String, Value>, ProtoError> {
    let v: Value = serde_json::from_slice(line).map_err(|e| {
        ProtoError::new(
            ErrorCode::Malformed,
            format!("not JSON ({e}); a request is one JSON object per line, e.g. {{\"cmd\":\"status\"}}"),
        )
    })?;
    let Value::Object(o) = v else {
        return Err(ProtoError::new(
            ErrorCode::Malformed,
            "a request is a JSON object, e.g. {\"cmd\":\"status\"}",
        ));
    };
    Ok(o)
}

/// The client's `id` (an integer or a short string), echoed in the answer.
fn request_id(o: &Map<String, Value>) -> Result<Option<Value>, ProtoError> {
    match o.get("id") {
        None => Ok(None),
        Some(Value::Number(n)) if n.is_u64() || n.is_i64() => Ok(Some(Value::Number(n.clone()))),
        Some(Value::String(s)) if s.len() <= ID_BYTES => Ok(Some(Value::String(s.clone()))),
        Some(_) => Err(ProtoError::new(
            ErrorCode::WrongType,
            format!("`id` must be an integer or a string of at most {ID_BYTES} bytes"),
        )
        .field("id")
        .allowed("integer or string".into())),
    }
}

/// The request's `cmd`, one of [`COMMANDS`].
fn command_of(o: &Map<String, Value>) -> Result<&'static str, ProtoError> {
    let cmd = match o.get("cmd") {
        None => {
            return Err(
                ProtoError::new(ErrorCode::MissingField, "every request needs a `cmd`")
                    .field("cmd")
                    .allowed(list(&COMMANDS)),
            )
        }
        Some(Value::String(s)) => s.as_str(),
        Some(_) => {
            return Err(
                ProtoError::new(ErrorCode::WrongType, "`cmd` must be a string")
                    .field("cmd")
                    .allowed(list(&COMMANDS)),
            )
        }
    };
    COMMANDS.iter().copied().find(|c| *c == cmd).ok_or_else(|| {
        ProtoError::new(
            ErrorCode::UnknownCommand,
            format!("unknown command {:?}", shown(cmd)),
        )
        .field("cmd")
        .allowed(list(&COMMANDS))
    })
}

/// Every field is a common one or one `cmd` takes.
fn no_unknown_field(cmd: &str, o: &Map<String, Value>) -> Result<(), ProtoError> {
    let own = fields_of(cmd);
    let Some(k) = o
        .keys()
        .find(|k| !COMMON_FIELDS.contains(&k.as_str()) && !own.contains(&k.as_str()))
    else {
        return Ok(());
    };
    let mut allowed: Vec<&str> = COMMON_FIELDS.to_vec();
    allowed.extend_from_slice(own);
    Err(ProtoError::new(
        ErrorCode::UnknownField,
        format!("`{cmd}` takes no field {:?}", shown(k)),
    )
    .field(k)
    .allowed(list(&allowed)))
}

/// The optional `reason`, at most [`NOTE_BYTES`].
fn reason_of(o: &Map<String, Value>) -> Result<Option<String>, ProtoError> {
    match o.get("reason") {
        None => Ok(None),
        Some(Value::String(s)) if s.len() <= NOTE_BYTES => Ok(Some(s.clone())),
        Some(Value::String(s)) => Err(ProtoError::new(
            ErrorCode::OutOfRange,
            format!(
                "`reason` is {} bytes; allowed at most {NOTE_BYTES}",
                s.len()
            ),
        )
        .field("reason")
        .allowed(format!("string of at most {NOTE_BYTES} bytes").into())),
        Some(_) => Err(
            ProtoError::new(ErrorCode::WrongType, "`reason` must be a string")
                .field("reason")
                .allowed(format!("string of at most {NOTE_BYTES} bytes").into()),
        ),
    }
}

fn number(o: &Map<String, Value>, key: &str, what: &str) -> Result<Option<f64>, ProtoError> {
    match o.get(key) {
        None => Ok(None),
        Some(Value::Number(n)) => Ok(n.as_f64()),
        Some(_) => Err(ProtoError::new(
            ErrorCode::WrongType,
            format!("`{key}` must be a number ({what})"),
        )
        .field(key)
        .allowed("number".into())),
    }
}

fn required<T>(v: Option<T>, key: &str, allowed: Value) -> Result<T, ProtoError> {
    v.ok_or_else(|| {
        ProtoError::new(
            ErrorCode::MissingField,
            format!("this command needs `{key}`"),
        )
        .field(key)
        .allowed(allowed)
    })
}

fn request_of(cmd: &str, o: &Map<String, Value>, l: &Limits) -> Result<Request, ProtoError> {
    Ok(match cmd {
        "task" => task_request(o)?,
        "race" => race_request(o, l)?,
        "vel" => velocity_request(o, l)?,
        "height" => height_request(o, l)?,
        "watch" => watch_request(o, l)?,
        "hover" => Request::Hover,
        "land" => Request::Land,
        "kill" => Request::Kill,
        "resume" => Request::Resume,
        _ => Request::Status,
    })
}

/// `task`: a task, or hover / land.
fn task_request(o: &Map<String, Value>) -> Result<Request, ProtoError> {
    let allowed = list(&TASK_VALUES);
    let t = required(o.get("task"), "task", allowed.clone())?;
    let Value::String(t) = t else {
        return Err(
            ProtoError::new(ErrorCode::WrongType, "`task` must be a string")
                .field("task")
                .allowed(allowed),
        );
    };
    Ok(match t.as_str() {
        "hover" => Request::Hover,
        "land" => Request::Land,
        s => match s.parse::<TaskKind>() {
            Ok(k) => Request::Task(k),
            Err(_) => {
                return Err(ProtoError::new(
                    ErrorCode::OutOfRange,
                    format!("unknown task {:?}", shown(s)),
                )
                .field("task")
                .allowed(allowed))
            }
        },
    })
}

/// `race`: from a gate on the track (1-based; 1 when not given).
fn race_request(o: &Map<String, Value>, l: &Limits) -> Result<Request, ProtoError> {
    let allowed = format!("integer 1 ..= {}", l.gates);
    if l.gates == 0 {
        return Err(
            ProtoError::new(ErrorCode::OutOfRange, "the race track has no gates").field("gate"),
        );
    }
    let gate = match o.get("gate") {
        None => 1,
        Some(Value::Number(n)) if n.is_u64() || n.is_i64() => {
            match n.as_u64().filter(|g| (1..=l.gates as u64).contains(g)) {
                Some(g) => g as u16,
                None => {
                    return Err(ProtoError::new(
                        ErrorCode::OutOfRange,
                        format!("gate {n} is not on the track"),
                    )
                    .field("gate")
                    .allowed(allowed.into()))
                }
            }
        }
        Some(_) => {
            return Err(ProtoError::new(
                ErrorCode::WrongType,
                "`gate` must be an integer (1 = the first gate)",
            )
            .field("gate")
            .allowed(allowed.into()))
        }
    };
    Ok(Request::Race { gate })
}

/// `vel`: track's v_d, clamped to the trained range.
fn velocity_request(o: &Map<String, Value>, l: &Limits) -> Result<Request, ProtoError> {
    let allowed: Value = "array of 3 numbers [vx, vy, vz], m/s, world ENU".into();
    let v = required(o.get("v"), "v", allowed.clone())?;
    let wrong = || {
        ProtoError::new(
            ErrorCode::WrongType,
            "`v` must be an array of 3 numbers [vx, vy, vz] (m/s, world ENU)",
        )
        .field("v")
        .allowed(allowed.clone())
    };
    let Value::Array(a) = v else {
        return Err(wrong());
    };
    if a.len() != 3 {
        return Err(wrong());
    }
    let mut requested = [0.0; 3];
    for (r, x) in requested.iter_mut().zip(a) {
        *r = x.as_f64().ok_or_else(wrong)?;
    }
    let mut v = requested;
    for (x, m) in v.iter_mut().zip(l.velocity_max_mps) {
        *x = x.clamp(-m, m);
    }
    Ok(Request::Velocity {
        v,
        requested,
        clamped: v != requested,
    })
}

/// `height`: stabilize's z_d within `[operator] height_range_m`.
fn height_request(o: &Map<String, Value>, l: &Limits) -> Result<Request, ProtoError> {
    let [lo, hi] = l.height_range_m;
    let allowed: Value = format!("number {lo} ..= {hi} (world ENU z, m)").into();
    let z = required(number(o, "z", "world ENU z, m")?, "z", allowed.clone())?;
    if !(lo..=hi).contains(&z) {
        return Err(ProtoError::new(
            ErrorCode::OutOfRange,
            format!("height {z} m is outside [operator] height_range_m"),
        )
        .field("z")
        .allowed(allowed));
    }
    Ok(Request::Height(z))
}

/// `watch`: the stream's rate (5 Hz when not given; 0 stops it).
fn watch_request(o: &Map<String, Value>, l: &Limits) -> Result<Request, ProtoError> {
    let max = l.max_watch_hz;
    let hz = number(o, "hz", "status lines per second")?.unwrap_or(5.0f64.min(max));
    // Bounded where it is parsed: a tiny rate (1e-300) would make a period no timer can
    // hold, so the slowest stream is one line every 10 s.
    if !(hz == 0.0 || (MIN_WATCH_HZ..=max).contains(&hz)) {
        return Err(ProtoError::new(
            ErrorCode::OutOfRange,
            format!("{hz} Hz is outside the stream's rates"),
        )
        .field("hz")
        .allowed(format!("0 (stops the stream) or a number {MIN_WATCH_HZ} ..= {max}").into()));
    }
    Ok(Request::Watch { hz })
}

/// The status as JSON (the `status` field of `status` answers and stream lines).
pub fn status_json(s: &Status) -> Value {
    json!({
        "t": s.t,
        "task": s.task.name(),
        "phase": s.phase,
        "authority": s.authority,
        "mode": s.autopilot_mode,
        "armed": s.armed,
        "reason": s.reason.map(|r| r.to_string()),
        "loop_rate_hz": s.loop_rate_hz,
        "last_latency_us": s.last_latency_us,
        "position": s.position,
        "z_d": s.z_d,
        "v_d": s.v_d,
        "next_gate": s.next_gate,
        "done": s.done,
        "protocol": PROTOCOL_VERSION,
    })
}

fn ok_object(id: &Option<Value>, cmd: &str) -> Map<String, Value> {
    let mut o = Map::new();
    o.insert("ok".into(), true.into());
    if let Some(id) = id {
        o.insert("id".into(), id.clone());
    }
    o.insert("cmd".into(), cmd.into());
    o
}

/// The answer to a request that was carried out (queued for the loop, or answered here).
/// `kill_queue_full`: a kill found the queue full (it is latched all the same).
pub fn ok_line(p: &Parsed, limits: &Limits, status: &Status, kill_queue_full: bool) -> String {
    let mut o = ok_object(&p.id, p.cmd);
    match p.request {
        Request::Task(k) => {
            o.insert("task".into(), k.name().into());
        }
        Request::Hover => {
            o.insert("task".into(), "hover".into());
        }
        Request::Land => {
            o.insert("task".into(), "land".into());
        }
        Request::Race { gate } => {
            o.insert("gate".into(), gate.into());
        }
        Request::Velocity {
            v,
            requested,
            clamped,
        } => {
            o.insert("v".into(), json!(v));
            o.insert("requested".into(), json!(requested));
            o.insert("clamped".into(), clamped.into());
            o.insert("limit_mps".into(), json!(limits.velocity_max_mps));
        }
        Request::Height(z) => {
            o.insert("z".into(), z.into());
        }
        Request::Watch { hz } => {
            o.insert("hz".into(), hz.into());
        }
        Request::Status => {
            o.insert("status".into(), status_json(status));
        }
        Request::Kill if kill_queue_full => {
            o.insert(
                "note".into(),
                "the command queue was full; the kill is latched and acts on the next tick".into(),
            );
        }
        Request::Kill | Request::Resume => {}
    }
    line(Value::Object(o))
}

/// One line of the `watch` stream; `dropped` counts lines skipped for a slow reader.
pub fn stream_line(seq: u64, dropped: u64, s: &Status) -> String {
    line(json!({
        "stream": "status",
        "seq": seq,
        "dropped": dropped,
        "status": status_json(s),
    }))
}

/// What [`LineFramer`] cut from the byte stream. Each frame costs the client one request of
/// its rate budget, so an endless oversized line is paced like any other traffic.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Frame {
    /// One line, without its newline (and without a trailing `\r`).
    Line(Vec<u8>),
    /// The start of a line longer than the limit (answered once; the rest is skipped).
    TooLong,
    /// More of the over-long line, thrown away.
    Skipped,
}

/// Cuts a byte stream into lines of at most `max` bytes, holding at most `max + 1` bytes.
#[derive(Debug)]
pub struct LineFramer {
    buf: Vec<u8>,
    max: usize,
    /// Inside an over-long line: skip to its newline.
    discarding: bool,
}

impl LineFramer {
    pub fn new(max: usize) -> Self {
        Self {
            buf: Vec::with_capacity(max + 1),
            max: max.max(1),
            discarding: false,
        }
    }

    /// How many bytes may be read next (the buffer is bounded; take frames first).
    pub fn room(&self) -> usize {
        (self.max + 1).saturating_sub(self.buf.len())
    }

    /// Append what was read (at most [`Self::room`] bytes are kept; the caller reads no more).
    pub fn push(&mut self, bytes: &[u8]) {
        let n = bytes.len().min(self.room());
        self.buf.extend_from_slice(&bytes[..n]);
    }

    /// The next frame, or `None` when more bytes are needed.
    pub fn next_frame(&mut self) -> Option<Frame> {
        let newline = self.buf.iter().position(|&b| b == b'\n');
        if self.discarding {
            return match newline {
                Some(i) => {
                    self.buf.drain(..=i);
                    self.discarding = false;
                    Some(Frame::Skipped)
                }
                None if !self.buf.is_empty() => {
                    self.buf.clear();
                    Some(Frame::Skipped)
                }
                None => None,
            };
        }
        match newline {
            Some(i) if i > self.max => {
                self.buf.drain(..=i);
                Some(Frame::TooLong)
            }
            Some(i) => {
                let mut l: Vec<u8> = self.buf.drain(..=i).collect();
                l.pop();
                if l.last() == Some(&b'\r') {
                    l.pop();
                }
                Some(Frame::Line(l))
            }
            None if self.buf.len() > self.max => {
                self.buf.clear();
                self.discarding = true;
                Some(Frame::TooLong)
            }
            None => None,
        }
    }
}

/// The answer to a [`Frame::TooLong`].
pub fn too_long(max: usize) -> ProtoError {
    ProtoError::new(
        ErrorCode::TooLong,
        format!("request line longer than {max} bytes ([operator] max_line_bytes); skipped to its newline"),
    )
    .allowed(format!("at most {max} bytes per line").into())
}

/// A line is only whitespace (skipped without an answer: not a request).
pub fn is_blank(l: &[u8]) -> bool {
    l.iter().all(u8::is_ascii_whitespace)
}

/// A client's request budget: `rate` per second, `burst` at once.
#[derive(Debug, Clone, Copy)]
pub struct TokenBucket {
    rate: f64,
    burst: f64,
    tokens: f64,
    at: f64,
}

impl TokenBucket {
    /// Full at time `now` (s, any monotonic origin).
    pub fn new(rate: f64, burst: f64, now: f64) -> Self {
        Self {
            rate: rate.max(1e-3),
            burst: burst.max(1.0),
            tokens: burst.max(1.0),
            at: now,
        }
    }

    fn refill(&mut self, now: f64) {
        if now > self.at {
            self.tokens = (self.tokens + (now - self.at) * self.rate).min(self.burst);
            self.at = now;
        }
    }

    /// Take one request's worth if there is one.
    pub fn take(&mut self, now: f64) -> bool {
        self.refill(now);
        if self.tokens >= 1.0 {
            self.tokens -= 1.0;
            true
        } else {
            false
        }
    }

    /// Seconds until [`Self::take`] succeeds.
    pub fn wait_s(&mut self, now: f64) -> f64 {
        self.refill(now);
        ((1.0 - self.tokens) / self.rate).max(0.0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    const L: Limits = Limits {
        velocity_max_mps: [15.0, 15.0, 5.0],
        height_range_m: [0.5, 15.0],
        gates: 6,
        max_watch_hz: 50.0,
    };

    fn ok(s: &str) -> Parsed {
        parse_request(s.as_bytes(), &L).unwrap_or_else(|e| panic!("{s}: {e:?}"))
    }

    fn err(s: &[u8]) -> ProtoError {
        parse_request(s, &L).expect_err(&String::from_utf8_lossy(s))
    }

    fn status() -> Status {
        Status {
            t: 1.5,
            task: TaskKind::Track,
            phase: "task",
            authority: "policy",
            reason: None,
            armed: true,
            autopilot_mode: "OFFBOARD",
            loop_rate_hz: 50.0,
            last_latency_us: 120.0,
            position: [1.0, 2.0, 3.0],
            z_d: 2.0,
            v_d: [1.0, 0.0, 0.0],
            next_gate: 0,
            done: false,
        }
    }

    #[test]
    fn every_command_parses_and_maps_to_the_loop() {
        let cases: [(&str, Request, Option<Command>); 12] = [
            (
                r#"{"cmd":"task","task":"track"}"#,
                Request::Task(TaskKind::Track),
                Some(Command::Task(TaskKind::Track)),
            ),
            (
                r#"{"cmd":"task","task":"tracking"}"#,
                Request::Task(TaskKind::Track),
                Some(Command::Task(TaskKind::Track)),
            ),
            (
                r#"{"cmd":"task","task":"racing"}"#,
                Request::Task(TaskKind::Racing),
                Some(Command::Task(TaskKind::Racing)),
            ),
            (
                r#"{"cmd":"task","task":"hover"}"#,
                Request::Hover,
                Some(Command::Hover),
            ),
            (
                r#"{"cmd":"task","task":"land"}"#,
                Request::Land,
                Some(Command::Land),
            ),
            (r#"{"cmd":"hover"}"#, Request::Hover, Some(Command::Hover)),
            (r#"{"cmd":"kill"}"#, Request::Kill, Some(Command::Kill)),
            (
                r#"{"cmd":"resume"}"#,
                Request::Resume,
                Some(Command::Resume),
            ),
            (
                r#"{"cmd":"race","gate":3}"#,
                Request::Race { gate: 3 },
                Some(Command::RaceFrom(2)),
            ),
            (
                r#"{"cmd":"race"}"#,
                Request::Race { gate: 1 },
                Some(Command::RaceFrom(0)),
            ),
            (
                r#"{"cmd":"height","z":2}"#,
                Request::Height(2.0),
                Some(Command::Height(2.0)),
            ),
            (r#"{"cmd":"status"}"#, Request::Status, None),
        ];
        for (line, want, cmd) in cases {
            let p = ok(line);
            assert_eq!(p.request, want, "{line}");
            assert_eq!(p.request.command(), cmd, "{line}");
        }
        assert_eq!(
            ok(r#"{"cmd":"watch","hz":10}"#).request,
            Request::Watch { hz: 10.0 }
        );
        assert_eq!(ok(r#"{"cmd":"watch"}"#).request, Request::Watch { hz: 5.0 });
        assert_eq!(
            ok(r#"{"cmd":"watch","hz":0}"#).request,
            Request::Watch { hz: 0.0 }
        );
        let p = ok(" {\"cmd\":\"land\",\"id\":7,\"reason\":\"battery low\"}\r");
        assert_eq!(p.id, Some(json!(7)));
        assert_eq!(p.reason.as_deref(), Some("battery low"));
        assert_eq!(ok(r#"{"cmd":"land","id":"a-1"}"#).id, Some(json!("a-1")));
        // The answer names the request's own `cmd`.
        for (line, cmd) in [
            (r#"{"cmd":"hover"}"#, "hover"),
            (r#"{"cmd":"task","task":"hover"}"#, "task"),
        ] {
            let a: Value = serde_json::from_str(&ok_line(&ok(line), &L, &status(), false)).unwrap();
            assert_eq!(a["cmd"], cmd, "{line}");
        }
    }

    #[test]
    fn velocity_is_clamped_to_the_trained_range_and_says_so() {
        let p = ok(r#"{"cmd":"vel","v":[3,0,-1.5]}"#);
        assert_eq!(
            p.request,
            Request::Velocity {
                v: [3.0, 0.0, -1.5],
                requested: [3.0, 0.0, -1.5],
                clamped: false
            }
        );
        let p = ok(r#"{"cmd":"vel","v":[20,-40.5,6]}"#);
        assert_eq!(
            p.request,
            Request::Velocity {
                v: [15.0, -15.0, 5.0],
                requested: [20.0, -40.5, 6.0],
                clamped: true
            }
        );
        assert_eq!(
            p.request.command(),
            Some(Command::Velocity([15.0, -15.0, 5.0]))
        );
        let r: Value = serde_json::from_str(&ok_line(&p, &L, &status(), false)).unwrap();
        assert_eq!(r["ok"], true);
        assert_eq!(r["clamped"], true);
        assert_eq!(r["v"], json!([15.0, -15.0, 5.0]));
        assert_eq!(r["requested"], json!([20.0, -40.5, 6.0]));
        assert_eq!(r["limit_mps"], json!([15.0, 15.0, 5.0]));
    }

    fn check(e: &ProtoError, code: ErrorCode, field: Option<&str>) {
        assert_eq!(e.code, code, "{e:?}");
        assert_eq!(e.field.as_deref(), field, "{e:?}");
        let v: Value = serde_json::from_str(&e.to_line()).expect("error lines are JSON");
        assert_eq!(v["ok"], false);
        assert_eq!(v["error"]["code"], code.as_str());
        assert!(!e.message.is_empty());
    }

    #[test]
    fn malformed_lines_are_named() {
        for bad in [
            &b"not json"[..],
            b"{\"cmd\":",
            b"\xff\xfe{}",
            b"",
            b"{\"cmd\":\"status\"} trailing",
            b"[1e400]",
        ] {
            check(&err(bad), ErrorCode::Malformed, None);
        }
        for not_object in [&b"[]"[..], b"42", b"\"status\"", b"null"] {
            let e = err(not_object);
            check(&e, ErrorCode::Malformed, None);
            assert!(e.message.contains("JSON object"), "{e:?}");
        }
    }

    #[test]
    fn unknown_commands_and_fields_list_what_is_allowed() {
        let e = err(br#"{"cmd":"fly_away","id":3}"#);
        check(&e, ErrorCode::UnknownCommand, Some("cmd"));
        assert_eq!(e.id, Some(json!(3)), "the id is echoed in errors");
        assert_eq!(e.allowed, Some(list(&COMMANDS)));
        check(&err(br#"{"id":1}"#), ErrorCode::MissingField, Some("cmd"));
        let e = err(br#"{"cmd":"vel","v":[1,2,3],"w":1}"#);
        check(&e, ErrorCode::UnknownField, Some("w"));
        assert_eq!(e.allowed, Some(list(&["cmd", "id", "reason", "v"])));
        check(
            &err(br#"{"cmd":"kill","task":"track"}"#),
            ErrorCode::UnknownField,
            Some("task"),
        );
        let e = err(br#"{"cmd":"task","task":"flip"}"#);
        check(&e, ErrorCode::OutOfRange, Some("task"));
        assert_eq!(e.allowed, Some(list(&TASK_VALUES)));
        check(
            &err(br#"{"cmd":"task"}"#),
            ErrorCode::MissingField,
            Some("task"),
        );
        check(
            &err(br#"{"cmd":"vel"}"#),
            ErrorCode::MissingField,
            Some("v"),
        );
        check(
            &err(br#"{"cmd":"height"}"#),
            ErrorCode::MissingField,
            Some("z"),
        );
    }

    #[test]
    fn wrong_types_name_the_field() {
        for (line, field) in [
            (&br#"{"cmd":5}"#[..], "cmd"),
            (br#"{"cmd":"task","task":1}"#, "task"),
            (br#"{"cmd":"vel","v":"fast"}"#, "v"),
            (br#"{"cmd":"vel","v":[1,2]}"#, "v"),
            (br#"{"cmd":"vel","v":[1,2,3,4]}"#, "v"),
            (br#"{"cmd":"vel","v":[1,"2",3]}"#, "v"),
            (br#"{"cmd":"vel","v":[1,null,3]}"#, "v"),
            (br#"{"cmd":"height","z":"2"}"#, "z"),
            (br#"{"cmd":"race","gate":2.5}"#, "gate"),
            (br#"{"cmd":"race","gate":"2"}"#, "gate"),
            (br#"{"cmd":"watch","hz":[1]}"#, "hz"),
            (br#"{"cmd":"status","id":{"a":1}}"#, "id"),
            (br#"{"cmd":"status","id":1.5}"#, "id"),
            (br#"{"cmd":"status","reason":3}"#, "reason"),
        ] {
            check(&err(line), ErrorCode::WrongType, Some(field));
        }
    }

    #[test]
    fn out_of_range_values_say_the_range() {
        for (line, field, says) in [
            (&br#"{"cmd":"height","z":40}"#[..], "z", "0.5 ..= 15"),
            (br#"{"cmd":"height","z":-1}"#, "z", "0.5 ..= 15"),
            (br#"{"cmd":"race","gate":0}"#, "gate", "1 ..= 6"),
            (br#"{"cmd":"race","gate":7}"#, "gate", "1 ..= 6"),
            (br#"{"cmd":"race","gate":-2}"#, "gate", "1 ..= 6"),
            (br#"{"cmd":"watch","hz":51}"#, "hz", "0.1 ..= 50"),
            (br#"{"cmd":"watch","hz":-1}"#, "hz", "0.1 ..= 50"),
            (br#"{"cmd":"watch","hz":1e-300}"#, "hz", "0.1 ..= 50"),
            (
                br#"{"cmd":"watch","hz":0.05}"#,
                "hz",
                "0 (stops the stream)",
            ),
        ] {
            let e = err(line);
            check(&e, ErrorCode::OutOfRange, Some(field));
            let allowed = e.allowed.as_ref().and_then(|a| a.as_str()).unwrap_or("");
            assert!(allowed.contains(says), "{e:?}");
        }
        let long = format!(
            r#"{{"cmd":"land","reason":"{}"}}"#,
            "x".repeat(NOTE_BYTES + 1)
        );
        check(&err(long.as_bytes()), ErrorCode::OutOfRange, Some("reason"));
        let long_id = format!(r#"{{"cmd":"land","id":"{}"}}"#, "x".repeat(ID_BYTES + 1));
        check(&err(long_id.as_bytes()), ErrorCode::WrongType, Some("id"));
    }

    #[test]
    fn echoed_names_are_cut() {
        let key = "k".repeat(1000);
        let e = err(format!(r#"{{"cmd":"kill","{key}":1}}"#).as_bytes());
        assert!(e.field.as_ref().unwrap().len() <= 64);
        assert!(e.message.len() < 200);
    }

    #[test]
    fn framer_cuts_lines_and_bounds_long_ones() {
        let mut f = LineFramer::new(8);
        f.push(b"{\"a\"}\r\nxy");
        assert_eq!(f.next_frame(), Some(Frame::Line(b"{\"a\"}".to_vec())));
        assert_eq!(f.next_frame(), None);
        f.push(b"z\n");
        assert_eq!(f.next_frame(), Some(Frame::Line(b"xyz".to_vec())));
        // Exactly max bytes is fine; max + 1 is too long.
        f.push(b"12345678\n");
        assert_eq!(f.next_frame(), Some(Frame::Line(b"12345678".to_vec())));
        f.push(b"123456789");
        assert_eq!(f.next_frame(), Some(Frame::TooLong));
        assert_eq!(f.room(), 9);
        f.push(b"still going");
        assert_eq!(f.next_frame(), Some(Frame::Skipped));
        f.push(b"end\nok\n");
        assert_eq!(f.next_frame(), Some(Frame::Skipped));
        assert_eq!(f.next_frame(), Some(Frame::Line(b"ok".to_vec())));
        assert_eq!(f.next_frame(), None);
        // The buffer never holds more than max + 1 bytes.
        f.push(&[b'a'; 100]);
        assert_eq!(f.room(), 0);
        assert_eq!(f.next_frame(), Some(Frame::TooLong));
        assert!(is_blank(b"  \t") && !is_blank(b" x"));
        let e = too_long(8);
        check(&e, ErrorCode::TooLong, None);
    }

    #[test]
    fn the_bucket_paces_a_flood() {
        let mut b = TokenBucket::new(10.0, 3.0, 0.0);
        assert!(b.take(0.0) && b.take(0.0) && b.take(0.0));
        assert!(!b.take(0.0));
        assert!((b.wait_s(0.0) - 0.1).abs() < 1e-9);
        assert!(b.take(0.1));
        assert!(!b.take(0.1));
        // A long pause refills only up to the burst.
        let n = (0..10).filter(|_| b.take(100.0)).count();
        assert_eq!(n, 3);
    }

    #[test]
    fn status_and_stream_lines_carry_the_state() {
        let s = status();
        let r: Value =
            serde_json::from_str(&ok_line(&ok(r#"{"cmd":"status","id":1}"#), &L, &s, false))
                .unwrap();
        assert_eq!(r["id"], 1);
        let st = &r["status"];
        assert_eq!(st["task"], "track");
        assert_eq!(st["mode"], "OFFBOARD");
        assert_eq!(st["armed"], true);
        assert_eq!(st["reason"], Value::Null);
        assert_eq!(st["loop_rate_hz"], 50.0);
        assert_eq!(st["position"], json!([1.0, 2.0, 3.0]));
        let w: Value = serde_json::from_str(&stream_line(4, 1, &s)).unwrap();
        assert_eq!(w["stream"], "status");
        assert_eq!(
            (w["seq"].as_u64(), w["dropped"].as_u64()),
            (Some(4), Some(1))
        );
        assert_eq!(w["status"]["v_d"], json!([1.0, 0.0, 0.0]));
    }

    /// Requests shaped like real ones, with any value in any field.
    fn json_value() -> impl Strategy<Value = Value> {
        let leaf = prop_oneof![
            Just(Value::Null),
            any::<bool>().prop_map(Value::from),
            any::<i64>().prop_map(Value::from),
            any::<f64>()
                .prop_filter("finite", |x| x.is_finite())
                .prop_map(Value::from),
            "[a-z_]{0,12}".prop_map(Value::from),
        ];
        leaf.prop_recursive(3, 16, 4, |inner| {
            prop_oneof![
                prop::collection::vec(inner.clone(), 0..5).prop_map(Value::Array),
                prop::collection::btree_map("[a-z]{1,6}", inner, 0..4)
                    .prop_map(|m| Value::Object(m.into_iter().collect())),
            ]
        })
    }

    fn field_name() -> impl Strategy<Value = String> {
        prop_oneof![
            Just("cmd".to_string()),
            Just("id".to_string()),
            Just("reason".to_string()),
            Just("task".to_string()),
            Just("v".to_string()),
            Just("z".to_string()),
            Just("gate".to_string()),
            Just("hz".to_string()),
            "[a-z]{1,5}",
        ]
    }

    proptest! {
        #[test]
        fn arbitrary_bytes_never_panic(bytes in prop::collection::vec(any::<u8>(), 0..512)) {
            let _ = parse_request(&bytes, &L);
            let mut f = LineFramer::new(64);
            let mut rest = &bytes[..];
            while !rest.is_empty() {
                let n = f.room().min(rest.len()).max(1).min(rest.len());
                f.push(&rest[..n]);
                rest = &rest[n..];
                while let Some(fr) = f.next_frame() {
                    if let Frame::Line(l) = fr {
                        prop_assert!(l.len() <= 64);
                        let _ = parse_request(&l, &L);
                    }
                }
                prop_assert!(f.room() > 0);
            }
        }

        #[test]
        fn request_shaped_objects_parse_or_fail_cleanly(
            cmd in prop_oneof![prop::sample::select(COMMANDS.to_vec()).prop_map(String::from), "[a-z]{0,6}"],
            fields in prop::collection::vec((field_name(), json_value()), 0..4),
        ) {
            let mut o = Map::new();
            o.insert("cmd".into(), Value::from(cmd));
            for (k, v) in fields {
                o.insert(k, v);
            }
            let line = Value::Object(o).to_string();
            match parse_request(line.as_bytes(), &L) {
                Ok(p) => {
                    // Whatever passes is in range.
                    match p.request {
                        Request::Velocity { v, .. } => {
                            for (x, m) in v.iter().zip(L.velocity_max_mps) {
                                prop_assert!(x.abs() <= m);
                            }
                        }
                        Request::Height(z) => prop_assert!((0.5..=15.0).contains(&z)),
                        Request::Race { gate } => prop_assert!((1..=6).contains(&gate)),
                        Request::Watch { hz } => prop_assert!((0.0..=50.0).contains(&hz)),
                        _ => {}
                    }
                    let r: Value = serde_json::from_str(&ok_line(&p, &L, &status(), false)).unwrap();
                    prop_assert_eq!(&r["ok"], &Value::Bool(true));
                }
                Err(e) => {
                    let r: Value = serde_json::from_str(&e.to_line()).unwrap();
                    prop_assert_eq!(&r["ok"], &Value::Bool(false));
                    prop_assert!(r["error"]["code"].is_string());
                }
            }
        }
    }
}
