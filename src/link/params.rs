//! The MAVLink parameter protocol's wire details, shared by the daemon (`fly --preflight`) and
//! the emulator: how each stack encodes a value in PARAM_VALUE / PARAM_SET (PX4: INT32 bytewise,
//! the int's bits in the float field; ArduPilot: the number itself as a float, with its own
//! INT8 / INT16 / INT32 / REAL32 type, as each real stack answered on the wire), and the 16-byte
//! `param_id` name field.

use super::mavlink::modes::AutopilotKind;
use mavlink::dialects::common::{MavMessage, MavParamType, PARAM_REQUEST_READ_DATA};

/// One parameter's value, in its stack's type.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ParamValue {
    Real(f32),
    Int(i32),
    Int16(i16),
    Int8(i8),
}

impl ParamValue {
    pub fn mav_type(self) -> MavParamType {
        match self {
            ParamValue::Real(_) => MavParamType::MAV_PARAM_TYPE_REAL32,
            ParamValue::Int(_) => MavParamType::MAV_PARAM_TYPE_INT32,
            ParamValue::Int16(_) => MavParamType::MAV_PARAM_TYPE_INT16,
            ParamValue::Int8(_) => MavParamType::MAV_PARAM_TYPE_INT8,
        }
    }

    /// The value as a number.
    pub fn as_f64(self) -> f64 {
        match self {
            ParamValue::Real(x) => x as f64,
            ParamValue::Int(i) => i as f64,
            ParamValue::Int16(i) => i as f64,
            ParamValue::Int8(i) => i as f64,
        }
    }

    /// The PARAM_VALUE / PARAM_SET `param_value` field as `kind` encodes it: PX4 bytewise for
    /// integers, ArduPilot the number as a float.
    pub fn encode(self, kind: AutopilotKind) -> f32 {
        match (kind, self) {
            (_, ParamValue::Real(x)) => x,
            (AutopilotKind::Px4, ParamValue::Int(i)) => f32::from_bits(i as u32),
            (AutopilotKind::Px4, ParamValue::Int16(i)) => f32::from_bits(i as i32 as u32),
            (AutopilotKind::Px4, ParamValue::Int8(i)) => f32::from_bits(i as i32 as u32),
            (AutopilotKind::Ardupilot, v) => v.as_f64() as f32,
        }
    }

    /// A `param_value` field of type `ty` as `kind` encodes it; `None` for a type the
    /// parameter protocol of `kind` does not use, or a number that is not of the type.
    pub fn decode(value: f32, ty: MavParamType, kind: AutopilotKind) -> Option<Self> {
        let int = |value: f32| -> Option<i64> {
            match kind {
                AutopilotKind::Px4 => Some(value.to_bits() as i32 as i64),
                AutopilotKind::Ardupilot => {
                    (value.is_finite() && value.fract() == 0.0).then_some(value as i64)
                }
            }
        };
        match ty {
            MavParamType::MAV_PARAM_TYPE_REAL32 => Some(ParamValue::Real(value)),
            MavParamType::MAV_PARAM_TYPE_INT32 => {
                int(value).and_then(|i| i32::try_from(i).ok().map(ParamValue::Int))
            }
            MavParamType::MAV_PARAM_TYPE_INT16 if kind == AutopilotKind::Ardupilot => {
                int(value).and_then(|i| i16::try_from(i).ok().map(ParamValue::Int16))
            }
            MavParamType::MAV_PARAM_TYPE_INT8 if kind == AutopilotKind::Ardupilot => {
                int(value).and_then(|i| i8::try_from(i).ok().map(ParamValue::Int8))
            }
            _ => None,
        }
    }

    /// `x` in the type of `like` (a `--param` value): an integer type takes only whole numbers
    /// in its range.
    pub fn number_like(x: f64, like: ParamValue) -> Result<ParamValue, String> {
        let whole = |lo: f64, hi: f64| -> Result<i64, String> {
            if x.is_finite() && x.fract() == 0.0 && (lo..=hi).contains(&x) {
                Ok(x as i64)
            } else {
                Err(format!("{x}: allowed a whole number in {lo}..{hi}"))
            }
        };
        Ok(match like {
            ParamValue::Real(_) if x.is_finite() => ParamValue::Real(x as f32),
            ParamValue::Real(_) => return Err(format!("{x}: allowed a finite number")),
            ParamValue::Int(_) => ParamValue::Int(whole(i32::MIN as f64, i32::MAX as f64)? as i32),
            ParamValue::Int16(_) => {
                ParamValue::Int16(whole(i16::MIN as f64, i16::MAX as f64)? as i16)
            }
            ParamValue::Int8(_) => ParamValue::Int8(whole(i8::MIN as f64, i8::MAX as f64)? as i8),
        })
    }
}

/// The name in a `param_id` field (NUL-terminated, or all 16 bytes).
pub fn name_of(raw: &[u8; 16]) -> String {
    let end = raw.iter().position(|&b| b == 0).unwrap_or(16);
    String::from_utf8_lossy(&raw[..end]).into_owned()
}

/// `name` as a `param_id` field (cut at 16 bytes, NUL-padded).
pub fn param_id<T: From<[u8; 16]>>(name: &str) -> T {
    let mut id = [0u8; 16];
    let b = name.as_bytes();
    let n = b.len().min(16);
    id[..n].copy_from_slice(&b[..n]);
    id.into()
}

/// PARAM_REQUEST_READ of `name` (by name: index -1) to `target` (system, component).
pub fn request_read(name: &str, target: (u8, u8)) -> MavMessage {
    MavMessage::PARAM_REQUEST_READ(PARAM_REQUEST_READ_DATA {
        param_index: -1,
        target_system: target.0,
        target_component: target.1,
        param_id: param_id(name),
    })
}
