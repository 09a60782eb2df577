//! The PX4 parameters the emulator answers for, read and written with the MAVLink parameter
//! protocol (PARAM_REQUEST_READ by name or index, PARAM_REQUEST_LIST, PARAM_SET, each answered
//! with PARAM_VALUE) and encoded as PX4 encodes them: REAL32 parameters as the float, INT32
//! ones bytewise (the int's bits in the float field, AUTOPILOT_VERSION's
//! PARAM_ENCODE_BYTEWISE), as the recording's PARAM_VALUE frames show (COM_OF_LOSS_T REAL32,
//! COM_OBL_RC_ACT INT32, MPC_THR_HOVER REAL32).
//!
//! Each parameter maps to the `[sitl.px4]` key the emulator flies by, so a PARAM_SET changes
//! what the emulated PX4 does from the next step on; MPC_THR_HOVER reads the emulated
//! vehicle's hover throttle and is stored when set, but the emulator's own loops take their
//! hover thrust from the vehicle's mass, not from it. A value the emulator cannot fly (out of
//! the `[sitl.px4]` key's range, a COM_OBL_RC_ACT other than Land or Hold, not finite) is not
//! taken: the PARAM_VALUE answer carries the value in force, which is how the protocol tells a
//! client its write did not happen. Indices count this table (alphabetical, as PX4 orders its
//! parameters), and `param_count` is its length, not PX4's ~900.

use super::settings::{LossAction, Px4Params};
use mavlink::dialects::common::{MavMessage, MavParamType, PARAM_VALUE_DATA};

/// PX4's COM_OBL_RC_ACT values the emulator flies (PX4: 0 Position, 1 Altitude, 2 Manual,
/// 3 Return, 4 Land, 5 Hold, 6 Terminate, 7 Disarm).
pub const COM_OBL_RC_ACT_LAND: i32 = 4;
pub const COM_OBL_RC_ACT_HOLD: i32 = 5;

/// One parameter's value, in PX4's type.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ParamValue {
    Real(f32),
    Int(i32),
}

impl ParamValue {
    pub fn mav_type(self) -> MavParamType {
        match self {
            ParamValue::Real(_) => MavParamType::MAV_PARAM_TYPE_REAL32,
            ParamValue::Int(_) => MavParamType::MAV_PARAM_TYPE_INT32,
        }
    }

    /// The PARAM_VALUE / PARAM_SET `param_value` field: bytewise for INT32.
    pub fn encode(self) -> f32 {
        match self {
            ParamValue::Real(x) => x,
            ParamValue::Int(i) => f32::from_bits(i as u32),
        }
    }

    /// A `param_value` field of type `ty`, bytewise for INT32; `None` for types PX4 does not
    /// use.
    pub fn decode(value: f32, ty: MavParamType) -> Option<Self> {
        match ty {
            MavParamType::MAV_PARAM_TYPE_REAL32 => Some(ParamValue::Real(value)),
            MavParamType::MAV_PARAM_TYPE_INT32 => Some(ParamValue::Int(value.to_bits() as i32)),
            _ => None,
        }
    }
}

/// The parameters, in index order.
pub const NAMES: [&str; 6] = [
    "COM_DISARM_LAND",
    "COM_DISARM_PRFLT",
    "COM_OBL_RC_ACT",
    "COM_OF_LOSS_T",
    "MPC_LAND_SPEED",
    "MPC_THR_HOVER",
];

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

/// The emulated PX4's parameters over its `[sitl.px4]` settings.
#[derive(Debug, Clone)]
pub struct Px4ParamTable {
    /// MPC_THR_HOVER: the vehicle's hover throttle until a client sets it.
    pub thr_hover: f32,
}

/// The index of `name`, if it is one of ours.
pub fn index_of(name: &str) -> Option<usize> {
    NAMES.iter().position(|n| *n == name)
}

impl Px4ParamTable {
    pub fn new(hover_throttle: f64) -> Self {
        Self {
            thr_hover: hover_throttle as f32,
        }
    }

    /// The value of parameter `index` under settings `p`.
    pub fn get(&self, index: usize, p: &Px4Params) -> Option<ParamValue> {
        Some(match *NAMES.get(index)? {
            "COM_DISARM_LAND" => ParamValue::Real(p.com_disarm_land_s as f32),
            "COM_DISARM_PRFLT" => ParamValue::Real(p.com_disarm_prflt_s as f32),
            "COM_OBL_RC_ACT" => ParamValue::Int(match p.offboard_loss_action {
                LossAction::Land => COM_OBL_RC_ACT_LAND,
                LossAction::Hold => COM_OBL_RC_ACT_HOLD,
            }),
            "COM_OF_LOSS_T" => ParamValue::Real(p.com_of_loss_t_s as f32),
            "MPC_LAND_SPEED" => ParamValue::Real(p.land_speed_mps as f32),
            "MPC_THR_HOVER" => ParamValue::Real(self.thr_hover),
            _ => return None,
        })
    }

    /// PARAM_VALUE for parameter `index`.
    pub fn param_value(&self, index: usize, p: &Px4Params) -> Option<MavMessage> {
        let v = self.get(index, p)?;
        let mut id = [0u8; 16];
        let name = NAMES[index].as_bytes();
        id[..name.len()].copy_from_slice(name);
        Some(MavMessage::PARAM_VALUE(PARAM_VALUE_DATA {
            param_value: v.encode(),
            param_count: NAMES.len() as u16,
            param_index: index as u16,
            param_id: id.into(),
            param_type: v.mav_type(),
        }))
    }

    /// PARAM_SET of `name` to `value` of type `ty`, applied to `p` when the emulator can fly it.
    pub fn set(
        &mut self,
        name: &str,
        value: f32,
        ty: MavParamType,
        p: &mut Px4Params,
    ) -> SetOutcome {
        let Some(index) = index_of(name) else {
            return SetOutcome::Unknown;
        };
        let current = self.get(index, p).expect("index from the table");
        let Some(v) = ParamValue::decode(value, ty) else {
            return SetOutcome::TypeMismatch;
        };
        if v.mav_type() != current.mav_type() {
            return SetOutcome::TypeMismatch;
        }
        let real = |lo: f64, hi: f64| -> Result<f64, String> {
            match v {
                ParamValue::Real(x) if x.is_finite() && (lo..=hi).contains(&(x as f64)) => {
                    Ok(x as f64)
                }
                _ => Err(format!("{name} {}: allowed {lo}..{hi}", value)),
            }
        };
        // The ranges are those of the [sitl.px4] keys (config/quadpilot.toml), so a set value
        // is always one the emulator validated at start.
        let r = match name {
            "COM_DISARM_LAND" => real(0.0, 60.0).map(|x| p.com_disarm_land_s = x),
            "COM_DISARM_PRFLT" => real(0.0, 600.0).map(|x| p.com_disarm_prflt_s = x),
            "COM_OF_LOSS_T" => real(0.05, 60.0).map(|x| p.com_of_loss_t_s = x),
            "MPC_LAND_SPEED" => real(0.1, 5.0).map(|x| p.land_speed_mps = x),
            "MPC_THR_HOVER" => real(0.0, 1.0).map(|x| self.thr_hover = x as f32),
            "COM_OBL_RC_ACT" => match v {
                ParamValue::Int(COM_OBL_RC_ACT_LAND) => {
                    p.offboard_loss_action = LossAction::Land;
                    Ok(())
                }
                ParamValue::Int(COM_OBL_RC_ACT_HOLD) => {
                    p.offboard_loss_action = LossAction::Hold;
                    Ok(())
                }
                ParamValue::Int(i) => Err(format!(
                    "COM_OBL_RC_ACT {i}: emulated are {COM_OBL_RC_ACT_LAND} (Land) and \
                     {COM_OBL_RC_ACT_HOLD} (Hold)"
                )),
                ParamValue::Real(_) => unreachable!("types checked above"),
            },
            _ => unreachable!("every name of the table is handled"),
        };
        match r {
            Ok(()) => SetOutcome::Set,
            Err(e) => SetOutcome::Refused(e),
        }
    }
}

/// The name in a `param_id` field (NUL-terminated, or all 16 bytes).
pub fn name_of(raw: &[u8; 16]) -> String {
    let end = raw.iter().position(|&b| b == 0).unwrap_or(16);
    String::from_utf8_lossy(&raw[..end]).into_owned()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn px4() -> Px4Params {
        crate::config::ProgramFile::load_default()
            .expect("config/quadpilot.toml")
            .sitl
            .px4
    }

    #[test]
    fn int32_is_bytewise_and_real32_is_the_float() {
        assert_eq!(ParamValue::Int(4).encode().to_bits(), 4);
        assert_ne!(ParamValue::Int(4).encode(), 4.0, "not a C cast");
        assert_eq!(
            ParamValue::Int(0).encode(),
            0.0,
            "the recording's COM_OBL_RC_ACT 0"
        );
        assert_eq!(ParamValue::Real(1.0).encode(), 1.0);
        for v in [
            ParamValue::Int(-7),
            ParamValue::Int(i32::MAX),
            ParamValue::Real(0.17),
        ] {
            assert_eq!(ParamValue::decode(v.encode(), v.mav_type()), Some(v));
        }
        assert_eq!(
            ParamValue::decode(1.0, MavParamType::MAV_PARAM_TYPE_UINT8),
            None
        );
    }

    #[test]
    fn values_follow_the_settings_and_a_set_changes_them() {
        let t0 = Px4ParamTable::new(0.173);
        let mut t = t0.clone();
        let mut p = px4();
        let i = index_of("COM_OF_LOSS_T").unwrap();
        assert_eq!(t.get(i, &p), Some(ParamValue::Real(1.0)));
        let r = t.set(
            "COM_OF_LOSS_T",
            0.5,
            MavParamType::MAV_PARAM_TYPE_REAL32,
            &mut p,
        );
        assert_eq!(r, SetOutcome::Set);
        assert_eq!(p.com_of_loss_t_s, 0.5);
        let rc = index_of("COM_OBL_RC_ACT").unwrap();
        assert_eq!(t.get(rc, &p), Some(ParamValue::Int(COM_OBL_RC_ACT_LAND)));
        let hold = ParamValue::Int(COM_OBL_RC_ACT_HOLD).encode();
        let r = t.set(
            "COM_OBL_RC_ACT",
            hold,
            MavParamType::MAV_PARAM_TYPE_INT32,
            &mut p,
        );
        assert_eq!(r, SetOutcome::Set);
        assert_eq!(p.offboard_loss_action, LossAction::Hold);
        assert_eq!(
            t.get(index_of("MPC_THR_HOVER").unwrap(), &p),
            Some(ParamValue::Real(0.173))
        );
    }

    #[test]
    fn writes_it_cannot_fly_are_refused_and_leave_the_value() {
        let mut t = Px4ParamTable::new(0.173);
        let mut p = px4();
        let before = p.clone();
        let real = MavParamType::MAV_PARAM_TYPE_REAL32;
        let int = MavParamType::MAV_PARAM_TYPE_INT32;
        for (name, v, ty) in [
            ("COM_OF_LOSS_T", -1.0, real),
            ("COM_OF_LOSS_T", f32::NAN, real),
            ("COM_OF_LOSS_T", f32::INFINITY, real),
            ("MPC_LAND_SPEED", 0.0, real),
            ("COM_OBL_RC_ACT", ParamValue::Int(0).encode(), int),
            // A C-cast client's 4.0 is a huge integer bytewise.
            ("COM_OBL_RC_ACT", 4.0, int),
        ] {
            assert!(
                matches!(t.set(name, v, ty, &mut p), SetOutcome::Refused(_)),
                "{name} {v}"
            );
        }
        assert_eq!(p, before);
        assert_eq!(
            t.set("COM_OF_LOSS_T", 1.0, int, &mut p),
            SetOutcome::TypeMismatch
        );
        assert_eq!(
            t.set("COM_OBL_RC_ACT", 4.0, real, &mut p),
            SetOutcome::TypeMismatch
        );
        assert_eq!(
            t.set("NO_SUCH_PARAM", 1.0, real, &mut p),
            SetOutcome::Unknown
        );
        assert_eq!(p, before);
    }

    #[test]
    fn names_are_sorted_and_fit_the_field() {
        let mut sorted = NAMES;
        sorted.sort();
        assert_eq!(sorted, NAMES);
        assert!(NAMES.iter().all(|n| n.len() <= 16));
        let mut raw = [b'X'; 16];
        assert_eq!(name_of(&raw).len(), 16);
        raw[3] = 0;
        assert_eq!(name_of(&raw), "XXX");
    }
}
