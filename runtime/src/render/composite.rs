//! NeRF output → density and colour, and front-to-back compositing against white
//! (docs/model.md §5.4–5.5).

use crate::kernels::fast_exp;

/// `ln(1 + eˣ)`, stable for large |x|.
#[inline]
pub fn softplus(x: f32) -> f32 {
    x.max(0.0) + fast_exp(-x.abs()).ln_1p()
}

/// The logistic function `1 / (1 + e⁻ˣ)`, with [`fast_exp`] for the exponential.
#[inline]
pub fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + fast_exp(-x))
}

/// One ray's composited colour and expected depth.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RayResult {
    /// The composited colour against white, each channel in [0, 1].
    pub rgb: [f32; 3],
    /// Expected camera depth; 0 where the accumulated opacity is below 1e-3.
    pub depth: f32,
    /// Σ_s T_s α_s.
    pub opacity: f32,
}

/// Front-to-back compositing of one ray, sample by sample (the same arithmetic, in
/// the same order, as [`composite`]).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Compositor {
    /// The transmittance T left after the samples added so far (1 before any).
    pub transmittance: f32,
    rgb: [f32; 3],
    opacity: f32,
    depth: f32,
}

impl Default for Compositor {
    fn default() -> Self {
        Compositor {
            transmittance: 1.0,
            rgb: [0.0; 3],
            opacity: 0.0,
            depth: 0.0,
        }
    }
}

impl Compositor {
    /// Adds the next sample: raw MLP output `o` (4), kernel weight total, depth t.
    #[inline]
    pub fn add(&mut self, o: &[f32], weight_sum: f32, t: f32, sigma_scale: f32, delta_s: f32) {
        let sigma = sigma_scale * (1.0 - fast_exp(-weight_sum)) * softplus(o[0]);
        let alpha = 1.0 - fast_exp(-sigma * delta_s);
        let w = self.transmittance * alpha;
        for c in 0..3 {
            self.rgb[c] += w * sigmoid(o[1 + c]);
        }
        self.opacity += w;
        self.depth += w * t;
        self.transmittance *= 1.0 - alpha;
    }

    /// The composite against white of the samples added so far.
    pub fn finish(&self) -> RayResult {
        let mut rgb = self.rgb;
        for c in rgb.iter_mut() {
            *c += self.transmittance;
        }
        RayResult {
            rgb,
            depth: if self.opacity < 1e-3 {
                0.0
            } else {
                self.depth / self.opacity
            },
            opacity: self.opacity,
        }
    }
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
    let mut c = Compositor::default();
    for (s, o) in raw.chunks_exact(4).enumerate() {
        c.add(o, weight_sum[s], t[s], sigma_scale, delta_s);
    }
    c.finish()
}
