//! A linear layer on row tiles: `out = act(x·W + b)` or `out += x·W + b`, with the
//! matmul done by faer (sequential; the caller parallelizes over tiles) and the bias
//! and activation fused into one pass over the tile while it is in cache.

use faer::linalg::matmul::matmul;
use faer::{Accum, MatMut, MatRef, Par};

use super::activation::{bias_activation, Activation};

/// Weights prepacked at load: `w` is `[input, output]` row-major (the file stores
/// PyTorch's `[output, input]`).
#[derive(Clone, Debug)]
pub struct Linear {
    pub input: usize,
    pub output: usize,
    pub w: Vec<f32>,
    pub b: Vec<f32>,
}

impl Linear {
    /// From file layout `weight [output, input]`, `bias [output]`.
    pub fn from_weights(weight: &[f32], bias: &[f32], output: usize, input: usize) -> Self {
        assert_eq!(weight.len(), output * input);
        assert_eq!(bias.len(), output);
        let mut w = vec![0f32; input * output];
        for o in 0..output {
            for i in 0..input {
                w[i * output + o] = weight[o * input + i];
            }
        }
        Linear {
            input,
            output,
            w,
            b: bias.to_vec(),
        }
    }

    /// Sub-block of rows `rows` of the `[input, output]` matrix (for split inputs).
    pub fn rows(&self, rows: std::ops::Range<usize>) -> MatRef<'_, f32> {
        MatRef::from_row_major_slice(
            &self.w[rows.start * self.output..rows.end * self.output],
            rows.len(),
            self.output,
        )
    }

    pub fn weight(&self) -> MatRef<'_, f32> {
        self.rows(0..self.input)
    }

    /// `out[r, :] = act(x[r, :]·W + b)`; `x` is `[rows, input]`, `out` `[rows, output]`.
    pub fn forward(&self, x: &[f32], out: &mut [f32], act: Activation) {
        let rows = x.len() / self.input;
        debug_assert_eq!(out.len(), rows * self.output);
        gemm(x, self.input, self.weight(), out, Accum::Replace);
        bias_activation(out, &self.b, act);
    }

    /// Residual form: `out[r, :] += x[r, :]·W + b`.
    pub fn forward_add(&self, x: &[f32], out: &mut [f32]) {
        gemm(x, self.input, self.weight(), out, Accum::Add);
        bias_activation(out, &self.b, Activation::None);
    }
}

/// `out (rows × n) {=, +=} x (rows × k, row-major) · w (k × n)`.
pub fn gemm(x: &[f32], k: usize, w: MatRef<'_, f32>, out: &mut [f32], accum: Accum) {
    let n = w.ncols();
    let rows = x.len() / k;
    if rows == 0 {
        return;
    }
    let lhs = MatRef::from_row_major_slice(&x[..rows * k], rows, k);
    let dst = MatMut::from_row_major_slice_mut(&mut out[..rows * n], rows, n);
    matmul(dst, accum, lhs, w, 1.0, Par::Seq);
}
