//! Activations and fast transcendental functions (vectorizable, branch-free).

use multiversion::multiversion;

/// The activation fused after a linear layer's bias.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Activation {
    /// Identity.
    None,
    /// `max(x, 0)`.
    Relu,
    /// tanh approximation (docs/model.md §4).
    Gelu,
}

/// e^x for f32, |rel err| < 5e-7 on [-87, 88]; clamps outside. Branch-free and
/// free of float→int casts and `round` (which lower to scalar code), so loops over
/// it vectorize: x = n·ln2 + r with n rounded by the 1.5·2²³ trick, e^r by a
/// degree-6 polynomial, 2^n by integer exponent bits.
#[inline(always)]
pub fn fast_exp(x: f32) -> f32 {
    const SHIFT: f32 = 12_582_912.0; // 1.5·2²³: adding it rounds to an integer
    let x = x.clamp(-87.0, 88.0);
    let t = x * std::f32::consts::LOG2_E + SHIFT;
    let n = t - SHIFT;
    // Cody–Waite split of ln 2 keeps r accurate.
    let r = x - n * 0.693_145_75 - n * 1.428_606_8e-6;
    let p = 1.0
        + r * (1.0
            + r * (0.5
                + r * (0.166_666_67
                    + r * (0.041_666_668 + r * (0.008_333_334 + r * 0.001_388_889)))));
    // t's low mantissa bits hold n (two's complement): 2^n = (n + 127) << 23.
    let bits = t.to_bits().wrapping_sub(0x4B40_0000).wrapping_add(127) << 23;
    p * f32::from_bits(bits)
}

/// tanh via exp: 1 − 2/(e^{2x}+1); exact limits at ±∞.
#[inline(always)]
pub fn fast_tanh(x: f32) -> f32 {
    1.0 - 2.0 / (fast_exp(2.0 * x) + 1.0)
}

/// GELU, tanh approximation: ½x(1 + tanh(y)), y = √(2/π)(x + 0.044715x³),
/// evaluated as x·σ(2y) = x / (1 + e^{−2y}) (the same function, one exp, one divide).
#[inline(always)]
pub fn gelu(x: f32) -> f32 {
    const C2: f32 = 2.0 * 0.797_884_6; // 2·√(2/π)
    x / (1.0 + fast_exp(-C2 * (x + 0.044_715 * x * x * x)))
}

/// `out[i] = act(out[i] + bias[i % bias.len()])` over rows of `bias.len()` values.
/// GELU rows of a multiple of 16 go to the AVX-512 kernel where the CPU has it, rows
/// of a multiple of 8 to the AVX2 + FMA one.
pub fn bias_activation(out: &mut [f32], bias: &[f32], act: Activation) {
    #[cfg(target_arch = "x86_64")]
    if act == Activation::Gelu {
        if bias.len().is_multiple_of(16) && super::avx512_available() {
            // SAFETY: the CPU has AVX-512 (checked).
            unsafe { avx512::bias_gelu(out, bias) };
            return;
        }
        if bias.len().is_multiple_of(8) && super::avx2_fma_available() {
            // SAFETY: the CPU has AVX2 and FMA (checked).
            unsafe { avx2::bias_gelu(out, bias) };
            return;
        }
    }
    bias_activation_portable(out, bias, act);
}

#[multiversion(targets(
    "x86_64+avx512f+avx512bw+avx512vl+fma",
    "x86_64+avx2+fma",
    "aarch64+neon"
))]
fn bias_activation_portable(out: &mut [f32], bias: &[f32], act: Activation) {
    let n = bias.len();
    for row in out.chunks_exact_mut(n) {
        match act {
            Activation::None => row.iter_mut().zip(bias).for_each(|(o, b)| *o += b),
            Activation::Relu => row
                .iter_mut()
                .zip(bias)
                .for_each(|(o, b)| *o = (*o + b).max(0.0)),
            Activation::Gelu => row
                .iter_mut()
                .zip(bias)
                .for_each(|(o, b)| *o = gelu(*o + b)),
        }
    }
}

/// `out[i] = gelu(out[i])` in place.
#[multiversion(targets(
    "x86_64+avx512f+avx512bw+avx512vl+fma",
    "x86_64+avx2+fma",
    "aarch64+neon"
))]
fn gelu_in_place_portable(out: &mut [f32]) {
    out.iter_mut().for_each(|o| *o = gelu(*o));
}

/// `out[i] = gelu(out[i])` in place, by the AVX2 + FMA kernel where the CPU has it
/// and not AVX-512 (whose portable build already runs 16 lanes with FMA).
pub fn gelu_in_place(out: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    if !super::avx512_available() && super::avx2_fma_available() {
        // SAFETY: the CPU has AVX2 and FMA (checked).
        unsafe { avx2::gelu_in_place(out) };
        return;
    }
    gelu_in_place_portable(out);
}

/// GELU on 16 lanes: the tanh form as `x·σ(2y)`, e^x by the same reduction and
/// polynomial as [`fast_exp`] (fused multiply-adds), and 1/(1 + e) by `vrcp14ps`
/// and one Newton step instead of a divide (a vector divide costs about as much as
/// the rest of the function). Within 5e-7 of the f64 reference like [`gelu`]
/// (tested), not bit-equal to it.
#[cfg(target_arch = "x86_64")]
pub(crate) mod avx512 {
    use std::arch::x86_64::*;

    /// # Safety
    /// The CPU has AVX-512F and FMA.
    #[inline]
    #[target_feature(enable = "avx512f,fma")]
    pub fn exp_ps(x: __m512) -> __m512 {
        let x = _mm512_min_ps(
            _mm512_set1_ps(88.0),
            _mm512_max_ps(_mm512_set1_ps(-87.0), x),
        );
        // n = round(x·log₂e) and p·2ⁿ by `vrndscaleps` and `vscalefps`: two
        // instructions where the bit tricks of `fast_exp` take five.
        let n = _mm512_roundscale_ps::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(
            _mm512_mul_ps(x, _mm512_set1_ps(std::f32::consts::LOG2_E)),
        );
        let r = _mm512_fnmadd_ps(n, _mm512_set1_ps(0.693_145_75), x);
        let r = _mm512_fnmadd_ps(n, _mm512_set1_ps(1.428_606_8e-6), r);
        let mut p = _mm512_set1_ps(0.001_388_889);
        for c in [0.008_333_334, 0.041_666_668, 0.166_666_67, 0.5, 1.0, 1.0] {
            p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(c));
        }
        _mm512_scalef_ps(p, n)
    }

    /// # Safety
    /// The CPU has AVX-512F and FMA.
    #[inline]
    #[target_feature(enable = "avx512f,fma")]
    pub fn gelu_ps(x: __m512) -> __m512 {
        const C2: f32 = 2.0 * 0.797_884_6;
        let x3 = _mm512_mul_ps(_mm512_mul_ps(x, x), x);
        let inner = _mm512_fmadd_ps(_mm512_set1_ps(0.044_715), x3, x);
        let e = exp_ps(_mm512_mul_ps(_mm512_set1_ps(-C2), inner));
        let den = _mm512_add_ps(_mm512_set1_ps(1.0), e);
        let r = _mm512_rcp14_ps(den);
        let r = _mm512_fmadd_ps(r, _mm512_fnmadd_ps(den, r, _mm512_set1_ps(1.0)), r);
        _mm512_mul_ps(x, r)
    }

    /// `out[i] = gelu(out[i] + bias[i % bias.len()])`.
    ///
    /// # Safety
    /// The CPU has AVX-512F; `bias.len()` is a multiple of 16.
    #[target_feature(enable = "avx512f,fma")]
    pub unsafe fn bias_gelu(out: &mut [f32], bias: &[f32]) {
        let d = bias.len();
        for row in out.chunks_exact_mut(d) {
            for c in (0..d).step_by(16) {
                let o = row[c..c + 16].as_mut_ptr();
                let v = _mm512_add_ps(_mm512_loadu_ps(o), _mm512_loadu_ps(bias[c..].as_ptr()));
                _mm512_storeu_ps(o, gelu_ps(v));
            }
        }
    }
}

/// GELU on 8 lanes for CPUs with AVX2 + FMA but no AVX-512: the same function as
/// [`avx512::gelu_ps`] (x·σ(2y); e^x by [`fast_exp`]'s reduction and polynomial with
/// fused multiply-adds, 2ⁿ by exponent bits; 1/(1 + e) by `vrcpps` and one Newton
/// step: the divide took half the portable loop's time). Within 5e-7 of the f64
/// reference (tested), not bit-equal to [`gelu`].
#[cfg(target_arch = "x86_64")]
pub(crate) mod avx2 {
    use std::arch::x86_64::*;

    /// e^x, clamped to [-87, 88] as [`super::fast_exp`].
    ///
    /// # Safety
    /// The CPU has AVX2 and FMA.
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    pub fn exp_ps(x: __m256) -> __m256 {
        let x = _mm256_min_ps(
            _mm256_set1_ps(88.0),
            _mm256_max_ps(_mm256_set1_ps(-87.0), x),
        );
        let n = _mm256_round_ps::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(
            _mm256_mul_ps(x, _mm256_set1_ps(std::f32::consts::LOG2_E)),
        );
        let r = _mm256_fnmadd_ps(n, _mm256_set1_ps(0.693_145_75), x);
        let r = _mm256_fnmadd_ps(n, _mm256_set1_ps(1.428_606_8e-6), r);
        let mut p = _mm256_set1_ps(0.001_388_889);
        for c in [0.008_333_334, 0.041_666_668, 0.166_666_67, 0.5, 1.0, 1.0] {
            p = _mm256_fmadd_ps(p, r, _mm256_set1_ps(c));
        }
        // 2ⁿ from exponent bits: n ∈ [-126, 127] after the clamp.
        let bits = _mm256_slli_epi32::<23>(_mm256_add_epi32(
            _mm256_cvtps_epi32(n),
            _mm256_set1_epi32(127),
        ));
        _mm256_mul_ps(p, _mm256_castsi256_ps(bits))
    }

    /// # Safety
    /// The CPU has AVX2 and FMA.
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    pub fn gelu_ps(x: __m256) -> __m256 {
        const C2: f32 = 2.0 * 0.797_884_6;
        let x3 = _mm256_mul_ps(_mm256_mul_ps(x, x), x);
        let inner = _mm256_fmadd_ps(_mm256_set1_ps(0.044_715), x3, x);
        let e = exp_ps(_mm256_mul_ps(_mm256_set1_ps(-C2), inner));
        let den = _mm256_add_ps(_mm256_set1_ps(1.0), e);
        let r = _mm256_rcp_ps(den);
        // One Newton step: `vrcpps` has ~12 bits, one step squares its error
        // (≤ 1.4e-7 relative) and keeps GELU within the 5e-7 bound (tested).
        let r = _mm256_fmadd_ps(r, _mm256_fnmadd_ps(den, r, _mm256_set1_ps(1.0)), r);
        _mm256_mul_ps(x, r)
    }

    /// `out[i] = gelu(out[i] + bias[i % bias.len()])`.
    ///
    /// # Safety
    /// The CPU has AVX2 and FMA; `bias.len()` is a multiple of 8.
    #[target_feature(enable = "avx2,fma")]
    pub unsafe fn bias_gelu(out: &mut [f32], bias: &[f32]) {
        let d = bias.len();
        for row in out.chunks_exact_mut(d) {
            for c in (0..d).step_by(8) {
                let o = row[c..c + 8].as_mut_ptr();
                // SAFETY: `c + 8 ≤ d` (d a multiple of 8) for `row` and `bias`.
                let v = unsafe {
                    _mm256_add_ps(_mm256_loadu_ps(o), _mm256_loadu_ps(bias[c..].as_ptr()))
                };
                // SAFETY: as above.
                unsafe { _mm256_storeu_ps(o, gelu_ps(v)) };
            }
        }
    }

    /// `out[i] = gelu(out[i])`; the tail of fewer than 8 by the portable function.
    ///
    /// # Safety
    /// The CPU has AVX2 and FMA.
    #[target_feature(enable = "avx2,fma")]
    pub unsafe fn gelu_in_place(out: &mut [f32]) {
        let mut chunks = out.chunks_exact_mut(8);
        for c in &mut chunks {
            // SAFETY: `c` holds 8 values.
            unsafe { _mm256_storeu_ps(c.as_mut_ptr(), gelu_ps(_mm256_loadu_ps(c.as_ptr()))) };
        }
        chunks
            .into_remainder()
            .iter_mut()
            .for_each(|o| *o = super::gelu(*o));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fast_math_matches_std() {
        let mut worst_exp = 0f64;
        let mut worst_gelu = 0f64;
        for i in -20000..20000 {
            let x = i as f32 * 0.004;
            let e = (x as f64).exp();
            worst_exp = worst_exp.max(((fast_exp(x) as f64 - e) / e).abs());
            let xd = x as f64;
            let g = 0.5
                * xd
                * (1.0
                    + ((2.0 / std::f64::consts::PI).sqrt() * (xd + 0.044715 * xd.powi(3))).tanh());
            worst_gelu = worst_gelu.max((gelu(x) as f64 - g).abs() / (1.0 + g.abs()));
        }
        assert!(worst_exp < 5e-7, "exp rel err {worst_exp}");
        assert!(worst_gelu < 5e-7, "gelu err {worst_gelu}");
        #[cfg(target_arch = "x86_64")]
        if crate::kernels::avx512_available() {
            let mut worst = 0f64;
            for i in -25000..25000 {
                let x = [0; 16].map(|l: i32| (i * 16 + l) as f32 * 2.5e-4);
                let mut g = [0f32; 16];
                // SAFETY: AVX-512 is present (checked).
                unsafe {
                    use std::arch::x86_64::*;
                    let v = avx512::gelu_ps(_mm512_loadu_ps(x.as_ptr()));
                    _mm512_storeu_ps(g.as_mut_ptr(), v);
                }
                for (x, g) in x.iter().zip(g) {
                    let want = crate::reference::gelu(*x as f64);
                    worst = worst.max((g as f64 - want).abs() / (1.0 + want.abs()));
                }
            }
            assert!(worst < 5e-7, "AVX-512 gelu err {worst}");
            let big = [f32::MAX, -f32::MAX, 1e30, -1e30, 0.0, -0.0, 100.0, -100.0];
            let mut g = [0f32; 16];
            let mut x = [0f32; 16];
            x[..8].copy_from_slice(&big);
            // SAFETY: AVX-512 is present (checked); `x` and `g` are 16 values each.
            unsafe {
                use std::arch::x86_64::*;
                let v = avx512::gelu_ps(_mm512_loadu_ps(x.as_ptr()));
                _mm512_storeu_ps(g.as_mut_ptr(), v);
            }
            assert!(g.iter().all(|v| v.is_finite()), "{g:?}");
            assert_eq!(g[2], 1e30);
            // Far below zero both versions give x/e^88: tiny, like the true value.
            assert!(g[3].abs() < 1e-8 && g[7].abs() < 1e-30, "{g:?}");
        }
        #[cfg(target_arch = "x86_64")]
        if crate::kernels::avx2_fma_available() {
            avx2_gelu_within_bound();
        } else {
            eprintln!("skipped: avx2_gelu_within_bound (the CPU lacks AVX2 + FMA)");
        }
        assert_eq!(fast_tanh(100.0), 1.0);
        assert_eq!(fast_tanh(-100.0), -1.0);
        assert!(fast_exp(-200.0) < 1e-37 && fast_exp(200.0).is_finite());
    }

    /// The AVX2 + FMA GELU, exp and bias + GELU against the f64 reference, the
    /// extremes and the portable kernel.
    #[cfg(target_arch = "x86_64")]
    fn avx2_gelu_within_bound() {
        use std::arch::x86_64::*;
        let run = |x: [f32; 8], f: fn(__m256) -> __m256| {
            let mut g = [0f32; 8];
            // SAFETY: AVX2 + FMA are present (the caller checked); 8 values each.
            unsafe { _mm256_storeu_ps(g.as_mut_ptr(), f(_mm256_loadu_ps(x.as_ptr()))) };
            g
        };
        // SAFETY (of the closures below): AVX2 + FMA are present.
        let gelu8: fn(__m256) -> __m256 = |v| unsafe { avx2::gelu_ps(v) };
        let exp8: fn(__m256) -> __m256 = |v| unsafe { avx2::exp_ps(v) };
        let (mut worst, mut worst_exp) = (0f64, 0f64);
        for i in -50000..50000 {
            let x = [0; 8].map(|l: i32| (i * 8 + l) as f32 * 2.5e-4);
            for (x, g) in x.iter().zip(run(x, gelu8)) {
                let want = crate::reference::gelu(*x as f64);
                worst = worst.max((g as f64 - want).abs() / (1.0 + want.abs()));
            }
            // Inside the clamp [-87, 88] (both versions clamp there).
            let xe = x.map(|v| v * 0.86);
            for (x, e) in xe.iter().zip(run(xe, exp8)) {
                let want = (*x as f64).exp();
                worst_exp = worst_exp.max(((e as f64 - want) / want).abs());
            }
        }
        assert!(worst < 5e-7, "AVX2 gelu err {worst}");
        assert!(worst_exp < 5e-7, "AVX2 exp rel err {worst_exp}");
        let g = run(
            [f32::MAX, -f32::MAX, 1e30, -1e30, 0.0, -0.0, 100.0, -100.0],
            gelu8,
        );
        assert!(g.iter().all(|v| v.is_finite()), "{g:?}");
        // σ(∞) by one Newton step of `vrcpps` is 1 − 6e-8, not 1: within the bound.
        assert!((g[2] / 1e30 - 1.0).abs() < 2e-7, "{g:?}");
        assert!(
            g[3].abs() < 1e-8 && g[7].abs() < 1e-30 && g[4] == 0.0,
            "{g:?}"
        );
        let e = run([-200.0, 200.0, -87.0, 88.0, 0.0, 1.0, -1.0, 10.0], exp8);
        assert!(
            e[0] < 1e-37 && e[0] > 0.0 && e[1].is_finite() && e[4] == 1.0,
            "{e:?}"
        );
        // bias + GELU and in place, rows of 24 (3 vectors) with a tail for in-place.
        let bias: Vec<f32> = (0..24).map(|i| (i as f32 - 12.0) * 0.1).collect();
        let x: Vec<f32> = (0..24 * 5 + 3)
            .map(|i| ((i * 37 % 101) as f32 - 50.0) * 0.07)
            .collect();
        let rows = 24 * 5;
        let mut fast = x[..rows].to_vec();
        // SAFETY: AVX2 + FMA are present; 24 is a multiple of 8.
        unsafe { avx2::bias_gelu(&mut fast, &bias) };
        let mut plain = x[..rows].to_vec();
        bias_activation_portable(&mut plain, &bias, Activation::Gelu);
        for (a, b) in fast.iter().zip(&plain) {
            assert!((a - b).abs() <= 1e-6 * (1.0 + b.abs()), "{a} vs {b}");
        }
        let mut fast = x.clone();
        // SAFETY: AVX2 + FMA are present.
        unsafe { avx2::gelu_in_place(&mut fast) };
        for (a, x) in fast.iter().zip(&x) {
            let b = gelu(*x);
            assert!((a - b).abs() <= 1e-6 * (1.0 + b.abs()), "{a} vs {b}");
        }
    }
}
