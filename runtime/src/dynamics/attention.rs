//! Pre-LN attention blocks: the Performer block (ReLU kernel, linear in the number of
//! tokens) and the quadratic softmax block for the 78 kinematic particles.

use std::ops::Range;

use faer::linalg::matmul::matmul;
use faer::{Accum, MatMut, MatRef, Par};

use crate::kernels::linear::gemm;
use crate::kernels::{Activation, LayerNorm, Linear, TILE};
use crate::parallel::{SharedMut, ThreadPool};
use crate::scratch::{PerThread, Scratch};
use crate::weights::Weights;

/// Performer's stabiliser in φ(z) = ReLU(z) + 1e-3.
pub const PHI_EPS: f32 = 1e-3;

pub struct AttentionBlock {
    pub width: usize,
    pub key_dim: usize,
    pub value_dim: usize,
    pub ffn_dim: usize,
    ln_attn: LayerNorm,
    /// q, k, v projections fused into one `[D, 2K+V]` matmul.
    qkv: Linear,
    o: Linear,
    ln_ffn: LayerNorm,
    ffn0: Linear,
    ffn1: Linear,
}

/// Buffers for one Performer block call, sized for `capacity` tokens.
pub struct PerformerBuffers {
    /// φ(q) per token, `[capacity, K]`.
    phi_q: Vec<f32>,
    /// Per-tile partial Σφ(k)vᵀ (K×V) and Σφ(k) (K), reduced in tile order.
    partials: Vec<f32>,
    kv: Vec<f32>,
}

impl PerformerBuffers {
    pub fn new(capacity: usize, key_dim: usize, value_dim: usize) -> Self {
        let tiles = capacity.div_ceil(TILE).max(1);
        PerformerBuffers {
            phi_q: vec![0.0; capacity * key_dim],
            partials: vec![0.0; tiles * (key_dim * value_dim + key_dim)],
            kv: vec![0.0; key_dim * value_dim + key_dim],
        }
    }
}

impl AttentionBlock {
    pub fn load(w: &Weights, prefix: &str) -> Self {
        let c = &w.config().dynamics;
        let (d, k, v, h) = (c.width, c.key_dim, c.value_dim, c.ffn_dim);
        let lin = |name: &str, o: usize, i: usize| {
            Linear::from_weights(
                w.get(&format!("{prefix}.{name}.weight")),
                w.get(&format!("{prefix}.{name}.bias")),
                o,
                i,
            )
        };
        let ln = |name: &str| {
            LayerNorm::new(
                w.get(&format!("{prefix}.{name}.weight")),
                w.get(&format!("{prefix}.{name}.bias")),
            )
        };
        let mut wqkv = Vec::with_capacity((2 * k + v) * d);
        let mut bqkv = Vec::with_capacity(2 * k + v);
        for name in ["q", "k", "v"] {
            wqkv.extend_from_slice(w.get(&format!("{prefix}.attn.{name}.weight")));
            bqkv.extend_from_slice(w.get(&format!("{prefix}.attn.{name}.bias")));
        }
        AttentionBlock {
            width: d,
            key_dim: k,
            value_dim: v,
            ffn_dim: h,
            ln_attn: ln("ln_attn"),
            qkv: Linear::from_weights(&wqkv, &bqkv, 2 * k + v, d),
            o: lin("attn.o", d, v),
            ln_ffn: ln("ln_ffn"),
            ffn0: lin("ffn.0", h, d),
            ffn1: lin("ffn.1", d, h),
        }
    }

    /// Scratch floats per thread this block needs for a tile.
    pub fn scratch_floats(&self) -> usize {
        TILE * (self
            .width
            .max(2 * self.key_dim + self.value_dim)
            .max(self.ffn_dim))
    }

    /// Performer block over all tokens `h` (`[P, D]`, updated in place). Every token
    /// contributes keys and values; only rows in `update` are written (the rest of
    /// the output is not needed downstream).
    pub fn performer(
        &self,
        pool: &ThreadPool,
        h: &mut [f32],
        update: Range<usize>,
        bufs: &mut PerformerBuffers,
        scratch: &PerThread<Scratch>,
    ) {
        let (d, k, v) = (self.width, self.key_dim, self.value_dim);
        let qkv_w = 2 * k + v;
        let p = h.len() / d;
        let tiles = p.div_ceil(TILE);
        let part = k * v + k;
        {
            let phi_q = SharedMut::new(&mut bufs.phi_q[..p * k]);
            let partials = SharedMut::new(&mut bufs.partials[..tiles * part]);
            let h: &[f32] = h;
            pool.run(tiles, &|t, thread| {
                let (r0, r1) = (t * TILE, ((t + 1) * TILE).min(p));
                let rows = r1 - r0;
                // SAFETY: per-thread slot; tile t owns rows r0..r1 and partial t.
                let s = unsafe { scratch.get(thread) };
                let (u, qkv) = (&mut s.a[..rows * d], &mut s.b[..rows * qkv_w]);
                self.ln_attn.forward(&h[r0 * d..r1 * d], u);
                self.qkv.forward(u, qkv, Activation::None);
                let q_out = unsafe { phi_q.range(r0 * k, r1 * k) };
                for r in 0..rows {
                    let row = &mut qkv[r * qkv_w..r * qkv_w + 2 * k];
                    row.iter_mut().for_each(|z| *z = z.max(0.0) + PHI_EPS);
                    q_out[r * k..(r + 1) * k].copy_from_slice(&row[..k]);
                }
                let out = unsafe { partials.range(t * part, (t + 1) * part) };
                let (kv_part, z_part) = out.split_at_mut(k * v);
                // Σ_rows φ(k)ᵀ v: φ(k) seen as K × rows with column stride qkv_w.
                let phi_k = MatRef::from_column_major_slice_with_stride(
                    &qkv[k..(rows - 1) * qkv_w + 2 * k],
                    k,
                    rows,
                    qkv_w,
                );
                let vals = MatRef::from_row_major_slice_with_stride(
                    &qkv[2 * k..(rows - 1) * qkv_w + qkv_w],
                    rows,
                    v,
                    qkv_w,
                );
                let dst = MatMut::from_row_major_slice_mut(kv_part, k, v);
                matmul(dst, Accum::Replace, phi_k, vals, 1.0, Par::Seq);
                z_part.fill(0.0);
                for r in 0..rows {
                    for (z, &x) in z_part
                        .iter_mut()
                        .zip(&qkv[r * qkv_w + k..r * qkv_w + 2 * k])
                    {
                        *z += x;
                    }
                }
            });
        }
        // Reduce in tile order: deterministic for any thread count.
        let kv = &mut bufs.kv;
        kv.copy_from_slice(&bufs.partials[..part]);
        for t in 1..tiles {
            for (a, b) in kv.iter_mut().zip(&bufs.partials[t * part..(t + 1) * part]) {
                *a += b;
            }
        }
        let (s_kv, z) = kv.split_at(k * v);
        let s_mat = MatRef::from_row_major_slice(s_kv, k, v);
        let phi_q = &bufs.phi_q;
        let first = update.start / TILE;
        let last = update.end.div_ceil(TILE);
        let hs = SharedMut::new(h);
        pool.run(last - first, &|i, thread| {
            let t = first + i;
            let (r0, r1) = (
                (t * TILE).max(update.start),
                ((t + 1) * TILE).min(update.end),
            );
            let rows = r1 - r0;
            let s = unsafe { scratch.get(thread) };
            // SAFETY: tile rows are disjoint across tasks.
            let hr = unsafe { hs.range(r0 * d, r1 * d) };
            let num = &mut s.a[..rows * v];
            let q = &phi_q[r0 * k..r1 * k];
            gemm(q, k, s_mat, num, Accum::Replace);
            for r in 0..rows {
                let den: f32 = q[r * k..(r + 1) * k]
                    .iter()
                    .zip(z)
                    .map(|(a, b)| a * b)
                    .sum();
                let inv = 1.0 / den;
                num[r * v..(r + 1) * v].iter_mut().for_each(|x| *x *= inv);
            }
            self.o.forward_add(num, hr);
            self.feed_forward(hr, s);
        });
    }

    /// `h += FFN(LN(h))` on a tile.
    fn feed_forward(&self, hr: &mut [f32], s: &mut Scratch) {
        let rows = hr.len() / self.width;
        let u = &mut s.b[..rows * self.width];
        self.ln_ffn.forward(hr, u);
        let m = &mut s.c[..rows * self.ffn_dim];
        self.ffn0.forward(u, m, Activation::Gelu);
        self.ffn1.forward_add(m, hr);
    }

    /// Quadratic softmax attention block over a small token set (sequential).
    /// `work` needs `rows·(2K+V) + rows² + rows·max(V, D, ffn)` floats.
    pub fn softmax(&self, h: &mut [f32], s: &mut Scratch) {
        let (d, k, v) = (self.width, self.key_dim, self.value_dim);
        let qkv_w = 2 * k + v;
        let rows = h.len() / d;
        let u = &mut s.a[..rows * d];
        self.ln_attn.forward(h, u);
        let qkv = &mut s.b[..rows * qkv_w];
        self.qkv.forward(u, qkv, Activation::None);
        let scale = 1.0 / (k as f32).sqrt();
        let (att, rest) = s.c.split_at_mut(rows * v);
        let logits = &mut rest[..rows];
        for i in 0..rows {
            let qi = &qkv[i * qkv_w..i * qkv_w + k];
            let mut max = f32::NEG_INFINITY;
            for j in 0..rows {
                let kj = &qkv[j * qkv_w + k..j * qkv_w + 2 * k];
                let l = qi.iter().zip(kj).map(|(a, b)| a * b).sum::<f32>() * scale;
                logits[j] = l;
                max = max.max(l);
            }
            let mut sum = 0.0;
            logits.iter_mut().for_each(|l| {
                *l = (*l - max).exp();
                sum += *l;
            });
            let out = &mut att[i * v..(i + 1) * v];
            out.fill(0.0);
            for j in 0..rows {
                let w = logits[j] / sum;
                let vj = &qkv[j * qkv_w + 2 * k..(j + 1) * qkv_w];
                out.iter_mut().zip(vj).for_each(|(o, x)| *o += w * x);
            }
        }
        self.o.forward_add(att, h);
        // feed_forward uses s.b and s.c; att is consumed.
        self.feed_forward(h, s);
    }
}
