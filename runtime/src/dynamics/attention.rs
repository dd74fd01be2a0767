//! Pre-LN attention blocks: the Performer block (ReLU kernel, linear in the number of
//! tokens) and the quadratic softmax block for the 78 kinematic particles.

use std::ops::Range;

use faer::linalg::matmul::matmul;
use faer::{Accum, MatMut, MatRef, Par};

use crate::aligned::AlignedVec;
use crate::kernels::amx::Start;
#[cfg(target_arch = "x86_64")]
use crate::kernels::avx512_available;
use crate::kernels::linear::gemm;
use crate::kernels::norm::dot;
use crate::kernels::{Activation, LayerNorm, Linear, MatmulPrecision, TILE};
use crate::parallel::{run_with_scratch, ClaimSet, DisjointChunks, ThreadPool};
use crate::schema::{self, part};
use crate::scratch::{PerThread, Scratch};
use crate::weights::Weights;

#[cfg(target_arch = "x86_64")]
mod key_products;

/// Performer's stabiliser in φ(z) = ReLU(z) + 1e-3.
pub const PHI_EPS: f32 = 1e-3;

pub struct AttentionBlock {
    pub width: usize,
    pub key_dim: usize,
    pub value_dim: usize,
    pub ffn_dim: usize,
    ln_attn: LayerNorm,
    /// q, k, v projections fused into one `[D, 2K+V]` matmul (softmax block).
    qkv: Linear,
    o: Linear,
    /// q, k projections `[D, 2K]` (Performer block).
    qk: Linear,
    /// Wv·Wo `[D, D]` and bv·Wo `[D]`: the Performer's value and output projections
    /// folded (see `performer`).
    wvo: Vec<f32>,
    bvo: Vec<f32>,
    ln_ffn: LayerNorm,
    ffn0: Linear,
    ffn1: Linear,
}

/// Buffers for one Performer block call, sized for `capacity` tokens.
pub struct PerformerBuffers {
    /// φ(q) per token, `[capacity, K]`.
    phi_q: AlignedVec<f32>,
    /// Per-tile partial Σφ(k)ᵀu (K×D) and Σφ(k) (K), reduced in tile order.
    partials: Vec<f32>,
    ku: Vec<f32>,
    /// (Σφ(k)ᵀu)·Wvo + (Σφ(k))ᵀ·bvo, `[K, D]`.
    kvo: Vec<f32>,
    /// Per-tile claims of the token rows, their φ(q) rows and their partials (one
    /// bit per tile each, for the passes' [`DisjointChunks`]).
    claims: [ClaimSet; 3],
}

impl PerformerBuffers {
    pub fn new(capacity: usize, key_dim: usize, width: usize) -> Self {
        let tiles = capacity.div_ceil(TILE).max(1);
        PerformerBuffers {
            phi_q: AlignedVec::zeroed(capacity * key_dim),
            partials: vec![0.0; tiles * (key_dim * width + key_dim)],
            ku: vec![0.0; key_dim * width + key_dim],
            kvo: vec![0.0; key_dim * width],
            claims: [
                ClaimSet::new(tiles),
                ClaimSet::new(tiles),
                ClaimSet::new(tiles),
            ],
        }
    }
}

impl AttentionBlock {
    pub fn load(w: &Weights, prefix: &str) -> Self {
        let c = &w.config().dynamics;
        let (d, k, v, h) = (c.width, c.key_dim, c.value_dim, c.ffn_dim);
        let lin = |l: &str, o: usize, i: usize| {
            Linear::from_weights(w.get(&schema::weight(l)), w.get(&schema::bias(l)), o, i)
        };
        let ln = |part: &str| {
            let l = schema::layer(prefix, part);
            LayerNorm::new(w.get(&schema::weight(&l)), w.get(&schema::bias(&l)))
        };
        let mut wqkv = Vec::with_capacity((2 * k + v) * d);
        let mut bqkv = Vec::with_capacity(2 * k + v);
        for part in [part::ATTN_Q, part::ATTN_K, part::ATTN_V] {
            let l = schema::layer(prefix, part);
            wqkv.extend_from_slice(w.get(&schema::weight(&l)));
            bqkv.extend_from_slice(w.get(&schema::bias(&l)));
        }
        let qkv = Linear::from_weights(&wqkv, &bqkv, 2 * k + v, d);
        let o = lin(&schema::layer(prefix, part::ATTN_O), d, v);
        let ffn = schema::layer(prefix, part::FFN);
        let qk = Linear::from_weights(&wqkv[..2 * k * d], &bqkv[..2 * k], 2 * k, d);
        // Wvo = Wv·Wo, bvo = bv·Wo in f64 (packed layouts: Wv [D,V], Wo [V,D]).
        let mut wvo = vec![0f32; d * d];
        let mut bvo = vec![0f32; d];
        for j in 0..d {
            for c in 0..d {
                let acc: f64 = (0..v)
                    .map(|e| qkv.w[j * (2 * k + v) + 2 * k + e] as f64 * o.w[e * d + c] as f64)
                    .sum();
                wvo[j * d + c] = acc as f32;
            }
        }
        for c in 0..d {
            let acc: f64 = (0..v)
                .map(|e| qkv.b[2 * k + e] as f64 * o.w[e * d + c] as f64)
                .sum();
            bvo[c] = acc as f32;
        }
        AttentionBlock {
            qk,
            wvo,
            bvo,
            qkv,
            o,
            width: d,
            key_dim: k,
            value_dim: v,
            ffn_dim: h,
            ln_attn: ln(part::LN_ATTN),
            ln_ffn: ln(part::LN_FFN),
            ffn0: lin(&schema::mlp_layer(&ffn, 0), h, d),
            ffn1: lin(&schema::mlp_layer(&ffn, 1), d, h),
        }
    }

    /// The block's weight matmuls in `p`; false where `p` is not available. (The
    /// per-call K×D product φ(q)·KVO stays f32: it is not a weight.)
    pub fn set_precision(&mut self, p: MatmulPrecision) -> bool {
        [
            &mut self.qkv,
            &mut self.o,
            &mut self.qk,
            &mut self.ffn0,
            &mut self.ffn1,
        ]
        .into_iter()
        .all(|l| l.set_precision(p))
    }

    /// Scratch floats per thread this block needs for a tile.
    pub fn scratch_floats(&self) -> usize {
        TILE * (self
            .width
            .max(2 * self.key_dim + self.value_dim)
            .max(self.ffn_dim))
    }

    /// Pass 1 on a tile of `h`: LN → q, k → φ, writing the tile's φ(q) rows
    /// (`q_out`, `[rows, K]`) and its partial sums Σφ(k)ᵀu, Σφ(k) (`out`, K·D + K).
    fn keys_tile(&self, tile: &[f32], q_out: &mut [f32], out: &mut [f32], s: &mut Scratch) {
        let (d, k) = (self.width, self.key_dim);
        let rows = tile.len() / d;
        debug_assert_eq!((q_out.len(), out.len()), (rows * k, k * d + k));
        let (u, qk) = (&mut s.a[..rows * d], &mut s.b[..rows * 2 * k]);
        self.ln_attn.forward(tile, u);
        self.qk.forward(u, qk, Activation::None);
        let (ku_part, z_part) = out.split_at_mut(k * d);
        feature_maps(qk, q_out, z_part);
        #[cfg(target_arch = "x86_64")]
        if key_kernels(k, d) {
            // SAFETY: the CPU has AVX-512 (checked) and the shape fits the kernel.
            unsafe { key_products::key_value_sum(qk, u, d, ku_part) };
            return;
        }
        // Σ_rows φ(k)ᵀ u: φ(k) seen as K × rows with column stride 2K.
        let phi_k = MatRef::from_column_major_slice_with_stride(
            &qk[k..(rows - 1) * 2 * k + 2 * k],
            k,
            rows,
            2 * k,
        );
        let us = MatRef::from_row_major_slice(&u[..], rows, d);
        let dst = MatMut::from_row_major_slice_mut(ku_part, k, d);
        matmul(dst, Accum::Replace, phi_k, us, 1.0, Par::Seq);
    }

    /// Reduces the tiles' partial sums in tile order (deterministic for any thread
    /// count) into `ku` = [S_u | z] and `kvo` = S_u·Wvo + zᵀ·bvo (K×D).
    fn reduce(&self, bufs: &mut PerformerBuffers, tiles: usize) {
        let (d, k) = (self.width, self.key_dim);
        let part = k * d + k;
        let ku = &mut bufs.ku;
        ku.copy_from_slice(&bufs.partials[..part]);
        for t in 1..tiles {
            for (a, b) in ku.iter_mut().zip(&bufs.partials[t * part..(t + 1) * part]) {
                *a += b;
            }
        }
        let (s_u, z) = ku.split_at(k * d);
        gemm(
            s_u,
            d,
            MatRef::from_row_major_slice(&self.wvo, d, d),
            &mut bufs.kvo,
            Accum::Replace,
        );
        for (c, row) in bufs.kvo.chunks_exact_mut(d).enumerate() {
            row.iter_mut()
                .zip(&self.bvo)
                .for_each(|(o, b)| *o += z[c] * b);
        }
    }
    /// `h += FFN(LN(h))` on a tile.
    fn feed_forward(&self, hr: &mut [f32], s: &mut Scratch) {
        let rows = hr.len() / self.width;
        let u = &mut s.b[..rows * self.width];
        let m = &mut s.c[..rows * self.ffn_dim];
        if self.ffn1.takes_bf16_rows() {
            // bf16 + fp16: the normalized rows and the hidden layer go straight to
            // the bf16 rows the AMX matmuls read (the bits of the f32 round trips).
            let (u16, m16) = s.h16.split_at_mut(rows * self.width);
            let m16 = &mut m16[..rows * self.ffn_dim];
            if self.ffn0.takes_bf16_rows() && self.ln_ffn.forward_bf16(hr, u16) {
                self.ffn0.matmul_bf16_input(u16, Start::Zero, m);
            } else {
                self.ln_ffn.forward(hr, u);
                self.ffn0.matmul(u, m, Accum::Replace);
            }
            if self.ffn0.bias_gelu_to_bf16(m, m16) {
                self.ffn1.forward_bf16_input(m16, Start::Out, hr);
                return;
            }
            self.ffn0.bias_activation(m, Activation::Gelu);
        } else {
            self.ln_ffn.forward(hr, u);
            self.ffn0.forward(u, m, Activation::Gelu);
        }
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

/// A chain of Performer blocks over the same tokens `h` (`[P, D]`, in place). Every
/// token contributes keys and values; the last block writes only the rows in
/// `last_update` (the rest of its output is not needed downstream). Each block's
/// update pass also runs the next block's pass 1 on the tile it has just written,
/// while the tile is in cache: one sweep of the token buffer per block instead of
/// two. The same arithmetic as running the blocks one by one.
///
/// Exact rewrite of `a_i·Wo` with `a_i = φ(q_i)ᵀS / φ(q_i)·z`, `S = Σ φ(k_j)v_jᵀ`,
/// `v_j = u_j Wv + bv`: `S·Wo = (Σ φ(k_j)ᵀu_j)·(Wv Wo) + zᵀ(bv Wo)`, so values are
/// never materialized and the output projection runs once per block (K×D×D)
/// instead of once per token: 4K·D instead of 2K·D + 2D·V + 2K·V multiply-adds
/// per token.
pub fn performer_chain(
    blocks: &[AttentionBlock],
    pool: &ThreadPool,
    h: &mut [f32],
    last_update: Range<usize>,
    bufs: &mut PerformerBuffers,
    scratch: &PerThread<Scratch>,
) {
    let Some(first) = blocks.first() else {
        return;
    };
    let p = h.len() / first.width;
    {
        let keys = KeysPass::new(first, bufs, p);
        let h: &[f32] = h;
        let d = first.width;
        run_with_scratch(pool, p.div_ceil(TILE), scratch, &|t, s| {
            let tile = &h[t * TILE * d..((t + 1) * TILE).min(p) * d];
            keys.tile(t, tile, s);
        });
    }
    performer_chain_after_keys(blocks, pool, h, last_update, bufs, scratch, None);
}

/// Work the last block's pass of a chain carries for the caller (see
/// [`performer_chain_after_keys`]).
pub struct LastPass<'a> {
    /// Run on each finished row range of the last block, `(first row, rows,
    /// scratch)`, while the rows are in cache (the scratch is free to use).
    pub after_rows: &'a (dyn Fn(usize, &[f32], &mut Scratch) + Sync),
    /// Serial work run as one more task of that pass, alongside its tiles (so that
    /// the other threads have work meanwhile).
    pub side_task: Option<&'a (dyn Fn(&mut Scratch) + Sync)>,
}

/// The first block's pass 1 (LN → q, k → φ, the tile's key sums), tile by tile, for
/// the producer of the tokens to run on each tile it has just written (the NA's
/// update pass: see `NeighborAttender::forward`), while the tile is in cache; then
/// [`performer_chain_after_keys`]. Tiles are `TILE` rows from row 0.
pub struct KeysPass<'a> {
    block: &'a AttentionBlock,
    phi_q: DisjointChunks<'a, f32>,
    partials: DisjointChunks<'a, f32>,
}

impl<'a> KeysPass<'a> {
    pub fn new(block: &'a AttentionBlock, bufs: &'a mut PerformerBuffers, tokens: usize) -> Self {
        let (d, k) = (block.width, block.key_dim);
        let (part, tiles) = (k * d + k, tokens.div_ceil(TILE));
        let [_, claims_q, claims_p] = &mut bufs.claims;
        KeysPass {
            block,
            phi_q: DisjointChunks::new(&mut bufs.phi_q[..tokens * k], TILE * k, claims_q),
            partials: DisjointChunks::new(&mut bufs.partials[..tiles * part], part, claims_p),
        }
    }

    /// Tile `t`'s rows (`[rows, D]`, rows from `t·TILE`).
    ///
    /// # Panics
    /// If tile `t` was passed before (each tile once per pass).
    pub fn tile(&self, t: usize, rows: &[f32], s: &mut Scratch) {
        let (q, part) = (self.phi_q.claim(t), self.partials.claim(t));
        self.block.keys_tile(rows, q, part, s);
    }
}

/// [`performer_chain`] after the first block's pass 1 ran on every tile of `h`
/// ([`KeysPass`]); `last`: work for the last block's pass (see [`LastPass`]).
pub fn performer_chain_after_keys(
    blocks: &[AttentionBlock],
    pool: &ThreadPool,
    h: &mut [f32],
    last_update: Range<usize>,
    bufs: &mut PerformerBuffers,
    scratch: &PerThread<Scratch>,
    last: Option<&LastPass<'_>>,
) {
    let Some(first) = blocks.first() else {
        return;
    };
    let (d, k) = (first.width, first.key_dim);
    let p = h.len() / d;
    let tiles = p.div_ceil(TILE);
    for (i, block) in blocks.iter().enumerate() {
        block.reduce(bufs, tiles);
        let next = blocks.get(i + 1);
        // Pass 2 of every block but the last covers all rows (the next block's
        // pass 1 needs them all).
        let update = if next.is_some() {
            0..p
        } else {
            last_update.clone()
        };
        let PerformerBuffers {
            phi_q,
            partials,
            ku,
            kvo: bufs_kvo,
            claims: [claims_h, claims_q, claims_p],
        } = &mut *bufs;
        let kvo = MatRef::from_row_major_slice(bufs_kvo, k, d);
        let fused_attention = key_kernels(k, d);
        let z = &ku[k * d..];
        let part = k * d + k;
        let phi_q = DisjointChunks::new(&mut phi_q[..p * k], TILE * k, claims_q);
        let partials = DisjointChunks::new(&mut partials[..tiles * part], part, claims_p);
        let (t0, t1) = (update.start / TILE, update.end.div_ceil(TILE));
        let hs = DisjointChunks::new(&mut *h, TILE * d, claims_h);
        let last = if next.is_none() { last } else { None };
        // The side task first (task 0): a long serial task started last would
        // finish after the tiles.
        let side = last.and_then(|l| l.side_task);
        let extra = side.is_some() as usize;
        run_with_scratch(pool, t1 - t0 + extra, scratch, &|i, s| {
            if let (Some(f), 0) = (side, i) {
                f(s);
                return;
            }
            let t = t0 + i - extra;
            let (r0, r1) = (
                (t * TILE).max(update.start),
                ((t + 1) * TILE).min(update.end),
            );
            let rows = r1 - r0;
            // Tile t's rows, from the update's first row where it starts inside t.
            let lo = r0 - t * TILE;
            let hr = &mut hs.claim(t)[lo * d..(lo + rows) * d];
            let q = &mut phi_q.claim(t)[lo * k..(lo + rows) * k];
            if fused_attention {
                // SAFETY: `fused_attention` checked the CPU and the shape.
                #[cfg(target_arch = "x86_64")]
                unsafe {
                    key_products::add_attention_rows(hr, q, &bufs_kvo[..k * d], z, &block.o.b)
                };
            } else {
                let num = &mut s.a[..rows * d];
                gemm(q, k, kvo, num, Accum::Replace);
                add_attention(hr, num, q, z, &block.o.b);
            }
            block.feed_forward(hr, s);
            if let Some(l) = last {
                (l.after_rows)(r0, hr, s);
            }
            if let Some(next) = next {
                // Whole tiles here (update is 0..p): this tile's φ(q) rows of
                // `block` are consumed above, so `next` may overwrite them.
                next.keys_tile(hr, q, partials.claim(t), s);
            }
        });
    }
}

/// Whether the Performer's K × D products run on the AVX-512 kernels of
/// `key_products` (else faer and the portable normalization pass).
fn key_kernels(key_dim: usize, width: usize) -> bool {
    #[cfg(target_arch = "x86_64")]
    return avx512_available() && key_products::fits(key_dim, width);
    #[cfg(not(target_arch = "x86_64"))]
    {
        let _ = (key_dim, width);
        false
    }
}

/// Performer feature maps of a tile: `qk` rows `[q | k]` become φ(·) = ReLU(·) + ε
/// in place, the φ(q) halves are copied to `q_out` (`[rows, K]`), and `z` = Σ_rows φ(k).
#[multiversion::multiversion(targets(
    "x86_64+avx512f+avx512bw+avx512vl+fma",
    "x86_64+avx2+fma",
    "aarch64+neon"
))]
fn feature_maps(qk: &mut [f32], q_out: &mut [f32], z: &mut [f32]) {
    let k = z.len();
    z.fill(0.0);
    for (row, q) in qk.chunks_exact_mut(2 * k).zip(q_out.chunks_exact_mut(k)) {
        row.iter_mut().for_each(|v| *v = v.max(0.0) + PHI_EPS);
        let (phi_q, phi_k) = row.split_at(k);
        // φ(q) is read back only after every tile's pass 1 (16 MiB at 262144
        // tokens): stored past the cache, without first reading the lines in.
        crate::kernels::stream_row(q, phi_q);
        z.iter_mut().zip(phi_k).for_each(|(z, &x)| *z += x);
    }
    crate::kernels::stream_fence();
}

/// `h += num / (φ(q)·z) + b_o` per row of a tile: the Performer's normalization and
/// output bias (`num` = φ(q)·KVO).
#[multiversion::multiversion(targets(
    "x86_64+avx512f+avx512bw+avx512vl+fma",
    "x86_64+avx2+fma",
    "aarch64+neon"
))]
fn add_attention(h: &mut [f32], num: &[f32], q: &[f32], z: &[f32], bias: &[f32]) {
    let (d, k) = (bias.len(), z.len());
    let (base, len) = (h.as_ptr(), h.len());
    let rows = h.chunks_exact_mut(d).zip(num.chunks_exact(d));
    for (r, ((hrow, nrow), qrow)) in rows.zip(q.chunks_exact(k)).enumerate() {
        // The token rows come from memory (first touch in this pass): ask early.
        let ahead = (r + 8) * d;
        if ahead + d <= len {
            crate::kernels::prefetch_raw(base.wrapping_add(ahead), d);
        }
        let inv = 1.0 / dot(qrow, z);
        for ((h, &n), &b) in hrow.iter_mut().zip(nrow).zip(bias) {
            *h += n * inv + b;
        }
    }
}
