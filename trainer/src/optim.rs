//! AdamW (PyTorch semantics: decoupled weight decay), global gradient-norm clipping
//! and the piecewise learning-rate schedule of docs/model.md §7. Written here rather than
//! taken from candle-nn so that its state can be checkpointed and resumed exactly.

use std::collections::HashMap;

use candle_core::{Result, Tensor};

use crate::params::Params;

#[derive(Clone, Debug)]
pub struct AdamW {
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    pub weight_decay: f64,
    /// Steps taken (bias correction uses t after increment).
    pub t: u64,
    pub m: HashMap<String, Tensor>,
    pub v: HashMap<String, Tensor>,
}

impl AdamW {
    pub fn new(p: &Params, weight_decay: f64) -> Result<Self> {
        let mut m = HashMap::new();
        let mut v = HashMap::new();
        for n in p.names() {
            let z = p.get(n)?.zeros_like()?;
            m.insert(n.clone(), z.clone());
            v.insert(n.clone(), z);
        }
        Ok(AdamW {
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            weight_decay,
            t: 0,
            m,
            v,
        })
    }

    /// One update with gradients by parameter name (missing = zero gradient).
    pub fn step(&mut self, p: &Params, grads: &HashMap<String, Tensor>, lr: f64) -> Result<()> {
        self.step_where(p, grads, lr, |_| true)
    }

    /// [`AdamW::step`] on the parameters `trains` accepts; the others (weights,
    /// moments) stay as they are, weight decay included.
    pub fn step_where(
        &mut self,
        p: &Params,
        grads: &HashMap<String, Tensor>,
        lr: f64,
        trains: impl Fn(&str) -> bool,
    ) -> Result<()> {
        self.t += 1;
        let bc1 = 1.0 - self.beta1.powi(self.t as i32);
        let bc2 = 1.0 - self.beta2.powi(self.t as i32);
        for n in p.names().iter().filter(|n| trains(n)) {
            let var = p
                .var(n)
                .map_err(|e| candle_core::Error::Msg(e.to_string()))?;
            let w = var.as_tensor();
            // Detached: gradients are built by ops on the forward graph, and a moment
            // computed from them would keep every step's activations alive (this leaked
            // ~130 MB per step until the OOM killer stopped a run).
            let g = match grads.get(n) {
                Some(g) => g.detach(),
                None => w.zeros_like()?,
            };
            let m = ((&self.m[n] * self.beta1)? + (&g * (1.0 - self.beta1))?)?.detach();
            let v = ((&self.v[n] * self.beta2)? + (g.sqr()? * (1.0 - self.beta2))?)?.detach();
            let update = ((&m / bc1)? / ((&v / bc2)?.sqrt()? + self.eps)?)?;
            let decayed = (w * (1.0 - lr * self.weight_decay))?;
            var.set(&(decayed - (update * lr)?)?)?;
            self.m.insert(n.clone(), m);
            self.v.insert(n.clone(), v);
        }
        Ok(())
    }
}

/// √(Σ‖g‖²) over all gradients, summed in name order (HashMap order varies between
/// maps, and a resumed run must reproduce the norm bit for bit).
pub fn global_norm(grads: &HashMap<String, Tensor>) -> Result<f64> {
    let mut names: Vec<&String> = grads.keys().collect();
    names.sort();
    let mut s = 0.0;
    for n in names {
        s += grads[n]
            .sqr()?
            .sum_all()?
            .to_dtype(candle_core::DType::F64)?
            .to_scalar::<f64>()?;
    }
    Ok(s.sqrt())
}

/// Scales gradients so that their global norm is at most `max_norm`; returns the
/// norm before clipping.
pub fn clip_global_norm(grads: &mut HashMap<String, Tensor>, max_norm: f64) -> Result<f64> {
    let norm = global_norm(grads)?;
    if norm > max_norm && norm > 0.0 {
        let scale = max_norm / norm;
        for g in grads.values_mut() {
            *g = (&*g * scale)?;
        }
    }
    Ok(norm)
}

/// docs/model.md §7: lr[0] until breakpoint 0, lr[1] until breakpoint 1, then lr[2]; the
/// breakpoints (paper: 1000 and 100K of 1M steps) scale with `total / reference`
/// for runs shorter than the reference.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Schedule {
    pub rates: [f64; 3],
    pub breakpoints: [u64; 2],
    pub reference_steps: u64,
}

impl Default for Schedule {
    fn default() -> Self {
        Schedule {
            rates: [3e-4, 1e-4, 3e-5],
            breakpoints: [1000, 100_000],
            reference_steps: 1_000_000,
        }
    }
}

impl Schedule {
    pub fn lr(&self, step: u64, total: u64) -> f64 {
        let scale = (total as f64 / self.reference_steps as f64).min(1.0);
        let b = self.breakpoints.map(|x| (x as f64 * scale).round() as u64);
        if step < b[0] {
            self.rates[0]
        } else if step < b[1] {
            self.rates[1]
        } else {
            self.rates[2]
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn schedule_scales_breakpoints_for_short_runs() {
        let s = Schedule::default();
        assert_eq!(s.lr(999, 1_000_000), 3e-4);
        assert_eq!(s.lr(1000, 1_000_000), 1e-4);
        assert_eq!(s.lr(100_000, 1_000_000), 3e-5);
        // 10K steps: breakpoints at 10 and 1000.
        assert_eq!(s.lr(9, 10_000), 3e-4);
        assert_eq!(s.lr(10, 10_000), 1e-4);
        assert_eq!(s.lr(999, 10_000), 1e-4);
        assert_eq!(s.lr(1000, 10_000), 3e-5);
        // longer than the reference: absolute breakpoints.
        assert_eq!(s.lr(1500, 2_000_000), 1e-4);
    }
}
