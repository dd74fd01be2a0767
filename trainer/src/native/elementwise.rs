//! GELU and LayerNorm as fused candle ops with hand-written backward passes (the
//! candle graph spelled each as 8–10 elementwise ops, each allocating a tensor and
//! keeping it for its backward). Arithmetic in f64 whatever the tensors' dtype.
//!
//! GELU (tanh form, as `nn::gelu`): `g(x) = ½x(1 + tanh(u))`, `u = c(x + 0.044715x³)`,
//! `g'(x) = ½(1 + t) + ½x(1 − t²)·c(1 + 3·0.044715x²)`.
//! LayerNorm over the last axis (as `nn::layer_norm`, eps 1e-5): with
//! `x̂ = (x − μ)/σ`, `σ = √(var + eps)`, `y = γ x̂ + β`:
//! `∂L/∂x = (ĝ − mean(ĝ) − x̂·mean(ĝ x̂))/σ` with `ĝ = γ ⊙ ∂L/∂y`;
//! `∂L/∂γ = Σ_rows ∂L/∂y ⊙ x̂`, `∂L/∂β = Σ_rows ∂L/∂y`.

use std::cell::Cell;

use candle_core::{CpuStorage, CustomOp1, CustomOp3, Layout, Result, Shape, Tensor};

use super::storage::{f64s, like, storage, values};

thread_local! {
    static ENABLED: Cell<bool> = const { Cell::new(false) };
}

/// Whether the layers of `nn` use the fused ops on this thread (the native engine
/// turns them on for its snippets; the candle engine and the f64 gradient checks of
/// the candle graph keep them off).
pub fn enabled() -> bool {
    ENABLED.with(Cell::get)
}

/// Turns the fused ops on for this thread until the guard is dropped.
pub struct Enable(bool);

impl Enable {
    pub fn new() -> Self {
        Enable(ENABLED.with(|c| c.replace(true)))
    }
}

impl Default for Enable {
    fn default() -> Self {
        Self::new()
    }
}

impl Drop for Enable {
    fn drop(&mut self) {
        ENABLED.with(|c| c.set(self.0));
    }
}

/// GELU (tanh form) and its derivative at `x`.
pub(crate) fn gelu(x: f64) -> (f64, f64) {
    let c = (2.0 / std::f64::consts::PI).sqrt();
    let t = (c * x * (1.0 + 0.044715 * x * x)).tanh();
    let slope = 0.5 * (1.0 + t) + 0.5 * x * (1.0 - t * t) * c * (1.0 + 3.0 * 0.044715 * x * x);
    (0.5 * x * (1.0 + t), slope)
}

/// GELU (tanh form).
pub struct Gelu;

impl CustomOp1 for Gelu {
    fn name(&self) -> &'static str {
        "gelu-tanh"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let (v, dt) = values(s, l)?;
        Ok((
            storage(v.into_iter().map(|x| gelu(x).0).collect(), dt),
            l.shape().clone(),
        ))
    }

    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        let (x, g) = (f64s(arg)?, f64s(grad)?);
        let d = x.iter().zip(&g).map(|(&x, &g)| g * gelu(x).1).collect();
        Ok(Some(like(d, arg)?))
    }
}

/// LayerNorm over the last axis with weight and bias.
pub struct LayerNorm {
    pub eps: f64,
}

impl LayerNorm {
    /// `(x̂, 1/σ)` per row of width `n`.
    fn normalize(&self, x: &[f64], n: usize) -> (Vec<f64>, Vec<f64>) {
        let mut xh = vec![0.0; x.len()];
        let mut inv = vec![0.0; x.len() / n];
        for (r, (row, out)) in x.chunks(n).zip(xh.chunks_mut(n)).enumerate() {
            let mean = row.iter().sum::<f64>() / n as f64;
            let var = row.iter().map(|v| (v - mean) * (v - mean)).sum::<f64>() / n as f64;
            let is = 1.0 / (var + self.eps).sqrt();
            for (o, v) in out.iter_mut().zip(row) {
                *o = (v - mean) * is;
            }
            inv[r] = is;
        }
        (xh, inv)
    }
}

impl CustomOp3 for LayerNorm {
    fn name(&self) -> &'static str {
        "layer-norm"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let ((x, dt), (w, _), (b, _)) = (values(s1, l1)?, values(s2, l2)?, values(s3, l3)?);
        let n = w.len();
        if n == 0 || b.len() != n || l1.shape().dims().last() != Some(&n) {
            candle_core::bail!("layer norm: weight and bias must match the last axis");
        }
        let (mut y, _) = self.normalize(&x, n);
        for row in y.chunks_mut(n) {
            for ((v, g), c) in row.iter_mut().zip(&w).zip(&b) {
                *v = *v * g + c;
            }
        }
        Ok((storage(y, dt), l1.shape().clone()))
    }

    fn bwd(
        &self,
        x_t: &Tensor,
        w_t: &Tensor,
        b_t: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (x, w, g) = (f64s(x_t)?, f64s(w_t)?, f64s(grad)?);
        let n = w.len();
        let (xh, inv) = self.normalize(&x, n);
        let (mut dx, mut dw, mut db) = (vec![0.0; x.len()], vec![0.0; n], vec![0.0; n]);
        // One row of g ⊙ w, reused (a fresh one per row was a heap allocation per row).
        let mut gh = vec![0.0; n];
        for r in 0..x.len() / n {
            let (gr, xr) = (&g[r * n..(r + 1) * n], &xh[r * n..(r + 1) * n]);
            for k in 0..n {
                gh[k] = gr[k] * w[k];
                dw[k] += gr[k] * xr[k];
                db[k] += gr[k];
            }
            let mean_g = gh.iter().sum::<f64>() / n as f64;
            let mean_gx = gh.iter().zip(xr).map(|(a, b)| a * b).sum::<f64>() / n as f64;
            for k in 0..n {
                dx[r * n + k] = (gh[k] - mean_g - xr[k] * mean_gx) * inv[r];
            }
        }
        Ok((
            Some(like(dx, x_t)?),
            Some(like(dw, w_t)?),
            Some(like(db, b_t)?),
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};
    use hdvpd_runtime::rng::SplitMix64;

    fn random(rows: usize, cols: usize, seed: u64) -> Var {
        let mut r = SplitMix64::new(seed);
        let v: Vec<f64> = (0..rows * cols).map(|_| 4.0 * r.next_f64() - 2.0).collect();
        Var::from_tensor(&Tensor::from_vec(v, (rows, cols), &Device::Cpu).unwrap()).unwrap()
    }

    fn max_diff(a: &Tensor, b: &Tensor) -> f64 {
        (a - b)
            .unwrap()
            .abs()
            .unwrap()
            .flatten_all()
            .unwrap()
            .max(0)
            .unwrap()
            .to_scalar::<f64>()
            .unwrap()
    }

    /// Both fused ops against the candle graphs of `nn` (f64): values and gradients.
    #[test]
    fn fused_ops_match_the_graphs() {
        let x = random(7, 12, 1);
        let w = random(1, 12, 2);
        let b = random(1, 12, 3);
        let (w1, b1) = (
            w.as_tensor().flatten_all().unwrap(),
            b.as_tensor().flatten_all().unwrap(),
        );
        let r = random(7, 12, 4);
        let graph = |fused: bool| {
            let _g = fused.then(Enable::new);
            assert_eq!(enabled(), fused);
            let ln = if fused {
                x.as_tensor()
                    .apply_op3(&w1, &b1, LayerNorm { eps: 1e-5 })
                    .unwrap()
            } else {
                let mean = x.as_tensor().mean_keepdim(1).unwrap();
                let xc = x.as_tensor().broadcast_sub(&mean).unwrap();
                let var = xc.sqr().unwrap().mean_keepdim(1).unwrap();
                xc.broadcast_div(&(var + 1e-5).unwrap().sqrt().unwrap())
                    .unwrap()
                    .broadcast_mul(&w1)
                    .unwrap()
                    .broadcast_add(&b1)
                    .unwrap()
            };
            let y = crate::nn::gelu(&ln).unwrap();
            let loss = (&y * r.as_tensor()).unwrap().sum_all().unwrap();
            let g = loss.backward().unwrap();
            let grads: Vec<Tensor> = [x.as_tensor(), w.as_tensor(), b.as_tensor()]
                .iter()
                .map(|t| g.get(t).unwrap().clone())
                .collect();
            (y, grads)
        };
        let (y0, g0) = graph(false);
        let (y1, g1) = graph(true);
        assert!(!enabled());
        assert!(max_diff(&y0, &y1) < 1e-12, "values");
        for (a, b) in g0.iter().zip(&g1) {
            assert!(max_diff(a, b) < 1e-10, "gradients: {}", max_diff(a, b));
        }
    }
}
