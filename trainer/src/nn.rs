//! Differentiable building blocks, written from plain candle ops whose backward is
//! known to be right (candle's fused LayerNorm/softmax_last_dim have none: the
//! gradient graph is cut without an error). Every function here has a finite-difference test.

use candle_core::{Result, Tensor, D};

use hdvpd_runtime::schema::{bias, mlp_layer, weight};

use crate::native::elementwise;
use crate::params::Params;

/// `x·Wᵀ + b` over the last axis of `x` (any leading shape); `P.weight [out, in]`.
pub fn linear(p: &Params, prefix: &str, x: &Tensor) -> Result<Tensor> {
    let w = p.get(&weight(prefix))?;
    let b = p.get(&bias(prefix))?;
    let dims = x.dims().to_vec();
    let input = *dims.last().expect("linear input has an axis");
    let y = x.reshape(((), input))?.matmul(&w.t()?)?.broadcast_add(b)?;
    let mut out = dims;
    *out.last_mut().unwrap() = w.dim(0)?;
    y.reshape(out)
}

/// LayerNorm over the last axis, eps 1e-5 (docs/model.md §4), from differentiable ops.
pub fn layer_norm(p: &Params, prefix: &str, x: &Tensor) -> Result<Tensor> {
    let w = p.get(&weight(prefix))?;
    let b = p.get(&bias(prefix))?;
    if elementwise::enabled() {
        return x
            .contiguous()?
            .apply_op3(w, b, elementwise::LayerNorm { eps: 1e-5 });
    }
    let mean = x.mean_keepdim(D::Minus1)?;
    let xc = x.broadcast_sub(&mean)?;
    let var = xc.sqr()?.mean_keepdim(D::Minus1)?;
    let y = xc.broadcast_div(&(var + 1e-5)?.sqrt()?)?;
    y.broadcast_mul(w)?.broadcast_add(b)
}

/// GELU, tanh approximation (docs/model.md §4): ½x(1 + tanh(√(2/π)(x + 0.044715x³))).
/// Written out rather than `Tensor::gelu`, whose backward uses 6-digit constants.
pub fn gelu(x: &Tensor) -> Result<Tensor> {
    if elementwise::enabled() {
        return x.contiguous()?.apply_op1(elementwise::Gelu);
    }
    let c = (2.0 / std::f64::consts::PI).sqrt();
    // x·(1 + 0.044715x²) rather than powf(3): powf is a transcendental per element.
    let inner = ((x.sqr()? * 0.044715)? + 1.0)?.mul(x)?.affine(c, 0.0)?;
    ((inner.tanh()? + 1.0)? * x)?.affine(0.5, 0.0)
}

/// `Linear → GELU → Linear` with tensors `P.0`, `P.1` (one fused op where the native
/// ops are on: `native::mlp`).
pub fn mlp_gelu(p: &Params, prefix: &str, x: &Tensor) -> Result<Tensor> {
    if elementwise::enabled() {
        let (l0, l1) = (mlp_layer(prefix, 0), mlp_layer(prefix, 1));
        let (w0, w1) = (p.get(&weight(&l0))?, p.get(&weight(&l1))?);
        let parts = [w0, p.get(&bias(&l0))?, w1, p.get(&bias(&l1))?]
            .iter()
            .map(|t| t.flatten_all())
            .collect::<Result<Vec<_>>>()?;
        let dims = x.dims().to_vec();
        let input = *dims.last().expect("MLP input has an axis");
        let op = crate::native::mlp::GeluMlp::new(input, w0.dim(0)?, w1.dim(0)?);
        let y = x
            .reshape(((), input))?
            .contiguous()?
            .apply_op2(&Tensor::cat(&parts, 0)?, op)?;
        let mut out = dims;
        *out.last_mut().unwrap() = w1.dim(0)?;
        return y.reshape(out);
    }
    let h = gelu(&linear(p, &mlp_layer(prefix, 0), x)?)?;
    linear(p, &mlp_layer(prefix, 1), &h)
}

/// Numerically safe softplus: max(x, 0) + log(1 + e^(−|x|)).
pub fn softplus(x: &Tensor) -> Result<Tensor> {
    x.relu()? + (x.abs()?.neg()?.exp()? + 1.0)?.log()?
}

/// Logistic sigmoid 1 / (1 + e^(−x)).
pub fn sigmoid(x: &Tensor) -> Result<Tensor> {
    (x.neg()?.exp()? + 1.0)?.recip()
}

/// Euclidean norm over the last axis, keeping it: √(‖v‖² + ε²) − ε with ε = 1e-6.
/// A point is its own neighbour (distance 0), where the plain norm's gradient is 0/0;
/// this form is exact at 0 with gradient 0 there and differs from ‖v‖ by < 1e-6 m.
pub fn safe_norm(v: &Tensor) -> Result<Tensor> {
    const EPS: f64 = 1e-6;
    (v.sqr()?.sum_keepdim(D::Minus1)? + EPS * EPS)?.sqrt()? - EPS
}
