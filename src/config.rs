//! Configuration files: TOML in, validated Rust structs out.
//!
//! Every config file of quadpilot goes through [`load`]: serde rejects unknown keys and missing
//! fields (each struct is `deny_unknown_fields`), then the struct's [`Validate`] impl checks
//! ranges with a [`Checker`]. Every error names the file, the dotted key and what is allowed, so a
//! user never has to guess which line broke a flight. The structs themselves live next to the
//! code that uses them (vehicle in `physics`, tasks in `tasks`, PPO in `train`, ...); this module
//! holds only the mechanism (and where the config directory is, and how a path in a file
//! resolves). The program file's aggregate of sections is [`crate::program`], above its users.

use serde::de::DeserializeOwned;
use std::fmt;
use std::path::{Path, PathBuf};

/// A configuration problem: which file, which key, what is wrong and what is allowed.
#[derive(Debug, Clone, PartialEq)]
pub struct ConfigError {
    pub file: PathBuf,
    /// Dotted key path, e.g. `vehicle.mass`; empty when the file itself is the problem.
    pub key: String,
    pub message: String,
}

impl fmt::Display for ConfigError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        if self.key.is_empty() {
            write!(f, "{}: {}", self.file.display(), self.message)
        } else {
            write!(
                f,
                "{}: `{}`: {}",
                self.file.display(),
                self.key,
                self.message
            )
        }
    }
}

impl std::error::Error for ConfigError {}

/// Range and consistency checks of a parsed config struct.
pub trait Validate {
    /// Report every problem through `c`; `prefix` is the dotted path of this struct in its file.
    fn validate(&self, c: &mut Checker, prefix: &str);
}

/// Collects the first validation error with its key, so [`load`] can name it.
#[derive(Debug, Default)]
pub struct Checker {
    first: Option<(String, String)>,
}

impl Checker {
    pub fn new() -> Self {
        Self::default()
    }

    /// Record a problem with `key` (joined to `prefix`) unless one was already recorded.
    pub fn fail(&mut self, prefix: &str, key: &str, message: impl Into<String>) {
        if self.first.is_none() {
            self.first = Some((join_key(prefix, key), message.into()));
        }
    }

    /// `value` must be finite and inside `[lo, hi]`.
    pub fn range(&mut self, prefix: &str, key: &str, value: f64, lo: f64, hi: f64) {
        if !value.is_finite() || value < lo || value > hi {
            self.fail(
                prefix,
                key,
                format!("{value} is out of range; allowed {lo} ..= {hi}"),
            );
        }
    }

    /// Every element of `values` must be finite and inside `[lo, hi]`.
    pub fn range_all(&mut self, prefix: &str, key: &str, values: &[f64], lo: f64, hi: f64) {
        for (i, v) in values.iter().enumerate() {
            self.range(prefix, &format!("{key}[{i}]"), *v, lo, hi);
        }
    }

    /// Integer range check.
    pub fn range_u(&mut self, prefix: &str, key: &str, value: u64, lo: u64, hi: u64) {
        if value < lo || value > hi {
            self.fail(
                prefix,
                key,
                format!("{value} is out of range; allowed {lo} ..= {hi}"),
            );
        }
    }

    /// `value` must be one of `allowed`.
    pub fn one_of(&mut self, prefix: &str, key: &str, value: &str, allowed: &[&str]) {
        if !allowed.contains(&value) {
            self.fail(
                prefix,
                key,
                format!("{value:?} is not allowed; allowed: {}", allowed.join(", ")),
            );
        }
    }

    pub fn into_result(self, file: &Path) -> Result<(), ConfigError> {
        match self.first {
            None => Ok(()),
            Some((key, message)) => Err(ConfigError {
                file: file.to_path_buf(),
                key,
                message,
            }),
        }
    }
}

/// `prefix.key`, or `key` when the prefix is empty.
pub fn join_key(prefix: &str, key: &str) -> String {
    if prefix.is_empty() {
        key.to_string()
    } else {
        format!("{prefix}.{key}")
    }
}

/// Read, parse and validate a TOML config file.
pub fn load<T: DeserializeOwned + Validate>(path: &Path) -> Result<T, ConfigError> {
    let text = std::fs::read_to_string(path).map_err(|e| {
        let mut message = format!("cannot read file: {e}");
        let dir = config_dir();
        if e.kind() == std::io::ErrorKind::NotFound && path.starts_with(&dir.path) {
            message.push_str(&format!("; config directory: {dir}"));
        }
        ConfigError {
            file: path.to_path_buf(),
            key: String::new(),
            message,
        }
    })?;
    parse(path, &text)
}

/// Parse and validate TOML text; `path` is used only to name the file in errors.
pub fn parse<T: DeserializeOwned + Validate>(path: &Path, text: &str) -> Result<T, ConfigError> {
    let value: T = toml::from_str(text).map_err(|e| toml_error(path, text, e))?;
    let mut c = Checker::new();
    value.validate(&mut c, "");
    c.into_result(path)?;
    Ok(value)
}

/// Turn a toml/serde error into a [`ConfigError`] that names the key where toml knows it.
fn toml_error(path: &Path, text: &str, e: toml::de::Error) -> ConfigError {
    let message = e.message().trim().to_string();
    // serde's messages for unknown/missing fields already name the field; add the line so the
    // table it sits in can be found.
    let location = e
        .span()
        .map(|s| {
            let line = text[..s.start.min(text.len())].matches('\n').count() + 1;
            format!(" (line {line})")
        })
        .unwrap_or_default();
    // The span points into the offending `key = value` line for bad values and unknown keys,
    // and at the table for missing keys (then serde's message names the key in backticks).
    let mut key = e
        .span()
        .filter(|_| !message.starts_with("missing field"))
        .and_then(|s| line_key(text, s.start))
        .unwrap_or_else(|| key_from_message(&message));
    if let (Some(span), false) = (e.span(), key.is_empty()) {
        let table = enclosing_table(&text[..span.end.min(text.len())]);
        if !table.is_empty() {
            key = format!("{table}.{key}");
        }
    }
    ConfigError {
        file: path.to_path_buf(),
        key,
        message: format!("{message}{location}"),
    }
}

/// The key of the `key = value` line holding byte `at`, if that line is one.
fn line_key(text: &str, at: usize) -> Option<String> {
    let at = at.min(text.len());
    let start = text[..at].rfind('\n').map_or(0, |i| i + 1);
    let end = text[at..].find('\n').map_or(text.len(), |i| at + i);
    let line = text[start..end].trim();
    if line.starts_with('[') || line.starts_with('#') {
        return None;
    }
    let (key, _) = line.split_once('=')?;
    let key = key.trim().trim_matches('"');
    (!key.is_empty()).then(|| key.to_string())
}

/// The `[table]` header in force at the end of `before` (empty at top level).
fn enclosing_table(before: &str) -> String {
    before
        .lines()
        .rev()
        .map(str::trim)
        .find(|l| l.starts_with('[') && !l.starts_with("[["))
        .map(|l| {
            l.trim_start_matches('[')
                .split(']')
                .next()
                .unwrap_or("")
                .trim()
                .to_string()
        })
        .unwrap_or_default()
}

/// serde spells the offending field in backticks: ``unknown field `foo`, expected ...``.
fn key_from_message(message: &str) -> String {
    let mut parts = message.split('`');
    parts.next();
    parts.next().unwrap_or_default().to_string()
}

/// Where the config directory was found (the lookup order of [`config_dir`]).
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum DirSource {
    /// `--config-dir DIR`.
    Flag,
    /// `QUADPILOT_CONFIG_DIR`.
    Env,
    /// `./config` in the working directory (a checkout).
    WorkingDir,
    /// `/etc/quadpilot` (the installed layout).
    System,
    /// None of them exists; the files are looked for in `./config` and the error says so.
    NotFound,
}

/// The config directory and how it was chosen.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ConfigDir {
    pub path: PathBuf,
    pub source: DirSource,
}

/// The system-wide config directory of an installed quadpilot (the Debian package's).
pub const SYSTEM_CONFIG_DIR: &str = "/etc/quadpilot";

static FLAG_DIR: std::sync::OnceLock<PathBuf> = std::sync::OnceLock::new();

/// Set the config directory given on the command line (`--config-dir`); first call wins.
/// `main` calls it before any subcommand runs.
pub fn set_config_dir(dir: PathBuf) {
    let _ = FLAG_DIR.set(dir);
}

/// Find the config directory: `--config-dir`, then `QUADPILOT_CONFIG_DIR`, then `./config`,
/// then `/etc/quadpilot`. Never the build tree: a copied binary reads the config of the place
/// it runs in or of the system, not of the checkout it was compiled in. A directory named by
/// the flag or the variable is taken as given (a missing one fails where its files are read,
/// naming it).
pub fn config_dir() -> ConfigDir {
    let env = std::env::var_os("QUADPILOT_CONFIG_DIR").filter(|v| !v.is_empty());
    lookup(
        FLAG_DIR.get().cloned(),
        env.map(PathBuf::from),
        Path::new("config"),
        Path::new(SYSTEM_CONFIG_DIR),
    )
}

fn lookup(flag: Option<PathBuf>, env: Option<PathBuf>, local: &Path, system: &Path) -> ConfigDir {
    let found = |path: PathBuf, source| ConfigDir { path, source };
    if let Some(p) = flag {
        return found(p, DirSource::Flag);
    }
    if let Some(p) = env {
        return found(p, DirSource::Env);
    }
    if local.is_dir() {
        return found(local.to_path_buf(), DirSource::WorkingDir);
    }
    if system.is_dir() {
        return found(system.to_path_buf(), DirSource::System);
    }
    found(local.to_path_buf(), DirSource::NotFound)
}

/// The directory that holds the config files (see [`config_dir`]).
pub fn default_config_dir() -> PathBuf {
    config_dir().path
}

impl fmt::Display for ConfigDir {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let how = match self.source {
            DirSource::Flag => "from --config-dir",
            DirSource::Env => "from QUADPILOT_CONFIG_DIR",
            DirSource::WorkingDir => "./config of the working directory",
            DirSource::System => "the system directory",
            DirSource::NotFound => {
                "not found: no --config-dir, no QUADPILOT_CONFIG_DIR, no ./config, no /etc/quadpilot"
            }
        };
        write!(f, "{} ({how})", self.path.display())
    }
}

/// A path read from a config file: relative ones are relative to the folder of the file that
/// names them (`dir`), so a config directory works wherever it is installed; `..` is folded
/// lexically so logs show `policies/mtrl.onnx`, not `config/../policies/mtrl.onnx`. Empty stays
/// empty (a key that names no file).
pub fn resolve_path(dir: &Path, value: &str) -> String {
    if value.is_empty() || Path::new(value).is_absolute() {
        return value.to_string();
    }
    let mut out = PathBuf::new();
    for part in dir.join(value).components() {
        match part {
            std::path::Component::CurDir => {}
            std::path::Component::ParentDir => {
                let last = out.components().next_back();
                match last {
                    Some(std::path::Component::Normal(_)) => {
                        out.pop();
                    }
                    Some(std::path::Component::RootDir) => {}
                    _ => out.push(".."),
                }
            }
            other => out.push(other),
        }
    }
    if out.as_os_str().is_empty() {
        ".".into()
    } else {
        out.display().to_string()
    }
}

/// The folder of a config file (`.` for a bare file name).
pub fn folder_of(file: &Path) -> PathBuf {
    file.parent()
        .filter(|d| !d.as_os_str().is_empty())
        .map(Path::to_path_buf)
        .unwrap_or_else(|| PathBuf::from("."))
}

/// `40M`, `500k`, `1000000`.
pub fn parse_samples(s: &str) -> Result<u64, String> {
    let t = s.trim();
    let (num, mult) = match t.chars().last() {
        Some('k' | 'K') => (&t[..t.len() - 1], 1e3),
        Some('M' | 'm') => (&t[..t.len() - 1], 1e6),
        Some('G' | 'g') => (&t[..t.len() - 1], 1e9),
        _ => (t, 1.0),
    };
    let v: f64 = num
        .parse()
        .map_err(|_| format!("{s:?} is not a sample count; allowed e.g. 40M, 500k, 100000"))?;
    let n = v * mult;
    if !(n >= 1.0 && n <= 1e12) {
        return Err(format!("{s:?}: allowed 1 ..= 1e12 samples"));
    }
    Ok(n.round() as u64)
}

/// A sample count that may be none: `0`, or what [`parse_samples`] takes.
pub fn parse_samples_or_zero(s: &str) -> Result<u64, String> {
    if s.trim() == "0" {
        return Ok(0);
    }
    parse_samples(s).map_err(|e| format!("{e}, or 0"))
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde::Deserialize;

    #[test]
    fn a_sample_count_or_zero() {
        assert_eq!(parse_samples_or_zero("0"), Ok(0));
        assert_eq!(parse_samples_or_zero("2M"), Ok(2_000_000));
        assert!(parse_samples("0").is_err());
        let e = parse_samples_or_zero("-1").unwrap_err();
        assert!(e.contains("or 0"), "{e}");
    }

    #[derive(Debug, Deserialize)]
    #[serde(deny_unknown_fields)]
    struct Inner {
        gain: f64,
    }

    #[derive(Debug, Deserialize)]
    #[serde(deny_unknown_fields)]
    struct Outer {
        name: String,
        inner: Inner,
    }

    impl Validate for Outer {
        fn validate(&self, c: &mut Checker, prefix: &str) {
            c.one_of(prefix, "name", &self.name, &["a", "b"]);
            c.range(
                &join_key(prefix, "inner"),
                "gain",
                self.inner.gain,
                0.0,
                1.0,
            );
        }
    }

    fn err(text: &str) -> ConfigError {
        parse::<Outer>(Path::new("x.toml"), text).unwrap_err()
    }

    #[test]
    fn unknown_key_is_named() {
        let e = err("name = \"a\"\n[inner]\ngain = 0.5\nbogus = 1\n");
        assert_eq!(e.key, "inner.bogus");
        assert!(e.to_string().contains("x.toml"), "{e}");
        assert!(e.message.contains("expected"), "{e}");
    }

    #[test]
    fn missing_key_is_named() {
        let e = err("name = \"a\"\n[inner]\n");
        assert!(e.key == "gain" || e.key == "inner.gain", "{}", e.key);
        assert!(e.message.contains("missing"), "{e}");
    }

    #[test]
    fn out_of_range_names_key_and_range() {
        let e = err("name = \"a\"\n[inner]\ngain = 2.0\n");
        assert_eq!(e.key, "inner.gain");
        assert!(e.message.contains("0 ..= 1"), "{e}");
    }

    #[test]
    fn bad_enum_lists_allowed() {
        let e = err("name = \"c\"\n[inner]\ngain = 0.5\n");
        assert_eq!(e.key, "name");
        assert!(e.message.contains("allowed: a, b"), "{e}");
    }

    #[test]
    fn missing_file_is_named() {
        let e = load::<Outer>(Path::new("/nonexistent/q.toml")).unwrap_err();
        assert!(e.to_string().contains("/nonexistent/q.toml"));
        assert!(e.message.contains("cannot read"));
    }

    #[test]
    fn config_dir_lookup_order_is_flag_env_local_system() {
        let tmp = std::env::temp_dir().join(format!("qp-cfgdir-{}", std::process::id()));
        let local = tmp.join("config");
        let system = tmp.join("etc");
        let none = tmp.join("none");
        let d = |f: Option<&str>, e: Option<&str>, l: &Path, s: &Path| {
            lookup(f.map(PathBuf::from), e.map(PathBuf::from), l, s)
        };
        // Nothing exists: ./config, said as not found.
        let r = d(None, None, &local, &system);
        assert_eq!(r.source, DirSource::NotFound);
        assert!(r.to_string().contains("not found"), "{r}");
        std::fs::create_dir_all(&system).unwrap();
        assert_eq!(d(None, None, &local, &system).source, DirSource::System);
        std::fs::create_dir_all(&local).unwrap();
        assert_eq!(d(None, None, &local, &system).path, local);
        assert_eq!(d(None, Some("/e"), &local, &system).source, DirSource::Env);
        let r = d(Some("/f"), Some("/e"), &local, &system);
        assert_eq!((r.path, r.source), (PathBuf::from("/f"), DirSource::Flag));
        // A missing directory named on purpose is taken as given.
        assert_eq!(
            d(None, Some(none.to_str().unwrap()), &local, &system).path,
            none
        );
        let _ = std::fs::remove_dir_all(&tmp);
    }

    #[test]
    fn relative_paths_resolve_against_the_files_folder() {
        let etc = Path::new("/etc/quadpilot");
        assert_eq!(
            resolve_path(etc, "policies/mtrl.onnx"),
            "/etc/quadpilot/policies/mtrl.onnx"
        );
        assert_eq!(
            resolve_path(Path::new("config"), "../policies/m.onnx"),
            "policies/m.onnx"
        );
        assert_eq!(resolve_path(Path::new("config"), "../../x"), "../x");
        assert_eq!(resolve_path(Path::new("/a/b"), "../../../x"), "/x");
        assert_eq!(
            resolve_path(etc, "/usr/share/quadpilot/p.onnx"),
            "/usr/share/quadpilot/p.onnx"
        );
        assert_eq!(resolve_path(etc, ""), "");
        assert_eq!(resolve_path(Path::new("."), "flights"), "flights");
        assert_eq!(resolve_path(Path::new("config"), ".."), ".");
        assert_eq!(folder_of(Path::new("quadpilot.toml")), PathBuf::from("."));
        assert_eq!(
            folder_of(Path::new("/etc/q/quadpilot.toml")),
            PathBuf::from("/etc/q")
        );
    }
}
