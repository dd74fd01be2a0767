//! The k nearest (8 ≤ k ≤ 16) in batches, without the insertion chain of
//! [`super::top16_avx512`]: gather the squared distances of the query's 3×3×3 block
//! of cells (compress-stores), find a distance t with k … 32 candidates at or below
//! it (bisection on the value: a compare and a popcount per 16 candidates), and rank
//! those by (distance², tie key) by counting. Where the block cannot prove the
//! answer (about a third of the queries on a table-top cloud), the next rings'
//! candidates within the k-th distance join the k found and are ranked again, until
//! the ring search's stopping bound holds. Same distance arithmetic, order and
//! stopping rule as the ring search, so the same answers bit for bit (tested).
//! Dense blocks, many equal distances or tie keys fall back to the ring search.

use std::arch::x86_64::*;
use std::mem::MaybeUninit;

use super::knn_block::BlockCandidates;
use super::KnnGrid;

/// Candidates a batch may hold (27 cells of ~8 points, with room for dense ones).
const MAX_CANDIDATES: usize = 1024;
/// Most candidates ranked by counting.
const MAX_RANKED: usize = 32;
/// The bisection stops at this many candidates or fewer.
const STOP: usize = 20;

/// Squared distances and sorted-array slots of the candidates, packed, with room
/// for a 16-lane padding vector, and the query broadcast.
struct Candidates {
    d2: MaybeUninit<[f32; MAX_CANDIDATES + 16]>,
    slot: MaybeUninit<[u32; MAX_CANDIDATES + 16]>,
    n: usize,
    q: [__m512; 3],
}

impl Candidates {
    fn d2p(&mut self) -> *mut f32 {
        self.d2.as_mut_ptr().cast()
    }

    fn slotp(&mut self) -> *mut u32 {
        self.slot.as_mut_ptr().cast()
    }

    /// Appends the points of sorted slots a..b with d² ≤ `limit`; false (nothing
    /// appended past capacity) where they might not fit.
    ///
    /// # Safety
    /// As [`BlockCandidates::push_run`] (the CPU has AVX-512 F/BW/VL/DQ).
    #[inline]
    #[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512dq,popcnt")]
    unsafe fn push_run(&mut self, grid: &KnnGrid, (a, b): (usize, usize), limit: f32) -> bool {
        if self.n + (b - a) > MAX_CANDIDATES {
            return false;
        }
        let (q, limit) = (self.q, _mm512_set1_ps(limit));
        let lane_ids = _mm512_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15);
        let (d2p, slotp) = (self.d2p(), self.slotp());
        let mut s = a;
        while s < b {
            let lanes = ((1u32 << (b - s).min(16)) - 1) as u16;
            let ld = |v: &[f32], c: __m512| {
                _mm512_sub_ps(_mm512_maskz_loadu_ps(lanes, v.as_ptr().add(s)), c)
            };
            let (dx, dy, dz) = (ld(&grid.sx, q[0]), ld(&grid.sy, q[1]), ld(&grid.sz, q[2]));
            // (dx² + dy²) + dz², unfused: the arithmetic of every other path.
            let d = _mm512_add_ps(
                _mm512_add_ps(_mm512_mul_ps(dx, dx), _mm512_mul_ps(dy, dy)),
                _mm512_mul_ps(dz, dz),
            );
            let keep = _mm512_mask_cmp_ps_mask::<_CMP_LE_OQ>(lanes, d, limit);
            let ids = _mm512_add_epi32(_mm512_set1_epi32(s as i32), lane_ids);
            _mm512_mask_compressstoreu_ps(d2p.add(self.n).cast(), keep, d);
            _mm512_mask_compressstoreu_epi32(slotp.add(self.n).cast(), keep, ids);
            self.n += keep.count_ones() as usize;
            s += 16;
        }
        true
    }

    /// Keeps the k smallest by (d², tie key), in that order, as elements 0..k;
    /// false where the batch cannot decide (more than 32 candidates tie at the k-th
    /// distance, or two share a tie key). Needs n ≥ k.
    ///
    /// # Safety
    /// As [`BlockCandidates::select`] (the CPU has AVX-512 F/BW/VL/DQ).
    #[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512dq,popcnt")]
    unsafe fn select(&mut self, grid: &KnnGrid, k: usize) -> bool {
        let n = self.n;
        let (d2p, slotp) = (self.d2p(), self.slotp());
        _mm512_storeu_ps(d2p.add(n), _mm512_set1_ps(f32::INFINITY));
        _mm512_storeu_si512(slotp.add(n).cast(), _mm512_setzero_si512());
        // SAFETY: elements 0..n + 16 are written; nothing past them is read.
        let (d2, slot) = (
            std::slice::from_raw_parts(d2p, n + 16),
            std::slice::from_raw_parts(slotp, n + 16),
        );
        let vectors = n.div_ceil(16);
        let vec_d2 = |v: usize| _mm512_loadu_ps(d2.as_ptr().add(16 * v));
        let count_le = |t: __m512| -> usize {
            (0..vectors)
                .map(|v| _mm512_cmp_ps_mask::<_CMP_LE_OQ>(vec_d2(v), t).count_ones() as usize)
                .sum()
        };
        // A threshold t with k ≤ count(d² ≤ t) ≤ 32: bisection on the value,
        // keeping count(≤ lo) < k ≤ count(≤ hi).
        let mut max = _mm512_setzero_ps();
        for v in 0..vectors {
            let lanes = ((1u32 << (n - 16 * v).min(16)) - 1) as u16;
            max = _mm512_mask_max_ps(max, lanes, max, vec_d2(v));
        }
        let mut hi = _mm512_reduce_max_ps(max);
        if n > STOP {
            let (mut lo, mut found) = (-1f32, false);
            // First guess: counts grow about as t^1.5 (points spread in volume).
            let aim = (k + STOP) as f32 * 0.5 / n as f32;
            let mut mid = hi * (aim * aim).cbrt();
            for _ in 0..40 {
                if mid <= lo || mid >= hi {
                    break;
                }
                let c = count_le(_mm512_set1_ps(mid));
                if c >= k {
                    hi = mid;
                    if c <= STOP {
                        found = true;
                        break;
                    }
                } else {
                    lo = mid;
                }
                mid = if lo < 0.0 { hi * 0.5 } else { 0.5 * (lo + hi) };
            }
            if !found && count_le(_mm512_set1_ps(hi)) > MAX_RANKED {
                return false;
            }
        }
        // The candidates at or below t, with their tie keys (+∞ / u32::MAX pads).
        let tv = _mm512_set1_ps(hi);
        let mut sel_d2 = [f32::INFINITY; MAX_RANKED + 16];
        let mut sel_slot = [0u32; MAX_RANKED + 16];
        let mut m = 0usize;
        for v in 0..vectors {
            let keep = _mm512_cmp_ps_mask::<_CMP_LE_OQ>(vec_d2(v), tv);
            let s = _mm512_loadu_si512(slot.as_ptr().add(16 * v).cast());
            _mm512_mask_compressstoreu_ps(sel_d2.as_mut_ptr().add(m).cast(), keep, vec_d2(v));
            _mm512_mask_compressstoreu_epi32(sel_slot.as_mut_ptr().add(m).cast(), keep, s);
            m += keep.count_ones() as usize;
        }
        let mut sel_tie = [u32::MAX; MAX_RANKED];
        for (t, &s) in sel_tie.iter_mut().zip(&sel_slot[..m]) {
            *t = grid.sorted_tie[s as usize];
        }
        // Rank = how many candidates come before, by (d², tie key); d² ≥ +0 and
        // finite, so its bits order as its values.
        let load = |p: *const u32| _mm512_loadu_si512(p.cast());
        let dv = [
            load(sel_d2.as_ptr().cast()),
            load(sel_d2.as_ptr().add(16).cast()),
        ];
        let tv = [load(sel_tie.as_ptr()), load(sel_tie.as_ptr().add(16))];
        let (mut out_d2, mut out_slot) = ([0f32; 16], [0u32; 16]);
        let mut written = 0u32;
        for i in 0..m {
            let di = _mm512_set1_epi32(sel_d2[i].to_bits() as i32);
            let ti = _mm512_set1_epi32(sel_tie[i] as i32);
            let mut rank = 0;
            for v in 0..2 {
                let less = _mm512_cmplt_epu32_mask(dv[v], di)
                    | (_mm512_cmpeq_epu32_mask(dv[v], di) & _mm512_cmplt_epu32_mask(tv[v], ti));
                rank += less.count_ones() as usize;
            }
            if rank < k {
                out_d2[rank] = sel_d2[i];
                out_slot[rank] = sel_slot[i];
                written |= 1 << rank;
            }
        }
        if written != (1u32 << k) - 1 {
            return false; // equal tie keys: not a strict order
        }
        std::ptr::copy_nonoverlapping(out_d2.as_ptr(), d2p, k);
        std::ptr::copy_nonoverlapping(out_slot.as_ptr(), slotp, k);
        self.n = k;
        true
    }
}

impl BlockCandidates for Candidates {
    #[inline(always)]
    unsafe fn push_run(&mut self, grid: &KnnGrid, run: (usize, usize), limit: f32) -> bool {
        Candidates::push_run(self, grid, run, limit)
    }

    #[inline(always)]
    unsafe fn select(&mut self, grid: &KnnGrid, k: usize) -> bool {
        Candidates::select(self, grid, k)
    }

    #[inline(always)]
    fn len(&self) -> usize {
        self.n
    }

    #[inline(always)]
    unsafe fn get(&self, i: usize) -> (f32, u32) {
        (
            *self.d2.as_ptr().cast::<f32>().add(i),
            *self.slot.as_ptr().cast::<u32>().add(i),
        )
    }
}

/// `KnnGrid::knn` for `8 ≤ k ≤ 16` by batches (`super::knn_block`), or `None` where a
/// batch cannot decide (the caller then runs the ring search).
///
/// # Safety
/// The CPU has AVX-512 F, BW, VL and DQ; `1 ≤ k ≤ 16`, `k ≤ index.len(), dist2.len()`.
#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512dq,popcnt")]
pub(super) unsafe fn knn_block(
    grid: &KnnGrid,
    q: [f32; 3],
    k: usize,
    index: &mut [u32],
    dist2: &mut [f32],
) -> Option<usize> {
    let mut cand = Candidates {
        d2: MaybeUninit::uninit(),
        slot: MaybeUninit::uninit(),
        n: 0,
        q: q.map(|v| _mm512_set1_ps(v)),
    };
    super::knn_block::knn_block(grid, q, k, &mut cand, index, dist2)
}
