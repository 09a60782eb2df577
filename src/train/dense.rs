//! Trainable dense layers and MLP stacks: forward with fused bias + activation, and the manual
//! backward pass (weight, bias and input gradients), over buffers allocated once.
//!
//! Parameters are not owned here: a layer is a [`DenseSpec`] holding offsets into the model's
//! one flat parameter vector, so Adam, gradient clipping, checkpoints and the per-thread
//! gradient sums all work on plain `[f32]`. Activations live in [`MlpBuffers`], sized for the
//! largest chunk of rows a thread processes; a branch that runs on a segment of rows (one task)
//! uses those rows of the buffer.

use super::activation;
use super::matmul::{self, View, ViewMut};
pub use crate::policy::network::Activation;

/// One dense layer `y = act(W x + b)` inside a flat parameter vector.
#[derive(Debug, Clone, PartialEq)]
pub struct DenseSpec {
    pub inputs: usize,
    pub outputs: usize,
    /// Offset of `W` (`[outputs][inputs]`, row-major).
    pub weight: usize,
    /// Offset of `b` (`[outputs]`).
    pub bias: usize,
    pub activation: Activation,
}

impl DenseSpec {
    pub fn weight<'a>(&self, params: &'a [f32]) -> &'a [f32] {
        &params[self.weight..self.weight + self.inputs * self.outputs]
    }
    pub fn bias<'a>(&self, params: &'a [f32]) -> &'a [f32] {
        &params[self.bias..self.bias + self.outputs]
    }
    /// Number of parameters (weights and biases).
    pub fn len(&self) -> usize {
        self.outputs * (self.inputs + 1)
    }
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// A stack of dense layers.
#[derive(Debug, Clone, PartialEq)]
pub struct MlpSpec {
    pub layers: Vec<DenseSpec>,
}

impl MlpSpec {
    /// Lay out an MLP with the given widths (`[inputs, hidden.., outputs]`) at `*offset` of the
    /// parameter vector, advancing `offset`. Hidden layers use tanh, the last `output`.
    pub fn allocate(widths: &[usize], output: Activation, offset: &mut usize) -> Self {
        let layers = widths
            .windows(2)
            .enumerate()
            .map(|(i, w)| {
                let weight = *offset;
                let bias = weight + w[0] * w[1];
                *offset = bias + w[1];
                DenseSpec {
                    inputs: w[0],
                    outputs: w[1],
                    weight,
                    bias,
                    activation: if i + 2 == widths.len() {
                        output
                    } else {
                        Activation::Tanh
                    },
                }
            })
            .collect();
        Self { layers }
    }

    pub fn inputs(&self) -> usize {
        self.layers[0].inputs
    }
    pub fn outputs(&self) -> usize {
        self.layers.last().map_or(0, |l| l.outputs)
    }
    /// Output widths of the layers (what [`MlpBuffers`] holds).
    pub fn widths(&self) -> Vec<usize> {
        self.layers.iter().map(|l| l.outputs).collect()
    }

    /// Forward over `x.rows` rows, writing every layer's output to rows `r0..` of `buf`.
    pub fn forward(&self, params: &[f32], x: View<'_>, buf: &mut MlpBuffers, r0: usize) {
        assert_eq!(x.cols, self.inputs(), "mlp input width");
        let rows = x.rows;
        for (l, layer) in self.layers.iter().enumerate() {
            let (before, after) = buf.acts.split_at_mut(l);
            let out = &mut after[0][r0 * layer.outputs..(r0 + rows) * layer.outputs];
            let input = if l == 0 {
                x
            } else {
                let w = self.layers[l - 1].outputs;
                View::new(&before[l - 1][r0 * w..(r0 + rows) * w], rows, w)
            };
            matmul::forward(
                ViewMut::new(out, rows, layer.outputs),
                input,
                layer.weight(params),
                layer.outputs,
            );
            match layer.activation {
                Activation::Tanh => activation::bias_tanh(out, layer.bias(params)),
                Activation::Identity => activation::bias_identity(out, layer.bias(params)),
            }
        }
    }

    /// Backward over rows `r0..r0 + x.rows`: expects the gradient of the loss w.r.t. the MLP
    /// output in `buf.output_grad_mut(..)`; adds the parameter gradients into `grad` (laid
    /// out like the parameters) and, if asked, writes (or adds) the gradient w.r.t. input
    /// columns `input_grad.c0..` into `input_grad.dst`. `x` must be the forward's input.
    pub fn backward(
        &self,
        params: &[f32],
        grad: &mut [f32],
        x: View<'_>,
        buf: &mut MlpBuffers,
        r0: usize,
        input_grad: Option<InputGrad<'_>>,
    ) {
        let rows = x.rows;
        let mut input_grad = input_grad;
        for l in (0..self.layers.len()).rev() {
            let layer = &self.layers[l];
            let o = layer.outputs;
            let (g_before, g_after) = buf.grads.split_at_mut(l);
            let dz = &mut g_after[0][r0 * o..(r0 + rows) * o];
            let y = &buf.acts[l][r0 * o..(r0 + rows) * o];
            {
                let db = &mut grad[layer.bias..layer.bias + o];
                match layer.activation {
                    Activation::Tanh => activation::tanh_backward(dz, y, db),
                    Activation::Identity => activation::identity_backward(dz, db),
                }
            }
            let input = if l == 0 {
                x
            } else {
                let w = self.layers[l - 1].outputs;
                View::new(&buf.acts[l - 1][r0 * w..(r0 + rows) * w], rows, w)
            };
            let dz = View::new(dz, rows, o);
            matmul::weight_grad(
                &mut grad[layer.weight..layer.weight + layer.inputs * o],
                dz,
                input,
            );
            if l > 0 {
                let w = layer.inputs;
                let dx = &mut g_before[l - 1][r0 * w..(r0 + rows) * w];
                matmul::input_grad(
                    ViewMut::new(dx, rows, w),
                    dz,
                    layer.weight(params),
                    w,
                    0,
                    false,
                );
            } else if let Some(ig) = input_grad.take() {
                matmul::input_grad(
                    ig.dst,
                    dz,
                    layer.weight(params),
                    layer.inputs,
                    ig.c0,
                    ig.accumulate,
                );
            }
        }
    }
}

/// Where the first layer's input gradient goes: columns `c0..c0 + dst.cols` of the input.
#[derive(Debug)]
pub struct InputGrad<'a> {
    pub dst: ViewMut<'a>,
    pub c0: usize,
    /// Add to `dst` instead of overwriting it.
    pub accumulate: bool,
}

/// Activations and their gradients of one MLP stage, for up to `capacity` rows.
#[derive(Debug, Clone, Default)]
pub struct MlpBuffers {
    widths: Vec<usize>,
    acts: Vec<Vec<f32>>,
    grads: Vec<Vec<f32>>,
}

impl MlpBuffers {
    /// Buffers for layers with output `widths`; `with_grads = false` for inference only.
    pub fn new(widths: &[usize], capacity: usize, with_grads: bool) -> Self {
        Self {
            widths: widths.to_vec(),
            acts: widths.iter().map(|w| vec![0.0; w * capacity]).collect(),
            grads: if with_grads {
                widths.iter().map(|w| vec![0.0; w * capacity]).collect()
            } else {
                Vec::new()
            },
        }
    }

    fn out_width(&self) -> usize {
        *self.widths.last().expect("mlp buffers of an empty stage")
    }

    /// The MLP's output, rows `r0..r1`, row-major.
    pub fn output(&self, r0: usize, r1: usize) -> &[f32] {
        let w = self.out_width();
        &self.acts[self.acts.len() - 1][r0 * w..r1 * w]
    }

    /// Where the loss gradient w.r.t. the output, rows `r0..r1`, goes before `backward`.
    pub fn output_grad_mut(&mut self, r0: usize, r1: usize) -> &mut [f32] {
        let w = self.out_width();
        let n = self.grads.len();
        &mut self.grads[n - 1][r0 * w..r1 * w]
    }

    /// The output and its gradient buffer together, rows `r0..r1`.
    pub fn output_and_grad_mut(&mut self, r0: usize, r1: usize) -> (&[f32], &mut [f32]) {
        let w = self.out_width();
        let n = self.acts.len();
        (
            &self.acts[n - 1][r0 * w..r1 * w],
            &mut self.grads[n - 1][r0 * w..r1 * w],
        )
    }

    /// After `backward`: the first layer's pre-activation gradient, rows `r0..r1` (for an
    /// input gradient over more than one column range).
    pub fn first_grad(&self, r0: usize, r1: usize) -> &[f32] {
        let w = self.widths[0];
        &self.grads[0][r0 * w..r1 * w]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// f64 sum of `c . y` over the MLP output, the scalar the finite differences look at.
    fn objective(mlp: &MlpSpec, params: &[f32], x: &[f32], rows: usize, c: &[f32]) -> f64 {
        let mut buf = MlpBuffers::new(&mlp.widths(), rows, false);
        mlp.forward(params, View::new(x, rows, mlp.inputs()), &mut buf, 0);
        buf.output(0, rows)
            .iter()
            .zip(c)
            .map(|(y, c)| *y as f64 * *c as f64)
            .sum()
    }

    fn values(n: usize, seed: u64, scale: f32) -> Vec<f32> {
        let mut s = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
        (0..n)
            .map(|_| {
                s ^= s << 13;
                s ^= s >> 7;
                s ^= s << 17;
                ((s >> 40) as f32 / (1u64 << 24) as f32 * 2.0 - 1.0) * scale
            })
            .collect()
    }

    /// Central finite differences (f32 parameters, f64 objective) of every parameter and of
    /// every input against the manual backward of a one-layer MLP.
    fn check_layer(activation: Activation) {
        let (rows, inp, out) = (6, 5, 4);
        let mut offset = 0;
        let mlp = MlpSpec::allocate(&[inp, out], activation, &mut offset);
        let params = values(offset, 1, 0.6);
        let x = values(rows * inp, 2, 1.0);
        let c = values(rows * out, 3, 1.0);
        let mut buf = MlpBuffers::new(&mlp.widths(), rows, true);
        mlp.forward(&params, View::new(&x, rows, inp), &mut buf, 0);
        buf.output_grad_mut(0, rows).copy_from_slice(&c);
        let mut grad = vec![0.0f32; offset];
        let mut dx = vec![0.0f32; rows * inp];
        mlp.backward(
            &params,
            &mut grad,
            View::new(&x, rows, inp),
            &mut buf,
            0,
            Some(InputGrad {
                dst: ViewMut::new(&mut dx, rows, inp),
                c0: 0,
                accumulate: false,
            }),
        );
        let eps = 1e-2f32;
        // The step actually taken (f32 rounding of `v + eps`), not the nominal one.
        let check = |analytic: f32, plus: f64, minus: f64, step: f64, what: &str| {
            let numeric = (plus - minus) / step;
            let err = (analytic as f64 - numeric).abs();
            assert!(
                err <= 2e-3 * numeric.abs().max(0.05),
                "{what}: analytic {analytic}, numeric {numeric}"
            );
        };
        for i in 0..offset {
            let mut p = params.clone();
            p[i] = params[i] + eps;
            let plus = objective(&mlp, &p, &x, rows, &c);
            p[i] = params[i] - eps;
            let minus = objective(&mlp, &p, &x, rows, &c);
            let step = (params[i] + eps) as f64 - (params[i] - eps) as f64;
            check(grad[i], plus, minus, step, &format!("param {i}"));
        }
        for i in 0..rows * inp {
            let mut xx = x.clone();
            xx[i] = x[i] + eps;
            let plus = objective(&mlp, &params, &xx, rows, &c);
            xx[i] = x[i] - eps;
            let minus = objective(&mlp, &params, &xx, rows, &c);
            let step = (x[i] + eps) as f64 - (x[i] - eps) as f64;
            check(dx[i], plus, minus, step, &format!("input {i}"));
        }
    }

    #[test]
    fn dense_tanh_layer_matches_finite_differences() {
        check_layer(Activation::Tanh);
    }

    #[test]
    fn identity_output_layer_matches_finite_differences() {
        check_layer(Activation::Identity);
    }

    #[test]
    fn forward_matches_policy_network_reference() {
        // The same weights through policy::network::Dense (scalar libm) agree to 1e-6.
        let mut offset = 0;
        let mlp = MlpSpec::allocate(&[7, 16, 3], Activation::Identity, &mut offset);
        let params = values(offset, 5, 0.5);
        let x = values(4 * 7, 6, 2.0);
        let mut buf = MlpBuffers::new(&mlp.widths(), 4, false);
        mlp.forward(&params, View::new(&x, 4, 7), &mut buf, 0);
        let reference = crate::policy::network::Mlp {
            layers: mlp
                .layers
                .iter()
                .map(|l| crate::policy::network::Dense {
                    inputs: l.inputs,
                    outputs: l.outputs,
                    weight: l.weight(&params).to_vec(),
                    bias: l.bias(&params).to_vec(),
                    activation: l.activation,
                })
                .collect(),
        };
        for r in 0..4 {
            let want = reference.forward(&x[r * 7..r * 7 + 7]);
            for (a, b) in buf.output(r, r + 1).iter().zip(&want) {
                assert!((a - b).abs() < 1e-6, "{a} vs {b}");
            }
        }
    }
}
