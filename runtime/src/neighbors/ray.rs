//! Exact k-NN (k ≤ 16) for a sequence of nearby queries, such as the samples of one
//! ray front to back (the renderer's): the same neighbours as [`KnnGrid::knn`]
//! (sorted by distance², then tie key), found from a cached candidate set.
//!
//! The cache is the list of non-empty rows of grid cells (a row: cells x0..=x1 at
//! one (y, z), whose points are contiguous in the grid) of a box around a query and
//! the ray segment ahead of it, gathered once. A query is answered from the cache
//! when the cache proves the answer:
//!
//! * only rows within a bound √u of the query (y/z gap) are scanned, each over the
//!   x-range of cells that can hold a point within √u (the ring search's exact row
//!   pruning, `KnnGrid::pruned_row`), and only points within distance² `u` are
//!   offered to the selection; the previous answer's neighbours, re-measured from the
//!   new query, bound the k-th distance² (a bound that is too small leaves fewer than
//!   k candidates and the query falls through, so any `u` gives the exact answer);
//! * the k-th best is strictly closer (distance², f32 as everywhere in `neighbors`)
//!   than the box's nearest inner face (less the ring search's rounding slack), so
//!   every point outside the box is strictly worse; faces on the grid's boundary
//!   count as infinitely far (no point lies beyond them).
//!
//! Render samples lie up to a few cm off the surface, so a query's ball is large but
//! mostly empty: the ring search pays for every empty row and ring of it, the row
//! list only for the few occupied rows near the surface.
//!
//! Tie keys are taken to be distinct (point indices, or distinct ids given to
//! `KnnGrid::build_with_ids`): equal distances then order the same way here and in
//! the ring search.

use super::{KnnGrid, Selection};

/// Default cache capacity: 4096 non-empty rows (64 KiB per thread).
pub const DEFAULT_RAY_CANDIDATES: usize = 4096;

/// What the cache did (for tuning and tests).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct RayKnnStats {
    /// Queries answered.
    pub queries: u64,
    /// Answered from the box that was already there.
    pub cached: u64,
    /// Boxes gathered.
    pub boxes: u64,
    /// Non-empty rows listed for the gathered boxes.
    pub gathered: u64,
    /// Answered by [`KnnGrid::knn`] instead.
    pub fallbacks: u64,
    /// Rows the cached scans measured.
    pub rows_scanned: u64,
    /// Points the cached scans measured.
    pub points_scanned: u64,
    /// Candidates the cached scans buffered (the AVX-512 scan, which selects as it
    /// measures: the k it kept).
    pub inserted: u64,
}

/// A box of grid cells, inclusive per axis.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
struct CellBox {
    lo: [usize; 3],
    hi: [usize; 3],
}

/// Per-thread cache of candidates for consecutive queries; see the module docs.
pub struct RayKnn {
    capacity: usize,
    /// Non-empty rows of the box: low corner (y, z; world, as `KnnGrid::gap`
    /// computes it) and cell indices.
    corner_y: Vec<f32>,
    corner_z: Vec<f32>,
    row_y: Vec<u32>,
    row_z: Vec<u32>,
    len: usize,
    /// The gathered box (`None`: nothing cached, or the grid was rebuilt).
    cells: Option<CellBox>,
    /// Build count of the grid the cache was gathered from.
    grid_build: u64,
    /// Positions of the last answer's neighbours (`prev_len` of them).
    prev: [[f32; 3]; 16],
    prev_len: usize,
    /// The scan's candidate buffer (kept here: no per-query initialization).
    scan: Box<[(u64, u32); SCAN_BUFFER]>,
    /// The last answer's query and k-th distance, where `prev` is unknown.
    last: Option<([f32; 3], f32)>,
    /// What this cache did since it was made or its stats were reset.
    pub stats: RayKnnStats,
}

impl RayKnn {
    /// A cache of up to `capacity` non-empty rows (allocated here, once).
    pub fn with_capacity(capacity: usize) -> Self {
        RayKnn {
            capacity,
            // Padded to whole 16-lane blocks with far corners (see `gather`).
            corner_y: vec![f32::INFINITY; capacity + 16],
            corner_z: vec![f32::INFINITY; capacity + 16],
            row_y: crate::scratch::resident_vec(capacity + 16),
            row_z: crate::scratch::resident_vec(capacity + 16),
            len: 0,
            cells: None,
            grid_build: u64::MAX,
            prev: [[0.0; 3]; 16],
            prev_len: 0,
            scan: Box::new([(0, 0); SCAN_BUFFER]),
            last: None,
            stats: RayKnnStats::default(),
        }
    }

    /// The most non-empty rows the cache holds (set at construction).
    pub fn capacity(&self) -> usize {
        self.capacity
    }

    /// The `k` nearest points of `grid` to `q`, exactly as [`KnnGrid::knn`] writes
    /// them (same indices, distances² and order); `ahead` is the offset to where the
    /// next queries will be (e.g. a few samples further along the ray): a rebuilt
    /// box covers the segment `q … q + ahead` too.
    pub fn knn(
        &mut self,
        grid: &KnnGrid,
        q: [f32; 3],
        ahead: [f32; 3],
        k: usize,
        index: &mut [u32],
        dist2: &mut [f32],
    ) -> usize {
        let k = k.min(grid.n).min(index.len()).min(dist2.len());
        if grid.build_count != self.grid_build {
            self.grid_build = grid.build_count;
            self.cells = None;
            self.prev_len = 0;
            self.last = None;
        }
        if k == 0 || k > 16 || !q.iter().all(|v| v.is_finite()) {
            return grid.knn(q, k, index, dist2);
        }
        self.stats.queries += 1;
        let u = self.bound(q, k);
        if let Some(cells) = self.cells {
            if self.select(grid, cells, q, k, u, index, dist2) {
                self.stats.cached += 1;
                return k;
            }
        }
        if u.is_finite() {
            // The ball of radius √u around q holds k points; a box around it (and
            // the segment ahead) proves the answer unless rounding interferes.
            let r = u.sqrt() * (1.0 + 1e-3) + 1e-3 * grid.cell;
            let gathered = self.gather(grid, q, ahead, r) || self.gather(grid, q, [0.0; 3], r);
            if gathered {
                let cells = self.cells.expect("just gathered");
                if self.select(grid, cells, q, k, u, index, dist2) {
                    return k;
                }
            }
        }
        self.stats.fallbacks += 1;
        let m = grid.knn(q, k, index, dist2);
        self.prev_len = 0;
        self.last = (m == k).then(|| (q, dist2[m - 1].sqrt()));
        m
    }

    /// An upper bound (heuristic where noted) on the k-th distance² at `q`.
    fn bound(&self, q: [f32; 3], k: usize) -> f32 {
        if self.prev_len >= k {
            let mut u = 0f32;
            for p in &self.prev[..self.prev_len] {
                u = u.max(dist2(*p, q));
            }
            // The k-th best of the previous answer's points bounds the k-th
            // distance; all of them (≥ k) bound it too, a little looser.
            return u * (1.0 + 1e-5);
        }
        match self.last {
            // Triangle inequality from the last answer's ball.
            Some((p, r)) => {
                let s = (r + dist2(p, q).sqrt()) * (1.0 + 1e-5);
                s * s
            }
            None => f32::INFINITY,
        }
    }

    /// Lists the non-empty rows of the cells within `r` (Chebyshev) of the segment
    /// `q … q + ahead`; false (cache emptied) when they exceed its capacity.
    fn gather(&mut self, grid: &KnnGrid, q: [f32; 3], ahead: [f32; 3], r: f32) -> bool {
        self.cells = None;
        self.len = 0;
        let cell = |v: f32, a: usize| -> usize {
            let c = ((v - grid.origin[a]) * grid.inv_cell).max(0.0);
            // Huge values clamp to the last cell.
            (c.min((grid.dims[a] - 1) as f32) as usize).min(grid.dims[a] - 1)
        };
        let lo: [usize; 3] = std::array::from_fn(|a| cell(q[a].min(q[a] + ahead[a]) - r, a));
        let hi: [usize; 3] = std::array::from_fn(|a| cell(q[a].max(q[a] + ahead[a]) + r, a));
        let mut n = 0;
        for z in lo[2]..=hi[2] {
            for y in lo[1]..=hi[1] {
                let (s, e) = grid.run(lo[0] as isize, hi[0] as isize, y as isize, z as isize);
                if s == e {
                    continue;
                }
                if n == self.capacity {
                    return false;
                }
                self.corner_y[n] = grid.origin[1] + y as f32 * grid.cell;
                self.corner_z[n] = grid.origin[2] + z as f32 * grid.cell;
                (self.row_y[n], self.row_z[n]) = (y as u32, z as u32);
                n += 1;
            }
        }
        // Far corners up to the next whole block: the scan reads whole blocks.
        for pad in n..n.next_multiple_of(16) {
            (self.corner_y[pad], self.corner_z[pad]) = (f32::INFINITY, 0.0);
        }
        self.len = n;
        self.cells = Some(CellBox { lo, hi });
        self.stats.boxes += 1;
        self.stats.gathered += n as u64;
        true
    }

    /// Distance from `q` to the nearest point that may lie outside `cells` (∞ when
    /// the box is the whole grid), less rounding slack (as `unvisited_bound`).
    fn outside_distance(grid: &KnnGrid, cells: CellBox, q: [f32; 3]) -> f32 {
        let mut bound = f32::INFINITY;
        for a in 0..3 {
            if cells.lo[a] > 0 {
                let face = grid.origin[a] + cells.lo[a] as f32 * grid.cell;
                bound = bound.min((q[a] - face).max(0.0));
            }
            if cells.hi[a] + 1 < grid.dims[a] {
                let face = grid.origin[a] + (cells.hi[a] + 1) as f32 * grid.cell;
                bound = bound.min((face - q[a]).max(0.0));
            }
        }
        if bound == f32::INFINITY {
            bound
        } else {
            (bound - 1e-4 * grid.cell).max(0.0)
        }
    }

    /// The k best cached candidates within `u` of `q`, written out when they are
    /// provably the k nearest of the whole grid (see the module docs).
    #[allow(clippy::too_many_arguments)]
    fn select(
        &mut self,
        grid: &KnnGrid,
        cells: CellBox,
        q: [f32; 3],
        k: usize,
        u: f32,
        index: &mut [u32],
        dist2: &mut [f32],
    ) -> bool {
        let bound = Self::outside_distance(grid, cells, q);
        // Whole blocks: `gather` pads the list with far corners.
        let n = self.len.next_multiple_of(16);
        let rows = Rows {
            corner: [&self.corner_y[..n], &self.corner_z[..n]],
            y: &self.row_y[..n],
            z: &self.row_z[..n],
            x: (cells.lo[0] as isize, cells.hi[0] as isize),
        };
        #[cfg(target_arch = "x86_64")]
        let (top, work) = if grid.avx512 {
            // SAFETY: `grid.avx512` is set only where the CPU has AVX-512 F/BW/VL/DQ.
            unsafe { select_avx512(grid, &rows, q, k, u) }
        } else {
            select_dispatch(grid, &rows, q, k, u, &mut self.scan)
        };
        #[cfg(not(target_arch = "x86_64"))]
        let (top, work) = select_dispatch(grid, &rows, q, k, u, &mut self.scan);
        self.stats.rows_scanned += work[0];
        self.stats.points_scanned += work[1];
        self.stats.inserted += work[2];
        if top.found < k {
            return false;
        }
        let worst = top.dist2(k - 1);
        if !(bound == f32::INFINITY || worst < bound * bound) {
            return false;
        }
        for j in 0..k {
            let slot = top.slot[j] as usize;
            index[j] = grid.sorted_index[slot];
            dist2[j] = top.dist2(j);
            self.prev[j] = [grid.sx[slot], grid.sy[slot], grid.sz[slot]];
        }
        self.prev_len = k;
        self.last = Some((q, worst.sqrt()));
        true
    }
}

#[inline(always)]
fn dist2(p: [f32; 3], q: [f32; 3]) -> f32 {
    let (dx, dy, dz) = (p[0] - q[0], p[1] - q[1], p[2] - q[2]);
    dx * dx + dy * dy + dz * dz
}

/// The cached rows of a box, as the scan reads them (whole 16-row blocks).
struct Rows<'a> {
    corner: [&'a [f32]; 2],
    y: &'a [u32],
    z: &'a [u32],
    /// The box's cell range along x.
    x: (isize, isize),
}

/// The selection scan compiled for several instruction sets, chosen at run time.
#[multiversion::multiversion(targets(
    "x86_64+avx512f+avx512bw+avx512vl+fma",
    "x86_64+avx2+fma",
    "aarch64+neon"
))]
fn select_dispatch(
    grid: &KnnGrid,
    rows: &Rows<'_>,
    q: [f32; 3],
    k: usize,
    u: f32,
    buf: &mut [(u64, u32); SCAN_BUFFER],
) -> (Best, [u64; 3]) {
    select_inline(grid, rows, q, k, u, buf)
}

/// Candidates kept between compactions of a scan (each compaction keeps the k best
/// and lowers the distance limit to the k-th).
const SCAN_BUFFER: usize = 128;

/// A scan's k best, sorted: `key` = distance² bits ≪ 32 | tie key (distances² are
/// ≥ +0 and not NaN, so the bits order as the values), `slot` the sorted slot.
struct Best {
    found: usize,
    key: [u64; 16],
    slot: [u32; 16],
}

impl Best {
    #[inline(always)]
    fn dist2(&self, j: usize) -> f32 {
        f32::from_bits((self.key[j] >> 32) as u32)
    }
}

/// Keeps the k smallest (by key) of `buf`, sorted, in `buf[..k]`.
#[inline(always)]
fn keep_best(buf: &mut [(u64, u32)], k: usize) {
    if buf.len() > k {
        buf.select_nth_unstable_by_key(k - 1, |e| e.0);
    }
    let m = buf.len().min(k);
    buf[..m].sort_unstable_by_key(|e| e.0);
}

/// Top-k (by distance², tie key) of the listed rows' points within distance² `u`.
/// Candidates within the limit are buffered and the k best selected (one partial
/// sort per buffer, instead of a sorted insertion per candidate).
#[inline(always)]
fn select_inline(
    grid: &KnnGrid,
    rows: &Rows<'_>,
    q: [f32; 3],
    k: usize,
    u: f32,
    buf: &mut [(u64, u32); SCAN_BUFFER],
) -> (Best, [u64; 3]) {
    let mut sel = Buffered {
        buf,
        len: 0,
        limit: u,
        k,
    };
    let [rows_scanned, points] = scan_rows(grid, rows, q, &mut sel);
    let Buffered { buf, len, .. } = sel;
    keep_best(&mut buf[..len], k);
    let mut best = Best {
        found: len.min(k),
        key: [u64::MAX; 16],
        slot: [0; 16],
    };
    for j in 0..best.found {
        (best.key[j], best.slot[j]) = buf[j];
    }
    (best, [rows_scanned, points, len as u64])
}

/// [`select_inline`] with the selection in AVX-512 registers (`Top16Avx512`, as the
/// ring search keeps it): each candidate is inserted in order as it is measured, and
/// the limit falls to the k-th best as soon as k are found, where the portable scan
/// buffers every candidate within `u` and selects once. The same rule (distance²,
/// then tie key) and arithmetic: the same answer.
///
/// # Safety
/// The CPU has AVX-512 F, BW, VL and DQ; 1 ≤ k ≤ 16.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512dq,fma")]
unsafe fn select_avx512(
    grid: &KnnGrid,
    rows: &Rows<'_>,
    q: [f32; 3],
    k: usize,
    u: f32,
) -> (Best, [u64; 3]) {
    // SAFETY: this function's contract.
    let mut top = unsafe { super::top16_avx512::Top16Avx512::new(k, u) };
    let [rows_scanned, points] = scan_rows(grid, rows, q, &mut top);
    let mut best = Best {
        found: top.found(),
        key: [u64::MAX; 16],
        slot: [0; 16],
    };
    let (d2, slot) = top.lanes();
    for j in 0..best.found {
        let tie = grid.sorted_tie[slot[j] as usize] as u64;
        best.key[j] = (d2[j].to_bits() as u64) << 32 | tie;
        best.slot[j] = slot[j];
    }
    let kept = best.found as u64;
    (best, [rows_scanned, points, kept])
}

/// Offers `sel` the points of the listed rows that may lie within its limit
/// (`Selection::worst`, read again before every row) of `q`: rows are skipped by
/// their y/z gap (as `KnnGrid::gap`), then pruned to the reachable x-range
/// (`KnnGrid::pruned_row`). Returns the rows and points scanned.
#[inline(always)]
fn scan_rows<S: Selection>(grid: &KnnGrid, rows: &Rows<'_>, q: [f32; 3], sel: &mut S) -> [u64; 2] {
    let mut work = [0u64; 2];
    let n = rows.corner[0].len().min(rows.corner[1].len());
    let n = n.min(rows.y.len()).min(rows.z.len()) / 16 * 16;
    let cell = (grid.cell, 1e-4 * grid.cell);
    for c in (0..n).step_by(16) {
        #[cfg(target_arch = "x86_64")]
        let mut near = if grid.avx512 {
            // SAFETY: `grid.avx512` is set only where the CPU has AVX-512 F/BW/VL/DQ.
            unsafe { near_rows_avx512(rows, c, q, cell, sel.worst()) }
        } else if grid.avx2 {
            // SAFETY: `grid.avx2` is set only where the CPU has AVX2 and FMA.
            unsafe { near_rows_avx2(rows, c, q, cell, sel.worst()) }
        } else {
            near_rows(rows, c, q, cell, sel.worst())
        };
        #[cfg(not(target_arch = "x86_64"))]
        let mut near = near_rows(rows, c, q, cell, sel.worst());
        while near != 0 {
            let i = near.trailing_zeros() as usize;
            near &= near - 1;
            let (y, z) = (rows.y[c + i] as isize, rows.z[c + i] as isize);
            let pruned = grid.pruned_row(rows.x.0, rows.x.1, y, z, q, sel.worst());
            let Some((x0, x1)) = pruned else {
                continue;
            };
            let (a, b) = grid.run(x0, x1, y, z);
            work[0] += 1;
            work[1] += (b - a) as u64;
            sel.offer(grid, (a, b), q);
        }
    }
    work
}

/// The portable scan's selection: every point within `limit` is buffered; a full
/// buffer keeps its k best and lowers the limit to the k-th.
struct Buffered<'a> {
    buf: &'a mut [(u64, u32); SCAN_BUFFER],
    len: usize,
    limit: f32,
    k: usize,
}

impl Selection for Buffered<'_> {
    #[inline(always)]
    fn full(&self) -> bool {
        self.len >= self.k
    }

    #[inline(always)]
    fn worst(&self) -> f32 {
        self.limit
    }

    /// Points measured as `block_dist2`.
    #[inline(always)]
    fn offer(&mut self, grid: &KnnGrid, (a, b): (usize, usize), q: [f32; 3]) {
        let mut s = a;
        while s < b {
            let e = (s + 16).min(b);
            let d2 = if e - s == 16 {
                full_block_dist2(grid, s, q)
            } else {
                super::block_dist2(grid, s, e, q)
            };
            let mut mask = 0u32;
            for (j, &d) in d2.iter().enumerate() {
                mask |= ((d <= self.limit) as u32) << j;
            }
            mask &= (1u32 << (e - s)) - 1;
            while mask != 0 {
                let j = mask.trailing_zeros() as usize;
                mask &= mask - 1;
                let key = (d2[j].to_bits() as u64) << 32 | grid.sorted_tie[s + j] as u64;
                self.buf[self.len] = (key, (s + j) as u32);
                self.len += 1;
                if self.len == SCAN_BUFFER {
                    keep_best(&mut self.buf[..], self.k);
                    self.len = self.k;
                    self.limit = f32::from_bits((self.buf[self.k - 1].0 >> 32) as u32);
                }
            }
            s = e;
        }
    }
}

/// Which of the 16 rows from `c` may hold a point within distance² `limit` of `q`
/// (their y/z gap, as `KnnGrid::gap`; `(h, slack)`: the cell size and the rounding
/// slack), as a bit mask.
#[inline(always)]
fn near_rows(rows: &Rows<'_>, c: usize, q: [f32; 3], (h, slack): (f32, f32), limit: f32) -> u32 {
    let lo: [&[f32; 16]; 2] =
        std::array::from_fn(|a| rows.corner[a][c..c + 16].try_into().expect("whole blocks"));
    let mut row_d2 = [0f32; 16];
    for a in 0..2 {
        for i in 0..16 {
            // `if` rather than f32::max: plain vector max (no NaN; an infinite
            // padding corner gives an infinite distance).
            let below = lo[a][i] - q[a + 1];
            let above = q[a + 1] - (lo[a][i] + h);
            let g = if below > above { below } else { above };
            let g = g - slack;
            let g = if g > 0.0 { g } else { 0.0 };
            row_d2[i] += g * g;
        }
    }
    let mut near = 0u32;
    for (i, &d) in row_d2.iter().enumerate() {
        near |= ((d <= limit) as u32) << i;
    }
    near
}

/// [`near_rows`] in AVX-512 registers: the same operations in the same order (no
/// fused multiply-add), so the same mask; the compare writes the mask directly, where
/// the portable loop assembles it bit by bit (~12 % of the AVX-512 scan's time). The
/// gap arithmetic is repeated here rather than shared with `near_rows` through an
/// array: sharing it (portable gaps, per-set compare) measured 1.44–1.63 µs per sample
/// against 1.23–1.35 for this form (`ray_knn_timing`, 2026-12-25).
///
/// # Safety
/// The CPU has AVX-512 F; `rows` holds whole 16-row blocks from `c`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[inline]
unsafe fn near_rows_avx512(
    rows: &Rows<'_>,
    c: usize,
    q: [f32; 3],
    (h, slack): (f32, f32),
    limit: f32,
) -> u32 {
    use std::arch::x86_64::*;
    let mut row_d2 = _mm512_setzero_ps();
    for a in 0..2 {
        let lo: &[f32; 16] = rows.corner[a][c..c + 16].try_into().expect("whole blocks");
        // SAFETY: `lo` holds 16 values; the rest are register operations.
        unsafe {
            let lo = _mm512_loadu_ps(lo.as_ptr());
            let qa = _mm512_set1_ps(q[a + 1]);
            let below = _mm512_sub_ps(lo, qa);
            let above = _mm512_sub_ps(qa, _mm512_add_ps(lo, _mm512_set1_ps(h)));
            // No NaN reaches here (finite queries, infinite padding corners), and
            // `max` returns `above` on equality as the portable `if` does.
            let g = _mm512_max_ps(below, above);
            let g = _mm512_sub_ps(g, _mm512_set1_ps(slack));
            let g = _mm512_max_ps(g, _mm512_setzero_ps());
            row_d2 = _mm512_add_ps(row_d2, _mm512_mul_ps(g, g));
        }
    }
    _mm512_cmp_ps_mask::<_CMP_LE_OQ>(row_d2, _mm512_set1_ps(limit)) as u32
}

/// [`near_rows_avx512`] for AVX2: two 8-row halves, the mask from `movemask`.
///
/// # Safety
/// The CPU has AVX2; `rows` holds whole 16-row blocks from `c`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[inline]
unsafe fn near_rows_avx2(
    rows: &Rows<'_>,
    c: usize,
    q: [f32; 3],
    (h, slack): (f32, f32),
    limit: f32,
) -> u32 {
    use std::arch::x86_64::*;
    let mut near = 0u32;
    for half in 0..2 {
        let mut row_d2 = _mm256_setzero_ps();
        for a in 0..2 {
            let lo: &[f32; 8] = rows.corner[a][c + 8 * half..c + 8 * half + 8]
                .try_into()
                .expect("whole blocks");
            // SAFETY: `lo` holds 8 values; the rest are register operations.
            unsafe {
                let lo = _mm256_loadu_ps(lo.as_ptr());
                let qa = _mm256_set1_ps(q[a + 1]);
                let below = _mm256_sub_ps(lo, qa);
                let above = _mm256_sub_ps(qa, _mm256_add_ps(lo, _mm256_set1_ps(h)));
                // As the AVX-512 twin: `max` returns its second operand unless the
                // first is greater, as the portable `if` does.
                let g = _mm256_max_ps(below, above);
                let g = _mm256_sub_ps(g, _mm256_set1_ps(slack));
                let g = _mm256_max_ps(g, _mm256_setzero_ps());
                row_d2 = _mm256_add_ps(row_d2, _mm256_mul_ps(g, g));
            }
        }
        let le = _mm256_cmp_ps::<_CMP_LE_OQ>(row_d2, _mm256_set1_ps(limit));
        near |= (_mm256_movemask_ps(le) as u32) << (8 * half);
    }
    near
}

/// `block_dist2` of a whole block of 16 (fixed length: the loop vectorizes).
#[inline(always)]
fn full_block_dist2(grid: &KnnGrid, s: usize, q: [f32; 3]) -> [f32; 16] {
    let xs: &[f32; 16] = grid.sx[s..s + 16].try_into().expect("16");
    let ys: &[f32; 16] = grid.sy[s..s + 16].try_into().expect("16");
    let zs: &[f32; 16] = grid.sz[s..s + 16].try_into().expect("16");
    let mut d2 = [0f32; 16];
    for i in 0..16 {
        let (dx, dy, dz) = (xs[i] - q[0], ys[i] - q[1], zs[i] - q[2]);
        d2[i] = dx * dx + dy * dy + dz * dz;
    }
    d2
}
