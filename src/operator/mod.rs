//! Operator control of a flying daemon over a local socket, and its client `quadpilot ctl`.
//!
//! - [`protocol`]: the line-delimited JSON wire format as pure functions on bytes (framing,
//!   parsing with errors that name the field and the allowed values, answers).
//! - [`server`]: the daemon's end, a Unix domain socket on a thread of its own, bounded in every
//!   direction, feeding the control loop's non-blocking command seam ([`command`], with [`latest`] for the status).
//! - [`client`]: `quadpilot ctl`, a thin client of the same protocol.
//! - [`config`]: `[operator]` of `config/quadpilot.toml`.
//!
//! docs/OPERATOR.md describes the protocol for users and scripts.

pub mod client;
pub mod command;
pub mod config;
pub mod latest;
pub mod protocol;
pub mod server;

pub use client::{run, Args};
