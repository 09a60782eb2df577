//! The ONNX policy file: the actor as data, export, load through tract, metadata checks.
//!
//! - [`network`]: the actor as plain data with a reference forward pass.
//! - [`export`]: the actor and its [`PolicyMetadata`] written as one ONNX file.
//! - [`metadata`]: what the file says about itself (layouts, vehicle, rate, provenance) and the
//!   checks against this build and the vehicle config.
//! - [`OnnxPolicy`]: the production loader, running the file through tract.
//!
//! The file format is documented key by key in `docs/POLICY_FILE.md`.

pub mod controller;
mod error;
pub mod export;
pub mod import;
mod loader;
pub mod metadata;
pub mod network;

pub use controller::PolicyController;
pub use error::{PolicyFileError, Problem};
pub use loader::OnnxPolicy;
pub use metadata::{Expectations, PolicyMetadata, Provenance};
