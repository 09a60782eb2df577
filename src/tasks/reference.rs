//! Velocity references of the track task: a random walk in acceleration space (docs/DESIGN.md
//! §7.4).
//!
//! Each axis's acceleration takes Gaussian increments of `walk * sqrt(dt)` per step (a Wiener
//! process, so the statistics do not depend on the control rate), clamped to the acceleration
//! limit; the velocity integrates it and is clamped to the speed limit (an acceleration that
//! pushes further into a limit is zeroed). The reference also integrates its own position and
//! keeps that position's height inside a band: when the height at which the reference could
//! stop its vertical motion at full vertical acceleration leaves the band, it brakes at full
//! acceleration. So a perfect tracker never meets the ground.

use nalgebra::Vector3;
use rand::Rng;
use rand_distr::StandardNormal;

/// Limits of one reference.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ReferenceLimits {
    /// Per horizontal axis, m/s.
    pub speed_xy: f64,
    pub speed_z: f64,
    /// Per horizontal axis, m/s^2.
    pub accel_xy: f64,
    pub accel_z: f64,
    /// Acceleration random-walk intensity, m/s^2 per sqrt(s).
    pub walk: f64,
    /// Height band of the reference position, m.
    pub z_range: [f64; 2],
}

/// The reference generator's state.
#[derive(Debug, Clone, PartialEq)]
pub struct VelocityReference {
    pub limits: ReferenceLimits,
    /// Reference velocity v_d, world ENU, m/s.
    pub v: Vector3<f64>,
    /// Its acceleration, m/s^2.
    pub a: Vector3<f64>,
    /// The position that integrating v_d from the start gives, m.
    pub p: Vector3<f64>,
}

impl VelocityReference {
    /// At rest at `p0` (v_d = 0, zero acceleration).
    pub fn new(limits: ReferenceLimits, p0: Vector3<f64>) -> Self {
        Self {
            limits,
            v: Vector3::zeros(),
            a: Vector3::zeros(),
            p: p0,
        }
    }

    /// Advance by `dt`.
    pub fn step<R: Rng>(&mut self, dt: f64, rng: &mut R) {
        let l = self.limits;
        let amax = [l.accel_xy, l.accel_xy, l.accel_z];
        let vmax = [l.speed_xy, l.speed_xy, l.speed_z];
        let sd = l.walk * dt.max(0.0).sqrt();
        for (k, m) in amax.iter().enumerate() {
            let n: f64 = rng.sample(StandardNormal);
            self.a[k] = (self.a[k] + sd * n).clamp(-m, *m);
        }
        // Stopping height at full vertical acceleration must stay inside the band.
        let vz = self.v.z;
        let stop = self.p.z + vz * vz.abs() / (2.0 * l.accel_z);
        if vz <= 0.0 && stop < l.z_range[0] {
            self.a.z = l.accel_z;
        } else if vz >= 0.0 && stop > l.z_range[1] {
            self.a.z = -l.accel_z;
        }
        for (k, m) in vmax.iter().enumerate() {
            let v = self.v[k] + self.a[k] * dt;
            self.v[k] = v.clamp(-m, *m);
            if self.v[k] != v && self.a[k] * v > 0.0 {
                self.a[k] = 0.0;
            }
        }
        self.p += self.v * dt;
    }
}
