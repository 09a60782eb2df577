//! Issue 6 acceptance, Rust side: the real `quadpilot sitl` process driven over loopback UDP by
//! the `mavlink` crate's own connection (not quadpilot's transport), as a daemon would.

#[path = "common/sitl_harness.rs"]
mod harness;

use harness::Sitl;
use mavlink::dialects::common::*;
use mavlink::{MavConnection, MavHeader, MessageData};
use quadpilot::link::mavlink::modes::{CopterMode, FlightMode, Px4Mode};
use quadpilot::link::mavlink::{command, modes, status};
use quadpilot::link::vicon;
use std::time::{Duration, Instant};

const WAIT: Duration = Duration::from_secs(5);

struct Link {
    conn: mavlink::Connection<MavMessage>,
    seq: u8,
    texts: Vec<String>,
    hb: Option<HEARTBEAT_DATA>,
    t_ms: u32,
    last_local: Option<LOCAL_POSITION_NED_DATA>,
    last_att: Option<ATTITUDE_DATA>,
    last_odom: Option<ODOMETRY_DATA>,
    /// Every message received, in order.
    log: Vec<MavMessage>,
}

impl Link {
    fn new(addr: &str) -> Self {
        let mut conn = mavlink::connect::<MavMessage>(&format!("udpout:{addr}")).expect("udpout");
        conn.set_protocol_version(mavlink::MavlinkVersion::V2);
        let mut l = Link {
            conn,
            seq: 0,
            texts: Vec::new(),
            hb: None,
            t_ms: 0,
            last_local: None,
            last_att: None,
            last_odom: None,
            log: Vec::new(),
        };
        l.send(&modes::onboard_heartbeat());
        l
    }

    fn send(&mut self, m: &MavMessage) {
        let h = MavHeader {
            system_id: 1,
            component_id: 191,
            sequence: self.seq,
        };
        self.seq = self.seq.wrapping_add(1);
        self.conn.send(&h, m).expect("send");
    }

    fn note(&mut self, m: &MavMessage) {
        match m {
            MavMessage::STATUSTEXT(t) => self.texts.push(status::statustext_str(t)),
            MavMessage::HEARTBEAT(h) if h.mavtype == MavType::MAV_TYPE_QUADROTOR => {
                self.hb = Some(h.clone())
            }
            MavMessage::SYSTEM_TIME(s) => self.t_ms = s.time_boot_ms,
            MavMessage::LOCAL_POSITION_NED(p) => self.last_local = Some(p.clone()),
            MavMessage::ATTITUDE(a) => self.last_att = Some(a.clone()),
            MavMessage::ODOMETRY(o) => self.last_odom = Some(o.clone()),
            _ => {}
        }
        self.log.push(m.clone());
    }

    /// Messages until `pred` holds or `timeout` passes.
    fn recv_until(
        &mut self,
        timeout: Duration,
        mut pred: impl FnMut(&MavMessage) -> bool,
    ) -> Option<MavMessage> {
        let end = Instant::now() + timeout;
        while Instant::now() < end {
            match self.conn.try_recv() {
                Ok((_, m)) => {
                    self.note(&m);
                    if pred(&m) {
                        return Some(m);
                    }
                }
                Err(_) => std::thread::sleep(Duration::from_micros(300)),
            }
        }
        None
    }

    fn heartbeat(
        &mut self,
        timeout: Duration,
        pred: impl Fn(&HEARTBEAT_DATA) -> bool,
    ) -> Option<HEARTBEAT_DATA> {
        match self.recv_until(timeout, |m| {
            matches!(m, MavMessage::HEARTBEAT(h) if h.mavtype == MavType::MAV_TYPE_QUADROTOR && pred(h))
        }) {
            Some(MavMessage::HEARTBEAT(h)) => Some(h),
            _ => None,
        }
    }

    fn command(&mut self, m: MavMessage) -> MavResult {
        let MavMessage::COMMAND_LONG(c) = &m else {
            panic!("not a command")
        };
        let cmd = c.command;
        for _ in 0..3 {
            self.send(&m);
            if let Some(MavMessage::COMMAND_ACK(a)) = self.recv_until(
                Duration::from_secs(2),
                |r| matches!(r, MavMessage::COMMAND_ACK(a) if a.command == cmd),
            ) {
                return a.result;
            }
        }
        panic!("no COMMAND_ACK for {cmd:?}");
    }

    fn set_mode(&mut self, mode: FlightMode) -> MavResult {
        self.command(command::set_mode_command(mode, 1, 1))
    }

    fn arm(&mut self, arm: bool, force: bool) -> MavResult {
        self.command(command::arm_disarm(arm, force, 1, 1))
    }

    /// One lockstep step: a rates + thrust setpoint, then the burst up to its SYSTEM_TIME.
    fn step(&mut self, throttle: f32, rates_frd: [f32; 3]) {
        let before = self.t_ms;
        self.send(&MavMessage::SET_ATTITUDE_TARGET(SET_ATTITUDE_TARGET_DATA {
            time_boot_ms: 0,
            q: [1.0, 0.0, 0.0, 0.0],
            body_roll_rate: rates_frd[0],
            body_pitch_rate: rates_frd[1],
            body_yaw_rate: rates_frd[2],
            thrust: throttle,
            target_system: 1,
            target_component: 1,
            type_mask: AttitudeTargetTypemask::ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE,
            thrust_body: [0.0; 3],
        }));
        let got = self.recv_until(
            WAIT,
            |m| matches!(m, MavMessage::SYSTEM_TIME(s) if s.time_boot_ms > before),
        );
        assert!(
            got.is_some(),
            "no lockstep burst after the setpoint at {before} ms"
        );
    }

    fn steps(&mut self, n: usize, throttle: f64) {
        for _ in 0..n {
            self.step(throttle as f32, [0.0; 3]);
        }
    }

    fn local(&mut self) -> LOCAL_POSITION_NED_DATA {
        self.last_local
            .clone()
            .expect("a LOCAL_POSITION_NED was seen")
    }

    fn has_text(&mut self, needle: &str, timeout: Duration) -> bool {
        let end = Instant::now() + timeout;
        loop {
            if self.texts.iter().any(|t| t.contains(needle)) {
                return true;
            }
            if Instant::now() > end {
                return false;
            }
            self.recv_until(Duration::from_millis(50), |m| {
                matches!(m, MavMessage::STATUSTEXT(_))
            });
        }
    }

    fn armed(&self) -> bool {
        self.hb
            .as_ref()
            .map(|h| {
                h.base_mode
                    .contains(MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED)
            })
            .unwrap_or(false)
    }

    /// Stream for 1.2 s (one setpoint would do), enter the offboard mode, arm.
    fn offboard_and_arm(&mut self, mode: FlightMode) {
        self.steps(60, 0.0);
        assert_eq!(self.set_mode(mode), MavResult::MAV_RESULT_ACCEPTED);
        self.step(0.0, [0.0; 3]);
        assert_eq!(self.arm(true, false), MavResult::MAV_RESULT_ACCEPTED);
    }
}

fn px4(h: &HEARTBEAT_DATA) -> Px4Mode {
    Px4Mode::from_custom_mode(h.custom_mode)
}

#[test]
fn heartbeat_modes_and_refusals_then_acceptance() {
    let sitl = Sitl::start("heartbeat", &[]);
    assert!((sitl.hover - 0.173).abs() < 0.0015, "hover {}", sitl.hover);
    let mut l = Link::new(&sitl.addr);
    let hb = l.heartbeat(WAIT, |_| true).expect("heartbeat");
    assert_eq!(hb.autopilot, MavAutopilot::MAV_AUTOPILOT_PX4);
    assert_eq!(hb.custom_mode, 4 << 16 | 3 << 24, "AUTO.LOITER");
    assert!(hb
        .base_mode
        .contains(MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED));
    assert!(!l.armed());
    assert_eq!(hb.system_status, MavState::MAV_STATE_STANDBY);

    let offboard = FlightMode::Px4(Px4Mode::Offboard);
    assert_eq!(
        l.set_mode(offboard),
        MavResult::MAV_RESULT_TEMPORARILY_REJECTED
    );
    assert!(l.has_text("No offboard signal", WAIT), "{:?}", l.texts);
    // One setpoint is enough, as on real PX4 (no minimum streaming time).
    l.step(0.0, [0.0; 3]);
    assert_eq!(l.set_mode(offboard), MavResult::MAV_RESULT_ACCEPTED);
    // Arming needs a suitable mode.
    assert_eq!(
        l.set_mode(FlightMode::Px4(Px4Mode::AutoLand)),
        MavResult::MAV_RESULT_ACCEPTED
    );
    assert_eq!(
        l.arm(true, false),
        MavResult::MAV_RESULT_TEMPORARILY_REJECTED
    );
    assert!(l.has_text("Arming denied", WAIT), "{:?}", l.texts);
    // A stream that stopped more than 0.5 s ago is no proof of life: with no setpoint the
    // simulation runs on in real time after lockstep_idle_timeout_s.
    let stopped = l.t_ms;
    assert!(
        l.recv_until(Duration::from_secs(5), |m| {
            matches!(m, MavMessage::SYSTEM_TIME(s) if s.time_boot_ms > stopped + 600)
        })
        .is_some(),
        "simulated time runs on without setpoints"
    );
    assert_eq!(
        l.set_mode(offboard),
        MavResult::MAV_RESULT_TEMPORARILY_REJECTED
    );
    l.steps(30, 0.0);
    assert_eq!(l.set_mode(offboard), MavResult::MAV_RESULT_ACCEPTED);
    assert_eq!(l.arm(true, false), MavResult::MAV_RESULT_ACCEPTED);
    let hb = l
        .heartbeat(WAIT, |h| {
            h.base_mode
                .contains(MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED)
        })
        .expect("armed heartbeat");
    assert_eq!(px4(&hb), Px4Mode::Offboard);
    assert_eq!(hb.system_status, MavState::MAV_STATE_ACTIVE);
    // Unsupported commands are answered, not ignored.
    let r = l.command(command::command_long(
        MavCmd::MAV_CMD_NAV_TAKEOFF,
        [0.0; 7],
        1,
        1,
        0,
    ));
    assert_eq!(r, MavResult::MAV_RESULT_UNSUPPORTED);
}

#[test]
fn climbs_above_hover_descends_below_lands_and_disarms() {
    let sitl = Sitl::start("climb", &[]);
    let h = sitl.hover;
    let mut l = Link::new(&sitl.addr);
    l.heartbeat(WAIT, |_| true).expect("heartbeat");
    l.offboard_and_arm(FlightMode::Px4(Px4Mode::Offboard));
    l.steps(50, h + 0.03);
    let p = l.local();
    assert!(p.z < -0.4 && p.vz < -0.5, "climbing: {p:?}");
    l.steps(70, h - 0.03);
    let p = l.local();
    assert!(p.z < -0.1 && p.vz > 0.3, "descending: {p:?}");
    let mut disarmed = false;
    for _ in 0..1500 {
        l.step((h - 0.005) as f32, [0.0; 3]);
        if l.hb.is_some() && !l.armed() {
            disarmed = true;
            break;
        }
    }
    assert!(disarmed, "no auto-disarm; texts {:?}", l.texts);
    assert!(l.has_text("Landing detected", WAIT));
    assert!(l.has_text("Disarmed by landing", WAIT));
    assert!(!sitl.stderr().contains("CRASH"));
}

#[test]
fn offboard_loss_hold_keeps_the_vehicle_up_and_says_why() {
    let sitl = Sitl::start("loss_hold", &["--offboard-loss", "hold"]);
    let h = sitl.hover;
    let mut l = Link::new(&sitl.addr);
    l.heartbeat(WAIT, |_| true).expect("heartbeat");
    l.offboard_and_arm(FlightMode::Px4(Px4Mode::Offboard));
    l.steps(50, h + 0.03);
    l.steps(40, h - 0.02);
    let z_before = l.local().z;
    // Stop streaming: after COM_OF_LOSS_T the autopilot holds position.
    assert!(
        l.has_text(
            "No offboard signal, failsafe: Hold",
            Duration::from_secs(10)
        ),
        "{:?}",
        l.texts
    );
    let hb = l
        .heartbeat(WAIT, |h| px4(h) == Px4Mode::AutoLoiter)
        .expect("AUTO.LOITER heartbeat");
    assert_eq!(hb.system_status, MavState::MAV_STATE_CRITICAL);
    // Two more seconds: still up, near where it was.
    let end = Instant::now() + Duration::from_secs(2);
    while Instant::now() < end {
        l.recv_until(Duration::from_millis(100), |_| false);
    }
    let p = l.local();
    assert!(
        p.z < -0.3 && (p.z - z_before).abs() < 0.8,
        "holding: {p:?} (was {z_before})"
    );
    assert!(l.armed());
    // A fresh stream and a mode change take control back.
    l.steps(60, h);
    assert_eq!(
        l.set_mode(FlightMode::Px4(Px4Mode::Offboard)),
        MavResult::MAV_RESULT_ACCEPTED
    );
}

#[test]
fn disarm_in_flight_needs_force_and_a_fall_is_a_crash() {
    let sitl = Sitl::start("kill", &[]);
    let h = sitl.hover;
    let mut l = Link::new(&sitl.addr);
    l.heartbeat(WAIT, |_| true).expect("heartbeat");
    l.offboard_and_arm(FlightMode::Px4(Px4Mode::Offboard));
    l.steps(80, h + 0.04);
    l.steps(20, h);
    assert_eq!(
        l.arm(false, false),
        MavResult::MAV_RESULT_TEMPORARILY_REJECTED
    );
    assert!(l.has_text("Disarming denied: not landed", WAIT));
    assert_eq!(
        l.arm(false, true),
        MavResult::MAV_RESULT_ACCEPTED,
        "the kill"
    );
    l.steps(150, h);
    assert!(l.has_text("Crash detected", WAIT), "{:?}", l.texts);
    assert_eq!(
        l.arm(true, false),
        MavResult::MAV_RESULT_TEMPORARILY_REJECTED
    );
    assert!(l.has_text("crash detected", WAIT));
    assert!(sitl.stderr().contains("CRASH"), "crash is logged");
}

#[test]
fn ardupilot_profile_guided_nogps_and_thrust_semantics() {
    let sitl = Sitl::start("ardupilot", &["--profile", "ardupilot"]);
    let h = sitl.hover;
    let mut l = Link::new(&sitl.addr);
    let hb = l.heartbeat(WAIT, |_| true).expect("heartbeat");
    assert_eq!(hb.autopilot, MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA);
    assert_eq!(hb.custom_mode, 0, "STABILIZE");
    // Nothing but HEARTBEAT until asked (ArduPilot on a serial port with 0 stream rates).
    l.recv_until(Duration::from_millis(1500), |_| false);
    let unasked: Vec<String> = l
        .log
        .iter()
        .filter(|m| !matches!(m, MavMessage::HEARTBEAT(_)))
        .map(|m| format!("{m:?}").chars().take(40).collect())
        .collect();
    assert!(unasked.is_empty(), "sent unasked: {unasked:?}");
    let guided = FlightMode::Copter(CopterMode::GuidedNoGps);
    // ArduCopter needs no stream to enter GUIDED_NOGPS, but arms only once its EKF aligned.
    assert_eq!(l.set_mode(guided), MavResult::MAV_RESULT_ACCEPTED);
    assert_eq!(l.arm(true, false), MavResult::MAV_RESULT_FAILED);
    assert!(l.has_text("Arm: AHRS: EKF3 still initialising", WAIT));
    // No ODOMETRY in ArduPilot; LOCAL_POSITION_NED by interval, ATTITUDE by its group.
    let interval =
        |id: u32| MavMessage::COMMAND_LONG(command::set_message_interval(id, 50.0, 1, 1));
    assert_eq!(
        l.command(interval(ODOMETRY_DATA::ID)),
        MavResult::MAV_RESULT_DENIED
    );
    assert!(l.has_text("No ap_message for mavlink id (331)", WAIT));
    assert_eq!(
        l.command(interval(LOCAL_POSITION_NED_DATA::ID)),
        MavResult::MAV_RESULT_ACCEPTED
    );
    #[allow(deprecated)]
    l.send(&command::request_data_stream(
        MavDataStream::MAV_DATA_STREAM_EXTRA1,
        10.0,
        1,
        1,
    ));
    // Boot: 1 s to the EKF's alignment, 2 s to its position (the shipped [sitl.ardupilot]).
    l.steps(40, 0.0);
    assert!(l.last_local.is_none(), "no position before the EKF has one");
    assert!(l.last_att.is_some(), "EXTRA1 carries ATTITUDE");
    l.steps(15, 0.0);
    assert_eq!(l.arm(true, false), MavResult::MAV_RESULT_ACCEPTED);
    l.steps(60, 0.0);
    assert!(l.has_text("EKF3 IMU0 is using GPS", WAIT), "{:?}", l.texts);
    let n_local = l
        .log
        .iter()
        .filter(|m| matches!(m, MavMessage::LOCAL_POSITION_NED(_)))
        .count();
    assert!(
        (12..=20).contains(&n_local),
        "{n_local} LOCAL_POSITION_NED in ~0.3 s at 50 Hz"
    );
    let hb = l
        .heartbeat(WAIT, |h| {
            h.base_mode
                .contains(MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED)
        })
        .expect("armed");
    assert_eq!(hb.custom_mode, 20);
    // GUID_OPTIONS bit 3 (default config): thrust is thrust through the curve.
    l.steps(50, h + 0.03);
    assert!(l.local().vz < -0.5, "{:?}", l.local());
    assert_eq!(
        l.set_mode(FlightMode::Copter(CopterMode::Rtl)),
        MavResult::MAV_RESULT_FAILED
    );
    // LAND disarms on touchdown.
    assert_eq!(
        l.set_mode(FlightMode::Copter(CopterMode::Land)),
        MavResult::MAV_RESULT_ACCEPTED
    );
    let hb = l.heartbeat(Duration::from_secs(20), |h| {
        !h.base_mode
            .contains(MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED)
    });
    assert!(hb.is_some(), "LAND ends disarmed");
}

fn config_with(name: &str, edits: &[(&str, &str)]) -> String {
    let base = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/config/quadpilot.toml"
    ))
    .unwrap();
    let mut text = base;
    for (from, to) in edits {
        assert!(text.contains(from), "{from}");
        text = text.replace(from, to);
    }
    let path = std::path::PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join(format!("{name}.toml"));
    std::fs::write(&path, text).unwrap();
    path.to_string_lossy().into_owned()
}

#[test]
fn ardupilot_without_guid_options_bit_3_reads_thrust_as_climb_rate() {
    let cfg = config_with("guid0", &[("guid_options = 8", "guid_options = 0")]);
    let sitl = Sitl::start(
        "ardupilot_climb_rate",
        &["--profile", "ardupilot", "--config", &cfg],
    );
    assert!(sitl.banner.iter().any(|b| b.contains("climb rate")));
    let mut l = Link::new(&sitl.addr);
    l.heartbeat(WAIT, |_| true).expect("heartbeat");
    assert_eq!(
        l.set_mode(FlightMode::Copter(CopterMode::Guided)),
        MavResult::MAV_RESULT_ACCEPTED
    );
    assert_eq!(
        l.command(MavMessage::COMMAND_LONG(command::set_message_interval(
            LOCAL_POSITION_NED_DATA::ID,
            50.0,
            1,
            1
        ))),
        MavResult::MAV_RESULT_ACCEPTED
    );
    l.steps(150, 0.0);
    assert_eq!(l.arm(true, false), MavResult::MAV_RESULT_ACCEPTED);
    // 0.8 -> climb at (0.8 - 0.5) * 2 * 2.5 = 1.5 m/s.
    l.steps(150, 0.8);
    let p = l.local();
    assert!((p.vz + 1.5).abs() < 0.2, "climb rate {p:?}");
    // 0.5 holds altitude.
    l.steps(150, 0.5);
    assert!(l.local().vz.abs() < 0.15, "{:?}", l.local());
}

#[test]
fn lockstep_is_deterministic_with_faults() {
    let cfg = config_with(
        "determinism",
        &[(
            "lockstep_idle_timeout_s = 0.3",
            "lockstep_idle_timeout_s = 30.0",
        )],
    );
    let run = |name: &str, seed: &str| -> Vec<u8> {
        let log = std::path::PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join(format!("{name}.csv"));
        let log_s = log.to_string_lossy().into_owned();
        let mut sitl = Sitl::start(
            name,
            &[
                "--config",
                &cfg,
                "--seed",
                seed,
                "--truth-log",
                &log_s,
                "--duration-s",
                "4",
                "--fault",
                "sensor_noise=true",
                "--fault",
                "gust_n=1.5",
                "--fault",
                "gust_interval_s=0.5",
                "--fault",
                "loss_uplink=0.05",
            ],
        );
        let h = sitl.hover;
        let mut l = Link::new(&sitl.addr);
        l.heartbeat(WAIT, |_| true).expect("heartbeat");
        l.offboard_and_arm(FlightMode::Px4(Px4Mode::Offboard));
        for k in 0..400 {
            if l.t_ms >= 4000 {
                break;
            }
            let roll = if (100..120).contains(&k) { 0.5 } else { 0.0 };
            l.step((h + 0.02) as f32, [roll, 0.0, 0.1]);
        }
        assert_eq!(
            sitl.wait_exit(Duration::from_secs(10)),
            Some(0),
            "{}",
            sitl.stderr()
        );
        std::fs::read(&log).unwrap()
    };
    let a = run("det_a", "7");
    let b = run("det_b", "7");
    let c = run("det_c", "8");
    let rows = a.iter().filter(|&&c| c == b'\n').count();
    assert!(rows >= 200, "{rows} rows");
    assert!(a == b, "same seed, different truth logs");
    assert!(
        a != c,
        "another seed should change the flight (noise, gusts, loss)"
    );
}

#[test]
fn vicon_stream_matches_the_state_telemetry() {
    let rx = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
    rx.set_read_timeout(Some(Duration::from_millis(100)))
        .unwrap();
    let target = rx.local_addr().unwrap().to_string();
    let sitl = Sitl::start("vicon", &["--vicon", &target]);
    let h = sitl.hover;
    let mut l = Link::new(&sitl.addr);
    l.heartbeat(WAIT, |_| true).expect("heartbeat");
    l.offboard_and_arm(FlightMode::Px4(Px4Mode::Offboard));
    l.steps(60, h + 0.03);
    let p_ned = l.local();
    let mut last = None;
    let mut frames = Vec::new();
    let mut buf = [0u8; 2048];
    let end = Instant::now() + WAIT;
    while Instant::now() < end {
        match rx.recv(&mut buf) {
            Ok(n) => {
                let pkt = vicon::decode(&buf[..n]).expect("valid Vicon packet");
                frames.push(pkt.frame_number);
                last = Some(pkt);
            }
            Err(_) => {
                if last.is_some() {
                    break;
                }
            }
        }
    }
    let pkt = last.expect("Vicon packets");
    let obj = pkt.find("quadpilot").expect("object quadpilot");
    let (p, _q) = obj.pose_enu_flu(quadpilot::frames::MocapWorld::Zup);
    // z up in the mocap world = -z NED.
    assert!(
        (p.z + p_ned.z as f64).abs() < 0.05,
        "vicon {p:?} vs local {p_ned:?}"
    );
    assert!(p.z > 0.3);
    assert!(pkt.frame_number > 10);
    // 100 Hz frames, one packet per 20 ms lockstep step: the numbers count camera frames, so
    // they advance by two (the daemon times its derivatives by them).
    let steps: Vec<u32> = frames.windows(2).map(|w| w[1] - w[0]).collect();
    assert!(
        steps.len() > 20 && steps.iter().all(|d| *d == 2),
        "{steps:?}"
    );
}

#[test]
fn malformed_packets_are_counted_and_survived() {
    let sitl = Sitl::start("malformed", &[]);
    let sock = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
    for junk in [
        &[0xFDu8, 0x09, 0, 0, 1, 2, 3][..],
        &[0xFE, 0xFF, 1, 2][..],
        &[0u8; 300][..],
        b"GET / HTTP/1.0\r\n\r\n",
    ] {
        sock.send_to(junk, &sitl.addr).unwrap();
    }
    // A heartbeat frame with one payload byte flipped: bad checksum.
    let mut enc = quadpilot::link::codec::Encoder::new(1, 191);
    let mut frame = Vec::new();
    enc.encode_into(&modes::onboard_heartbeat(), &mut frame);
    frame[12] ^= 0x55;
    sock.send_to(&frame, &sitl.addr).unwrap();
    let mut l = Link::new(&sitl.addr);
    l.heartbeat(WAIT, |_| true).expect("still alive");
    let st = l.recv_until(
        WAIT,
        |m| matches!(m, MavMessage::SYS_STATUS(s) if s.errors_comm >= 5),
    );
    assert!(st.is_some(), "SYS_STATUS.errors_comm counts bad frames");
    assert!(sitl.stderr().contains("bad MAVLink frames"));
}

#[test]
fn realtime_clock_follows_the_wall_clock() {
    let sitl = Sitl::start("realtime", &["--realtime"]);
    let mut l = Link::new(&sitl.addr);
    assert!(sitl.banner.iter().any(|b| b.contains("clock realtime")));
    let first = match l.recv_until(WAIT, |m| matches!(m, MavMessage::ATTITUDE(_))) {
        Some(MavMessage::ATTITUDE(a)) => a.time_boot_ms,
        _ => panic!("no ATTITUDE"),
    };
    let t0 = Instant::now();
    std::thread::sleep(Duration::from_millis(1500));
    let mut last = first;
    let end = Instant::now() + Duration::from_millis(300);
    while Instant::now() < end {
        if let Some(MavMessage::ATTITUDE(a)) = l.recv_until(Duration::from_millis(50), |m| {
            matches!(m, MavMessage::ATTITUDE(_))
        }) {
            last = a.time_boot_ms;
        }
    }
    let wall = t0.elapsed().as_secs_f64() * 1000.0;
    let sim = (last - first) as f64;
    assert!(
        (sim - wall).abs() < 0.25 * wall,
        "sim {sim} ms vs wall {wall} ms"
    );
}

#[test]
fn faults_mismatch_motor_failure_and_delay() {
    let sitl = Sitl::start("mismatch", &["--fault", "mass_scale=1.2"]);
    assert!(
        (sitl.hover - 1.2 * 0.1731).abs() < 0.0015,
        "hover {}",
        sitl.hover
    );
    drop(sitl);

    // A weak motor 1 (front right) at hover throttle rolls/pitches the vehicle over.
    let sitl = Sitl::start(
        "motor",
        &[
            "--fault",
            "motor_failure=1",
            "--fault",
            "motor_failure_scale=0.05",
            "--fault",
            "motor_failure_at_s=2.0",
        ],
    );
    let h = sitl.hover;
    let mut l = Link::new(&sitl.addr);
    l.heartbeat(WAIT, |_| true).expect("heartbeat");
    l.offboard_and_arm(FlightMode::Px4(Px4Mode::Offboard));
    l.steps(40, h + 0.05);
    l.steps(30, h);
    let mut tilt = 0.0f32;
    for _ in 0..20 {
        l.step(h as f32, [0.0; 3]);
        let a = l.last_att.clone().expect("ATTITUDE");
        tilt = tilt.max(a.roll.abs().max(a.pitch.abs()));
    }
    assert!(tilt > 0.3, "tilt {tilt} rad after the motor failure");
    assert!(sitl.stderr().contains("fault: motor 1"));
    drop(sitl);

    // Downlink delay: state telemetry lags the lockstep clock by the delay.
    let sitl = Sitl::start("delay", &["--fault", "delay_downlink_s=0.1"]);
    let mut l = Link::new(&sitl.addr);
    l.heartbeat(WAIT, |_| true).expect("heartbeat");
    l.steps(30, 0.0);
    let clock = l.t_ms as u64;
    // ODOMETRY is in every lockstep burst, so the newest one is exactly the delay old.
    let latest = l.last_odom.clone().expect("ODOMETRY").time_usec / 1000;
    assert_eq!(
        clock - latest,
        100,
        "clock {clock} ms, newest state {latest} ms"
    );
}

/// How many of the messages in `log` since index `from` satisfy `pred`.
fn count_since(log: &[MavMessage], from: usize, pred: impl Fn(&MavMessage) -> bool) -> usize {
    log[from..].iter().filter(|m| pred(m)).count()
}

fn param_name(raw: &[u8; 16]) -> String {
    let end = raw.iter().position(|&b| b == 0).unwrap_or(16);
    String::from_utf8_lossy(&raw[..end]).into_owned()
}

fn param_id(name: &str) -> [u8; 16] {
    let mut id = [0u8; 16];
    id[..name.len()].copy_from_slice(name.as_bytes());
    id
}

impl Link {
    fn cmd(&mut self, command: MavCmd, p1: f32, p2: f32) -> MavResult {
        let mut p = [0.0f32; 7];
        p[0] = p1;
        p[1] = p2;
        self.command(command::command_long(command, p, 1, 1, 0))
    }

    fn param(&mut self, m: MavMessage, name: &str) -> Option<PARAM_VALUE_DATA> {
        self.send(&m);
        match self.recv_until(Duration::from_secs(2), |r| {
            matches!(r, MavMessage::PARAM_VALUE(v) if name.is_empty() || param_name(&v.param_id) == name)
        }) {
            Some(MavMessage::PARAM_VALUE(v)) => Some(v),
            _ => None,
        }
    }

    fn read_param(&mut self, name: &str, index: i16) -> Option<PARAM_VALUE_DATA> {
        let m = MavMessage::PARAM_REQUEST_READ(PARAM_REQUEST_READ_DATA {
            param_index: index,
            target_system: 1,
            target_component: 1,
            param_id: param_id(name).into(),
        });
        self.param(m, if index >= 0 { "" } else { name })
    }

    fn set_param(&mut self, name: &str, value: f32, ty: MavParamType) -> Option<PARAM_VALUE_DATA> {
        let m = MavMessage::PARAM_SET(PARAM_SET_DATA {
            param_value: value,
            target_system: 1,
            target_component: 1,
            param_id: param_id(name).into(),
            param_type: ty,
        });
        self.param(m, name)
    }
}

#[test]
#[allow(deprecated)] // GET_MESSAGE_INTERVAL: deprecated in the standard, PX4 still answers it
fn message_intervals_requests_and_timesync_in_lockstep() {
    let sitl = Sitl::start("intervals", &[]);
    let mut l = Link::new(&sitl.addr);
    l.heartbeat(WAIT, |_| true).expect("heartbeat");
    let lpn = |m: &MavMessage| matches!(m, MavMessage::LOCAL_POSITION_NED(_));
    let odom = |m: &MavMessage| matches!(m, MavMessage::ODOMETRY(_));
    let att = |m: &MavMessage| matches!(m, MavMessage::ATTITUDE(_));
    let clock = |m: &MavMessage| matches!(m, MavMessage::SYSTEM_TIME(_));
    // PX4's defaults in steps of 20 ms: LOCAL_POSITION_NED 30 Hz, ATTITUDE's 100 Hz capped at
    // every step, ODOMETRY in every burst until a client sets its interval.
    let from = l.log.len();
    l.steps(50, 0.0);
    let n = count_since(&l.log, from, lpn);
    assert!(
        (29..=31).contains(&n),
        "30 Hz LOCAL_POSITION_NED: {n} in 1 s"
    );
    assert_eq!(count_since(&l.log, from, att), 50);
    assert_eq!(count_since(&l.log, from, odom), 50);
    // 100 Hz requested: every step. Stopped: none. Default again: 30 Hz.
    let id = LOCAL_POSITION_NED_DATA::ID as f32;
    let set = MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL;
    assert_eq!(l.cmd(set, id, 10_000.0), MavResult::MAV_RESULT_ACCEPTED);
    let from = l.log.len();
    l.steps(50, 0.0);
    assert_eq!(count_since(&l.log, from, lpn), 50);
    assert_eq!(l.cmd(set, id, -1.0), MavResult::MAV_RESULT_ACCEPTED);
    let from = l.log.len();
    l.steps(50, 0.0);
    assert_eq!(count_since(&l.log, from, lpn), 0);
    assert_eq!(l.cmd(set, id, 0.0), MavResult::MAV_RESULT_ACCEPTED);
    let from = l.log.len();
    l.steps(50, 0.0);
    let n = count_since(&l.log, from, lpn);
    assert!((29..=31).contains(&n), "default rate again: {n}");
    // ODOMETRY asked for at 10 Hz: the request wins over the every-burst default.
    let odom_id = ODOMETRY_DATA::ID as f32;
    assert_eq!(
        l.cmd(set, odom_id, 100_000.0),
        MavResult::MAV_RESULT_ACCEPTED
    );
    let from = l.log.len();
    l.steps(50, 0.0);
    let n = count_since(&l.log, from, odom);
    assert!((9..=11).contains(&n), "10 Hz ODOMETRY: {n}");
    // SYSTEM_TIME stopped: still the end of every burst (the lockstep clock).
    let st = SYSTEM_TIME_DATA::ID as f32;
    assert_eq!(l.cmd(set, st, -1.0), MavResult::MAV_RESULT_ACCEPTED);
    let from = l.log.len();
    l.steps(20, 0.0);
    assert_eq!(count_since(&l.log, from, clock), 20);
    // GET_MESSAGE_INTERVAL reports what was set.
    let get = MavCmd::MAV_CMD_GET_MESSAGE_INTERVAL;
    assert_eq!(l.cmd(get, odom_id, 0.0), MavResult::MAV_RESULT_ACCEPTED);
    let mi = l.log.iter().rev().find_map(|m| match m {
        MavMessage::MESSAGE_INTERVAL(i) => Some(i.clone()),
        _ => None,
    });
    assert_eq!(
        mi.map(|i| (i.message_id, i.interval_us)),
        Some((ODOMETRY_DATA::ID as u16, 100_000))
    );
    // What PX4 refuses: HEARTBEAT's rate, and streams it does not have here -> FAILED.
    assert_eq!(
        l.cmd(set, HEARTBEAT_DATA::ID as f32, 100_000.0),
        MavResult::MAV_RESULT_FAILED
    );
    assert_eq!(
        l.cmd(set, GLOBAL_POSITION_INT_DATA::ID as f32, 100_000.0),
        MavResult::MAV_RESULT_FAILED
    );
    assert_eq!(l.cmd(set, f32::NAN, 1.0), MavResult::MAV_RESULT_FAILED);
    // REQUEST_MESSAGE: AUTOPILOT_VERSION and any streamed message once; others DENIED.
    let req = MavCmd::MAV_CMD_REQUEST_MESSAGE;
    let from = l.log.len();
    assert_eq!(
        l.cmd(req, AUTOPILOT_VERSION_DATA::ID as f32, 0.0),
        MavResult::MAV_RESULT_ACCEPTED
    );
    let caps = l.log[from..].iter().find_map(|m| match m {
        MavMessage::AUTOPILOT_VERSION(v) => Some(v.capabilities),
        _ => None,
    });
    let caps = caps.expect("AUTOPILOT_VERSION before the ACK");
    assert!(caps.contains(MavProtocolCapability::MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE));
    let from = l.log.len();
    assert_eq!(l.cmd(req, id, 0.0), MavResult::MAV_RESULT_ACCEPTED);
    assert_eq!(
        count_since(&l.log, from, lpn),
        1,
        "the stopped LOCAL_POSITION_NED, once"
    );
    for bad in [
        GLOBAL_POSITION_INT_DATA::ID as f32,
        -3.0,
        1e30,
        f32::INFINITY,
    ] {
        assert_eq!(l.cmd(req, bad, 0.0), MavResult::MAV_RESULT_DENIED, "{bad}");
    }
    // TIMESYNC: the emulator's own requests at 10 Hz with its time in ns; a request answered
    // with the emulator's time, ts1 echoed, addressed back.
    let from = l.log.len();
    l.steps(50, 0.0);
    let reqs: Vec<TIMESYNC_DATA> = l.log[from..]
        .iter()
        .filter_map(|m| match m {
            MavMessage::TIMESYNC(t) => Some(t.clone()),
            _ => None,
        })
        .collect();
    assert!((9..=11).contains(&reqs.len()), "{}", reqs.len());
    assert!(reqs.iter().all(|t| t.tc1 == 0 && t.ts1 % 1_000_000 == 0));
    l.send(&MavMessage::TIMESYNC(TIMESYNC_DATA {
        tc1: 0,
        ts1: 42,
        target_system: 1,
        target_component: 1,
    }));
    let now_ms = l.t_ms as i64;
    let a = l.recv_until(WAIT, |m| matches!(m, MavMessage::TIMESYNC(t) if t.tc1 != 0));
    let Some(MavMessage::TIMESYNC(a)) = a else {
        panic!("no TIMESYNC answer")
    };
    assert_eq!((a.ts1, a.target_system, a.target_component), (42, 1, 191));
    assert_eq!(
        a.tc1,
        now_ms * 1_000_000,
        "lockstep: simulated time stands between steps"
    );
    assert!(!sitl.stderr().contains("panicked"));
}

#[test]
fn parameters_read_list_and_set_change_the_failsafe() {
    let sitl = Sitl::start("params", &[]);
    let h = sitl.hover;
    let mut l = Link::new(&sitl.addr);
    l.heartbeat(WAIT, |_| true).expect("heartbeat");
    let real = MavParamType::MAV_PARAM_TYPE_REAL32;
    let int = MavParamType::MAV_PARAM_TYPE_INT32;
    let v = l.read_param("COM_OF_LOSS_T", -1).expect("COM_OF_LOSS_T");
    assert_eq!((v.param_value, v.param_type), (1.0, real));
    let by_index = l.read_param("", v.param_index as i16).expect("by index");
    assert_eq!(&by_index.param_id[..], &v.param_id[..]);
    let v = l.read_param("COM_OBL_RC_ACT", -1).expect("COM_OBL_RC_ACT");
    assert_eq!(v.param_type, int);
    assert_eq!(v.param_value.to_bits(), 4, "Land, INT32 bytewise");
    let v = l.read_param("MPC_THR_HOVER", -1).expect("MPC_THR_HOVER");
    // The banner prints the hover throttle with 3 decimals.
    assert!(
        (v.param_value as f64 - h).abs() <= 5e-4,
        "{} vs {h}",
        v.param_value
    );
    // The whole list: param_count values, each index once.
    l.send(&MavMessage::PARAM_REQUEST_LIST(PARAM_REQUEST_LIST_DATA {
        target_system: 1,
        target_component: 1,
    }));
    let mut seen = std::collections::BTreeSet::new();
    let mut count = 0;
    while let Some(MavMessage::PARAM_VALUE(p)) = l.recv_until(Duration::from_secs(1), |m| {
        matches!(m, MavMessage::PARAM_VALUE(_))
    }) {
        count = p.param_count;
        seen.insert(p.param_index);
        if seen.len() == count as usize {
            break;
        }
    }
    assert!(
        count >= 6 && seen.len() == count as usize,
        "{seen:?} of {count}"
    );
    // Unknown parameters: PX4's STATUSTEXT, no PARAM_VALUE.
    assert!(l.read_param("NO_SUCH_PARAM", -1).is_none());
    assert!(
        l.has_text("[pm] unknown param: NO_SUCH_PARAM", WAIT),
        "{:?}",
        l.texts
    );
    assert!(l.read_param("", 999).is_none());
    assert!(l.has_text("[pm] unknown param ID: 999", WAIT));
    // A value it cannot fly is not taken: the answer carries the value in force.
    let v = l.set_param("COM_OF_LOSS_T", -2.0, real).expect("answered");
    assert_eq!(v.param_value, 1.0);
    // Hold on loss after 0.5 s: both take, and the flight shows it.
    let v = l.set_param("COM_OF_LOSS_T", 0.5, real).expect("answered");
    assert_eq!(v.param_value, 0.5);
    let v = l
        .set_param("COM_OBL_RC_ACT", f32::from_bits(5), int)
        .expect("answered");
    assert_eq!(v.param_value.to_bits(), 5);
    l.offboard_and_arm(FlightMode::Px4(Px4Mode::Offboard));
    l.steps(50, h + 0.03);
    l.steps(30, h);
    let stopped = l.t_ms;
    assert!(
        l.has_text(
            "No offboard signal, failsafe: Hold",
            Duration::from_secs(10)
        ),
        "{:?}",
        l.texts
    );
    let hb = l
        .heartbeat(WAIT, |h| px4(h) == Px4Mode::AutoLoiter)
        .expect("AUTO.LOITER");
    assert_eq!(hb.system_status, MavState::MAV_STATE_CRITICAL);
    // The failsafe came after 0.5 s of simulated time, not the default 1 s.
    let mut clock_ms = 0;
    let mut fs_ms = None;
    for m in &l.log {
        match m {
            MavMessage::SYSTEM_TIME(s) => clock_ms = s.time_boot_ms,
            MavMessage::STATUSTEXT(t) if status::statustext_str(t).contains("failsafe") => {
                fs_ms.get_or_insert(clock_ms);
            }
            _ => {}
        }
    }
    let after = fs_ms.expect("failsafe text") as i64 - stopped as i64;
    assert!(
        (400..=700).contains(&after),
        "failsafe {after} ms after the stream stopped"
    );
    assert!(sitl.stderr().contains("PARAM COM_OF_LOSS_T"), "logged");
}

/// `--rate-loop px4`: PX4's rate gains are parameters of the emulated PX4 (REAL32, PX4's
/// defaults; IMU_GYRO_RATEMAX INT32), a PARAM_SET takes within PX4's ranges and types, and the
/// banner names the loop flown.
#[test]
fn px4_rate_gains_are_parameters_of_the_emulated_px4() {
    let sitl = Sitl::start("rate_pid", &["--rate-loop", "px4"]);
    let mut l = Link::new(&sitl.addr);
    l.heartbeat(WAIT, |_| true).expect("heartbeat");
    let real = MavParamType::MAV_PARAM_TYPE_REAL32;
    for (name, want) in [
        ("MC_ROLLRATE_P", 0.15),
        ("MC_ROLLRATE_D", 0.003),
        ("MC_YAWRATE_I", 0.1),
        ("IMU_GYRO_CUTOFF", 40.0),
    ] {
        let v = l.read_param(name, -1).unwrap_or_else(|| panic!("{name}"));
        assert_eq!((v.param_value, v.param_type), (want as f32, real), "{name}");
    }
    let v = l.set_param("MC_ROLLRATE_K", 0.5, real).expect("answered");
    assert_eq!(v.param_value, 0.5);
    let v = l.set_param("MC_ROLLRATE_P", 9.0, real).expect("answered");
    assert_eq!(v.param_value, 0.15, "outside PX4's range: not taken");
    // IMU_GYRO_RATEMAX, the rate the PID runs at: INT32 as in PX4, bytewise.
    let int = MavParamType::MAV_PARAM_TYPE_INT32;
    let v = l
        .read_param("IMU_GYRO_RATEMAX", -1)
        .expect("IMU_GYRO_RATEMAX");
    assert_eq!((v.param_value.to_bits(), v.param_type), (400, int));
    let v = l
        .set_param("IMU_GYRO_RATEMAX", f32::from_bits(250), int)
        .expect("answered");
    assert_eq!(v.param_value.to_bits(), 250, "SIH's rate, taken");
    let v = l
        .set_param("IMU_GYRO_RATEMAX", f32::from_bits(9000), int)
        .expect("answered");
    assert_eq!(
        v.param_value.to_bits(),
        250,
        "above PX4's 8000 Hz: not taken"
    );
    let banner = sitl.banner.join("\n");
    assert!(
        banner.contains("rate loop: PX4 PID, MC_ROLLRATE_P 0.15")
            && banner.contains("IMU_GYRO_RATEMAX 400 Hz"),
        "{banner}"
    );
}
