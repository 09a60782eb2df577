//! MAVLink 2 message signing (<https://mavlink.io/en/guide/message_signing.html>) for one link:
//! the secret key read from its key file, every outgoing frame signed, every incoming frame
//! judged (signed by this key and newer than the last one of its stream, or refused). The
//! signature itself and the replay check (a per-stream timestamp that must grow) are the
//! `mavlink` crate's (`mav2-message-signing`); this module adds the key file, the verdict a link
//! can count and log, and the unsigned messages an autopilot lets through.
//!
//! Used by the daemon's link ([`super::connection::MavConnection`]) and by the emulator, which
//! answers as PX4 and ArduPilot do once a key is set up (see `sitl::signing`).

use mavlink::{MAVLinkV2MessageRaw, SigningConfig, SigningData};
use std::path::Path;

/// A link's 32-byte secret key.
#[derive(Clone, PartialEq, Eq)]
pub struct LinkKey(pub [u8; 32]);

impl std::fmt::Debug for LinkKey {
    /// Never prints the key.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "LinkKey(sha256 {})", &key_id(&self.0))
    }
}

/// The first 8 hex digits of the key's SHA-256: names a key in logs without revealing it.
pub fn key_id(key: &[u8; 32]) -> String {
    use sha2::Digest;
    let d = sha2::Sha256::digest(key);
    d.iter().take(4).map(|b| format!("{b:02x}")).collect()
}

impl LinkKey {
    /// Read a key file. Accepted forms:
    /// - 64 hex digits (surrounding whitespace ignored), e.g. `printf %s 'passphrase' | sha256sum`
    ///   (MAVProxy's `signing setup PASSPHRASE` and QGroundControl derive the key that way);
    /// - 32 raw bytes;
    /// - PX4's key file (`/mavlink/mavlink-signing-key.bin`): 32 bytes of key then an 8-byte
    ///   little-endian timestamp, which is ignored here.
    ///
    /// On Unix the file must not be readable by group or others (like an ssh key); an all-zero
    /// key is refused (PX4 and ArduPilot read it as "signing off").
    pub fn load(path: &Path) -> Result<LinkKey, String> {
        let shown = path.display();
        let bytes = std::fs::read(path).map_err(|e| format!("signing key file {shown}: {e}"))?;
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt;
            let mode = std::fs::metadata(path)
                .map_err(|e| format!("signing key file {shown}: {e}"))?
                .permissions()
                .mode();
            if mode & 0o077 != 0 {
                return Err(format!(
                    "signing key file {shown} is readable by others (mode {:o}); allowed: \
                     owner only (chmod 600 {shown})",
                    mode & 0o777
                ));
            }
        }
        let key = Self::parse(&bytes).map_err(|e| format!("signing key file {shown}: {e}"))?;
        Ok(key)
    }

    /// The key from a key file's bytes (see [`Self::load`]).
    pub fn parse(bytes: &[u8]) -> Result<LinkKey, String> {
        let mut key = [0u8; 32];
        match bytes.len() {
            32 | 40 => key.copy_from_slice(&bytes[..32]),
            _ => {
                let text = std::str::from_utf8(bytes)
                    .ok()
                    .map(str::trim)
                    .filter(|t| t.len() == 64 && t.bytes().all(|b| b.is_ascii_hexdigit()))
                    .ok_or_else(|| {
                        format!(
                            "{} bytes that are not a key; allowed: 64 hex digits, 32 raw bytes, \
                             or PX4's 40-byte key file",
                            bytes.len()
                        )
                    })?;
                for (i, k) in key.iter_mut().enumerate() {
                    *k = u8::from_str_radix(&text[2 * i..2 * i + 2], 16)
                        .map_err(|e| e.to_string())?;
                }
            }
        }
        if key.iter().all(|&b| b == 0) {
            return Err("the key is all zeros, which autopilots read as \"signing off\"".into());
        }
        Ok(LinkKey(key))
    }
}

/// What signing says of one incoming frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Verdict {
    /// Signed with this link's key, newer than the last frame of its stream.
    Signed,
    /// Not signed (or MAVLink 1), but a message this end lets through unsigned.
    AllowedUnsigned,
    /// Not signed, or MAVLink 1: refused.
    Unsigned,
    /// Signed, but not with this key (or altered on the way).
    BadSignature,
    /// Correctly signed but not newer than the last frame of its stream: a replay (or a sender
    /// whose clock went back).
    Replayed,
}

/// One link's signing: signs what is sent, judges what arrives.
pub struct Signer {
    key: LinkKey,
    data: SigningData,
    /// An autopilot's own signing clock (10 us units since 2015), when it is not the wall
    /// clock: the next timestamp to sign with; it moves up to any newer one received.
    clock: Option<std::sync::Mutex<u64>>,
    link_id: u8,
    /// Message ids accepted unsigned (PX4 and ArduPilot each let a few through).
    allow_unsigned: &'static [u32],
}

impl std::fmt::Debug for Signer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Signer")
            .field("key", &self.key)
            .field("allow_unsigned", &self.allow_unsigned)
            .finish()
    }
}

/// The MAVLink 2 incompatibility flag of a signed frame.
pub const IFLAG_SIGNED: u8 = 0x01;

impl Signer {
    /// Sign with `key` as link `link_id`; accept unsigned frames only of `allow_unsigned`.
    pub fn new(key: LinkKey, link_id: u8, allow_unsigned: &'static [u32]) -> Signer {
        let data = SigningData::from_config(SigningConfig::new(key.0, link_id, true, false));
        Signer {
            key,
            data,
            clock: None,
            link_id,
            allow_unsigned,
        }
    }

    /// Sign with a clock of its own starting at `timestamp` (10 us since 2015-01-01) instead of
    /// the wall clock, as PX4 does after a boot (from the key file's timestamp): it advances by
    /// one per frame sent and jumps to any newer timestamp of a frame it accepts.
    pub fn with_clock(mut self, timestamp: u64) -> Signer {
        self.clock = Some(std::sync::Mutex::new(timestamp));
        self
    }

    /// Now on the signing clock MAVLink uses: 10 us units since 2015-01-01 UTC.
    pub fn wall_timestamp() -> u64 {
        let us = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_micros())
            .unwrap_or(0);
        (us.saturating_sub(1_420_070_400u128 * 1_000_000) / 10) as u64
    }

    pub fn key(&self) -> &LinkKey {
        &self.key
    }

    /// Sign a frame serialised with [`IFLAG_SIGNED`] set in its header (the flag is part of the
    /// checksum, so it must be set before the message is serialised).
    pub fn sign(&self, raw: &mut MAVLinkV2MessageRaw) {
        let Some(clock) = &self.clock else {
            self.data.sign_message(raw);
            return;
        };
        let mut c = clock.lock().unwrap_or_else(|e| e.into_inner());
        raw.signature_timestamp_bytes_mut()
            .copy_from_slice(&c.to_le_bytes()[..6]);
        *raw.signature_link_id_mut() = self.link_id;
        let mut sig = [0u8; 6];
        raw.calculate_signature(&self.key.0, &mut sig);
        raw.signature_value_mut().copy_from_slice(&sig);
        *c += 1;
    }

    /// Judge one whole frame (`frame` holds exactly its bytes, as the codec found them).
    pub fn verify(&self, frame: &[u8], msgid: u32) -> Verdict {
        let signed = frame.len() > 2 && frame[0] == 0xFD && frame[2] & IFLAG_SIGNED != 0;
        if !signed {
            return if self.allow_unsigned.contains(&msgid) {
                Verdict::AllowedUnsigned
            } else {
                Verdict::Unsigned
            };
        }
        let mut raw = MAVLinkV2MessageRaw::new();
        let Some(dst) = raw.as_mut_slice().get_mut(..frame.len()) else {
            return Verdict::BadSignature;
        };
        dst.copy_from_slice(frame);
        if self.data.verify_signature(&raw) {
            if let Some(clock) = &self.clock {
                let mut c = clock.lock().unwrap_or_else(|e| e.into_inner());
                *c = (*c).max(raw.signature_timestamp() + 1);
            }
            return Verdict::Signed;
        }
        // Refused: a wrong signature, or a right one that is not new (a replay).
        let mut sig = [0u8; 6];
        raw.calculate_signature(&self.key.0, &mut sig);
        if sig == raw.signature_value() {
            Verdict::Replayed
        } else {
            Verdict::BadSignature
        }
    }
}

/// Counts of refused frames on a signed link.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct SigningStats {
    pub unsigned: u64,
    pub bad_signature: u64,
    pub replayed: u64,
}

impl SigningStats {
    /// Count a refusal; true for the first of its kind and every 100th (what to log).
    pub fn count(&mut self, v: Verdict) -> bool {
        let n = match v {
            Verdict::Signed | Verdict::AllowedUnsigned => return false,
            Verdict::Unsigned => &mut self.unsigned,
            Verdict::BadSignature => &mut self.bad_signature,
            Verdict::Replayed => &mut self.replayed,
        };
        *n += 1;
        *n == 1 || n.is_multiple_of(100)
    }

    pub fn total(&self) -> u64 {
        self.unsigned + self.bad_signature + self.replayed
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::link::codec::Encoder;
    use mavlink::dialects::common::{MavMessage, PARAM_REQUEST_LIST_DATA};

    fn msg() -> MavMessage {
        MavMessage::PARAM_REQUEST_LIST(PARAM_REQUEST_LIST_DATA {
            target_system: 1,
            target_component: 1,
        })
    }

    fn key(b: u8) -> LinkKey {
        LinkKey([b; 32])
    }

    #[test]
    fn key_files_in_each_form() {
        let hex = "00".repeat(31) + "ff";
        let k = LinkKey::parse(format!("  {hex}\n").as_bytes()).unwrap();
        assert_eq!(k.0[31], 0xff);
        assert_eq!(LinkKey::parse(&[7u8; 32]).unwrap(), key(7));
        let mut px4 = vec![9u8; 32];
        px4.extend_from_slice(&123u64.to_le_bytes());
        assert_eq!(LinkKey::parse(&px4).unwrap(), key(9));
        for bad in [&b"abc"[..], &[0u8; 32][..], "zz".repeat(32).as_bytes()] {
            let e = LinkKey::parse(bad).unwrap_err();
            assert!(e.contains("allowed") || e.contains("all zeros"), "{e}");
        }
        assert!(!format!("{:?}", key(7)).contains("7, 7"));
    }

    #[test]
    fn signed_frames_pass_once_and_strangers_are_told_apart() {
        let tx = std::sync::Arc::new(Signer::new(key(1), 0, &[]));
        let rx = Signer::new(key(1), 0, &[0]);
        let wrong = Signer::new(key(2), 0, &[]);
        let mut enc = Encoder::new(1, 1).with_signer(tx);
        let a = enc.encode(&msg()).raw_bytes().to_vec();
        let b = enc.encode(&msg()).raw_bytes().to_vec();
        assert_eq!(a[2] & IFLAG_SIGNED, IFLAG_SIGNED);
        assert_eq!(rx.verify(&a, 21), Verdict::Signed);
        assert_eq!(rx.verify(&b, 21), Verdict::Signed);
        // The same bytes again, or an older frame after a newer one: replays.
        assert_eq!(rx.verify(&b, 21), Verdict::Replayed);
        assert_eq!(rx.verify(&a, 21), Verdict::Replayed);
        assert_eq!(
            wrong.verify(&enc.encode(&msg()).raw_bytes().to_vec(), 21),
            Verdict::BadSignature
        );
        // One bit flipped in the payload (checksum recomputed by an attacker or not): refused.
        let mut c = enc.encode(&msg()).raw_bytes().to_vec();
        c[10] ^= 1;
        assert_eq!(rx.verify(&c, 21), Verdict::BadSignature);
        let plain = Encoder::new(1, 1).encode(&msg()).raw_bytes().to_vec();
        assert_eq!(rx.verify(&plain, 21), Verdict::Unsigned);
        assert_eq!(rx.verify(&plain, 0), Verdict::AllowedUnsigned);
        let mut st = SigningStats::default();
        assert!(st.count(Verdict::Replayed));
        assert!(!st.count(Verdict::Replayed));
        assert!(!st.count(Verdict::Signed));
        assert_eq!(st.total(), 2);
    }
}
