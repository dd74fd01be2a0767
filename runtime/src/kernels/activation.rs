//! Activations and fast transcendental functions (vectorizable, branch-free).

use multiversion::multiversion;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Activation {
    None,
    Relu,
    /// tanh approximation (SPEC.md §3).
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
#[multiversion(targets(
    "x86_64+avx512f+avx512bw+avx512vl+fma",
    "x86_64+avx2+fma",
    "aarch64+neon"
))]
pub fn bias_activation(out: &mut [f32], bias: &[f32], act: Activation) {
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
pub fn gelu_in_place(out: &mut [f32]) {
    out.iter_mut().for_each(|o| *o = gelu(*o));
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
        assert_eq!(fast_tanh(100.0), 1.0);
        assert_eq!(fast_tanh(-100.0), -1.0);
        assert!(fast_exp(-200.0) < 1e-37 && fast_exp(200.0).is_finite());
    }
}
