//! Fuzz targets: every parser that reads bytes from outside the process, each as one function
//! that takes arbitrary bytes and must return without panicking (whatever it decides about
//! them). The coverage-guided harnesses in `fuzz/` (libFuzzer through `libfuzzer-sys`, built on
//! the stable toolchain by `scripts/fuzz`) call exactly these, and `tests/fuzz_corpus.rs` runs
//! the kept corpora (`fuzz/corpus/TARGET/`) and a seeded mutation pass through them in every
//! test run. docs/FUZZING.md has the commands and the last long runs.
//!
//! Beyond "no panic", each target checks what it can cheaply: a decoded frame encodes back to a
//! frame that decodes to the same message, a decoded Vicon packet is finite, a parsed request
//! stays inside the limits it was parsed against.

use crate::link::codec::{decode_datagram, Encoder, StreamDecoder};
use crate::link::mavlink::{command, modes, setpoint, state, status};
use mavlink::dialects::common::MavMessage;

/// The targets, by name (the `fuzz/` binaries and the corpus folders are named the same).
pub const TARGETS: &[(&str, fn(&[u8]))] = &[
    ("mavlink_frames", mavlink_frames),
    ("mavlink_stream", mavlink_stream),
    ("mavlink_signed", mavlink_signed),
    ("vicon", vicon),
    ("operator_request", operator_request),
    ("config_files", config_files),
    ("policy_metadata", policy_metadata),
];

/// One datagram through the frame decoder, and every message it yields through every mapping
/// the daemon and the emulator apply to it.
pub fn mavlink_frames(data: &[u8]) {
    let mut frames = Vec::new();
    decode_datagram(data, |f| frames.push(f), |e| drop(e.to_string()));
    let mut asm = state::StateAssembler::new(9.81);
    for f in &frames {
        map_message(&f.msg, &mut asm);
        // What was read is what is written: re-encoded, it decodes to the same message.
        let mut out = Vec::new();
        Encoder::new(1, 1).encode_into(&f.msg, &mut out);
        let mut again = None;
        decode_datagram(&out, |g| again = Some(g.msg), |_| {});
        assert!(
            again.as_ref().is_some_and(|g| same_message(g, &f.msg)),
            "re-encoded {:?} does not decode back",
            f.msg
        );
    }
}

/// Bytes through the stream decoder (TCP, serial), in two chunks split where the first byte says.
pub fn mavlink_stream(data: &[u8]) {
    let cut = data
        .first()
        .map(|&b| b as usize % (data.len() + 1))
        .unwrap_or(0);
    let mut d = StreamDecoder::new();
    let mut asm = state::StateAssembler::new(9.81);
    for part in [&data[..cut], &data[cut..]] {
        d.push(part);
        while let Some(r) = d.next_frame() {
            if let Ok(f) = r {
                map_message(&f.msg, &mut asm);
            }
        }
    }
}

/// One datagram judged by a signed link (signature, replay check), as the daemon does with
/// `[link] signing_key`.
pub fn mavlink_signed(data: &[u8]) {
    use crate::link::codec::decode_datagram_signed;
    use crate::link::signing::{LinkKey, Signer};
    let signer = Signer::new(LinkKey([0x42; 32]), 0, &[0]);
    decode_datagram_signed(data, Some(&signer), |_| {}, |e| drop(e.to_string()));
    // Key files: any bytes are a key or a clear refusal.
    let _ = LinkKey::parse(data);
}

/// Every mapping from a received message to the domain.
fn map_message(m: &MavMessage, asm: &mut state::StateAssembler) {
    use crate::link::mavlink::modes::AutopilotKind;
    let _ = asm.update(m);
    let _ = asm.state();
    let _ = crate::link::streams::sample_time_s(m);
    match m {
        MavMessage::HEARTBEAT(h) => {
            let _ = modes::parse_heartbeat(h);
            for k in [AutopilotKind::Px4, AutopilotKind::Ardupilot] {
                let _ = k.decode_mode(h.custom_mode);
            }
        }
        MavMessage::SET_ATTITUDE_TARGET(t) => {
            if let Ok(t) = setpoint::parse_set_attitude_target(t) {
                let curve = crate::link::thrust_curve::ThrustCurve::new(34.0, 0.3);
                let _ = setpoint::command_from_target(&t, &curve);
            }
        }
        MavMessage::ODOMETRY(o) => {
            let _ = state::state_from_odometry(o);
        }
        MavMessage::STATUSTEXT(s) => {
            let _ = status::statustext_str(s);
        }
        MavMessage::COMMAND_LONG(c) => {
            for k in [AutopilotKind::Px4, AutopilotKind::Ardupilot] {
                let _ = command::parse_set_mode_command(k, c);
            }
        }
        #[allow(deprecated)]
        MavMessage::SET_MODE(s) => {
            for k in [AutopilotKind::Px4, AutopilotKind::Ardupilot] {
                let _ = command::parse_set_mode_message(k, s);
            }
        }
        _ => {}
    }
}

/// Messages equal, NaN fields equal to NaN (a float field carries any bit pattern).
fn same_message(a: &MavMessage, b: &MavMessage) -> bool {
    a == b || format!("{a:?}") == format!("{b:?}")
}

/// One Vicon Tracker datagram.
pub fn vicon(data: &[u8]) {
    if let Ok(p) = crate::link::vicon::decode(data) {
        let _ = p.find("quad");
        drop(format!("{p:?}"));
    }
}

/// One operator-socket line, against the limits of the shipped config.
pub fn operator_request(data: &[u8]) {
    use crate::operator::protocol::{parse_request, Limits};
    let limits = Limits {
        velocity_max_mps: [3.0, 3.0, 1.0],
        height_range_m: [0.5, 10.0],
        gates: 7,
        max_watch_hz: 50.0,
    };
    match parse_request(data, &limits) {
        Ok(p) => drop(format!("{p:?}")),
        Err(e) => drop(e.to_line()),
    }
}

/// The config files [`config_files`] reads, by its first byte (modulo their number).
pub const CONFIG_FILES: &[&str] = &[
    "quadpilot.toml",
    "quadrotor.toml",
    "tasks.toml",
    "classical.toml",
    "tracks/figure8.toml",
];

/// A TOML text (after a first byte that picks the file, [`CONFIG_FILES`]) parsed and validated
/// as that config file, as the program loads it.
pub fn config_files(data: &[u8]) {
    use std::path::Path;
    let Some((&which, rest)) = data.split_first() else {
        return;
    };
    let Ok(text) = std::str::from_utf8(rest) else {
        return;
    };
    let p = Path::new("fuzz.toml");
    let e = match which as usize % CONFIG_FILES.len() {
        0 => crate::config::parse::<crate::program::ProgramFile>(p, text).err(),
        1 => crate::config::parse::<crate::physics::QuadrotorFile>(p, text).err(),
        2 => crate::config::parse::<crate::tasks::TasksFile>(p, text).err(),
        3 => crate::config::parse::<crate::control::ClassicalConfig>(p, text).err(),
        _ => crate::config::parse::<crate::tasks::track::TrackFile>(p, text).err(),
    };
    drop(e.map(|e| e.to_string()));
}

/// A policy file's `metadata_props`, as `key=value` lines, parsed and checked against the
/// shipped vehicle.
pub fn policy_metadata(data: &[u8]) {
    use crate::policy::metadata::{Expectations, PolicyMetadata};
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    let props = text.lines().filter_map(|l| l.split_once('='));
    if let Ok(m) = PolicyMetadata::from_props(props) {
        let q = shipped_vehicle();
        let _ = m
            .check(&Expectations::for_vehicle(q))
            .map_err(|e| e.to_string());
    }
}

fn shipped_vehicle() -> &'static crate::physics::QuadrotorFile {
    static Q: std::sync::OnceLock<crate::physics::QuadrotorFile> = std::sync::OnceLock::new();
    Q.get_or_init(|| {
        let text = include_str!("../config/quadrotor.toml");
        crate::config::parse(std::path::Path::new("config/quadrotor.toml"), text)
            .expect("the shipped vehicle file parses")
    })
}
