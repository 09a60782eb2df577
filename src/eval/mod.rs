//! Evaluation with the paper's metrics (SPEC section 6): `quadpilot eval`.

/// Command-line arguments of `quadpilot eval`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// (not built yet)
    #[arg(trailing_var_arg = true, allow_hyphen_values = true, hide = true)]
    pub rest: Vec<String>,
}

pub fn run(_args: Args) -> crate::Result<()> {
    crate::not_built("eval", "3")
}
