//! The renderer's NeRF MLP, `Linear → ReLU → … → Linear` (docs/model.md §5.4), as one
//! fused candle op with a hand-written backward. candle spelled each layer as a
//! matmul, a broadcast add and a ReLU, three tensors per layer per snippet (the
//! render samples of a step: ~10⁵ rows × 64); here the forward keeps one activation
//! buffer per hidden layer (recycled, `native::pool`) and the backward reads the ReLU
//! mask from it (z > 0 ⇔ relu(z) > 0).
//!
//! Inputs: rows `x [R, In]` and every layer's `W [out, in] | b [out]` packed in layer
//! order. Arithmetic in the tensors' dtype.

use candle_core::{CpuStorage, CustomOp2, Layout, Result, Shape, Tensor};

use super::dense::{
    linear, linear_backward, packed_rows_bwd, packed_rows_fwd, Float, PackedRowsOp, Tape,
};
use super::pool::{stale, Buf};

/// The op for an MLP with layer widths `widths` (input first, output last; ≥ 2).
pub struct ReluMlp {
    widths: Vec<usize>,
    tape: Tape,
}

pub struct Saved<T: Float> {
    rows: usize,
    /// Post-ReLU activations of each hidden layer.
    act: Vec<Buf<T>>,
}

impl ReluMlp {
    pub fn new(widths: Vec<usize>) -> Self {
        assert!(widths.len() >= 2, "an MLP has an input and an output width");
        ReluMlp {
            widths,
            tape: Tape::default(),
        }
    }

    /// Per layer: (weights start, bias start, bias end) in the packed tensor.
    fn layout(&self) -> Vec<(usize, usize, usize)> {
        let mut at = 0;
        self.widths
            .windows(2)
            .map(|w| {
                let (wa, ba) = (at, at + w[0] * w[1]);
                at = ba + w[1];
                (wa, ba, at)
            })
            .collect()
    }
}

impl PackedRowsOp for ReluMlp {
    type Saved<T: Float> = Saved<T>;
    const WHAT: &'static str = "ReLU MLP";

    fn in_width(&self) -> usize {
        self.widths[0]
    }

    fn out_width(&self) -> usize {
        *self.widths.last().expect("widths")
    }

    fn tape(&self) -> &Tape {
        &self.tape
    }

    fn saved_rows<T: Float>(saved: &Saved<T>) -> usize {
        saved.rows
    }

    fn packed_len(&self) -> usize {
        self.layout().last().map_or(0, |l| l.2)
    }

    fn forward<T: Float>(&self, x: &[T], wp: &[T]) -> (Vec<T>, Saved<T>) {
        let rows = x.len() / self.widths[0];
        let layers = self.layout();
        let mut act: Vec<Buf<T>> = Vec::with_capacity(layers.len() - 1);
        let last = layers.len() - 1;
        let mut y = vec![T::default(); rows * self.widths[last + 1]];
        for (l, &(wa, ba, be)) in layers.iter().enumerate() {
            let inp = if l == 0 { x } else { &act[l - 1][..] };
            if l == last {
                linear(&mut y, inp, &wp[wa..ba], &wp[ba..be], rows, self.widths[l]);
            } else {
                let mut h = stale::<T>(rows * self.widths[l + 1]);
                linear(&mut h, inp, &wp[wa..ba], &wp[ba..be], rows, self.widths[l]);
                for v in h.iter_mut() {
                    *v = if *v > T::default() { *v } else { T::default() };
                }
                act.push(h);
            }
        }
        (y, Saved { rows, act })
    }

    fn backward<T: Float>(&self, x: &[T], wp: &[T], g: &[T], sv: &Saved<T>) -> (Vec<T>, Vec<T>) {
        let rows = sv.rows;
        let layers = self.layout();
        let z = T::default();
        let mut gw = vec![z; self.packed_len()];
        let mut dx = vec![z; rows * self.widths[0]];
        // Upstream gradient of the current layer's output, then of its input.
        let mut up: Option<Buf<T>> = None;
        for l in (0..layers.len()).rev() {
            let (wa, ba, be) = layers[l];
            let dy: &[T] = up.as_deref().unwrap_or(g);
            let inp: &[T] = if l == 0 { x } else { &sv.act[l - 1] };
            let (gwl, gbl) = gw[wa..be].split_at_mut(ba - wa);
            if l == 0 {
                linear_backward(
                    dy,
                    inp,
                    &wp[wa..ba],
                    rows,
                    self.widths[0],
                    gwl,
                    gbl,
                    Some((&mut dx, false)),
                );
            } else {
                let mut din = stale::<T>(rows * self.widths[l]);
                linear_backward(
                    dy,
                    inp,
                    &wp[wa..ba],
                    rows,
                    self.widths[l],
                    gwl,
                    gbl,
                    Some((&mut din, false)),
                );
                // ReLU': 1 where the activation is positive.
                for (d, &a) in din.iter_mut().zip(&sv.act[l - 1][..]) {
                    *d = if a > z { *d } else { z };
                }
                up = Some(din);
            }
        }
        (dx, gw)
    }
}

impl CustomOp2 for ReluMlp {
    fn name(&self) -> &'static str {
        "relu-mlp"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        packed_rows_fwd(self, s1, l1, s2, l2)
    }

    fn bwd(
        &self,
        x: &Tensor,
        wp: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        packed_rows_bwd(self, x, wp, grad)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device, Var};
    use hdvpd_runtime::rng::SplitMix64;

    /// In f64 the fused op and candle's three layers agree to rounding, in the output
    /// and in the gradients of the input and of every weight (rows with negative
    /// pre-activations included: the ReLU mask).
    #[test]
    fn relu_mlp_matches_the_candle_layers_in_f64() {
        let dev = &Device::Cpu;
        let widths = [7usize, 5, 6, 4];
        let mut r = SplitMix64::new(11);
        let mut rand = |n: usize| -> Vec<f64> { (0..n).map(|_| r.next_f64() - 0.5).collect() };
        let rows = 33;
        let x = Var::from_vec(rand(rows * widths[0]), (rows, widths[0]), dev).unwrap();
        let layers: Vec<(Var, Var)> = widths
            .windows(2)
            .map(|w| {
                (
                    Var::from_vec(rand(w[0] * w[1]), (w[1], w[0]), dev).unwrap(),
                    Var::from_vec(rand(w[1]), w[1], dev).unwrap(),
                )
            })
            .collect();
        let up = Tensor::from_vec(rand(rows * 4), (rows, 4), dev).unwrap();
        // candle's graph
        let mut h = x.as_tensor().clone();
        for (l, (w, b)) in layers.iter().enumerate() {
            h = h.matmul(&w.t().unwrap()).unwrap().broadcast_add(b).unwrap();
            if l + 1 < layers.len() {
                h = h.relu().unwrap();
            }
        }
        let g_ref = (&h * &up).unwrap().sum_all().unwrap().backward().unwrap();
        // the fused op
        let parts: Vec<Tensor> = layers
            .iter()
            .flat_map(|(w, b)| [w.flatten_all().unwrap(), b.flatten_all().unwrap()])
            .collect();
        let packed = Var::from_tensor(&Tensor::cat(&parts, 0).unwrap()).unwrap();
        let y = x
            .as_tensor()
            .apply_op2(packed.as_tensor(), ReluMlp::new(widths.to_vec()))
            .unwrap();
        let g = (&y * &up).unwrap().sum_all().unwrap().backward().unwrap();
        let flat = |t: &Tensor| t.flatten_all().unwrap().to_vec1::<f64>().unwrap();
        let close = |a: Vec<f64>, b: Vec<f64>, what: &str| {
            assert_eq!(a.len(), b.len(), "{what}");
            for (u, v) in a.iter().zip(&b) {
                assert!(
                    (u - v).abs() <= 1e-12 * (1.0 + v.abs()),
                    "{what}: {u} vs {v}"
                );
            }
        };
        assert_eq!(y.dtype(), DType::F64);
        close(flat(&y), flat(&h), "output");
        close(
            flat(g.get(x.as_tensor()).unwrap()),
            flat(g_ref.get(x.as_tensor()).unwrap()),
            "input gradient",
        );
        let packed_grad = flat(g.get(packed.as_tensor()).unwrap());
        let reference: Vec<f64> = layers
            .iter()
            .flat_map(|(w, b)| {
                let mut v = flat(g_ref.get(w.as_tensor()).unwrap());
                v.extend(flat(g_ref.get(b.as_tensor()).unwrap()));
                v
            })
            .collect();
        close(packed_grad, reference, "weight gradients");
    }
}
