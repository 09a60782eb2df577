//! How fast lockstep SITL runs with a controller that answers instantly: simulated seconds per
//! wall second over real loopback UDP. One iteration is one simulated second (50 control
//! periods): 50 times, send a SET_ATTITUDE_TARGET and read the burst up to its SYSTEM_TIME.
//! The emulator is the real server (`quadpilot::sitl::server`), in this process on its own
//! thread; the client is a plain UDP socket with quadpilot's codec.

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use mavlink::dialects::common::{MavMessage, MavResult};
use quadpilot::link::codec::{decode_datagram, Encoder};
use quadpilot::link::mavlink::modes::{FlightMode, Px4Mode};
use quadpilot::link::mavlink::{command, setpoint};
use quadpilot::physics::{Command, QuadrotorFile};
use quadpilot::program::ProgramFile;
use quadpilot::sitl::core::SitlCore;
use quadpilot::sitl::server::Server;
use quadpilot::sitl::signing::EmulatorSigning;
use std::net::UdpSocket;
use std::time::{Duration, Instant};

struct Client {
    sock: UdpSocket,
    enc: Encoder,
    buf: Vec<u8>,
    rx: Vec<u8>,
    t_ms: u32,
}

impl Client {
    fn send(&mut self, m: &MavMessage) {
        self.buf.clear();
        self.enc.encode_into(m, &mut self.buf);
        self.sock.send(&self.buf).expect("send");
    }

    /// Read until `pred` matches a message.
    fn until(&mut self, mut pred: impl FnMut(&MavMessage) -> bool) -> MavMessage {
        let end = Instant::now() + Duration::from_secs(5);
        loop {
            assert!(Instant::now() < end, "sitl stopped answering");
            let Ok(n) = self.sock.recv(&mut self.rx) else {
                continue;
            };
            let mut hit = None;
            decode_datagram(
                &self.rx[..n],
                |f| {
                    if let MavMessage::SYSTEM_TIME(s) = &f.msg {
                        self.t_ms = s.time_boot_ms;
                    }
                    if hit.is_none() && pred(&f.msg) {
                        hit = Some(f.msg);
                    }
                },
                |_| {},
            );
            if let Some(m) = hit {
                return m;
            }
        }
    }

    fn step(&mut self, sp: &MavMessage) {
        let before = self.t_ms;
        self.send(sp);
        self.until(|m| matches!(m, MavMessage::SYSTEM_TIME(s) if s.time_boot_ms > before));
    }

    fn command(&mut self, m: &MavMessage) -> MavResult {
        self.send(m);
        match self.until(|m| matches!(m, MavMessage::COMMAND_ACK(_))) {
            MavMessage::COMMAND_ACK(a) => a.result,
            _ => unreachable!(),
        }
    }
}

fn lockstep(c: &mut Criterion) {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
    let program = ProgramFile::load(&root.join("config/quadpilot.toml")).expect("config");
    let vehicle = QuadrotorFile::load(&root.join("config/quadrotor.toml")).expect("vehicle");
    let mut cfg = program.sitl;
    cfg.vicon.rate_hz = 0.0;
    cfg.lockstep_idle_timeout_s = 60.0;
    let signing = EmulatorSigning::new(cfg.profile, None);
    let core = SitlCore::new(cfg, &vehicle);
    let hover = core.hover_throttle;
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        let rt = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .expect("runtime");
        rt.block_on(async move {
            let server = Server::bind(
                core,
                "127.0.0.1:0".parse().unwrap(),
                vec![],
                None,
                None,
                signing,
            )
            .await
            .expect("bind");
            tx.send(server.local_addr().unwrap()).unwrap();
            let _ = server.run().await;
        });
    });
    let addr = rx.recv().expect("server address");
    let sock = UdpSocket::bind("127.0.0.1:0").unwrap();
    sock.connect(addr).unwrap();
    sock.set_read_timeout(Some(Duration::from_millis(200)))
        .unwrap();
    let mut cl = Client {
        sock,
        enc: Encoder::new(1, 191),
        buf: Vec::new(),
        rx: vec![0u8; 65536],
        t_ms: 0,
    };
    let curve = quadpilot::link::thrust_curve::ThrustCurve::from_hover(
        vehicle.params().hover_thrust(),
        hover,
        0.0,
    );
    let sp = |k: f64| {
        setpoint::set_attitude_target_rates(
            &Command {
                thrust: curve.thrust(hover + k),
                rates: [0.0; 3],
            },
            &curve,
            1,
            1,
            0,
        )
    };
    let idle = sp(-hover);
    for _ in 0..60 {
        cl.step(&idle);
    }
    let mode = command::set_mode_command(FlightMode::Px4(Px4Mode::Offboard), 1, 1);
    assert_eq!(cl.command(&mode), MavResult::MAV_RESULT_ACCEPTED);
    cl.step(&idle);
    assert_eq!(
        cl.command(&command::arm_disarm(true, false, 1, 1)),
        MavResult::MAV_RESULT_ACCEPTED
    );
    let fly = sp(0.005);

    let mut g = c.benchmark_group("sitl_lockstep");
    g.throughput(Throughput::Elements(50));
    g.sample_size(20);
    g.bench_function("one_simulated_second_over_udp", |b| {
        b.iter(|| {
            for _ in 0..50 {
                cl.step(&fly);
            }
        })
    });
    g.finish();

    // The figure the issue asks for, measured the same way outside criterion's statistics.
    let t0 = Instant::now();
    let sim0 = cl.t_ms;
    for _ in 0..1000 {
        cl.step(&fly);
    }
    let wall = t0.elapsed().as_secs_f64();
    let sim = (cl.t_ms - sim0) as f64 / 1000.0;
    println!(
        "lockstep: {sim:.1} simulated s in {wall:.3} wall s = {:.0} simulated seconds per wall \
         second ({:.0} steps/s, {:.1} us per step)",
        sim / wall,
        1000.0 / wall,
        wall / 1000.0 * 1e6
    );
}

criterion_group!(benches, lockstep);
criterion_main!(benches);
