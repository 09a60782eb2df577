//! Seeded, reproducible parameter initialisation: orthogonal weights (the PPO implementation
//! detail that "What Matters in On-Policy RL" and CleanRL use), zero biases.
//!
//! The generator is written out here (xoshiro256++ seeded through SplitMix64) rather than taken
//! from `rand`, whose `StdRng` may change between versions: a seed must give the same network
//! in every build of quadpilot, or runs stop being reproducible.

/// xoshiro256++: small, fast, good enough for initialisation, shuffling and exploration noise.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Rng {
    s: [u64; 4],
}

impl Rng {
    pub fn new(seed: u64) -> Self {
        let mut x = seed;
        let mut next = || {
            x = x.wrapping_add(0x9E37_79B9_7F4A_7C15);
            let mut z = x;
            z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
            z ^ (z >> 31)
        };
        Self {
            s: [next(), next(), next(), next()],
        }
    }

    /// The generator's state (for checkpoints) and back.
    pub fn state(&self) -> [u64; 4] {
        self.s
    }
    pub fn from_state(s: [u64; 4]) -> Self {
        Self { s }
    }

    pub fn next_u64(&mut self) -> u64 {
        let s = &mut self.s;
        let result = (s[0].wrapping_add(s[3])).rotate_left(23).wrapping_add(s[0]);
        let t = s[1] << 17;
        s[2] ^= s[0];
        s[3] ^= s[1];
        s[1] ^= s[2];
        s[0] ^= s[3];
        s[2] ^= t;
        s[3] = s[3].rotate_left(45);
        result
    }

    /// Uniform in [0, 1).
    pub fn uniform(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }

    /// Uniform integer in `0..n` (n > 0), without modulo bias worth caring about (n << 2^64).
    pub fn below(&mut self, n: usize) -> usize {
        ((self.next_u64() as u128 * n as u128) >> 64) as usize
    }

    /// Standard normal (Box-Muller; one value per call, the pair's second half discarded so
    /// the stream stays simple to reason about).
    pub fn normal(&mut self) -> f64 {
        let u1 = 1.0 - self.uniform(); // (0, 1]
        let u2 = self.uniform();
        (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
    }

    /// Fisher-Yates shuffle.
    pub fn shuffle<T>(&mut self, v: &mut [T]) {
        for i in (1..v.len()).rev() {
            let j = self.below(i + 1);
            v.swap(i, j);
        }
    }
}

/// Fill `w` (`[rows][cols]`, row-major) with a scaled orthogonal matrix: rows orthonormal when
/// `rows <= cols`, columns orthonormal otherwise, times `gain`.
pub fn orthogonal(w: &mut [f32], rows: usize, cols: usize, gain: f64, rng: &mut Rng) {
    assert_eq!(w.len(), rows * cols);
    // Orthonormalise the shorter side's vectors (each as long as the longer side).
    let (n, len) = if rows <= cols {
        (rows, cols)
    } else {
        (cols, rows)
    };
    let mut v: Vec<Vec<f64>> = (0..n)
        .map(|_| (0..len).map(|_| rng.normal()).collect())
        .collect();
    for i in 0..n {
        // Modified Gram-Schmidt, twice ("twice is enough") for orthogonality to rounding.
        for _ in 0..2 {
            for j in 0..i {
                let (done, rest) = v.split_at_mut(i);
                let d: f64 = rest[0].iter().zip(&done[j]).map(|(a, b)| a * b).sum();
                for (a, b) in rest[0].iter_mut().zip(&done[j]) {
                    *a -= d * b;
                }
            }
        }
        let norm = v[i].iter().map(|a| a * a).sum::<f64>().sqrt();
        for a in v[i].iter_mut() {
            *a /= norm;
        }
    }
    for r in 0..rows {
        for c in 0..cols {
            let x = if rows <= cols { v[r][c] } else { v[c][r] };
            w[r * cols + c] = (gain * x) as f32;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn orthogonal_has_orthonormal_short_side() {
        for &(rows, cols) in &[(4usize, 9usize), (9, 4), (6, 6)] {
            let mut w = vec![0.0f32; rows * cols];
            orthogonal(&mut w, rows, cols, 2.0, &mut Rng::new(3));
            let (n, dot): (usize, Box<dyn Fn(usize, usize) -> f64>) = if rows <= cols {
                (
                    rows,
                    Box::new(|a, b| {
                        (0..cols)
                            .map(|c| w[a * cols + c] as f64 * w[b * cols + c] as f64)
                            .sum()
                    }),
                )
            } else {
                (
                    cols,
                    Box::new(|a, b| {
                        (0..rows)
                            .map(|r| w[r * cols + a] as f64 * w[r * cols + b] as f64)
                            .sum()
                    }),
                )
            };
            for a in 0..n {
                for b in 0..n {
                    let want = if a == b { 4.0 } else { 0.0 };
                    assert!((dot(a, b) - want).abs() < 1e-5, "{rows}x{cols} ({a},{b})");
                }
            }
        }
    }

    #[test]
    fn generator_is_reproducible_and_roughly_normal() {
        let a: Vec<u64> = {
            let mut r = Rng::new(7);
            (0..5).map(|_| r.next_u64()).collect()
        };
        let b: Vec<u64> = {
            let mut r = Rng::new(7);
            (0..5).map(|_| r.next_u64()).collect()
        };
        assert_eq!(a, b);
        assert_ne!(Rng::new(8).next_u64(), a[0]);
        let mut r = Rng::new(1);
        let x: Vec<f64> = (0..100_000).map(|_| r.normal()).collect();
        let mean = x.iter().sum::<f64>() / x.len() as f64;
        let var = x.iter().map(|v| (v - mean) * (v - mean)).sum::<f64>() / x.len() as f64;
        assert!(
            mean.abs() < 0.02 && (var - 1.0).abs() < 0.02,
            "{mean} {var}"
        );
    }
}
