//! The offboard controller daemon: `quadpilot fly`.

pub mod clock;
pub mod command;
pub mod commander;
pub mod config;
pub mod latest;
pub mod profile;
pub mod safety;
pub mod source;

/// Command-line arguments of `quadpilot fly`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// (not built yet)
    #[arg(trailing_var_arg = true, allow_hyphen_values = true, hide = true)]
    pub rest: Vec<String>,
}

pub fn run(_args: Args) -> crate::Result<()> {
    crate::not_built("fly", "7")
}
