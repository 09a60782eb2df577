//! The three matrix products of a dense layer, as safe functions over slices with explicit
//! shapes, on the `gemm` crate.
//!
//! Layout everywhere in the engine: activations row-major `[rows][features]` (one sample per
//! row), weights row-major `[outputs][inputs]` (the ONNX Gemm `transB = 1` layout that
//! `policy::network::Dense` uses). Each product runs on one thread: the engine parallelises by
//! splitting the batch, which also spreads the elementwise passes over the cores (see
//! `engine.rs`). `gemm` itself splits the work by output tiles only, never the reduction, so
//! results do not depend on how it schedules.

/// A read-only row-major matrix: element `(r, c)` is `data[r * ld + c]`.
#[derive(Debug, Clone, Copy)]
pub struct View<'a> {
    pub data: &'a [f32],
    pub rows: usize,
    pub cols: usize,
    pub ld: usize,
}

impl<'a> View<'a> {
    /// A contiguous `[rows][cols]` matrix.
    pub fn new(data: &'a [f32], rows: usize, cols: usize) -> Self {
        Self::strided(data, rows, cols, cols)
    }

    /// Columns `0..cols` of a matrix whose rows are `ld` apart.
    pub fn strided(data: &'a [f32], rows: usize, cols: usize, ld: usize) -> Self {
        assert!(cols <= ld, "matrix view: {cols} columns in rows of {ld}");
        assert!(
            rows == 0 || data.len() >= (rows - 1) * ld + cols,
            "matrix view: {} values cannot hold {rows} x {cols} (ld {ld})",
            data.len()
        );
        Self {
            data,
            rows,
            cols,
            ld,
        }
    }

    /// Columns `c0..c0 + cols` of this view.
    pub fn columns(&self, c0: usize, cols: usize) -> View<'a> {
        assert!(c0 + cols <= self.cols, "matrix view: column range");
        if self.rows == 0 {
            return View::strided(&[], 0, cols, self.ld);
        }
        View::strided(&self.data[c0..], self.rows, cols, self.ld)
    }
}

/// A writable row-major matrix, like [`View`].
#[derive(Debug)]
pub struct ViewMut<'a> {
    pub data: &'a mut [f32],
    pub rows: usize,
    pub cols: usize,
    pub ld: usize,
}

impl<'a> ViewMut<'a> {
    pub fn new(data: &'a mut [f32], rows: usize, cols: usize) -> Self {
        Self::strided(data, rows, cols, cols)
    }

    pub fn strided(data: &'a mut [f32], rows: usize, cols: usize, ld: usize) -> Self {
        assert!(cols <= ld, "matrix view: {cols} columns in rows of {ld}");
        assert!(
            rows == 0 || data.len() >= (rows - 1) * ld + cols,
            "matrix view: {} values cannot hold {rows} x {cols} (ld {ld})",
            data.len()
        );
        Self {
            data,
            rows,
            cols,
            ld,
        }
    }
}

/// `dst (m x n) = [dst +] a (m x k) * b (k x n)`, all given by pointer and strides.
///
/// SAFETY (of the callers below): every index the shapes and strides reach lies inside the
/// slices the pointers come from, which the public functions assert, and `dst` does not alias
/// `a` or `b` (guaranteed by `&mut` against `&`).
#[allow(clippy::too_many_arguments)]
fn product(
    m: usize,
    n: usize,
    k: usize,
    dst: *mut f32,
    dst_rs: usize,
    accumulate: bool,
    a: *const f32,
    a_rs: usize,
    a_cs: usize,
    b: *const f32,
    b_rs: usize,
    b_cs: usize,
) {
    if m == 0 || n == 0 {
        return;
    }
    if k == 0 {
        if !accumulate {
            for r in 0..m {
                // SAFETY: rows of dst are inside the asserted extent.
                unsafe { std::ptr::write_bytes(dst.add(r * dst_rs), 0, n) };
            }
        }
        return;
    }
    // SAFETY: see the function comment; gemm reads `a`, `b` (and `dst` when accumulating)
    // within `m, n, k` and the strides, and writes only `dst`.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst,
            1,
            dst_rs as isize,
            accumulate,
            a,
            a_cs as isize,
            a_rs as isize,
            b,
            b_cs as isize,
            b_rs as isize,
            1.0,
            1.0,
            false,
            false,
            false,
            gemm::Parallelism::None,
        );
    }
}

/// Forward product of a dense layer: `y (rows x out) = x (rows x in) W^T`, `W` `[out][in]`.
pub fn forward(y: ViewMut<'_>, x: View<'_>, weight: &[f32], outputs: usize) {
    let inputs = x.cols;
    assert_eq!(weight.len(), outputs * inputs, "forward: weight shape");
    assert_eq!((y.rows, y.cols), (x.rows, outputs), "forward: output shape");
    product(
        x.rows,
        outputs,
        inputs,
        y.data.as_mut_ptr(),
        y.ld,
        false,
        x.data.as_ptr(),
        x.ld,
        1,
        weight.as_ptr(),
        1,
        inputs,
    );
}

/// Weight gradient of a dense layer: `dW (out x in) += dz^T (out x rows) x (rows x in)`.
pub fn weight_grad(dweight: &mut [f32], dz: View<'_>, x: View<'_>) {
    let (outputs, inputs) = (dz.cols, x.cols);
    assert_eq!(dweight.len(), outputs * inputs, "weight_grad: weight shape");
    assert_eq!(dz.rows, x.rows, "weight_grad: rows");
    product(
        outputs,
        inputs,
        x.rows,
        dweight.as_mut_ptr(),
        inputs,
        true,
        dz.data.as_ptr(),
        1,
        dz.ld,
        x.data.as_ptr(),
        x.ld,
        1,
    );
}

/// Input gradient of a dense layer, restricted to input columns `c0..c0 + dx.cols`:
/// `dx (rows x cols) = [dx +] dz (rows x out) W[:, c0..c0 + cols]`.
pub fn input_grad(
    dx: ViewMut<'_>,
    dz: View<'_>,
    weight: &[f32],
    inputs: usize,
    c0: usize,
    accumulate: bool,
) {
    let outputs = dz.cols;
    assert_eq!(weight.len(), outputs * inputs, "input_grad: weight shape");
    assert!(c0 + dx.cols <= inputs, "input_grad: column range");
    assert_eq!(dx.rows, dz.rows, "input_grad: rows");
    product(
        dz.rows,
        dx.cols,
        outputs,
        dx.data.as_mut_ptr(),
        dx.ld,
        accumulate,
        dz.data.as_ptr(),
        dz.ld,
        1,
        weight[c0..].as_ptr(),
        inputs,
        1,
    );
}

#[cfg(test)]
mod tests {
    use super::*;

    fn naive(a: &[f32], ar: usize, ac: usize, b: &[f32], bc: usize) -> Vec<f64> {
        let mut out = vec![0.0f64; ar * bc];
        for i in 0..ar {
            for j in 0..bc {
                for k in 0..ac {
                    out[i * bc + j] += a[i * ac + k] as f64 * b[k * bc + j] as f64;
                }
            }
        }
        out
    }

    fn values(n: usize, seed: usize) -> Vec<f32> {
        (0..n)
            .map(|i| (((i + seed) * 2_654_435_761usize) % 1000) as f32 / 500.0 - 1.0)
            .collect()
    }

    #[test]
    fn three_products_match_naive() {
        let (rows, inp, out) = (37, 23, 11);
        let x = values(rows * inp, 1);
        let w = values(out * inp, 2);
        let dz = values(rows * out, 3);
        let wt: Vec<f32> = (0..inp * out)
            .map(|i| w[(i % out) * inp + i / out])
            .collect();
        // forward
        let mut y = vec![0.0f32; rows * out];
        forward(
            ViewMut::new(&mut y, rows, out),
            View::new(&x, rows, inp),
            &w,
            out,
        );
        for (a, b) in y.iter().zip(naive(&x, rows, inp, &wt, out)) {
            assert!((*a as f64 - b).abs() < 1e-5);
        }
        // weight gradient accumulates
        let mut dw = vec![1.0f32; out * inp];
        weight_grad(&mut dw, View::new(&dz, rows, out), View::new(&x, rows, inp));
        let dzt: Vec<f32> = (0..rows * out)
            .map(|i| dz[(i % rows) * out + i / rows])
            .collect();
        for (a, b) in dw.iter().zip(naive(&dzt, out, rows, &x, inp)) {
            assert!((*a as f64 - (b + 1.0)).abs() < 1e-4);
        }
        // input gradient of columns 5..12, into a strided destination
        let mut dx = vec![0.0f32; rows * 9];
        input_grad(
            ViewMut::strided(&mut dx, rows, 7, 9),
            View::new(&dz, rows, out),
            &w,
            inp,
            5,
            false,
        );
        let full = naive(&dz, rows, out, &w, inp);
        for r in 0..rows {
            for c in 0..7 {
                assert!((dx[r * 9 + c] as f64 - full[r * inp + 5 + c]).abs() < 1e-5);
            }
            assert_eq!(dx[r * 9 + 7], 0.0);
        }
    }
}
