//! The wire: MAVLink and motion-capture formats and the connections that carry them. Shared by
//! the daemon (`fly`) and the flight-controller emulator (`sitl`), so both speak exactly the
//! same bytes.
//!
//! - [`codec`]: MAVLink 2 frames <-> bytes, every bad frame classified (no I/O).
//! - [`mavlink`]: messages <-> domain types, pure functions, one file per idea (modes,
//!   setpoint, state, commands, status).
//! - [`thrust_curve`]: normalised throttle <-> newtons, calibrated by hover throttle.
//! - [`hover_throttle`]: the in-flight estimate of that hover throttle (the daemon flies it;
//!   `eval --robustness --hover-estimate` flies the same code).
//! - [`signing`]: MAVLink 2 message signing: the key file, signing and judging frames.
//! - [`params`]: the parameter protocol's value encodings (PX4, ArduPilot) and name field.
//! - [`streams`]: the state streams the daemon asks the autopilot for, and their measured rates.
//! - [`connection`]: connection strings and the tokio transports (UDP, TCP, serial).
//! - [`vicon`]: the Vicon Tracker UDP Object Stream codec.
//! - [`LinkConfig`]: the `[link]` section of `config/quadpilot.toml`.

pub mod codec;
pub mod connection;
pub mod hover_throttle;
pub mod mavlink;
pub mod params;
pub mod signing;
pub mod streams;
pub mod thrust_curve;
pub mod vicon;

mod settings;
pub(crate) use settings::validate_object_name;
pub use settings::{LinkConfig, ViconInputConfig};
