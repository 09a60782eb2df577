//! The number type the dynamics are written over.
//!
//! The quadrotor model is written once, generic over [`Real`]. The single vehicle (SITL, fly's
//! fallback, eval) instantiates it with `f64`; the batch stepper instantiates it with [`Lanes`],
//! eight vehicles side by side in one value, so the same formula runs on SIMD registers. There is
//! no second copy of any equation: the batch path is the scalar path, lane-wise.

use std::ops::{Add, AddAssign, Div, Mul, Neg, Sub};

/// Arithmetic the dynamics need. `f64` and [`Lanes`] implement it.
pub trait Real:
    Copy
    + Add<Output = Self>
    + Sub<Output = Self>
    + Mul<Output = Self>
    + Div<Output = Self>
    + Neg<Output = Self>
    + AddAssign
{
    fn splat(x: f64) -> Self;
    fn sqrt(self) -> Self;
    fn min(self, other: Self) -> Self;
    fn max(self, other: Self) -> Self;
    /// Lane by lane: `yes` where `self >= 0`, else `no`.
    fn if_nonneg(self, yes: Self, no: Self) -> Self;
    #[inline(always)]
    fn clamp(self, lo: Self, hi: Self) -> Self {
        self.max(lo).min(hi)
    }
}

impl Real for f64 {
    #[inline(always)]
    fn splat(x: f64) -> Self {
        x
    }
    #[inline(always)]
    fn sqrt(self) -> Self {
        f64::sqrt(self)
    }
    #[inline(always)]
    fn min(self, other: Self) -> Self {
        f64::min(self, other)
    }
    #[inline(always)]
    fn max(self, other: Self) -> Self {
        f64::max(self, other)
    }
    #[inline(always)]
    fn if_nonneg(self, yes: Self, no: Self) -> Self {
        if self >= 0.0 {
            yes
        } else {
            no
        }
    }
}

/// Number of vehicles stepped together by the batch stepper.
pub const LANES: usize = 8;

/// Eight `f64`s operated on lane-wise; LLVM turns each operation into two AVX2 instructions.
#[derive(Clone, Copy, Debug, PartialEq)]
#[repr(align(64))]
pub struct Lanes(pub [f64; LANES]);

macro_rules! lane_binop {
    ($trait:ident, $fn:ident, $op:tt) => {
        impl $trait for Lanes {
            type Output = Lanes;
            #[inline(always)]
            fn $fn(self, rhs: Lanes) -> Lanes {
                let mut out = [0.0; LANES];
                for i in 0..LANES {
                    out[i] = self.0[i] $op rhs.0[i];
                }
                Lanes(out)
            }
        }
    };
}

lane_binop!(Add, add, +);
lane_binop!(Sub, sub, -);
lane_binop!(Mul, mul, *);
lane_binop!(Div, div, /);

impl Neg for Lanes {
    type Output = Lanes;
    #[inline(always)]
    fn neg(self) -> Lanes {
        let mut out = [0.0; LANES];
        for i in 0..LANES {
            out[i] = -self.0[i];
        }
        Lanes(out)
    }
}

impl AddAssign for Lanes {
    #[inline(always)]
    fn add_assign(&mut self, rhs: Lanes) {
        for i in 0..LANES {
            self.0[i] += rhs.0[i];
        }
    }
}

impl Real for Lanes {
    #[inline(always)]
    fn splat(x: f64) -> Self {
        Lanes([x; LANES])
    }
    #[inline(always)]
    fn sqrt(self) -> Self {
        let mut out = [0.0; LANES];
        for i in 0..LANES {
            out[i] = self.0[i].sqrt();
        }
        Lanes(out)
    }
    #[inline(always)]
    fn min(self, other: Self) -> Self {
        let mut out = [0.0; LANES];
        for i in 0..LANES {
            out[i] = self.0[i].min(other.0[i]);
        }
        Lanes(out)
    }
    #[inline(always)]
    fn max(self, other: Self) -> Self {
        let mut out = [0.0; LANES];
        for i in 0..LANES {
            out[i] = self.0[i].max(other.0[i]);
        }
        Lanes(out)
    }
    #[inline(always)]
    fn if_nonneg(self, yes: Self, no: Self) -> Self {
        let mut out = [0.0; LANES];
        for i in 0..LANES {
            out[i] = if self.0[i] >= 0.0 { yes.0[i] } else { no.0[i] };
        }
        Lanes(out)
    }
}
