//! The SITL regression suite in CI (issue 9): every file in `sitl/scenarios/` flown through the
//! library's scenario runner — `quadpilot sitl` and `quadpilot fly` as real processes over UDP
//! on loopback, in lockstep — and judged by its own thresholds; plus proof that the checks are
//! live (an impossible threshold fails, saying by how much and where the logs are).
//!
//! Output goes to `target/tmp/scenarios/NAME/` (flight log, plot, truth log, process output,
//! the run's config and its verdict), kept after the run for a look.

use quadpilot::scenario::{self, RunOptions};
use std::path::PathBuf;
use std::time::Instant;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn options(sub: &str) -> RunOptions {
    RunOptions {
        exe: PathBuf::from(env!("CARGO_BIN_EXE_quadpilot")),
        out: PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join(sub),
        plot: true,
    }
}

/// The scenarios the issue asks for, by file name; each must exist.
const REQUIRED: &[&str] = &[
    "hover",
    "stabilize-20mps",
    "track-random",
    "racing-figure8",
    "racing-circuit",
    "mode-switching",
    "state-loss",
    "link-loss",
    "daemon-killed",
    "geofence",
    "wrong-vehicle-policy",
    "packet-loss",
    "mass-mismatch",
    // Trust on the wire (issue 18).
    "state-glitch",
    "spoofed-frames",
    "signed-link",
    "idle-clients",
];

#[test]
fn every_scenario_passes() {
    let files = scenario::expand(&[root().join("sitl/scenarios")]).unwrap();
    let names: Vec<String> = files
        .iter()
        .map(|f| f.file_stem().unwrap().to_string_lossy().into_owned())
        .collect();
    for r in REQUIRED {
        assert!(
            names.iter().any(|n| n == r),
            "sitl/scenarios/{r}.toml is missing"
        );
    }
    let opts = options("scenarios");
    let start = Instant::now();
    let mut failed = Vec::new();
    for f in &files {
        let s = scenario::load(f).unwrap_or_else(|e| panic!("{e}"));
        let r = scenario::run(&s, &opts).unwrap_or_else(|e| panic!("{}: {e:#}", f.display()));
        eprint!("{}", r.describe());
        if !r.passed() {
            failed.push(r.describe());
        }
    }
    eprintln!(
        "{} scenarios in {:.1} s wall",
        files.len(),
        start.elapsed().as_secs_f64()
    );
    assert!(
        failed.is_empty(),
        "failed scenarios:\n{}",
        failed.join("\n")
    );
}

#[test]
fn an_impossible_threshold_fails_and_says_by_how_much_and_where() {
    let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("scenario-files");
    std::fs::create_dir_all(&dir).unwrap();
    let file = dir.join("impossible-hover.toml");
    std::fs::write(
        &file,
        r#"
description = "a short hover that must hold its height to a micrometre (it cannot)"
controller = "classical"
[flight]
task = "stabilize"
duration_s = 3.0
[program.fly]
stabilize_entry_s = 0.0
[sitl.faults]
sensor_noise = true
[expect]
outcome = "clean"
[thresholds]
hover_height_error_max_m = { max = 0.000001 }
landed_disarmed = true
"#,
    )
    .unwrap();
    let s = scenario::load(&file).unwrap();
    let r = scenario::run(&s, &options("scenario-checks")).unwrap();
    let text = r.describe();
    eprint!("{text}");
    assert!(!r.passed(), "{text}");
    let failed = r.failed();
    assert_eq!(failed.len(), 1, "only the impossible bound fails:\n{text}");
    assert_eq!(failed[0].name, "hover_height_error_max_m");
    assert!(failed[0].detail.contains("over by"), "{text}");
    assert!(text.starts_with("FAIL impossible-hover"), "{text}");
    assert!(
        text.contains(&r.out_dir.display().to_string()) && text.contains("flight.png"),
        "{text}"
    );
    assert!(r.out_dir.join("flight.png").is_file());
    assert!(r.out_dir.join("flight.csv").is_file());
    assert_eq!(
        std::fs::read_to_string(r.out_dir.join("verdict.txt")).unwrap(),
        text
    );
}

#[test]
fn the_cli_runs_a_scenario_and_exits_non_zero_on_failure() {
    // `quadpilot sitl run` is the same runner: the refused-policy scenario (no flight, about a
    // second) passes; with its expectation turned around it fails and the exit code says so.
    let out = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("scenario-cli");
    let ok = std::process::Command::new(env!("CARGO_BIN_EXE_quadpilot"))
        .current_dir(root())
        .args([
            "sitl",
            "run",
            "sitl/scenarios/wrong-vehicle-policy.toml",
            "--out",
        ])
        .arg(&out)
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&ok.stdout);
    assert!(
        ok.status.success(),
        "{text}\n{}",
        String::from_utf8_lossy(&ok.stderr)
    );
    assert!(text.contains("PASS wrong-vehicle-policy"), "{text}");
    let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("scenario-files");
    std::fs::create_dir_all(&dir).unwrap();
    let flipped = dir.join("flipped.toml");
    let src = std::fs::read_to_string(root().join("sitl/scenarios/wrong-vehicle-policy.toml"))
        .unwrap()
        .replace("outcome = \"refused\"", "outcome = \"clean\"");
    std::fs::write(&flipped, src).unwrap();
    let bad = std::process::Command::new(env!("CARGO_BIN_EXE_quadpilot"))
        .current_dir(root())
        .args(["sitl", "run"])
        .arg(&flipped)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&bad.stdout);
    assert!(!bad.status.success(), "{text}");
    assert!(
        text.contains("FAIL flipped") && text.contains("outcome = refused (expected clean)"),
        "{text}"
    );
    // The plain emulator command line still parses (no subcommand).
    let help = std::process::Command::new(env!("CARGO_BIN_EXE_quadpilot"))
        .args(["sitl", "--lockstep", "--duration-s", "0"])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&help.stderr);
    assert!(err.contains("--duration-s 0"), "{err}");
}

/// The policy file `wrong-vehicle-policy.toml` flies: an untrained `mtrl` actor whose metadata
/// says a 0.9 kg vehicle (the shipped one is 0.6 kg), weights zero so the file packs small in
/// git. Regenerate with `cargo test --release --test scenarios -- --ignored`.
const OTHER_VEHICLE_POLICY: &str = "tests/data/policy-0.9kg.onnx";

#[test]
#[ignore = "writes tests/data/policy-0.9kg.onnx; run by hand after a policy-format change"]
fn regenerate_the_other_vehicle_policy() {
    use quadpilot::physics::QuadrotorFile;
    use quadpilot::policy::network::{ActorArch, ActorNetwork};
    use quadpilot::policy::{export, PolicyMetadata, Provenance};
    let mut q = QuadrotorFile::load_default().unwrap();
    q.vehicle.mass_kg = 0.9;
    let mut net = ActorNetwork::random("mtrl", 9).unwrap();
    let ActorArch::Mtrl {
        shared,
        task,
        actor,
    } = &mut net.arch
    else {
        unreachable!()
    };
    for mlp in std::iter::once(shared)
        .chain(task.iter_mut())
        .chain([actor])
    {
        for l in &mut mlp.layers {
            l.weight.fill(0.0);
            l.bias.fill(0.0);
        }
    }
    let meta = PolicyMetadata::new(
        &net,
        &q,
        Provenance::now(
            "mtrl",
            0,
            9,
            "tests/scenarios.rs regenerate_the_other_vehicle_policy (untrained, 0.9 kg vehicle)",
        ),
    );
    export::write(&root().join(OTHER_VEHICLE_POLICY), &net, &meta).unwrap();
}

#[test]
fn the_other_vehicle_policy_loads_for_its_own_vehicle_only() {
    use quadpilot::physics::QuadrotorFile;
    use quadpilot::policy::{Expectations, OnnxPolicy};
    let path = root().join(OTHER_VEHICLE_POLICY);
    let ours = QuadrotorFile::load_default().unwrap();
    let e = OnnxPolicy::load(&path, &Expectations::for_vehicle(&ours))
        .err()
        .expect("refused for the 0.6 kg vehicle")
        .to_string();
    assert!(e.contains("mass"), "{e}");
    let mut heavy = ours.clone();
    heavy.vehicle.mass_kg = 0.9;
    OnnxPolicy::load(&path, &Expectations::for_vehicle(&heavy)).unwrap();
}
