//! The short fuzz pass of every test run (issue 18): each target of `quadpilot::fuzz` runs on
//! every input of its kept corpus (`fuzz/corpus/TARGET/`, grown by the coverage-guided runs of
//! `scripts/fuzz`), then on seeded mutations of them (bit flips, byte changes, inserts, cuts,
//! splices): none may panic. The long coverage-guided runs and their figures are in
//! docs/FUZZING.md.
//!
//! `write_seed_corpus` (ignored; run by hand) writes the seed inputs the corpora started from:
//! frames of every message the daemon and the emulator exchange, signed and unsigned, Vicon
//! datagrams, operator requests, the shipped config files, the shipped policy's metadata.

use std::path::{Path, PathBuf};
use std::time::Instant;

fn corpus_dir(target: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("fuzz/corpus")
        .join(target)
}

fn corpus(target: &str) -> Vec<Vec<u8>> {
    let mut files: Vec<PathBuf> = std::fs::read_dir(corpus_dir(target))
        .unwrap_or_else(|e| panic!("fuzz/corpus/{target}: {e}"))
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.is_file())
        .collect();
    files.sort();
    files.iter().map(|p| std::fs::read(p).unwrap()).collect()
}

/// xorshift64*: the mutation pass is the same on every run.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_f491_4f6c_dd1d)
    }
    fn below(&mut self, n: usize) -> usize {
        (self.next() % n.max(1) as u64) as usize
    }
}

fn mutate(rng: &mut Rng, input: &[u8], other: &[u8]) -> Vec<u8> {
    let mut v = input.to_vec();
    for _ in 0..1 + rng.below(4) {
        match rng.below(6) {
            0 if !v.is_empty() => {
                let i = rng.below(v.len());
                v[i] ^= 1 << rng.below(8);
            }
            1 if !v.is_empty() => {
                let i = rng.below(v.len());
                v[i] = [0, 0xff, 0x7f, 0x80, 0xfd, 0xfe][rng.below(6)];
            }
            2 => {
                let i = rng.below(v.len() + 1);
                v.insert(i, rng.next() as u8);
            }
            3 if !v.is_empty() => {
                let i = rng.below(v.len());
                v.truncate(i);
            }
            4 if !other.is_empty() => {
                let (a, b) = (rng.below(other.len()), rng.below(other.len()));
                let (a, b) = (a.min(b), a.max(b));
                let i = rng.below(v.len() + 1);
                v.splice(i..i, other[a..b].iter().copied());
            }
            _ if v.len() > 1 => {
                let i = rng.below(v.len() - 1);
                v.swap(i, i + 1);
            }
            _ => v.push(rng.next() as u8),
        }
    }
    v
}

#[test]
fn every_fuzz_target_survives_its_corpus_and_mutations_of_it() {
    let mut total = 0u64;
    for (name, target) in quadpilot::fuzz::TARGETS {
        let inputs = corpus(name);
        assert!(!inputs.is_empty(), "fuzz/corpus/{name} is empty");
        let t0 = Instant::now();
        for i in &inputs {
            target(i);
        }
        // Under a second per target on this 2-core machine.
        let per_target = match *name {
            "config_files" => 20_000,
            "policy_metadata" | "mavlink_stream" | "mavlink_signed" | "mavlink_frames" => 40_000,
            _ => 200_000,
        };
        let mut rng = Rng(0x9e37_79b9_7f4a_7c15 ^ name.len() as u64);
        for k in 0..per_target {
            let a = &inputs[k % inputs.len()];
            let b = &inputs[rng.below(inputs.len())];
            target(&mutate(&mut rng, a, b));
        }
        total += (inputs.len() + per_target) as u64;
        println!(
            "{name}: {} corpus inputs + {per_target} mutations in {:.2} s",
            inputs.len(),
            t0.elapsed().as_secs_f64()
        );
    }
    println!("{total} executions, no panic");
}

#[test]
#[ignore = "writes fuzz/corpus/*/seed-*; run by hand when a parser gains a format"]
fn write_seed_corpus() {
    use mavlink::dialects::common::*;
    use quadpilot::link::codec::Encoder;
    use quadpilot::link::mavlink::{command, modes, setpoint, state, status};
    use quadpilot::link::signing::{LinkKey, Signer};
    use quadpilot::physics::QuadState;
    let put = |target: &str, name: &str, bytes: &[u8]| {
        let d = corpus_dir(target);
        std::fs::create_dir_all(&d).unwrap();
        std::fs::write(d.join(format!("seed-{name}")), bytes).unwrap();
    };
    let mut s = QuadState::at_rest(nalgebra::Vector3::new(1.0, -2.0, 3.0));
    s.v = nalgebra::Vector3::new(0.5, 0.1, -0.2);
    s.omega = nalgebra::Vector3::new(0.3, -0.1, 0.05);
    let mut msgs: Vec<(&str, MavMessage)> = vec![
        (
            "heartbeat-px4",
            modes::heartbeat(
                modes::FlightMode::Px4(modes::Px4Mode::Offboard),
                true,
                MavState::MAV_STATE_ACTIVE,
            ),
        ),
        ("heartbeat-onboard", modes::onboard_heartbeat()),
        (
            "odometry",
            state::odometry(&s, 123_456, MavEstimatorType::MAV_ESTIMATOR_TYPE_VIO),
        ),
        ("local-position-ned", state::local_position_ned(&s, 1234)),
        ("attitude-quaternion", state::attitude_quaternion(&s, 1234)),
        ("attitude", state::attitude(&s, 1234)),
        ("highres-imu", state::highres_imu(&s, 9.81, 99)),
        (
            "set-attitude-target",
            setpoint::set_attitude_target(0.2, [0.1, 0.2, 0.3], 1, 1, 5),
        ),
        ("arm", command::arm_disarm(true, false, 1, 1)),
        (
            "set-mode",
            command::set_mode_command(modes::FlightMode::Px4(modes::Px4Mode::Offboard), 1, 1),
        ),
        (
            "ack",
            command::command_ack(
                MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
                MavResult::MAV_RESULT_IN_PROGRESS,
                1,
                191,
            ),
        ),
        ("timesync", status::timesync(0, 42, 1, 1)),
        ("system-time", status::system_time(1234)),
        (
            "extended-sys-state",
            status::extended_sys_state(MavLandedState::MAV_LANDED_STATE_IN_AIR),
        ),
        (
            "set-message-interval",
            MavMessage::COMMAND_LONG(command::set_message_interval(32, 50.0, 1, 1)),
        ),
    ];
    for (i, t) in status::statustext(MavSeverity::MAV_SEVERITY_WARNING, "PreArm: a long text that is cut into several STATUSTEXT chunks because it is longer than fifty bytes", 7).into_iter().enumerate() {
        msgs.push(if i == 0 { ("statustext-1", t) } else { ("statustext-2", t) });
    }
    let signer = std::sync::Arc::new(Signer::new(LinkKey([0x42; 32]), 0, &[]));
    let mut all = Vec::new();
    for (name, m) in &msgs {
        let mut plain = Vec::new();
        Encoder::new(1, 1).encode_into(m, &mut plain);
        put("mavlink_frames", name, &plain);
        put("mavlink_stream", name, &plain);
        let mut signed = Vec::new();
        Encoder::new(1, 1)
            .with_signer(signer.clone())
            .encode_into(m, &mut signed);
        put("mavlink_signed", name, &signed);
        put("mavlink_signed", &format!("{name}-unsigned"), &plain);
        all.extend_from_slice(&plain);
    }
    // Several frames in one datagram, as PX4 packs them; and a MAVLink 1 frame.
    put("mavlink_frames", "burst", &all);
    put("mavlink_stream", "burst", &all);
    let mut v1 = Vec::new();
    mavlink::write_versioned_msg(
        &mut v1,
        mavlink::MavlinkVersion::V1,
        mavlink::MavHeader {
            system_id: 1,
            component_id: 1,
            sequence: 3,
        },
        &msgs[0].1,
    )
    .unwrap();
    put("mavlink_frames", "v1-heartbeat", &v1);
    put(
        "mavlink_signed",
        "key-hex",
        format!("{}\n", "a7".repeat(32)).as_bytes(),
    );

    let objs = [
        quadpilot::link::vicon::ViconObject {
            name: "quad".into(),
            translation_mm: [1000.0, -250.0, 1500.0],
            rotation_xyz: [0.1, -0.2, 1.5],
        },
        quadpilot::link::vicon::ViconObject {
            name: "wand".into(),
            translation_mm: [0.0, 0.0, 0.0],
            rotation_xyz: [0.0, 0.0, 0.0],
        },
    ];
    let mut out = Vec::new();
    quadpilot::link::vicon::encode(42, &objs, &mut out).unwrap();
    put("vicon", "two-objects", &out);
    quadpilot::link::vicon::encode(7, &objs[..1], &mut out).unwrap();
    put("vicon", "one-object", &out);

    for (i, line) in [
        r#"{"cmd":"status"}"#,
        r#"{"cmd":"task","task":"racing","id":3}"#,
        r#"{"cmd":"vel","v":[1.0,0.5,-0.2],"reason":"test"}"#,
        r#"{"cmd":"height","z":2.5}"#,
        r#"{"cmd":"race","gate":2}"#,
        r#"{"cmd":"watch","hz":10}"#,
        r#"{"cmd":"kill"}"#,
        r#"{"cmd":"hover"}"#,
        r#"{"cmd":"land"}"#,
        r#"{"cmd":"resume"}"#,
    ]
    .iter()
    .enumerate()
    {
        put("operator_request", &format!("{i}"), line.as_bytes());
    }

    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    for (i, f) in quadpilot::fuzz::CONFIG_FILES.iter().enumerate() {
        let mut bytes = vec![i as u8];
        bytes.extend(std::fs::read(root.join("config").join(f)).unwrap());
        put("config_files", &f.replace('/', "-"), &bytes);
    }

    let q = quadpilot::physics::QuadrotorFile::load(&root.join("config/quadrotor.toml")).unwrap();
    let p = quadpilot::policy::OnnxPolicy::load(
        &root.join("policies/mtrl.onnx"),
        &quadpilot::policy::metadata::Expectations::for_vehicle(&q),
    )
    .unwrap();
    let props: String = p
        .metadata()
        .to_props()
        .iter()
        .map(|(k, v)| format!("{k}={v}\n"))
        .collect();
    put("policy_metadata", "shipped", props.as_bytes());
}
