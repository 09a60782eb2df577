//! The parameters the emulator answers for, read and written with the MAVLink parameter
//! protocol (PARAM_REQUEST_READ by name or index, PARAM_REQUEST_LIST, PARAM_SET, each answered
//! with PARAM_VALUE), for each stack in its own names, types and encoding:
//! - **PX4**: REAL32 parameters as the float, INT32 ones bytewise (the int's bits in the float
//!   field, AUTOPILOT_VERSION's PARAM_ENCODE_BYTEWISE), as the recording's PARAM_VALUE frames
//!   show (COM_OF_LOSS_T REAL32, COM_OBL_RC_ACT INT32, MPC_THR_HOVER REAL32) and real PX4 SIH
//!   answers `quadpilot fly --preflight` (MAV_1_MODE 2 as the bits of 2, INT32).
//! - **ArduPilot**: the value as a float whatever the type (AP_Param's `cast_to_float`), with
//!   the parameter's own type (INT8, INT16, INT32 or REAL32), and `param_index` 65535 (-1) in
//!   the answer to a read by name, as real ArduCopter SITL answers (FS_GCS_ENABLE INT8 0.0,
//!   SERIAL1_BAUD INT32 57.0, GUID_TIMEOUT REAL32 3.0).
//!
//! Some parameters map to the `[sitl.px4]` / `[sitl.ardupilot]` key the emulator flies by, so
//! a PARAM_SET changes what the emulated autopilot does from the next step on (MPC_THR_HOVER
//! reads the emulated vehicle's hover throttle and is stored when set, but the emulator's own
//! loops take their hover thrust from the vehicle's mass; ArduPilot's MOT_THST_HOVER alike).
//! A value the emulator cannot fly (out
//! of the key's range, a COM_OBL_RC_ACT other than Land or Hold, not finite) is not taken: the
//! PARAM_VALUE answer carries the value in force, which is how the protocol tells a client its
//! write did not happen. The others (the MAVLink instances and serial ports, the RC input mode,
//! the failsafes and estimator sources that `quadpilot fly --preflight` reads) start at the real
//! stack's defaults, are stored when set and change nothing else. `quadpilot sitl --param
//! NAME=VALUE` sets any of them at start. Indices count each stack's table (alphabetical), and
//! `param_count` is its length, not PX4's ~980 or ArduPilot's ~1350.
//!
//! PX4's rate-controller gains (MC_ROLLRATE_P ... MC_YR_INT_LIM, IMU_GYRO_CUTOFF,
//! IMU_DGYRO_CUTOFF, REAL32; IMU_GYRO_RATEMAX, INT32) read and write `[sitl.px4.rate_pid]`,
//! which the emulated vehicle flies when `[sitl] rate_loop = "px4"`, from the next step on.
//!
//! An unknown name: PX4 answers with a STATUSTEXT (the recorded PX4; PX4 main sends
//! PARAM_ERROR, a development-dialect message), ArduPilot with nothing.

use super::settings::{ArduPilotParams, LossAction, Px4Params, Px4RatePid};
use crate::link::mavlink::modes::AutopilotKind;
use mavlink::dialects::common::{MavMessage, MavParamType, PARAM_VALUE_DATA};

/// PX4's COM_OBL_RC_ACT values the emulator flies (PX4: 0 Position, 1 Altitude, 2 Manual,
/// 3 Return, 4 Land, 5 Hold, 6 Terminate, 7 Disarm).
pub const COM_OBL_RC_ACT_LAND: i32 = 4;
pub const COM_OBL_RC_ACT_HOLD: i32 = 5;

pub use crate::link::params::{name_of, param_id, ParamValue};

/// Where a parameter's value lives.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Source {
    /// A `[sitl.px4]` / `[sitl.ardupilot]` key, or the vehicle's hover throttle.
    Flown,
    /// Stored in the table, from the stack's default.
    Stored(ParamValue),
}

use ParamValue::{Int, Int16, Int8, Real};
use Source::{Flown, Stored};

/// PX4's parameters, in index order (alphabetical). The stored defaults are PX4's (main,
/// 2026-08), as its SIH answered them; its SITL has no MAV_n_CONFIG (no serial ports).
const PX4: &[(&str, Source)] = &[
    ("COM_DISARM_LAND", Flown),
    ("COM_DISARM_PRFLT", Flown),
    ("COM_OBL_RC_ACT", Flown),
    ("COM_OF_LOSS_T", Flown),
    ("COM_RCL_EXCEPT", Stored(Int(0))),
    ("COM_RC_IN_MODE", Stored(Int(3))),
    ("EKF2_EV_CTRL", Stored(Int(0))),
    ("EKF2_HGT_REF", Stored(Int(1))),
    ("IMU_DGYRO_CUTOFF", Flown),
    ("IMU_GYRO_CUTOFF", Flown),
    ("IMU_GYRO_RATEMAX", Flown),
    ("MAV_0_MODE", Stored(Int(0))),
    ("MAV_0_RATE", Stored(Int(1200))),
    ("MAV_1_MODE", Stored(Int(2))),
    ("MAV_1_RATE", Stored(Int(0))),
    ("MAV_2_MODE", Stored(Int(0))),
    ("MAV_2_RATE", Stored(Int(0))),
    ("MC_PITCHRATE_D", Flown),
    ("MC_PITCHRATE_I", Flown),
    ("MC_PITCHRATE_K", Flown),
    ("MC_PITCHRATE_P", Flown),
    ("MC_PR_INT_LIM", Flown),
    ("MC_ROLLRATE_D", Flown),
    ("MC_ROLLRATE_I", Flown),
    ("MC_ROLLRATE_K", Flown),
    ("MC_ROLLRATE_P", Flown),
    ("MC_RR_INT_LIM", Flown),
    ("MC_YAWRATE_D", Flown),
    ("MC_YAWRATE_I", Flown),
    ("MC_YAWRATE_K", Flown),
    ("MC_YAWRATE_P", Flown),
    ("MC_YR_INT_LIM", Flown),
    ("MPC_LAND_SPEED", Flown),
    ("MPC_THR_HOVER", Flown),
    ("NAV_DLL_ACT", Stored(Int(0))),
];

/// ArduCopter's parameters, in index order (alphabetical). The stored defaults are what
/// ArduCopter SITL (master of 2025-09) answered with its stock defaults, but ATC_ANGLE_BOOST.
const ARDUPILOT: &[(&str, Source)] = &[
    ("AHRS_EKF_TYPE", Stored(Int8(3))),
    // Real ArduCopter's default is 1; the emulated one does not boost thrust with tilt.
    ("ATC_ANGLE_BOOST", Stored(Int8(0))),
    ("DISARM_DELAY", Flown),
    ("EK3_SRC1_POSXY", Stored(Int8(3))),
    ("EK3_SRC1_POSZ", Stored(Int8(1))),
    ("EK3_SRC1_VELXY", Stored(Int8(3))),
    ("EK3_SRC1_VELZ", Stored(Int8(3))),
    ("EK3_SRC1_YAW", Stored(Int8(1))),
    ("FS_GCS_ENABLE", Stored(Int8(0))),
    ("FS_GCS_TIMEOUT", Stored(Real(5.0))),
    ("GUID_OPTIONS", Flown),
    ("GUID_TIMEOUT", Flown),
    ("MAV_GCS_SYSID", Stored(Int16(255))),
    ("MOT_THST_HOVER", Flown),
    ("SERIAL0_BAUD", Stored(Int(115))),
    ("SERIAL0_PROTOCOL", Stored(Int8(2))),
    ("SERIAL1_BAUD", Stored(Int(57))),
    ("SERIAL1_PROTOCOL", Stored(Int8(2))),
    ("SERIAL2_BAUD", Stored(Int(57))),
    ("SERIAL2_PROTOCOL", Stored(Int8(2))),
    ("SERIAL3_BAUD", Stored(Int(230))),
    ("SERIAL3_PROTOCOL", Stored(Int8(5))),
    ("SERIAL4_BAUD", Stored(Int(230))),
    ("SERIAL4_PROTOCOL", Stored(Int8(5))),
    ("SERIAL5_BAUD", Stored(Int(57))),
    ("SERIAL5_PROTOCOL", Stored(Int8(-1))),
    ("SERIAL6_BAUD", Stored(Int(57))),
    ("SERIAL6_PROTOCOL", Stored(Int8(-1))),
    ("SERIAL7_BAUD", Stored(Int(57))),
    ("SERIAL7_PROTOCOL", Stored(Int8(-1))),
    ("VISO_TYPE", Stored(Int8(0))),
];

fn table(kind: AutopilotKind) -> &'static [(&'static str, Source)] {
    match kind {
        AutopilotKind::Px4 => PX4,
        AutopilotKind::Ardupilot => ARDUPILOT,
    }
}

/// The names `kind` answers for, in index order.
pub fn names(kind: AutopilotKind) -> impl Iterator<Item = &'static str> {
    table(kind).iter().map(|(n, _)| *n)
}

/// How many parameters `kind` has.
pub fn count(kind: AutopilotKind) -> usize {
    table(kind).len()
}

/// The index of `name` in `kind`'s table.
pub fn index_of(kind: AutopilotKind, name: &str) -> Option<usize> {
    table(kind).iter().position(|(n, _)| *n == name)
}

/// What a PARAM_SET did.
#[derive(Debug, Clone, PartialEq)]
pub enum SetOutcome {
    /// Taken (or unchanged); answer with the parameter.
    Set,
    /// Not taken, for this reason; answer with the value in force.
    Refused(String),
    /// The write's type is not the parameter's: PX4 answers with a STATUSTEXT only.
    TypeMismatch,
    /// No such parameter: PX4 answers with a STATUSTEXT only.
    Unknown,
}

/// The settings the flown parameters read and write.
pub struct Settings<'a> {
    pub px4: &'a mut Px4Params,
    pub ardupilot: &'a mut ArduPilotParams,
}

/// The emulated autopilot's parameters over its `[sitl.px4]` / `[sitl.ardupilot]` settings.
#[derive(Debug, Clone)]
pub struct ParamTable {
    kind: AutopilotKind,
    /// MPC_THR_HOVER: the vehicle's hover throttle until a client sets it.
    pub thr_hover: f32,
    /// The stored parameters' values, by index (`None` for the flown ones).
    stored: Vec<Option<ParamValue>>,
}

impl ParamTable {
    pub fn new(kind: AutopilotKind, hover_throttle: f64) -> Self {
        let stored = table(kind)
            .iter()
            .map(|(_, s)| match s {
                Stored(v) => Some(*v),
                Flown => None,
            })
            .collect();
        Self {
            kind,
            thr_hover: hover_throttle as f32,
            stored,
        }
    }

    pub fn kind(&self) -> AutopilotKind {
        self.kind
    }

    /// The value of parameter `index` under settings `px4` / `ap`.
    pub fn get(&self, index: usize, px4: &Px4Params, ap: &ArduPilotParams) -> Option<ParamValue> {
        if let Some(v) = self.stored.get(index).copied().flatten() {
            return Some(v);
        }
        let (name, _) = table(self.kind).get(index)?;
        Some(match *name {
            "COM_DISARM_LAND" => Real(px4.com_disarm_land_s as f32),
            "COM_DISARM_PRFLT" => Real(px4.com_disarm_prflt_s as f32),
            "COM_OBL_RC_ACT" => Int(match px4.offboard_loss_action {
                LossAction::Land => COM_OBL_RC_ACT_LAND,
                LossAction::Hold => COM_OBL_RC_ACT_HOLD,
            }),
            "COM_OF_LOSS_T" => Real(px4.com_of_loss_t_s as f32),
            "MPC_LAND_SPEED" => Real(px4.land_speed_mps as f32),
            "MPC_THR_HOVER" | "MOT_THST_HOVER" => Real(self.thr_hover),
            "DISARM_DELAY" => Int8(ap.disarm_delay_s.round().clamp(0.0, 127.0) as i8),
            "GUID_OPTIONS" => Int(ap.guid_options.min(i32::MAX as u32) as i32),
            "GUID_TIMEOUT" => Real(ap.guid_timeout_s as f32),
            "IMU_GYRO_RATEMAX" => Int(px4.rate_pid.imu_gyro_ratemax.round() as i32),
            other => Real(px4.rate_pid.get(other)? as f32),
        })
    }

    /// PARAM_VALUE for parameter `index`; `by_name`: the answer to a read by name (ArduPilot
    /// then sends index -1).
    pub fn param_value(
        &self,
        index: usize,
        px4: &Px4Params,
        ap: &ArduPilotParams,
        by_name: bool,
    ) -> Option<MavMessage> {
        let v = self.get(index, px4, ap)?;
        let (name, _) = table(self.kind).get(index)?;
        let param_index = match (self.kind, by_name) {
            (AutopilotKind::Ardupilot, true) => u16::MAX,
            _ => index as u16,
        };
        Some(MavMessage::PARAM_VALUE(PARAM_VALUE_DATA {
            param_value: v.encode(self.kind),
            param_count: count(self.kind) as u16,
            param_index,
            param_id: param_id(name),
            param_type: v.mav_type(),
        }))
    }

    /// PARAM_SET of `name` to `value` of type `ty`, applied to `s` when the emulator can fly
    /// it.
    pub fn set(&mut self, name: &str, value: f32, ty: MavParamType, s: Settings) -> SetOutcome {
        let Some(v) = ParamValue::decode(value, ty, self.kind) else {
            return match index_of(self.kind, name) {
                None => SetOutcome::Unknown,
                Some(_) => SetOutcome::TypeMismatch,
            };
        };
        self.set_value(name, v, s)
    }

    /// Set `name` to the number `x` in its own type (`quadpilot sitl --param`): an error names
    /// what was wrong and what is allowed.
    pub fn set_number(&mut self, name: &str, x: f64, s: Settings) -> Result<(), String> {
        let Some(index) = index_of(self.kind, name) else {
            return Err(format!(
                "{name}: not a parameter the emulated {} has; allowed: {}",
                self.kind.name(),
                names(self.kind).collect::<Vec<_>>().join(", ")
            ));
        };
        let Some(current) = self.get(index, s.px4, s.ardupilot) else {
            return Err(format!("{name}: no value"));
        };
        let v = ParamValue::number_like(x, current).map_err(|e| format!("{name} {e}"))?;
        match self.set_value(name, v, s) {
            SetOutcome::Set => Ok(()),
            SetOutcome::Refused(why) => Err(why),
            SetOutcome::TypeMismatch | SetOutcome::Unknown => Err(format!("{name}: not taken")),
        }
    }

    fn set_value(&mut self, name: &str, v: ParamValue, s: Settings) -> SetOutcome {
        let Some(index) = index_of(self.kind, name) else {
            return SetOutcome::Unknown;
        };
        let Some(current) = self.get(index, s.px4, s.ardupilot) else {
            return SetOutcome::Unknown;
        };
        if v.mav_type() != current.mav_type() {
            return SetOutcome::TypeMismatch;
        }
        if let Some(slot) = self.stored.get_mut(index).filter(|s| s.is_some()) {
            *slot = Some(v);
            return SetOutcome::Set;
        }
        let real = |lo: f64, hi: f64| -> Result<f64, String> {
            match v {
                Real(x) if x.is_finite() && (lo..=hi).contains(&(x as f64)) => Ok(x as f64),
                _ => Err(format!("{name} {}: allowed {lo}..{hi}", v.as_f64())),
            }
        };
        let int = |lo: f64, hi: f64| -> Result<f64, String> {
            let x = v.as_f64();
            if (lo..=hi).contains(&x) {
                Ok(x)
            } else {
                Err(format!("{name} {x}: allowed {lo}..{hi}"))
            }
        };
        let (p, a) = (s.px4, s.ardupilot);
        // The ranges are those of the [sitl.px4] / [sitl.ardupilot] keys
        // (config/quadpilot.toml), so a set value is always one the emulator validated at start.
        let r = match name {
            "COM_DISARM_LAND" => real(0.0, 60.0).map(|x| p.com_disarm_land_s = x),
            "COM_DISARM_PRFLT" => real(0.0, 600.0).map(|x| p.com_disarm_prflt_s = x),
            "COM_OF_LOSS_T" => real(0.05, 60.0).map(|x| p.com_of_loss_t_s = x),
            "MPC_LAND_SPEED" => real(0.1, 5.0).map(|x| p.land_speed_mps = x),
            "MPC_THR_HOVER" | "MOT_THST_HOVER" => real(0.0, 1.0).map(|x| self.thr_hover = x as f32),
            "COM_OBL_RC_ACT" => match v {
                Int(COM_OBL_RC_ACT_LAND) => {
                    p.offboard_loss_action = LossAction::Land;
                    Ok(())
                }
                Int(COM_OBL_RC_ACT_HOLD) => {
                    p.offboard_loss_action = LossAction::Hold;
                    Ok(())
                }
                _ => Err(format!(
                    "COM_OBL_RC_ACT {}: emulated are {COM_OBL_RC_ACT_LAND} (Land) and \
                     {COM_OBL_RC_ACT_HOLD} (Hold)",
                    v.as_f64()
                )),
            },
            "DISARM_DELAY" => int(0.0, 127.0).map(|x| a.disarm_delay_s = x),
            "GUID_OPTIONS" => int(0.0, 65535.0).map(|x| a.guid_options = x as u32),
            "GUID_TIMEOUT" => real(0.1, 60.0).map(|x| a.guid_timeout_s = x),
            "IMU_GYRO_RATEMAX" => {
                let (lo, hi) = super::rate_pid::GYRO_RATEMAX_RANGE;
                int(lo, hi).map(|x| p.rate_pid.imu_gyro_ratemax = x)
            }
            other => match Px4RatePid::range(other) {
                Some((lo, hi)) => real(lo, hi).map(|x| {
                    if let Some(slot) = p.rate_pid.slot(other) {
                        *slot = x;
                    }
                }),
                None => Err(format!("{name}: not emulated")),
            },
        };
        match r {
            Ok(()) => SetOutcome::Set,
            Err(e) => SetOutcome::Refused(e),
        }
    }
}

/// `NAME=VALUE` of `quadpilot sitl --param`.
pub fn parse_override(spec: &str) -> Result<(String, f64), String> {
    let (name, value) = spec
        .split_once('=')
        .ok_or_else(|| format!("--param {spec:?}: expected NAME=VALUE, e.g. COM_RC_IN_MODE=4"))?;
    let name = name.trim().to_string();
    let x: f64 = value
        .trim()
        .parse()
        .map_err(|_| format!("--param {spec:?}: {:?} is not a number", value.trim()))?;
    Ok((name, x))
}

#[cfg(test)]
mod tests {
    use super::*;

    const PX4K: AutopilotKind = AutopilotKind::Px4;
    const APK: AutopilotKind = AutopilotKind::Ardupilot;

    fn s<'a>(px4: &'a mut Px4Params, ardupilot: &'a mut ArduPilotParams) -> Settings<'a> {
        Settings { px4, ardupilot }
    }

    fn settings() -> (Px4Params, ArduPilotParams) {
        let s = crate::program::ProgramFile::load_default()
            .expect("config/quadpilot.toml")
            .sitl;
        (s.px4, s.ardupilot)
    }

    #[test]
    fn px4_ints_are_bytewise_and_ardupilot_ints_are_the_number() {
        assert_eq!(Int(4).encode(PX4K).to_bits(), 4);
        assert_ne!(Int(4).encode(PX4K), 4.0, "not a C cast");
        assert_eq!(Int(0).encode(PX4K), 0.0, "the recording's COM_OBL_RC_ACT 0");
        assert_eq!(Real(1.0).encode(PX4K), 1.0);
        // Real ArduCopter: SERIAL1_BAUD INT32 57.0, FS_GCS_ENABLE INT8 0.0, SERIAL5 -1.0.
        assert_eq!(Int(57).encode(APK), 57.0);
        assert_eq!(Int8(-1).encode(APK), -1.0);
        for v in [Int(-7), Int(i32::MAX), Real(0.17)] {
            assert_eq!(
                ParamValue::decode(v.encode(PX4K), v.mav_type(), PX4K),
                Some(v)
            );
        }
        for v in [Int(921), Int16(255), Int8(-1), Real(0.17)] {
            assert_eq!(
                ParamValue::decode(v.encode(APK), v.mav_type(), APK),
                Some(v)
            );
        }
        let u8t = MavParamType::MAV_PARAM_TYPE_UINT8;
        assert_eq!(ParamValue::decode(1.0, u8t, PX4K), None);
        let i8t = MavParamType::MAV_PARAM_TYPE_INT8;
        assert_eq!(
            ParamValue::decode(1.5, i8t, APK),
            None,
            "not a whole number"
        );
        assert_eq!(ParamValue::decode(300.0, i8t, APK), None, "out of INT8");
    }

    #[test]
    fn values_follow_the_settings_and_a_set_changes_them() {
        let mut t = ParamTable::new(PX4K, 0.173);
        let (mut p, mut a) = settings();
        let i = index_of(PX4K, "COM_OF_LOSS_T").unwrap();
        assert_eq!(t.get(i, &p, &a), Some(Real(1.0)));
        let real = MavParamType::MAV_PARAM_TYPE_REAL32;
        let int = MavParamType::MAV_PARAM_TYPE_INT32;
        let r = t.set("COM_OF_LOSS_T", 0.5, real, s(&mut p, &mut a));
        assert_eq!(r, SetOutcome::Set);
        assert_eq!(p.com_of_loss_t_s, 0.5);
        let rc = index_of(PX4K, "COM_OBL_RC_ACT").unwrap();
        assert_eq!(t.get(rc, &p, &a), Some(Int(COM_OBL_RC_ACT_LAND)));
        let hold = Int(COM_OBL_RC_ACT_HOLD).encode(PX4K);
        let r = t.set("COM_OBL_RC_ACT", hold, int, s(&mut p, &mut a));
        assert_eq!(r, SetOutcome::Set);
        assert_eq!(p.offboard_loss_action, LossAction::Hold);
        let thr = index_of(PX4K, "MPC_THR_HOVER").unwrap();
        assert_eq!(t.get(thr, &p, &a), Some(Real(0.173)));
        // A stored one: PX4's default, then what was set.
        let m = index_of(PX4K, "COM_RC_IN_MODE").unwrap();
        assert_eq!(t.get(m, &p, &a), Some(Int(3)));
        let r = t.set(
            "COM_RC_IN_MODE",
            Int(4).encode(PX4K),
            int,
            s(&mut p, &mut a),
        );
        assert_eq!(r, SetOutcome::Set);
        assert_eq!(t.get(m, &p, &a), Some(Int(4)));
        // ArduPilot: its own names, the flown ones over [sitl.ardupilot].
        let mut t = ParamTable::new(APK, 0.173);
        let g = index_of(APK, "GUID_OPTIONS").unwrap();
        assert_eq!(t.get(g, &p, &a), Some(Int(8)));
        t.set_number("GUID_OPTIONS", 0.0, s(&mut p, &mut a))
            .unwrap();
        assert!(!a.thrust_is_thrust());
        t.set_number("FS_GCS_ENABLE", 1.0, s(&mut p, &mut a))
            .unwrap();
        let f = index_of(APK, "FS_GCS_ENABLE").unwrap();
        assert_eq!(t.get(f, &p, &a), Some(Int8(1)));
        assert_eq!(
            index_of(APK, "COM_OF_LOSS_T"),
            None,
            "PX4's names are not ArduPilot's"
        );
    }

    #[test]
    fn writes_it_cannot_fly_are_refused_and_leave_the_value() {
        let mut t = ParamTable::new(PX4K, 0.173);
        let (mut p, mut a) = settings();
        let (p0, a0) = (p.clone(), a.clone());
        let real = MavParamType::MAV_PARAM_TYPE_REAL32;
        let int = MavParamType::MAV_PARAM_TYPE_INT32;
        for (name, v, ty) in [
            ("COM_OF_LOSS_T", -1.0, real),
            ("COM_OF_LOSS_T", f32::NAN, real),
            ("COM_OF_LOSS_T", f32::INFINITY, real),
            ("MPC_LAND_SPEED", 0.0, real),
            ("COM_OBL_RC_ACT", Int(0).encode(PX4K), int),
            // A C-cast client's 4.0 is a huge integer bytewise.
            ("COM_OBL_RC_ACT", 4.0, int),
        ] {
            assert!(
                matches!(
                    t.set(name, v, ty, s(&mut p, &mut a)),
                    SetOutcome::Refused(_)
                ),
                "{name} {v}"
            );
        }
        assert_eq!((&p, &a), (&p0, &a0));
        assert_eq!(
            t.set("COM_OF_LOSS_T", 1.0, int, s(&mut p, &mut a)),
            SetOutcome::TypeMismatch
        );
        assert_eq!(
            t.set("COM_OBL_RC_ACT", 4.0, real, s(&mut p, &mut a)),
            SetOutcome::TypeMismatch
        );
        assert_eq!(
            t.set("NO_SUCH_PARAM", 1.0, real, s(&mut p, &mut a)),
            SetOutcome::Unknown
        );
        assert_eq!((&p, &a), (&p0, &a0));
        // --param: named errors.
        let e = t.set_number("NO_SUCH", 1.0, s(&mut p, &mut a)).unwrap_err();
        assert!(
            e.contains("allowed:") && e.contains("COM_RC_IN_MODE"),
            "{e}"
        );
        let e = t
            .set_number("COM_RC_IN_MODE", 2.5, s(&mut p, &mut a))
            .unwrap_err();
        assert!(e.contains("whole number"), "{e}");
        let e = t
            .set_number("COM_OF_LOSS_T", 100.0, s(&mut p, &mut a))
            .unwrap_err();
        assert!(e.contains("allowed 0.05..60"), "{e}");
        let mut ap = ParamTable::new(APK, 0.173);
        let e = ap
            .set_number("FS_GCS_ENABLE", 300.0, s(&mut p, &mut a))
            .unwrap_err();
        assert!(e.contains("-128..127"), "{e}");
        assert_eq!(parse_override("A=1").unwrap(), ("A".to_string(), 1.0));
        assert!(parse_override("A").unwrap_err().contains("NAME=VALUE"));
        assert!(parse_override("A=x").unwrap_err().contains("not a number"));
    }

    #[test]
    fn names_are_sorted_and_fit_the_field() {
        for kind in [PX4K, APK] {
            let n: Vec<_> = names(kind).collect();
            let mut sorted = n.clone();
            sorted.sort();
            assert_eq!(sorted, n);
            assert!(n.iter().all(|n| n.len() <= 16));
        }
        let mut raw = [b'X'; 16];
        assert_eq!(name_of(&raw).len(), 16);
        raw[3] = 0;
        assert_eq!(name_of(&raw), "XXX");
    }
}
