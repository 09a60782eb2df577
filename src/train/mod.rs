//! PPO training of the multi-task actor: `quadpilot train`.
//!
//! Map of this module:
//! - [`ppo`]: the algorithm in one place — hyperparameters (`config/train.toml`), rollout
//!   storage, GAE, the clipped objective, one full update and its diagnostics.
//! - [`engine`]: the CPU engine that runs the networks for the rollout and computes minibatch
//!   gradients on a fixed number of threads ([`engine::Learner`]).
//! - [`net`]: the four architectures of SPEC 5 as trainable modules, and their export to the
//!   deployable `policy::network::ActorNetwork`.
//! - [`dense`], [`matmul`], [`activation`]: dense layers with manual backward, the matrix
//!   products (`gemm`), and the vectorised elementwise kernels (tanh).
//! - [`gaussian`]: the policy's action distribution. [`normalize`]: observation and reward
//!   normalisation. [`adam`]: Adam with global-norm clipping. [`init`]: seeded initialisation.
//! - [`checkpoint`]: lossless save/load of everything a resumed run needs.

pub mod activation;
pub mod adam;
pub mod checkpoint;
pub mod dense;
pub mod engine;
pub mod gaussian;
pub mod init;
pub mod matmul;
pub mod net;
pub mod normalize;
pub mod ppo;

/// Command-line arguments of `quadpilot train`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// (not built yet)
    #[arg(trailing_var_arg = true, allow_hyphen_values = true, hide = true)]
    pub rest: Vec<String>,
}

pub fn run(_args: Args) -> crate::Result<()> {
    crate::not_built("train", "4")
}
