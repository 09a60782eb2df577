//! The policy file end to end (docs/DESIGN.md §10, issue 4): export every architecture, run it
//! through tract with the production loader, compare with the reference forward pass, hand the
//! files to onnx's checker and onnxruntime, and refuse every kind of bad or mismatched file with a
//! message that names the problem.

#[path = "common/checker.rs"]
mod checker;

use prost::Message;
use quadpilot::physics::QuadrotorFile;
use quadpilot::policy::export;
use quadpilot::policy::network::{
    pack_input, ActorNetwork, ACTION_DIM, ARCH_NAMES, INPUT_WIDTH, SHARED_OBS,
};
use quadpilot::policy::{
    Expectations, OnnxPolicy, PolicyFileError, PolicyMetadata, Problem, Provenance,
};
use quadpilot::tasks::TaskKind;
use rand::{Rng, SeedableRng};
use std::cell::Cell;
use std::path::{Path, PathBuf};
use tract_onnx::pb;

// ---- allocation counting (this thread only, so parallel tests do not disturb it) -----------

struct CountingAlloc;

thread_local! {
    static ALLOCS: Cell<u64> = const { Cell::new(0) };
    static LIVE_BYTES: Cell<i64> = const { Cell::new(0) };
}

unsafe impl std::alloc::GlobalAlloc for CountingAlloc {
    unsafe fn alloc(&self, l: std::alloc::Layout) -> *mut u8 {
        let _ = ALLOCS.try_with(|c| c.set(c.get() + 1));
        let _ = LIVE_BYTES.try_with(|c| c.set(c.get() + l.size() as i64));
        unsafe { std::alloc::System.alloc(l) }
    }
    unsafe fn dealloc(&self, p: *mut u8, l: std::alloc::Layout) {
        let _ = LIVE_BYTES.try_with(|c| c.set(c.get() - l.size() as i64));
        unsafe { std::alloc::System.dealloc(p, l) }
    }
}

#[global_allocator]
static GLOBAL: CountingAlloc = CountingAlloc;

// ---- helpers ---------------------------------------------------------------------------------

fn vehicle() -> QuadrotorFile {
    QuadrotorFile::load_default().expect("config/quadrotor.toml")
}

fn expectations() -> Expectations {
    Expectations::for_vehicle(&vehicle())
}

fn metadata(net: &ActorNetwork) -> PolicyMetadata {
    let prov = Provenance::now(
        net.arch.name(),
        40_000_000,
        7,
        "quadpilot train --arch test",
    );
    PolicyMetadata::new(net, &vehicle(), prov)
}

/// Random raw observation rows for `task`: values wide enough that some normalised entries hit
/// the clip, task obs padded with zeros, the task's one-hot set.
fn random_rows(task: TaskKind, n: usize, seed: u64) -> Vec<[f32; INPUT_WIDTH]> {
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    (0..n)
        .map(|_| {
            let obs: Vec<f32> = (0..SHARED_OBS + task.obs_dim())
                .map(|_| rng.random_range(-4.0..4.0))
                .collect();
            let mut row = [0.0; INPUT_WIDTH];
            pack_input(task.index(), &obs, &mut row);
            row
        })
        .collect()
}

fn write_proto(dir: &Path, name: &str, proto: &pb::ModelProto) -> PathBuf {
    let path = dir.join(name);
    std::fs::write(&path, export::encode(proto)).unwrap();
    path
}

fn base_proto(arch: &str) -> pb::ModelProto {
    let net = ActorNetwork::random(arch, 1).unwrap();
    export::model_proto(&net, &metadata(&net)).unwrap()
}

fn set_prop(proto: &mut pb::ModelProto, key: &str, value: &str) {
    let e = proto
        .metadata_props
        .iter_mut()
        .find(|e| e.key == key)
        .unwrap_or_else(|| panic!("exported file has no {key}"));
    e.value = value.to_string();
}

/// Load `proto` from a file and return the refusal; panics if it loads.
fn refusal(dir: &Path, name: &str, proto: &pb::ModelProto, exp: &Expectations) -> PolicyFileError {
    let path = write_proto(dir, name, proto);
    match OnnxPolicy::load(&path, exp) {
        Ok(_) => panic!("{name}: a bad policy file was accepted"),
        Err(e) => e,
    }
}

fn assert_names(e: &PolicyFileError, parts: &[&str]) {
    let msg = e.to_string();
    for p in parts {
        assert!(msg.contains(p), "message {msg:?} does not name {p:?}");
    }
}

fn max_diff(a: &[f32; ACTION_DIM], b: &[f32; ACTION_DIM]) -> f32 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

// ---- round trips -----------------------------------------------------------------------------

/// Exports every architecture, checks tract against the reference forward pass on every task,
/// the batch plan against the tick plan, and hands the files to onnx + onnxruntime.
#[test]
fn every_architecture_matches_the_reference_in_tract_and_onnxruntime() {
    let dir = tempfile::tempdir().unwrap();
    let mut python_args: Vec<PathBuf> = Vec::new();
    for (a, arch) in ARCH_NAMES.iter().enumerate() {
        let net = ActorNetwork::random(arch, 100 + a as u64).unwrap();
        let path = dir.path().join(format!("{arch}.onnx"));
        export::write(&path, &net, &metadata(&net)).unwrap();
        let mut policy = OnnxPolicy::load(&path, &expectations()).unwrap();
        assert_eq!(policy.metadata().provenance.architecture, *arch);

        let mut all_rows = Vec::new();
        let mut all_tract = Vec::new();
        let mut worst = 0.0f32;
        for task in TaskKind::LEARNED {
            let rows = random_rows(task, 24, 1000 * a as u64 + task.index() as u64);
            for row in &rows {
                let reference = net.forward(row);
                let tract = policy.act(row).unwrap();
                let d = max_diff(&reference, &tract);
                assert!(
                    d < 1e-5,
                    "{arch} {task}: tract {tract:?} vs reference {reference:?} (|diff| {d:e})"
                );
                worst = worst.max(d);
                all_tract.push(tract);
            }
            all_rows.extend(rows);
        }
        let mut batch = Vec::new();
        policy.act_batch(&all_rows, &mut batch).unwrap();
        assert_eq!(batch.len(), all_rows.len());
        for (b, t) in batch.iter().zip(&all_tract) {
            assert!(
                max_diff(b, t) < 1e-5,
                "{arch}: batch plan {b:?} vs tick plan {t:?}"
            );
        }
        // Different tasks must give different actions for the same shared obs, or the routing
        // would be untested.
        let (r0, r1) = (&all_rows[0], &mut all_rows[24].clone());
        r1[..SHARED_OBS].copy_from_slice(&r0[..SHARED_OBS]);
        assert!(max_diff(&policy.act(r0).unwrap(), &policy.act(r1).unwrap()) > 1e-3);
        println!(
            "{arch}: tract vs reference max |diff| {worst:.2e} over {} rows",
            all_rows.len()
        );

        let cases = dir.path().join(format!("{arch}.json"));
        let json = serde_json::json!({
            "rows": all_rows.iter().map(|r| r.to_vec()).collect::<Vec<_>>(),
            "expected": all_tract.iter().map(|r| r.to_vec()).collect::<Vec<_>>(),
            "tolerance": 1e-5,
        });
        std::fs::write(&cases, json.to_string()).unwrap();
        python_args.push(path);
        python_args.push(cases);
    }
    run_python_checker(&python_args);
}

/// Runs tests/py/check_onnx.py; skips loudly (never silently passes) where Python or its
/// modules are absent.
fn run_python_checker(args: &[PathBuf]) {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/py/check_onnx.py");
    let out = match std::process::Command::new("python3")
        .arg(&script)
        .args(args)
        .output()
    {
        Ok(out) => out,
        Err(e) => {
            checker::unavailable(&format!(
                "onnx checker / onnxruntime comparison: cannot run python3 ({e})"
            ));
            return;
        }
    };
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    if out.status.code() == Some(77) {
        checker::unavailable(&format!(
            "onnx checker / onnxruntime comparison: {} (pip install -r tests/py/requirements.txt)",
            stderr.trim()
        ));
        return;
    }
    println!("{stdout}");
    assert!(
        out.status.success(),
        "check_onnx.py failed ({}):\n{stdout}\n{stderr}",
        out.status
    );
    assert_eq!(
        stdout.lines().filter(|l| l.ends_with(") ok")).count(),
        args.len() / 2,
        "every model must report ok:\n{stdout}"
    );
}

#[test]
fn metadata_survives_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let net = ActorNetwork::random("mtrl", 3).unwrap();
    let meta = metadata(&net);
    let path = dir.path().join("p.onnx");
    export::write(&path, &net, &meta).unwrap();
    let policy = OnnxPolicy::load(&path, &expectations()).unwrap();
    assert_eq!(policy.metadata(), &meta);
    let m = policy.metadata();
    assert_eq!(m.tasks.len(), 3);
    assert_eq!(m.tasks[0].task, TaskKind::Racing);
    assert_eq!(m.vehicle.mass_kg, 0.6);
    assert_eq!(m.action.thrust_max_n, 34.0);
    assert_eq!(m.action.body_rate_max_radps, [6.0, 6.0, 2.0]);
    assert_eq!(m.control_rate_hz, 50.0);
    assert_eq!(m.provenance.samples, 40_000_000);
    assert!(m.provenance.created_utc.ends_with('Z'));
    // The props read back as strings a user can read.
    let props = meta.to_props();
    let get = |k: &str| {
        props
            .iter()
            .find(|(key, _)| key == k)
            .map(|(_, v)| v.as_str())
    };
    assert_eq!(
        get("quadpilot.obs.shared"),
        Some("p:3,R~:6,v:3,omega_B:3,a_prev:4")
    );
    assert_eq!(get("quadpilot.obs.task.racing"), Some("dp1:12,dp2:12"));
    assert_eq!(get("quadpilot.tasks"), Some("racing,stabilize,track"));
    assert_eq!(
        get("quadpilot.vehicle.inertia_kg_m2"),
        Some("0.0025,0.00251,0.00432")
    );
    assert_eq!(get("quadpilot.input.width"), Some("46"));
}

#[test]
fn act_refuses_non_finite_input_without_panicking() {
    let dir = tempfile::tempdir().unwrap();
    let net = ActorNetwork::random("single", 4).unwrap();
    let path = dir.path().join("p.onnx");
    export::write(&path, &net, &metadata(&net)).unwrap();
    let mut policy = OnnxPolicy::load(&path, &expectations()).unwrap();
    let mut row = random_rows(TaskKind::Track, 1, 5)[0];
    row[7] = f32::NAN;
    let e = policy.act(&row).unwrap_err().to_string();
    assert!(e.contains("element 7"), "{e}");
    row[7] = 0.0;
    assert!(
        policy.act(&row).is_ok(),
        "a refused row must not poison the policy"
    );
}

/// The control path reuses its plan, state and input tensor. tract still allocates each
/// operator's output per run; this measures that (printed for the record) and checks it is the
/// same every call and leaks nothing.
#[test]
fn act_allocations_are_constant_and_nothing_leaks() {
    let dir = tempfile::tempdir().unwrap();
    let net = ActorNetwork::random("mtrl", 6).unwrap();
    let path = dir.path().join("p.onnx");
    export::write(&path, &net, &metadata(&net)).unwrap();
    let mut policy = OnnxPolicy::load(&path, &expectations()).unwrap();
    let rows = random_rows(TaskKind::Racing, 8, 7);
    for r in &rows {
        policy.act(r).unwrap();
    }
    let count = |policy: &mut OnnxPolicy, n: usize| {
        let (a0, b0) = (ALLOCS.with(Cell::get), LIVE_BYTES.with(Cell::get));
        for i in 0..n {
            std::hint::black_box(policy.act(&rows[i % rows.len()]).unwrap());
        }
        (ALLOCS.with(Cell::get) - a0, LIVE_BYTES.with(Cell::get) - b0)
    };
    let (allocs_10, live_10) = count(&mut policy, 10);
    let (allocs_1000, live_1000) = count(&mut policy, 1000);
    println!(
        "tract batch-1 act: {} heap allocations per call (plan, state and input reused)",
        allocs_1000 as f64 / 1000.0
    );
    assert_eq!(
        allocs_1000 * 10,
        allocs_10 * 1000,
        "allocations per call vary"
    );
    assert_eq!((live_10, live_1000), (0, 0), "act leaks memory");
}

#[test]
fn policy_can_move_to_the_control_thread() {
    fn is_send<T: Send>() {}
    is_send::<OnnxPolicy>();
}

// ---- refusals --------------------------------------------------------------------------------

#[test]
fn files_that_are_not_onnx_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let exp = expectations();
    let load = |p: &Path| OnnxPolicy::load(p, &exp).unwrap_err();

    let e = load(&dir.path().join("absent.onnx"));
    assert!(matches!(e.problem, Problem::Io(_)), "{e}");
    assert_names(&e, &["absent.onnx", "cannot read"]);

    let e = load(dir.path());
    assert!(matches!(e.problem, Problem::NotAFile), "{e}");

    let cases: [(&str, Vec<u8>); 3] = [
        ("empty.onnx", vec![]),
        ("text.onnx", b"this is not a neural network\n".to_vec()),
        ("garbage.onnx", {
            let mut rng = rand::rngs::StdRng::seed_from_u64(9);
            (0..4096).map(|_| rng.random()).collect()
        }),
    ];
    for (name, bytes) in cases {
        let path = dir.path().join(name);
        std::fs::write(&path, bytes).unwrap();
        let e = load(&path);
        assert!(matches!(e.problem, Problem::NotOnnx(_)), "{name}: {e}");
        assert_names(&e, &[name, "not an ONNX model"]);
    }
    // A truncated policy file.
    let bytes = export::encode(&base_proto("mtrl"));
    let path = dir.path().join("truncated.onnx");
    std::fs::write(&path, &bytes[..bytes.len() / 2]).unwrap();
    let e = load(&path);
    assert!(matches!(e.problem, Problem::NotOnnx(_)), "truncated: {e}");
}

#[test]
fn an_onnx_model_without_quadpilot_metadata_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let mut proto = base_proto("actor");
    proto.metadata_props.clear();
    let e = refusal(dir.path(), "bare.onnx", &proto, &expectations());
    assert!(matches!(e.problem, Problem::NotQuadpilot), "{e}");
    assert_names(&e, &["not a quadpilot policy"]);
}

#[test]
fn metadata_problems_name_the_key() {
    let dir = tempfile::tempdir().unwrap();
    let exp = expectations();
    let base = base_proto("separate");

    let mut p = base.clone();
    p.metadata_props
        .retain(|e| e.key != "quadpilot.vehicle.mass_kg");
    let e = refusal(dir.path(), "missing.onnx", &p, &exp);
    assert!(matches!(e.problem, Problem::MissingKey { .. }), "{e}");
    assert_names(&e, &["`quadpilot.vehicle.mass_kg`", "missing"]);

    let mut p = base.clone();
    set_prop(&mut p, "quadpilot.format_version", "2");
    let e = refusal(dir.path(), "version.onnx", &p, &exp);
    assert!(matches!(e.problem, Problem::FormatVersion { .. }), "{e}");
    assert_names(&e, &["version 2", "reads version 1"]);

    let mut p = base.clone();
    set_prop(&mut p, "quadpilot.vehicle.mass_kg", "heavy");
    let e = refusal(dir.path(), "bad_value.onnx", &p, &exp);
    assert_names(
        &e,
        &["`quadpilot.vehicle.mass_kg`", "\"heavy\"", "finite number"],
    );

    let mut p = base.clone();
    set_prop(&mut p, "quadpilot.vehicle.inertia_kg_m2", "0.0025,0.00251");
    let e = refusal(dir.path(), "bad_list.onnx", &p, &exp);
    assert_names(&e, &["`quadpilot.vehicle.inertia_kg_m2`", "three"]);

    let mut p = base.clone();
    p.metadata_props.push(pb::StringStringEntryProto {
        key: "quadpilot.vehicle.colour".into(),
        value: "red".into(),
    });
    let e = refusal(dir.path(), "unknown.onnx", &p, &exp);
    assert!(matches!(e.problem, Problem::UnknownKey { .. }), "{e}");
    assert_names(
        &e,
        &["`quadpilot.vehicle.colour`", "not part of policy format 1"],
    );

    // Keys outside our namespace belong to other tools and are fine.
    let mut p = base.clone();
    p.metadata_props.push(pb::StringStringEntryProto {
        key: "converted_by".into(),
        value: "someone".into(),
    });
    let path = write_proto(dir.path(), "foreign_key.onnx", &p);
    OnnxPolicy::load(&path, &exp).unwrap();

    let mut p = base.clone();
    set_prop(&mut p, "quadpilot.provenance.architecture", "transformer");
    let e = refusal(dir.path(), "arch.onnx", &p, &exp);
    assert_names(
        &e,
        &[
            "`quadpilot.provenance.architecture`",
            "mtrl, actor, separate, single",
        ],
    );
}

#[test]
fn layout_mismatches_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let exp = expectations();
    let base = base_proto("mtrl");
    let cases: [(&str, &str, &str); 6] = [
        (
            "quadpilot.tasks",
            "racing,track,stabilize",
            "`quadpilot.tasks`",
        ),
        (
            "quadpilot.obs.task.racing",
            "gates:24",
            "`quadpilot.obs.task.racing`",
        ),
        (
            "quadpilot.obs.shared",
            "p:3,q:4,v:3,omega_B:3,a_prev:4,pad:2",
            "`quadpilot.obs.shared`",
        ),
        ("quadpilot.input.name", "state", "`quadpilot.input.name`"),
        (
            "quadpilot.input.normalization",
            "external",
            "`quadpilot.input.normalization`",
        ),
        (
            "quadpilot.action.mapping",
            "ctbr-v0",
            "`quadpilot.action.mapping`",
        ),
    ];
    for (i, (key, value, named)) in cases.iter().enumerate() {
        let mut p = base.clone();
        set_prop(&mut p, key, value);
        let e = refusal(dir.path(), &format!("layout{i}.onnx"), &p, &exp);
        assert!(matches!(e.problem, Problem::Layout { .. }), "{key}: {e}");
        assert_names(&e, &[named, value, "this build of quadpilot expects"]);
    }
    // A file for a build with only two tasks.
    let mut p = base.clone();
    set_prop(&mut p, "quadpilot.tasks", "racing,stabilize");
    p.metadata_props
        .retain(|e| e.key != "quadpilot.obs.task.track");
    let e = refusal(dir.path(), "two_tasks.onnx", &p, &exp);
    assert_names(&e, &["`quadpilot.tasks`", "racing,stabilize,track"]);
    // Input width that disagrees with its own layout.
    let mut p = base.clone();
    set_prop(&mut p, "quadpilot.input.width", "45");
    let e = refusal(dir.path(), "width.onnx", &p, &exp);
    assert_names(&e, &["`quadpilot.input.width`", "add up to 46"]);
}

#[test]
fn vehicle_action_and_rate_mismatches_name_field_and_both_values() {
    let dir = tempfile::tempdir().unwrap();
    let proto = base_proto("actor");
    let path = write_proto(dir.path(), "policy.onnx", &proto);
    let mut other = vehicle();
    other.vehicle.mass_kg = 0.7;
    let e = OnnxPolicy::load(&path, &Expectations::for_vehicle(&other)).unwrap_err();
    assert!(matches!(e.problem, Problem::Vehicle { .. }), "{e}");
    assert_names(
        &e,
        &[
            "`quadpilot.vehicle.mass_kg`",
            "0.6",
            "`vehicle.mass_kg` = 0.7",
        ],
    );

    let mut other = vehicle();
    other.vehicle.inertia_kg_m2[2] = 0.005;
    let e = OnnxPolicy::load(&path, &Expectations::for_vehicle(&other)).unwrap_err();
    assert_names(&e, &["inertia_kg_m2", "0.00432", "0.005"]);

    let mut other = vehicle();
    other.vehicle.motor_time_constant_s = 0.05;
    let e = OnnxPolicy::load(&path, &Expectations::for_vehicle(&other)).unwrap_err();
    assert_names(&e, &["motor_time_constant_s", "0.033", "0.05"]);

    let mut other = vehicle();
    other.action.body_rate_max_radps = [8.0, 8.0, 3.0];
    let e = OnnxPolicy::load(&path, &Expectations::for_vehicle(&other)).unwrap_err();
    assert_names(
        &e,
        &["`quadpilot.action.body_rate_max_radps`", "6,6,2", "8,8,3"],
    );

    let mut other = vehicle();
    other.action.control_rate_hz = 100.0;
    let e = OnnxPolicy::load(&path, &Expectations::for_vehicle(&other)).unwrap_err();
    assert_names(&e, &["`quadpilot.action.control_rate_hz`", "50", "100"]);

    // Within tolerance passes; the label is not a physical quantity.
    let mut other = vehicle();
    other.vehicle.mass_kg *= 1.0 + 1e-9;
    other.vehicle.name = "renamed".into();
    OnnxPolicy::load(&path, &Expectations::for_vehicle(&other)).unwrap();
    // A looser tolerance is the caller's explicit choice.
    let mut other = vehicle();
    other.vehicle.mass_kg = 0.601;
    let mut exp = Expectations::for_vehicle(&other);
    assert!(OnnxPolicy::load(&path, &exp).is_err());
    exp.rel_tolerance = 0.01;
    OnnxPolicy::load(&path, &exp).unwrap();
}

#[test]
fn graph_problems_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let exp = expectations();
    let base = base_proto("single");
    use pb::tensor_shape_proto::dimension::Value;
    fn dims(p: &mut pb::ModelProto, output: bool) -> &mut Vec<pb::tensor_shape_proto::Dimension> {
        let g = p.graph.as_mut().unwrap();
        let v = if output {
            &mut g.output[0]
        } else {
            &mut g.input[0]
        };
        match v.r#type.as_mut().unwrap().value.as_mut().unwrap() {
            pb::type_proto::Value::TensorType(t) => &mut t.shape.as_mut().unwrap().dim,
        }
    }

    let mut p = base.clone();
    dims(&mut p, false)[1].value = Some(Value::DimValue(45));
    let e = refusal(dir.path(), "input45.onnx", &p, &exp);
    assert!(matches!(e.problem, Problem::Graph(_)), "{e}");
    assert_names(
        &e,
        &["input \"obs\"", "[batch, 45]", "expected [batch, 46]"],
    );

    let mut p = base.clone();
    dims(&mut p, true)[1].value = Some(Value::DimValue(3));
    let e = refusal(dir.path(), "output3.onnx", &p, &exp);
    assert_names(&e, &["output \"action\"", "expected [batch, 4]"]);

    let mut p = base.clone();
    dims(&mut p, false)[0].value = Some(Value::DimValue(8));
    let e = refusal(dir.path(), "batch8.onnx", &p, &exp);
    assert_names(&e, &["[8, 46]"]);

    let mut p = base.clone();
    let g = p.graph.as_mut().unwrap();
    g.output[0].name = "u".into();
    g.node.last_mut().unwrap().output[0] = "u".into();
    let e = refusal(dir.path(), "renamed_output.onnx", &p, &exp);
    assert_names(&e, &["outputs are [\"u\"]", "named \"action\""]);

    // A weight turned NaN after export (a corrupted or hand-edited file).
    let mut p = base.clone();
    let t = p
        .graph
        .as_mut()
        .unwrap()
        .initializer
        .iter_mut()
        .find(|t| t.name == "actor.stabilize.1.weight")
        .expect("a hidden weight of the stabilize actor");
    t.raw_data[40..44].copy_from_slice(&f32::NAN.to_le_bytes());
    let e = refusal(dir.path(), "nan.onnx", &p, &exp);
    assert!(matches!(e.problem, Problem::NonFinite { .. }), "{e}");
    assert_names(&e, &["`actor.stabilize.1.weight`", "element 10", "NaN"]);

    // A graph that declares the right interface but is broken inside: tract says why.
    let mut p = base.clone();
    let g = p.graph.as_mut().unwrap();
    let i = g.node.iter().position(|n| n.op_type == "Gemm").unwrap();
    g.node.remove(i);
    let e = refusal(dir.path(), "broken.onnx", &p, &exp);
    assert!(matches!(e.problem, Problem::Tract(_)), "{e}");
    assert_names(&e, &["tract cannot build a runnable plan"]);
}

#[test]
fn exporter_refuses_bad_networks() {
    let good = ActorNetwork::random("mtrl", 11).unwrap();
    let meta = metadata(&good);

    let mut net = good.clone();
    if let quadpilot::policy::network::ActorArch::Mtrl { actor, .. } = &mut net.arch {
        actor.layers[1].weight[5] = f32::INFINITY;
    }
    let e = export::model_proto(&net, &meta).unwrap_err().to_string();
    assert!(e.contains("actor layer 1 weight element 5 is inf"), "{e}");

    let mut net = good.clone();
    net.task_norm[2].mean.pop();
    let e = export::model_proto(&net, &meta).unwrap_err().to_string();
    assert!(e.contains("track normaliser"), "{e}");

    let mut net = good.clone();
    if let quadpilot::policy::network::ActorArch::Mtrl { task, .. } = &mut net.arch {
        task[0].layers.remove(0);
    }
    let e = export::model_proto(&net, &meta).unwrap_err().to_string();
    assert!(
        e.contains("task encoder racing layer 0 takes 128 inputs, but 56 arrive"),
        "{e}"
    );

    let other = ActorNetwork::random("single", 11).unwrap();
    let e = export::model_proto(&other, &meta).unwrap_err().to_string();
    assert!(
        e.contains("architecture \"mtrl\" but the network is \"single\""),
        "{e}"
    );

    assert!(ActorNetwork::random("lstm", 1)
        .unwrap_err()
        .to_string()
        .contains("allowed: mtrl, actor, separate, single"));
}

#[test]
fn exported_graph_is_plain_opset_13() {
    let proto = base_proto("mtrl");
    assert_eq!(proto.ir_version, export::IR_VERSION);
    assert_eq!(proto.opset_import.len(), 1);
    assert_eq!(proto.opset_import[0].version, 13);
    let ops: std::collections::BTreeSet<&str> = proto
        .graph
        .as_ref()
        .unwrap()
        .node
        .iter()
        .map(|n| n.op_type.as_str())
        .collect();
    let allowed = [
        "Add", "Clip", "Concat", "Gemm", "Identity", "Mul", "Slice", "Sub", "Tanh",
    ];
    assert!(ops.iter().all(|o| allowed.contains(o)), "{ops:?}");
    // Round trip through prost bytes is lossless.
    let bytes = export::encode(&proto);
    assert_eq!(pb::ModelProto::decode(bytes.as_slice()).unwrap(), proto);
}
