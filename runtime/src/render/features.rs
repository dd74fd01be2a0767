//! Per-sample features from the k nearest particles (SPEC.md §4): four annular kernels
//! `w_jm = exp(−((d_j − r_m)/b_m)²)`, `s_m = Σ_j w_jm`, `g_m = Σ_j w_jm f_j / (s_m + 1e-6)`;
//! the NeRF input row is `⊕_m (g_m ⊕ log(1+s_m)) ⊕ direction`.

use crate::kernels::fast_exp;

/// Writes the NeRF input row of one sample into `out` (`kernels·(F+1) + 3` floats)
/// from its neighbours (`index`, squared distances `dist2`) and returns `Σ_m s_m`.
#[inline]
pub fn sample_features(
    kernels: &[[f32; 2]],
    f: usize,
    index: &[u32],
    dist2: &[f32],
    features: &[f32],
    direction: [f32; 3],
    out: &mut [f32],
) -> f32 {
    let width = kernels.len() * (f + 1);
    out[..width].fill(0.0);
    let mut s = [0.0f32; 8];
    debug_assert!(kernels.len() <= s.len());
    for (&j, &d2) in index.iter().zip(dist2) {
        let d = d2.sqrt();
        let fj = &features[j as usize * f..(j as usize + 1) * f];
        for (m, k) in kernels.iter().enumerate() {
            let z = (d - k[0]) / k[1];
            let w = fast_exp(-z * z);
            s[m] += w;
            let g = &mut out[m * (f + 1)..m * (f + 1) + f];
            for (gv, &fv) in g.iter_mut().zip(fj) {
                *gv += w * fv;
            }
        }
    }
    let mut total = 0.0;
    for (m, &sm) in s[..kernels.len()].iter().enumerate() {
        let inv = 1.0 / (sm + 1e-6);
        let row = &mut out[m * (f + 1)..(m + 1) * (f + 1)];
        for g in row[..f].iter_mut() {
            *g *= inv;
        }
        row[f] = sm.ln_1p();
        total += sm;
    }
    out[width..width + 3].copy_from_slice(&direction);
    total
}
