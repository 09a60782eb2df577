//! The CPU's instruction sets, detected once at run time, and the `multiversion!` macro that
//! compiles a hot loop for AVX-512, AVX2 + FMA and the x86-64 baseline and picks one per call.
//!
//! Why this exists: the release build targets plain x86-64 (and aarch64), so the binary runs on
//! any x86-64 CPU, the Atom of a companion board included; the loops that were measured to need
//! wide vectors (the batch physics lanes, the training engine's elementwise passes) get them by
//! this dispatch instead of a `target-cpu` flag that would make the whole binary die with
//! SIGILL on older CPUs. Matrix products (gemm) and tract pick their own kernels at run time.

use std::sync::OnceLock;

/// Instruction sets the kernels are compiled for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Isa {
    /// x86-64-v4: AVX-512 F/VL plus AVX2 and FMA.
    Avx512,
    /// x86-64-v3: AVX2 and FMA.
    Avx2,
    /// Whatever the target baseline is (SSE2 on x86-64). Correct, slower.
    Baseline,
}

/// The instruction set the kernels use on this machine, detected once.
pub fn isa() -> Isa {
    static ISA: OnceLock<Isa> = OnceLock::new();
    *ISA.get_or_init(|| {
        #[cfg(target_arch = "x86_64")]
        {
            if is_x86_feature_detected!("avx512f")
                && is_x86_feature_detected!("avx512vl")
                && is_x86_feature_detected!("avx2")
                && is_x86_feature_detected!("fma")
            {
                return Isa::Avx512;
            }
            if is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma") {
                return Isa::Avx2;
            }
        }
        Isa::Baseline
    })
}

/// Define a public kernel whose body is compiled once per [`Isa`] and dispatched at run time.
/// The body must be plain safe code; `#[inline(always)]` helpers it calls are compiled with the
/// same features.
macro_rules! multiversion {
    ($(#[$doc:meta])* $vis:vis fn $name:ident($($arg:ident : $ty:ty),* $(,)?) $body:block) => {
        $(#[$doc])*
        $vis fn $name($($arg: $ty),*) {
            #[inline(always)]
            fn generic($($arg: $ty),*) $body
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f,avx512vl,avx2,fma")]
                unsafe fn v4($($arg: $ty),*) {
                    generic($($arg),*)
                }
                #[target_feature(enable = "avx2,fma")]
                unsafe fn v3($($arg: $ty),*) {
                    generic($($arg),*)
                }
                use $crate::cpu::{isa, Isa};
                match isa() {
                    // SAFETY: `isa()` confirmed the CPU has these features.
                    Isa::Avx512 => return unsafe { v4($($arg),*) },
                    // SAFETY: as above.
                    Isa::Avx2 => return unsafe { v3($($arg),*) },
                    Isa::Baseline => {}
                }
            }
            generic($($arg),*)
        }
    };
}

pub(crate) use multiversion;
