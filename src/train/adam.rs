//! The optimiser: Adam with bias correction, after clipping the gradient by its global norm
//! over all parameters (PyTorch's `clip_grad_norm_` + `Adam`, as CleanRL's PPO uses them).
//!
//! Why global-norm clipping and not per tensor: clipping each tensor separately changes the
//! gradient's direction; PPO's `max_grad_norm` is specified over the whole parameter vector.

use super::activation::{multiversion, sum_squares};

/// Adam state over a flat parameter vector.
#[derive(Debug, Clone, PartialEq)]
pub struct Adam {
    pub beta1: f32,
    pub beta2: f32,
    pub eps: f32,
    /// First and second moment estimates, laid out like the parameters.
    pub m: Vec<f32>,
    pub v: Vec<f32>,
    /// Number of updates taken (the bias correction's `t`).
    pub step: u64,
}

impl Adam {
    pub fn new(len: usize, beta1: f32, beta2: f32, eps: f32) -> Self {
        Self {
            beta1,
            beta2,
            eps,
            m: vec![0.0; len],
            v: vec![0.0; len],
            step: 0,
        }
    }

    /// Forget the moments and the step count: the next step is a first step again.
    pub fn reset(&mut self) {
        self.m.fill(0.0);
        self.v.fill(0.0);
        self.step = 0;
    }

    /// One bias-corrected Adam step on `params` with gradient `grad` and learning rate `lr`.
    pub fn update(&mut self, params: &mut [f32], grad: &[f32], lr: f32) {
        let all = 0..params.len();
        self.update_parts(params, grad, &[(all, lr)]);
    }

    /// One Adam step (one step count) with a learning rate per range of the parameters;
    /// a parameter in no range keeps its value and moments. With one rate over every range
    /// the arithmetic is [`Adam::update`]'s, element for element.
    pub fn update_parts(
        &mut self,
        params: &mut [f32],
        grad: &[f32],
        parts: &[(std::ops::Range<usize>, f32)],
    ) {
        assert_eq!(params.len(), self.m.len(), "adam: parameter count");
        assert_eq!(grad.len(), self.m.len(), "adam: gradient count");
        self.step += 1;
        let t = self.step as i32;
        let bc1 = 1.0 - (self.beta1 as f64).powi(t);
        let bc2 = 1.0 - (self.beta2 as f64).powi(t);
        for (r, lr) in parts {
            let c = AdamCoefs {
                beta1: self.beta1,
                beta2: self.beta2,
                step_size: (*lr as f64 / bc1) as f32,
                inv_sqrt_bc2: (1.0 / bc2.sqrt()) as f32,
                eps: self.eps,
            };
            let (p, g) = (&mut params[r.clone()], &grad[r.clone()]);
            adam_kernel(p, g, &mut self.m[r.clone()], &mut self.v[r.clone()], &c);
        }
    }
}

#[derive(Debug, Clone, Copy)]
struct AdamCoefs {
    beta1: f32,
    beta2: f32,
    step_size: f32,
    inv_sqrt_bc2: f32,
    eps: f32,
}

multiversion! {
    /// `m = b1 m + (1 - b1) g; v = b2 v + (1 - b2) g²; p -= step_size m / (sqrt(v) / sqrt(bc2)
    /// + eps)`, PyTorch's arithmetic order.
    fn adam_kernel(p: &mut [f32], g: &[f32], m: &mut [f32], v: &mut [f32], c: &AdamCoefs) {
        let (b1, b2) = (c.beta1, c.beta2);
        for (((p, g), m), v) in p.iter_mut().zip(g).zip(m.iter_mut()).zip(v.iter_mut()) {
            *m = b1 * *m + (1.0 - b1) * *g;
            *v = b2 * *v + (1.0 - b2) * *g * *g;
            let denom = v.sqrt() * c.inv_sqrt_bc2 + c.eps;
            *p -= c.step_size * *m / denom;
        }
    }
}

/// Scale `grad` so that its global L2 norm is at most `max_norm` (no-op when it already is);
/// returns the norm before clipping. A non-finite norm leaves the gradient as it is, for the
/// caller to detect.
pub fn clip_global_norm(grad: &mut [f32], max_norm: f32) -> f64 {
    let mut sq = 0.0f64;
    sum_squares(grad, &mut sq);
    let norm = sq.sqrt();
    // PyTorch's clip_grad_norm_: coefficient max_norm / (norm + 1e-6), applied when below 1.
    let coef = max_norm as f64 / (norm + 1e-6);
    if norm.is_finite() && coef < 1.0 {
        let coef = coef as f32;
        grad.iter_mut().for_each(|g| *g *= coef);
    }
    norm
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn clipping_uses_the_global_norm() {
        // Two "tensors" [3, 4] and [12]: global norm 13, per-tensor norms 5 and 12.
        let mut g = vec![3.0f32, 4.0, 12.0];
        let n = clip_global_norm(&mut g, 1.3);
        assert!((n - 13.0).abs() < 1e-9);
        let want = [0.3f32, 0.4, 1.2];
        for (a, b) in g.iter().zip(want) {
            assert!((a - b).abs() < 1e-6, "{a} vs {b}");
        }
        // Direction kept, norm now max_norm.
        let mut g2 = vec![3.0f32, 4.0, 12.0];
        clip_global_norm(&mut g2, 100.0);
        assert_eq!(g2, vec![3.0, 4.0, 12.0]);
    }

    #[test]
    fn a_rate_per_part_is_one_adam_per_part() {
        let grads = [
            [0.5f32, -4.0, 2.0, 0.1],
            [0.3, 1.0, -2.0, 0.0],
            [-0.2, 0.5, 0.7, 3.0],
        ];
        let (mut one, mut two) = (
            Adam::new(4, 0.9, 0.999, 1e-8),
            Adam::new(4, 0.9, 0.999, 1e-8),
        );
        let (mut p1, mut p2) = (vec![1.0f32, -2.0, 0.5, 0.0], vec![1.0f32, -2.0, 0.5, 0.0]);
        for g in &grads {
            one.update(&mut p1, g, 0.01);
            two.update_parts(&mut p2, g, &[(0..1, 0.01), (1..4, 0.01)]);
        }
        assert_eq!(
            p1, p2,
            "one rate cut into parts is the single update, bit for bit"
        );
        // Two rates: each part moves as an Adam of its own rate would move it.
        let (mut slow, mut fast) = (
            Adam::new(4, 0.9, 0.999, 1e-8),
            Adam::new(4, 0.9, 0.999, 1e-8),
        );
        let (mut ps, mut pf) = (vec![1.0f32, -2.0, 0.5, 0.0], vec![1.0f32, -2.0, 0.5, 0.0]);
        let mut split = Adam::new(4, 0.9, 0.999, 1e-8);
        let mut p = vec![1.0f32, -2.0, 0.5, 0.0];
        for g in &grads {
            slow.update(&mut ps, g, 1e-4);
            fast.update(&mut pf, g, 1e-2);
            split.update_parts(&mut p, g, &[(0..2, 1e-4), (2..4, 1e-2)]);
        }
        assert_eq!(&p[..2], &ps[..2]);
        assert_eq!(&p[2..], &pf[2..]);
        assert_ne!(ps, pf);
    }

    #[test]
    fn adam_first_steps_match_hand_computation() {
        // Step 1: m = 0.1 g, v = 0.001 g², m̂ = g, v̂ = g², so p -= lr g / (|g| + eps) = lr sign(g)
        // (up to eps).
        let mut a = Adam::new(2, 0.9, 0.999, 1e-8);
        let mut p = vec![1.0f32, -2.0];
        a.update(&mut p, &[0.5, -4.0], 0.01);
        assert!(
            (p[0] - 0.99).abs() < 1e-6 && (p[1] + 1.99).abs() < 1e-6,
            "{p:?}"
        );
        // Step 2 with the same gradient: m̂ = g, v̂ = g² again.
        a.update(&mut p, &[0.5, -4.0], 0.01);
        assert!(
            (p[0] - 0.98).abs() < 1e-6 && (p[1] + 1.98).abs() < 1e-6,
            "{p:?}"
        );
        // Step 3 with gradient 0 on p[0]: m = 0.9 (0.19 * 0.5) ... computed in f64 here.
        a.update(&mut p, &[0.0, -4.0], 0.01);
        let m: f64 = 0.9 * (0.9 * 0.05 + 0.05);
        let v: f64 = 0.999 * (0.999 * 0.00025 + 0.00025);
        let mh = m / (1.0 - 0.9f64.powi(3));
        let vh = v / (1.0 - 0.999f64.powi(3));
        let want = 0.98 - 0.01 * mh / (vh.sqrt() + 1e-8);
        assert!((p[0] as f64 - want).abs() < 1e-6, "{} vs {want}", p[0]);
        assert_eq!(a.step, 3);
    }
}
