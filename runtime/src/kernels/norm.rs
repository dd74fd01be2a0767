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

/// Sum with 16 independent lanes, so that the reduction vectorizes (a plain float
/// `sum()` is sequential: the compiler may not reassociate).
#[inline(always)]
pub fn lane_sum(x: &[f32], mut f: impl FnMut(f32) -> f32) -> f32 {
    let mut acc = [0f32; 16];
    let mut chunks = x.chunks_exact(16);
    for c in &mut chunks {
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
    let full = n / 16 * 16;
    for i in (0..full).step_by(16) {
        for l in 0..16 {
            acc[l] += a[i + l] * b[i + l];
        }
    }
    let mut tail = 0.0;
    for i in full..n {
        tail += a[i] * b[i];
    }
    hsum16(acc) + tail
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
pub fn layer_norm_rows(x: &[f32], out: &mut [f32], gamma: &[f32], beta: &[f32]) {
    const GROUP: usize = 16;
    let d = gamma.len();
    let inv_d = 1.0 / d as f32;
    for (xg, og) in x.chunks(GROUP * d).zip(out.chunks_mut(GROUP * d)) {
        let (mut mean, mut inv) = ([0f32; GROUP], [0f32; GROUP]);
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
