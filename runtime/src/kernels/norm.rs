//! LayerNorm over rows (eps 1e-5, docs/model.md §4).

use multiversion::multiversion;

/// The ε added to the variance before its square root.
pub const LN_EPS: f32 = 1e-5;

/// A LayerNorm's learned scale and shift: `y = (x − mean) / √(var + ε) · γ + β` per row.
#[derive(Clone, Debug)]
pub struct LayerNorm {
    /// The scale γ, one per column.
    pub gamma: Vec<f32>,
    /// The shift β, one per column.
    pub beta: Vec<f32>,
}

impl LayerNorm {
    /// From the scale `gamma` and the shift `beta`, one per column each (copied).
    pub fn new(gamma: &[f32], beta: &[f32]) -> Self {
        LayerNorm {
            gamma: gamma.to_vec(),
            beta: beta.to_vec(),
        }
    }

    /// The row width (columns normalized).
    pub fn width(&self) -> usize {
        self.gamma.len()
    }

    /// `out` rows = LN(`x` rows); both row-major with `width()` columns.
    pub fn forward(&self, x: &[f32], out: &mut [f32]) {
        layer_norm_rows(x, out, &self.gamma, &self.beta);
    }

    /// [`LayerNorm::forward`] into bf16 rows (nearest even) for a bf16 matmul: the
    /// same bits as the f32 rows rounded by the matmul. False (nothing done) where
    /// it does not run here (AVX-512 with BF16, a width that is a multiple of 32).
    pub fn forward_bf16(&self, x: &[f32], out: &mut [u16]) -> bool {
        #[cfg(target_arch = "x86_64")]
        if self.width().is_multiple_of(32) && super::avx512_available() && super::amx::available() {
            // SAFETY: AMX detection checked AVX-512 F and BF16.
            unsafe { avx512::layer_norm_rows_bf16(x, out, &self.gamma, &self.beta) };
            return true;
        }
        let _ = (x, out);
        false
    }
}

/// Sum with 16 independent lanes, so that the reduction vectorizes (a plain float
/// `sum()` is sequential: the compiler may not reassociate).
#[inline(always)]
pub fn lane_sum(x: &[f32], mut f: impl FnMut(f32) -> f32) -> f32 {
    let mut acc = [0f32; 16];
    let mut chunks = x.chunks_exact(16);
    for c in &mut chunks {
        // A fixed-length view: no bounds checks in the lane loop.
        let c = &c[..16];
        for i in 0..16 {
            acc[i] += f(c[i]);
        }
    }
    let mut tail = 0.0;
    for &v in chunks.remainder() {
        tail += f(v);
    }
    hsum16(acc) + tail
}

/// Pairwise sum of 16 lanes: four dependent adds instead of fifteen (the lanes of
/// an accumulator would otherwise be summed one after another).
#[inline(always)]
pub fn hsum16(a: [f32; 16]) -> f32 {
    let mut b = [0f32; 8];
    for i in 0..8 {
        b[i] = a[i] + a[i + 8];
    }
    let mut c = [0f32; 4];
    for i in 0..4 {
        c[i] = b[i] + b[i + 4];
    }
    (c[0] + c[2]) + (c[1] + c[3])
}

/// Dot product with lane-parallel accumulation.
#[inline(always)]
pub fn dot(a: &[f32], b: &[f32]) -> f32 {
    let n = a.len().min(b.len());
    let (a, b) = (&a[..n], &b[..n]);
    let mut acc = [0f32; 16];
    for (x, y) in a.chunks_exact(16).zip(b.chunks_exact(16)) {
        let (x, y) = (&x[..16], &y[..16]);
        for l in 0..16 {
            acc[l] += x[l] * y[l];
        }
    }
    let mut tail = 0.0;
    for i in n / 16 * 16..n {
        tail += a[i] * b[i];
    }
    hsum16(acc) + tail
}

/// Rows whose statistics are finished together.
const LN_GROUP: usize = 16;

/// Rows ahead the AVX-512 version prefetches.
#[cfg(target_arch = "x86_64")]
const LN_PREFETCH: usize = 8;

/// `out` rows = LN(`x` rows), `gamma.len()` columns. Where AVX-512 is present and
/// the width is a multiple of 16, an intrinsics version with the same arithmetic in
/// the same order (the same bits; tested): the compiler turns the portable version's
/// 16-lane sums into pairs of 2-lane adds.
pub fn layer_norm_rows(x: &[f32], out: &mut [f32], gamma: &[f32], beta: &[f32]) {
    #[cfg(target_arch = "x86_64")]
    if gamma.len().is_multiple_of(16) && super::avx512_available() {
        // SAFETY: AVX-512F is present (checked above).
        unsafe { avx512::layer_norm_rows(x, out, gamma, beta) };
        return;
    }
    layer_norm_portable(x, out, gamma, beta);
}

/// Two-pass (mean, then centred variance) per row: stable for large offsets. Rows
/// go in groups of 16: the statistics of a group first, then its 16 inverse standard
/// deviations as one vector (a square root and a divide per row would otherwise be
/// a latency chain per row), then the normalized rows.
#[multiversion(targets(
    "x86_64+avx512f+avx512bw+avx512vl+fma",
    "x86_64+avx2+fma",
    "aarch64+neon"
))]
fn layer_norm_portable(x: &[f32], out: &mut [f32], gamma: &[f32], beta: &[f32]) {
    let d = gamma.len();
    let inv_d = 1.0 / d as f32;
    for (xg, og) in x.chunks(LN_GROUP * d).zip(out.chunks_mut(LN_GROUP * d)) {
        let (mut mean, mut inv) = ([0f32; LN_GROUP], [0f32; LN_GROUP]);
        for (r, xr) in xg.chunks_exact(d).enumerate() {
            let m = lane_sum(xr, |v| v) * inv_d;
            mean[r] = m;
            inv[r] = lane_sum(xr, |v| (v - m) * (v - m)) * inv_d;
        }
        for v in &mut inv {
            *v = 1.0 / (*v + LN_EPS).sqrt();
        }
        let rows = xg.chunks_exact(d).zip(og.chunks_exact_mut(d));
        for ((xr, or), (&mean, &inv)) in rows.zip(mean.iter().zip(&inv)) {
            // Zipped iterators: no bounds checks, so the loop vectorizes.
            for (((o, &x), &g), &b) in or.iter_mut().zip(xr).zip(gamma).zip(beta) {
                *o = (x - mean) * inv * g + b;
            }
        }
    }
}

#[cfg(target_arch = "x86_64")]
pub(crate) mod avx512 {
    use super::{LN_EPS, LN_GROUP, LN_PREFETCH};
    use std::arch::x86_64::*;

    /// `hsum16`'s pairwise order: lanes i + 8, then i + 4, then (0 + 2) + (1 + 3).
    ///
    /// # Safety
    /// The CPU has AVX-512F.
    #[inline]
    #[target_feature(enable = "avx512f")]
    pub fn hsum(v: __m512) -> f32 {
        let b = _mm512_add_ps(v, _mm512_shuffle_f32x4::<0b11_10_11_10>(v, v));
        let b = _mm512_castps512_ps256(b);
        let c = _mm_add_ps(_mm256_castps256_ps128(b), _mm256_extractf128_ps::<1>(b));
        let e = _mm_add_ps(c, _mm_movehl_ps(c, c)); // [c0 + c2, c1 + c3, ..]
        _mm_cvtss_f32(_mm_add_ss(e, _mm_movehdup_ps(e)))
    }

    /// Means and inverse standard deviations of rows g0..g0 + n (n ≤ 16).
    ///
    /// # Safety
    /// Called from code compiled with AVX-512F; `x` holds rows g0..g0 + n of
    /// `d` (a multiple of 16) values.
    #[inline(always)]
    unsafe fn group_stats(
        x: &[f32],
        g0: usize,
        n: usize,
        d: usize,
    ) -> ([f32; LN_GROUP], [f32; LN_GROUP]) {
        let inv_d = 1.0 / d as f32;
        let load = |s: &[f32], i: usize| _mm512_loadu_ps(s[i..i + 16].as_ptr());
        let (mut mean, mut inv) = ([0f32; LN_GROUP], [0f32; LN_GROUP]);
        // Four rows at a time: their sums are independent chains, interleaved
        // here so that they overlap (one row's chain is ~90 cycles of latency).
        let mut r = 0;
        while r < n {
            let w = 4.min(n - r);
            // Rows arrive from memory (first touch of a token tile): ask early.
            let ahead = (g0 + r + LN_PREFETCH) * d;
            if let Some(next) = x.get(ahead..(ahead + 4 * d).min(x.len())) {
                crate::kernels::prefetch(next);
            }
            let row = |i: usize| &x[(g0 + r + i) * d..(g0 + r + i + 1) * d];
            let mut acc = [_mm512_setzero_ps(); 4];
            for c in (0..d).step_by(16) {
                for i in 0..w {
                    acc[i] = _mm512_add_ps(acc[i], load(row(i), c));
                }
            }
            let mut mv = [_mm512_setzero_ps(); 4];
            for i in 0..w {
                mean[r + i] = (hsum(acc[i]) + 0.0) * inv_d;
                mv[i] = _mm512_set1_ps(mean[r + i]);
                acc[i] = _mm512_setzero_ps();
            }
            for c in (0..d).step_by(16) {
                for i in 0..w {
                    let t = _mm512_sub_ps(load(row(i), c), mv[i]);
                    acc[i] = _mm512_add_ps(acc[i], _mm512_mul_ps(t, t));
                }
            }
            for i in 0..w {
                inv[r + i] = (hsum(acc[i]) + 0.0) * inv_d;
            }
            r += w;
        }
        for v in &mut inv {
            *v = 1.0 / (*v + LN_EPS).sqrt();
        }
        (mean, inv)
    }

    /// `(x − mean)·inv·γ + β` for the 16 columns at c of row `xr`.
    ///
    /// # Safety
    /// The CPU has AVX-512 F; `c + 16` ≤ the lengths of `xr`, `g` and `b`.
    #[inline(always)]
    unsafe fn normalized(
        xr: &[f32],
        c: usize,
        mv: __m512,
        iv: __m512,
        g: &[f32],
        b: &[f32],
    ) -> __m512 {
        let load = |s: &[f32], i: usize| _mm512_loadu_ps(s[i..i + 16].as_ptr());
        let t = _mm512_mul_ps(_mm512_sub_ps(load(xr, c), mv), iv);
        _mm512_add_ps(_mm512_mul_ps(t, load(g, c)), load(b, c))
    }

    /// An output row type of the LayerNorm kernels.
    trait NormalizedRow: Sized {
        /// Columns written per step.
        const STEP: usize;
        /// Writes columns c..c + STEP of `or` from row `xr`.
        ///
        /// # Safety
        /// Called from code compiled with the instruction sets the type needs.
        unsafe fn write(
            or: &mut [Self],
            xr: &[f32],
            c: usize,
            m: __m512,
            i: __m512,
            g: &[f32],
            b: &[f32],
        );
    }

    impl NormalizedRow for f32 {
        const STEP: usize = 16;
        #[inline(always)]
        unsafe fn write(
            or: &mut [f32],
            xr: &[f32],
            c: usize,
            m: __m512,
            i: __m512,
            g: &[f32],
            b: &[f32],
        ) {
            _mm512_storeu_ps(or[c..c + 16].as_mut_ptr(), normalized(xr, c, m, i, g, b));
        }
    }

    /// bf16 bits (nearest even), the input of a bf16 matmul.
    impl NormalizedRow for u16 {
        const STEP: usize = 32;
        #[inline(always)]
        unsafe fn write(
            or: &mut [u16],
            xr: &[f32],
            c: usize,
            m: __m512,
            i: __m512,
            g: &[f32],
            b: &[f32],
        ) {
            let lo = normalized(xr, c, m, i, g, b);
            let hi = normalized(xr, c + 16, m, i, g, b);
            let v: __m512i = std::mem::transmute(_mm512_cvtne2ps_pbh(hi, lo));
            _mm512_storeu_si512(or[c..c + 32].as_mut_ptr().cast(), v);
        }
    }

    /// Groups of 16 rows: statistics, then the normalized rows.
    ///
    /// # Safety
    /// The CPU has AVX-512 F (and BF16 for `u16` rows); the row width is a multiple of
    /// `T::STEP` and `x`, `out`, `gamma`, `beta` agree on it (the safe caller checks).
    #[inline(always)]
    unsafe fn layer_norm_into<T: NormalizedRow>(
        x: &[f32],
        out: &mut [T],
        gamma: &[f32],
        beta: &[f32],
    ) {
        let d = gamma.len();
        let rows = x.len().min(out.len()) / d;
        for g0 in (0..rows).step_by(LN_GROUP) {
            let n = LN_GROUP.min(rows - g0);
            let (mean, inv) = group_stats(x, g0, n, d);
            for r in 0..n {
                let (xr, or) = (
                    &x[(g0 + r) * d..(g0 + r + 1) * d],
                    &mut out[(g0 + r) * d..(g0 + r + 1) * d],
                );
                let (mv, iv) = (_mm512_set1_ps(mean[r]), _mm512_set1_ps(inv[r]));
                for c in (0..d).step_by(T::STEP) {
                    T::write(or, xr, c, mv, iv, gamma, beta);
                }
            }
        }
    }

    /// # Safety
    /// The CPU has AVX-512F; `gamma.len()` is a multiple of 16.
    #[target_feature(enable = "avx512f")]
    pub unsafe fn layer_norm_rows(x: &[f32], out: &mut [f32], gamma: &[f32], beta: &[f32]) {
        layer_norm_into(x, out, gamma, beta);
    }

    /// [`layer_norm_rows`] with the rows written as bf16 (nearest even), the input
    /// of a bf16 matmul: the bits of the f32 rows rounded by the matmul.
    ///
    /// # Safety
    /// The CPU has AVX-512F and AVX-512 BF16; `gamma.len()` is a multiple of 32.
    #[target_feature(enable = "avx512f,avx512bf16")]
    pub unsafe fn layer_norm_rows_bf16(x: &[f32], out: &mut [u16], gamma: &[f32], beta: &[f32]) {
        layer_norm_into(x, out, gamma, beta);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The AVX-512 version computes the portable version's bits.
    #[test]
    #[cfg_attr(not(hdvpd_host_avx512), ignore = "needs AVX-512 (this CPU lacks it)")]
    fn simd_layer_norm_gives_the_portable_bits() {
        assert!(
            crate::kernels::avx512_available(),
            "the CPU has AVX-512 but the runtime does not use it"
        );
        let mut rng = crate::rng::SplitMix64::new(7);
        let mut normal = || (rng.next_f64() * 2.0 - 1.0) as f32 * 1.7;
        for (d, rows) in [(16, 3), (64, 37), (48, 16), (128, 1)] {
            let x: Vec<f32> = (0..rows * d).map(|_| normal() * 3.0 + 5.0).collect();
            let g: Vec<f32> = (0..d).map(|_| normal()).collect();
            let b: Vec<f32> = (0..d).map(|_| normal()).collect();
            let (mut fast, mut slow) = (vec![0f32; rows * d], vec![0f32; rows * d]);
            layer_norm_rows(&x, &mut fast, &g, &b);
            layer_norm_portable(&x, &mut slow, &g, &b);
            let same = fast
                .iter()
                .zip(&slow)
                .all(|(a, b)| a.to_bits() == b.to_bits());
            assert!(same, "d {d}: AVX-512 and portable LayerNorm differ");
        }
    }

    /// Straight to bf16 = the f32 rows rounded as the AMX matmul rounds its input.
    #[test]
    #[cfg_attr(
        not(hdvpd_host_amx_bf16),
        ignore = "needs AMX-BF16 (this CPU lacks it)"
    )]
    fn layer_norm_to_bf16_gives_the_rounded_f32_bits() {
        let mut rng = crate::rng::SplitMix64::new(8);
        let mut normal = || (rng.next_f64() * 2.0 - 1.0) as f32 * 1.3;
        for (d, rows) in [(32, 5), (64, 37), (128, 17)] {
            let x: Vec<f32> = (0..rows * d).map(|_| normal() * 2.0 - 1.0).collect();
            let g: Vec<f32> = (0..d).map(|_| normal()).collect();
            let b: Vec<f32> = (0..d).map(|_| normal()).collect();
            let ln = LayerNorm::new(&g, &b);
            let mut rows16 = vec![0u16; rows * d];
            assert!(
                ln.forward_bf16(&x, &mut rows16),
                "the CPU has AMX-BF16 but the bf16 LayerNorm path did not run"
            );
            let mut f = vec![0f32; rows * d];
            ln.forward(&x, &mut f);
            let want: Vec<u16> = f.iter().map(|&v| crate::kernels::amx::to_bf16(v)).collect();
            assert_eq!(rows16, want, "d {d}");
        }
    }
}
