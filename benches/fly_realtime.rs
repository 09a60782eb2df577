//! Real-time figures of `quadpilot fly` (issue 7): latency from a state datagram's arrival to
//! its setpoint's send (median, p99), control-loop period jitter at 100 and 500 Hz, CPU share
//! and resident memory. Run with `cargo bench --bench fly_realtime`.
//!
//! The daemon runs as its own process (the release binary), flying the multi-task ONNX policy
//! through tract (a random network exported at the rate under test: timing does not depend on
//! the weights). Its autopilot is this program: a fake PX4 over UDP on loopback that answers
//! the handshake (ACKs, HEARTBEAT with the requested mode and arming) and streams ODOMETRY +
//! HIGHRES_IMU at the control rate from a thread with absolute deadlines. There is no physics:
//! the reported state is held at the takeoff point, so the policy flies its task for the whole
//! measuring window, then the daemon lands (the classical controller's stall detector sees the
//! touchdown) and disarms.
//!
//! Figures: the daemon's own latency (stamped when the state's datagram is read, and when the
//! setpoint's datagram is written), the round trip seen from here (ODOMETRY sent to
//! SET_ATTITUDE_TARGET received), the jitter of the tick start times in the flight log,
//! CPU from /proc/PID/stat over the window, VmRSS / VmHWM from /proc/PID/status.

use mavlink::dialects::common::*;
use quadpilot::link::codec::{decode_datagram, Encoder};
use quadpilot::link::mavlink::modes::{FlightMode, Px4Mode};
use quadpilot::link::mavlink::{command, modes, state};
use quadpilot::physics::{QuadState, QuadrotorFile};
use quadpilot::policy::network::ActorNetwork;
use quadpilot::policy::{export, PolicyMetadata, Provenance};
use std::net::UdpSocket;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

const BIN: &str = env!("CARGO_BIN_EXE_quadpilot");
/// Seconds of the task measured (after the handshake and takeoff).
const WINDOW_S: f64 = 10.0;

struct Daemon(Child);

impl Drop for Daemon {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn set(doc: &mut toml::Table, key: &str, v: toml::Value) {
    let mut parts: Vec<&str> = key.split('.').collect();
    let last = parts.pop().unwrap();
    let mut t = doc;
    for p in parts {
        t = t.get_mut(p).and_then(|x| x.as_table_mut()).unwrap();
    }
    assert!(t.contains_key(last), "{key}");
    t.insert(last.into(), v);
}

fn edit(path: &Path, edits: &[(&str, toml::Value)]) {
    let mut doc: toml::Table = toml::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
    for (k, v) in edits {
        set(&mut doc, k, v.clone());
    }
    std::fs::write(path, toml::to_string(&doc).unwrap()).unwrap();
}

/// A config directory for `rate_hz` and `trigger`, with a policy exported at that rate.
fn setup(rate_hz: f64, trigger: &str, prio: i64, port: u16) -> PathBuf {
    use toml::Value::{Float, String as S};
    let dir = std::env::temp_dir().join(format!(
        "quadpilot-fly-bench-{}-{rate_hz}-{trigger}-{prio}",
        std::process::id()
    ));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(dir.join("tracks")).unwrap();
    let src = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("config");
    for f in [
        "quadpilot.toml",
        "quadrotor.toml",
        "tasks.toml",
        "classical.toml",
    ] {
        std::fs::copy(src.join(f), dir.join(f)).unwrap();
    }
    for e in std::fs::read_dir(src.join("tracks")).unwrap() {
        let e = e.unwrap();
        std::fs::copy(e.path(), dir.join("tracks").join(e.file_name())).unwrap();
    }
    edit(
        &dir.join("quadrotor.toml"),
        &[("action.control_rate_hz", Float(rate_hz))],
    );
    let q = QuadrotorFile::load(&dir.join("quadrotor.toml")).unwrap();
    let net = ActorNetwork::random("mtrl", 1).unwrap();
    let meta = PolicyMetadata::new(
        &net,
        &q,
        Provenance::now("mtrl", 0, 1, "fly_realtime bench"),
    );
    let policy = dir.join("bench.onnx");
    export::write(&policy, &net, &meta).unwrap();
    edit(
        &dir.join("quadpilot.toml"),
        &[
            ("link.connection", S(format!("udpin:127.0.0.1:{port}"))),
            ("fly.policy", S(policy.display().to_string())),
            ("fly.controller", S("policy".into())),
            ("fly.trigger", S(trigger.into())),
            ("fly.realtime_priority", toml::Value::Integer(prio)),
            ("fly.task", S("stabilize".into())),
            // Each run its own operator socket (a developer's daemon may own the default).
            (
                "operator.socket",
                S(dir.join("ctl.sock").display().to_string()),
            ),
            ("fly.stabilize_entry_s", Float(0.0)),
            ("fly.takeoff_settle_s", Float(0.2)),
            ("fly.stream_before_mode_s", Float(0.2)),
            ("fly.task_duration_s", Float(WINDOW_S + 2.0)),
            // The random policy's actions are wild; the fake state does not move, but keep the
            // gate from reading anything into it.
            ("safety.tilt_max_deg", Float(180.0)),
            ("safety.agile_tilt_max_deg", Float(180.0)),
        ],
    );
    dir
}

/// The fake autopilot's state of mind.
#[derive(Default)]
struct Fake {
    armed: bool,
    offboard: bool,
    /// Send time of each ODOMETRY by sequence, and receive times of setpoints.
    sent: Vec<Instant>,
    round_trip_us: Vec<f64>,
    in_task: bool,
    /// A setpoint with takeoff thrust arrived: report the vehicle at the takeoff height.
    up: bool,
}

fn cpu_ticks(pid: u32) -> Option<u64> {
    let s = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    let rest = &s[s.rfind(')')? + 2..];
    let f: Vec<&str> = rest.split(' ').collect();
    // fields 14 and 15 of stat (utime, stime), counted from after the command name
    Some(f.get(11)?.parse::<u64>().ok()? + f.get(12)?.parse::<u64>().ok()?)
}

/// CPU ticks per thread name.
fn thread_ticks(pid: u32) -> Vec<(String, u64)> {
    let Ok(dir) = std::fs::read_dir(format!("/proc/{pid}/task")) else {
        return Vec::new();
    };
    let mut v = Vec::new();
    for e in dir.flatten() {
        let tid: u32 = e.file_name().to_string_lossy().parse().unwrap_or(0);
        let name =
            std::fs::read_to_string(format!("/proc/{pid}/task/{tid}/comm")).unwrap_or_default();
        let Ok(s) = std::fs::read_to_string(format!("/proc/{pid}/task/{tid}/stat")) else {
            continue;
        };
        let Some(i) = s.rfind(')') else { continue };
        let f: Vec<&str> = s[i + 2..].split(' ').collect();
        let t = f.get(11).and_then(|x| x.parse::<u64>().ok()).unwrap_or(0)
            + f.get(12).and_then(|x| x.parse::<u64>().ok()).unwrap_or(0);
        v.push((name.trim().to_string(), t));
    }
    v.sort();
    v
}

fn status_kib(pid: u32, key: &str) -> Option<f64> {
    let s = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    let l = s.lines().find(|l| l.starts_with(key))?;
    l.split_whitespace().nth(1)?.parse().ok()
}

fn clk_tck() -> f64 {
    Command::new("getconf")
        .arg("CLK_TCK")
        .output()
        .ok()
        .and_then(|o| String::from_utf8(o.stdout).ok())
        .and_then(|s| s.trim().parse().ok())
        .unwrap_or(100.0)
}

fn pct(v: &mut [f64], q: f64) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(|a, b| a.total_cmp(b));
    v[((v.len() - 1) as f64 * q).round() as usize]
}

struct Figures {
    rate: f64,
    trigger: String,
    prio: i64,
    internal: (f64, f64),
    round_trip: (f64, f64),
    jitter_p99_us: f64,
    jitter_max_us: f64,
    cpu_pct: f64,
    rss_mib: f64,
    hwm_mib: f64,
}

fn measure(rate_hz: f64, trigger: &str, prio: i64) -> Figures {
    let port = UdpSocket::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let dir = setup(rate_hz, trigger, prio, port);
    let log = dir.join("flight.csv");
    let out = std::fs::File::create(dir.join("fly.out")).unwrap();
    let child = Command::new(BIN)
        .args(["fly", "--config"])
        .arg(dir.join("quadpilot.toml"))
        .arg("--flight-log")
        .arg(&log)
        .env("QUADPILOT_LOG", "warn")
        .stdin(Stdio::null())
        .stdout(out.try_clone().unwrap())
        .stderr(out)
        .spawn()
        .unwrap();
    let daemon = Daemon(child);
    let pid = daemon.0.id();
    let sock = Arc::new(UdpSocket::bind("127.0.0.1:0").unwrap());
    sock.set_read_timeout(Some(Duration::from_millis(5)))
        .unwrap();
    let target = format!("127.0.0.1:{port}");
    let fake = Arc::new(Mutex::new(Fake::default()));
    let stop = Arc::new(AtomicBool::new(false));
    let seq = Arc::new(AtomicU64::new(0));

    // Receiver: handshake and setpoints.
    let rx = {
        let (sock, fake, stop, target) = (sock.clone(), fake.clone(), stop.clone(), target.clone());
        std::thread::spawn(move || {
            let mut enc = Encoder::new(1, 1);
            let mut buf = [0u8; 2048];
            let mut out = Vec::new();
            while !stop.load(Ordering::Relaxed) {
                let Ok(n) = sock.recv(&mut buf) else { continue };
                let now = Instant::now();
                let mut replies = Vec::new();
                decode_datagram(
                    &buf[..n],
                    |f| {
                        let mut st = fake.lock().unwrap();
                        match &f.msg {
                            MavMessage::COMMAND_LONG(c) => {
                                if c.command == MavCmd::MAV_CMD_DO_SET_MODE {
                                    st.offboard = c.param2 as u8 == 6;
                                }
                                if c.command == MavCmd::MAV_CMD_COMPONENT_ARM_DISARM {
                                    st.armed = c.param1 == 1.0;
                                    st.up = false;
                                }
                                replies.push(command::command_ack(
                                    c.command,
                                    MavResult::MAV_RESULT_ACCEPTED,
                                    f.header.system_id as u8,
                                    f.header.component_id as u8,
                                ));
                            }
                            MavMessage::SET_ATTITUDE_TARGET(sp) => {
                                if st.armed && sp.thrust > 0.1 {
                                    st.up = true;
                                }
                                if st.in_task {
                                    if let Some(t0) = st.sent.last().copied() {
                                        let us = (now - t0).as_secs_f64() * 1e6;
                                        st.round_trip_us.push(us);
                                    }
                                }
                            }
                            _ => {}
                        }
                    },
                    |_| {},
                );
                for m in replies {
                    out.clear();
                    enc.encode_into(&m, &mut out);
                    let _ = sock.send_to(&out, &target);
                }
            }
        })
    };

    // Streamer: ODOMETRY + HIGHRES_IMU at the rate, HEARTBEAT at 1 Hz, absolute deadlines.
    let tx = {
        let (sock, fake, stop, seq) = (sock.clone(), fake.clone(), stop.clone(), seq.clone());
        std::thread::spawn(move || {
            let mut enc = Encoder::new(1, 1);
            let mut buf = Vec::new();
            let period = Duration::from_secs_f64(1.0 / rate_hz);
            let start = Instant::now();
            let mut k: u32 = 0;
            let mut last_hb = start - Duration::from_secs(2);
            while !stop.load(Ordering::Relaxed) {
                let deadline = start + period * k;
                loop {
                    let now = Instant::now();
                    if now >= deadline {
                        break;
                    }
                    if deadline - now > Duration::from_micros(300) {
                        std::thread::sleep(deadline - now - Duration::from_micros(300));
                    } else {
                        std::hint::spin_loop();
                    }
                }
                k += 1;
                let (armed, offboard, up) = {
                    let f = fake.lock().unwrap();
                    (f.armed, f.offboard, f.up)
                };
                let z = if armed && up { 2.0 } else { 0.0 };
                let s = QuadState::at_rest(nalgebra::Vector3::new(0.0, 0.0, z));
                seq.fetch_add(1, Ordering::Relaxed);
                // Stamped in µs of this autopilot's clock, as PX4 does: the daemon measures
                // the stream's rate on these stamps.
                let usec = start.elapsed().as_micros() as u64;
                let mut msgs = vec![
                    state::highres_imu(&s, 9.81, usec),
                    state::odometry(&s, usec, MavEstimatorType::MAV_ESTIMATOR_TYPE_AUTOPILOT),
                ];
                if Instant::now() - last_hb >= Duration::from_secs(1) {
                    last_hb = Instant::now();
                    let mode = if offboard {
                        FlightMode::Px4(Px4Mode::Offboard)
                    } else {
                        FlightMode::Px4(Px4Mode::Posctl)
                    };
                    msgs.insert(0, modes::heartbeat(mode, armed, MavState::MAV_STATE_ACTIVE));
                }
                buf.clear();
                for m in &msgs {
                    enc.encode_into(m, &mut buf);
                }
                let sent = Instant::now();
                let _ = sock.send_to(&buf, &target);
                fake.lock().unwrap().sent.push(sent);
            }
        })
    };

    // Wait for the task (armed and past takeoff), then measure the window.
    let t0 = Instant::now();
    while !fake.lock().unwrap().up && t0.elapsed() < Duration::from_secs(20) {
        std::thread::sleep(Duration::from_millis(10));
    }
    std::thread::sleep(Duration::from_millis(1500));
    fake.lock().unwrap().in_task = true;
    let c0 = cpu_ticks(pid).unwrap_or(0);
    let th0 = thread_ticks(pid);
    let w0 = Instant::now();
    std::thread::sleep(Duration::from_secs_f64(WINDOW_S - 1.0));
    let c1 = cpu_ticks(pid).unwrap_or(0);
    let th1 = thread_ticks(pid);
    let wall = w0.elapsed().as_secs_f64();
    let per_thread: Vec<String> = th1
        .iter()
        .filter_map(|(n, t1)| {
            let t0 = th0.iter().find(|(m, _)| m == n).map_or(0, |x| x.1);
            let p = 100.0 * (t1 - t0) as f64 / clk_tck() / wall;
            (p > 0.0).then(|| format!("{n} {p:.1}%"))
        })
        .collect();
    eprintln!("    threads: {}", per_thread.join(", "));
    let rss = status_kib(pid, "VmRSS:").unwrap_or(f64::NAN) / 1024.0;
    let hwm = status_kib(pid, "VmHWM:").unwrap_or(f64::NAN) / 1024.0;
    fake.lock().unwrap().in_task = false;
    let mut daemon = daemon;
    // Landing (stall detection, ~2 s) and disarm; then the daemon prints its figures.
    let end = Instant::now() + Duration::from_secs(30);
    while daemon.0.try_wait().ok().flatten().is_none() && Instant::now() < end {
        std::thread::sleep(Duration::from_millis(20));
    }
    stop.store(true, Ordering::Relaxed);
    let _ = rx.join();
    let _ = tx.join();
    let text = std::fs::read_to_string(dir.join("fly.out")).unwrap_or_default();
    let internal = text
        .lines()
        .find(|l| l.starts_with("state-to-setpoint latency"))
        .and_then(|l| {
            // "state-to-setpoint latency: median 11 us, p99 148 us over 799 setpoints"
            let after = |key: &str| -> Option<f64> {
                l.split(key).nth(1)?.split_whitespace().next()?.parse().ok()
            };
            Some((after("median ")?, after("p99 ")?))
        })
        .unwrap_or((f64::NAN, f64::NAN));
    // Jitter of tick starts in the task (wall clock).
    let table = quadpilot::flightlog::read(&log).expect("flight log");
    let wall_t = table.f64s("wall_t").unwrap();
    let phase = table.strs("phase").unwrap();
    let starts: Vec<f64> = wall_t
        .iter()
        .zip(&phase)
        .filter(|(_, p)| **p == "task")
        .map(|(t, _)| *t)
        .collect();
    let p = 1.0 / rate_hz;
    let mut jit: Vec<f64> = starts
        .windows(2)
        .map(|w| ((w[1] - w[0]) - p).abs() * 1e6)
        .collect();
    let jitter_max_us = jit.iter().copied().fold(0.0, f64::max);
    let mut rt = fake.lock().unwrap().round_trip_us.clone();
    let round_trip = (pct(&mut rt, 0.5), pct(&mut rt, 0.99));
    if std::env::var_os("QP_BENCH_KEEP").is_none() {
        let _ = std::fs::remove_dir_all(&dir);
    } else {
        eprintln!("kept {}", dir.display());
    }
    Figures {
        rate: rate_hz,
        trigger: trigger.into(),
        prio,
        internal,
        round_trip,
        jitter_p99_us: pct(&mut jit, 0.99),
        jitter_max_us,
        cpu_pct: 100.0 * (c1 - c0) as f64 / clk_tck() / wall,
        rss_mib: rss,
        hwm_mib: hwm,
    }
}

fn main() {
    // `cargo bench` passes `--bench`; a filter argument selects runs by "RATE-TRIGGER".
    let filter: Vec<String> = std::env::args()
        .skip(1)
        .filter(|a| !a.starts_with("--"))
        .collect();
    println!(
        "fly_realtime: daemon = {BIN}, policy = random mtrl through tract, fake PX4 on loopback, {WINDOW_S} s windows"
    );
    println!(
        "{:>5} {:>8} {:>5} | {:>22} | {:>22} | {:>17} | {:>6} | {:>13}",
        "Hz",
        "trigger",
        "fifo",
        "latency med/p99 (us)",
        "round trip med/p99",
        "jitter p99/max",
        "CPU %",
        "RSS/peak MiB"
    );
    // fifo 0: normal scheduling with the 200 us spin; 50: SCHED_FIFO 50 (the default), no spin.
    let runs = [
        (100.0, "clock", 0),
        (100.0, "state", 0),
        (500.0, "clock", 0),
        (500.0, "state", 0),
        (100.0, "clock", 50),
        (500.0, "clock", 50),
        (500.0, "state", 50),
    ];
    for (rate, trigger, prio) in runs {
        let name = format!("{rate}-{trigger}-{prio}");
        if !filter.is_empty() && !filter.iter().any(|f| name.contains(f.as_str())) {
            continue;
        }
        let f = measure(rate, trigger, prio);
        println!(
            "{:>5} {:>8} {:>5} | {:>10.0} {:>11.0} | {:>10.0} {:>11.0} | {:>8.0} {:>8.0} | {:>6.2} | {:>6.1} {:>6.1}",
            f.rate,
            f.trigger,
            f.prio,
            f.internal.0,
            f.internal.1,
            f.round_trip.0,
            f.round_trip.1,
            f.jitter_p99_us,
            f.jitter_max_us,
            f.cpu_pct,
            f.rss_mib,
            f.hwm_mib
        );
    }
}
