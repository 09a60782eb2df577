//! MAVLink frames <-> bytes, with no I/O (mini-redis' `frame.rs`): the transports hand bytes in,
//! get [`Frame`]s or a [`DecodeError`] per bad candidate out, and the same functions are tested
//! on byte buffers without a socket.
//!
//! Messages are the `mavlink` crate's common dialect; framing, checksum and resynchronisation
//! are done here so every bad frame is seen, classified and counted (the crate's reader skips
//! them silently). MAVLink 2 is sent; MAVLink 1 and 2 are both accepted. On a signed link
//! ([`Signer`]) every frame sent is signed and every frame received is judged by its signature
//! ([`DecodeError::Refused`] when it fails); without one, signed frames are read like any other.

use super::signing::{Signer, Verdict};
use mavlink::dialects::common::MavMessage;
use mavlink::{MAVLinkV2MessageRaw, MavHeader, MavlinkVersion, Message};
use std::fmt;
use std::sync::Arc;

const STX_V1: u8 = 0xFE;
const STX_V2: u8 = 0xFD;
const V1_HEADER: usize = 6;
const V2_HEADER: usize = 10;
const CHECKSUM: usize = 2;
const SIGNATURE: usize = 13;
const IFLAG_SIGNED: u8 = 0x01;
/// The largest frame either version can carry.
pub const MAX_FRAME: usize = V2_HEADER + 255 + CHECKSUM + SIGNATURE;

/// One decoded message with its sender.
#[derive(Debug, Clone, PartialEq)]
pub struct Frame {
    pub header: MavHeader,
    pub version: MavlinkVersion,
    pub msg: MavMessage,
    /// It carried a MAVLink 2 signature (checked only on a signed link).
    pub signed: bool,
}

/// Why a candidate frame was dropped.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum DecodeError {
    /// Bytes before a start marker (line noise, another protocol).
    Garbage { bytes: usize },
    /// A frame cut short by the end of a datagram.
    Truncated { need: usize, have: usize },
    /// Checksum mismatch (corruption, or a dialect mismatch).
    BadChecksum { msgid: u32 },
    /// A message id the common dialect does not know.
    UnknownMessage { msgid: u32 },
    /// A known message whose payload does not parse (e.g. an enum value out of range).
    BadPayload { msgid: u32, reason: String },
    /// A MAVLink 2 incompatibility flag we do not support.
    UnsupportedFlags { flags: u8 },
    /// A well-formed frame that the link's signing refused (unsigned, badly signed, replayed).
    Refused {
        msgid: u32,
        /// The sender the frame names (unauthenticated: it is what the frame says).
        system: u8,
        component: u8,
        verdict: Verdict,
    },
}

impl fmt::Display for DecodeError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            DecodeError::Garbage { bytes } => {
                write!(f, "{bytes} bytes before a MAVLink start marker")
            }
            DecodeError::Truncated { need, have } => {
                write!(f, "truncated frame: need {need} bytes, have {have}")
            }
            DecodeError::BadChecksum { msgid } => write!(f, "bad checksum on message id {msgid}"),
            DecodeError::UnknownMessage { msgid } => {
                write!(f, "message id {msgid} is not in the common dialect")
            }
            DecodeError::BadPayload { msgid, reason } => {
                write!(f, "message id {msgid} does not parse: {reason}")
            }
            DecodeError::UnsupportedFlags { flags } => {
                write!(
                    f,
                    "unsupported MAVLink 2 incompatibility flags {flags:#04x}"
                )
            }
            DecodeError::Refused {
                msgid,
                system,
                component,
                verdict,
            } => {
                let why = match verdict {
                    Verdict::Unsigned => "not signed",
                    Verdict::BadSignature => "signed with another key (or altered)",
                    Verdict::Replayed => "a replay (its signature timestamp is not new)",
                    Verdict::Signed | Verdict::AllowedUnsigned => "accepted",
                };
                write!(
                    f,
                    "message id {msgid} from system {system} component {component} refused by \
                     link signing: {why}"
                )
            }
        }
    }
}

impl std::error::Error for DecodeError {}

/// What one attempt at the front of a buffer found.
#[derive(Debug)]
pub enum Step {
    /// A frame, and how many bytes it used.
    Frame(Box<Frame>, usize),
    /// A bad candidate: drop `consumed` bytes and try again.
    Bad(DecodeError, usize),
    /// Not enough bytes yet for the frame that starts here (streams wait for more).
    NeedMore { need: usize },
}

/// Try to decode one frame at the start of `buf`.
pub fn decode_one(buf: &[u8]) -> Step {
    let start = match buf.iter().position(|&b| b == STX_V1 || b == STX_V2) {
        Some(0) => 0,
        Some(n) => return Step::Bad(DecodeError::Garbage { bytes: n }, n),
        None => {
            return if buf.is_empty() {
                Step::NeedMore { need: 1 }
            } else {
                Step::Bad(DecodeError::Garbage { bytes: buf.len() }, buf.len())
            }
        }
    };
    debug_assert_eq!(start, 0);
    if buf.len() < 2 {
        return Step::NeedMore { need: 2 };
    }
    let len = buf[1] as usize;
    let v2 = buf[0] == STX_V2;
    let (header_len, total) = if v2 {
        if buf.len() < 3 {
            return Step::NeedMore { need: 3 };
        }
        let flags = buf[2];
        let sig = if flags & IFLAG_SIGNED != 0 {
            SIGNATURE
        } else {
            0
        };
        (V2_HEADER, V2_HEADER + len + CHECKSUM + sig)
    } else {
        (V1_HEADER, V1_HEADER + len + CHECKSUM)
    };
    if buf.len() < total {
        return Step::NeedMore { need: total };
    }
    let msgid = if v2 {
        u32::from_le_bytes([buf[7], buf[8], buf[9], 0])
    } else {
        buf[5] as u32
    };
    if v2 && buf[2] & !IFLAG_SIGNED != 0 {
        return Step::Bad(DecodeError::UnsupportedFlags { flags: buf[2] }, 1);
    }
    if MavMessage::default_message_from_id(msgid).is_none() {
        // Unknown messages cannot be checksum-checked; a real frame of another dialect is skipped
        // whole, but a false start marker inside noise would swallow good bytes, so resync by one.
        return Step::Bad(DecodeError::UnknownMessage { msgid }, 1);
    }
    let crc_end = header_len + len;
    let crc = mavlink::calculate_crc(&buf[1..crc_end], MavMessage::extra_crc(msgid));
    let got = u16::from_le_bytes([buf[crc_end], buf[crc_end + 1]]);
    if crc != got {
        return Step::Bad(DecodeError::BadChecksum { msgid }, 1);
    }
    let (version, header) = if v2 {
        (
            MavlinkVersion::V2,
            MavHeader {
                sequence: buf[4],
                system_id: buf[5] as u32,
                component_id: buf[6],
            },
        )
    } else {
        (
            MavlinkVersion::V1,
            MavHeader {
                sequence: buf[2],
                system_id: buf[3] as u32,
                component_id: buf[4],
            },
        )
    };
    match MavMessage::parse(version, msgid, &buf[header_len..crc_end]) {
        Ok(msg) => Step::Frame(
            Box::new(Frame {
                header,
                version,
                msg,
                signed: v2 && buf[2] & IFLAG_SIGNED != 0,
            }),
            total,
        ),
        Err(e) => Step::Bad(
            DecodeError::BadPayload {
                msgid,
                reason: e.to_string(),
            },
            total,
        ),
    }
}

/// Decode every frame in one datagram (PX4 packs several per datagram). Bad candidates are
/// reported to `on_error` and skipped; the rest of the datagram is still read.
pub fn decode_datagram(buf: &[u8], on_frame: impl FnMut(Frame), on_error: impl FnMut(DecodeError)) {
    decode_datagram_signed(buf, None, on_frame, on_error)
}

/// [`decode_datagram`] on a link that may be signed: with a `signer`, a frame its signature
/// does not pass goes to `on_error` as [`DecodeError::Refused`].
pub fn decode_datagram_signed(
    mut buf: &[u8],
    signer: Option<&Signer>,
    mut on_frame: impl FnMut(Frame),
    mut on_error: impl FnMut(DecodeError),
) {
    let mut truncated = false;
    while !buf.is_empty() {
        match decode_one(buf) {
            Step::Frame(f, n) => {
                match judge(signer, &buf[..n], &f) {
                    Ok(()) => on_frame(*f),
                    Err(e) => on_error(e),
                }
                buf = &buf[n..];
            }
            Step::Bad(e, n) => {
                // Garbage after a cut frame is that frame's tail, already counted.
                if !(truncated && matches!(e, DecodeError::Garbage { .. })) {
                    on_error(e);
                }
                buf = &buf[n.max(1)..];
            }
            Step::NeedMore { need } => {
                // A datagram never continues: report the cut frame once, then keep scanning in
                // case the start marker was a stray byte before a whole frame.
                if !truncated {
                    on_error(DecodeError::Truncated {
                        need,
                        have: buf.len(),
                    });
                    truncated = true;
                }
                buf = &buf[1..];
            }
        }
    }
}

/// A decoded frame's bytes judged by the link's signing, if any.
fn judge(signer: Option<&Signer>, bytes: &[u8], f: &Frame) -> Result<(), DecodeError> {
    let Some(s) = signer else {
        return Ok(());
    };
    let msgid = f.msg.message_id();
    match s.verify(bytes, msgid) {
        Verdict::Signed | Verdict::AllowedUnsigned => Ok(()),
        verdict => Err(DecodeError::Refused {
            msgid,
            system: f.header.system_id as u8,
            component: f.header.component_id,
            verdict,
        }),
    }
}

/// Reassembles frames from a byte stream (TCP, serial) delivered in arbitrary chunks.
#[derive(Debug, Default)]
pub struct StreamDecoder {
    buf: Vec<u8>,
    /// Where the unread bytes of `buf` start (consumed bytes are dropped at the next push,
    /// once per chunk: resynchronising byte by byte through noise stays linear).
    start: usize,
    signer: Option<Arc<Signer>>,
}

impl StreamDecoder {
    pub fn new() -> Self {
        Self {
            buf: Vec::with_capacity(4 * MAX_FRAME),
            start: 0,
            signer: None,
        }
    }

    /// Judge every frame by `signer` (see [`decode_datagram_signed`]).
    pub fn with_signer(mut self, signer: Option<Arc<Signer>>) -> Self {
        self.signer = signer;
        self
    }

    pub fn push(&mut self, bytes: &[u8]) {
        self.buf.drain(..self.start);
        self.start = 0;
        self.buf.extend_from_slice(bytes);
    }

    /// The next frame or error, or `None` until more bytes arrive.
    pub fn next_frame(&mut self) -> Option<Result<Frame, DecodeError>> {
        let rest = &self.buf[self.start..];
        if rest.is_empty() {
            return None;
        }
        match decode_one(rest) {
            Step::Frame(f, n) => {
                let judged = judge(self.signer.as_deref(), &rest[..n], &f);
                self.start += n;
                Some(judged.map(|()| *f))
            }
            Step::Bad(e, n) => {
                self.start += n.max(1).min(rest.len());
                Some(Err(e))
            }
            Step::NeedMore { .. } => None,
        }
    }
}

/// Writes our messages as MAVLink 2 frames with our ids and a running sequence number.
#[derive(Debug, Clone)]
pub struct Encoder {
    /// Signs every frame when the link is signed.
    signer: Option<Arc<Signer>>,
    pub system_id: u8,
    pub component_id: u8,
    seq: u8,
}

impl Encoder {
    pub fn new(system_id: u8, component_id: u8) -> Self {
        Self {
            signer: None,
            system_id,
            component_id,
            seq: 0,
        }
    }

    /// Sign every frame with `signer`.
    pub fn with_signer(mut self, signer: Arc<Signer>) -> Self {
        self.signer = Some(signer);
        self
    }

    /// Start or stop signing (the emulator, when SETUP_SIGNING changes its key).
    pub fn set_signer(&mut self, signer: Option<Arc<Signer>>) {
        self.signer = signer;
    }

    pub fn signer(&self) -> Option<&Arc<Signer>> {
        self.signer.as_ref()
    }

    /// One frame, ready for the wire.
    pub fn encode(&mut self, msg: &MavMessage) -> MAVLinkV2MessageRaw {
        let header = MavHeader {
            system_id: self.system_id as u32,
            component_id: self.component_id,
            sequence: self.seq,
        };
        self.seq = self.seq.wrapping_add(1);
        let mut raw = MAVLinkV2MessageRaw::new();
        if let Some(s) = &self.signer {
            // The flag is covered by the checksum: set before serialising, signed after.
            *raw.incompatibility_flags_mut() = super::signing::IFLAG_SIGNED;
            raw.serialize_message(header, msg);
            s.sign(&mut raw);
        } else {
            raw.serialize_message(header, msg);
        }
        raw
    }

    /// Append one frame to `out` (several frames may share a datagram).
    pub fn encode_into(&mut self, msg: &MavMessage, out: &mut Vec<u8>) {
        let raw = self.encode(msg);
        out.extend_from_slice(raw.raw_bytes());
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use mavlink::dialects::common::{MavAutopilot, MavModeFlag, MavState, MavType, HEARTBEAT_DATA};

    fn heartbeat() -> MavMessage {
        MavMessage::HEARTBEAT(HEARTBEAT_DATA {
            custom_mode: 6 << 16,
            mavtype: MavType::MAV_TYPE_QUADROTOR,
            autopilot: MavAutopilot::MAV_AUTOPILOT_PX4,
            base_mode: MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
            system_status: MavState::MAV_STATE_STANDBY,
            mavlink_version: 3,
        })
    }

    fn collect(buf: &[u8]) -> (Vec<Frame>, Vec<DecodeError>) {
        let mut f = Vec::new();
        let mut e = Vec::new();
        decode_datagram(buf, |x| f.push(x), |x| e.push(x));
        (f, e)
    }

    #[test]
    fn round_trip_two_frames_in_one_datagram() {
        let mut enc = Encoder::new(1, 1);
        let mut buf = Vec::new();
        enc.encode_into(&heartbeat(), &mut buf);
        enc.encode_into(&heartbeat(), &mut buf);
        let (frames, errors) = collect(&buf);
        assert!(errors.is_empty(), "{errors:?}");
        assert_eq!(frames.len(), 2);
        assert_eq!(frames[0].msg, heartbeat());
        assert_eq!(frames[0].header.system_id, 1);
        assert_eq!(frames[1].header.sequence, 1);
    }

    #[test]
    fn corruption_is_reported_and_later_frames_survive() {
        let mut enc = Encoder::new(1, 1);
        let mut buf = vec![0x00, 0x11, 0x22];
        enc.encode_into(&heartbeat(), &mut buf);
        let n = buf.len();
        buf[n - 3] ^= 0xFF; // payload byte of the first frame
        enc.encode_into(&heartbeat(), &mut buf);
        let (frames, errors) = collect(&buf);
        assert_eq!(frames.len(), 1, "{errors:?}");
        assert!(matches!(errors[0], DecodeError::Garbage { bytes: 3 }));
        assert!(errors
            .iter()
            .any(|e| matches!(e, DecodeError::BadChecksum { msgid: 0 })));
    }

    #[test]
    fn truncated_and_random_bytes_never_panic() {
        let mut enc = Encoder::new(1, 1);
        let mut buf = Vec::new();
        enc.encode_into(&heartbeat(), &mut buf);
        for cut in 0..buf.len() {
            let (frames, _) = collect(&buf[..cut]);
            assert!(frames.is_empty());
        }
        use rand::{Rng, SeedableRng};
        let mut rng = rand::rngs::StdRng::seed_from_u64(3);
        for _ in 0..2000 {
            let n = rng.random_range(0..400);
            let mut junk: Vec<u8> = (0..n).map(|_| rng.random()).collect();
            if n > 0 && rng.random_bool(0.5) {
                junk[0] = STX_V2;
            }
            collect(&junk);
            let mut s = StreamDecoder::new();
            s.push(&junk);
            while s.next_frame().is_some() {}
        }
    }

    #[test]
    fn stream_decoder_reassembles_byte_by_byte() {
        let mut enc = Encoder::new(7, 191);
        let mut buf = Vec::new();
        for _ in 0..3 {
            enc.encode_into(&heartbeat(), &mut buf);
        }
        let mut s = StreamDecoder::new();
        let mut got = 0;
        for b in &buf {
            s.push(std::slice::from_ref(b));
            while let Some(r) = s.next_frame() {
                let f = r.expect("clean stream");
                assert_eq!(f.header.system_id, 7);
                got += 1;
            }
        }
        assert_eq!(got, 3);
    }

    #[test]
    fn mavlink1_is_accepted() {
        let mut raw = mavlink::MAVLinkV1MessageRaw::new();
        raw.serialize_message(
            MavHeader {
                system_id: 255,
                component_id: 190,
                sequence: 9,
            },
            &heartbeat(),
        );
        let (frames, errors) = collect(raw.raw_bytes());
        assert!(errors.is_empty(), "{errors:?}");
        assert_eq!(frames[0].version, MavlinkVersion::V1);
        assert_eq!(frames[0].header.component_id, 190);
    }
}
