//! The Neighbor-Attender's edge stage as one fused candle op with a hand-written
//! backward: for each anchor i and its s neighbours j, the edge vector
//! `e_ij = x_i ⊕ x_j ⊕ (x_i − x_j) ⊕ ‖x_i − x_j‖ ⊕ h_j`, the edge MLP
//! `ℓ_ij = W1·GELU(W0 e_ij + b0) + b1`, the softmax over j and the aggregate
//! `a_i = Σ_j softmax(ℓ)_ij e_ij` (the candle graph materialized `[r, s, ·]` tensors
//! for every one of these steps and kept them all for its backward).
//!
//! Inputs: positions `x [P,3]`, features `h [P,Din]`, and the edge MLP's four tensors
//! packed into one vector (`W0 [width, 10+Din] | b0 | W1 [1, width] | b1`), so that their
//! gradients flow back through candle's `cat`. Arithmetic in f64 whatever the tensors'
//! dtype (the op is memory-bound; f64 keeps it within rounding of the reference).
//!
//! Backward per anchor, with upstream `G = ∂L/∂a_i`:
//!   `∂L/∂w_j = G·e_j`, `∂L/∂e_j ⊇ w_j G`, `∂L/∂ℓ_j = w_j (∂L/∂w_j − Σ_k w_k ∂L/∂w_k)`,
//!   then through the MLP (GELU' of the tanh form) to `W0, b0, W1, b1` and `e_j`, and
//!   from `e_j` to `x_i, x_j, h_j` (the norm's derivative `(x_i − x_j)/√(‖·‖² + ε²)`).
//! Scatters run anchor after anchor on one thread (deterministic bits).

use candle_core::{CpuStorage, CustomOp3, Layout, Result, Shape, Tensor};

use super::elementwise::gelu;
use super::storage::{f64s, like, storage, values};

const EPS: f64 = 1e-6;
const GEOMETRY: usize = 10;

/// The op over one NA plan: `(x, h, packed edge MLP) → [r, 10 + Din]`.
pub struct NaEdges {
    pub anchors: Vec<u32>,
    /// `r·s` neighbour indices, anchor after anchor.
    pub neighbors: Vec<u32>,
    pub s: usize,
    /// Hidden width of the edge MLP.
    pub width: usize,
}

/// Views of the packed edge MLP.
struct Mlp<'a> {
    w0: &'a [f64],
    b0: &'a [f64],
    w1: &'a [f64],
    b1: f64,
}

impl NaEdges {
    fn packed_len(&self, din: usize) -> usize {
        let e = GEOMETRY + din;
        self.width * e + self.width + self.width + 1
    }

    fn mlp<'a>(&self, w: &'a [f64], din: usize) -> Mlp<'a> {
        let (e, wd) = (GEOMETRY + din, self.width);
        let (w0, rest) = w.split_at(wd * e);
        let (b0, rest) = rest.split_at(wd);
        let (w1, rest) = rest.split_at(wd);
        Mlp {
            w0,
            b0,
            w1,
            b1: rest[0],
        }
    }

    /// Edge vectors, hidden pre-activations and softmax weights of anchor slot `a`.
    #[allow(clippy::too_many_arguments)]
    fn anchor(
        &self,
        a: usize,
        x: &[f64],
        h: &[f64],
        din: usize,
        m: &Mlp<'_>,
        e: &mut [f64],
        pre: &mut [f64],
        w: &mut [f64],
    ) {
        let (ew, s, wd) = (GEOMETRY + din, self.s, self.width);
        let i = self.anchors[a] as usize;
        let xi = [x[3 * i], x[3 * i + 1], x[3 * i + 2]];
        for j in 0..s {
            let nj = self.neighbors[a * s + j] as usize;
            let ej = &mut e[j * ew..(j + 1) * ew];
            let xj = [x[3 * nj], x[3 * nj + 1], x[3 * nj + 2]];
            let d = [xi[0] - xj[0], xi[1] - xj[1], xi[2] - xj[2]];
            ej[..3].copy_from_slice(&xi);
            ej[3..6].copy_from_slice(&xj);
            ej[6..9].copy_from_slice(&d);
            ej[9] = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2] + EPS * EPS).sqrt() - EPS;
            ej[GEOMETRY..].copy_from_slice(&h[nj * din..(nj + 1) * din]);
            let mut logit = m.b1;
            for u in 0..wd {
                let row = &m.w0[u * ew..(u + 1) * ew];
                let z = m.b0[u] + row.iter().zip(ej.iter()).map(|(a, b)| a * b).sum::<f64>();
                pre[j * wd + u] = z;
                logit += m.w1[u] * gelu(z).0;
            }
            w[j] = logit;
        }
        let max = w[..s].iter().copied().fold(f64::NEG_INFINITY, f64::max);
        let mut sum = 0.0;
        for v in w[..s].iter_mut() {
            *v = (*v - max).exp();
            sum += *v;
        }
        for v in w[..s].iter_mut() {
            *v /= sum;
        }
    }

    fn check(&self, p: usize, din: usize, packed: usize) -> Result<()> {
        let r = self.anchors.len();
        if self.neighbors.len() != r * self.s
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
}

impl CustomOp3 for NaEdges {
    fn name(&self) -> &'static str {
        "na-edges"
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
        let ((x, dtype), (h, _), (wp, _)) = (values(s1, l1)?, values(s2, l2)?, values(s3, l3)?);
        let (p, din) = l2.shape().dims2()?;
        if l1.shape().dims2()? != (p, 3) {
            candle_core::bail!("NA edges: x must be [P,3] beside h [P,Din]");
        }
        self.check(p, din, wp.len())?;
        let m = self.mlp(&wp, din);
        let (ew, s, r) = (GEOMETRY + din, self.s, self.anchors.len());
        let mut out = vec![0.0f64; r * ew];
        let (mut e, mut pre, mut w) = (vec![0.0; s * ew], vec![0.0; s * self.width], vec![0.0; s]);
        for a in 0..r {
            self.anchor(a, &x, &h, din, &m, &mut e, &mut pre, &mut w);
            let o = &mut out[a * ew..(a + 1) * ew];
            for j in 0..s {
                for (ov, ev) in o.iter_mut().zip(&e[j * ew..(j + 1) * ew]) {
                    *ov += w[j] * ev;
                }
            }
        }
        Ok((storage(out, dtype), Shape::from((r, ew))))
    }

    fn bwd(
        &self,
        x_t: &Tensor,
        h_t: &Tensor,
        wp_t: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (x, h, wp, g) = (f64s(x_t)?, f64s(h_t)?, f64s(wp_t)?, f64s(grad)?);
        let (p, din) = h_t.dims2()?;
        self.check(p, din, wp.len())?;
        let m = self.mlp(&wp, din);
        let (ew, s, wd, r) = (GEOMETRY + din, self.s, self.width, self.anchors.len());
        let (mut gx, mut gh, mut gw) = (vec![0.0; p * 3], vec![0.0; p * din], vec![0.0; wp.len()]);
        let (mut e, mut pre, mut w) = (vec![0.0; s * ew], vec![0.0; s * wd], vec![0.0; s]);
        let mut dw = vec![0.0; s];
        let mut de = vec![0.0; ew];
        let b0_at = wd * ew;
        let w1_at = b0_at + wd;
        let b1_at = w1_at + wd;
        for a in 0..r {
            self.anchor(a, &x, &h, din, &m, &mut e, &mut pre, &mut w);
            let ga = &g[a * ew..(a + 1) * ew];
            for j in 0..s {
                dw[j] = ga
                    .iter()
                    .zip(&e[j * ew..(j + 1) * ew])
                    .map(|(a, b)| a * b)
                    .sum();
            }
            let mean: f64 = (0..s).map(|j| w[j] * dw[j]).sum();
            let i = self.anchors[a] as usize;
            for j in 0..s {
                let dlogit = w[j] * (dw[j] - mean);
                let ej = &e[j * ew..(j + 1) * ew];
                for (d, &gv) in de.iter_mut().zip(ga) {
                    *d = w[j] * gv;
                }
                gw[b1_at] += dlogit;
                for u in 0..wd {
                    let (act, slope) = gelu(pre[j * wd + u]);
                    gw[w1_at + u] += dlogit * act;
                    let dpre = dlogit * m.w1[u] * slope;
                    gw[b0_at + u] += dpre;
                    let row = &m.w0[u * ew..(u + 1) * ew];
                    let grow = &mut gw[u * ew..(u + 1) * ew];
                    for k in 0..ew {
                        grow[k] += dpre * ej[k];
                        de[k] += dpre * row[k];
                    }
                }
                let nj = self.neighbors[a * s + j] as usize;
                let diff = &ej[6..9];
                let norm = (diff.iter().map(|v| v * v).sum::<f64>() + EPS * EPS).sqrt();
                for k in 0..3 {
                    let through_norm = de[9] * diff[k] / norm;
                    gx[3 * i + k] += de[k] + de[6 + k] + through_norm;
                    gx[3 * nj + k] += de[3 + k] - de[6 + k] - through_norm;
                }
                for (o, &v) in gh[nj * din..(nj + 1) * din].iter_mut().zip(&de[GEOMETRY..]) {
                    *o += v;
                }
            }
        }
        Ok((
            Some(like(gx, x_t)?),
            Some(like(gh, h_t)?),
            Some(like(gw, wp_t)?),
        ))
    }
}
