//! The program file `config/quadpilot.toml` as a whole, and the one place a subcommand's view
//! of it is read.
//!
//! Each section is owned by the module that uses it (`[link]` by `link`, `[sitl]` by `sitl`,
//! `[fly]` and `[safety]` by `fly`, `[operator]` by `operator`), and [`crate::config`] is only
//! the mechanism, so the aggregate sits above every section's owner (ARCHITECTURE.md,
//! "Layering"): this module loads and validates the whole file, resolves the paths in it
//! against its folder (so `/etc/quadpilot` works as well as a checkout's `config/`; paths on
//! the command line stay relative to the working directory), and hands each subcommand the
//! sections it uses, with the files next to it.

use crate::config::{default_config_dir, folder_of, join_key, resolve_path};
use crate::config::{Checker, ConfigError, Validate};
use crate::control::ClassicalConfig;
use crate::physics::QuadrotorFile;
use crate::tasks::TasksConfig;
use std::path::{Path, PathBuf};

/// The program file `config/quadpilot.toml`: every section, each checked by its owner.
#[derive(Debug, Clone, PartialEq, serde::Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields)]
pub struct ProgramFile {
    pub link: crate::link::LinkConfig,
    pub sitl: crate::sitl::SitlConfig,
    pub fly: crate::fly::config::FlyConfig,
    pub safety: crate::fly::safety::SafetyConfig,
    pub operator: crate::operator::config::OperatorConfig,
}

impl Validate for ProgramFile {
    fn validate(&self, c: &mut Checker, prefix: &str) {
        self.link.validate(c, &join_key(prefix, "link"));
        self.sitl.validate(c, &join_key(prefix, "sitl"));
        self.fly.validate(c, &join_key(prefix, "fly"));
        self.safety.validate(c, &join_key(prefix, "safety"));
        self.operator.validate(c, &join_key(prefix, "operator"));
    }
}

impl ProgramFile {
    /// The file as written (paths in it not resolved).
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        crate::config::load(path)
    }

    /// `quadpilot.toml` from the default config directory, as written.
    pub fn load_default() -> Result<Self, ConfigError> {
        Self::load(&default_config_dir().join("quadpilot.toml"))
    }

    /// The file with every path in it resolved against the file's folder.
    pub fn load_resolved(path: &Path) -> Result<Self, ConfigError> {
        let mut program = Self::load(path)?;
        program.resolve_paths(&folder_of(path));
        Ok(program)
    }

    /// Resolve every path the file names against `folder` (absolute paths stay as they are).
    pub fn resolve_paths(&mut self, folder: &Path) {
        let resolve = |p: &mut String| *p = resolve_path(folder, p);
        resolve(&mut self.fly.policy);
        resolve(&mut self.fly.log_dir);
        resolve(&mut self.link.signing_key);
        resolve(&mut self.operator.socket);
        resolve(&mut self.sitl.signing_key);
        if let Some(p) = &self.sitl.log_path {
            self.sitl.log_path = Some(resolve_path(folder, &p.to_string_lossy()).into());
        }
    }

    /// The daemon's sections.
    pub fn daemon(self) -> crate::fly::DaemonConfig {
        crate::fly::DaemonConfig {
            link: self.link,
            fly: self.fly,
            safety: self.safety,
            operator: self.operator,
        }
    }
}

/// The program file a subcommand reads: the one on its command line, else the config
/// directory's (`--config-dir`, `QUADPILOT_CONFIG_DIR`, `./config`, `/etc/quadpilot`).
pub fn program_path(flag: Option<&Path>) -> PathBuf {
    flag.map(Path::to_path_buf)
        .unwrap_or_else(|| default_config_dir().join("quadpilot.toml"))
}

/// Everything `fly` reads from disk (the program file and the vehicle, tasks and classical
/// files next to it), with the command line's overrides applied; checked before anything
/// opens a socket.
pub fn load_fly(args: &crate::fly::Args) -> crate::Result<crate::fly::Loaded> {
    let program_path = program_path(args.config.as_deref());
    let program = ProgramFile::load_resolved(&program_path)?;
    let dir = folder_of(&program_path);
    let vehicle = QuadrotorFile::load(&dir.join("quadrotor.toml"))?;
    let tasks = TasksConfig::load(&dir.join("tasks.toml"))?;
    let classical = ClassicalConfig::load(&dir.join("classical.toml"))?;
    crate::fly::Loaded::new(
        program.daemon(),
        program_path,
        vehicle,
        tasks,
        classical,
        args,
    )
}

/// `quadpilot fly`.
pub fn fly(args: crate::fly::Args) -> crate::Result<()> {
    let loaded = load_fly(&args)?;
    crate::fly::run(args, loaded)
}

/// `quadpilot eval`; with `--robustness --hover-estimate` it flies the daemon's thrust curve
/// and hover-throttle estimate from the program file next to the eval's configs (`--config
/// DIR`, else the config directory).
pub fn eval(args: crate::eval::Args) -> crate::Result<()> {
    let daemon = if args.hover_estimate {
        let path = match &args.config {
            Some(dir) => dir.join("quadpilot.toml"),
            None => program_path(None),
        };
        let program = ProgramFile::load(&path)?;
        Some(crate::eval::DaemonCurve {
            curve: program.link.thrust_curve,
            estimate: program.fly.hover_estimate,
        })
    } else {
        None
    };
    crate::eval::run(args, daemon)
}

/// `quadpilot sitl` (the emulator) with the program file's `[sitl]` section.
pub fn sitl(args: crate::sitl::Args) -> crate::Result<()> {
    let program = ProgramFile::load_resolved(&program_path(args.config.as_deref()))?;
    crate::sitl::run(args, program.sitl)
}

/// `quadpilot ctl`: to `--socket`, else to the program file's `[operator] socket`.
pub fn ctl(args: crate::operator::Args) -> crate::Result<()> {
    let socket = match &args.socket {
        Some(s) => s.clone(),
        None => {
            let program = ProgramFile::load_resolved(&program_path(args.config.as_deref()))?;
            PathBuf::from(program.operator.socket)
        }
    };
    crate::operator::run(args, &socket)
}

/// What `quadpilot --print-config-paths` says: where the config directory was found, each
/// file the daemon, the emulator, eval and train read there, and the files the program file
/// names, each resolved as `fly` resolves it and marked found or missing (and why a file
/// does not load).
pub fn config_paths_report() -> String {
    let dir = crate::config::config_dir();
    let mut out = format!("config directory: {dir}\n");
    let mark = |p: &Path| if p.exists() { "found" } else { "MISSING" };
    let mut line = |what: &str, p: &Path, problem: Option<String>| {
        let status = match problem {
            Some(e) => format!("does not load: {e}"),
            None => mark(p).to_string(),
        };
        out.push_str(&format!("  {what:<22} {}  ({status})\n", p.display()));
    };
    let program_path = dir.path.join("quadpilot.toml");
    for f in [
        "quadrotor.toml",
        "tasks.toml",
        "classical.toml",
        "train.toml",
    ] {
        line(f, &dir.path.join(f), None);
    }
    let args = crate::fly::Args {
        config: Some(program_path.clone()),
        ..crate::fly::Args::default()
    };
    match load_fly(&args) {
        Ok(l) => {
            line("quadpilot.toml", &program_path, None);
            let f = &l.program.fly;
            line("[fly] policy", Path::new(&f.policy), None);
            line("[fly] log_dir", Path::new(&f.log_dir), None);
            let key = &l.program.link.signing_key;
            if !key.is_empty() {
                line("[link] signing_key", Path::new(key), None);
            }
            line("racing track", &l.tasks.track_path, None);
            let socket = Path::new(&l.program.operator.socket);
            let note = if socket.exists() {
                "a daemon's socket is there now"
            } else {
                "made by the daemon when it starts"
            };
            out.push_str(&format!(
                "  {:<22} {}  ({note})\n",
                "[operator] socket",
                socket.display()
            ));
        }
        Err(e) => line("quadpilot.toml", &program_path, Some(format!("{e:#}"))),
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paths_resolve_against_the_files_folder_and_absolute_ones_stay() {
        let mut p = ProgramFile::load_default().unwrap();
        p.fly.policy = "../policies/x.onnx".into();
        p.fly.log_dir = "/var/log/quadpilot".into();
        p.sitl.log_path = Some("truth.csv".into());
        p.resolve_paths(Path::new("/etc/quadpilot"));
        assert_eq!(p.fly.policy, "/etc/policies/x.onnx");
        assert_eq!(p.fly.log_dir, "/var/log/quadpilot");
        assert_eq!(
            p.sitl.log_path.as_deref(),
            Some(Path::new("/etc/quadpilot/truth.csv"))
        );
    }

    #[test]
    fn the_program_path_is_the_flags_else_the_config_directorys() {
        assert_eq!(
            program_path(Some(Path::new("a/b.toml"))),
            PathBuf::from("a/b.toml")
        );
        assert!(program_path(None).ends_with("quadpilot.toml"));
    }
}
