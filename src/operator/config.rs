//! `[operator]` of `config/quadpilot.toml`: where the daemon's operator socket lives, who may
//! use it, and the bounds that keep a slow or hostile client from costing the daemon more than
//! a little CPU on a thread of its own.

use crate::config::{Checker, Validate};
use serde::{Deserialize, Serialize};

/// `[operator]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OperatorConfig {
    /// Serve the socket while `quadpilot fly` runs.
    pub enabled: bool,
    /// Path of the Unix domain socket (also where `quadpilot ctl` connects by default).
    pub socket: String,
    /// Permission bits of the socket file (who may connect at all), e.g. 0o600 or 0o660.
    pub mode: u32,
    /// Users allowed by their peer credentials; empty: only the daemon's own user.
    pub allowed_uids: Vec<u32>,
    /// Groups allowed (the peer's effective gid).
    pub allowed_gids: Vec<u32>,
    /// Clients connected at once; more are answered with an error and closed.
    pub max_clients: u32,
    /// Longest request line, bytes.
    pub max_line_bytes: u32,
    /// Requests per second per client, sustained (a client beyond it is read more slowly).
    pub max_requests_per_s: f64,
    /// Requests a client may send at once before the rate applies.
    pub burst: u32,
    /// Lines waiting to be written to one client; a client that lets more pile up is dropped
    /// (status stream lines are skipped instead).
    pub client_queue: u32,
    /// A client that does not take a line within this is dropped, s.
    pub write_timeout_s: f64,
    /// A client that sends nothing for this long (and watches nothing) is closed, s.
    pub idle_timeout_s: f64,
    /// Highest `watch` rate, Hz.
    pub max_watch_hz: f64,
    /// Allowed `height` targets, world ENU z, m.
    pub height_range_m: [f64; 2],
}

impl Validate for OperatorConfig {
    fn validate(&self, c: &mut Checker, prefix: &str) {
        if self.socket.is_empty() {
            c.fail(
                prefix,
                "socket",
                "must be a path, e.g. \"/run/quadpilot/ctl.sock\"",
            );
        } else if self.socket.len() > 100 {
            // sun_path holds 108 bytes with its NUL; keep a margin.
            c.fail(
                prefix,
                "socket",
                format!(
                    "{} bytes is too long for a Unix socket path; allowed at most 100",
                    self.socket.len()
                ),
            );
        }
        c.range_u(prefix, "mode", self.mode as u64, 0o000, 0o777);
        if self.mode & 0o600 != 0o600 {
            c.fail(
                prefix,
                "mode",
                format!(
                    "{:#o} lets the owner not read and write the socket; allowed: 0o600 ..= 0o777 with owner rw (0o600 owner only, 0o660 owner and group)",
                    self.mode
                ),
            );
        }
        c.range_u(prefix, "max_clients", self.max_clients as u64, 1, 64);
        c.range_u(
            prefix,
            "max_line_bytes",
            self.max_line_bytes as u64,
            256,
            65536,
        );
        c.range(
            prefix,
            "max_requests_per_s",
            self.max_requests_per_s,
            1.0,
            10000.0,
        );
        c.range_u(prefix, "burst", self.burst as u64, 1, 10000);
        c.range_u(prefix, "client_queue", self.client_queue as u64, 1, 4096);
        c.range(prefix, "write_timeout_s", self.write_timeout_s, 0.01, 60.0);
        c.range(prefix, "idle_timeout_s", self.idle_timeout_s, 0.1, 3600.0);
        c.range(prefix, "max_watch_hz", self.max_watch_hz, 0.1, 1000.0);
        c.range_all(
            prefix,
            "height_range_m",
            &self.height_range_m,
            -100.0,
            1000.0,
        );
        if self.height_range_m[0] >= self.height_range_m[1] {
            c.fail(
                prefix,
                "height_range_m",
                format!(
                    "[{}, {}] is empty; allowed: [low, high] with low < high",
                    self.height_range_m[0], self.height_range_m[1]
                ),
            );
        }
    }
}
