//! PPO training of the multi-task actor: `quadpilot train`.
//!
//! Map of this module:
//! - [`ppo`]: the algorithm — rollout storage, GAE, one full update and its diagnostics;
//!   [`ppo_config`]: its hyperparameters (`config/train.toml`); [`loss`]: the clipped
//!   objective of one sample with its gradient (used by [`ppo`] and [`engine`] alike).
//! - [`engine`]: the CPU engine that runs the networks for the rollout and computes minibatch
//!   gradients on a fixed number of threads ([`engine::Learner`]).
//! - [`net`]: the four architectures of docs/DESIGN.md §8 as trainable modules, and their export to
//!   the deployable `policy::network::ActorNetwork`.
//! - [`dense`], [`matmul`], [`activation`]: dense layers with manual backward, the matrix
//!   products (`gemm`), and the vectorised elementwise kernels (tanh).
//! - [`gaussian`]: the policy's action distribution. [`normalize`]: observation and reward
//!   normalisation. [`adam`]: Adam with global-norm clipping. [`init`]: seeded initialisation.
//! - [`checkpoint`]: lossless save/load of everything a resumed run needs.
//! - [`run`]: `quadpilot train` and `quadpilot export`.

pub mod activation;
pub mod adam;
pub mod checkpoint;
pub mod dense;
pub mod engine;
pub mod gaussian;
pub mod init;
pub mod loss;
pub mod matmul;
pub mod net;
pub mod normalize;
pub mod ppo;
pub mod ppo_config;

pub mod run;

pub use run::{export_checkpoint, run, Args, ExportArgs};
