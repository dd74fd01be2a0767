//! NeRF output → density and colour, and front-to-back compositing against white
//! (SPEC.md §4).

use crate::kernels::fast_exp;

/// `ln(1 + eˣ)`, stable for large |x|.
#[inline]
pub fn softplus(x: f32) -> f32 {
    x.max(0.0) + fast_exp(-x.abs()).ln_1p()
}

#[inline]
pub fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + fast_exp(-x))
}

/// One ray's composited colour and expected depth.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RayResult {
    pub rgb: [f32; 3],
    /// Expected camera depth; 0 where the accumulated opacity is below 1e-3.
    pub depth: f32,
    /// Σ_s T_s α_s.
    pub opacity: f32,
}

/// Composites samples with raw MLP outputs `raw[s·4..s·4+4]`, kernel weight totals
/// `weight_sum[s] = Σ_m s_m`, depths `t[s]`; all samples have length `delta_s`.
pub fn composite(
    raw: &[f32],
    weight_sum: &[f32],
    t: &[f32],
    sigma_scale: f32,
    delta_s: f32,
) -> RayResult {
    let mut transmittance = 1.0f32;
    let mut rgb = [0.0f32; 3];
    let (mut opacity, mut depth) = (0.0f32, 0.0f32);
    for (s, o) in raw.chunks_exact(4).enumerate() {
        let sigma = sigma_scale * (1.0 - fast_exp(-weight_sum[s])) * softplus(o[0]);
        let alpha = 1.0 - fast_exp(-sigma * delta_s);
        let w = transmittance * alpha;
        for c in 0..3 {
            rgb[c] += w * sigmoid(o[1 + c]);
        }
        opacity += w;
        depth += w * t[s];
        transmittance *= 1.0 - alpha;
    }
    for c in rgb.iter_mut() {
        *c += transmittance;
    }
    RayResult {
        rgb,
        depth: if opacity < 1e-3 { 0.0 } else { depth / opacity },
        opacity,
    }
}
