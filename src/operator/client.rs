//! `quadpilot ctl`: one request to a running daemon's operator socket, its answer printed for a
//! person (`--format text`) or a script (`--format json`, the daemon's line as it came), and a
//! non-zero exit when the daemon refused. Values are checked by the daemon, not here, so the
//! allowed values in an error are always the daemon's own.

use anyhow::Context;
use serde_json::{json, Map, Value};
use std::io::{BufRead, BufReader, Read, Write};
use std::os::unix::net::UnixStream;
use std::path::PathBuf;
use std::time::Duration;

/// Output format.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Format {
    Text,
    Json,
}

/// Command-line arguments of `quadpilot ctl`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// The daemon's socket (default: `[operator] socket` of the program file).
    #[arg(long, value_name = "PATH", env = "QUADPILOT_SOCKET")]
    pub socket: Option<PathBuf>,
    /// Program file to read `[operator] socket` from.
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// `json`: print the daemon's answer (and stream) lines as they come.
    #[arg(long, value_enum, default_value = "text")]
    pub format: Format,
    /// Why (at most 64 bytes), written to the flight log with the command.
    #[arg(long)]
    pub reason: Option<String>,
    /// Give up waiting for the daemon after this long, s.
    #[arg(long, default_value_t = 5.0)]
    pub timeout_s: f64,
    #[command(subcommand)]
    pub action: Action,
}

/// What to ask the daemon.
#[derive(Debug, Clone, clap::Subcommand)]
pub enum Action {
    /// Switch the task: racing, stabilize, track (or hover, land).
    Task { task: String },
    /// Race from gate N (1 = the track's first gate).
    Race {
        #[arg(default_value_t = 1)]
        gate: i64,
    },
    /// Track's reference velocity, world ENU, m/s (clamped to the policy's trained range).
    #[command(allow_negative_numbers = true)]
    Vel { vx: f64, vy: f64, vz: f64 },
    /// Stabilize's target height z_d, world ENU z, m.
    #[command(allow_negative_numbers = true)]
    Height { z: f64 },
    /// Hold position with the classical controller (`resume` gives control back).
    Hover,
    /// Land with the classical controller and disarm.
    Land,
    /// Stop the motors now (force disarm, even in the air).
    Kill,
    /// Give control back to the policy after hover or a cleared failsafe.
    Resume,
    /// The daemon's state: task, phase, authority, autopilot mode, armed, failsafe, loop rate.
    Status,
    /// Stream the status until interrupted (or `--count` lines).
    Watch {
        /// Lines per second.
        #[arg(long, default_value_t = 5.0)]
        hz: f64,
        /// Stop after this many lines.
        #[arg(long)]
        count: Option<u64>,
    },
}

impl Action {
    /// The request object for the daemon.
    pub fn request(&self) -> Map<String, Value> {
        let v = match self {
            Action::Task { task } => json!({"cmd": "task", "task": task}),
            Action::Race { gate } => json!({"cmd": "race", "gate": gate}),
            Action::Vel { vx, vy, vz } => json!({"cmd": "vel", "v": [vx, vy, vz]}),
            Action::Height { z } => json!({"cmd": "height", "z": z}),
            Action::Hover => json!({"cmd": "hover"}),
            Action::Land => json!({"cmd": "land"}),
            Action::Kill => json!({"cmd": "kill"}),
            Action::Resume => json!({"cmd": "resume"}),
            Action::Status => json!({"cmd": "status"}),
            Action::Watch { hz, .. } => json!({"cmd": "watch", "hz": hz}),
        };
        match v {
            Value::Object(o) => o,
            _ => Map::new(),
        }
    }
}

/// A connection to the daemon, line in, line out.
pub struct Connection {
    stream: BufReader<UnixStream>,
}

impl Connection {
    pub fn open(path: &std::path::Path, timeout: Duration) -> crate::Result<Self> {
        let s = UnixStream::connect(path).with_context(|| {
            format!(
                "connecting to the daemon's operator socket {} (is `quadpilot fly` running? --socket or [operator] socket name another)",
                path.display()
            )
        })?;
        s.set_read_timeout(Some(timeout))?;
        s.set_write_timeout(Some(timeout))?;
        Ok(Self {
            stream: BufReader::new(s),
        })
    }

    pub fn send(&mut self, request: &Value) -> crate::Result<()> {
        let mut l = request.to_string();
        l.push('\n');
        self.stream
            .get_mut()
            .write_all(l.as_bytes())
            .context("sending the request")?;
        Ok(())
    }

    /// The next line from the daemon (without its newline); `None` when it closed.
    pub fn read_line(&mut self) -> crate::Result<Option<String>> {
        let mut l = String::new();
        // Answers are small; a status line is a few hundred bytes.
        let n = (&mut self.stream)
            .take(1 << 20)
            .read_line(&mut l)
            .context("waiting for the daemon's answer")?;
        if n == 0 {
            return Ok(None);
        }
        Ok(Some(l.trim_end().to_string()))
    }

    /// The next answer (stream lines before it are skipped).
    pub fn answer(&mut self) -> crate::Result<Value> {
        loop {
            let l = self.read_line()?.ok_or_else(|| {
                anyhow::anyhow!("the daemon closed the connection without an answer")
            })?;
            let v: Value = serde_json::from_str(&l)
                .with_context(|| format!("the daemon's answer is not JSON: {l}"))?;
            if v.get("stream").is_none() {
                return Ok(v);
            }
        }
    }
}

/// `quadpilot ctl`: one request to the daemon listening on `socket` (`--socket`, else the
/// program file's `[operator] socket`: [`crate::program::ctl`]).
pub fn run(args: Args, socket: &std::path::Path) -> crate::Result<()> {
    let path = socket;
    let timeout = Duration::from_secs_f64(args.timeout_s.clamp(0.01, 3600.0));
    let mut c = Connection::open(&path, timeout)?;
    let mut req = args.action.request();
    if let Some(r) = &args.reason {
        req.insert("reason".into(), r.clone().into());
    }
    // A refused client is answered and closed at once: its send may fail, the answer is there.
    let sent = c.send(&Value::Object(req));
    let answer = match c.answer() {
        Ok(a) => a,
        Err(e) => return Err(sent.err().unwrap_or(e)),
    };
    match args.format {
        Format::Json => println!("{answer}"),
        Format::Text => {
            if answer["ok"] == true {
                println!("{}", describe(&answer));
            }
        }
    }
    if answer["ok"] != true {
        anyhow::bail!("{}", error_text(&answer));
    }
    if let Action::Watch { count, .. } = args.action {
        // Streams may pause for longer than a request's timeout.
        c.stream.get_ref().set_read_timeout(None)?;
        let mut n = 0u64;
        while count.is_none_or(|k| n < k) {
            let Some(l) = c.read_line()? else {
                break;
            };
            let v: Value = serde_json::from_str(&l)
                .with_context(|| format!("the daemon sent a line that is not JSON: {l}"))?;
            if v.get("stream").is_none() {
                continue;
            }
            n += 1;
            match args.format {
                Format::Json => println!("{l}"),
                Format::Text => println!("{}", status_text(&v["status"])),
            }
            if v["status"]["done"] == true {
                break;
            }
        }
    }
    Ok(())
}

/// An error answer as one sentence: code, field, message, allowed values.
pub fn error_text(a: &Value) -> String {
    let e = &a["error"];
    let mut s = format!(
        "the daemon refused: {}",
        e["message"].as_str().unwrap_or("(no message)")
    );
    if let Some(f) = e["field"].as_str() {
        s.push_str(&format!(" [field `{f}`]"));
    }
    if !e["allowed"].is_null() {
        let allowed = match &e["allowed"] {
            Value::String(x) => x.clone(),
            Value::Array(xs) => xs
                .iter()
                .map(|x| {
                    x.as_str()
                        .map(String::from)
                        .unwrap_or_else(|| x.to_string())
                })
                .collect::<Vec<_>>()
                .join(", "),
            other => other.to_string(),
        };
        s.push_str(&format!("; allowed: {allowed}"));
    }
    s.push_str(&format!(" ({})", e["code"].as_str().unwrap_or("error")));
    s
}

fn f(v: &Value) -> f64 {
    v.as_f64().unwrap_or(f64::NAN)
}

fn vec3(v: &Value) -> String {
    format!("({:.2}, {:.2}, {:.2})", f(&v[0]), f(&v[1]), f(&v[2]))
}

/// A successful answer for a person.
fn describe(a: &Value) -> String {
    match a["cmd"].as_str().unwrap_or("") {
        "status" => status_text(&a["status"]),
        "task" => format!("task {}: queued", a["task"].as_str().unwrap_or("?")),
        "race" => format!("racing from gate {}: queued", a["gate"]),
        "vel" => {
            let mut s = format!("v_d {} m/s: queued", vec3(&a["v"]));
            if a["clamped"] == true {
                s.push_str(&format!(
                    " (clamped from {}: the policy was trained up to {} m/s per axis)",
                    vec3(&a["requested"]),
                    vec3(&a["limit_mps"])
                ));
            }
            s
        }
        "height" => format!("z_d {:.2} m: queued", f(&a["z"])),
        "watch" => format!("watching at {} Hz", a["hz"]),
        "kill" => match a["note"].as_str() {
            Some(n) => format!("kill: {n}"),
            None => "kill: queued".into(),
        },
        other => format!("{other}: queued"),
    }
}

/// One status as one line.
pub fn status_text(s: &Value) -> String {
    let reason = s["reason"].as_str().unwrap_or("-");
    let mut line = format!(
        "t {:.2} s | task {} | phase {} | authority {} | {} {} | failsafe {} | loop {:.1} Hz | latency {:.0} us | p {}",
        f(&s["t"]),
        s["task"].as_str().unwrap_or("?"),
        s["phase"].as_str().unwrap_or("?"),
        s["authority"].as_str().unwrap_or("?"),
        s["mode"].as_str().unwrap_or("?"),
        if s["armed"] == true { "armed" } else { "disarmed" },
        reason,
        f(&s["loop_rate_hz"]),
        f(&s["last_latency_us"]),
        vec3(&s["position"]),
    );
    match s["task"].as_str() {
        Some("stabilize") => line.push_str(&format!(" | z_d {:.2}", f(&s["z_d"]))),
        Some("track") => line.push_str(&format!(" | v_d {}", vec3(&s["v_d"]))),
        Some("racing") => line.push_str(&format!(" | next gate {}", s["next_gate"])),
        _ => {}
    }
    line
}
