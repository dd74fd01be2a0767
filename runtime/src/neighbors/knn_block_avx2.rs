//! [`super::knn_block_avx512`]'s batched k nearest (8 ≤ k ≤ 16) on 8 lanes, for CPUs
//! with AVX2 + FMA and no AVX-512: there the portable ring search keeps its top 16 in
//! arrays and stalls on store forwarding at every insertion. The same algorithm —
//! gather the squared distances of the query's 3×3×3 block, find a threshold with
//! k … 20 candidates at or below it by bisection, rank those by counting, let further
//! rings join within the k-th distance — with compress-stores done by a permutation
//! table (AVX2 has no `vcompressps`). Same distance arithmetic, order and stopping
//! rule as the ring search, so the same answers bit for bit (tested against it and
//! brute force); where a batch cannot decide, the caller runs the ring search.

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
/// Slack past the last element: whole 8-lane stores and the padding vector.
const SLACK: usize = 16;

/// For each 8-lane mask, the kept lanes packed to the front: `vpermps` by this row
/// then a full store is a compress-store (8 KiB, stays in L1 while queries run).
static COMPRESS: [[u32; 8]; 256] = compress_table();

const fn compress_table() -> [[u32; 8]; 256] {
    let mut t = [[0u32; 8]; 256];
    let mut m = 0;
    while m < 256 {
        let (mut n, mut lane) = (0, 0);
        while lane < 8 {
            if m & (1 << lane) != 0 {
                t[m][n] = lane as u32;
                n += 1;
            }
            lane += 1;
        }
        m += 1;
    }
    t
}

/// Squared distances and sorted-array slots of the candidates, packed, and the
/// query broadcast.
struct Candidates {
    d2: MaybeUninit<[f32; MAX_CANDIDATES + SLACK]>,
    slot: MaybeUninit<[u32; MAX_CANDIDATES + SLACK]>,
    n: usize,
    q: [__m256; 3],
}

/// The lanes below `len` (≤ 8) as an all-ones mask.
#[inline]
#[target_feature(enable = "avx2")]
fn first_lanes(len: usize) -> __m256i {
    let ids = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
    _mm256_cmpgt_epi32(_mm256_set1_epi32(len.min(8) as i32), ids)
}

/// Stores the lanes of `d` and `s` selected by `mask` (8 bits) packed at `dp`, `sp`;
/// writes 8 lanes at each, returns how many were kept.
///
/// # Safety
/// AVX2; `dp` and `sp` are valid for 8 writes.
#[inline]
#[target_feature(enable = "avx2,popcnt")]
unsafe fn compress_store(dp: *mut f32, sp: *mut u32, d: __m256, s: __m256i, mask: i32) -> usize {
    // SAFETY: `mask` < 256 indexes the table; the caller guarantees the stores.
    unsafe {
        let perm = _mm256_loadu_si256(COMPRESS[mask as usize].as_ptr().cast());
        _mm256_storeu_ps(dp, _mm256_permutevar8x32_ps(d, perm));
        _mm256_storeu_si256(sp.cast(), _mm256_permutevar8x32_epi32(s, perm));
    }
    mask.count_ones() as usize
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
    /// AVX2 + FMA; `a ≤ b ≤ grid.n`.
    #[inline]
    #[target_feature(enable = "avx2,fma,popcnt")]
    unsafe fn push_run(&mut self, grid: &KnnGrid, (a, b): (usize, usize), limit: f32) -> bool {
        if self.n + (b - a) > MAX_CANDIDATES {
            return false;
        }
        let (q, limit) = (self.q, _mm256_set1_ps(limit));
        let lane_ids = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
        let (d2p, slotp) = (self.d2p(), self.slotp());
        let mut s = a;
        while s < b {
            let lanes = first_lanes(b - s);
            // SAFETY: masked loads read only lanes below b − s, inside the arrays
            // (b ≤ n ≤ their length); masked-off lanes do not fault.
            let ld = |v: &[f32], c: __m256| unsafe {
                _mm256_sub_ps(_mm256_maskload_ps(v.as_ptr().add(s), lanes), c)
            };
            let (dx, dy, dz) = (ld(&grid.sx, q[0]), ld(&grid.sy, q[1]), ld(&grid.sz, q[2]));
            // (dx² + dy²) + dz², unfused: the arithmetic of every other path.
            let d = _mm256_add_ps(
                _mm256_add_ps(_mm256_mul_ps(dx, dx), _mm256_mul_ps(dy, dy)),
                _mm256_mul_ps(dz, dz),
            );
            let keep = _mm256_and_ps(
                _mm256_cmp_ps::<_CMP_LE_OQ>(d, limit),
                _mm256_castsi256_ps(lanes),
            );
            let ids = _mm256_add_epi32(_mm256_set1_epi32(s as i32), lane_ids);
            // SAFETY: n + 8 ≤ MAX_CANDIDATES + SLACK (n ≤ MAX_CANDIDATES checked above).
            self.n += unsafe {
                compress_store(
                    d2p.add(self.n),
                    slotp.add(self.n),
                    d,
                    ids,
                    _mm256_movemask_ps(keep),
                )
            };
            s += 8;
        }
        true
    }

    /// Keeps the k smallest by (d², tie key), in that order, as elements 0..k;
    /// false where the batch cannot decide (more than 32 candidates at or below the
    /// threshold, or two share a tie key). Needs n ≥ k.
    ///
    /// # Safety
    /// AVX2 + FMA; every stored slot is below `grid.n`.
    #[target_feature(enable = "avx2,fma,popcnt")]
    unsafe fn select(&mut self, grid: &KnnGrid, k: usize) -> bool {
        let n = self.n;
        let (d2p, slotp) = (self.d2p(), self.slotp());
        // SAFETY: n ≤ MAX_CANDIDATES, so the 8-lane padding fits in the slack; then
        // elements 0..n + 8 are written and nothing past them is read.
        let (d2, slot) = unsafe {
            _mm256_storeu_ps(d2p.add(n), _mm256_set1_ps(f32::INFINITY));
            _mm256_storeu_si256(slotp.add(n).cast(), _mm256_setzero_si256());
            (
                std::slice::from_raw_parts(d2p, n + 8),
                std::slice::from_raw_parts(slotp, n + 8),
            )
        };
        let vectors = n.div_ceil(8);
        // SAFETY: v < vectors reads elements below n + 8.
        let vec_d2 = |v: usize| unsafe { _mm256_loadu_ps(d2.as_ptr().add(8 * v)) };
        let count_le = |t: __m256| -> usize {
            (0..vectors)
                .map(|v| {
                    _mm256_movemask_ps(_mm256_cmp_ps::<_CMP_LE_OQ>(vec_d2(v), t)).count_ones()
                        as usize
                })
                .sum()
        };
        // A threshold t with k ≤ count(d² ≤ t) ≤ 20 (or ≤ 32 at worst): bisection
        // on the value, keeping count(≤ lo) < k ≤ count(≤ hi). d² ≥ 0, so zeroed
        // padding lanes leave the maximum unchanged.
        let mut max = _mm256_setzero_ps();
        for v in 0..vectors {
            let lanes = _mm256_castsi256_ps(first_lanes(n - 8 * v));
            max = _mm256_max_ps(max, _mm256_and_ps(vec_d2(v), lanes));
        }
        let half = _mm_max_ps(_mm256_castps256_ps128(max), _mm256_extractf128_ps::<1>(max));
        let half = _mm_max_ps(half, _mm_movehl_ps(half, half));
        let mut hi = _mm_cvtss_f32(_mm_max_ss(half, _mm_movehdup_ps(half)));
        if n > STOP {
            let (mut lo, mut found) = (-1f32, false);
            // First guess: counts grow about as t^1.5 (points spread in volume).
            let aim = (k + STOP) as f32 * 0.5 / n as f32;
            let mut mid = hi * (aim * aim).cbrt();
            for _ in 0..40 {
                if mid <= lo || mid >= hi {
                    break;
                }
                let c = count_le(_mm256_set1_ps(mid));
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
            if !found && count_le(_mm256_set1_ps(hi)) > MAX_RANKED {
                return false;
            }
        }
        // The candidates at or below t (at most 32), with their tie keys; +∞ and
        // u32::MAX pad the rest.
        let tv = _mm256_set1_ps(hi);
        let mut sel_d2 = [f32::INFINITY; MAX_RANKED + SLACK];
        let mut sel_slot = [0u32; MAX_RANKED + SLACK];
        let mut m = 0usize;
        for v in 0..vectors {
            let keep = _mm256_movemask_ps(_mm256_cmp_ps::<_CMP_LE_OQ>(vec_d2(v), tv));
            // SAFETY: m ≤ 32 before every store (the count at t is ≤ 32), so 8 lanes
            // fit in MAX_RANKED + SLACK; `slot` holds n + 8 elements.
            m += unsafe {
                let s = _mm256_loadu_si256(slot.as_ptr().add(8 * v).cast());
                compress_store(
                    sel_d2.as_mut_ptr().add(m),
                    sel_slot.as_mut_ptr().add(m),
                    vec_d2(v),
                    s,
                    keep,
                )
            };
        }
        // The padding lanes the stores past m wrote are reset.
        sel_d2[m..].fill(f32::INFINITY);
        let mut sel_tie = [u32::MAX; MAX_RANKED];
        for (t, &s) in sel_tie.iter_mut().zip(&sel_slot[..m]) {
            *t = grid.sorted_tie[s as usize];
        }
        // Rank = how many candidates come before, by (d², tie key). d² ≥ +0 and
        // finite, so its bits order as signed integers; the tie keys are unsigned:
        // flipped sign bits make a signed compare order them.
        let flip = _mm256_set1_epi32(i32::MIN);
        // SAFETY: 4 × 8 elements of each array (MAX_RANKED = 32).
        let load = |p: *const u32, v: usize| unsafe { _mm256_loadu_si256(p.add(8 * v).cast()) };
        let dv: [__m256i; 4] = std::array::from_fn(|v| load(sel_d2.as_ptr().cast(), v));
        let tkv: [__m256i; 4] =
            std::array::from_fn(|v| _mm256_xor_si256(load(sel_tie.as_ptr(), v), flip));
        let (mut out_d2, mut out_slot) = ([0f32; 16], [0u32; 16]);
        let mut written = 0u32;
        for i in 0..m {
            let di = _mm256_set1_epi32(sel_d2[i].to_bits() as i32);
            let ti = _mm256_set1_epi32((sel_tie[i] ^ 0x8000_0000) as i32);
            let mut rank = 0;
            for v in 0..4 {
                let less = _mm256_or_si256(
                    _mm256_cmpgt_epi32(di, dv[v]),
                    _mm256_and_si256(
                        _mm256_cmpeq_epi32(dv[v], di),
                        _mm256_cmpgt_epi32(ti, tkv[v]),
                    ),
                );
                rank += _mm256_movemask_ps(_mm256_castsi256_ps(less)).count_ones() as usize;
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
        // SAFETY: k ≤ 16 ≤ the arrays' lengths.
        unsafe {
            std::ptr::copy_nonoverlapping(out_d2.as_ptr(), d2p, k);
            std::ptr::copy_nonoverlapping(out_slot.as_ptr(), slotp, k);
        }
        self.n = k;
        true
    }
}

impl BlockCandidates for Candidates {
    #[inline(always)]
    unsafe fn push_run(&mut self, grid: &KnnGrid, run: (usize, usize), limit: f32) -> bool {
        // SAFETY: the trait's contract is the method's.
        unsafe { Candidates::push_run(self, grid, run, limit) }
    }

    #[inline(always)]
    unsafe fn select(&mut self, grid: &KnnGrid, k: usize) -> bool {
        // SAFETY: the trait's contract is the method's.
        unsafe { Candidates::select(self, grid, k) }
    }

    #[inline(always)]
    fn len(&self) -> usize {
        self.n
    }

    #[inline(always)]
    unsafe fn get(&self, i: usize) -> (f32, u32) {
        // SAFETY: i < n, and elements 0..n are initialized.
        unsafe {
            (
                *self.d2.as_ptr().cast::<f32>().add(i),
                *self.slot.as_ptr().cast::<u32>().add(i),
            )
        }
    }
}

/// `KnnGrid::knn` for `8 ≤ k ≤ 16` by batches (`super::knn_block`), or `None` where a
/// batch cannot decide (the caller then runs the ring search).
///
/// # Safety
/// The CPU has AVX2, FMA and POPCNT; `1 ≤ k ≤ 16`, `k ≤ grid.n`,
/// `k ≤ index.len(), dist2.len()`.
#[target_feature(enable = "avx2,fma,popcnt")]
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
        q: q.map(|v| _mm256_set1_ps(v)),
    };
    // SAFETY: the caller's contract.
    unsafe { super::knn_block::knn_block(grid, q, k, &mut cand, index, dist2) }
}
