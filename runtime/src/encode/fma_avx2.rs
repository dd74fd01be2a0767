//! AVX2 + FMA kernels of the encoder's convolutions ([`KernelSet::Avx2Fma`]): the
//! register-tiled multiply-accumulate shared by the direct conv (9 taps) and the
//! Winograd GEMMs (1 tap), and Winograd's input and output transforms, 8 lanes wide.
//!
//! Written with `std::arch` intrinsics rather than `multiversion` over the portable
//! loops: LLVM keeps the portable `x * w + acc` as a separate multiply and add (no
//! contraction without fast-math) and does not choose the register tile, which is
//! what the speed comes from. AVX2 has 16 `ymm` registers and Zen 2/3 run two FMAs
//! per cycle with 5 cycles latency, so a tile needs ≥ 10 independent accumulators and
//! must leave room for its operands: 12 accumulators (3 rows × 32 channels with 3
//! broadcasts and 1 weight vector live, or 6 rows × 16 with 2 weight vectors and 1
//! broadcast).
//!
//! Every function here requires AVX2 and FMA; callers hold a
//! [`KernelSet::Avx2Fma`] that was checked against the CPU at construction.
//!
//! [`KernelSet::Avx2Fma`]: crate::kernels::KernelSet::Avx2Fma

use std::arch::x86_64::*;

/// Most accumulator registers a tile uses (of 16 `ymm`).
const ACCUMULATORS: usize = 12;

/// `out[r·ldo + c] = Σ_t Σ_kk a[taps[t] + r·lda + kk] · w[t·wtap + kk·ldw + c]` for
/// rows `r < p` and columns `c < width` (a multiple of 16): a GEMM of `p` rows whose
/// reduction runs over `taps.len()` shifted copies of `A` (9 for a 3×3 conv on a
/// padded map, 1 for a plain GEMM). Each output is one FMA chain over taps then
/// `kk`, the portable kernels' order.
///
/// # Safety
/// AVX2 + FMA; `a` readable at every `taps[t] + r·lda + kk` (r < p, kk < k), `w` for
/// `(taps.len() − 1)·wtap + k·ldw` floats (`ldw ≥ width`), `out` writable at
/// `r·ldo + c`.
#[target_feature(enable = "avx2,fma")]
#[allow(clippy::too_many_arguments)]
pub unsafe fn gemm_rows<const P: usize>(
    a: *const f32,
    lda: usize,
    taps: &[usize],
    k: usize,
    w: *const f32,
    ldw: usize,
    wtap: usize,
    out: *mut f32,
    ldo: usize,
) {
    gemm_rows_dyn(P, a, lda, taps, k, w, ldw, wtap, out, ldo, ldw)
}

/// [`gemm_rows`] with the row count and the output width given at run time.
///
/// # Safety
/// As [`gemm_rows`] with `P = p`; `width` a multiple of 16, `≤ ldw`.
#[target_feature(enable = "avx2,fma")]
#[allow(clippy::too_many_arguments)]
pub unsafe fn gemm_rows_dyn(
    p: usize,
    a: *const f32,
    lda: usize,
    taps: &[usize],
    k: usize,
    w: *const f32,
    ldw: usize,
    wtap: usize,
    out: *mut f32,
    ldo: usize,
    width: usize,
) {
    debug_assert!(width.is_multiple_of(16) && width <= ldw);
    // 32-channel strips where the width allows (fewer broadcasts per FMA), else 16.
    let lanes = if width.is_multiple_of(32) { 32 } else { 16 };
    let max_rows = ACCUMULATORS / (lanes / 8);
    // Balanced row groups: 8 rows as 4 + 4 (or 3 + 3 + 2), never 6 + 2, whose short
    // group would leave the FMA pipes waiting on latency.
    let groups = p.div_ceil(max_rows);
    let mut c0 = 0;
    while c0 < width {
        let mut r0 = 0;
        for g in 0..groups {
            let rows = (p - r0).div_ceil(groups - g);
            let (ar, wc, oc) = (a.add(r0 * lda), w.add(c0), out.add(r0 * ldo + c0));
            macro_rules! go {
                ($nv:literal) => {
                    match rows {
                        6 => strip::<6, $nv>(ar, lda, taps, k, wc, ldw, wtap, oc, ldo),
                        5 => strip::<5, $nv>(ar, lda, taps, k, wc, ldw, wtap, oc, ldo),
                        4 => strip::<4, $nv>(ar, lda, taps, k, wc, ldw, wtap, oc, ldo),
                        3 => strip::<3, $nv>(ar, lda, taps, k, wc, ldw, wtap, oc, ldo),
                        2 => strip::<2, $nv>(ar, lda, taps, k, wc, ldw, wtap, oc, ldo),
                        _ => strip::<1, $nv>(ar, lda, taps, k, wc, ldw, wtap, oc, ldo),
                    }
                };
            }
            if lanes == 32 {
                go!(4)
            } else {
                go!(2)
            }
            r0 += rows;
        }
        c0 += lanes;
    }
}

/// One register tile: `R` rows × `8·NV` columns (R·NV ≤ 12 accumulators).
///
/// # Safety
/// As [`gemm_rows`] for `R` rows and `8·NV` columns.
#[target_feature(enable = "avx2,fma")]
#[inline]
#[allow(clippy::too_many_arguments)]
unsafe fn strip<const R: usize, const NV: usize>(
    a: *const f32,
    lda: usize,
    taps: &[usize],
    k: usize,
    w: *const f32,
    ldw: usize,
    wtap: usize,
    out: *mut f32,
    ldo: usize,
) {
    let mut acc = [[_mm256_setzero_ps(); NV]; R];
    for (t, &tap) in taps.iter().enumerate() {
        let (at, wt) = (a.add(tap), w.add(t * wtap));
        for kk in 0..k {
            let wr = wt.add(kk * ldw);
            // Of the two loop orders, the one that fits 16 registers: R·NV
            // accumulators plus either all NV weight vectors and one broadcast (6 × 16)
            // or all R broadcasts and one weight vector (3 × 32; holding its 4 weight
            // vectors would need 17 and spill an accumulator in the inner loop).
            if NV <= R {
                let wv: [__m256; NV] = std::array::from_fn(|v| _mm256_loadu_ps(wr.add(8 * v)));
                for (r, ar) in acc.iter_mut().enumerate() {
                    let x = _mm256_broadcast_ss(&*at.add(r * lda + kk));
                    for v in 0..NV {
                        ar[v] = _mm256_fmadd_ps(x, wv[v], ar[v]);
                    }
                }
            } else {
                let x: [__m256; R] =
                    std::array::from_fn(|r| _mm256_broadcast_ss(&*at.add(r * lda + kk)));
                for v in 0..NV {
                    let wv = _mm256_loadu_ps(wr.add(8 * v));
                    for (ar, &xr) in acc.iter_mut().zip(&x) {
                        ar[v] = _mm256_fmadd_ps(xr, wv, ar[v]);
                    }
                }
            }
        }
    }
    for (r, ar) in acc.iter().enumerate() {
        for (v, x) in ar.iter().enumerate() {
            _mm256_storeu_ps(out.add(r * ldo + 8 * v), *x);
        }
    }
}

/// Lane mask of the first `l` (1..=8) lanes, for `maskload` / `maskstore` tails.
///
/// # Safety
/// AVX2 (reads 8 of the 16 constants, from index `8 − l`).
#[target_feature(enable = "avx2")]
#[inline]
unsafe fn first_lanes(l: usize) -> __m256i {
    const ONES_THEN_ZEROS: [i32; 16] = [-1, -1, -1, -1, -1, -1, -1, -1, 0, 0, 0, 0, 0, 0, 0, 0];
    debug_assert!((1..=8).contains(&l));
    _mm256_loadu_si256(ONES_THEN_ZEROS.as_ptr().add(8 - l) as *const __m256i)
}

/// `Bᵀ d B` of F(2×2, 3×3) over `n` channels: `src[r·4 + c]` are the 4×4 patch's
/// pixels, `dst[ξ]` the 16 transformed rows. Same operations as the portable
/// `input_transform` (additions only, so the same bits).
///
/// # Safety
/// AVX2; every pointer valid for `n` floats.
#[target_feature(enable = "avx2,fma")]
pub unsafe fn input_transform(src: &[*const f32; 16], dst: &[*mut f32; 16], n: usize) {
    let mut c0 = 0;
    while c0 < n {
        let l = (n - c0).min(8);
        let m = first_lanes(l);
        let d: [__m256; 16] = std::array::from_fn(|i| {
            if l == 8 {
                _mm256_loadu_ps(src[i].add(c0))
            } else {
                _mm256_maskload_ps(src[i].add(c0), m)
            }
        });
        let mut e = [_mm256_setzero_ps(); 16];
        for c in 0..4 {
            e[c] = _mm256_sub_ps(d[c], d[8 + c]);
            e[4 + c] = _mm256_add_ps(d[4 + c], d[8 + c]);
            e[8 + c] = _mm256_sub_ps(d[8 + c], d[4 + c]);
            e[12 + c] = _mm256_sub_ps(d[4 + c], d[12 + c]);
        }
        for r in 0..4 {
            let (e0, e1, e2, e3) = (e[4 * r], e[4 * r + 1], e[4 * r + 2], e[4 * r + 3]);
            let v = [
                _mm256_sub_ps(e0, e2),
                _mm256_add_ps(e1, e2),
                _mm256_sub_ps(e2, e1),
                _mm256_sub_ps(e1, e3),
            ];
            for (j, x) in v.into_iter().enumerate() {
                let p = dst[4 * r + j].add(c0);
                if l == 8 {
                    _mm256_storeu_ps(p, x)
                } else {
                    _mm256_maskstore_ps(p, m, x)
                }
            }
        }
        c0 += 8;
    }
}

/// `Aᵀ M A + bias`, ReLU where `RELU`, over `n` channels into the four output pixels
/// `dst` (row major). Same operations as the portable `output_transform` (same bits).
///
/// # Safety
/// AVX2; `src[ξ]`, `bias` and `dst[i]` valid for `n` floats.
#[target_feature(enable = "avx2,fma")]
pub unsafe fn output_transform<const RELU: bool>(
    src: &[*const f32; 16],
    dst: &[*mut f32; 4],
    bias: *const f32,
    n: usize,
) {
    let zero = _mm256_setzero_ps();
    let mut c0 = 0;
    while c0 < n {
        let l = (n - c0).min(8);
        let mask = first_lanes(l);
        let load = |p: *const f32| {
            if l == 8 {
                _mm256_loadu_ps(p)
            } else {
                _mm256_maskload_ps(p, mask)
            }
        };
        let m: [__m256; 16] = std::array::from_fn(|i| load(src[i].add(c0)));
        let b = load(bias.add(c0));
        let mut q = [zero; 8];
        for c in 0..4 {
            q[c] = _mm256_add_ps(_mm256_add_ps(m[c], m[4 + c]), m[8 + c]);
            q[4 + c] = _mm256_sub_ps(_mm256_sub_ps(m[4 + c], m[8 + c]), m[12 + c]);
        }
        for r in 0..2 {
            let (q0, q1, q2, q3) = (q[4 * r], q[4 * r + 1], q[4 * r + 2], q[4 * r + 3]);
            let y0 = _mm256_add_ps(_mm256_add_ps(_mm256_add_ps(q0, q1), q2), b);
            let y1 = _mm256_add_ps(_mm256_sub_ps(_mm256_sub_ps(q1, q2), q3), b);
            for (j, y) in [y0, y1].into_iter().enumerate() {
                let p = dst[2 * r + j].add(c0);
                let y = if RELU { _mm256_max_ps(y, zero) } else { y };
                if l == 8 {
                    _mm256_storeu_ps(p, y)
                } else {
                    _mm256_maskstore_ps(p, mask, y)
                }
            }
        }
        c0 += 8;
    }
}
