//! Nearest-member queries in batches that share candidates: the Neighbor-Attender
//! asks for the nearest anchor of every point, the anchors are a subset of the
//! points, and the points of one cell share the anchors of that cell's 3×3×3 block.
//! With queries in the point grid's cell order, a block's anchors are gathered once
//! per cell (~4 points) instead of walking rings of an anchor grid per query.
//! Exact when it answers: the block's nearest member is the answer when it is closer
//! than the block's faces (no unvisited point can be closer); otherwise it declines
//! and the caller runs the plain query on its subset grid.

use super::{before, KnnGrid};

/// Candidates of one cell's 3×3×3 block, sized once.
pub struct NearestCache {
    /// Cached cell, `usize::MAX` when none.
    cell: usize,
    /// Candidates, or [`OVERFLOW`] when the block holds more than fit.
    n: usize,
    x: Vec<f32>,
    y: Vec<f32>,
    z: Vec<f32>,
    /// Member ids: the answer and the tie-break key.
    id: Vec<u32>,
    /// Faces of the block per axis (±∞ where no cells lie beyond).
    lo: [f32; 3],
    hi: [f32; 3],
}

const OVERFLOW: usize = usize::MAX;

impl NearestCache {
    /// A cache for blocks of up to `capacity` candidates (allocated here, once).
    pub fn new(capacity: usize) -> Self {
        // 16 slots of slack: the vector compaction stores whole 16-lane chunks.
        let len = capacity + 16;
        NearestCache {
            cell: usize::MAX,
            n: 0,
            x: vec![0.0; len],
            y: vec![0.0; len],
            z: vec![0.0; len],
            id: vec![0; len],
            lo: [0.0; 3],
            hi: [0.0; 3],
        }
    }

    /// Forgets the cached block: required whenever the grid is rebuilt.
    pub fn reset(&mut self) {
        self.cell = usize::MAX;
    }
}

impl KnnGrid {
    /// The nearest member of a subset of the indexed points: `member[s]` is the
    /// subset id of the point in slot s of [`KnnGrid::cell_order`] (so a block reads
    /// it contiguously), or `u32::MAX`; nearest by (distance², id). `None` when
    /// the cached block cannot prove its answer (then query the subset's own grid).
    /// Queries should come in cell order; the cache must be [`NearestCache::reset`]
    /// after each rebuild or change of `member`.
    pub fn nearest_member_cached(
        &self,
        q: [f32; 3],
        member: &[u32],
        cache: &mut NearestCache,
    ) -> Option<(u32, f32)> {
        if self.n == 0 {
            return None;
        }
        let c = [self.coord(&q, 0), self.coord(&q, 1), self.coord(&q, 2)];
        let cell = (c[2] * self.dims[1] + c[1]) * self.dims[0] + c[0];
        if cache.cell != cell {
            self.fill_block(c, member, cache);
            cache.cell = cell;
        }
        if cache.n == OVERFLOW || cache.n == 0 {
            return None;
        }
        let (id, d) = self.nearest_cached(cache, q);
        let mut bound = f32::INFINITY;
        for a in 0..3 {
            bound = bound.min(q[a] - cache.lo[a]).min(cache.hi[a] - q[a]);
        }
        let bound = (bound - 1e-4 * self.cell).max(0.0);
        (d < bound * bound).then_some((id, d))
    }

    /// The cache's nearest candidate (member id, distance²).
    fn nearest_cached(&self, cache: &NearestCache, q: [f32; 3]) -> (u32, f32) {
        #[cfg(target_arch = "x86_64")]
        if self.avx512 {
            // SAFETY: AVX-512 was detected when the grid was made.
            return unsafe { nearest_in_avx512(cache, q) };
        }
        #[cfg(target_arch = "x86_64")]
        if self.avx2 {
            // SAFETY: AVX2 was detected when the grid was made (or its set capped).
            return unsafe { nearest_in_avx2(cache, q) };
        }
        let (best, d) = nearest_in(cache, q);
        (cache.id[best], d)
    }

    /// Copies the members among the points of the 3×3×3 cells around cell `c` into
    /// `cache`.
    fn fill_block(&self, c: [usize; 3], member: &[u32], cache: &mut NearestCache) {
        let cap = cache.x.len() - 16;
        let lo_c = c.map(|v| v.saturating_sub(1));
        let hi_c = [0, 1, 2].map(|a| (c[a] + 1).min(self.dims[a] - 1));
        let mut n = 0;
        for z in lo_c[2]..=hi_c[2] {
            for y in lo_c[1]..=hi_c[1] {
                let (a, b) = self.run(lo_c[0] as isize, hi_c[0] as isize, y as isize, z as isize);
                if n + (b - a) > cap {
                    cache.n = OVERFLOW;
                    return;
                }
                #[cfg(target_arch = "x86_64")]
                if self.avx512 {
                    // SAFETY: AVX-512 was detected; n + (b − a) ≤ cap leaves the 16
                    // slots of slack the chunked stores need.
                    n = unsafe { compact_members(self, a..b, member, cache, n) };
                    continue;
                }
                // Branch-free compaction: write every point, advance past members only
                // (membership is unpredictable, ~1 in 4).
                for s in a..b {
                    let id = member[s];
                    (cache.x[n], cache.y[n], cache.z[n]) = (self.sx[s], self.sy[s], self.sz[s]);
                    cache.id[n] = id;
                    n += (id != u32::MAX) as usize;
                }
            }
        }
        // Pad to whole 16-lane chunks with points at infinity (never the nearest).
        let padded = n.div_ceil(16) * 16;
        if padded > cap {
            cache.n = OVERFLOW;
            return;
        }
        cache.x[n..padded].fill(f32::INFINITY);
        cache.y[n..padded].fill(f32::INFINITY);
        cache.z[n..padded].fill(f32::INFINITY);
        cache.id[n..padded].fill(u32::MAX);
        cache.n = n;
        for a in 0..3 {
            cache.lo[a] = if c[a] >= 1 {
                self.origin[a] + (c[a] - 1) as f32 * self.cell
            } else {
                f32::NEG_INFINITY
            };
            cache.hi[a] = if c[a] + 2 < self.dims[a] {
                self.origin[a] + (c[a] + 2) as f32 * self.cell
            } else {
                f32::INFINITY
            };
        }
    }
}

/// Appends the members among grid slots `slots` to the cache from position `n`, 16
/// slots at a time (masked loads, register compress, whole-chunk stores); returns
/// the new count. The same result as the scalar loop in `fill_block`.
///
/// # Safety
/// The CPU has AVX-512F; the cache has 16 slots beyond `n + slots.len()`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn compact_members(
    grid: &KnnGrid,
    slots: std::ops::Range<usize>,
    member: &[u32],
    cache: &mut NearestCache,
    mut n: usize,
) -> usize {
    use std::arch::x86_64::*;
    let mut s = slots.start;
    while s < slots.end {
        let len = (slots.end - s).min(16);
        let lanes = ((1u32 << len) - 1) as u16;
        let ids = _mm512_maskz_loadu_epi32(lanes, member.as_ptr().add(s).cast());
        let keep = _mm512_mask_cmpneq_epi32_mask(lanes, ids, _mm512_set1_epi32(-1));
        let ids = _mm512_maskz_compress_epi32(keep, ids);
        _mm512_storeu_si512(cache.id.as_mut_ptr().add(n).cast(), ids);
        for (src, dst) in [
            (&grid.sx, &mut cache.x),
            (&grid.sy, &mut cache.y),
            (&grid.sz, &mut cache.z),
        ] {
            let v = _mm512_maskz_loadu_ps(lanes, src.as_ptr().add(s));
            _mm512_storeu_ps(dst.as_mut_ptr().add(n), _mm512_maskz_compress_ps(keep, v));
        }
        n += keep.count_ones() as usize;
        s += len;
    }
    n
}

/// [`nearest_in`] in AVX-512 registers, returning the member id: lane-wise minima by
/// (distance², id), then the smallest distance over the lanes and the smallest id
/// among the lanes that hold it (the order is total: the same answer, and the same
/// distance arithmetic).
///
/// # Safety
/// The CPU has AVX-512F; the cache holds `n ≥ 1` candidates padded to 16.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn nearest_in_avx512(cache: &NearestCache, q: [f32; 3]) -> (u32, f32) {
    use std::arch::x86_64::*;
    let (qx, qy, qz) = (
        _mm512_set1_ps(q[0]),
        _mm512_set1_ps(q[1]),
        _mm512_set1_ps(q[2]),
    );
    let (mut best_d, mut best_id) = (_mm512_set1_ps(f32::INFINITY), _mm512_set1_epi32(-1));
    for c in (0..cache.n).step_by(16) {
        let dx = _mm512_sub_ps(_mm512_loadu_ps(cache.x.as_ptr().add(c)), qx);
        let dy = _mm512_sub_ps(_mm512_loadu_ps(cache.y.as_ptr().add(c)), qy);
        let dz = _mm512_sub_ps(_mm512_loadu_ps(cache.z.as_ptr().add(c)), qz);
        // (dx² + dy²) + dz², unfused: `nearest_in`'s arithmetic.
        let d = _mm512_add_ps(
            _mm512_add_ps(_mm512_mul_ps(dx, dx), _mm512_mul_ps(dy, dy)),
            _mm512_mul_ps(dz, dz),
        );
        let id = _mm512_loadu_si512(cache.id.as_ptr().add(c).cast());
        let closer = _mm512_cmp_ps_mask::<_CMP_LT_OQ>(d, best_d);
        let tie =
            _mm512_cmp_ps_mask::<_CMP_EQ_OQ>(d, best_d) & _mm512_cmplt_epu32_mask(id, best_id);
        let better = closer | tie;
        best_d = _mm512_mask_blend_ps(better, best_d, d);
        best_id = _mm512_mask_blend_epi32(better, best_id, id);
    }
    let d = _mm512_reduce_min_ps(best_d);
    let at = _mm512_cmp_ps_mask::<_CMP_EQ_OQ>(best_d, _mm512_set1_ps(d));
    (_mm512_mask_reduce_min_epu32(at, best_id), d)
}

/// [`nearest_in`] on 8 lanes (AVX2), returning the member id: lane-wise minima by
/// (distance², id), then the smallest distance and the smallest id among the lanes
/// that hold it. The order is total, so the answer is [`nearest_in`]'s; the same
/// distance arithmetic.
///
/// # Safety
/// The CPU has AVX2; the cache holds `n ≥ 1` candidates padded to 16 (so to 8).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn nearest_in_avx2(cache: &NearestCache, q: [f32; 3]) -> (u32, f32) {
    use std::arch::x86_64::*;
    let (qx, qy, qz) = (
        _mm256_set1_ps(q[0]),
        _mm256_set1_ps(q[1]),
        _mm256_set1_ps(q[2]),
    );
    // Ids compare unsigned: flipped sign bits make the signed compare do it.
    let flip = _mm256_set1_epi32(i32::MIN);
    let (mut best_d, mut best_id) = (_mm256_set1_ps(f32::INFINITY), _mm256_set1_epi32(-1));
    for c in (0..cache.n).step_by(8) {
        // SAFETY: c + 8 ≤ n rounded up to 16 ≤ the cache's padded length.
        let (x, y, z, id) = unsafe {
            (
                _mm256_loadu_ps(cache.x.as_ptr().add(c)),
                _mm256_loadu_ps(cache.y.as_ptr().add(c)),
                _mm256_loadu_ps(cache.z.as_ptr().add(c)),
                _mm256_loadu_si256(cache.id.as_ptr().add(c).cast()),
            )
        };
        let (dx, dy, dz) = (
            _mm256_sub_ps(x, qx),
            _mm256_sub_ps(y, qy),
            _mm256_sub_ps(z, qz),
        );
        // (dx² + dy²) + dz², unfused: `nearest_in`'s arithmetic.
        let d = _mm256_add_ps(
            _mm256_add_ps(_mm256_mul_ps(dx, dx), _mm256_mul_ps(dy, dy)),
            _mm256_mul_ps(dz, dz),
        );
        let closer = _mm256_castps_si256(_mm256_cmp_ps::<_CMP_LT_OQ>(d, best_d));
        let same = _mm256_castps_si256(_mm256_cmp_ps::<_CMP_EQ_OQ>(d, best_d));
        let lower_id =
            _mm256_cmpgt_epi32(_mm256_xor_si256(best_id, flip), _mm256_xor_si256(id, flip));
        let better = _mm256_or_si256(closer, _mm256_and_si256(same, lower_id));
        best_d = _mm256_blendv_ps(best_d, d, _mm256_castsi256_ps(better));
        best_id = _mm256_blendv_epi8(best_id, id, better);
    }
    let (mut ds, mut ids) = ([0f32; 8], [0u32; 8]);
    // SAFETY: 8 values each.
    unsafe {
        _mm256_storeu_ps(ds.as_mut_ptr(), best_d);
        _mm256_storeu_si256(ids.as_mut_ptr().cast(), best_id);
    }
    let mut j = 0;
    for l in 1..8 {
        if before(ds[l], ids[l], ds[j], ids[j]) {
            j = l;
        }
    }
    (ids[j], ds[j])
}

/// Nearest cached candidate by (distance², tie key): its slot and distance².
/// Lane-wise running minima over 16-wide chunks (the block is padded with points at
/// infinity), then one 16-lane reduction.
#[multiversion::multiversion(targets(
    "x86_64+avx512f+avx512bw+avx512vl+fma",
    "x86_64+avx2+fma",
    "aarch64+neon"
))]
fn nearest_in(cache: &NearestCache, q: [f32; 3]) -> (usize, f32) {
    let chunks = cache.n.div_ceil(16);
    let (mut best_d, mut best_key, mut best) = ([f32::INFINITY; 16], [u32::MAX; 16], [0u32; 16]);
    for c in 0..chunks {
        let r = c * 16..c * 16 + 16;
        let (xs, ys, zs, ts) = (
            &cache.x[r.clone()],
            &cache.y[r.clone()],
            &cache.z[r.clone()],
            &cache.id[r],
        );
        for l in 0..16 {
            let (dx, dy, dz) = (xs[l] - q[0], ys[l] - q[1], zs[l] - q[2]);
            let d = dx * dx + dy * dy + dz * dz;
            let better = (d < best_d[l]) | ((d == best_d[l]) & (ts[l] < best_key[l]));
            best_d[l] = if better { d } else { best_d[l] };
            best_key[l] = if better { ts[l] } else { best_key[l] };
            best[l] = if better { (c * 16 + l) as u32 } else { best[l] };
        }
    }
    let mut j = 0;
    for l in 1..16 {
        if before(best_d[l], best_key[l], best_d[j], best_key[j]) {
            j = l;
        }
    }
    (best[j] as usize, best_d[j])
}
