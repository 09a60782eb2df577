//! Race tracks as data (`config/tracks/*.toml`) and the geometry of a square gate: its corners
//! (the racing observation), and what the segment between two positions does at its plane
//! (pass, crash on the frame, nothing).
//!
//! A gate is a zero-thickness square frame in a vertical plane. Its `yaw` is the heading of
//! travel through it; the normal `n = (cos yaw, sin yaw, 0)` points the way a pass goes.
//! Crossing the plane inside the opening along `n` is a pass; crossing it against `n` inside
//! the opening is nothing (no pass, no crash); crossing it on the frame (inside the outer square
//! but outside the opening) is a crash whichever way; outside the outer square is nothing.

use crate::config::{self, join_key, Checker, ConfigError, Validate};
use nalgebra::Vector3;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// One gate as written in a track file (docs/DESIGN.md §7.2 table: x, y, z, yaw in degrees, world
/// ENU).
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct GateSpec {
    pub x: f64,
    pub y: f64,
    pub z: f64,
    pub yaw_deg: f64,
}

/// A track file.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct TrackFile {
    pub name: String,
    /// Racing episodes start at rest, level, uniformly in `start_centre_m ± start_half_extent_m`.
    pub start_centre_m: [f64; 3],
    pub start_half_extent_m: [f64; 3],
    /// Leaving this box is a crash.
    pub arena_min_m: [f64; 3],
    pub arena_max_m: [f64; 3],
    pub gates: Vec<GateSpec>,
}

impl Validate for TrackFile {
    fn validate(&self, c: &mut Checker, prefix: &str) {
        if self.name.trim().is_empty() {
            c.fail(prefix, "name", "must not be empty");
        }
        c.range_all(prefix, "start_centre_m", &self.start_centre_m, -1e4, 1e4);
        c.range_all(
            prefix,
            "start_half_extent_m",
            &self.start_half_extent_m,
            0.0,
            1e3,
        );
        c.range_all(prefix, "arena_min_m", &self.arena_min_m, -1e4, 1e4);
        c.range_all(prefix, "arena_max_m", &self.arena_max_m, -1e4, 1e4);
        for k in 0..3 {
            let lo = self.start_centre_m[k] - self.start_half_extent_m[k];
            let hi = self.start_centre_m[k] + self.start_half_extent_m[k];
            if lo <= self.arena_min_m[k] || hi >= self.arena_max_m[k] {
                c.fail(
                    prefix,
                    "start_centre_m",
                    format!(
                        "the start box reaches {lo} ..= {hi} on axis {k}, outside the arena \
                         {} .. {}; allowed: a start box strictly inside the arena",
                        self.arena_min_m[k], self.arena_max_m[k]
                    ),
                );
            }
        }
        if self.gates.len() < 2 {
            c.fail(
                prefix,
                "gates",
                format!("{} gate(s); allowed: at least 2", self.gates.len()),
            );
        }
        for (i, g) in self.gates.iter().enumerate() {
            let p = join_key(prefix, &format!("gates[{i}]"));
            c.range(&p, "x", g.x, self.arena_min_m[0], self.arena_max_m[0]);
            c.range(&p, "y", g.y, self.arena_min_m[1], self.arena_max_m[1]);
            c.range(&p, "z", g.z, self.arena_min_m[2], self.arena_max_m[2]);
            c.range(&p, "yaw_deg", g.yaw_deg, -360.0, 360.0);
        }
        for (i, w) in self.gates.windows(2).enumerate() {
            let d =
                ((w[0].x - w[1].x).powi(2) + (w[0].y - w[1].y).powi(2) + (w[0].z - w[1].z).powi(2))
                    .sqrt();
            if d < 0.5 {
                c.fail(
                    prefix,
                    &format!("gates[{}]", i + 1),
                    format!("{d:.3} m from the gate before it; allowed: at least 0.5 m"),
                );
            }
        }
    }
}

/// A gate in world coordinates.
#[derive(Debug, Clone, PartialEq)]
pub struct Gate {
    pub centre: Vector3<f64>,
    /// Heading of travel through the gate, rad.
    pub yaw: f64,
    /// Direction of a pass (horizontal).
    pub normal: Vector3<f64>,
    /// Left as seen by a vehicle passing along `normal`.
    pub left: Vector3<f64>,
    pub up: Vector3<f64>,
    /// Half the side of the opening and of the outer frame, m.
    pub half_opening: f64,
    pub half_outer: f64,
    /// Corners of the opening in observation order, as seen flying through along `normal`:
    /// top-left, top-right, bottom-right, bottom-left.
    pub corners: [Vector3<f64>; 4],
}

/// What the segment `p0 -> p1` does at a gate's plane.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Crossing {
    /// Does not cross the plane inside the outer square, or crosses the opening backwards.
    None,
    /// Crossed the opening along the normal; `point` is where, `error` its distance from the
    /// centre.
    Pass { point: Vector3<f64>, error: f64 },
    /// Crossed the plane on the frame.
    Frame { point: Vector3<f64> },
}

impl Gate {
    /// A gate at `centre` with heading `yaw` (rad), opening and outer sides in metres.
    pub fn new(centre: Vector3<f64>, yaw: f64, opening: f64, outer: f64) -> Self {
        let normal = Vector3::new(yaw.cos(), yaw.sin(), 0.0);
        let left = Vector3::new(-yaw.sin(), yaw.cos(), 0.0);
        let up = Vector3::z();
        let h = 0.5 * opening;
        let corners = [
            centre + h * (left + up),
            centre + h * (-left + up),
            centre + h * (-left - up),
            centre + h * (left - up),
        ];
        Self {
            centre,
            yaw,
            normal,
            left,
            up,
            half_opening: h,
            half_outer: 0.5 * outer,
            corners,
        }
    }

    /// Signed distance of `p` from the plane, positive on the exit side.
    pub fn signed_distance(&self, p: &Vector3<f64>) -> f64 {
        self.normal.dot(&(p - self.centre))
    }

    /// Classify the segment `p0 -> p1` (one control step of flight).
    pub fn crossing(&self, p0: &Vector3<f64>, p1: &Vector3<f64>) -> Crossing {
        let s0 = self.signed_distance(p0);
        let s1 = self.signed_distance(p1);
        let forward = s0 < 0.0 && s1 >= 0.0;
        let backward = s0 >= 0.0 && s1 < 0.0;
        if !(forward || backward) {
            return Crossing::None;
        }
        let f = s0 / (s0 - s1);
        let point = p0 + (p1 - p0) * f;
        let d = point - self.centre;
        let a = self.left.dot(&d).abs();
        let b = self.up.dot(&d).abs();
        if a < self.half_opening && b < self.half_opening {
            if forward {
                Crossing::Pass {
                    point,
                    error: d.norm(),
                }
            } else {
                Crossing::None
            }
        } else if a <= self.half_outer && b <= self.half_outer {
            Crossing::Frame { point }
        } else {
            Crossing::None
        }
    }
}

/// A loaded track: gates in order (a lap passes each once; after the last comes the first).
#[derive(Debug, Clone, PartialEq)]
pub struct Track {
    pub name: String,
    pub gates: Vec<Gate>,
    pub start_centre: Vector3<f64>,
    pub start_half_extent: Vector3<f64>,
    pub arena_min: Vector3<f64>,
    pub arena_max: Vector3<f64>,
}

impl Track {
    /// Read and check a track file; gates get the given opening and outer sides.
    pub fn load(path: &Path, opening: f64, outer: f64) -> Result<Self, ConfigError> {
        let file: TrackFile = config::load(path)?;
        Self::from_file(&file, opening, outer).map_err(|(key, message)| ConfigError {
            file: path.to_path_buf(),
            key,
            message,
        })
    }

    /// Build from a parsed file; the error names the key and what is wrong.
    pub fn from_file(file: &TrackFile, opening: f64, outer: f64) -> Result<Self, (String, String)> {
        let gates: Vec<Gate> = file
            .gates
            .iter()
            .map(|g| {
                Gate::new(
                    Vector3::new(g.x, g.y, g.z),
                    g.yaw_deg.to_radians(),
                    opening,
                    outer,
                )
            })
            .collect();
        let arena_min = Vector3::from(file.arena_min_m);
        let arena_max = Vector3::from(file.arena_max_m);
        for (i, g) in gates.iter().enumerate() {
            // The whole frame must stand inside the arena, above its floor.
            let reach = g.half_outer;
            if g.centre.z - reach < arena_min.z || g.centre.z + reach > arena_max.z {
                return Err((
                    format!("gates[{i}].z"),
                    format!(
                        "{} m puts the {:.2} m frame outside the arena height {} .. {}; \
                         allowed: {} ..= {}",
                        g.centre.z,
                        2.0 * reach,
                        arena_min.z,
                        arena_max.z,
                        arena_min.z + reach,
                        arena_max.z - reach
                    ),
                ));
            }
        }
        Ok(Self {
            name: file.name.clone(),
            gates,
            start_centre: Vector3::from(file.start_centre_m),
            start_half_extent: Vector3::from(file.start_half_extent_m),
            arena_min,
            arena_max,
        })
    }

    pub fn len(&self) -> usize {
        self.gates.len()
    }

    pub fn is_empty(&self) -> bool {
        self.gates.is_empty()
    }

    /// Racing starts (training resets and the daemon's line-up share them): the heading from
    /// `p` to gate `k`'s centre (ENU yaw, rad), as a start-box start faces gate 0.
    pub fn heading_to_gate(&self, k: usize, p: &Vector3<f64>) -> f64 {
        let to = self.gates[k].centre - p;
        to.y.atan2(to.x)
    }

    /// `p` inside the start box.
    pub fn in_start_box(&self, p: &Vector3<f64>) -> bool {
        (0..3).all(|i| (p[i] - self.start_centre[i]).abs() <= self.start_half_extent[i])
    }

    /// The on-track racing start `distance` m before gate `k` on its centre line, facing
    /// through it: position and heading (ENU yaw, rad).
    pub fn centre_line_start(&self, k: usize, distance: f64) -> (Vector3<f64>, f64) {
        let g = &self.gates[k];
        (g.centre - g.normal * distance, g.yaw)
    }

    /// Index of the gate after `i` (laps wrap).
    pub fn after(&self, i: usize) -> usize {
        (i + 1) % self.gates.len().max(1)
    }

    /// `p` strictly inside the arena box.
    pub fn in_arena(&self, p: &Vector3<f64>) -> bool {
        (0..3).all(|k| p[k] > self.arena_min[k] && p[k] < self.arena_max[k])
    }
}
