//! The Neighbor-Attender's edge stage for one anchor (its kNN found by the caller,
//! which requests the next anchor's rows meanwhile): logits of its k edges, their
//! softmax and the weighted edge features (docs/model.md §4.3), as portable code compiled per
//! instruction set, with AVX-512 kernels for the logits, the softmax and the
//! aggregation where the CPU has them, and fp16 logits (AVX512-FP16) beside bf16
//! matmuls.

use crate::config::{EDGE_GEOMETRY, MAX_NA_ROW};
use crate::kernels::activation::{fast_exp, gelu};
use crate::kernels::norm::hsum16;
use crate::kernels::prefetch;

use super::{add_xw, NeighborAttender, PREFETCH_AHEAD};

/// What the edge stage reads for every anchor.
pub(super) struct EdgeInputs<'a> {
    pub x: &'a [[f32; 3]],
    pub h: &'a [f32],
    pub din: usize,
    /// D, the width of an edge-term row.
    pub width: usize,
    pub point_term: &'a [f32],
    /// Where the logits run in fp16 (bf16 matmuls on a CPU with AVX512-FP16; D a
    /// multiple of 32, at most 128): per point a row of `half_row` values, the point
    /// term in fp16 (D) then h in fp16 (Din, zero-padded to 32).
    pub half_rows: Option<&'a [u16]>,
    pub half_row: usize,
    /// The AVX-512 kernels for logits, softmax and aggregation (the CPU has them,
    /// D is a multiple of 16).
    pub simd: bool,
    /// Where not `simd`: the AVX2 + FMA kernel for the logits (the CPU has them, D is
    /// a multiple of 8).
    #[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
    pub avx2: bool,
}

impl EdgeInputs<'_> {
    /// Asks for the edge rows of these neighbours (an anchor ahead): the fp16 rows
    /// whole, else the f32 edge terms.
    #[inline(always)]
    pub fn prefetch_rows(&self, idx: &[u32]) {
        let d = self.width;
        for &j in idx {
            let j = j as usize;
            match self.half_rows {
                Some(rows) => {
                    let row = &rows[j * self.half_row..(j + 1) * self.half_row];
                    crate::kernels::prefetch_raw(row.as_ptr().cast(), row.len() / 2)
                }
                None => prefetch(&self.point_term[j * d..(j + 1) * d]),
            }
        }
    }
}

/// One anchor's edges (its kNN given): logits `w₂·GELU(point_j + anchor_i + ‖x_i−x_j‖·w_n) + b₂`,
/// softmax, and the weighted edge features `f'_i = Σ_j softmax_j · e_ij` into `frow`.
/// Compiled per instruction set as a whole, so the fused loops inline at full width.
#[multiversion::multiversion(targets(
    "x86_64+avx512f+avx512bw+avx512vl+fma",
    "x86_64+avx2+fma",
    "aarch64+neon"
))]
pub(super) fn anchor_aggregate(
    na: &NeighborAttender,
    e: &EdgeInputs<'_>,
    xi: [f32; 3],
    idx: &[u32],
    d2: &[f32],
    pre: &mut [f32],
    frow: &mut [f32],
) {
    let (d, din) = (na.width, e.din);
    let m = idx.len();
    anchor_pre(pre, &xi, &na.edge_xi, &na.edge_bias);
    let mut logits = [0f32; MAX_NA_ROW];
    #[cfg(target_arch = "x86_64")]
    if let (Some(rows), true) = (e.half_rows, m <= 16) {
        let logits = &mut logits[..m];
        let (idx, d2) = (&idx[..m], &d2[..m]);
        // SAFETY: `half_rows` is set only where the CPU has AVX512-FP16 and D is a
        // multiple of 32 up to 128; its rows are `half_row` long, indexed as points.
        unsafe {
            half::edge_logits(rows, e.half_row, idx, d2, pre, &na.edge_half, logits);
            logits.iter_mut().for_each(|l| *l += na.edge_out_bias);
            softmax_weights(e.simd, logits);
            let h_rows = half::HalfFeatures {
                rows,
                stride: e.half_row,
                offset: d,
                din,
            };
            half::aggregate(xi, e.x, &h_rows, idx, d2, logits, frow);
        }
        return;
    }
    for k in 0..m {
        // Gathers by index: the edge term rows a few edges ahead, and this edge's
        // feature row for the aggregation below.
        if k + PREFETCH_AHEAD < m {
            let ahead = idx[k + PREFETCH_AHEAD] as usize;
            prefetch(&e.point_term[ahead * d..(ahead + 1) * d]);
        }
        let j = idx[k] as usize;
        prefetch(&e.h[j * din..(j + 1) * din]);
        let point = &e.point_term[j * d..(j + 1) * d];
        let norm = d2[k].sqrt();
        logits[k] = logit(e, point, pre, norm, &na.edge_norm, &na.edge_out) + na.edge_out_bias;
    }
    softmax_weights(e.simd, &mut logits[..m]);
    #[cfg(target_arch = "x86_64")]
    if e.simd && din <= 64 {
        // SAFETY: `simd` says the CPU has AVX-512; din ≤ 64 as the kernel needs.
        unsafe { avx512::aggregate(xi, e.x, e.h, din, &idx[..m], &d2[..m], &logits[..m], frow) };
        return;
    }
    frow.fill(0.0);
    for k in 0..m {
        let w = logits[k];
        let j = idx[k] as usize;
        let xj = e.x[j];
        let diff = [xi[0] - xj[0], xi[1] - xj[1], xi[2] - xj[2]];
        let geo = [
            xi[0],
            xi[1],
            xi[2],
            xj[0],
            xj[1],
            xj[2],
            diff[0],
            diff[1],
            diff[2],
            d2[k].sqrt(),
        ];
        for (f, g) in frow[..EDGE_GEOMETRY].iter_mut().zip(geo) {
            *f += w * g;
        }
        axpy(&mut frow[EDGE_GEOMETRY..], w, &e.h[j * din..(j + 1) * din]);
    }
}

/// Logits → softmax weights in place (by the AVX-512 kernel for ≤ 16 where `simd`).
#[inline(always)]
fn softmax_weights(simd: bool, logits: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    if simd && logits.len() <= 16 {
        // SAFETY: `simd` says the CPU has AVX-512.
        unsafe { avx512::softmax16(logits) };
        return;
    }
    let _ = simd;
    let max = logits.iter().fold(f32::NEG_INFINITY, |a, &b| a.max(b));
    let mut sum = 0.0;
    for l in logits.iter_mut() {
        // Branch-free exp (vectorizes; the library call would be made 16 times).
        *l = fast_exp(*l - max);
        sum += *l;
    }
    let inv_sum = 1.0 / sum;
    logits.iter_mut().for_each(|l| *l *= inv_sum);
}

/// The anchor's share of the edge pre-activation: `x_i(A+C) + b`.
#[inline(always)]
fn anchor_pre(pre: &mut [f32], xi: &[f32; 3], wxi: &[f32], b: &[f32]) {
    pre.copy_from_slice(b);
    add_xw(pre, xi, wxi);
}

/// [`edge_logit`], by the AVX-512 kernel where `simd`, the AVX2 one where `avx2`
/// (see [`EdgeInputs`]).
#[inline(always)]
fn logit(
    e: &EdgeInputs<'_>,
    point: &[f32],
    anchor: &[f32],
    norm: f32,
    wn: &[f32],
    wo: &[f32],
) -> f32 {
    #[cfg(target_arch = "x86_64")]
    {
        if e.simd {
            // SAFETY: `simd` says the CPU has AVX-512 and D is a multiple of 16.
            return unsafe { avx512::edge_logit(point, anchor, norm, wn, wo) };
        }
        if e.avx2 {
            // SAFETY: `avx2` says the CPU has AVX2 + FMA and D is a multiple of 8.
            return unsafe { avx2::edge_logit(point, anchor, norm, wn, wo) };
        }
    }
    let _ = e;
    edge_logit(point, anchor, norm, wn, wo)
}

#[cfg(target_arch = "x86_64")]
pub(super) mod avx2 {
    use crate::kernels::activation::avx2::gelu_ps;
    use std::arch::x86_64::*;

    /// [`super::edge_logit`] on 8 lanes (two accumulators, so consecutive GELUs
    /// overlap), the lane sums added at the end.
    ///
    /// # Safety
    /// The CPU has AVX2 and FMA; `anchor`, `wn` and `wo` hold at least
    /// `point.len()` values, a multiple of 8.
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    pub unsafe fn edge_logit(
        point: &[f32],
        anchor: &[f32],
        norm: f32,
        wn: &[f32],
        wo: &[f32],
    ) -> f32 {
        let d = point.len();
        debug_assert!(d.is_multiple_of(8) && anchor.len() >= d && wn.len() >= d && wo.len() >= d);
        let nv = _mm256_set1_ps(norm);
        let mut acc = [_mm256_setzero_ps(); 2];
        for (i, c) in (0..d).step_by(8).enumerate() {
            // SAFETY: c + 8 ≤ d ≤ every slice's length (the caller's contract).
            let ld = |s: &[f32]| unsafe { _mm256_loadu_ps(s.as_ptr().add(c)) };
            let z = _mm256_fmadd_ps(nv, ld(wn), _mm256_add_ps(ld(point), ld(anchor)));
            acc[i & 1] = _mm256_fmadd_ps(gelu_ps(z), ld(wo), acc[i & 1]);
        }
        let v = _mm256_add_ps(acc[0], acc[1]);
        let s = _mm_add_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps::<1>(v));
        let s = _mm_add_ps(s, _mm_movehl_ps(s, s));
        _mm_cvtss_f32(_mm_add_ss(s, _mm_shuffle_ps::<1>(s, s)))
    }
}

/// fp16 copies of the edge MLP's per-edge weights for [`half::edge_logits`].
#[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
pub(super) struct EdgeHalf {
    /// w_n, `[D]`.
    pub norm: Vec<u16>,
    /// The second layer's weights, `[D]`.
    pub out: Vec<u16>,
}

impl EdgeHalf {
    pub fn new(norm: &[f32], out: &[f32]) -> Self {
        let bits = |v: &[f32]| {
            v.iter()
                .map(|&x| crate::kernels::half::to_bits(x))
                .collect()
        };
        EdgeHalf {
            norm: bits(norm),
            out: bits(out),
        }
    }
}

/// The edge logits in fp16 (32 lanes): pre-activation, GELU and the products with
/// w₂ in fp16, their sum over lanes in f32.
#[cfg(target_arch = "x86_64")]
pub(super) mod half {
    use super::{EdgeHalf, PREFETCH_AHEAD};
    use crate::kernels::half::avx512fp16::{gelu_ph, halves, load_f32x32};
    use std::arch::x86_64::*;

    /// `logits[k] = w₂·GELU(point_{idx_k} + pre + ‖x_i − x_j‖·w_n)` (no bias) for
    /// m ≤ 16 edges; point j's term is the first D values of `point[j·stride..]`.
    ///
    /// # Safety
    /// The CPU has AVX512-FP16; D = `pre.len()` is a multiple of 32, at most 128;
    /// `stride ≥ D`; `point` holds a row for every index in `idx`; `d2` and `logits`
    /// have `idx`'s length, at most 16.
    pub unsafe fn edge_logits(
        point: &[u16],
        stride: usize,
        idx: &[u32],
        d2: &[f32],
        pre: &[f32],
        w: &EdgeHalf,
        logits: &mut [f32],
    ) {
        debug_assert!(pre.len().is_multiple_of(32) && idx.len() <= 16);
        debug_assert!(idx
            .iter()
            .all(|&j| (j as usize + 1) * stride <= point.len()));
        match pre.len() / 32 {
            1 => edge_logits_n::<1>(point, stride, idx, d2, pre, w, logits),
            2 => edge_logits_n::<2>(point, stride, idx, d2, pre, w, logits),
            3 => edge_logits_n::<3>(point, stride, idx, d2, pre, w, logits),
            4 => edge_logits_n::<4>(point, stride, idx, d2, pre, w, logits),
            _ => unreachable!("D ≤ 128 is checked by the caller"),
        }
    }

    /// [`edge_logits`] for D = 32·V, the anchor's and the weights' vectors in
    /// registers.
    /// # Safety
    /// The CPU has AVX512-FP16 (and F/BW/DQ/VL); the arguments satisfy [`edge_logits`]'s
    /// checks with D = 32·V.
    #[target_feature(enable = "avx512fp16,avx512f,avx512bw,avx512dq,avx512vl")]
    unsafe fn edge_logits_n<const V: usize>(
        point: &[u16],
        stride: usize,
        idx: &[u32],
        d2: &[f32],
        pre: &[f32],
        w: &EdgeHalf,
        logits: &mut [f32],
    ) {
        let ld = |p: *const u16| _mm512_castsi512_ph(_mm512_loadu_si512(p.cast()));
        let a: [__m512h; V] = std::array::from_fn(|v| load_f32x32(pre.as_ptr().add(32 * v)));
        let wn: [__m512h; V] = std::array::from_fn(|v| ld(w.norm.as_ptr().add(32 * v)));
        let wo: [__m512h; V] = std::array::from_fn(|v| ld(w.out.as_ptr().add(32 * v)));
        // The edges' norms in fp16, one lane each, broadcast per edge below.
        let lanes = ((1u32 << idx.len()) - 1) as u16;
        let norms = _mm512_sqrt_ps(_mm512_maskz_loadu_ps(lanes, d2.as_ptr()));
        let mut norm_bits = [0u16; 16];
        let norms_h = _mm256_castph_si256(_mm512_cvtxps_ph(norms));
        _mm256_storeu_si256(norm_bits.as_mut_ptr().cast(), norms_h);
        let rows = point.as_ptr();
        // Each edge's 16 f32 lane sums; the 16 horizontal sums at once below.
        let mut sums = [_mm512_setzero_ps(); 16];
        for (k, (&j, sum)) in idx.iter().zip(&mut sums).enumerate() {
            if let Some(&ahead) = idx.get(k + PREFETCH_AHEAD) {
                prefetch_half(rows.add(ahead as usize * stride), stride);
            }
            let row = rows.add(j as usize * stride);
            let nb = _mm512_castsi512_ph(_mm512_set1_epi16(norm_bits[k] as i16));
            let mut acc = _mm512_setzero_ph();
            for v in 0..V {
                let z = _mm512_fmadd_ph(nb, wn[v], _mm512_add_ph(ld(row.add(32 * v)), a[v]));
                acc = _mm512_fmadd_ph(gelu_ph(z), wo[v], acc);
            }
            let (lo, hi) = halves(acc);
            *sum = _mm512_add_ps(lo, hi);
        }
        _mm512_mask_storeu_ps(logits.as_mut_ptr(), lanes, row_sums16(&sums));
    }

    /// Lane e of the result = the sum of the 16 lanes of `v[e]`: a reduction tree
    /// of 15 shuffle pairs for all 16 vectors (one horizontal sum costs 4 shuffles
    /// and a latency chain of 8 operations each).
    #[inline]
    #[target_feature(enable = "avx512f")]
    pub fn row_sums16(v: &[__m512; 16]) -> __m512 {
        // Level 1, pairs (x, y): per 128-bit block [x0+x2, y0+y2, x1+x3, y1+y3].
        let b: [__m512; 8] = std::array::from_fn(|i| {
            let (x, y) = (v[2 * i], v[2 * i + 1]);
            _mm512_add_ps(_mm512_unpacklo_ps(x, y), _mm512_unpackhi_ps(x, y))
        });
        // Level 2, pairs as 64-bit lanes: per block, vectors 4i … 4i+3 in lanes 0–3.
        let c: [__m512; 4] = std::array::from_fn(|i| {
            let (u, w) = (_mm512_castps_pd(b[2 * i]), _mm512_castps_pd(b[2 * i + 1]));
            _mm512_add_ps(
                _mm512_castpd_ps(_mm512_unpacklo_pd(u, w)),
                _mm512_castpd_ps(_mm512_unpackhi_pd(u, w)),
            )
        });
        // Levels 3 and 4 across blocks: block j ends with vectors 4j … 4j+3.
        let across = |x: __m512, y: __m512| {
            _mm512_add_ps(
                _mm512_shuffle_f32x4::<0x88>(x, y),
                _mm512_shuffle_f32x4::<0xDD>(x, y),
            )
        };
        across(across(c[0], c[1]), across(c[2], c[3]))
    }

    #[inline(always)]
    fn prefetch_half(p: *const u16, len: usize) {
        crate::kernels::prefetch_raw(p.cast(), len / 2);
    }

    /// The fp16 copies of the points' h rows: point j's `din` values at
    /// `rows[j·stride + offset..]`, zero-padded to a multiple of 32.
    pub struct HalfFeatures<'a> {
        pub rows: &'a [u16],
        pub stride: usize,
        pub offset: usize,
        pub din: usize,
    }

    /// `frow = Σ_k w_k · [x_i, x_j, x_i − x_j, ‖x_i − x_j‖, h_j]` as
    /// `super::avx512::aggregate`, with h_j read in fp16 (sums in f32), 128 columns
    /// of h per sweep over the edges.
    ///
    /// # Safety
    /// The CPU has AVX512-FP16; `frow` holds 10 + din; `idx`, `d2` and `w` have the
    /// same length and index rows of `x` and `h`.
    #[target_feature(enable = "avx512fp16,avx512f,avx512bw,avx512dq,avx512vl,fma")]
    pub unsafe fn aggregate(
        xi: [f32; 3],
        x: &[[f32; 3]],
        h: &HalfFeatures<'_>,
        idx: &[u32],
        d2: &[f32],
        w: &[f32],
        frow: &mut [f32],
    ) {
        debug_assert!(frow.len() >= 10 + h.din);
        debug_assert!(idx
            .iter()
            .all(|&j| j as usize * h.stride + h.offset + h.din.div_ceil(32) * 32 <= h.rows.len()));
        let geometry = super::avx512::Geometry::new(xi);
        let mut geo = _mm512_setzero_ps();
        let out = frow[10..10 + h.din].as_mut_ptr();
        for c0 in (0..h.din).step_by(128) {
            // Whole 16-lane vectors of the padded row; the stores are masked.
            let vectors = (h.din - c0).min(128).div_ceil(16);
            let mut acc = [_mm512_setzero_ps(); 8];
            for ((&j, &dd), &wk) in idx.iter().zip(d2).zip(w) {
                let wv = _mm512_set1_ps(wk);
                if c0 == 0 {
                    geo = _mm512_fmadd_ps(wv, geometry.edge(&x[j as usize], dd), geo);
                }
                let row = h.rows.as_ptr().add(j as usize * h.stride + h.offset + c0);
                for (v, a) in acc.iter_mut().enumerate().take(vectors) {
                    let bits = _mm256_loadu_si256(row.add(16 * v).cast());
                    let hv = _mm512_cvtxph_ps(_mm256_castsi256_ph(bits));
                    *a = _mm512_fmadd_ps(wv, hv, *a);
                }
            }
            for (v, a) in acc.iter().enumerate().take(vectors) {
                let lanes = ((1u32 << (h.din - c0 - 16 * v).min(16)) - 1) as u16;
                _mm512_mask_storeu_ps(out.add(c0 + 16 * v), lanes, *a);
            }
        }
        _mm512_mask_storeu_ps(frow.as_mut_ptr(), 0x3FF, geo);
    }
}

#[cfg(target_arch = "x86_64")]
pub(super) mod avx512 {
    use crate::kernels::activation::avx512::{exp_ps, gelu_ps};
    use crate::kernels::norm::avx512::hsum;
    use std::arch::x86_64::*;

    /// An edge's geometry `[x_i, x_j, x_i − x_j, ‖x_i − x_j‖]` as lanes 0–9 of one
    /// vector, for one anchor x_i.
    pub struct Geometry {
        base: __m512,
        sign: __m512,
        spread: __m512i,
    }

    impl Geometry {
        #[inline]
        #[target_feature(enable = "avx512f,fma")]
        pub fn new(xi: [f32; 3]) -> Self {
            // Lanes 0–2: x_i; 3–5: +x_j; 6–8: x_i − x_j; 9: the norm.
            Geometry {
                base: _mm512_setr_ps(
                    xi[0], xi[1], xi[2], 0.0, 0.0, 0.0, xi[0], xi[1], xi[2], 0.0, 0.0, 0.0, 0.0,
                    0.0, 0.0, 0.0,
                ),
                sign: _mm512_setr_ps(
                    0.0, 0.0, 0.0, 1.0, 1.0, 1.0, -1.0, -1.0, -1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0,
                    0.0,
                ),
                spread: _mm512_setr_epi32(0, 0, 0, 0, 1, 2, 0, 1, 2, 0, 0, 0, 0, 0, 0, 0),
            }
        }

        /// The lanes for neighbour x_j at squared distance `d2`.
        #[inline]
        #[target_feature(enable = "avx512f,fma")]
        pub fn edge(&self, xj: &[f32; 3], d2: f32) -> __m512 {
            // SAFETY: the masked load reads xj's 3 values.
            let xj = unsafe { _mm512_maskz_loadu_ps(0b111, xj.as_ptr()) };
            let g = _mm512_fmadd_ps(self.sign, _mm512_permutexvar_ps(self.spread, xj), self.base);
            _mm512_mask_mov_ps(g, 1 << 9, _mm512_set1_ps(d2.sqrt()))
        }
    }

    /// `frow = Σ_k w_k · [x_i, x_j, x_i − x_j, ‖x_i − x_j‖, h_j]` (`super::anchor_aggregate`'s
    /// aggregation) with the sums in registers: the 10 geometry terms as lanes of
    /// one vector, the feature row in up to four.
    ///
    /// # Safety
    /// The CPU has AVX-512F; `din ≤ 64`; `frow` holds 10 + din; `idx`, `d2` and
    /// `w` have the same length and index rows of `x` and `h`.
    #[allow(clippy::too_many_arguments)]
    #[inline]
    #[target_feature(enable = "avx512f,fma")]
    pub unsafe fn aggregate(
        xi: [f32; 3],
        x: &[[f32; 3]],
        h: &[f32],
        din: usize,
        idx: &[u32],
        d2: &[f32],
        w: &[f32],
        frow: &mut [f32],
    ) {
        let geometry = Geometry::new(xi);
        let vectors = din.div_ceil(16);
        let lanes = |v: usize| ((1u32 << (din - 16 * v).min(16)) - 1) as u16;
        let (mut geo, mut acc) = (_mm512_setzero_ps(), [_mm512_setzero_ps(); 4]);
        for ((&j, &dd), &wk) in idx.iter().zip(d2).zip(w) {
            let j = j as usize;
            let wv = _mm512_set1_ps(wk);
            geo = _mm512_fmadd_ps(wv, geometry.edge(&x[j], dd), geo);
            let row = h[j * din..(j + 1) * din].as_ptr();
            for (v, a) in acc.iter_mut().enumerate().take(vectors) {
                let hv = _mm512_maskz_loadu_ps(lanes(v), row.add(16 * v));
                *a = _mm512_fmadd_ps(wv, hv, *a);
            }
        }
        _mm512_mask_storeu_ps(frow.as_mut_ptr(), 0x3FF, geo);
        let out = frow[10..10 + din].as_mut_ptr();
        for (v, a) in acc.iter().enumerate().take(vectors) {
            _mm512_mask_storeu_ps(out.add(16 * v), lanes(v), *a);
        }
    }

    /// Softmax of up to 16 logits in one vector (masked lanes stay out of the max
    /// and the sum).
    ///
    /// # Safety
    /// The CPU has AVX-512F; `logits.len() ≤ 16`.
    #[inline]
    #[target_feature(enable = "avx512f,fma")]
    pub unsafe fn softmax16(logits: &mut [f32]) {
        let lanes = ((1u32 << logits.len()) - 1) as u16;
        let l = _mm512_maskz_loadu_ps(lanes, logits.as_ptr());
        let max = _mm512_mask_reduce_max_ps(lanes, l);
        let e = _mm512_maskz_mov_ps(lanes, exp_ps(_mm512_sub_ps(l, _mm512_set1_ps(max))));
        let w = _mm512_mul_ps(e, _mm512_set1_ps(1.0 / _mm512_reduce_add_ps(e)));
        _mm512_mask_storeu_ps(logits.as_mut_ptr(), lanes, w);
    }

    /// [`super::edge_logit`] on 16-lane vectors with the division-free GELU.
    ///
    /// # Safety
    /// The CPU has AVX-512F; all slices hold at least `point.len()`, a multiple of 16.
    #[inline]
    #[target_feature(enable = "avx512f,fma")]
    pub unsafe fn edge_logit(
        point: &[f32],
        anchor: &[f32],
        norm: f32,
        wn: &[f32],
        wo: &[f32],
    ) -> f32 {
        let (nv, mut acc) = (_mm512_set1_ps(norm), _mm512_setzero_ps());
        for c in (0..point.len()).step_by(16) {
            let ld = |s: &[f32]| _mm512_loadu_ps(s[c..c + 16].as_ptr());
            let z = _mm512_fmadd_ps(nv, ld(wn), _mm512_add_ps(ld(point), ld(anchor)));
            acc = _mm512_fmadd_ps(gelu_ps(z), ld(wo), acc);
        }
        hsum(acc)
    }
}

/// Edge logit without its bias: `w₂·GELU(point + anchor + norm·w_n)`, one pass with
/// lane-parallel accumulation (the hidden vector is never stored).
#[inline(always)]
fn edge_logit(point: &[f32], anchor: &[f32], norm: f32, wn: &[f32], wo: &[f32]) -> f32 {
    let d = point.len();
    let (anchor, wn, wo) = (&anchor[..d], &wn[..d], &wo[..d]);
    let mut acc = [0f32; 16];
    let lanes = point
        .chunks_exact(16)
        .zip(anchor.chunks_exact(16))
        .zip(wn.chunks_exact(16).zip(wo.chunks_exact(16)));
    for ((p, a), (w, o)) in lanes {
        let (p, a, w, o) = (&p[..16], &a[..16], &w[..16], &o[..16]);
        for l in 0..16 {
            acc[l] += gelu(p[l] + a[l] + norm * w[l]) * o[l];
        }
    }
    let mut tail = 0.0;
    for k in d / 16 * 16..d {
        tail += gelu(point[k] + anchor[k] + norm * wn[k]) * wo[k];
    }
    hsum16(acc) + tail
}

#[inline(always)]
fn axpy(y: &mut [f32], a: f32, x: &[f32]) {
    y.iter_mut().zip(x).for_each(|(y, x)| *y += a * x);
}

#[cfg(all(test, target_arch = "x86_64"))]
mod tests {
    use super::*;
    use crate::rng::SplitMix64;

    /// fp16 edge logits vs the f64 reference on the f32 inputs, error normalized by
    /// `1 + Σ_c |w₂,c · GELU(z_c)|` (the logit's scale): stated bound 1.5e-3, ≈ 3× the measured 5e-4 (each of
    /// z, GELU and the products carries fp16's 2⁻¹¹ relative rounding).
    #[test]
    #[cfg_attr(
        not(hdvpd_host_avx512fp16),
        ignore = "needs AVX512-FP16 (this CPU lacks it)"
    )]
    fn fp16_edge_logits_within_bound() {
        assert!(
            crate::kernels::half::available(),
            "the CPU has AVX512-FP16 but the runtime does not use it"
        );
        let mut rng = SplitMix64::new(11);
        let mut uni = |s: f32| (rng.next_f64() as f32 * 2.0 - 1.0) * s;
        let mut worst = 0f64;
        for d in [32, 64, 96, 128] {
            for trial in 0..50 {
                let m = 1 + trial % 16;
                let p = 40;
                let point: Vec<f32> = (0..p * d).map(|_| uni(2.0)).collect();
                let pre: Vec<f32> = (0..d).map(|_| uni(2.0)).collect();
                let wn: Vec<f32> = (0..d).map(|_| uni(1.0)).collect();
                let wo: Vec<f32> = (0..d).map(|_| uni(0.5)).collect();
                let idx: Vec<u32> = (0..m).map(|i| ((i * 7 + trial) % p) as u32).collect();
                let d2: Vec<f32> = (0..m).map(|_| uni(1.0).abs()).collect();
                let point_h: Vec<u16> = point
                    .iter()
                    .map(|&v| crate::kernels::half::to_bits(v))
                    .collect();
                let w = EdgeHalf::new(&wn, &wo);
                let mut logits = vec![0f32; m];
                // SAFETY: AVX512-FP16 is present (checked); D is a multiple of 32 ≤ 128.
                unsafe { half::edge_logits(&point_h, d, &idx, &d2, &pre, &w, &mut logits) };
                for (k, &j) in idx.iter().enumerate() {
                    let norm = (d2[k] as f64).sqrt();
                    let (mut want, mut scale) = (0f64, 1f64);
                    for c in 0..d {
                        let z =
                            point[j as usize * d + c] as f64 + pre[c] as f64 + norm * wn[c] as f64;
                        let t = wo[c] as f64 * crate::reference::gelu(z);
                        want += t;
                        scale += t.abs();
                    }
                    worst = worst.max((logits[k] as f64 - want).abs() / scale);
                }
            }
        }
        eprintln!("fp16 edge logits worst normalized error {worst:.2e}");
        assert!(worst < 1.5e-3, "fp16 edge logit error {worst}");
    }

    /// The fp16-row aggregation vs f64 sums of the same (fp16-decoded) rows: f32
    /// rounding only (bound 1e-6 normalized), widths with padding, one and two
    /// 128-column sweeps.
    #[test]
    #[cfg_attr(
        not(hdvpd_host_avx512fp16),
        ignore = "needs AVX512-FP16 (this CPU lacks it)"
    )]
    fn fp16_row_aggregation_matches_f64_sums() {
        assert!(
            crate::kernels::half::available(),
            "the CPU has AVX512-FP16 but the runtime does not use it"
        );
        let mut rng = SplitMix64::new(12);
        let mut uni = |s: f64| (rng.next_f64() * 2.0 - 1.0) * s;
        for din in [19usize, 64, 130] {
            let (p, offset) = (50, 32);
            let stride = offset + din.div_ceil(32) * 32;
            let x: Vec<[f32; 3]> = (0..p)
                .map(|_| [uni(1.0) as f32, uni(1.0) as f32, uni(1.0) as f32])
                .collect();
            let mut rows = vec![0u16; p * stride];
            for j in 0..p {
                for c in 0..din {
                    rows[j * stride + offset + c] = crate::kernels::half::to_bits(uni(3.0) as f32);
                }
            }
            let value =
                |j: usize, c: usize| ::half::f16::from_bits(rows[j * stride + offset + c]).to_f64();
            for m in [1, 7, 16] {
                let idx: Vec<u32> = (0..m).map(|k| ((k * 13 + din) % p) as u32).collect();
                let d2: Vec<f32> = (0..m).map(|_| uni(1.0).abs() as f32).collect();
                let w: Vec<f32> = (0..m).map(|_| uni(1.0) as f32).collect();
                let xi = [uni(1.0) as f32, uni(1.0) as f32, uni(1.0) as f32];
                let feats = half::HalfFeatures {
                    rows: &rows,
                    stride,
                    offset,
                    din,
                };
                let mut got = vec![f32::NAN; 10 + din];
                // SAFETY: AVX512-FP16 asserted above; `got` holds 10 + din values; `idx`,
                // `d2` and `w` have m entries each and `idx` < p indexes rows of `x` and of
                // `rows` (p rows of `stride`).
                unsafe { half::aggregate(xi, &x, &feats, &idx, &d2, &w, &mut got) };
                let mut want = vec![0f64; 10 + din];
                for (k, &j) in idx.iter().enumerate() {
                    let (j, wk) = (j as usize, w[k] as f64);
                    for a in 0..3 {
                        want[a] += wk * xi[a] as f64;
                        want[3 + a] += wk * x[j][a] as f64;
                        want[6 + a] += wk * (xi[a] as f64 - x[j][a] as f64);
                    }
                    want[9] += wk * (d2[k] as f64).sqrt();
                    for c in 0..din {
                        want[10 + c] += wk * value(j, c);
                    }
                }
                let num: f64 = got
                    .iter()
                    .zip(&want)
                    .map(|(g, w)| (*g as f64 - w).powi(2))
                    .sum();
                let den: f64 = want.iter().map(|w| w * w).sum();
                let e = (num / den).sqrt();
                assert!(e < 1e-6, "Din {din}, m {m}: {e}");
            }
        }
    }

    /// The 16-vector reduction tree puts each vector's lane sum in its lane:
    /// integer-valued lanes, so every summation order gives the exact sum.
    #[test]
    #[cfg_attr(not(hdvpd_host_avx512), ignore = "needs AVX-512 (this CPU lacks it)")]
    fn row_sums16_sums_each_vector_into_its_lane() {
        assert!(
            crate::kernels::avx512_available(),
            "the CPU has AVX-512 but the runtime does not use it"
        );
        use std::arch::x86_64::*;
        let mut rng = SplitMix64::new(21);
        for _ in 0..20 {
            let vals: Vec<f32> = (0..256)
                .map(|_| (rng.next_f64() * 2000.0).floor() as f32 - 1000.0)
                .collect();
            // SAFETY (both blocks): AVX-512 F asserted above; each load reads 16 of
            // `vals`' 256 values (16·e + 16 ≤ 256) and the store writes `got`'s 16.
            let v: [__m512; 16] =
                std::array::from_fn(|e| unsafe { _mm512_loadu_ps(vals[16 * e..].as_ptr()) });
            let mut got = [0f32; 16];
            unsafe { _mm512_storeu_ps(got.as_mut_ptr(), half::row_sums16(&v)) };
            for e in 0..16 {
                assert_eq!(
                    got[e],
                    vals[16 * e..16 * e + 16].iter().sum::<f32>(),
                    "vector {e}"
                );
            }
        }
    }
}
