//! One libFuzzer binary for every target of `quadpilot::fuzz::TARGETS`; the target is named by
//! `QUADPILOT_FUZZ_TARGET` (scripts/fuzz sets it).
#![no_main]

use libfuzzer_sys::fuzz_target;
use std::sync::OnceLock;

fn target() -> fn(&[u8]) {
    static T: OnceLock<fn(&[u8])> = OnceLock::new();
    *T.get_or_init(|| {
        let name = std::env::var("QUADPILOT_FUZZ_TARGET").unwrap_or_default();
        match quadpilot::fuzz::TARGETS.iter().find(|(n, _)| *n == name) {
            Some((_, f)) => *f,
            None => {
                let names: Vec<&str> = quadpilot::fuzz::TARGETS.iter().map(|(n, _)| *n).collect();
                eprintln!(
                    "QUADPILOT_FUZZ_TARGET={name:?}: allowed {}",
                    names.join(", ")
                );
                std::process::exit(2);
            }
        }
    })
}

fuzz_target!(|data: &[u8]| target()(data));
