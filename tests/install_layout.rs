//! Where the binary finds its config, as an installed or copied binary meets it: the lookup
//! order (`--config-dir`, `QUADPILOT_CONFIG_DIR`, `./config`, `/etc/quadpilot`, never the
//! build tree), paths in a config file relative to that file's folder, and what
//! `--print-config-paths` says. Each case runs the real binary in a directory of its own.

use std::path::{Path, PathBuf};
use std::process::Command;

fn bin() -> &'static str {
    env!("CARGO_BIN_EXE_quadpilot")
}

fn checkout() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// A scratch directory, removed when the test passes.
struct Scratch(PathBuf);

impl Scratch {
    fn new(name: &str) -> Scratch {
        let d =
            std::env::temp_dir().join(format!("quadpilot-install-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        Scratch(d)
    }
}

impl Drop for Scratch {
    fn drop(&mut self) {
        if !std::thread::panicking() {
            let _ = std::fs::remove_dir_all(&self.0);
        }
    }
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        let target = to.join(e.file_name());
        if e.file_type().unwrap().is_dir() {
            copy_dir(&e.path(), &target);
        } else {
            std::fs::copy(e.path(), target).unwrap();
        }
    }
}

/// Run the binary in `cwd` with a clean environment for the lookup; stdout + stderr, status.
fn run(cwd: &Path, env: Option<&Path>, args: &[&str]) -> (String, bool) {
    let mut c = Command::new(bin());
    c.current_dir(cwd)
        .args(args)
        .env_remove("QUADPILOT_CONFIG_DIR");
    if let Some(e) = env {
        c.env("QUADPILOT_CONFIG_DIR", e);
    }
    let o = c.output().expect("running quadpilot");
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    (text, o.status.success())
}

#[test]
fn a_binary_run_outside_the_checkout_never_reads_the_build_trees_config() {
    let s = Scratch::new("outside");
    let (out, ok) = run(&s.0, None, &["--print-config-paths"]);
    assert!(ok, "{out}");
    if !Path::new("/etc/quadpilot").is_dir() {
        assert!(out.contains("not found"), "{out}");
        let (out, ok) = run(
            &s.0,
            None,
            &["eval", "--controller", "classical", "--episodes", "1"],
        );
        assert!(!ok, "eval found a config it should not have: {out}");
        assert!(
            out.contains("config directory") && out.contains("not found"),
            "{out}"
        );
    }
    assert!(
        !out.contains(checkout().to_str().unwrap()),
        "the build tree leaked into the lookup: {out}"
    );
}

#[test]
fn an_installed_config_directory_resolves_its_own_relative_paths() {
    // /etc/quadpilot as the package lays it out, but with the policy beside the config and
    // named relatively: it must resolve against the config's folder, not the working directory.
    let s = Scratch::new("etc");
    let etc = s.0.join("etc-quadpilot");
    copy_dir(&checkout().join("config"), &etc);
    std::fs::create_dir_all(etc.join("policies")).unwrap();
    std::fs::copy(
        checkout().join("policies/mtrl.onnx"),
        etc.join("policies/mtrl.onnx"),
    )
    .unwrap();
    let program = etc.join("quadpilot.toml");
    let text = std::fs::read_to_string(&program).unwrap();
    let text = text
        .replace(
            "policy = \"../policies/mtrl.onnx\"",
            "policy = \"policies/mtrl.onnx\"",
        )
        .replace("log_dir = \"../flights\"", "log_dir = \"flights\"");
    std::fs::write(&program, text).unwrap();
    let elsewhere = s.0.join("somewhere-else");
    std::fs::create_dir_all(&elsewhere).unwrap();

    for (how, env, args) in [
        (
            "flag",
            None,
            vec![
                "--config-dir",
                etc.to_str().unwrap(),
                "--print-config-paths",
            ],
        ),
        ("env", Some(etc.as_path()), vec!["--print-config-paths"]),
    ] {
        let (out, ok) = run(&elsewhere, env, &args);
        assert!(ok, "{how}: {out}");
        let policy = etc.join("policies/mtrl.onnx");
        assert!(
            out.contains(&format!("{}  (found)", policy.display())),
            "{how}: the policy must resolve inside the config folder:\n{out}"
        );
        assert!(
            out.contains(&format!("{}", etc.join("flights").display())),
            "{how}: {out}"
        );
        assert!(
            out.contains(&format!(
                "{}  (found)",
                etc.join("tracks/figure8.toml").display()
            )),
            "{how}: {out}"
        );
        let from = if how == "flag" {
            "from --config-dir"
        } else {
            "from QUADPILOT_CONFIG_DIR"
        };
        assert!(out.contains(from), "{how}: {out}");
    }
    // The flag wins over the variable.
    let (out, _) = run(
        &elsewhere,
        Some(Path::new("/nonexistent/by-env")),
        &[
            "--config-dir",
            etc.to_str().unwrap(),
            "--print-config-paths",
        ],
    );
    assert!(
        out.contains("from --config-dir") && !out.contains("by-env"),
        "{out}"
    );
    // ./config of the working directory is found without either.
    copy_dir(&etc, &elsewhere.join("config"));
    let (out, ok) = run(&elsewhere, None, &["--print-config-paths"]);
    assert!(
        ok && out.contains("./config of the working directory"),
        "{out}"
    );
    assert!(out.contains("config/policies/mtrl.onnx  (found)"), "{out}");
    // The daemon itself flies from there: a classical eval reads the same directory.
    let (out, ok) = run(
        &s.0,
        None,
        &[
            "--config-dir",
            etc.to_str().unwrap(),
            "eval",
            "--controller",
            "classical",
            "--task",
            "stabilize",
            "--episodes",
            "1",
        ],
    );
    assert!(ok, "{out}");
}

#[test]
fn a_config_directory_named_but_missing_is_an_error_naming_it() {
    let s = Scratch::new("missing");
    let (out, ok) = run(
        &s.0,
        None,
        &["--config-dir", "/nonexistent/qp", "sim", "--seconds", "1"],
    );
    assert!(!ok, "{out}");
    assert!(out.contains("/nonexistent/qp/quadrotor.toml"), "{out}");
    assert!(out.contains("from --config-dir"), "{out}");
}
