//! quadpilot: fly quadrotors with one learned multi-task controller.
//!
//! The library holds every part of the program; `main.rs` only parses the command line and
//! calls in here. See ARCHITECTURE.md for the map and the invariants.

pub mod config;
pub mod control;
pub mod cpu;
pub mod eval;
pub mod flightlog;
pub mod fly;
pub mod frames;
pub mod fuzz;
pub mod link;
pub mod operator;
pub mod physics;
#[cfg(feature = "plot")]
pub mod plot;
pub mod policy;
pub mod program;
pub mod scenario;
pub mod sim;
pub mod sitl;
pub mod sweep;
pub mod tasks;
pub mod trace;
#[cfg(feature = "train")]
pub mod train;
pub mod training_log;

/// The error every subcommand returns to `main`, printed as a chain of causes.
pub type Result<T> = anyhow::Result<T>;

/// Why a part of the program is missing from this build (the daemon-only build leaves out
/// training and plots; see the `[features]` of Cargo.toml).
pub fn not_in_this_build(what: &str, feature: &str) -> anyhow::Error {
    anyhow::anyhow!(
        "{what} is not in this build of quadpilot (built without the `{feature}` feature, as the \
         daemon-only build is); use a full build (`cargo build --release`) for it"
    )
}

/// A subcommand that is not built yet says so plainly (and the process exits non-zero).
pub fn not_built(what: &str, issue: &str) -> Result<()> {
    anyhow::bail!("`quadpilot {what}` is not built yet (tracked in issue {issue})")
}
