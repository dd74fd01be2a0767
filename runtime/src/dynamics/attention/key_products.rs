//! The Performer's two per-call K × D products on AVX-512, for K = 16 (the paper's
//! key dimension) and D a multiple of 16 up to 128:
//! - pass 1, per tile: `Σ_rows φ(k)ᵀ u` (K × D), the keys' sum against the
//!   normalized rows;
//! - pass 2, per row: `h += (φ(q)·KVO) / (φ(q)·z) + b_o`, the product fused with the
//!   normalization and the residual, so the numerator never leaves registers.
//!
//! Why: faer's general kernels ran these K = 16 shapes at ~65 cycles per row and
//! product (4.6 % of the step); 64 FMAs per row are ~32 cycles of FMA throughput.
//! Same products, another summation order: f32 rounding only (tested against the
//! f64 reference with the step's f32 bound).

use std::arch::x86_64::*;

/// The key dimension these kernels are written for.
pub const KEYS: usize = 16;

/// Whether the kernels run this shape (the CPU check is the caller's).
pub fn fits(key_dim: usize, width: usize) -> bool {
    key_dim == KEYS && width.is_multiple_of(16) && (16..=128).contains(&width)
}

/// `out` (`[16, D]`) = Σ_r φ(k)_rᵀ u_r over the tile's rows: `qk` rows `[q | k]`
/// (stride 32; the φ(k) half is read), `u` rows of D.
///
/// # Safety
/// The CPU has AVX-512 F; [`fits`]`(16, D)`; `qk` holds rows × 32 and `u` rows × D
/// values, `out` 16 × D.
#[target_feature(enable = "avx512f")]
pub unsafe fn key_value_sum(qk: &[f32], u: &[f32], width: usize, out: &mut [f32]) {
    let rows = u.len() / width;
    debug_assert!(qk.len() >= rows * 2 * KEYS && out.len() >= KEYS * width);
    // One 16-column block at a time: 16 accumulators (one per key), the u row's
    // block loaded once per row, each φ(k) value an embedded broadcast.
    for c in (0..width).step_by(16) {
        let mut acc = [_mm512_setzero_ps(); KEYS];
        for r in 0..rows {
            let uv = _mm512_loadu_ps(u.as_ptr().add(r * width + c));
            let keys = qk.as_ptr().add(r * 2 * KEYS + KEYS);
            for (j, a) in acc.iter_mut().enumerate() {
                *a = _mm512_fmadd_ps(_mm512_set1_ps(*keys.add(j)), uv, *a);
            }
        }
        for (j, a) in acc.iter().enumerate() {
            _mm512_storeu_ps(out.as_mut_ptr().add(j * width + c), *a);
        }
    }
}

/// `h_r += (φ(q)_r · KVO) / (φ(q)_r · z) + b` for each row of a tile: `q` rows of 16,
/// `kvo` `[16, D]`, `z` 16 values, `bias` D values.
///
/// # Safety
/// As [`key_value_sum`]: AVX-512 F, [`fits`]`(16, D)`, `q` holds rows × 16 values.
#[target_feature(enable = "avx512f")]
pub unsafe fn add_attention_rows(h: &mut [f32], q: &[f32], kvo: &[f32], z: &[f32], bias: &[f32]) {
    match bias.len() / 16 {
        1 => add_rows::<1>(h, q, kvo, z, bias),
        2 => add_rows::<2>(h, q, kvo, z, bias),
        3 => add_rows::<3>(h, q, kvo, z, bias),
        4 => add_rows::<4>(h, q, kvo, z, bias),
        5 => add_rows::<5>(h, q, kvo, z, bias),
        6 => add_rows::<6>(h, q, kvo, z, bias),
        7 => add_rows::<7>(h, q, kvo, z, bias),
        _ => add_rows::<8>(h, q, kvo, z, bias),
    }
}

/// [`add_attention_rows`] for D = 16·C (C accumulators per row, in registers).
/// # Safety
/// The CPU has AVX-512 F; `bias.len()` is 16·C, `h` and `q` hold the same rows (D and
/// K = `z.len()` wide) and `kvo` is K × D (as [`add_attention_rows`] checks).
#[target_feature(enable = "avx512f")]
#[inline]
unsafe fn add_rows<const C: usize>(h: &mut [f32], q: &[f32], kvo: &[f32], z: &[f32], bias: &[f32]) {
    let d = 16 * C;
    let rows = h.len() / d;
    debug_assert!(q.len() >= rows * KEYS && kvo.len() >= KEYS * d && z.len() >= KEYS);
    let zv = _mm512_loadu_ps(z.as_ptr());
    let (hp, len) = (h.as_mut_ptr(), h.len());
    for r in 0..rows {
        // The token rows come from memory (first touch in this pass): ask early.
        let ahead = (r + 8) * d;
        if ahead + d <= len {
            crate::kernels::prefetch_raw(hp.wrapping_add(ahead), d);
        }
        let qr = q.as_ptr().add(r * KEYS);
        let inv = 1.0 / _mm512_reduce_add_ps(_mm512_mul_ps(_mm512_loadu_ps(qr), zv));
        let mut acc = [_mm512_setzero_ps(); C];
        for j in 0..KEYS {
            let qj = _mm512_set1_ps(*qr.add(j));
            for (c, a) in acc.iter_mut().enumerate() {
                *a = _mm512_fmadd_ps(qj, _mm512_loadu_ps(kvo.as_ptr().add(j * d + 16 * c)), *a);
            }
        }
        let invv = _mm512_set1_ps(inv);
        for (c, a) in acc.iter().enumerate() {
            let at = hp.add(r * d + 16 * c);
            let b = _mm512_loadu_ps(bias.as_ptr().add(16 * c));
            // h + (n·inv + b), the portable kernel's order.
            let v = _mm512_fmadd_ps(*a, invv, b);
            _mm512_storeu_ps(at, _mm512_add_ps(_mm512_loadu_ps(at), v));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::SplitMix64;

    fn normalized_error(got: &[f32], want: &[f64]) -> f64 {
        let (mut num, mut den) = (0f64, 0f64);
        for (g, w) in got.iter().zip(want) {
            num += (*g as f64 - w).powi(2);
            den += w * w;
        }
        (num / den.max(1e-300)).sqrt()
    }

    /// Both kernels against f64 sums straight from the formulas, on fresh random
    /// inputs, every supported width and ragged row counts: f32 rounding only
    /// (bound 1e-6 normalized).
    #[test]
    #[cfg_attr(not(hdvpd_host_avx512), ignore = "needs AVX-512 (this CPU lacks it)")]
    fn key_products_match_f64_reference() {
        assert!(
            crate::kernels::avx512_available(),
            "the CPU has AVX-512 but the runtime does not use it"
        );
        let mut rng = SplitMix64::new(5);
        let mut uniform = |n: usize, lo: f64| -> Vec<f32> {
            (0..n).map(|_| (lo + rng.next_f64()) as f32).collect()
        };
        for width in (16..=128).step_by(16) {
            for rows in [1, 7, 256] {
                let qk = uniform(rows * 2 * KEYS, 0.001);
                let u = uniform(rows * width, -0.5);
                let mut out = vec![f32::NAN; KEYS * width];
                // SAFETY: AVX-512 F asserted above; `fits(16, width)` for these widths; `qk`
                // holds rows × 32, `u` rows × width and `out` 16 × width values.
                unsafe { key_value_sum(&qk, &u, width, &mut out) };
                let mut want = vec![0f64; KEYS * width];
                for r in 0..rows {
                    for j in 0..KEYS {
                        for c in 0..width {
                            want[j * width + c] +=
                                qk[r * 2 * KEYS + KEYS + j] as f64 * u[r * width + c] as f64;
                        }
                    }
                }
                let e = normalized_error(&out, &want);
                assert!(e < 1e-6, "Σφ(k)ᵀu D={width} rows={rows}: {e}");

                let q = uniform(rows * KEYS, 0.001);
                let kvo = uniform(KEYS * width, -0.5);
                let z = uniform(KEYS, 1.0);
                let bias = uniform(width, -0.5);
                let h0 = uniform(rows * width, -0.5);
                let mut h = h0.clone();
                // SAFETY: as above; `h` holds rows × width, `q` rows × 16, `kvo` 16 × width,
                // `z` 16 and `bias` width values.
                unsafe { add_attention_rows(&mut h, &q, &kvo, &z, &bias) };
                let mut want = vec![0f64; rows * width];
                for r in 0..rows {
                    let den: f64 = (0..KEYS)
                        .map(|j| q[r * KEYS + j] as f64 * z[j] as f64)
                        .sum();
                    for c in 0..width {
                        let num: f64 = (0..KEYS)
                            .map(|j| q[r * KEYS + j] as f64 * kvo[j * width + c] as f64)
                            .sum();
                        want[r * width + c] = h0[r * width + c] as f64 + num / den + bias[c] as f64;
                    }
                }
                let e = normalized_error(&h, &want);
                assert!(e < 1e-6, "attention rows D={width} rows={rows}: {e}");
            }
        }
    }
}
