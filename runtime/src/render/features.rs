//! Per-sample features from the k nearest particles (docs/model.md §5.3): four annular kernels
//! `w_jm = exp(−((d_j − r_m)/b_m)²)`, `s_m = Σ_j w_jm`, `g_m = Σ_j w_jm f_j / (s_m + 1e-6)`;
//! the NeRF input row is `⊕_m (g_m ⊕ log(1+s_m)) ⊕ direction`.

use crate::kernels::fast_exp;

/// Writes the NeRF input row of one sample into `out` (`kernels·(F+1) + 3` floats)
/// from its neighbours (`index`, squared distances `dist2`) and returns `Σ_m s_m`.
///
/// Compiled for several instruction sets. Up to 16 neighbours and 8 kernels, the
/// kernel weights are computed first, all at once (the exponentials vectorize),
/// then summed neighbour by neighbour in the same order as the plain loop: the
/// result is bit for bit the same on every path (no reassociation, no FMA
/// contraction in Rust).
#[multiversion::multiversion(targets(
    "x86_64+avx512f+avx512bw+avx512vl+fma",
    "x86_64+avx2+fma",
    "aarch64+neon"
))]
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
    let n = index.len().min(dist2.len());
    if n <= 16 && kernels.len() <= 8 {
        // w[m][j]: lanes past n hold weights of distance 0, never summed.
        let mut d = [0f32; 16];
        for (dj, &d2) in d.iter_mut().zip(&dist2[..n]) {
            *dj = d2.sqrt();
        }
        let mut w = [[0f32; 16]; 8];
        for (wm, k) in w.iter_mut().zip(kernels) {
            for (wj, &dj) in wm.iter_mut().zip(&d) {
                let z = (dj - k[0]) / k[1];
                *wj = fast_exp(-z * z);
            }
        }
        for (j, &i) in index[..n].iter().enumerate() {
            let fj = &features[i as usize * f..(i as usize + 1) * f];
            for (m, wm) in w[..kernels.len()].iter().enumerate() {
                let wj = wm[j];
                s[m] += wj;
                let g = &mut out[m * (f + 1)..m * (f + 1) + f];
                for (gv, &fv) in g.iter_mut().zip(fj) {
                    *gv += wj * fv;
                }
            }
        }
    } else {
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::SplitMix64;

    /// The plain per-neighbour loop (the definition the fast path must reproduce).
    fn plain(
        kernels: &[[f32; 2]],
        f: usize,
        index: &[u32],
        dist2: &[f32],
        features: &[f32],
        out: &mut [f32],
    ) -> f32 {
        let width = kernels.len() * (f + 1);
        out[..width].fill(0.0);
        let mut s = [0.0f32; 8];
        for (&j, &d2) in index.iter().zip(dist2) {
            let d = d2.sqrt();
            let fj = &features[j as usize * f..(j as usize + 1) * f];
            for (m, k) in kernels.iter().enumerate() {
                let z = (d - k[0]) / k[1];
                let w = fast_exp(-z * z);
                s[m] += w;
                for (gv, &fv) in out[m * (f + 1)..m * (f + 1) + f].iter_mut().zip(fj) {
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
        total
    }

    #[test]
    fn batched_kernel_weights_are_bit_identical_to_the_plain_loop() {
        let kernels = [[0.0, 0.01], [0.01, 0.01], [0.02, 0.01], [0.05, 0.05]];
        let mut rng = SplitMix64::new(3);
        let (f, n_points) = (16, 500);
        let features: Vec<f32> = (0..n_points * f)
            .map(|_| rng.next_f64() as f32 * 2.0 - 1.0)
            .collect();
        for case in 0..2000 {
            let k = 1 + case % 20;
            let nk = 1 + case % kernels.len();
            let index: Vec<u32> = (0..k)
                .map(|_| (rng.next_u64() % n_points as u64) as u32)
                .collect();
            let dist2: Vec<f32> = (0..k)
                .map(|_| (rng.next_f64() as f32 * 0.08).powi(2))
                .collect();
            let width = nk * (f + 1) + 3;
            let (mut a, mut b) = (vec![0f32; width], vec![0f32; width]);
            let ta = sample_features(
                &kernels[..nk],
                f,
                &index,
                &dist2,
                &features,
                [0.1, 0.2, 0.3],
                &mut a,
            );
            let tb = plain(&kernels[..nk], f, &index, &dist2, &features, &mut b);
            b[nk * (f + 1)..].copy_from_slice(&[0.1, 0.2, 0.3]);
            assert_eq!(ta.to_bits(), tb.to_bits(), "case {case}");
            let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(&a), bits(&b), "case {case}");
        }
    }
}
