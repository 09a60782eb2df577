//! The Vicon Tracker UDP Object Stream (docs/DESIGN.md §12), encode and decode, no I/O.
//!
//! Little-endian: `u32 frame number, u8 items in block`, then per item `u8 item id (0 = object),
//! u16 item data size, char[24] name, f64 x, y, z (mm), f64 rx, ry, rz (rad, Euler XYZ)`.
//! Items of other ids are skipped by their size, so a newer Tracker's extra items do not break
//! the reader; anything cut short, oversized, non-finite or unnamed is an error naming the byte
//! offset, never a panic. Frame conversion (mm -> m, Euler XYZ -> quaternion, mocap world ->
//! ENU) goes through [`crate::frames`].

use crate::frames::{self, MocapWorld, MM_PER_M};
use nalgebra::{UnitQuaternion, Vector3};
use std::fmt;

/// Vicon Tracker's default UDP port.
pub const DEFAULT_PORT: u16 = 51001;
/// Item id of a tracked object.
pub const ITEM_OBJECT: u8 = 0;
/// Bytes of an object item's data: name (24) + 6 f64.
pub const OBJECT_DATA_SIZE: usize = 24 + 6 * 8;
const NAME_LEN: usize = 24;
const PACKET_HEADER: usize = 5;
const ITEM_HEADER: usize = 3;

/// One tracked object as Vicon reports it.
#[derive(Debug, Clone, PartialEq)]
pub struct ViconObject {
    pub name: String,
    /// Position, mm, in the mocap world frame.
    pub translation_mm: [f64; 3],
    /// Euler XYZ, rad (see [`frames::quat_from_vicon_euler_xyz`]).
    pub rotation_xyz: [f64; 3],
}

impl ViconObject {
    /// The pose in world ENU / body FLU, metres.
    pub fn pose_enu_flu(&self, world: MocapWorld) -> (Vector3<f64>, UnitQuaternion<f64>) {
        let p = Vector3::from(self.translation_mm) / MM_PER_M;
        let q = frames::quat_from_vicon_euler_xyz(self.rotation_xyz);
        frames::mocap_to_enu_flu(&p, &q, world)
    }

    /// What Vicon would report for a vehicle at `p` (m, ENU) with attitude `q` (FLU -> ENU).
    pub fn from_pose_enu_flu(
        name: &str,
        p: &Vector3<f64>,
        q: &UnitQuaternion<f64>,
        world: MocapWorld,
    ) -> Self {
        let (pm, qm) = frames::enu_flu_to_mocap(p, q, world);
        Self {
            name: name.to_string(),
            translation_mm: (pm * MM_PER_M).into(),
            rotation_xyz: frames::vicon_euler_xyz(&qm),
        }
    }
}

/// One datagram.
#[derive(Debug, Clone, PartialEq)]
pub struct ViconPacket {
    pub frame_number: u32,
    pub objects: Vec<ViconObject>,
    /// Items of ids other than object, skipped.
    pub skipped_items: usize,
}

impl ViconPacket {
    pub fn find(&self, name: &str) -> Option<&ViconObject> {
        self.objects.iter().find(|o| o.name == name)
    }
}

/// Why a datagram was refused.
#[derive(Debug, Clone, PartialEq)]
pub enum ViconError {
    Truncated {
        offset: usize,
        need: usize,
        have: usize,
    },
    ObjectSize {
        offset: usize,
        size: u16,
    },
    NonFinite {
        object: String,
    },
    BadName {
        offset: usize,
    },
    /// Bytes left over after the items the header announced.
    TrailingBytes {
        count: usize,
    },
    /// Encoding: a name longer than 24 bytes (or empty), or more than 255 objects.
    Unencodable(String),
}

impl fmt::Display for ViconError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            ViconError::Truncated { offset, need, have } => write!(
                f,
                "Vicon packet truncated at byte {offset}: need {need} bytes, have {have}"
            ),
            ViconError::ObjectSize { offset, size } => write!(
                f,
                "Vicon object item at byte {offset} has data size {size}; allowed: at least \
                 {OBJECT_DATA_SIZE}"
            ),
            ViconError::NonFinite { object } => {
                write!(f, "Vicon object {object:?} has a non-finite pose")
            }
            ViconError::BadName { offset } => {
                write!(
                    f,
                    "Vicon object name at byte {offset} is empty or not UTF-8"
                )
            }
            ViconError::TrailingBytes { count } => {
                write!(f, "Vicon packet has {count} bytes after its last item")
            }
            ViconError::Unencodable(why) => write!(f, "cannot encode Vicon packet: {why}"),
        }
    }
}

impl std::error::Error for ViconError {}

fn take<'a>(buf: &'a [u8], at: usize, n: usize) -> Result<&'a [u8], ViconError> {
    buf.get(at..at + n).ok_or(ViconError::Truncated {
        offset: at,
        need: n,
        have: buf.len().saturating_sub(at),
    })
}

fn f64_at(b: &[u8], i: usize) -> f64 {
    let mut a = [0u8; 8];
    a.copy_from_slice(&b[i..i + 8]);
    f64::from_le_bytes(a)
}

/// Decode one datagram.
pub fn decode(buf: &[u8]) -> Result<ViconPacket, ViconError> {
    let h = take(buf, 0, PACKET_HEADER)?;
    let frame_number = u32::from_le_bytes([h[0], h[1], h[2], h[3]]);
    let items = h[4] as usize;
    let mut at = PACKET_HEADER;
    let mut objects = Vec::with_capacity(items);
    let mut skipped_items = 0;
    for _ in 0..items {
        let ih = take(buf, at, ITEM_HEADER)?;
        let id = ih[0];
        let size = u16::from_le_bytes([ih[1], ih[2]]);
        let data_at = at + ITEM_HEADER;
        let data = take(buf, data_at, size as usize)?;
        if id == ITEM_OBJECT {
            if (size as usize) < OBJECT_DATA_SIZE {
                return Err(ViconError::ObjectSize { offset: at, size });
            }
            let raw_name = &data[..NAME_LEN];
            let end = raw_name.iter().position(|&b| b == 0).unwrap_or(NAME_LEN);
            let name = std::str::from_utf8(&raw_name[..end])
                .ok()
                .filter(|s| !s.is_empty())
                .ok_or(ViconError::BadName { offset: data_at })?
                .to_string();
            let v: Vec<f64> = (0..6).map(|k| f64_at(data, NAME_LEN + 8 * k)).collect();
            if !v.iter().all(|x| x.is_finite()) {
                return Err(ViconError::NonFinite { object: name });
            }
            objects.push(ViconObject {
                name,
                translation_mm: [v[0], v[1], v[2]],
                rotation_xyz: [v[3], v[4], v[5]],
            });
        } else {
            skipped_items += 1;
        }
        at = data_at + size as usize;
    }
    if at != buf.len() {
        return Err(ViconError::TrailingBytes {
            count: buf.len() - at,
        });
    }
    Ok(ViconPacket {
        frame_number,
        objects,
        skipped_items,
    })
}

/// Encode one datagram into `out` (cleared first).
pub fn encode(
    frame_number: u32,
    objects: &[ViconObject],
    out: &mut Vec<u8>,
) -> Result<(), ViconError> {
    if objects.len() > 255 {
        return Err(ViconError::Unencodable(format!(
            "{} objects; allowed at most 255",
            objects.len()
        )));
    }
    out.clear();
    out.extend_from_slice(&frame_number.to_le_bytes());
    out.push(objects.len() as u8);
    for o in objects {
        let name = o.name.as_bytes();
        if name.is_empty() || name.len() > NAME_LEN {
            return Err(ViconError::Unencodable(format!(
                "object name {:?} is {} bytes; allowed 1 ..= {NAME_LEN}",
                o.name,
                name.len()
            )));
        }
        out.push(ITEM_OBJECT);
        out.extend_from_slice(&(OBJECT_DATA_SIZE as u16).to_le_bytes());
        let mut n = [0u8; NAME_LEN];
        n[..name.len()].copy_from_slice(name);
        out.extend_from_slice(&n);
        for v in o.translation_mm.iter().chain(o.rotation_xyz.iter()) {
            out.extend_from_slice(&v.to_le_bytes());
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn obj() -> ViconObject {
        ViconObject {
            name: "quadpilot".into(),
            translation_mm: [1000.0, -250.5, 1500.0],
            rotation_xyz: [0.1, -0.2, 1.5],
        }
    }

    #[test]
    fn round_trip_and_layout() {
        let mut buf = Vec::new();
        encode(42, &[obj(), obj()], &mut buf).unwrap();
        assert_eq!(buf.len(), 5 + 2 * (3 + 72));
        assert_eq!(&buf[0..4], &42u32.to_le_bytes());
        assert_eq!(buf[4], 2);
        assert_eq!(buf[5], 0);
        assert_eq!(u16::from_le_bytes([buf[6], buf[7]]), 72);
        assert_eq!(&buf[8..17], b"quadpilot");
        assert_eq!(f64::from_le_bytes(buf[32..40].try_into().unwrap()), 1000.0);
        let p = decode(&buf).unwrap();
        assert_eq!(p.frame_number, 42);
        assert_eq!(p.objects, vec![obj(), obj()]);
    }

    #[test]
    fn pose_in_metres_and_enu() {
        let (p, q) = obj().pose_enu_flu(MocapWorld::Zup);
        assert!((p - Vector3::new(1.0, -0.2505, 1.5)).norm() < 1e-12);
        let back = ViconObject::from_pose_enu_flu("quadpilot", &p, &q, MocapWorld::Zup);
        for i in 0..3 {
            assert!((back.translation_mm[i] - obj().translation_mm[i]).abs() < 1e-9);
            assert!((back.rotation_xyz[i] - obj().rotation_xyz[i]).abs() < 1e-9);
        }
        let ned = ViconObject::from_pose_enu_flu("quadpilot", &p, &q, MocapWorld::Ned);
        assert!(
            (ned.translation_mm[2] + 1500.0).abs() < 1e-9,
            "NED z is down"
        );
        let (p2, q2) = ned.pose_enu_flu(MocapWorld::Ned);
        assert!((p2 - p).norm() < 1e-12 && q2.angle_to(&q) < 1e-9);
    }

    #[test]
    fn unknown_items_are_skipped() {
        let mut buf = Vec::new();
        encode(1, &[obj()], &mut buf).unwrap();
        buf[4] = 2;
        buf.extend_from_slice(&[7, 4, 0, 1, 2, 3, 4]);
        let p = decode(&buf).unwrap();
        assert_eq!(p.skipped_items, 1);
        assert_eq!(p.objects.len(), 1);
    }

    #[test]
    fn malformed_packets_are_errors_not_panics() {
        let mut good = Vec::new();
        encode(1, &[obj()], &mut good).unwrap();
        for cut in 0..good.len() {
            assert!(decode(&good[..cut]).is_err(), "cut {cut}");
        }
        let mut extra = good.clone();
        extra.push(0);
        assert!(matches!(
            decode(&extra),
            Err(ViconError::TrailingBytes { count: 1 })
        ));
        let mut small = good.clone();
        small[6] = 10;
        small.truncate(5 + 3 + 10);
        assert!(matches!(decode(&small), Err(ViconError::ObjectSize { .. })));
        let mut nan = good.clone();
        nan[32..40].copy_from_slice(&f64::NAN.to_le_bytes());
        assert!(matches!(decode(&nan), Err(ViconError::NonFinite { .. })));
        let mut noname = good.clone();
        noname[8] = 0;
        assert!(matches!(decode(&noname), Err(ViconError::BadName { .. })));
        use rand::{Rng, SeedableRng};
        let mut rng = rand::rngs::StdRng::seed_from_u64(5);
        for _ in 0..5000 {
            let n = rng.random_range(0..300);
            let junk: Vec<u8> = (0..n).map(|_| rng.random()).collect();
            let _ = decode(&junk);
        }
        let long = ViconObject {
            name: "x".repeat(25),
            ..obj()
        };
        assert!(encode(0, &[long], &mut Vec::new()).is_err());
    }
}
