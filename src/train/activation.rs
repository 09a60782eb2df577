//! Elementwise kernels of the training engine: a fast, accurate `tanh`, the fused bias +
//! activation pass after each matrix product, and the activation backward pass that also sums
//! the bias gradient.
//!
//! Why this file exists: the measurements (shared notes) put libm's scalar `tanh` at 41 % of a
//! training step and single-threaded elementwise passes at most of the rest. Here every pass is
//! one sweep over the data, written as plain loops that LLVM vectorises, compiled three times
//! (AVX-512, AVX2 + FMA, baseline) and picked once at run time from the CPU's features.
//!
//! Accuracy: [`tanh`] stays within about 1e-7 of the exact value over all of f32 (tested against
//! f64), so the engine's deterministic actions match the reference forward pass of
//! `policy::network` (libm `tanh`) and tract well inside 1e-5. Every path evaluates the same
//! formula with fused multiply-adds (`mul_add` is exactly rounded everywhere), so the three
//! builds return bit-identical results.

pub(crate) use crate::cpu::multiversion;

/// Below this |x| the odd polynomial is used, above it the exponential form.
const SMALL: f32 = 0.625;
/// tanh(x) rounds to ±1 in f32 for |x| above about 8.67 (and the formula gives exactly 1 at
/// 9.5); clamping keeps `exp` finite.
const BIG: f32 = 9.5;
/// tanh(x) = x + x³ p(x²) on |x| < SMALL; p fitted (weighted least squares driven towards
/// minimax, in f64) to the absolute error of the result; fit error 5e-11, far under f32 rounding.
const P: [f32; 6] = [
    -0.33333328,
    0.13333143,
    -0.053940315,
    0.021670686,
    -0.008112379,
    0.0020897114,
];

/// `e^y` for y in [0, 2 BIG]: y = n ln2 + r with |r| <= ln2/2, e^r by its Taylor series to r^7
/// (relative error 5e-9), 2^n assembled in the exponent bits.
#[inline(always)]
fn exp_pos(y: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    // ln 2 split so that n * LN2_HI is exact for the n that occur (|n| < 2^9).
    const LN2_HI: f32 = 0.693_145_75;
    const LN2_LO: f32 = 1.428_606_8e-6;
    // Adding 1.5 * 2^23 rounds to the nearest integer n in the default rounding mode and
    // leaves n in the low mantissa bits (`bits(t) = 0x4B40_0000 + n`), so 2^n is built with
    // integer operations only: no rounding instruction (the baseline build has none) and no
    // float-to-int cast (whose saturating semantics stop LLVM from vectorising).
    const ROUND: f32 = 12_582_912.0;
    let t = y.mul_add(LOG2E, ROUND);
    let n = t - ROUND;
    let r = (-n).mul_add(LN2_LO, (-n).mul_add(LN2_HI, y));
    let mut p: f32 = 1.0 / 5040.0;
    p = p.mul_add(r, 1.0 / 720.0);
    p = p.mul_add(r, 1.0 / 120.0);
    p = p.mul_add(r, 1.0 / 24.0);
    p = p.mul_add(r, 1.0 / 6.0);
    p = p.mul_add(r, 0.5);
    p = p.mul_add(r, 1.0);
    p = p.mul_add(r, 1.0);
    let scale = f32::from_bits(t.to_bits().wrapping_add(127u32.wrapping_sub(0x4B40_0000)) << 23);
    p * scale
}

/// Hyperbolic tangent, branch-free so that loops over it vectorise; NaN stays NaN.
#[inline(always)]
pub fn tanh(x: f32) -> f32 {
    let a = x.abs();
    // `if` rather than `min`: `min` would turn NaN into BIG and hide a diverged network.
    let a = if a > BIG { BIG } else { a };
    let s = a * a;
    let mut p = P[5];
    p = p.mul_add(s, P[4]);
    p = p.mul_add(s, P[3]);
    p = p.mul_add(s, P[2]);
    p = p.mul_add(s, P[1]);
    p = p.mul_add(s, P[0]);
    let small = (a * s).mul_add(p, a);
    let e = exp_pos(a + a);
    let large = 1.0 - 2.0 / (e + 1.0);
    let t = if a < SMALL { small } else { large };
    t.copysign(x)
}

multiversion! {
    /// In place over a row-major `[rows][width]` matrix: `y = tanh(y + bias)` per row.
    pub fn bias_tanh(y: &mut [f32], bias: &[f32]) {
        let w = bias.len();
        for row in y.chunks_exact_mut(w) {
            for (v, b) in row.iter_mut().zip(bias) {
                *v = tanh(*v + *b);
            }
        }
    }
}

multiversion! {
    /// In place over a row-major `[rows][width]` matrix: `y = y + bias` per row.
    pub fn bias_identity(y: &mut [f32], bias: &[f32]) {
        let w = bias.len();
        for row in y.chunks_exact_mut(w) {
            for (v, b) in row.iter_mut().zip(bias) {
                *v += *b;
            }
        }
    }
}

multiversion! {
    /// Backward through `y = tanh(z)`: turns `dy` (gradient w.r.t. the output) into `dz` in
    /// place, `dz = dy (1 - y²)`, and adds the column sums of `dz` to `dbias`.
    pub fn tanh_backward(dy: &mut [f32], y: &[f32], dbias: &mut [f32]) {
        let w = dbias.len();
        for (drow, yrow) in dy.chunks_exact_mut(w).zip(y.chunks_exact(w)) {
            for ((d, y), db) in drow.iter_mut().zip(yrow).zip(dbias.iter_mut()) {
                let dz = *d * (-*y).mul_add(*y, 1.0);
                *d = dz;
                *db += dz;
            }
        }
    }
}

multiversion! {
    /// Backward through an identity output: adds the column sums of `dy` to `dbias`.
    pub fn identity_backward(dy: &[f32], dbias: &mut [f32]) {
        let w = dbias.len();
        for drow in dy.chunks_exact(w) {
            for (d, db) in drow.iter().zip(dbias.iter_mut()) {
                *db += *d;
            }
        }
    }
}

multiversion! {
    /// `dst += src`, elementwise (reducing per-thread gradients).
    pub fn add_assign(dst: &mut [f32], src: &[f32]) {
        for (d, s) in dst.iter_mut().zip(src) {
            *d += *s;
        }
    }
}

multiversion! {
    /// Sum of squares, accumulated in f64 in a fixed order (global gradient norm).
    pub fn sum_squares(x: &[f32], out: &mut f64) {
        // Eight f32 partial sums per block vectorise; blocks are added in f64 so the norm of
        // 200k gradients does not lose precision.
        let mut total = 0.0f64;
        for block in x.chunks(1024) {
            let mut acc = [0.0f32; 16];
            let mut it = block.chunks_exact(16);
            for c in &mut it {
                for (a, v) in acc.iter_mut().zip(c) {
                    *a = v.mul_add(*v, *a);
                }
            }
            let mut s: f64 = acc.iter().map(|&a| a as f64).sum();
            for v in it.remainder() {
                s += (*v as f64) * (*v as f64);
            }
            total += s;
        }
        *out = total;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn max_error_over(lo: f32, hi: f32, steps: usize) -> f64 {
        let mut worst = 0.0f64;
        for i in 0..=steps {
            let x = lo + (hi - lo) * (i as f32 / steps as f32);
            let e = (tanh(x) as f64 - (x as f64).tanh()).abs();
            worst = worst.max(e);
        }
        worst
    }

    #[test]
    fn tanh_error_is_below_1e7_everywhere() {
        // Dense grid over the interesting range (both branches and their seam), every f32 in a
        // window around the seam, and the far tails.
        assert!(max_error_over(-10.0, 10.0, 4_000_000) < 1.0e-7);
        let seam = SMALL.to_bits();
        for bits in seam - 200_000..seam + 200_000 {
            let x = f32::from_bits(bits);
            let e = (tanh(x) as f64 - (x as f64).tanh()).abs();
            assert!(e < 1.0e-7, "x = {x}: error {e}");
        }
        for &x in &[
            1e-30f32,
            1e-8,
            -1e-8,
            20.0,
            -20.0,
            1e30,
            -1e30,
            f32::MAX,
            f32::MIN,
        ] {
            let e = (tanh(x) as f64 - (x as f64).tanh()).abs();
            assert!(e <= 1e-7 * (x as f64).abs().min(1.0), "x = {x}: error {e}");
        }
        assert_eq!(tanh(f32::INFINITY), 1.0);
        assert_eq!(tanh(f32::NEG_INFINITY), -1.0);
        assert!(tanh(f32::NAN).is_nan());
        assert_eq!(tanh(0.0).to_bits(), 0.0f32.to_bits());
        assert_eq!(tanh(-0.0).to_bits(), (-0.0f32).to_bits());
    }

    #[test]
    fn tanh_is_odd_and_monotone() {
        let mut prev = -1.0f32;
        for i in 0..200_000 {
            let x = -9.5 + 19.0 * (i as f32 / 200_000.0);
            let t = tanh(x);
            assert_eq!(t, -tanh(-x));
            assert!(t >= prev, "not monotone at {x}");
            prev = t;
        }
    }

    #[test]
    fn dispatched_kernels_match_scalar_formula() {
        let w = 37;
        let rows = 13;
        let bias: Vec<f32> = (0..w).map(|i| (i as f32 - 18.0) * 0.05).collect();
        let z: Vec<f32> = (0..w * rows)
            .map(|i| ((i * 7919) % 1000) as f32 / 100.0 - 5.0)
            .collect();
        let mut y = z.clone();
        bias_tanh(&mut y, &bias);
        for (i, v) in y.iter().enumerate() {
            assert_eq!(v.to_bits(), tanh(z[i] + bias[i % w]).to_bits());
        }
        let mut d: Vec<f32> = (0..w * rows).map(|i| (i % 11) as f32 - 5.0).collect();
        let d0 = d.clone();
        let mut db = vec![0.0f32; w];
        tanh_backward(&mut d, &y, &mut db);
        for (i, v) in d.iter().enumerate() {
            assert_eq!(*v, d0[i] * (-y[i]).mul_add(y[i], 1.0));
        }
        for (j, b) in db.iter().enumerate() {
            let s: f32 = (0..rows).map(|r| d[r * w + j]).sum();
            assert!((b - s).abs() <= 1e-5 * s.abs().max(1.0));
        }
    }
}
