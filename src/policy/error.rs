//! Why a policy file was refused. One type for every refusal of the loader, so the daemon, eval
//! and tests all see the same message naming the file, the metadata key or graph part that is
//! wrong, what the file says and what this build and vehicle config expect.

use std::fmt;
use std::path::PathBuf;

/// A policy file that quadpilot will not run, and why.
#[derive(Debug)]
pub struct PolicyFileError {
    pub path: PathBuf,
    pub problem: Problem,
}

impl fmt::Display for PolicyFileError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "policy file {}: {}", self.path.display(), self.problem)
    }
}

// The problem's text already carries the I/O error, so no `source` (it would print twice).
impl std::error::Error for PolicyFileError {}

/// What is wrong with a policy file. Variants name the metadata key (see `docs/POLICY_FILE.md`)
/// or graph element at fault.
#[derive(Debug, thiserror::Error)]
pub enum Problem {
    #[error("cannot read it: {0}")]
    Io(#[source] std::io::Error),
    #[error("is not a regular file")]
    NotAFile,
    #[error("is not an ONNX model: {0}")]
    NotOnnx(String),
    #[error(
        "is an ONNX model but not a quadpilot policy: it has no `quadpilot.*` metadata_props \
         (policies are written by quadpilot's exporter, `policy::export`)"
    )]
    NotQuadpilot,
    #[error("metadata key `{key}` is missing")]
    MissingKey { key: String },
    #[error("metadata key `{key}` = {value:?} is invalid: {reason}")]
    BadValue {
        key: String,
        value: String,
        reason: String,
    },
    #[error(
        "metadata key `{key}` is not part of policy format {version}; allowed keys: {allowed}"
    )]
    UnknownKey {
        key: String,
        version: u32,
        allowed: String,
    },
    #[error(
        "policy format version {found} is not supported; this build reads version {supported} \
         (re-export the policy with this build)"
    )]
    FormatVersion { found: String, supported: u32 },
    /// The file disagrees with the observation/action layout compiled into this build.
    #[error("`{key}`: the file says {file:?}, this build of quadpilot expects {code:?}")]
    Layout {
        key: String,
        file: String,
        code: String,
    },
    /// The file was trained for another vehicle, action mapping or control rate than the
    /// vehicle config describes.
    #[error(
        "`{key}`: the policy was trained for {file}, the vehicle config has `{config_key}` = \
         {config} (allowed relative difference {tolerance:e})"
    )]
    Vehicle {
        key: String,
        config_key: String,
        file: String,
        config: String,
        tolerance: f64,
    },
    /// The graph's declared inputs/outputs do not match what the metadata and code expect.
    #[error("graph {0}")]
    Graph(String),
    #[error("weight tensor `{name}` holds a non-finite value ({value}) at element {index}")]
    NonFinite {
        name: String,
        index: usize,
        value: f32,
    },
    #[error("tract cannot build a runnable plan from the graph: {0}")]
    Tract(String),
}
