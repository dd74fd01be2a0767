//! LayerNorm over rows (eps 1e-5, SPEC.md §3).

use multiversion::multiversion;

pub const LN_EPS: f32 = 1e-5;

#[derive(Clone, Debug)]
pub struct LayerNorm {
    pub gamma: Vec<f32>,
    pub beta: Vec<f32>,
}

impl LayerNorm {
    pub fn new(gamma: &[f32], beta: &[f32]) -> Self {
        LayerNorm {
            gamma: gamma.to_vec(),
            beta: beta.to_vec(),
        }
    }

    pub fn width(&self) -> usize {
        self.gamma.len()
    }

    /// `out` rows = LN(`x` rows); both row-major with `width()` columns.
    pub fn forward(&self, x: &[f32], out: &mut [f32]) {
        layer_norm_rows(x, out, &self.gamma, &self.beta);
    }
}

/// Two-pass (mean, then centred variance) per row: stable for large offsets.
#[multiversion(targets(
    "x86_64+avx512f+avx512bw+avx512vl+fma",
    "x86_64+avx2+fma",
    "aarch64+neon"
))]
pub fn layer_norm_rows(x: &[f32], out: &mut [f32], gamma: &[f32], beta: &[f32]) {
    let d = gamma.len();
    let inv_d = 1.0 / d as f32;
    for (xr, or) in x.chunks_exact(d).zip(out.chunks_exact_mut(d)) {
        let mean = xr.iter().sum::<f32>() * inv_d;
        let var = xr.iter().map(|v| (v - mean) * (v - mean)).sum::<f32>() * inv_d;
        let inv = 1.0 / (var + LN_EPS).sqrt();
        for i in 0..d {
            or[i] = (xr[i] - mean) * inv * gamma[i] + beta[i];
        }
    }
}
