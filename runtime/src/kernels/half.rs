//! Native half-precision (IEEE fp16) elementwise kernels on AVX512-FP16 (Sapphire
//! Rapids and later): 32 lanes per vector instead of 16, so a GELU costs about half
//! as many instructions. They run only beside bf16 matmuls (`MatmulPrecision::Bf16`),
//! whose operands are already rounded to bf16 (relative 2⁻⁹, 8× coarser than fp16's
//! 2⁻¹²); the f32 path never uses them. Accuracy is stated and tested against the
//! f64 reference (docs/model.md, "Matmul arithmetic").
//!
//! GELU in fp16: `x·σ(s)`, `s = 2y`, with `σ` from `e = 2^(−|s|·log₂e) ≤ 1`
//! (no overflow at any input: `σ(s) = 1/(1+e)` for s ≥ 0, `e/(1+e)` below), 2^t by
//! `vrndscaleph`, a degree-3 polynomial on [−½, ½] (relative 1.9e-4 with fp16
//! coefficients) and `vscalefph`, 1/(1+e) by `vrcpph`.

/// Whether the fp16 kernels run: the CPU has AVX512-FP16 (with the AVX-512 subsets
/// of [`super::avx512_available`]) and the active [`super::KernelChoice`] allows
/// AVX-512 and has `fp16` on.
pub fn available() -> bool {
    super::KernelChoice::active().fp16 && super::avx512_available() && detected()
}

fn detected() -> bool {
    static DETECTED: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *DETECTED.get_or_init(|| {
        #[cfg(target_arch = "x86_64")]
        {
            std::arch::is_x86_feature_detected!("avx512fp16")
        }
        #[cfg(not(target_arch = "x86_64"))]
        {
            false
        }
    })
}

/// fp16 bits of `x` (round to nearest even), for constants and weight copies.
pub const fn to_bits(x: f32) -> u16 {
    half::f16::from_f32_const(x).to_bits()
}

/// `out[i] = gelu(out[i] + bias[i % bias.len()])` with the GELU in fp16 (inputs and
/// outputs f32). False (nothing done) where the kernel does not run here or the row
/// width is not a multiple of 32.
pub fn bias_gelu(out: &mut [f32], bias: &[f32]) -> bool {
    #[cfg(target_arch = "x86_64")]
    if available() && bias.len().is_multiple_of(32) {
        // SAFETY: the CPU has AVX512-FP16 (checked); rows are multiples of 32.
        unsafe { avx512fp16::bias_gelu(out, bias) };
        return true;
    }
    let _ = (out, bias);
    false
}

/// `dst[r, c] = bf16(gelu(src[r, c] + bias[c]))`, the GELU in fp16, for the next
/// bf16 matmul's input rows (`bias.len()` wide, a multiple of 32): the same bits as
/// [`bias_gelu`] followed by the matmul's own f32 → bf16 rounding (nearest even),
/// without the f32 round trip. False (nothing done) where the kernel does not run
/// here (needs AVX512-BF16 too) or the width is not a multiple of 32.
pub fn bias_gelu_to_bf16(src: &[f32], bias: &[f32], dst: &mut [u16]) -> bool {
    #[cfg(target_arch = "x86_64")]
    if available() && bias.len().is_multiple_of(32) && bf16_detected() {
        assert!(dst.len() >= src.len());
        // SAFETY: the CPU has AVX512-FP16 and AVX512-BF16 (checked); widths as above.
        unsafe { avx512fp16::bias_gelu_to_bf16(src, bias, dst) };
        return true;
    }
    let _ = (src, bias, dst);
    false
}

#[cfg(target_arch = "x86_64")]
fn bf16_detected() -> bool {
    static DETECTED: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *DETECTED.get_or_init(|| std::arch::is_x86_feature_detected!("avx512bf16"))
}

#[cfg(target_arch = "x86_64")]
pub(crate) mod avx512fp16 {
    use std::arch::x86_64::*;

    /// A vector of 32 copies of the fp16 value nearest `X` (folded at compile time).
    #[inline]
    #[target_feature(enable = "avx512fp16,avx512f,avx512bw")]
    fn splat<const BITS: u16>() -> __m512h {
        _mm512_castsi512_ph(_mm512_set1_epi16(BITS as i16))
    }

    /// fp16 bits of the constants of [`gelu_ph`].
    mod c {
        use super::super::to_bits;
        const C2: f32 = 2.0 * 0.797_884_6; // 2·√(2/π)
        pub const C2_CUBIC: u16 = to_bits(C2 * 0.044_715);
        pub const C2_BITS: u16 = to_bits(C2);
        pub const NEG_LOG2E: u16 = to_bits(-std::f32::consts::LOG2_E);
        pub const FLOOR: u16 = to_bits(-32.0);
        pub const LOWEST: u16 = to_bits(-65504.0);
        pub const ONE: u16 = to_bits(1.0);
        /// 2^f on [−½, ½], degree 3 (Chebyshev nodes), highest power first.
        pub const P: [u16; 4] = [
            to_bits(0.055_838_28),
            to_bits(0.242_639_48),
            to_bits(0.693_136_7),
            to_bits(0.999_924_56),
        ];
    }

    /// 32 fp16 lanes from 32 f32 values (nearest even).
    ///
    /// # Safety
    /// The CPU has AVX512-FP16; `p` points to 32 readable f32.
    #[inline]
    #[target_feature(enable = "avx512fp16,avx512f,avx512bw,avx512dq")]
    pub unsafe fn load_f32x32(p: *const f32) -> __m512h {
        pack_ph(_mm512_loadu_ps(p), _mm512_loadu_ps(p.add(16)))
    }

    /// 32 fp16 lanes of `a[i] + b[i]` (sums in f32, then nearest even).
    ///
    /// # Safety
    /// The CPU has AVX512-FP16; `a` and `b` point to 32 readable f32.
    #[inline]
    #[target_feature(enable = "avx512fp16,avx512f,avx512bw,avx512dq")]
    unsafe fn sum_to_ph(a: *const f32, b: *const f32) -> __m512h {
        let lo = _mm512_add_ps(_mm512_loadu_ps(a), _mm512_loadu_ps(b));
        let hi = _mm512_add_ps(_mm512_loadu_ps(a.add(16)), _mm512_loadu_ps(b.add(16)));
        pack_ph(lo, hi)
    }

    /// Lanes 0–15 from `lo`, 16–31 from `hi`, in fp16 (nearest even).
    #[inline]
    #[target_feature(enable = "avx512fp16,avx512f,avx512bw,avx512dq")]
    fn pack_ph(lo: __m512, hi: __m512) -> __m512h {
        let lo = _mm512_castsi256_si512(_mm256_castph_si256(_mm512_cvtxps_ph(lo)));
        let hi = _mm256_castph_si256(_mm512_cvtxps_ph(hi));
        _mm512_castsi512_ph(_mm512_inserti64x4::<1>(lo, hi))
    }

    /// The 32 lanes of `v` as f32 at `p`.
    ///
    /// # Safety
    /// The CPU has AVX512-FP16; `p` points to 32 writable f32.
    #[inline]
    #[target_feature(enable = "avx512fp16,avx512f,avx512bw,avx512dq")]
    pub unsafe fn store_f32x32(p: *mut f32, v: __m512h) {
        let (lo, hi) = halves(v);
        _mm512_storeu_ps(p, lo);
        _mm512_storeu_ps(p.add(16), hi);
    }

    /// `out_r = fp16 bits of (rows_r + x_r·W)` for each row (`W` `[3, D]`, D a
    /// multiple of 32), row r of `out` at `r·stride`: the NA's per-point edge term,
    /// finished and converted in one pass. With `stream`, rows of `out` on a cache
    /// line are stored non-temporally (they are gathered only after the whole pass; a
    /// normal store first reads each line in); the caller fences
    /// ([`crate::kernels::stream_fence`]) before others read them. Same bits as
    /// `add_xw_rows` then [`super::to_bits`] of each value.
    ///
    /// # Safety
    /// The CPU has AVX512-FP16; `stride ≥ D`; `out` holds `(rows − 1)·stride + D`
    /// values, `x` one position per row.
    #[target_feature(enable = "avx512fp16,avx512f,avx512bw,avx512dq,avx512vl")]
    pub unsafe fn add_xw_to_bits(
        rows: &[f32],
        x: &[[f32; 3]],
        w: &[f32],
        out: &mut [u16],
        stride: usize,
        stream: bool,
    ) {
        let d = w.len() / 3;
        let n = rows.len() / d;
        debug_assert!(d.is_multiple_of(32) && stride >= d);
        debug_assert!(n == 0 || out.len() >= (n - 1) * stride + d);
        let (w0, w1, w2) = (w.as_ptr(), w.as_ptr().add(d), w.as_ptr().add(2 * d));
        for (r, (row, p)) in rows.chunks_exact(d).zip(x).enumerate() {
            let (a, b, c) = (
                _mm512_set1_ps(p[0]),
                _mm512_set1_ps(p[1]),
                _mm512_set1_ps(p[2]),
            );
            let dst = out.as_mut_ptr().add(r * stride);
            let aligned = (dst as usize).is_multiple_of(64) && stream;
            for c0 in (0..d).step_by(32) {
                let half = |o: usize| {
                    // row + ((x₀w₀ + x₁w₁) + x₂w₂), unfused: add_xw's arithmetic.
                    let term =
                        |s: __m512, w: *const f32| _mm512_mul_ps(s, _mm512_loadu_ps(w.add(o)));
                    let xw = _mm512_add_ps(_mm512_add_ps(term(a, w0), term(b, w1)), term(c, w2));
                    let v = _mm512_add_ps(_mm512_loadu_ps(row.as_ptr().add(o)), xw);
                    _mm256_castph_si256(_mm512_cvtxps_ph(v))
                };
                store_halves(dst.add(c0), half(c0), half(c0 + 16), aligned);
            }
        }
    }

    /// Stores two 16-lane fp16 halves as 32 values at `dst`, non-temporally where
    /// `stream` (then `dst` is on a line).
    ///
    /// # Safety
    /// The CPU has AVX512-FP16 (and F/BW/DQ/VL); `dst` is valid for 32 writes (and
    /// 64-byte aligned where `stream`).
    #[inline]
    #[target_feature(enable = "avx512fp16,avx512f,avx512bw,avx512dq,avx512vl")]
    unsafe fn store_halves(dst: *mut u16, lo: __m256i, hi: __m256i, stream: bool) {
        let v = _mm512_inserti64x4::<1>(_mm512_castsi256_si512(lo), hi);
        if stream {
            _mm512_stream_si512(dst.cast(), v);
        } else {
            _mm512_storeu_si512(dst.cast(), v);
        }
    }

    /// `out_r = fp16 bits of src_r` (rows of `width` values), each row zero-padded to
    /// a multiple of 32 values, row r of `out` at `r·stride`: a gather copy of the
    /// NA's input rows (half the lines of f32). `stream` as in [`add_xw_to_bits`].
    ///
    /// # Safety
    /// The CPU has AVX512-FP16; `stride ≥ width` rounded up to 32; `out` holds
    /// `(rows − 1)·stride` + that many values.
    #[target_feature(enable = "avx512fp16,avx512f,avx512bw,avx512dq,avx512vl")]
    pub unsafe fn rows_to_bits(
        src: &[f32],
        width: usize,
        out: &mut [u16],
        stride: usize,
        stream: bool,
    ) {
        let padded = width.div_ceil(32) * 32;
        let n = src.len() / width;
        debug_assert!(stride >= padded);
        debug_assert!(n == 0 || out.len() >= (n - 1) * stride + padded);
        for (r, row) in src.chunks_exact(width).enumerate() {
            let dst = out.as_mut_ptr().add(r * stride);
            let aligned = (dst as usize).is_multiple_of(64) && stream;
            for c0 in (0..padded).step_by(32) {
                let half = |o: usize| {
                    let lanes = ((1u32 << width.saturating_sub(o).min(16)) - 1) as u16;
                    let v = _mm512_maskz_loadu_ps(lanes, row.as_ptr().wrapping_add(o));
                    _mm256_castph_si256(_mm512_cvtxps_ph(v))
                };
                store_halves(dst.add(c0), half(c0), half(c0 + 16), aligned);
            }
        }
    }

    /// Lanes 0–15 and 16–31 of `v` as f32.
    ///
    /// # Safety
    /// The CPU has AVX512-FP16.
    #[inline]
    #[target_feature(enable = "avx512fp16,avx512f,avx512bw,avx512dq")]
    pub fn halves(v: __m512h) -> (__m512, __m512) {
        let bits = _mm512_castph_si512(v);
        let lo = _mm256_castsi256_ph(_mm512_castsi512_si256(bits));
        let hi = _mm256_castsi256_ph(_mm512_extracti64x4_epi64::<1>(bits));
        (_mm512_cvtxph_ps(lo), _mm512_cvtxph_ps(hi))
    }

    /// GELU (tanh form) of 32 fp16 lanes; see the module comment. Finite for every
    /// finite input, +∞ → +∞, −∞ → −0, NaN stays NaN.
    ///
    /// # Safety
    /// The CPU has AVX512-FP16.
    #[inline]
    #[target_feature(enable = "avx512fp16,avx512f,avx512bw")]
    pub fn gelu_ph(x: __m512h) -> __m512h {
        // −∞ would give −∞·0 below; the clamp keeps NaN (max returns its 2nd operand).
        let x = _mm512_max_ph(splat::<{ c::LOWEST }>(), x);
        let x2 = _mm512_mul_ph(x, x);
        // s = 2y = x·(C2 + C2·0.044715·x²), C2 = 2·√(2/π)
        let q = _mm512_fmadd_ph(x2, splat::<{ c::C2_CUBIC }>(), splat::<{ c::C2_BITS }>());
        let s = _mm512_mul_ph(x, q);
        let abs = _mm512_castsi512_ph(_mm512_and_si512(
            _mm512_castph_si512(s),
            _mm512_set1_epi16(0x7FFF),
        ));
        // t = −|s|·log₂e, floored at −32 (2⁻³² underflows to 0; −∞ would give NaN).
        let t = _mm512_max_ph(
            splat::<{ c::FLOOR }>(),
            _mm512_mul_ph(abs, splat::<{ c::NEG_LOG2E }>()),
        );
        let n = _mm512_roundscale_ph::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(t);
        let f = _mm512_sub_ph(t, n); // exact, in [−½, ½]
        let p = _mm512_fmadd_ph(splat::<{ c::P[0] }>(), f, splat::<{ c::P[1] }>());
        let p = _mm512_fmadd_ph(p, f, splat::<{ c::P[2] }>());
        let p = _mm512_fmadd_ph(p, f, splat::<{ c::P[3] }>());
        let e = _mm512_scalef_ph(p, n); // 2^t = e^{−|s|}
        let g = _mm512_mul_ph(x, _mm512_rcp_ph(_mm512_add_ph(e, splat::<{ c::ONE }>())));
        let negative = _mm512_cmp_ph_mask::<_CMP_LT_OQ>(s, _mm512_setzero_ph());
        _mm512_mask_mul_ph(g, negative, g, e)
    }

    /// [`super::bias_gelu_to_bf16`].
    ///
    /// # Safety
    /// The CPU has AVX512-FP16 and AVX512-BF16; `bias.len()` is a multiple of 32;
    /// `dst` is at least as long as `src`.
    #[target_feature(enable = "avx512fp16,avx512f,avx512bw,avx512dq,avx512bf16")]
    pub unsafe fn bias_gelu_to_bf16(src: &[f32], bias: &[f32], dst: &mut [u16]) {
        let d = bias.len();
        for (row, out) in src.chunks_exact(d).zip(dst.chunks_exact_mut(d)) {
            for c in (0..d).step_by(32) {
                let v = sum_to_ph(row[c..c + 32].as_ptr(), bias[c..c + 32].as_ptr());
                let (glo, ghi) = halves(gelu_ph(v));
                let packed: __m512i = std::mem::transmute(_mm512_cvtne2ps_pbh(ghi, glo));
                _mm512_storeu_si512(out[c..c + 32].as_mut_ptr().cast(), packed);
            }
        }
    }

    /// `out[i] = gelu(out[i] + bias[i % bias.len()])`, the GELU in fp16.
    ///
    /// # Safety
    /// The CPU has AVX512-FP16; `bias.len()` is a multiple of 32.
    #[target_feature(enable = "avx512fp16,avx512f,avx512bw,avx512dq")]
    pub unsafe fn bias_gelu(out: &mut [f32], bias: &[f32]) {
        let d = bias.len();
        for row in out.chunks_exact_mut(d) {
            for c in (0..d).step_by(32) {
                let o = row[c..c + 32].as_mut_ptr();
                store_f32x32(o, gelu_ph(sum_to_ph(o, bias[c..c + 32].as_ptr())));
            }
        }
    }
}

#[cfg(all(test, target_arch = "x86_64"))]
mod tests {
    use super::*;

    /// fp16 GELU vs the f64 reference of the fp16-rounded input, error normalized by
    /// (1 + |gelu|): stated bound 2e-3 (fp16 carries 2⁻¹¹ ≈ 4.9e-4 per rounding).
    #[test]
    #[cfg_attr(
        not(hdvpd_host_avx512fp16),
        ignore = "needs AVX512-FP16 (this CPU lacks it)"
    )]
    fn fp16_gelu_within_bound() {
        assert!(
            available(),
            "the CPU has AVX512-FP16 but the runtime does not use it"
        );
        let mut worst = 0f64;
        let mut inputs: Vec<f32> = (-40000..40000).map(|i| i as f32 * 2.5e-4).collect();
        inputs.extend((-3000..3000).map(|i| i as f32 * 0.05));
        inputs.extend([65504.0, -65504.0, 1e4, -1e4, 0.0, -0.0, 30.0, -30.0]);
        inputs.resize(inputs.len().div_ceil(32) * 32, 0.0);
        let mut out = inputs.clone();
        assert!(bias_gelu(&mut out, &[0.0; 32]));
        for (&x, &g) in inputs.iter().zip(&out) {
            let xr = half::f16::from_f32(x).to_f64();
            let want = crate::reference::gelu(xr);
            let err = (g as f64 - want).abs() / (1.0 + want.abs());
            assert!(g.is_finite(), "gelu({x}) = {g}");
            worst = worst.max(err);
        }
        eprintln!("fp16 GELU worst normalized error {worst:.2e}");
        assert!(worst < 2e-3, "fp16 gelu err {worst}");
        let mut inf = [f32::INFINITY, f32::NEG_INFINITY, f32::NAN, 1.0].repeat(8);
        assert!(bias_gelu(&mut inf, &[0.0; 32]));
        assert_eq!(inf[0], f32::INFINITY);
        assert_eq!(inf[1], 0.0);
        assert!(inf[2].is_nan());
    }

    /// Straight to bf16 = the f32 round trip then the AMX input rounding, bit for bit.
    #[test]
    #[cfg_attr(
        not(all(hdvpd_host_avx512fp16, hdvpd_host_avx512bf16)),
        ignore = "needs AVX512-FP16 and AVX512-BF16 (this CPU lacks them)"
    )]
    fn bias_gelu_to_bf16_gives_the_round_trip_bits() {
        assert!(
            available() && bf16_detected(),
            "the CPU has AVX512-FP16 and AVX512-BF16 but the runtime does not use them"
        );
        let bias: Vec<f32> = (0..64).map(|i| (i as f32 - 20.0) * 0.07).collect();
        let x: Vec<f32> = (0..64 * 9)
            .map(|i| ((i * 53) % 211) as f32 * 0.04 - 4.0)
            .collect();
        let mut f32_path = x.clone();
        assert!(bias_gelu(&mut f32_path, &bias));
        let want: Vec<u16> = f32_path
            .iter()
            .map(|&v| crate::kernels::amx::to_bf16(v))
            .collect();
        let mut got = vec![0u16; x.len()];
        assert!(bias_gelu_to_bf16(&x, &bias, &mut got));
        assert_eq!(got, want);
    }

    #[test]
    #[cfg_attr(
        not(hdvpd_host_avx512fp16),
        ignore = "needs AVX512-FP16 (this CPU lacks it)"
    )]
    fn fp16_bias_gelu_adds_the_bias_per_column() {
        assert!(
            available(),
            "the CPU has AVX512-FP16 but the runtime does not use it"
        );
        let bias: Vec<f32> = (0..64).map(|i| (i as f32 - 32.0) * 0.1).collect();
        let x: Vec<f32> = (0..64 * 5)
            .map(|i| ((i * 37) % 101) as f32 * 0.03 - 1.5)
            .collect();
        let mut out = x.clone();
        assert!(bias_gelu(&mut out, &bias));
        for (i, (&o, &v)) in out.iter().zip(&x).enumerate() {
            let want = crate::reference::gelu((v + bias[i % 64]) as f64);
            assert!(
                (o as f64 - want).abs() < 2e-3 * (1.0 + want.abs()),
                "{i}: {o} vs {want}"
            );
        }
        assert!(
            !bias_gelu(&mut out[..48], &bias[..16]),
            "rows of 16 are refused"
        );
    }
}
