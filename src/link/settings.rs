//! `[link]` of `config/quadpilot.toml`: how the daemon reaches the flight controller and the
//! motion-capture system. Parsed and range-checked here; the connection string is parsed with
//! [`Endpoint`] so a typo is caught when the file loads, not when the vehicle is on the pad.

use super::connection::Endpoint;
use super::mavlink::modes::AutopilotKind;
use super::thrust_curve::ThrustCurveConfig;
use crate::config::{join_key, Checker, Validate};
use crate::frames::MocapWorld;
use serde::{Deserialize, Serialize};
use std::net::SocketAddr;

/// `[link]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LinkConfig {
    /// Connection string to the flight controller.
    pub connection: String,
    /// Which stack the flight controller runs (mode numbers and thrust semantics).
    pub autopilot: AutopilotKind,
    pub system_id: u8,
    pub component_id: u8,
    pub target_system: u8,
    pub target_component: u8,
    pub heartbeat_hz: f64,
    pub command_timeout_s: f64,
    pub command_retries: u32,
    pub thrust_curve: ThrustCurveConfig,
    /// `[link.streams]`: the state streams asked for at connect and the rates they must keep.
    pub streams: super::streams::StreamsConfig,
    pub vicon: ViconInputConfig,
    /// MAVLink 2 signing: the link's secret key file ("" = unsigned). When set, every frame
    /// sent is signed and every unsigned, badly signed or replayed frame received is refused.
    pub signing_key: String,
    /// The signature's link id (MAVLink's per-link number, 0..=255).
    pub signing_link_id: u8,
}

/// `[link.vicon]`: where the Vicon Tracker UDP Object Stream arrives.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ViconInputConfig {
    /// Local address to listen on, e.g. `0.0.0.0:51001`.
    pub listen: String,
    /// Tracker object name of the vehicle.
    pub object: String,
    pub world: MocapWorld,
}

impl LinkConfig {
    /// The link's signing, read from [`Self::signing_key`] (`None`: unsigned). The daemon lets
    /// nothing through unsigned.
    pub fn signer(&self) -> Result<Option<super::signing::Signer>, String> {
        if self.signing_key.is_empty() {
            return Ok(None);
        }
        let key = super::signing::LinkKey::load(std::path::Path::new(&self.signing_key))
            .map_err(|e| format!("[link] signing_key: {e}"))?;
        Ok(Some(super::signing::Signer::new(
            key,
            self.signing_link_id,
            &[],
        )))
    }

    /// The parsed connection string (validated at load, so this only fails on hand-built
    /// structs).
    pub fn endpoint(&self) -> Result<Endpoint, super::connection::EndpointError> {
        self.connection.parse()
    }
}

impl ViconInputConfig {
    pub fn listen_addr(&self) -> Result<SocketAddr, std::net::AddrParseError> {
        self.listen.parse()
    }
}

impl Validate for LinkConfig {
    fn validate(&self, c: &mut Checker, prefix: &str) {
        if let Err(e) = self.endpoint() {
            c.fail(prefix, "connection", e.to_string());
        }
        c.range_u(prefix, "system_id", self.system_id as u64, 1, 255);
        c.range_u(prefix, "target_system", self.target_system as u64, 1, 255);
        c.range(prefix, "heartbeat_hz", self.heartbeat_hz, 0.2, 50.0);
        c.range(
            prefix,
            "command_timeout_s",
            self.command_timeout_s,
            0.01,
            10.0,
        );
        c.range_u(
            prefix,
            "command_retries",
            self.command_retries as u64,
            0,
            20,
        );
        validate_thrust_curve(&self.thrust_curve, c, &join_key(prefix, "thrust_curve"));
        self.streams.validate(c, &join_key(prefix, "streams"));
        let p = join_key(prefix, "vicon");
        if self.vicon.listen_addr().is_err() {
            c.fail(
                &p,
                "listen",
                format!(
                    "{:?} is not an IP:PORT socket address (e.g. \"0.0.0.0:51001\")",
                    self.vicon.listen
                ),
            );
        }
        validate_object_name(&self.vicon.object, c, &p, "object");
    }
}

pub(crate) fn validate_thrust_curve(t: &ThrustCurveConfig, c: &mut Checker, prefix: &str) {
    c.range(prefix, "hover_throttle", t.hover_throttle, 0.02, 0.95);
    c.range(prefix, "model_factor", t.model_factor, 0.0, 1.0);
}

pub(crate) fn validate_object_name(name: &str, c: &mut Checker, prefix: &str, key: &str) {
    if name.is_empty() || name.len() > 24 {
        c.fail(
            prefix,
            key,
            format!(
                "{name:?} is {} bytes; allowed 1 ..= 24 (Vicon's name field)",
                name.len()
            ),
        );
    }
}
