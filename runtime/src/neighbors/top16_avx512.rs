//! [`super::Top16`] in AVX-512 registers: the running top-16 is three vectors
//! (distance², index, tie key) and an insertion is two compares, a lane rotate and
//! blends. The portable version is compiled to stores and shifted reloads of its
//! arrays, which stall on store forwarding at every insertion. Same selection rule,
//! same distance arithmetic: the same answers, bit for bit (tested).

use std::arch::x86_64::*;

use super::{before, KnnGrid, Selection};

pub(super) struct Top16Avx512 {
    dist2: __m512,
    index: __m512i,
    keys: __m512i,
    /// Lane k − 1 of `dist2` and `keys` (∞ and `u32::MAX` until k are found).
    worst: f32,
    worst_key: u32,
    found: usize,
    k: usize,
}

/// The k nearest of `q` for k ≤ 16 (`KnnGrid::knn`'s contract).
///
/// # Safety
/// The CPU has AVX-512 F, BW, VL and DQ; `1 ≤ k ≤ 16`, `k ≤ index.len(), dist2.len()`.
#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512dq,fma")]
pub(super) unsafe fn knn16(
    grid: &KnnGrid,
    q: [f32; 3],
    k: usize,
    index: &mut [u32],
    dist2: &mut [f32],
) -> usize {
    let mut top = Top16Avx512 {
        dist2: _mm512_set1_ps(f32::INFINITY),
        index: _mm512_setzero_si512(),
        keys: _mm512_set1_epi32(-1),
        worst: f32::INFINITY,
        worst_key: u32::MAX,
        found: 0,
        k,
    };
    grid.search(q, &mut top);
    let (mut d, mut i) = ([0f32; 16], [0u32; 16]);
    _mm512_storeu_ps(d.as_mut_ptr(), top.dist2);
    _mm512_storeu_si512(i.as_mut_ptr().cast(), top.index);
    let m = top.found;
    dist2[..m].copy_from_slice(&d[..m]);
    index[..m].copy_from_slice(&i[..m]);
    m
}

impl Top16Avx512 {
    #[inline(always)]
    fn insert(&mut self, d: f32, index: u32, key: u32) {
        // SAFETY (all intrinsics here): only reached from `knn16`, whose caller
        // checked the CPU features.
        unsafe {
            let (dv, kv) = (_mm512_set1_ps(d), _mm512_set1_epi32(key as i32));
            let lt = _mm512_cmp_ps_mask::<_CMP_LT_OQ>(self.dist2, dv);
            let eq = _mm512_cmp_ps_mask::<_CMP_EQ_OQ>(self.dist2, dv);
            // Lanes that stay before the new entry: a prefix (the lanes are sorted).
            let keep = lt | (eq & _mm512_cmplt_epu32_mask(self.keys, kv));
            let at = !keep & ((keep << 1) | 1);
            // Lane j ← lane j − 1 for the lanes after the insertion point.
            let shift = |v: __m512i| _mm512_alignr_epi32::<15>(v, v);
            let place = |old: __m512i, new: __m512i| {
                let moved = _mm512_mask_blend_epi32(at, shift(old), new);
                _mm512_mask_blend_epi32(keep, moved, old)
            };
            let dist2 = place(_mm512_castps_si512(self.dist2), _mm512_castps_si512(dv));
            self.dist2 = _mm512_castsi512_ps(dist2);
            self.index = place(self.index, _mm512_set1_epi32(index as i32));
            self.keys = place(self.keys, kv);
            self.found = (self.found + 1).min(self.k);
            let last = _mm512_set1_epi32(self.k as i32 - 1);
            self.worst = _mm_cvtss_f32(_mm512_castps512_ps128(_mm512_permutexvar_ps(
                last, self.dist2,
            )));
            self.worst_key = _mm_cvtsi128_si32(_mm512_castsi512_si128(_mm512_permutexvar_epi32(
                last, self.keys,
            ))) as u32;
        }
    }
}

impl Selection for Top16Avx512 {
    #[inline(always)]
    fn full(&self) -> bool {
        self.found == self.k
    }

    #[inline(always)]
    fn worst(&self) -> f32 {
        self.worst
    }

    #[inline(always)]
    fn offer(&mut self, grid: &KnnGrid, (a, b): (usize, usize), q: [f32; 3]) {
        let mut s = a;
        while s < b {
            let len = (b - s).min(16);
            let lanes = ((1u32 << len) - 1) as u16;
            let mut d2 = [0f32; 16];
            // SAFETY: as in `insert`; the masked loads read only slots s..s+len.
            let mut mask = unsafe {
                let load = |v: &[f32], c: f32| {
                    let p = _mm512_maskz_loadu_ps(lanes, v[s..].as_ptr());
                    _mm512_sub_ps(p, _mm512_set1_ps(c))
                };
                let (dx, dy, dz) = (
                    load(&grid.sx, q[0]),
                    load(&grid.sy, q[1]),
                    load(&grid.sz, q[2]),
                );
                // (dx² + dy²) + dz², unfused: `block_dist2`'s arithmetic.
                let d = _mm512_add_ps(
                    _mm512_add_ps(_mm512_mul_ps(dx, dx), _mm512_mul_ps(dy, dy)),
                    _mm512_mul_ps(dz, dz),
                );
                _mm512_storeu_ps(d2.as_mut_ptr(), d);
                _mm512_mask_cmp_ps_mask::<_CMP_LE_OQ>(lanes, d, _mm512_set1_ps(self.worst)) as u32
            };
            while mask != 0 {
                let i = mask.trailing_zeros() as usize;
                mask &= mask - 1;
                let key = grid.sorted_tie[s + i];
                if before(d2[i], key, self.worst, self.worst_key) {
                    self.insert(d2[i], grid.sorted_index[s + i], key);
                }
            }
            s += len;
        }
    }
}
