//! The shipped policy, `policies/mtrl.onnx`, as users get it: loaded through the production
//! loader (the one `fly` and `eval` use), its metadata checked against this build and the
//! vehicle config, its provenance against `policies/MODEL_CARD.md`, and the paper's evaluation
//! protocol flown closed-loop on every task. A stale file (retrained without updating the
//! card, or trained for another vehicle or layout) or a broken one fails here. Until a
//! policy ships (issue 5; see docs/RESULTS.md for the candidates trained so far) each test
//! says it skipped.

use quadpilot::eval::protocol::{evaluate_learned, EvalSetup, TaskMetrics};
use quadpilot::eval::{load_policy_controller, load_setup};
use quadpilot::policy::{Expectations, OnnxPolicy};
use quadpilot::tasks::TaskKind;
use std::path::PathBuf;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn policy_path() -> PathBuf {
    root().join("policies/mtrl.onnx")
}

/// Whether the shipped policy exists; prints why a test skips when it does not.
fn shipped() -> bool {
    let there = policy_path().is_file();
    if !there {
        eprintln!("SKIPPED: policies/mtrl.onnx does not exist yet (issue 5, docs/RESULTS.md)");
    }
    there
}

fn card() -> String {
    std::fs::read_to_string(root().join("policies/MODEL_CARD.md")).expect("policies/MODEL_CARD.md")
}

/// The card's machine-readable evaluation: the `quadpilot eval --format json` lines between
/// the `<!-- eval-json -->` markers.
fn card_eval() -> Vec<serde_json::Value> {
    let text = card();
    let start = text
        .find("<!-- eval-json -->")
        .expect("MODEL_CARD.md has an <!-- eval-json --> block");
    let end = text[start..]
        .find("<!-- /eval-json -->")
        .expect("the eval-json block is closed")
        + start;
    text[start..end]
        .lines()
        .filter(|l| l.trim_start().starts_with('{'))
        .map(|l| serde_json::from_str(l.trim()).expect("eval-json line is JSON"))
        .collect()
}

fn card_field(key: &str) -> String {
    let text = card();
    let line = text
        .lines()
        .find(|l| l.trim_start().starts_with(&format!("- {key}:")))
        .unwrap_or_else(|| panic!("MODEL_CARD.md lists no `- {key}:` line"));
    line.split_once(':')
        .unwrap()
        .1
        .trim()
        .trim_matches('`')
        .to_string()
}

#[test]
fn metadata_matches_this_build_the_vehicle_and_the_model_card() {
    if !shipped() {
        return;
    }
    let (setup, _) = load_setup(None, None).unwrap();
    let policy = OnnxPolicy::load(&policy_path(), &Expectations::for_vehicle(&setup.vehicle))
        .expect("the shipped policy loads through the production loader");
    let meta = policy.metadata();
    let p = &meta.provenance;
    assert_eq!(p.architecture, "mtrl");
    let tasks: Vec<TaskKind> = meta.tasks.iter().map(|t| t.task).collect();
    assert_eq!(tasks, TaskKind::LEARNED);
    assert_eq!(
        meta.control_rate_hz, setup.vehicle.action.control_rate_hz,
        "control rate"
    );
    assert_eq!(p.samples.to_string(), card_field("samples"), "samples");
    assert_eq!(p.seed.to_string(), card_field("seed"), "seed");
    assert_eq!(p.command_line, card_field("command"), "command line");
    assert_eq!(
        p.code_revision,
        card_field("code revision"),
        "code revision"
    );
}

fn evaluate(setup: &EvalSetup, kind: TaskKind, episodes: usize, seed: u64) -> TaskMetrics {
    let mut c = load_policy_controller(&policy_path(), &setup.vehicle).unwrap();
    evaluate_learned(setup, c.as_mut(), kind, episodes, seed, None)
}

fn same(card: &serde_json::Value, key: &str, measured: Option<f64>) {
    let want = card[key].as_f64();
    match (want, measured) {
        (Some(w), Some(m)) => assert!(
            (w - m).abs() <= 1e-6 * w.abs().max(1.0),
            "{key}: the card says {w}, the file flies {m}"
        ),
        (None, None) => {}
        (w, m) => panic!("{key}: the card says {w:?}, the file flies {m:?}"),
    }
}

/// The card's table is what this file flies: the paper's protocol, 64 episodes per task,
/// seed 1, in closed loop through the production loader and tract.
#[test]
fn the_evaluation_in_the_model_card_is_what_the_file_flies() {
    if !shipped() {
        return;
    }
    let (setup, _) = load_setup(None, None).unwrap();
    let rows = card_eval();
    assert_eq!(rows.len(), 3, "one eval-json line per task");
    for row in rows {
        let kind: TaskKind = row["task"].as_str().unwrap().parse().unwrap();
        let episodes = row["episodes"].as_u64().unwrap() as usize;
        let seed = row["seed"].as_u64().unwrap();
        let m = evaluate(&setup, kind, episodes, seed);
        same(&row, "success_rate", Some(m.success_rate));
        same(&row, "crash_rate", Some(m.crash_rate));
        match kind {
            TaskKind::Racing => {
                same(&row, "mean_gate_error_m", m.mean_gate_error_m);
                same(&row, "lap_time_s", m.lap_time_s);
            }
            TaskKind::Stabilize => {
                same(&row, "t_half_s", m.t_half_s);
                same(&row, "t_full_s", m.t_full_s);
            }
            TaskKind::Track => same(&row, "velocity_error_mps", m.velocity_error_mps),
        }
    }
}

/// Short closed-loop flights on fresh starts (another seed than the card's): every task still
/// flies, without a crash, to a metric a user would accept.
#[test]
fn a_short_flight_per_task_on_fresh_starts() {
    if !shipped() {
        return;
    }
    let (setup, _) = load_setup(None, None).unwrap();
    let racing = evaluate(&setup, TaskKind::Racing, 8, 77);
    assert_eq!(racing.crash_rate, 0.0, "racing crashed: {racing:?}");
    assert!(racing.success_rate >= 0.75, "racing: {racing:?}");
    assert!(
        racing.mean_gate_error_m.unwrap() < 0.5,
        "racing: {racing:?}"
    );
    let stabilize = evaluate(&setup, TaskKind::Stabilize, 8, 77);
    assert_eq!(
        stabilize.crash_rate, 0.0,
        "stabilize crashed: {stabilize:?}"
    );
    assert!(
        stabilize.t_full_s.unwrap() < 4.0,
        "stabilize: {stabilize:?}"
    );
    let track = evaluate(&setup, TaskKind::Track, 8, 77);
    assert_eq!(track.crash_rate, 0.0, "track crashed: {track:?}");
    assert!(track.velocity_error_mps.unwrap() < 2.0, "track: {track:?}");
}

#[test]
fn the_shipped_config_pins_the_shipped_file() {
    // A retrained policy must come with its new hash in config/quadpilot.toml, or fly refuses it.
    if !shipped() {
        return;
    }
    let program = quadpilot::program::ProgramFile::load_default().unwrap();
    assert_eq!(program.fly.policy, "../policies/mtrl.onnx");
    let bytes = std::fs::read(policy_path()).unwrap();
    assert_eq!(
        program.fly.policy_sha256,
        quadpilot::fly::sha256_hex(&bytes),
        "config/quadpilot.toml [fly] policy_sha256 is not the SHA-256 of policies/mtrl.onnx"
    );
}
