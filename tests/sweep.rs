//! `quadpilot sweep`: a real grid of real training runs (tiny budgets), each cell its own
//! `quadpilot train` and `quadpilot eval` process, resumed and collected; and its Slurm array
//! script run task by task as bash runs it.

use std::path::{Path, PathBuf};
use std::process::Command;

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_quadpilot"))
}

fn temp_dir(name: &str) -> PathBuf {
    let d = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join(name);
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn grid(dir: &Path, name: &str, archs: &str, seeds: &str, samples: &str) -> PathBuf {
    let config = Path::new(env!("CARGO_MANIFEST_DIR")).join("config");
    let text = format!(
        r#"name = "{name}"
out = "{out}"
config_dir = "{config}"
archs = {archs}
seeds = {seeds}
samples = {samples}
threads = 1
episodes = 2
results = "{results}"
figure = "{figure}"
"#,
        out = dir.join("runs").display(),
        config = config.display(),
        results = dir.join("RESULTS.md").display(),
        figure = dir.join("figures/returns.png").display(),
    );
    let p = dir.join("grid.toml");
    std::fs::write(&p, text).unwrap();
    p
}

fn mtime(p: &Path) -> std::time::SystemTime {
    std::fs::metadata(p)
        .and_then(|m| m.modified())
        .unwrap_or_else(|e| panic!("{}: {e}", p.display()))
}

#[test]
fn a_grid_trains_evaluates_resumes_and_writes_its_table() {
    let dir = temp_dir("sweep-grid");
    let g = grid(
        &dir,
        "tiny",
        r#"["mtrl", "single"]"#,
        "[1, 2]",
        r#"["16k", "33k"]"#,
    );
    std::fs::write(dir.join("RESULTS.md"), "# Results\n\nkept as it is\n").unwrap();
    let out = bin()
        .arg("sweep")
        .arg(&g)
        .args(["--jobs", "2"])
        .output()
        .expect("run quadpilot sweep");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{err}");
    let runs = dir.join("runs");
    for cell in ["mtrl-s1", "mtrl-s2", "single-s1", "single-s2"] {
        for f in [
            "train.done",
            "eval-16k.jsonl",
            "eval-33k.jsonl",
            "policy.onnx",
        ] {
            assert!(runs.join(cell).join(f).exists(), "{cell}/{f}\n{err}");
        }
        let cmd = std::fs::read_to_string(runs.join(cell).join("command.txt")).unwrap();
        assert!(
            cmd.contains("--threads 1") && cmd.contains("--snapshot-every 16000"),
            "{cmd}"
        );
    }
    let results = std::fs::read_to_string(dir.join("RESULTS.md")).unwrap();
    assert!(
        results.starts_with("# Results\n\nkept as it is\n"),
        "{results}"
    );
    assert!(results.contains("<!-- sweep:tiny -->") && results.contains("<!-- /sweep:tiny -->"));
    assert!(
        results.contains("**16k**") && results.contains("**33k**"),
        "{results}"
    );
    assert!(
        results.contains("| mtrl | 2 |") && results.contains("| single | 2 |"),
        "{results}"
    );
    assert!(results.contains("(n=2)"), "{results}");
    assert!(results.contains("4 of 4 cells evaluated"), "{results}");
    assert!(results.contains("| single | 33k | 2 |"), "{results}");
    assert!(results.contains("](figures/returns.png)"), "{results}");
    assert!(dir.join("figures/returns.png").exists());

    // Again: nothing is retrained or re-evaluated; the section is rewritten in place.
    let train_log = runs.join("mtrl-s1/train.log");
    let eval_log = runs.join("single-s2/eval-33k.jsonl");
    let (t0, e0) = (mtime(&train_log), mtime(&eval_log));
    // A cell whose evaluation went missing (a stop mid-sweep) gets only that step redone.
    std::fs::remove_file(runs.join("mtrl-s2/eval-16k.jsonl")).unwrap();
    let out = bin().arg("sweep").arg(&g).output().expect("run again");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert_eq!(mtime(&train_log), t0, "trained again");
    assert_eq!(mtime(&eval_log), e0, "evaluated again");
    assert!(runs.join("mtrl-s2/eval-16k.jsonl").exists());
    let again = std::fs::read_to_string(dir.join("RESULTS.md")).unwrap();
    assert_eq!(again.matches("<!-- sweep:tiny -->").count(), 1);

    // A stopped run resumes from its checkpoint.
    std::fs::remove_file(runs.join("single-s1/train.done")).unwrap();
    std::fs::remove_file(runs.join("single-s1/eval-33k.jsonl")).unwrap();
    let out = bin().arg("sweep").arg(&g).output().expect("resume");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let cmd = std::fs::read_to_string(runs.join("single-s1/command.txt")).unwrap();
    assert!(cmd.contains("--resume"), "{cmd}");

    // Bad input names what is wrong.
    let bad = bin()
        .arg("sweep")
        .arg(&g)
        .args(["--cell", "mtrl:9"])
        .output()
        .unwrap();
    assert!(!bad.status.success());
    assert!(String::from_utf8_lossy(&bad.stderr).contains("not in the grid"));

    // The same grid with an archive: finished cells are recorded there, nothing rerun.
    let archive = dir.join("archive");
    let text = std::fs::read_to_string(&g).unwrap();
    let g2 = dir.join("grid-archived.toml");
    std::fs::write(&g2, format!("{text}archive = \"{}\"\n", archive.display())).unwrap();
    let t1 = mtime(&train_log);
    let out = bin().arg("sweep").arg(&g2).output().expect("archive");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert_eq!(mtime(&train_log), t1, "trained again to archive");
    for cell in ["mtrl-s1", "mtrl-s2", "single-s1", "single-s2"] {
        for f in [
            "eval-16k.jsonl",
            "eval-33k.jsonl",
            "returns.jsonl",
            "updates.jsonl",
            "cell.toml",
            "command.txt",
        ] {
            assert!(archive.join(cell).join(f).exists(), "archive {cell}/{f}");
        }
        assert_eq!(
            std::fs::read(archive.join(cell).join("eval-33k.jsonl")).unwrap(),
            std::fs::read(runs.join(cell).join("eval-33k.jsonl")).unwrap(),
            "{cell}: the archived evaluation is the run's"
        );
        let record = std::fs::read_to_string(archive.join(cell).join("cell.toml")).unwrap();
        let record: toml::Table = toml::from_str(&record).unwrap();
        assert_eq!(
            record["budgets"].as_array().map(Vec::len),
            Some(2),
            "{record}"
        );
        let curve = std::fs::read_to_string(archive.join(cell).join("returns.jsonl")).unwrap();
        assert!(
            curve.lines().count() >= 1 && curve.contains("mean_return"),
            "{cell}: {curve}"
        );
    }
    // A cell archived before the archive kept update diagnostics gets them from its run
    // folder while that is there; its evaluations are not touched.
    let kept = archive.join("single-s2/updates.jsonl");
    let updates = std::fs::read(&kept).unwrap();
    std::fs::remove_file(&kept).unwrap();
    let t_eval = mtime(&archive.join("single-s2/eval-33k.jsonl"));
    let out = bin().arg("sweep").arg(&g2).output().expect("backfill");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert_eq!(
        std::fs::read(&kept).unwrap(),
        updates,
        "backfilled as archived"
    );
    assert_eq!(mtime(&archive.join("single-s2/eval-33k.jsonl")), t_eval);
    // The run folders wiped (a reset machine): the table comes from the archive alone, and
    // no archived cell is trained again.
    std::fs::rename(&runs, dir.join("runs-gone")).unwrap();
    let before = std::fs::read_to_string(dir.join("RESULTS.md")).unwrap();
    let out = bin()
        .arg("sweep")
        .arg(&g2)
        .output()
        .expect("from the archive");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{err}");
    assert!(err.contains("in the archive; not run again"), "{err}");
    assert!(!runs.join("mtrl-s1").exists(), "an archived cell ran again");
    let after = std::fs::read_to_string(dir.join("RESULTS.md")).unwrap();
    assert!(after.contains("4 of 4 cells evaluated"), "{after}");
    let rows = |t: &str| -> Vec<String> {
        t.lines()
            .filter(|l| l.starts_with("| mtrl |") || l.starts_with("| single |"))
            .map(str::to_string)
            .collect()
    };
    // The training diagnostics too (their rows start like the table's): the archive's thinned
    // updates give what the live logs gave.
    assert!(after.contains("**Training diagnostics**"), "{after}");
    assert_eq!(rows(&after), rows(&before), "the archive's table differs");
}

#[test]
fn the_slurm_array_script_runs_each_cell_as_its_task() {
    let dir = temp_dir("sweep-slurm");
    let g = grid(&dir, "slurm", r#"["mtrl"]"#, "[3, 4]", r#"["16k"]"#);
    let script = dir.join("sweep.sbatch");
    let out = bin()
        .arg("sweep")
        .arg(&g)
        .arg("--emit-slurm")
        .arg(&script)
        .args(["--jobs", "2"])
        .output()
        .expect("emit");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = std::fs::read_to_string(&script).unwrap();
    assert!(text.contains("#SBATCH --array=0-1%2"), "{text}");
    assert!(text.contains("#SBATCH --cpus-per-task=1"), "{text}");
    let syntax = Command::new("bash")
        .arg("-n")
        .arg(&script)
        .status()
        .unwrap();
    assert!(syntax.success(), "bash -n {}", script.display());
    for task in ["0", "1"] {
        let run = Command::new("bash")
            .arg(&script)
            .env("SLURM_ARRAY_TASK_ID", task)
            .env("QUADPILOT", env!("CARGO_BIN_EXE_quadpilot"))
            .output()
            .unwrap();
        assert!(
            run.status.success(),
            "task {task}: {}",
            String::from_utf8_lossy(&run.stderr)
        );
    }
    for cell in ["mtrl-s3", "mtrl-s4"] {
        assert!(
            dir.join("runs").join(cell).join("eval-16k.jsonl").exists(),
            "{cell}"
        );
    }
    assert!(
        !dir.join("RESULTS.md").exists(),
        "a cell task writes no table"
    );
    let bad = Command::new("bash")
        .arg(&script)
        .env("SLURM_ARRAY_TASK_ID", "2")
        .output()
        .unwrap();
    assert_eq!(bad.status.code(), Some(2));
    let collect = bin()
        .arg("sweep")
        .arg(&g)
        .arg("--collect-only")
        .output()
        .unwrap();
    assert!(
        collect.status.success(),
        "{}",
        String::from_utf8_lossy(&collect.stderr)
    );
    let results = std::fs::read_to_string(dir.join("RESULTS.md")).unwrap();
    assert!(
        results.contains("| mtrl | 2 |") && results.contains("2 of 2 cells"),
        "{results}"
    );
}

/// The grids in config/experiments load from the checkout's root (where the sweep runs), and
/// each ablation is the one-track comparison's cells under one change: the same seeds, budgets,
/// threads and evaluation, architectures among one-track's, its own name, runs and archive.
#[test]
fn the_committed_grids_load_and_each_ablation_runs_the_comparisons_cells() {
    use quadpilot::sweep::grid::Grid;
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    std::env::set_current_dir(root).unwrap();
    let exp = Path::new("config/experiments");
    let one = Grid::load(&exp.join("one-track/sweep.toml")).unwrap();
    let ablations = [
        "one-track/sweep-joint-norm.toml",
        "one-track-paper-rewards/sweep.toml",
        "one-track-no-curriculum/sweep.toml",
    ];
    let mut names = vec![one.name.clone()];
    let mut archives = vec![one.archive.clone().unwrap()];
    for a in ablations {
        let g = Grid::load(&exp.join(a)).unwrap_or_else(|e| panic!("{a}: {e:#}"));
        assert_eq!(
            (&g.seeds, &g.budgets, g.threads, g.episodes, &g.results),
            (
                &one.seeds,
                &one.budgets,
                one.threads,
                one.episodes,
                &one.results
            ),
            "{a}"
        );
        assert!(g.archs.iter().all(|x| one.archs.contains(x)), "{a}");
        assert!(
            g.archs.contains(&"mtrl".to_string()) && g.archs.contains(&"single".to_string()),
            "{a}: the paper's question is mtrl against single"
        );
        assert!(!names.contains(&g.name), "{a}: its own results section");
        assert_ne!(g.out, one.out, "{a}: its own runs");
        let archive = g.archive.clone().expect("archived");
        assert!(archive.starts_with("docs/sweeps"), "{a}");
        assert!(!archives.contains(&archive), "{a}: its own archive");
        names.push(g.name);
        archives.push(archive);
    }
}
