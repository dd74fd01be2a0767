//! The Neighbor-Attender's edge stage with a hand-written backward (run inside the
//! fused [`super::neighbor_attender::NeighborAttender`] op): for each anchor i and its s neighbours j, the edge vector
//! `e_ij = x_i ⊕ x_j ⊕ (x_i − x_j) ⊕ ‖x_i − x_j‖ ⊕ h_j`, the edge MLP
//! `ℓ_ij = W1·GELU(W0 e_ij + b0) + b1`, the softmax over j and the aggregate
//! `a_i = Σ_j softmax(ℓ)_ij e_ij` (the candle graph materialized `[r, s, ·]` tensors
//! for every one of these steps and kept them all for its backward).
//!
//! Inputs: positions `x [P,3]`, features `h [P,Din]`, and the edge MLP's four tensors
//! packed into one vector (`W0 [width, 10+Din] | b0 | W1 [1, width] | b1`), so that their
//! gradients flow back through candle's `cat`. The edges of all anchors are one matrix
//! `E [r·s, 10+Din]`, so the MLP's first layer and its two backward products are faer
//! matmuls; arithmetic in the tensors' dtype (f32 to train, f64 for the checks). The
//! forward keeps `E`, the pre-activations and the softmax weights for the backward.
//!
//! Backward per anchor, with upstream `G = ∂L/∂a_i`:
//!   `∂L/∂w_j = G·e_j`, `∂L/∂e_j ⊇ w_j G`, `∂L/∂ℓ_j = w_j (∂L/∂w_j − Σ_k w_k ∂L/∂w_k)`,
//!   then through the MLP (GELU' of the tanh form) to `W0, b0, W1, b1` and `e_j`, and
//!   from `e_j` to `x_i, x_j, h_j` (the norm's derivative `(x_i − x_j)/√(‖·‖² + ε²)`).
//! Scatters run edge after edge on one thread (deterministic bits).

use candle_core::Result;

use super::dense::{column_sums, gelu, gelu_backward, linear, linear_backward, mm, mm_tn, Float};
use super::pool::{stale, zeroed, Buf};

const EPS: f64 = 1e-6;
const GEOMETRY: usize = 10;

/// The edge stage over one NA plan: `(x, h, packed edge MLP) → [r, 10 + Din]`.
pub struct NaEdges {
    pub anchors: Vec<u32>,
    /// `r·s` neighbour indices, anchor after anchor.
    pub neighbors: Vec<u32>,
    pub s: usize,
    /// Hidden width of the edge MLP.
    pub width: usize,
}

/// What the backward reads of one forward.
pub(crate) struct Saved<T: Float> {
    din: usize,
    /// Edge vectors `[r·s, 10+Din]`.
    e: Buf<T>,
    /// Hidden pre-activations and activations `[r·s, width]`.
    pre: Buf<T>,
    act: Buf<T>,
    /// Softmax weights `[r·s]`.
    w: Buf<T>,
}

impl NaEdges {
    pub fn new(anchors: Vec<u32>, neighbors: Vec<u32>, s: usize, width: usize) -> Self {
        NaEdges {
            anchors,
            neighbors,
            s,
            width,
        }
    }

    pub(crate) fn packed_len(&self, din: usize) -> usize {
        let e = GEOMETRY + din;
        self.width * e + self.width + self.width + 1
    }

    pub(crate) fn check(&self, p: usize, din: usize, packed: usize) -> Result<()> {
        let r = self.anchors.len();
        if self.neighbors.len() != r * self.s
            || self.s == 0
            || self
                .anchors
                .iter()
                .chain(&self.neighbors)
                .any(|&i| i as usize >= p)
            || packed != self.packed_len(din)
        {
            candle_core::bail!("NA edges: plan or packed MLP does not fit the tensors");
        }
        Ok(())
    }

    pub(crate) fn forward<T: Float>(
        &self,
        x: &[T],
        h: &[T],
        wp: &[T],
        din: usize,
    ) -> (Buf<T>, Saved<T>) {
        let (ew, s, wd, r) = (GEOMETRY + din, self.s, self.width, self.anchors.len());
        let edges = r * s;
        let (w0, rest) = wp.split_at(wd * ew);
        let (b0, rest) = rest.split_at(wd);
        let (w1, b1) = (&rest[..wd], rest[wd]);
        let z = T::default();
        let mut e = stale::<T>(edges * ew);
        let eps = T::of(EPS);
        for (a, &i) in self.anchors.iter().enumerate() {
            let i = i as usize;
            let xi = [x[3 * i], x[3 * i + 1], x[3 * i + 2]];
            for (ej, &nj) in e[a * s * ew..(a + 1) * s * ew]
                .chunks_exact_mut(ew)
                .zip(&self.neighbors[a * s..(a + 1) * s])
            {
                let nj = nj as usize;
                let xj = [x[3 * nj], x[3 * nj + 1], x[3 * nj + 2]];
                let d = [xi[0] - xj[0], xi[1] - xj[1], xi[2] - xj[2]];
                ej[..3].copy_from_slice(&xi);
                ej[3..6].copy_from_slice(&xj);
                ej[6..9].copy_from_slice(&d);
                ej[9] = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2] + eps * eps).sqrt() - eps;
                ej[GEOMETRY..].copy_from_slice(&h[nj * din..(nj + 1) * din]);
            }
        }
        let mut pre = stale::<T>(edges * wd);
        linear(&mut pre, &e, w0, b0, edges, ew);
        let mut act = stale::<T>(edges * wd);
        gelu(&pre, &mut act);
        let mut w = stale::<T>(edges);
        linear(&mut w, &act, w1, &[b1], edges, wd);
        let mut out = zeroed::<T>(r * ew);
        for ((wa, ea), oa) in w
            .chunks_exact_mut(s)
            .zip(e.chunks_exact(s * ew))
            .zip(out.chunks_exact_mut(ew))
        {
            let max = wa
                .iter()
                .copied()
                .fold(wa[0], |m, v| if v > m { v } else { m });
            let mut sum = z;
            for v in wa.iter_mut() {
                *v = (*v - max).exp();
                sum += *v;
            }
            for (v, ej) in wa.iter_mut().zip(ea.chunks_exact(ew)) {
                *v /= sum;
                for (o, &ev) in oa.iter_mut().zip(ej) {
                    *o += *v * ev;
                }
            }
        }
        (
            out,
            Saved {
                din,
                e,
                pre,
                act,
                w,
            },
        )
    }

    /// Gradients of `x`, `h` and the packed MLP for upstream `g [r, 10+Din]`.
    pub(crate) fn backward<T: Float>(
        &self,
        wp: &[T],
        g: &[T],
        p: usize,
        sv: &Saved<T>,
    ) -> (Buf<T>, Buf<T>, Buf<T>) {
        let din = sv.din;
        let (ew, s, wd, r) = (GEOMETRY + din, self.s, self.width, self.anchors.len());
        let edges = r * s;
        let (w0, rest) = wp.split_at(wd * ew);
        let w1 = &rest[wd..2 * wd];
        let z = T::default();
        let mut gw = zeroed::<T>(wp.len());
        // ∂L/∂ℓ per edge, and ∂L/∂e_j ⊇ w_j G.
        let mut dlogit = stale::<T>(edges);
        let mut de = stale::<T>(edges * ew);
        for a in 0..r {
            let ga = &g[a * ew..(a + 1) * ew];
            let ea = &sv.e[a * s * ew..(a + 1) * s * ew];
            let wa = &sv.w[a * s..(a + 1) * s];
            let dl = &mut dlogit[a * s..(a + 1) * s];
            let mut mean = z;
            for (d, ej) in dl.iter_mut().zip(ea.chunks_exact(ew)) {
                let mut v = z;
                for (&x, &y) in ga.iter().zip(ej) {
                    v += x * y;
                }
                *d = v;
            }
            for (&wj, &d) in wa.iter().zip(dl.iter()) {
                mean += wj * d;
            }
            for ((d, &wj), dej) in dl
                .iter_mut()
                .zip(wa)
                .zip(de[a * s * ew..(a + 1) * s * ew].chunks_exact_mut(ew))
            {
                *d = wj * (*d - mean);
                for (o, &gv) in dej.iter_mut().zip(ga) {
                    *o = wj * gv;
                }
            }
        }
        // Through the MLP: ℓ = W1·GELU(pre) + b1, pre = E·W0ᵀ + b0.
        let mut dpre = stale::<T>(edges * wd);
        {
            let (gw0, rest) = gw.split_at_mut(wd * ew);
            let (gb0, rest) = rest.split_at_mut(wd);
            let (gw1, gb1) = rest.split_at_mut(wd);
            // ℓ = act·W1ᵀ + b1: dW1 = dℓᵀ act, db1 = Σ dℓ, dact = dℓ W1.
            linear_backward(
                &dlogit,
                &sv.act,
                w1,
                edges,
                wd,
                gw1,
                gb1,
                Some((&mut dpre, false)),
            );
            gelu_backward(&sv.pre, &mut dpre);
            column_sums(gb0, &dpre, edges);
            mm_tn(gw0, &dpre, &sv.e, edges, wd, ew, true);
        }
        mm(&mut de, &dpre, w0, edges, wd, ew, true);
        // From the edge vectors to positions and features.
        let (mut gx, mut gh) = (zeroed::<T>(p * 3), zeroed::<T>(p * din));
        for (a, &i) in self.anchors.iter().enumerate() {
            let i = i as usize;
            for ((dej, ej), &nj) in de[a * s * ew..(a + 1) * s * ew]
                .chunks_exact(ew)
                .zip(sv.e[a * s * ew..(a + 1) * s * ew].chunks_exact(ew))
                .zip(&self.neighbors[a * s..(a + 1) * s])
            {
                let nj = nj as usize;
                let diff = &ej[6..9];
                let norm = ej[9] + T::of(EPS);
                for k in 0..3 {
                    let through_norm = dej[9] * diff[k] / norm;
                    gx[3 * i + k] += dej[k] + dej[6 + k] + through_norm;
                    gx[3 * nj + k] += dej[3 + k] - dej[6 + k] - through_norm;
                }
                for (o, &v) in gh[nj * din..(nj + 1) * din]
                    .iter_mut()
                    .zip(&dej[GEOMETRY..])
                {
                    *o += v;
                }
            }
        }
        (gx, gh, gw)
    }
}
