//! Records the git revision the binary was built from, for policy-file provenance
//! (`QUADPILOT_GIT_REVISION`), with `+dirty` when the sources it compiles (src/, Cargo.toml,
//! Cargo.lock, build.rs) differ from that commit: a binary built from uncommitted code never
//! names a commit it is not. Builds outside a git checkout record nothing.

use std::process::Command;

fn main() {
    let rev = Command::new("git")
        .args(["rev-parse", "--short=12", "HEAD"])
        .output()
        .ok()
        .filter(|o| o.status.success())
        .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string());
    let dirty = Command::new("git")
        .args([
            "status",
            "--porcelain",
            "--untracked-files=normal",
            "--",
            "src",
            "Cargo.toml",
            "Cargo.lock",
            "build.rs",
        ])
        .output()
        .ok()
        .filter(|o| o.status.success())
        .is_some_and(|o| !o.stdout.is_empty());
    if let Some(rev) = rev {
        let mark = if dirty { "+dirty" } else { "" };
        println!("cargo:rustc-env=QUADPILOT_GIT_REVISION={rev}{mark}");
    }
    // Any change under src/ may make the tree dirty or clean again.
    println!("cargo:rerun-if-changed=src");
    println!("cargo:rerun-if-changed=Cargo.toml");
    println!("cargo:rerun-if-changed=Cargo.lock");
    // HEAD is the checkout's own (a worktree has its own git dir); the branches are in the
    // common dir. A path that does not exist would make cargo rerun this (and rebuild the
    // crate) on every build.
    let git = |arg: &str| {
        Command::new("git")
            .args(["rev-parse", arg])
            .output()
            .ok()
            .filter(|o| o.status.success())
            .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string())
    };
    if let (Some(dir), Some(common)) = (git("--git-dir"), git("--git-common-dir")) {
        for path in [
            format!("{dir}/HEAD"),
            format!("{dir}/logs/HEAD"),
            format!("{common}/refs/heads"),
            format!("{common}/packed-refs"),
        ] {
            if std::path::Path::new(&path).exists() {
                println!("cargo:rerun-if-changed={path}");
            }
        }
    }
    println!("cargo:rerun-if-changed=build.rs");
}
