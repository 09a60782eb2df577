//! `[sitl.px4.rate_pid]`: the gains of PX4's rate controller when the emulator flies it
//! (`[sitl] rate_loop = "px4"`, docs/DESIGN.md §15), under PX4's parameter names. The emulated
//! PX4 answers them over the parameter protocol (MC_ROLLRATE_P ... IMU_DGYRO_CUTOFF, REAL32),
//! and a PARAM_SET flies from the next step on, as PX4 retunes its loop in flight.

use crate::config::Checker;
use crate::physics::model::Px4AxisGains;
use crate::physics::Px4RateGains;
use serde::{Deserialize, Serialize};

/// Which rate loop the emulated vehicle flies.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum SitlRateLoop {
    /// config/quadrotor.toml `[rate_controller]`: the PI training flies.
    Vehicle,
    /// PX4's PID with `[sitl.px4.rate_pid]`.
    Px4,
}

/// PX4's rate-controller parameters, lower-case.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Px4RatePid {
    pub mc_rollrate_p: f64,
    pub mc_rollrate_i: f64,
    pub mc_rollrate_d: f64,
    pub mc_rollrate_k: f64,
    pub mc_rr_int_lim: f64,
    pub mc_pitchrate_p: f64,
    pub mc_pitchrate_i: f64,
    pub mc_pitchrate_d: f64,
    pub mc_pitchrate_k: f64,
    pub mc_pr_int_lim: f64,
    pub mc_yawrate_p: f64,
    pub mc_yawrate_i: f64,
    pub mc_yawrate_d: f64,
    pub mc_yawrate_k: f64,
    pub mc_yr_int_lim: f64,
    pub imu_gyro_cutoff: f64,
    pub imu_dgyro_cutoff: f64,
    /// IMU_GYRO_RATEMAX (INT32 in PX4, Hz): the rate the PID runs at (0: every sub-step).
    pub imu_gyro_ratemax: f64,
}

/// IMU_GYRO_RATEMAX's range (PX4 offers 0 and 100 ... 8000 Hz; above the emulator's 1 kHz
/// sub-step the loop runs every sub-step).
pub const GYRO_RATEMAX_RANGE: (f64, f64) = (0.0, 8000.0);

/// Each parameter's PX4 name and the range the emulator takes (PX4's own, where its
/// parameter file gives one).
pub const PARAMS: [(&str, f64, f64); 17] = [
    ("IMU_DGYRO_CUTOFF", 0.0, 1000.0),
    ("IMU_GYRO_CUTOFF", 0.0, 1000.0),
    ("MC_PITCHRATE_D", 0.0, 0.1),
    ("MC_PITCHRATE_I", 0.0, 5.0),
    ("MC_PITCHRATE_K", 0.01, 5.0),
    ("MC_PITCHRATE_P", 0.01, 2.0),
    ("MC_PR_INT_LIM", 0.0, 3.0),
    ("MC_ROLLRATE_D", 0.0, 0.1),
    ("MC_ROLLRATE_I", 0.0, 5.0),
    ("MC_ROLLRATE_K", 0.01, 5.0),
    ("MC_ROLLRATE_P", 0.01, 2.0),
    ("MC_RR_INT_LIM", 0.0, 3.0),
    ("MC_YAWRATE_D", 0.0, 0.1),
    ("MC_YAWRATE_I", 0.0, 5.0),
    ("MC_YAWRATE_K", 0.01, 5.0),
    ("MC_YAWRATE_P", 0.01, 2.0),
    ("MC_YR_INT_LIM", 0.0, 3.0),
];

impl Px4RatePid {
    /// PX4's defaults ([`Px4RateGains::DEFAULTS`]).
    pub fn defaults() -> Self {
        let g = Px4RateGains::DEFAULTS;
        let [r, p, y] = g.axes;
        Self {
            mc_rollrate_p: r.p,
            mc_rollrate_i: r.i,
            mc_rollrate_d: r.d,
            mc_rollrate_k: r.k,
            mc_rr_int_lim: r.int_lim,
            mc_pitchrate_p: p.p,
            mc_pitchrate_i: p.i,
            mc_pitchrate_d: p.d,
            mc_pitchrate_k: p.k,
            mc_pr_int_lim: p.int_lim,
            mc_yawrate_p: y.p,
            mc_yawrate_i: y.i,
            mc_yawrate_d: y.d,
            mc_yawrate_k: y.k,
            mc_yr_int_lim: y.int_lim,
            imu_gyro_cutoff: g.gyro_cutoff_hz,
            imu_dgyro_cutoff: g.dgyro_cutoff_hz,
            imu_gyro_ratemax: g.loop_rate_hz,
        }
    }

    /// The gains the physics flies.
    pub fn gains(&self) -> Px4RateGains {
        let axis = |p, i, d, k, int_lim| Px4AxisGains {
            p,
            i,
            d,
            k,
            int_lim,
        };
        Px4RateGains {
            axes: [
                axis(
                    self.mc_rollrate_p,
                    self.mc_rollrate_i,
                    self.mc_rollrate_d,
                    self.mc_rollrate_k,
                    self.mc_rr_int_lim,
                ),
                axis(
                    self.mc_pitchrate_p,
                    self.mc_pitchrate_i,
                    self.mc_pitchrate_d,
                    self.mc_pitchrate_k,
                    self.mc_pr_int_lim,
                ),
                axis(
                    self.mc_yawrate_p,
                    self.mc_yawrate_i,
                    self.mc_yawrate_d,
                    self.mc_yawrate_k,
                    self.mc_yr_int_lim,
                ),
            ],
            gyro_cutoff_hz: self.imu_gyro_cutoff,
            dgyro_cutoff_hz: self.imu_dgyro_cutoff,
            loop_rate_hz: self.imu_gyro_ratemax,
        }
    }

    /// The value slot of PX4 parameter `name`.
    pub fn slot(&mut self, name: &str) -> Option<&mut f64> {
        Some(match name {
            "MC_ROLLRATE_P" => &mut self.mc_rollrate_p,
            "MC_ROLLRATE_I" => &mut self.mc_rollrate_i,
            "MC_ROLLRATE_D" => &mut self.mc_rollrate_d,
            "MC_ROLLRATE_K" => &mut self.mc_rollrate_k,
            "MC_RR_INT_LIM" => &mut self.mc_rr_int_lim,
            "MC_PITCHRATE_P" => &mut self.mc_pitchrate_p,
            "MC_PITCHRATE_I" => &mut self.mc_pitchrate_i,
            "MC_PITCHRATE_D" => &mut self.mc_pitchrate_d,
            "MC_PITCHRATE_K" => &mut self.mc_pitchrate_k,
            "MC_PR_INT_LIM" => &mut self.mc_pr_int_lim,
            "MC_YAWRATE_P" => &mut self.mc_yawrate_p,
            "MC_YAWRATE_I" => &mut self.mc_yawrate_i,
            "MC_YAWRATE_D" => &mut self.mc_yawrate_d,
            "MC_YAWRATE_K" => &mut self.mc_yawrate_k,
            "MC_YR_INT_LIM" => &mut self.mc_yr_int_lim,
            "IMU_GYRO_CUTOFF" => &mut self.imu_gyro_cutoff,
            "IMU_DGYRO_CUTOFF" => &mut self.imu_dgyro_cutoff,
            _ => return None,
        })
    }

    /// The value of PX4 parameter `name`.
    pub fn get(&self, name: &str) -> Option<f64> {
        let mut copy = *self;
        copy.slot(name).map(|x| *x)
    }

    /// The allowed range of PX4 parameter `name`.
    pub fn range(name: &str) -> Option<(f64, f64)> {
        PARAMS
            .iter()
            .find(|(n, _, _)| *n == name)
            .map(|(_, lo, hi)| (*lo, *hi))
    }

    pub fn validate(&self, c: &mut Checker, prefix: &str) {
        for (name, lo, hi) in PARAMS {
            let key = name.to_ascii_lowercase();
            c.range(prefix, &key, self.get(name).unwrap_or(f64::NAN), lo, hi);
        }
        let (lo, hi) = GYRO_RATEMAX_RANGE;
        c.range(prefix, "imu_gyro_ratemax", self.imu_gyro_ratemax, lo, hi);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_defaults_are_px4s_and_every_name_has_a_slot_and_a_range() {
        assert_eq!(Px4RatePid::defaults().gains(), Px4RateGains::DEFAULTS);
        let mut p = Px4RatePid::defaults();
        for (name, lo, hi) in PARAMS {
            assert!(lo < hi, "{name}");
            *p.slot(name).expect(name) = 0.042;
            assert_eq!(p.get(name), Some(0.042), "{name}");
        }
        assert!(p.slot("MC_ROLLRATE_X").is_none());
        let mut sorted = PARAMS.map(|(n, _, _)| n);
        sorted.sort();
        assert_eq!(
            sorted,
            PARAMS.map(|(n, _, _)| n),
            "alphabetical, as the table is"
        );
    }
}
