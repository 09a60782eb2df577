//! `quadpilot sitl` (profile px4, realtime clock) against real PX4: the client's side of the
//! recorded session `../shared/data/px4_sih_offboard_link.jsonl.gz` (real PX4 SIH on UDP 14540,
//! every frame it sent an onboard controller plus the client's commands) is replayed over real
//! UDP on loopback with the `mavlink` crate, and what the emulator answers is held to what PX4
//! answered:
//!
//! - every replayed command's COMMAND_ACK result (and its target ids);
//! - AUTOPILOT_VERSION sent before its ACK, claiming only capability bits PX4 claims;
//! - PARAM_VALUE of COM_OF_LOSS_T, COM_OBL_RC_ACT, MPC_THR_HOVER: type, and value where the
//!   emulator is configured as the recorded PX4 was (INT32 bytewise);
//! - OFFBOARD accepted within 0.5 s of the first setpoint;
//! - HEARTBEAT (custom_mode, base_mode, system_status) and EXTENDED_SYS_STATE landed_state in
//!   the order PX4 went through them;
//! - the default stream rates before the interval requests and after them, within 15 %;
//! - TIMESYNC requests (tc1 = 0, ts1 = the autopilot's time in ns), and the answer to one;
//! - the climb after the 0.25 thrust step, within 25 % of PX4 SIH's (same vehicle numbers).
//!
//! The recording holds the client's COMMAND_LONGs only; its PARAM_REQUEST_READs and setpoints
//! are rebuilt from the recording's description (../shared/data/README.md) and PARAM_VALUEs.
//! The long idle stretches are shortened (12 s -> 5 s before the requests, 5 s -> 5 s of
//! requested stream); the command order and the flight's timing are the recording's.
//!
//! The recording is read from `../shared/data` relative to the repository root. Missing, the
//! test fails under CI=true and is skipped otherwise.

#[path = "common/sitl_harness.rs"]
mod harness;

use mavlink::dialects::common::*;
use mavlink::{MavConnection, MavHeader, Message};
use serde_json::Value;
use std::collections::BTreeMap;
use std::io::{BufRead, BufReader};
use std::path::PathBuf;
use std::time::{Duration, Instant};

const RATE_TOLERANCE: f64 = 0.15;
/// Rates compared: the messages the emulator streams.
const STREAMED: [&str; 13] = [
    "HEARTBEAT",
    "SYS_STATUS",
    "EXTENDED_SYS_STATE",
    "BATTERY_STATUS",
    "ESTIMATOR_STATUS",
    "ALTITUDE",
    "TIMESYNC",
    "ATTITUDE",
    "ATTITUDE_QUATERNION",
    "LOCAL_POSITION_NED",
    "HIGHRES_IMU",
    "ODOMETRY",
    "SYSTEM_TIME",
];

struct Row {
    t: f64,
    from_px4: bool,
    ty: String,
    msg: Value,
}

fn recording_path() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../shared/data/px4_sih_offboard_link.jsonl.gz")
}

/// The recording, or `None` (skipped) when it is missing outside CI.
fn load_recording() -> Option<Vec<Row>> {
    let path = recording_path();
    if !path.exists() {
        let msg = format!(
            "the PX4 recording {} is missing (it is ../shared/data/px4_sih_offboard_link.jsonl.gz \
             next to the repository)",
            path.display()
        );
        if std::env::var("CI").map(|v| v == "true").unwrap_or(false) {
            panic!("{msg}");
        }
        eprintln!("SKIPPED: {msg}");
        return None;
    }
    let f = std::fs::File::open(&path).expect("open the recording");
    let mut rows = Vec::new();
    for line in BufReader::new(flate2::read::GzDecoder::new(f)).lines() {
        let line = line.expect("read the recording");
        if line.trim().is_empty() {
            continue;
        }
        // Python's json writes NaN / Infinity, which JSON has not.
        let line = line
            .replace("-Infinity", "null")
            .replace("Infinity", "null")
            .replace("NaN", "null");
        let v: Value = serde_json::from_str(&line).expect("a JSON object per line");
        rows.push(Row {
            t: v["t"].as_f64().expect("t"),
            from_px4: v["dir"] == "in",
            ty: v["type"].as_str().expect("type").to_string(),
            msg: v["msg"].clone(),
        });
    }
    assert!(rows.len() > 10_000, "{} rows", rows.len());
    Some(rows)
}

/// (frames - 1) / (last - first) of each type in [a, b): the same measure for both sides
/// (tests/py/recording_rates.py prints the recording's).
fn rates<'a>(
    frames: impl Iterator<Item = (f64, &'a str)>,
    a: f64,
    b: f64,
) -> BTreeMap<String, f64> {
    let mut times: BTreeMap<String, Vec<f64>> = BTreeMap::new();
    for (t, ty) in frames {
        if (a..b).contains(&t) {
            times.entry(ty.to_string()).or_default().push(t);
        }
    }
    times
        .into_iter()
        .filter(|(_, ts)| ts.len() > 1)
        .map(|(k, ts)| {
            let n = ts.len() as f64;
            (k, (n - 1.0) / (ts[ts.len() - 1] - ts[0]))
        })
        .collect()
}

/// What the test replays, from the recording's `out` lines (and PARAM_VALUEs).
struct Plan {
    /// The client's COMMAND_LONGs in order: command, params, and PX4's ACK result.
    commands: Vec<(u16, [f32; 7], u8)>,
    params: Vec<Value>,
    autopilot_version: Value,
    heartbeats: Vec<(u64, u64, u64)>,
    landed_states: Vec<u64>,
    rates_default: BTreeMap<String, f64>,
    rates_requested: BTreeMap<String, f64>,
    /// PX4's vertical speed (NED, m/s) 2.5 s after the arming command (end of thrust 0.25).
    vz_after_climb: f64,
    /// ... and 5.5 s after it (end of thrust 0.175, when AUTO.LAND was asked for).
    vz_before_land: f64,
}

fn plan(rows: &[Row]) -> Plan {
    let mut commands = Vec::new();
    for (i, r) in rows.iter().enumerate() {
        if r.from_px4 || r.ty != "COMMAND_LONG" {
            continue;
        }
        let cmd = r.msg["command"].as_u64().expect("command") as u16;
        let mut p = [0.0f32; 7];
        for (k, v) in r.msg["params"]
            .as_array()
            .expect("params")
            .iter()
            .enumerate()
        {
            p[k] = v.as_f64().unwrap_or(f64::NAN) as f32;
        }
        let ack = rows[i..]
            .iter()
            .find(|a| a.from_px4 && a.ty == "COMMAND_ACK" && a.msg["command"] == cmd)
            .unwrap_or_else(|| panic!("PX4 acknowledged command {cmd}"));
        assert_eq!(ack.msg["target_component"], 191, "PX4 answers the client");
        commands.push((cmd, p, ack.msg["result"].as_u64().unwrap() as u8));
    }
    let order: Vec<u16> = commands.iter().map(|c| c.0).collect();
    assert_eq!(
        order,
        [512, 511, 511, 511, 511, 176, 400, 176],
        "the recording's client (../shared/data/README.md)"
    );
    let t_of = |cmd: u16, nth: usize| {
        rows.iter()
            .filter(|r| !r.from_px4 && r.ty == "COMMAND_LONG" && r.msg["command"] == cmd)
            .nth(nth)
            .map(|r| r.t)
            .unwrap()
    };
    let t_first_interval = t_of(511, 0);
    let t_last_interval_ack = rows
        .iter()
        .filter(|r| r.from_px4 && r.ty == "COMMAND_ACK" && r.msg["command"] == 511)
        .map(|r| r.t)
        .fold(0.0, f64::max);
    let t_offboard = t_of(176, 0);
    let t_arm = t_of(400, 0);
    let px4 = || rows.iter().filter(|r| r.from_px4);
    let frames = || px4().map(|r| (r.t, r.ty.as_str()));
    let mut heartbeats = Vec::new();
    let mut landed_states = Vec::new();
    for r in px4() {
        if r.ty == "HEARTBEAT" {
            let m = &r.msg;
            let h = (
                m["custom_mode"].as_u64().unwrap(),
                m["base_mode"].as_u64().unwrap(),
                m["system_status"].as_u64().unwrap(),
            );
            if heartbeats.last() != Some(&h) {
                heartbeats.push(h);
            }
        }
        if r.ty == "EXTENDED_SYS_STATE" {
            let l = r.msg["landed_state"].as_u64().unwrap();
            if landed_states.last() != Some(&l) {
                landed_states.push(l);
            }
        }
    }
    let vz_at = |t: f64| {
        px4()
            .filter(|r| r.ty == "LOCAL_POSITION_NED" && r.t >= t)
            .map(|r| r.msg["vz"].as_f64().unwrap())
            .next()
            .unwrap()
    };
    let vz_after_climb = vz_at(t_arm + 2.5);
    let vz_before_land = vz_at(t_arm + 5.5);
    Plan {
        commands,
        params: px4()
            .filter(|r| r.ty == "PARAM_VALUE")
            .map(|r| r.msg.clone())
            .collect(),
        autopilot_version: px4()
            .find(|r| r.ty == "AUTOPILOT_VERSION")
            .map(|r| r.msg.clone())
            .expect("AUTOPILOT_VERSION in the recording"),
        heartbeats,
        landed_states,
        rates_default: rates(frames(), rows[0].t, t_first_interval),
        rates_requested: rates(frames(), t_last_interval_ack, t_offboard),
        vz_after_climb,
        vz_before_land,
    }
}

/// The replaying client: one socket, every frame it receives kept with its receive time.
struct Client {
    conn: mavlink::Connection<MavMessage>,
    seq: u8,
    start: Instant,
    got: Vec<(f64, MavMessage)>,
    streaming: Option<f32>,
    next_setpoint: f64,
    next_heartbeat: f64,
    first_setpoint: Option<f64>,
}

impl Client {
    fn now(&self) -> f64 {
        self.start.elapsed().as_secs_f64()
    }

    fn send(&mut self, m: &MavMessage) -> f64 {
        let h = MavHeader {
            system_id: 1,
            component_id: 191,
            sequence: self.seq,
        };
        self.seq = self.seq.wrapping_add(1);
        self.conn.send(&h, m).expect("send");
        self.now()
    }

    /// Receive, stream setpoints and heartbeats, until test time `until`.
    fn run_until(&mut self, until: f64) {
        loop {
            let now = self.now();
            if now >= until {
                return;
            }
            if now >= self.next_heartbeat {
                self.send(&quadpilot::link::mavlink::modes::onboard_heartbeat());
                self.next_heartbeat = now + 1.0;
            }
            if let Some(thrust) = self.streaming {
                if now >= self.next_setpoint {
                    let t = self.send(&MavMessage::SET_ATTITUDE_TARGET(SET_ATTITUDE_TARGET_DATA {
                        time_boot_ms: (now * 1000.0) as u32,
                        q: [1.0, 0.0, 0.0, 0.0],
                        body_roll_rate: 0.0,
                        body_pitch_rate: 0.0,
                        body_yaw_rate: 0.0,
                        thrust,
                        target_system: 1,
                        target_component: 1,
                        type_mask: AttitudeTargetTypemask::ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE,
                        thrust_body: [0.0; 3],
                    }));
                    self.first_setpoint.get_or_insert(t);
                    self.next_setpoint = now + 0.02;
                }
            }
            match self.conn.try_recv() {
                Ok((_, m)) => {
                    let t = self.now();
                    self.got.push((t, m));
                }
                Err(_) => std::thread::sleep(Duration::from_micros(200)),
            }
        }
    }

    fn command(&mut self, cmd: u16, p: [f32; 7]) -> f64 {
        let command: MavCmd = num_from(cmd);
        self.send(&MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
            param1: p[0],
            param2: p[1],
            param3: p[2],
            param4: p[3],
            param5: p[4],
            param6: p[5],
            param7: p[6],
            command,
            target_system: 1,
            target_component: 1,
            confirmation: 0,
        }))
    }

    /// Frames received after test time `t0`.
    fn after(&self, t0: f64) -> impl Iterator<Item = &(f64, MavMessage)> {
        self.got.iter().filter(move |(t, _)| *t >= t0)
    }
}

fn num_from(cmd: u16) -> MavCmd {
    match cmd {
        176 => MavCmd::MAV_CMD_DO_SET_MODE,
        400 => MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
        511 => MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL,
        512 => MavCmd::MAV_CMD_REQUEST_MESSAGE,
        other => panic!("command {other} is not in the replay"),
    }
}

fn param_id(name: &str) -> [u8; 16] {
    let mut id = [0u8; 16];
    id[..name.len()].copy_from_slice(name.as_bytes());
    id
}

fn name_of(raw: &[u8; 16]) -> String {
    let end = raw.iter().position(|&b| b == 0).unwrap_or(16);
    String::from_utf8_lossy(&raw[..end]).into_owned()
}

#[test]
fn answers_the_recorded_client_as_px4_did() {
    let Some(rows) = load_recording() else { return };
    let plan = plan(&rows);
    let sitl = harness::Sitl::start("px4_recording", &["--realtime"]);
    let mut conn =
        mavlink::connect::<MavMessage>(&format!("udpout:{}", sitl.addr)).expect("udpout");
    conn.set_protocol_version(mavlink::MavlinkVersion::V2);
    let mut c = Client {
        conn,
        seq: 0,
        start: Instant::now(),
        got: Vec::new(),
        streaming: None,
        next_setpoint: 0.0,
        next_heartbeat: 0.0,
        first_setpoint: None,
    };
    // Idle with a 1 Hz HEARTBEAT: PX4's defaults.
    c.run_until(6.0);
    let default_window = (0.8, 5.8);
    // REQUEST_MESSAGE, then the four SET_MESSAGE_INTERVALs 0.5 s apart, as recorded.
    let mut sent = Vec::new();
    let mut k = 0;
    for &(cmd, p, _) in plan.commands.iter().take(5) {
        sent.push((cmd, c.command(cmd, p)));
        k += 1;
        c.run_until(6.0 + 0.5 * k as f64);
    }
    let t_requested = c.now() + 0.3;
    c.run_until(t_requested + 5.0);
    let requested_window = (t_requested, t_requested + 5.0);
    // PARAM_REQUEST_READ by name, 0.5 s apart.
    let mut param_sent = Vec::new();
    for p in &plan.params {
        let name = p["param_id"].as_str().unwrap().to_string();
        let t = c.send(&MavMessage::PARAM_REQUEST_READ(PARAM_REQUEST_READ_DATA {
            param_index: -1,
            target_system: 1,
            target_component: 1,
            param_id: param_id(&name).into(),
        }));
        param_sent.push((name, t));
        let next = c.now() + 0.5;
        c.run_until(next);
    }
    // A TIMESYNC request (not in the recording: PX4's protocol answers it).
    let ts_sent = 987_654_321_000i64;
    let t_timesync = c.send(&MavMessage::TIMESYNC(TIMESYNC_DATA {
        tc1: 0,
        ts1: ts_sent,
        target_system: 1,
        target_component: 1,
    }));
    // 0.3 s of thrust-0 setpoints, OFFBOARD, arm 1 s later, 2.5 s at 0.25, 3 s at 0.175,
    // AUTO.LAND.
    c.streaming = Some(0.0);
    let t0 = c.now();
    c.run_until(t0 + 0.3);
    let (cmd, p, _) = plan.commands[5];
    sent.push((cmd, c.command(cmd, p)));
    c.run_until(t0 + 1.3);
    let (cmd, p, _) = plan.commands[6];
    let t_arm = c.command(cmd, p);
    sent.push((cmd, t_arm));
    c.streaming = Some(0.25);
    c.run_until(t_arm + 2.5);
    let t_climb_end = c.now();
    c.streaming = Some(0.175);
    c.run_until(t_arm + 5.5);
    let t_hold_end = c.now();
    let (cmd, p, _) = plan.commands[7];
    sent.push((cmd, c.command(cmd, p)));
    c.run_until(t_arm + 7.0);
    let mut report = Vec::new();

    // Every command: the ACK PX4 gave, addressed to the client.
    for (i, ((cmd, t), (_, _, px4_result))) in sent.iter().zip(&plan.commands).enumerate() {
        let ack = c
            .after(*t)
            .find_map(|(ta, m)| match m {
                MavMessage::COMMAND_ACK(a) if a.command as u16 == *cmd => Some((*ta, a.clone())),
                _ => None,
            })
            .unwrap_or_else(|| panic!("command {i} ({cmd}) got no COMMAND_ACK"));
        assert_eq!(
            ack.1.result as u8, *px4_result,
            "command {i} ({cmd}): {:?}, PX4 answered {px4_result}",
            ack.1.result
        );
        assert_eq!((ack.1.target_system, ack.1.target_component), (1, 191));
        report.push(format!(
            "cmd {cmd}: {:?} after {:.3} s",
            ack.1.result,
            ack.0 - t
        ));
    }

    // AUTOPILOT_VERSION, before its ACK, claiming nothing PX4 does not.
    let (_, t_req) = sent[0];
    let after_req: Vec<&MavMessage> = c.after(t_req).map(|(_, m)| m).collect();
    let av = after_req
        .iter()
        .position(|m| matches!(m, MavMessage::AUTOPILOT_VERSION(_)))
        .expect("AUTOPILOT_VERSION answers REQUEST_MESSAGE 148");
    let ack = after_req
        .iter()
        .position(|m| {
            matches!(m, MavMessage::COMMAND_ACK(a) if a.command == MavCmd::MAV_CMD_REQUEST_MESSAGE)
        })
        .unwrap();
    assert!(av < ack, "PX4 sends the message before the ACK");
    let MavMessage::AUTOPILOT_VERSION(v) = after_req[av] else {
        unreachable!()
    };
    let px4_caps = plan.autopilot_version["capabilities"].as_u64().unwrap();
    let caps = v.capabilities.bits();
    assert_eq!(caps & !px4_caps, 0, "{caps:#x} vs PX4's {px4_caps:#x}");
    for bit in [
        MavProtocolCapability::MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE,
        MavProtocolCapability::MAV_PROTOCOL_CAPABILITY_MAVLINK2,
        MavProtocolCapability::MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET,
    ] {
        assert!(
            v.capabilities.contains(bit) && px4_caps & bit.bits() != 0,
            "{bit:?}"
        );
    }
    assert_eq!(v.flight_sw_version & 0xFF, 255, "release type, as PX4's");
    report.push(format!("capabilities {caps:#x} (PX4 {px4_caps:#x})"));

    // PARAM_VALUE: PX4's types; values where the emulator is configured as that PX4 was.
    for (px4, (name, t)) in plan.params.iter().zip(&param_sent) {
        let got = c
            .after(*t)
            .find_map(|(_, m)| match m {
                MavMessage::PARAM_VALUE(p) if name_of(&p.param_id) == *name => Some(p.clone()),
                _ => None,
            })
            .unwrap_or_else(|| panic!("no PARAM_VALUE for {name}"));
        let px4_type = px4["param_type"].as_u64().unwrap();
        assert_eq!(got.param_type as u64, px4_type, "{name}: type");
        assert!(got.param_index < got.param_count, "{name}");
        let px4_value = px4["param_value"].as_f64().unwrap();
        match name.as_str() {
            "COM_OF_LOSS_T" => assert_eq!(got.param_value as f64, px4_value),
            "MPC_THR_HOVER" => {
                // The emulated vehicle's hover throttle (the banner prints 3 decimals); the
                // recorded PX4 was set to 0.17.
                let v = got.param_value as f64;
                assert!((v - sitl.hover).abs() <= 5e-4, "{v} vs {}", sitl.hover);
                assert!((got.param_value as f64 - px4_value).abs() < 0.01);
            }
            "COM_OBL_RC_ACT" => {
                // INT32, bytewise: the int's bits. The emulator's failsafe is Land (4); the
                // recorded PX4 had its default, 0 (Position mode), not emulated.
                assert_eq!(got.param_value.to_bits(), 4, "{}", got.param_value);
                assert_eq!((px4_value as f32).to_bits(), 0);
            }
            other => panic!("unexpected parameter {other} in the recording"),
        }
        report.push(format!(
            "{name}: type {px4_type}, value {} (PX4 {px4_value})",
            got.param_value
        ));
    }

    // OFFBOARD within 0.5 s of the first setpoint.
    let first = c.first_setpoint.expect("setpoints were sent");
    let (_, t_mode) = sent[5];
    let mode_ack = c
        .after(t_mode)
        .find_map(|(t, m)| match m {
            MavMessage::COMMAND_ACK(a) if a.command == MavCmd::MAV_CMD_DO_SET_MODE => {
                Some((*t, a.result))
            }
            _ => None,
        })
        .unwrap();
    assert_eq!(mode_ack.1, MavResult::MAV_RESULT_ACCEPTED);
    assert!(
        mode_ack.0 - first < 0.5,
        "OFFBOARD accepted {:.3} s after the first setpoint",
        mode_ack.0 - first
    );
    report.push(format!(
        "OFFBOARD accepted {:.3} s after the first setpoint",
        mode_ack.0 - first
    ));

    // HEARTBEAT and landed state: PX4's states, in PX4's order.
    let mut hbs: Vec<(u64, u64, u64)> = Vec::new();
    let mut landed: Vec<u64> = Vec::new();
    for (_, m) in &c.got {
        match m {
            MavMessage::HEARTBEAT(h) if h.mavtype == MavType::MAV_TYPE_QUADROTOR => {
                assert_eq!(h.autopilot, MavAutopilot::MAV_AUTOPILOT_PX4);
                let s = (
                    h.custom_mode as u64,
                    h.base_mode.bits() as u64,
                    h.system_status as u64,
                );
                if hbs.last() != Some(&s) {
                    hbs.push(s);
                }
            }
            MavMessage::EXTENDED_SYS_STATE(e) => {
                if landed.last() != Some(&(e.landed_state as u64)) {
                    landed.push(e.landed_state as u64);
                }
            }
            _ => {}
        }
    }
    let mut it = plan.heartbeats.iter();
    assert!(
        hbs.iter().all(|h| it.any(|p| p == h)),
        "heartbeats {hbs:?} are not PX4's {:?} in order",
        plan.heartbeats
    );
    // Every state but OFFBOARD disarmed, which lasted about one heartbeat period (1 s) in
    // the recording and may fall between two heartbeats.
    for must in plan.heartbeats.iter().filter(|h| h.1 != 1) {
        assert!(hbs.contains(must), "{must:?} missing from {hbs:?}");
    }
    assert_eq!(
        landed, plan.landed_states,
        "EXTENDED_SYS_STATE landed_state"
    );
    report.push(format!("heartbeats {hbs:?}, landed states {landed:?}"));

    // Rates before and after the interval requests.
    let ours = |w: (f64, f64)| rates(c.got.iter().map(|(t, m)| (*t, m.message_name())), w.0, w.1);
    for (phase, px4, emu) in [
        ("default", &plan.rates_default, ours(default_window)),
        ("requested", &plan.rates_requested, ours(requested_window)),
    ] {
        for ty in STREAMED {
            let want = px4[ty];
            let got = emu.get(ty).copied().unwrap_or(0.0);
            report.push(format!("{phase} {ty}: {got:.1} Hz (PX4 {want:.1} Hz)"));
            assert!(
                (got - want).abs() <= RATE_TOLERANCE * want,
                "{phase} {ty}: {got:.2} Hz, PX4 {want:.2} Hz\n{}",
                report.join("\n")
            );
        }
    }

    // TIMESYNC: requests with tc1 = 0 and the clock in ns; a request answered.
    let mut requests = 0;
    let mut last_ms = None;
    for (_, m) in &c.got {
        match m {
            MavMessage::ATTITUDE(a) => last_ms = Some(a.time_boot_ms as i64),
            MavMessage::TIMESYNC(ts) if ts.tc1 == 0 => {
                requests += 1;
                if let Some(ms) = last_ms {
                    assert!((ts.ts1 / 1_000_000 - ms).abs() <= 20, "{ts:?} at {ms} ms");
                }
            }
            _ => {}
        }
    }
    assert!(requests > 50, "{requests} TIMESYNC requests");
    let answer = c
        .after(t_timesync)
        .find_map(|(_, m)| match m {
            MavMessage::TIMESYNC(ts) if ts.tc1 != 0 => Some(ts.clone()),
            _ => None,
        })
        .expect("the TIMESYNC request is answered");
    assert_eq!(answer.ts1, ts_sent);
    assert_eq!((answer.target_system, answer.target_component), (1, 191));
    assert!(
        answer.tc1 > 10_000_000_000,
        "the emulator's clock in ns: {}",
        answer.tc1
    );

    // The thrust step: the same vehicle climbs about as fast as PX4 SIH's.
    let vz = c
        .after(t_climb_end)
        .find_map(|(_, m)| match m {
            MavMessage::LOCAL_POSITION_NED(p) => Some(p.vz as f64),
            _ => None,
        })
        .unwrap();
    report.push(format!(
        "vertical speed after 2.5 s at thrust 0.25: {vz:.2} m/s (PX4 SIH {:.2})",
        plan.vz_after_climb
    ));
    assert!(
        vz < 0.0 && (vz - plan.vz_after_climb).abs() < 0.25 * plan.vz_after_climb.abs(),
        "{}",
        report.join("\n")
    );
    // Reported, not held: at thrust 0.175 (just above hover) both slow down by drag; the
    // emulated vehicle's linear drag (config/quadrotor.toml) brakes harder than SIH's.
    let vz_hold = c
        .after(t_hold_end)
        .find_map(|(_, m)| match m {
            MavMessage::LOCAL_POSITION_NED(p) => Some(p.vz as f64),
            _ => None,
        })
        .unwrap();
    report.push(format!(
        "vertical speed after 3 s more at thrust 0.175: {vz_hold:.2} m/s (PX4 SIH {:.2})",
        plan.vz_before_land
    ));
    assert!(!sitl.stderr().contains("panicked"));
    println!("{}", report.join("\n"));
}
