//! The grid file of `quadpilot sweep`. Paths are relative to the directory the sweep runs in
//! (the checkout's root, as for every other command).
//!
//! ```toml
//! name = "one-track"                        # the results section's marker
//! out = "runs/sweep/one-track"              # one folder per cell: ARCH-sSEED
//! config_dir = "config/experiments/one-track"
//! train_config = "config/train.toml"        # optional; default: the config dir's train.toml
//! archs = ["mtrl", "single", "actor", "separate"]
//! seeds = [1, 2, 3, 4, 5]
//! samples = ["20M", "40M"]                  # budgets (see below)
//! threads = 1                               # engine threads per run
//! episodes = 64                             # evaluation episodes per task
//! results = "docs/RESULTS.md"
//! figure = "docs/figures/sweep-one-track.png"
//! archive = "docs/sweeps/one-track"         # optional: the committed record (archive.rs)
//! ```
//!
//! Budgets: each cell (arch, seed) is one run to the largest budget; a smaller budget is that
//! run's snapshot at the first update past it (`train --snapshot-every`), so the 20M column is
//! the 40M run at 20M, its learning rate not yet annealed (docs/DESIGN.md §16).

use crate::config::{Checker, ConfigError, Validate};
use anyhow::{bail, Context};
use serde::Deserialize;
use std::path::{Path, PathBuf};

/// The architectures `quadpilot train --arch` takes (a test holds this to train's own list).
pub const ARCHS: [&str; 4] = ["mtrl", "actor", "separate", "single"];

/// The grid file as written.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
struct GridFile {
    name: String,
    out: PathBuf,
    config_dir: PathBuf,
    #[serde(default)]
    train_config: Option<PathBuf>,
    archs: Vec<String>,
    seeds: Vec<u64>,
    samples: Vec<String>,
    threads: u64,
    episodes: u64,
    results: PathBuf,
    figure: PathBuf,
    #[serde(default)]
    archive: Option<PathBuf>,
}

/// A checked grid.
#[derive(Debug, Clone, PartialEq)]
pub struct Grid {
    pub name: String,
    pub out: PathBuf,
    pub config_dir: PathBuf,
    pub train_config: Option<PathBuf>,
    pub archs: Vec<String>,
    pub seeds: Vec<u64>,
    /// Ascending.
    pub budgets: Vec<u64>,
    pub threads: u64,
    pub episodes: u64,
    pub results: PathBuf,
    pub figure: PathBuf,
    /// Where finished cells' evaluations and curves are kept ([`super::archive`]).
    pub archive: Option<PathBuf>,
}

/// One run of the grid.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Cell {
    pub arch: String,
    pub seed: u64,
}

impl Cell {
    /// `ARCH:SEED`.
    pub fn parse(spec: &str) -> crate::Result<Self> {
        let Some((arch, seed)) = spec.split_once(':') else {
            bail!("{spec:?}: expected ARCH:SEED, e.g. mtrl:3");
        };
        let seed = seed
            .parse()
            .with_context(|| format!("{spec:?}: the seed {seed:?} is not a whole number"))?;
        Ok(Self {
            arch: arch.to_string(),
            seed,
        })
    }

    /// The cell's run folder under the grid's `out`.
    pub fn dir(&self, grid: &Grid) -> PathBuf {
        grid.out.join(format!("{}-s{}", self.arch, self.seed))
    }
}

impl Validate for GridFile {
    fn validate(&self, c: &mut Checker, p: &str) {
        if self.name.is_empty()
            || !self
                .name
                .chars()
                .all(|ch| ch.is_ascii_alphanumeric() || ch == '-' || ch == '_')
        {
            c.fail(
                p,
                "name",
                format!("{:?}: allowed letters, digits, - and _", self.name),
            );
        }
        if self.archs.is_empty() {
            c.fail(
                p,
                "archs",
                "empty; allowed: one or more of mtrl, actor, separate, single",
            );
        }
        for (i, a) in self.archs.iter().enumerate() {
            if !ARCHS.contains(&a.as_str()) {
                c.fail(
                    p,
                    &format!("archs[{i}]"),
                    format!("{a:?}; allowed: {}", ARCHS.join(", ")),
                );
            }
        }
        if self.seeds.is_empty() {
            c.fail(p, "seeds", "empty; allowed: one or more seeds");
        }
        if self.samples.is_empty() {
            c.fail(
                p,
                "samples",
                "empty; allowed: one or more budgets such as \"20M\"",
            );
        }
        for (i, s) in self.samples.iter().enumerate() {
            if let Err(e) = crate::config::parse_samples(s) {
                c.fail(p, &format!("samples[{i}]"), e);
            }
        }
        c.range_u(p, "threads", self.threads, 1, 256);
        c.range_u(p, "episodes", self.episodes, 1, 100_000);
    }
}

impl Grid {
    pub fn load(path: &Path) -> crate::Result<Self> {
        let f: GridFile = crate::config::load(path).map_err(|e: ConfigError| anyhow::anyhow!(e))?;
        let mut budgets: Vec<u64> = f
            .samples
            .iter()
            .filter_map(|s| crate::config::parse_samples(s).ok())
            .collect();
        budgets.sort_unstable();
        budgets.dedup();
        let mut seeds = f.seeds.clone();
        seeds.dedup();
        // Every cell would fail at its start on a missing config; say so once, here.
        if !f.config_dir.join("tasks.toml").is_file() {
            bail!(
                "{}: config_dir = {:?} holds no tasks.toml; allowed: a folder of quadpilot's config \
                 files (quadrotor, tasks, classical, train .toml), relative to the directory the \
                 sweep runs in",
                path.display(),
                f.config_dir
            );
        }
        if let Some(tc) = f.train_config.as_ref().filter(|tc| !tc.is_file()) {
            bail!(
                "{}: train_config = {tc:?} is not a file; allowed: a train.toml, relative to the \
                 directory the sweep runs in",
                path.display()
            );
        }
        Ok(Self {
            name: f.name,
            out: f.out,
            config_dir: f.config_dir,
            train_config: f.train_config,
            archs: f.archs,
            seeds,
            budgets,
            threads: f.threads,
            episodes: f.episodes,
            results: f.results,
            figure: f.figure,
            archive: f.archive,
        })
    }

    /// Every cell, seed by seed, each seed's architectures in the grid's order: a sweep
    /// stopped part-way has compared every architecture on the same seeds.
    pub fn cells(&self) -> Vec<Cell> {
        self.seeds
            .iter()
            .flat_map(|&s| {
                self.archs.iter().map(move |a| Cell {
                    arch: a.clone(),
                    seed: s,
                })
            })
            .collect()
    }

    /// The largest budget: what each cell's run trains to.
    pub fn target(&self) -> u64 {
        self.budgets.last().copied().unwrap_or(0)
    }

    /// The budgets below the target, which come from snapshots.
    pub fn snapshot_every(&self) -> Option<u64> {
        let below: Vec<u64> = self.budgets[..self.budgets.len().saturating_sub(1)].to_vec();
        below.iter().copied().reduce(gcd)
    }
}

/// The evaluation file of `budget` in a cell's folder (its run folder or its archive).
pub fn eval_file(dir: &Path, budget: u64) -> PathBuf {
    dir.join(format!("eval-{}.jsonl", budget_name(budget)))
}

fn gcd(a: u64, b: u64) -> u64 {
    if b == 0 {
        a
    } else {
        gcd(b, a % b)
    }
}

/// "20M" for 20,000,000 and the like (the name of a budget in tables and files).
pub fn budget_name(n: u64) -> String {
    if n % 1_000_000 == 0 {
        format!("{}M", n / 1_000_000)
    } else if n % 1000 == 0 {
        format!("{}k", n / 1000)
    } else {
        n.to_string()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write(text: &str) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("qp-grid-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        // One file per call: tests run in parallel, and two grids may have the same length.
        static N: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);
        let n = N.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        let p = dir.join(format!("g{n}.toml"));
        std::fs::write(&p, text).unwrap();
        p
    }

    const OK: &str = r#"
name = "t"
out = "runs/t"
config_dir = "config"
archs = ["mtrl", "single"]
seeds = [1, 2, 3]
samples = ["40M", "20M"]
threads = 1
episodes = 8
results = "R.md"
figure = "f.png"
"#;

    #[test]
    fn a_grid_makes_its_cells_and_budgets() {
        let g = Grid::load(&write(OK)).unwrap();
        assert_eq!(g.cells().len(), 6);
        assert_eq!(g.budgets, [20_000_000, 40_000_000]);
        assert_eq!(g.target(), 40_000_000);
        assert_eq!(g.snapshot_every(), Some(20_000_000));
        assert_eq!(g.cells()[3].dir(&g), PathBuf::from("runs/t/single-s2"));
        assert_eq!(g.cells()[4].dir(&g), PathBuf::from("runs/t/mtrl-s3"));
        assert_eq!(g.archive, None);
        assert_eq!(budget_name(20_000_000), "20M");
        assert_eq!(
            Cell::parse("mtrl:3").unwrap(),
            Cell {
                arch: "mtrl".into(),
                seed: 3
            }
        );
        assert!(Cell::parse("mtrl").is_err());
    }

    #[test]
    fn a_bad_grid_names_the_key() {
        let bad = OK.replace("\"single\"", "\"big\"");
        let e = Grid::load(&write(&bad)).unwrap_err().to_string();
        assert!(e.contains("archs[1]") && e.contains("allowed: mtrl"), "{e}");
        let bad = OK.replace("\"20M\"", "\"20Q\"");
        let e = Grid::load(&write(&bad)).unwrap_err().to_string();
        assert!(e.contains("samples[1]"), "{e}");
        let bad = OK.replace("config_dir = \"config\"", "config_dir = \"config/no-such\"");
        let e = Grid::load(&write(&bad)).unwrap_err().to_string();
        assert!(
            e.contains("config_dir") && e.contains("no tasks.toml"),
            "{e}"
        );
        let bad = format!("{OK}train_config = \"config/no-such.toml\"\n");
        let e = Grid::load(&write(&bad)).unwrap_err().to_string();
        assert!(
            e.contains("train_config") && e.contains("not a file"),
            "{e}"
        );
    }

    #[cfg(feature = "train")]
    #[test]
    fn the_arch_list_is_trains() {
        let names: Vec<&str> = crate::train::net::Arch::ALL
            .iter()
            .map(|a| a.name())
            .collect();
        assert_eq!(names, ARCHS);
    }
}
