//! MAVLink 2 signing as PX4 and ArduPilot do it once a key is set up, for the emulator:
//!
//! - A key comes from `[sitl] signing_key` (PX4's key on the SD card, ArduPilot's in its
//!   storage) or from a SETUP_SIGNING message addressed to the vehicle. With a key, every frame
//!   sent is signed and frames received must be signed with it, except the few each stack lets
//!   through unsigned: PX4 HEARTBEAT, RADIO_STATUS, ADSB_VEHICLE and COLLISION; ArduPilot
//!   RADIO_STATUS (and RADIO, which the common dialect does not define).
//! - SETUP_SIGNING is refused while armed (ArduPilot: WARNING "ERROR: Won't setup signing when
//!   armed"; PX4: CRITICAL "MAVLink signing: rejected while armed"). PX4 says INFO "MAVLink
//!   signing key accepted" for a new key; ArduPilot says nothing (both seen on the real stacks). Once a key is set, a SETUP_SIGNING must itself be signed with it
//!   (an unsigned one is refused like any unsigned frame). An all-zero key and timestamp turns
//!   signing off. The key lives as long as the emulator (PX4 writes it to its SD card).

use crate::link::mavlink::modes::AutopilotKind;
use crate::link::signing::{key_id, LinkKey, Signer, SigningStats};
use mavlink::dialects::common::{MavSeverity, SETUP_SIGNING_DATA};
use std::sync::Arc;

/// Message ids PX4 accepts unsigned once signing is on.
const PX4_UNSIGNED: &[u32] = &[0, 109, 246, 247];
/// ArduPilot's (RADIO_STATUS; its RADIO is not in the common dialect).
const ARDUPILOT_UNSIGNED: &[u32] = &[109];

/// What a SETUP_SIGNING did.
#[derive(Debug, Clone, PartialEq)]
pub enum SetupOutcome {
    /// Addressed to another vehicle: ignored.
    NotForUs,
    /// Refused; the STATUSTEXT the stack sends, if it sends one.
    Refused {
        text: Option<(MavSeverity, &'static str)>,
    },
    /// Signing on (or a new key), named by [`key_id`]; the STATUSTEXT the stack sends.
    KeySet(String, Option<(MavSeverity, &'static str)>),
    /// Signing off.
    Off,
}

/// The emulator's signing state.
#[derive(Debug)]
pub struct EmulatorSigning {
    profile: AutopilotKind,
    signer: Option<Arc<Signer>>,
    /// The signing clock starts this far behind the wall clock, s (0: the wall clock).
    clock_behind_s: f64,
    /// Frames refused for their signature.
    pub refused: SigningStats,
}

impl EmulatorSigning {
    pub fn new(profile: AutopilotKind, key: Option<LinkKey>) -> Self {
        let mut s = Self {
            profile,
            signer: None,
            clock_behind_s: 0.0,
            refused: SigningStats::default(),
        };
        if let Some(k) = key {
            s.set_key(k);
        }
        s
    }

    fn set_key(&mut self, key: LinkKey) {
        let allow = match self.profile {
            AutopilotKind::Px4 => PX4_UNSIGNED,
            AutopilotKind::Ardupilot => ARDUPILOT_UNSIGNED,
        };
        let mut s = Signer::new(key, 0, allow);
        if self.clock_behind_s > 0.0 {
            let behind = (self.clock_behind_s * 1e5) as u64;
            s = s.with_clock(Signer::wall_timestamp().saturating_sub(behind));
        }
        self.signer = Some(Arc::new(s));
    }

    /// Sign on a clock that starts `s` behind the wall clock, as PX4's does after a reboot (it
    /// restarts from the key file's timestamp) and ArduPilot's without GPS time: a peer that
    /// takes only recent timestamps refuses its frames until it hears a newer signed frame.
    pub fn with_clock_behind(mut self, s: f64) -> Self {
        self.clock_behind_s = s;
        if let Some(k) = self.signer.take() {
            self.set_key(k.key().clone());
        }
        self
    }

    /// The signer while signing is on.
    pub fn signer(&self) -> Option<&Arc<Signer>> {
        self.signer.as_ref()
    }

    /// SETUP_SIGNING from `sender`. `for_us`: its target is this vehicle (or broadcast).
    pub fn on_setup(&mut self, m: &SETUP_SIGNING_DATA, for_us: bool, armed: bool) -> SetupOutcome {
        if !for_us {
            return SetupOutcome::NotForUs;
        }
        if armed {
            return SetupOutcome::Refused {
                text: Some(match self.profile {
                    AutopilotKind::Ardupilot => (
                        MavSeverity::MAV_SEVERITY_WARNING,
                        "ERROR: Won't setup signing when armed",
                    ),
                    AutopilotKind::Px4 => (
                        MavSeverity::MAV_SEVERITY_CRITICAL,
                        "MAVLink signing: rejected while armed",
                    ),
                }),
            };
        }
        if m.initial_timestamp == 0 && m.secret_key.iter().all(|&b| b == 0) {
            self.signer = None;
            return SetupOutcome::Off;
        }
        match LinkKey::parse(&m.secret_key) {
            Ok(k) => {
                let id = key_id(&k.0);
                self.set_key(k);
                let text = match self.profile {
                    AutopilotKind::Px4 => Some((
                        MavSeverity::MAV_SEVERITY_INFO,
                        "MAVLink signing key accepted",
                    )),
                    AutopilotKind::Ardupilot => None,
                };
                SetupOutcome::KeySet(id, text)
            }
            // An all-zero key with a timestamp: PX4 treats it as a key; nothing can sign
            // with it meaningfully, so refuse it.
            Err(_) => SetupOutcome::Refused { text: None },
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn setup(key: u8, ts: u64) -> SETUP_SIGNING_DATA {
        SETUP_SIGNING_DATA {
            initial_timestamp: ts,
            target_system: 1,
            target_component: 1,
            secret_key: [key; 32],
        }
    }

    #[test]
    fn setup_signing_turns_it_on_and_off_when_disarmed_only() {
        let mut s = EmulatorSigning::new(AutopilotKind::Ardupilot, None);
        assert!(s.signer().is_none());
        assert_eq!(
            s.on_setup(&setup(5, 1), true, true),
            SetupOutcome::Refused {
                text: Some((
                    MavSeverity::MAV_SEVERITY_WARNING,
                    "ERROR: Won't setup signing when armed"
                ))
            }
        );
        assert!(s.signer().is_none());
        assert_eq!(
            s.on_setup(&setup(5, 1), false, false),
            SetupOutcome::NotForUs
        );
        assert!(matches!(
            s.on_setup(&setup(5, 1), true, false),
            SetupOutcome::KeySet(_, None)
        ));
        assert_eq!(s.signer().unwrap().key(), &LinkKey([5; 32]));
        assert_eq!(s.on_setup(&setup(0, 0), true, false), SetupOutcome::Off);
        assert!(s.signer().is_none());
        let px4 = EmulatorSigning::new(AutopilotKind::Px4, Some(LinkKey([3; 32])));
        assert!(px4.signer().is_some());
    }
}
