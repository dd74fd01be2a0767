//! [`super::Top16`] in AVX-512 registers: the running top-16 is three vectors
//! (distance², index, tie key) and an insertion is two compares, a lane rotate and
//! blends. The portable version is compiled to stores and shifted reloads of its
//! arrays, which stall on store forwarding at every insertion. Same selection rule,
//! same distance arithmetic: the same answers, bit for bit (tested). Used by the ring
//! search ([`knn16`]) and by the ray cache's scan (`super::ray`), which starts it with
//! a bound on the k-th distance² instead of ∞.

use std::arch::x86_64::*;

use super::{before, KnnGrid, Selection};

pub(super) struct Top16Avx512 {
    dist2: __m512,
    /// Sorted slots of the grid (`sorted_index` maps them to point indices).
    slot: __m512i,
    keys: __m512i,
    /// Lane k − 1 of `dist2` and `keys`, not above `bound` (`bound` and `u32::MAX`
    /// until k are found).
    worst: f32,
    worst_key: u32,
    /// Points farther than this are never offered (∞ for the ring search).
    bound: f32,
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
    // SAFETY: the caller checked the CPU features (this function's contract).
    let mut top = unsafe { Top16Avx512::new(k, f32::INFINITY) };
    grid.search(q, &mut top);
    let m = top.found;
    let (d, slot) = top.lanes();
    for j in 0..m {
        dist2[j] = d[j];
        index[j] = grid.sorted_index[slot[j] as usize];
    }
    m
}

impl Top16Avx512 {
    /// An empty selection of the `k` (1 ≤ k ≤ 16) best within distance² `bound`.
    ///
    /// # Safety
    /// The CPU has AVX-512 F, BW, VL and DQ.
    #[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512dq,fma")]
    pub(super) unsafe fn new(k: usize, bound: f32) -> Self {
        Top16Avx512 {
            dist2: _mm512_set1_ps(f32::INFINITY),
            slot: _mm512_setzero_si512(),
            keys: _mm512_set1_epi32(-1),
            worst: bound,
            worst_key: u32::MAX,
            bound,
            found: 0,
            k,
        }
    }

    /// Found so far (at most k).
    #[inline(always)]
    pub(super) fn found(&self) -> usize {
        self.found
    }

    /// The distances² and sorted slots of the lanes, best first (the first
    /// `found()` are the selection).
    #[inline(always)]
    pub(super) fn lanes(&self) -> ([f32; 16], [u32; 16]) {
        let (mut d, mut i) = ([0f32; 16], [0u32; 16]);
        // SAFETY: as in `insert`; unaligned stores into 16-lane arrays.
        unsafe {
            _mm512_storeu_ps(d.as_mut_ptr(), self.dist2);
            _mm512_storeu_si512(i.as_mut_ptr().cast(), self.slot);
        }
        (d, i)
    }

    #[inline(always)]
    fn insert(&mut self, d: f32, slot: u32, key: u32) {
        // SAFETY (all intrinsics here): a `Top16Avx512` exists only where `new`'s
        // caller checked the CPU features.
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
            self.slot = place(self.slot, _mm512_set1_epi32(slot as i32));
            self.keys = place(self.keys, kv);
            self.found = (self.found + 1).min(self.k);
        }
    }

    /// Sets `worst` / `worst_key` from lane k − 1 after a block's insertions: two lane
    /// permutes, once per block rather than per insertion (the next insertion's test
    /// would wait on them). Within a block the stale, larger worst only lets more
    /// points be inserted, which fall behind the k best.
    #[inline(always)]
    fn refresh_worst(&mut self) {
        // SAFETY: as in `insert`.
        unsafe {
            let last = _mm512_set1_epi32(self.k as i32 - 1);
            let lane = _mm_cvtss_f32(_mm512_castps512_ps128(_mm512_permutexvar_ps(
                last, self.dist2,
            )));
            // ∞ until k are found: the bound limits the offers until then.
            self.worst = if lane < self.bound { lane } else { self.bound };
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
            let inserting = mask != 0;
            while mask != 0 {
                let i = mask.trailing_zeros() as usize;
                mask &= mask - 1;
                let key = grid.sorted_tie[s + i];
                if before(d2[i], key, self.worst, self.worst_key) {
                    self.insert(d2[i], (s + i) as u32, key);
                }
            }
            if inserting {
                self.refresh_worst();
            }
            s += len;
        }
    }
}
