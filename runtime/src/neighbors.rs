//! Exact k-nearest-neighbour search on a uniform grid (cell list), on buffers sized
//! once for a maximum point count.
//!
//! Build: a counting sort of the points by cell (O(n), no allocation). The cell size
//! starts as the smallest that keeps the cell count within budget (8 cells per point
//! of capacity) and grows until occupied cells hold a target number of points on average (≈ k/2), whether
//! the cloud is volumetric or a surface (what depth cameras produce). It depends on
//! the points alone, never on an earlier build, so results and their order are a
//! function of the input.
//!
//! Query: Chebyshev rings of cells around the query's cell; after each ring, stop
//! once the k-th best distance is below the distance from the query to the nearest
//! unvisited cell. Exact, ties broken by index; degenerate clouds (all points equal,
//! far outliers) stay correct and only get slower.

use crate::error::InputError;
use crate::kernels::KernelSet;

#[cfg(target_arch = "x86_64")]
mod knn_block;
#[cfg(target_arch = "x86_64")]
mod knn_block_avx2;
#[cfg(target_arch = "x86_64")]
mod knn_block_avx512;
mod nearest_block;
mod ray;
#[cfg(target_arch = "x86_64")]
mod top16_avx512;
pub use nearest_block::NearestCache;
pub use ray::{RayKnn, RayKnnStats, DEFAULT_RAY_CANDIDATES};

/// Mean points per occupied cell the build aims for, by default (16-NN queries).
/// Measured on a table-top cloud: 4 beat 2.5, 5, 8 and 12 with the ring search;
/// with the batched search (`knn_block_avx512`) 8 beats 3, 4 and 6 (fewer
/// queries need a second ring, a smaller cell table to build and to miss in).
pub const DEFAULT_OCCUPANCY: f32 = 8.0;

/// Largest k a query supports.
pub const MAX_K: usize = 64;

/// Neighbours are ordered by (squared distance, index).
#[inline]
fn before(d2a: f32, ia: u32, d2b: f32, ib: u32) -> bool {
    d2a < d2b || (d2a == d2b && ia < ib)
}

/// Exact k-NN (k ≤ [`MAX_K`]) over up to a fixed number of points on a uniform grid of
/// cells; every buffer is allocated at construction, so a build makes no allocation.
pub struct KnnGrid {
    max_points: usize,
    occupancy: f32,
    max_cells: usize,
    n: usize,
    origin: [f32; 3],
    cell: f32,
    inv_cell: f32,
    dims: [usize; 3],
    /// Prefix sums of cell counts: points of cell c are `sorted[start[c]..start[c+1]]`.
    start: Vec<u32>,
    /// One bit per (y, z) row of cells: whether the row holds any point. Rings far
    /// out (sparse regions, isolated points) cross mostly empty rows; the bitmap
    /// stays in cache where `start` (up to 8 cells per point) does not.
    row_occupied: Vec<u64>,
    /// Sorted positions, structure of arrays (distance loops vectorize).
    sx: Vec<f32>,
    sy: Vec<f32>,
    sz: Vec<f32>,
    sorted_index: Vec<u32>,
    /// Tie-break key per sorted slot: the point's index, or the caller's id for it.
    sorted_tie: Vec<u32>,
    point_cell: Vec<u32>,
    /// One bit per cell: the cell-size search's occupancy passes (a bitmap stays in
    /// cache where the counts in `start` do not, so a pass costs little more than the
    /// cell arithmetic).
    occupied_bits: Vec<u64>,
    /// Queries with k ≤ 16 keep their selection in AVX-512 registers.
    avx512: bool,
    /// Where not `avx512`: queries with 8 ≤ k ≤ 16 run the AVX2 batched search.
    avx2: bool,
    /// Builds so far: caches of a grid's points ([`RayKnn`]) notice a rebuild.
    build_count: u64,
}

impl KnnGrid {
    /// Reserves every buffer for up to `max_points` points.
    pub fn with_capacity(max_points: usize) -> Self {
        Self::with_occupancy(max_points, DEFAULT_OCCUPANCY)
    }

    /// As [`KnnGrid::with_capacity`], aiming at `occupancy` points per occupied cell
    /// (≈ k/2 for k-NN queries; ~2 for nearest-point queries).
    pub fn with_occupancy(max_points: usize, occupancy: f32) -> Self {
        let max_cells = (8 * max_points).max(8);
        let mut grid = KnnGrid {
            max_points,
            occupancy: occupancy.max(1.0),
            max_cells,
            n: 0,
            origin: [0.0; 3],
            cell: 1.0,
            inv_cell: 1.0,
            dims: [1; 3],
            start: vec![0; max_cells + 1],
            row_occupied: vec![0; max_cells.div_ceil(64)],
            sx: vec![0.0; max_points],
            sy: vec![0.0; max_points],
            sz: vec![0.0; max_points],
            sorted_index: vec![0; max_points],
            sorted_tie: vec![0; max_points],
            point_cell: vec![0; max_points],
            occupied_bits: vec![0; max_cells.div_ceil(64)],
            avx512: false,
            avx2: false,
            build_count: 0,
        };
        // The fastest set the CPU has and the active `KernelChoice` allows.
        grid.set_kernel_set(KernelSet::Avx512);
        grid
    }

    /// The most points a build takes (set at construction).
    pub fn capacity(&self) -> usize {
        self.max_points
    }

    /// Points of the last build.
    pub fn len(&self) -> usize {
        self.n
    }

    /// Whether the last build had no point.
    pub fn is_empty(&self) -> bool {
        self.n == 0
    }

    /// Indexes `points`. Non-finite coordinates and counts above capacity are errors.
    pub fn build(&mut self, points: &[[f32; 3]]) -> Result<(), InputError> {
        self.build_with_ids(points, None)
    }

    /// As [`KnnGrid::build`]; equal distances are broken by `ids[i]` instead of `i`
    /// (for points stored in a permuted order that must keep the original tie rule).
    /// Results are still indices into `points`.
    pub fn build_with_ids(
        &mut self,
        points: &[[f32; 3]],
        ids: Option<&[u32]>,
    ) -> Result<(), InputError> {
        let n = points.len();
        if let Some(ids) = ids {
            assert!(ids.len() >= n, "one id per point");
        }
        if n > self.max_points {
            return Err(InputError::OverCapacity {
                what: "neighbour search",
                count: n,
                capacity: self.max_points,
            });
        }
        let mut lo = [f32::INFINITY; 3];
        let mut hi = [f32::NEG_INFINITY; 3];
        for (i, p) in points.iter().enumerate() {
            if !(p[0].is_finite() && p[1].is_finite() && p[2].is_finite()) {
                return Err(InputError::NonFinite {
                    what: "neighbour search positions",
                    index: i,
                });
            }
            for a in 0..3 {
                lo[a] = lo[a].min(p[a]);
                hi[a] = hi[a].max(p[a]);
            }
        }
        self.n = n;
        self.build_count = self.build_count.wrapping_add(1);
        if n == 0 {
            self.dims = [1; 3];
            self.start[0] = 0;
            self.start[1] = 0;
            self.row_occupied[0] = 0;
            return Ok(());
        }
        let extent = [hi[0] - lo[0], hi[1] - lo[1], hi[2] - lo[2]];
        self.origin = lo;
        let budget = (8 * n).min(self.max_cells);
        // The cell size is a function of these points alone, never of an earlier
        // build: it fixes the cell order, hence the order in which a step sums over
        // particles, and a step's bits must not depend on what ran before it.
        self.set_cell(smallest_cell(extent, budget), extent, budget);
        let mut occupied = self.count_occupied(points);
        // Grow cells until occupied cells hold ~TARGET points: a 16-NN query then
        // usually ends after the first ring (27 cells). Occupancy grows like h² on
        // surfaces and h³ in volumes; the square root is the cautious step.
        for _ in 0..4 {
            let mean = n as f32 / occupied.max(1) as f32;
            if mean >= self.occupancy * 0.6 {
                break;
            }
            let cell = self.cell * (self.occupancy / mean).sqrt();
            self.set_cell(cell, extent, budget);
            occupied = self.count_occupied(points);
        }
        self.count_cells(points);
        self.scatter(points, ids);
        Ok(())
    }

    /// Prefix sums of the cell counts in `start`, then the stable scatter of the
    /// points into cell order (counting sort).
    fn scatter(&mut self, points: &[[f32; 3]], ids: Option<&[u32]>) {
        let cells = self.cells();
        let mut sum = 0u32;
        for c in 0..cells {
            let k = self.start[c];
            self.start[c] = sum;
            sum += k;
        }
        self.start[cells] = sum;
        for (i, p) in points.iter().enumerate() {
            let c = self.point_cell[i] as usize;
            let slot = self.start[c] as usize;
            (self.sx[slot], self.sy[slot], self.sz[slot]) = (p[0], p[1], p[2]);
            self.sorted_index[slot] = i as u32;
            self.sorted_tie[slot] = ids.map_or(i as u32, |ids| ids[i]);
            self.start[c] += 1;
        }
        // `start[c]` now holds the end of cell c: shift back by one cell.
        for c in (1..=cells).rev() {
            self.start[c] = self.start[c - 1];
        }
        self.start[0] = 0;
        let (nx, rows) = (self.dims[0], self.dims[1] * self.dims[2]);
        self.row_occupied[..rows.div_ceil(64)].fill(0);
        for row in 0..rows {
            let occupied = self.start[row * nx] < self.start[(row + 1) * nx];
            self.row_occupied[row / 64] |= (occupied as u64) << (row % 64);
        }
    }

    fn cells(&self) -> usize {
        self.dims[0] * self.dims[1] * self.dims[2]
    }

    /// Sets the cell edge, enlarged as needed so that the cell count fits the
    /// budget with the exact rounding the cell assignment uses.
    fn set_cell(&mut self, mut cell: f32, extent: [f32; 3], budget: usize) {
        loop {
            self.cell = cell;
            self.inv_cell = 1.0 / cell;
            for a in 0..3 {
                self.dims[a] = ((extent[a] * self.inv_cell) as usize).saturating_add(1);
            }
            let cells = self
                .dims
                .iter()
                .try_fold(1usize, |acc, &d| acc.checked_mul(d));
            if cells.is_some_and(|c| c <= budget) {
                return;
            }
            // Strictly growing: at subnormal sizes `cell * 1.01` rounds back to
            // `cell`, and the loop never ended (fuzz harness: 63 points at the
            // origin and one at y = 1e-45; docs/fuzzing.md).
            let grown = cell * 1.01;
            cell = if grown > cell { grown } else { cell * 2.0 };
        }
    }

    /// Number of occupied cells at the current cell size (bitmap only).
    fn count_occupied(&mut self, points: &[[f32; 3]]) -> usize {
        let words = self.cells().div_ceil(64);
        self.occupied_bits[..words].fill(0);
        for p in points {
            let c = self.cell_of(p);
            self.occupied_bits[c / 64] |= 1u64 << (c % 64);
        }
        self.occupied_bits[..words]
            .iter()
            .map(|w| w.count_ones() as usize)
            .sum()
    }

    /// Assigns cells and counts points per cell into `start`.
    fn count_cells(&mut self, points: &[[f32; 3]]) {
        let cells = self.cells();
        self.start[..=cells].fill(0);
        for (i, p) in points.iter().enumerate() {
            let c = self.cell_of(p);
            self.point_cell[i] = c as u32;
            self.start[c] += 1;
        }
    }

    #[inline]
    fn coord(&self, p: &[f32; 3], a: usize) -> usize {
        let v = ((p[a] - self.origin[a]) * self.inv_cell).max(0.0) as usize;
        v.min(self.dims[a] - 1)
    }

    #[inline]
    fn cell_of(&self, p: &[f32; 3]) -> usize {
        let (x, y, z) = (self.coord(p, 0), self.coord(p, 1), self.coord(p, 2));
        (z * self.dims[1] + y) * self.dims[0] + x
    }

    /// Indices of the indexed points in cell order (spatially coherent): iterating
    /// them visits neighbouring points close together in time.
    pub fn cell_order(&self) -> &[u32] {
        &self.sorted_index[..self.n]
    }

    /// Re-indexes the grid for the same points stored in [`KnnGrid::cell_order`]:
    /// afterwards index s means the s-th point of that order, and ties still break by
    /// the original index (or id). The result equals `build_with_ids(sorted, ids)`
    /// with `ids = cell_order()` (same extent and counts → same cells; the counting
    /// sort is stable), without a second build.
    pub fn renumber_in_cell_order(&mut self) {
        self.build_count = self.build_count.wrapping_add(1);
        for (s, i) in self.sorted_index[..self.n].iter_mut().enumerate() {
            *i = s as u32;
        }
    }

    /// The `k` nearest indexed points to `q` (exact; sorted by distance², then index),
    /// written to `index[..m]`, `dist2[..m]` with m = min(k, len()), returned.
    pub fn knn(&self, q: [f32; 3], k: usize, index: &mut [u32], dist2: &mut [f32]) -> usize {
        #[cfg(target_arch = "x86_64")]
        {
            let k = k.min(self.n).min(index.len()).min(dist2.len());
            if (1..=16).contains(&k) && self.avx512 {
                // SAFETY: the features were detected at construction; 1 ≤ k ≤ 16
                // and both outputs hold k.
                unsafe {
                    // The batch over the query's block where it proves the answer
                    // (k ≥ 8: below that the ring search inserts little).
                    if k >= 8 {
                        if let Some(m) = knn_block_avx512::knn_block(self, q, k, index, dist2) {
                            return m;
                        }
                    }
                    return top16_avx512::knn16(self, q, k, index, dist2);
                }
            }
            if (8..=16).contains(&k) && self.avx2 {
                // SAFETY: AVX2, FMA and POPCNT were detected at construction;
                // 8 ≤ k ≤ min(n, outputs' lengths).
                if let Some(m) = unsafe { knn_block_avx2::knn_block(self, q, k, index, dist2) } {
                    return m;
                }
            }
        }
        knn_dispatch(self, q, k, index, dist2)
    }

    /// Turns the SIMD kernels (k ≤ 16 selection, nearest-member blocks) off or back
    /// on (they are on where the CPU has them): the portable code, compiled for the
    /// CPU by `multiversion`, gives the same answers; tests and benchmarks compare
    /// the two.
    pub fn set_portable(&mut self, portable: bool) {
        self.set_kernel_set(if portable {
            KernelSet::Portable
        } else {
            KernelSet::Avx512
        });
    }

    /// Caps the kernels the queries use at `set` (and at what the CPU has): e.g.
    /// [`KernelSet::Avx2Fma`] on an AVX-512 machine runs what an AVX2 CPU runs. The
    /// answers are the same bits in every set (tested).
    pub fn set_kernel_set(&mut self, set: KernelSet) {
        let on = |s: KernelSet| set as usize <= s as usize;
        self.avx512 = on(KernelSet::Avx512) && crate::kernels::avx512_available();
        self.avx2 = on(KernelSet::Avx2Fma) && !self.avx512 && crate::kernels::avx2_fma_available();
    }

    #[inline(always)]
    fn knn_inline(&self, q: [f32; 3], k: usize, index: &mut [u32], dist2: &mut [f32]) -> usize {
        let k = k.min(self.n).min(index.len()).min(dist2.len()).min(MAX_K);
        if k == 0 {
            return 0;
        }
        if k <= 16 {
            // Fixed 16 lanes: branch-free vector insertion (the common case).
            let mut top = Top16::new(k);
            self.search(q, &mut top);
            index[..top.found].copy_from_slice(&top.index[..top.found]);
            dist2[..top.found].copy_from_slice(&top.dist2[..top.found]);
            return top.found;
        }
        let mut found = 0usize;
        let mut keys = [0u32; MAX_K];
        let mut top = TopK {
            index,
            dist2,
            keys: &mut keys,
            found: &mut found,
            k,
        };
        self.search(q, &mut top);
        found
    }

    /// Chebyshev rings of cells around `q`'s cell until the selection is full and
    /// closer than every unvisited cell.
    #[inline(always)]
    fn search<S: Selection>(&self, q: [f32; 3], top: &mut S) {
        let c = [self.coord(&q, 0), self.coord(&q, 1), self.coord(&q, 2)];
        let max_ring = self.dims.into_iter().max().unwrap_or(0) as isize;
        for r in 0..=max_ring {
            for (x0, x1, y, z) in self.ring_rows(c, r) {
                self.scan_row(x0, x1, y, z, q, top);
            }
            if top.full() {
                match self.unvisited_bound(q, c, r as usize) {
                    None => break,
                    Some(b) if top.worst() < b * b => break,
                    Some(_) => {}
                }
            }
        }
    }

    /// Distance along axis `a` from `q` to cell slab `c` (minus rounding slack).
    #[inline(always)]
    fn gap(&self, a: usize, c: isize, q: f32) -> f32 {
        let lo = self.origin[a] + c as f32 * self.cell;
        let g = (lo - q).max(q - (lo + self.cell)).max(0.0);
        (g - 1e-4 * self.cell).max(0.0)
    }

    /// The cell runs of Chebyshev ring `r` around cell `c` (ring 0: the cell
    /// itself), clipped to the grid, as `(x0, x1, y, z)`: whole rows on the ring's
    /// y/z faces, else the two end cells. An iterator, not a callback, so the
    /// caller's loop body stays in the caller's (instruction-set) context.
    #[inline(always)]
    fn ring_rows(&self, c: [usize; 3], r: isize) -> RingRows {
        let [nx, ny, nz] = self.dims.map(|d| d as isize);
        let (cx, cy, cz) = (c[0] as isize, c[1] as isize, c[2] as isize);
        RingRows {
            c: [cx, cy, cz],
            r,
            nx,
            y_range: ((cy - r).max(0), (cy + r).min(ny - 1)),
            z_end: (cz + r).min(nz - 1),
            z: (cz - r).max(0),
            y: (cy - r).max(0),
            right: false,
        }
    }

    /// Scans cells x0..=x1 of row (y, z), skipping what cannot beat the current
    /// k-th distance (see [`KnnGrid::pruned_row`]).
    #[inline(always)]
    fn scan_row<S: Selection>(
        &self,
        x0: isize,
        x1: isize,
        y: isize,
        z: isize,
        q: [f32; 3],
        top: &mut S,
    ) {
        let worst = if top.full() {
            top.worst()
        } else {
            f32::INFINITY
        };
        if let Some((x0, x1)) = self.pruned_row(x0, x1, y, z, q, worst) {
            let run = self.run(x0, x1, y, z);
            top.offer(self, run, q);
        }
    }

    /// The cells of x0..=x1 in row (y, z) that may hold a point within distance²
    /// `worst` of `q` (all of them for ∞): none when the row's (y, z) gap is too
    /// far, else those inside the reachable x interval. Exact: the cells left out
    /// hold only points strictly farther.
    #[inline(always)]
    fn pruned_row(
        &self,
        x0: isize,
        x1: isize,
        y: isize,
        z: isize,
        q: [f32; 3],
        worst: f32,
    ) -> Option<(isize, isize)> {
        let (mut x0, mut x1) = (x0, x1);
        if worst < f32::INFINITY {
            let (gy, gz) = (self.gap(1, y, q[1]), self.gap(2, z, q[2]));
            let g = gy * gy + gz * gz;
            if g > worst {
                return None;
            }
            let reach = (worst - g).sqrt() * (1.0 + 1e-5) + 1e-4 * self.cell;
            let lo = ((q[0] - reach - self.origin[0]) * self.inv_cell).floor();
            let hi = ((q[0] + reach - self.origin[0]) * self.inv_cell).floor();
            x0 = x0.max(lo.max(-1.0) as isize);
            x1 = x1.min(hi.min(self.dims[0] as f32) as isize);
            if x0 > x1 {
                return None;
            }
        }
        Some((x0, x1))
    }

    /// The sorted-array range of the cells x0..=x1 of row (y, z): contiguous.
    #[inline(always)]
    fn run(&self, x0: isize, x1: isize, y: isize, z: isize) -> (usize, usize) {
        let yz = z as usize * self.dims[1] + y as usize;
        if self.row_occupied[yz / 64] >> (yz % 64) & 1 == 0 {
            return (0, 0);
        }
        let row = yz * self.dims[0];
        (
            self.start[row + x0 as usize] as usize,
            self.start[row + x1 as usize + 1] as usize,
        )
    }

    #[inline(always)]
    /// Lower bound on the distance from `q` to any cell outside ring `r` around `c`,
    /// or `None` when no such cell exists. Slack absorbs rounding in cell assignment.
    fn unvisited_bound(&self, q: [f32; 3], c: [usize; 3], r: usize) -> Option<f32> {
        let mut bound = f32::INFINITY;
        let mut any = false;
        for a in 0..3 {
            if c[a] > r {
                any = true;
                let face = self.origin[a] + (c[a] - r) as f32 * self.cell;
                bound = bound.min((q[a] - face).max(0.0));
            }
            if c[a] + r + 1 < self.dims[a] {
                any = true;
                let face = self.origin[a] + (c[a] + r + 1) as f32 * self.cell;
                bound = bound.min((face - q[a]).max(0.0));
            }
        }
        any.then(|| (bound - 1e-4 * self.cell).max(0.0))
    }

    /// The nearest indexed point (smallest index among equals) and its distance².
    pub fn nearest(&self, q: [f32; 3]) -> Option<(u32, f32)> {
        let (mut i, mut d) = ([0u32], [0f32]);
        (self.knn(q, 1, &mut i, &mut d) == 1).then_some((i[0], d[0]))
    }
}

/// See [`KnnGrid::ring_rows`].
struct RingRows {
    c: [isize; 3],
    r: isize,
    nx: isize,
    y_range: (isize, isize),
    z_end: isize,
    z: isize,
    y: isize,
    /// In a row off the faces: the left end cell was handled.
    right: bool,
}

impl Iterator for RingRows {
    type Item = (isize, isize, isize, isize);

    #[inline(always)]
    fn next(&mut self) -> Option<Self::Item> {
        let [cx, cy, cz] = self.c;
        let r = self.r;
        loop {
            if self.y > self.y_range.1 {
                self.z += 1;
                self.y = self.y_range.0;
            }
            if self.z > self.z_end {
                return None;
            }
            let (y, z) = (self.y, self.z);
            if (z - cz).abs() == r || (y - cy).abs() == r {
                self.y += 1;
                return Some(((cx - r).max(0), (cx + r).min(self.nx - 1), y, z));
            }
            if !self.right {
                self.right = true;
                if cx - r >= 0 {
                    return Some((cx - r, cx - r, y, z));
                }
            }
            self.right = false;
            self.y += 1;
            if cx + r < self.nx && r > 0 {
                return Some((cx + r, cx + r, y, z));
            }
        }
    }
}

/// The query compiled for several instruction sets, chosen at run time.
#[multiversion::multiversion(targets(
    "x86_64+avx512f+avx512bw+avx512vl+fma",
    "x86_64+avx2+fma",
    "aarch64+neon"
))]
fn knn_dispatch(g: &KnnGrid, q: [f32; 3], k: usize, index: &mut [u32], dist2: &mut [f32]) -> usize {
    g.knn_inline(q, k, index, dist2)
}

/// A query's running selection of its k best (distance², tie key) points.
trait Selection {
    /// k points found.
    fn full(&self) -> bool;
    /// The k-th best distance² (when full).
    fn worst(&self) -> f32;
    /// Offers the sorted points `range` of `grid`.
    fn offer(&mut self, grid: &KnnGrid, range: (usize, usize), q: [f32; 3]);
}

/// Distances² from `q` of up to 16 sorted points from `s` (∞ past the end).
#[inline(always)]
fn block_dist2(grid: &KnnGrid, s: usize, e: usize, q: [f32; 3]) -> [f32; 16] {
    let mut d2 = [f32::INFINITY; 16];
    let (xs, ys, zs) = (&grid.sx[s..e], &grid.sy[s..e], &grid.sz[s..e]);
    for i in 0..e - s {
        let (dx, dy, dz) = (xs[i] - q[0], ys[i] - q[1], zs[i] - q[2]);
        d2[i] = dx * dx + dy * dy + dz * dz;
    }
    d2
}

/// The first `len` lanes of `d2` not above `worst`, as a bit mask (one vector
/// compare; a per-point branch would mispredict often).
#[inline(always)]
fn candidates(d2: &[f32; 16], len: usize, worst: f32) -> u32 {
    let mut mask = 0u32;
    for (i, &d) in d2.iter().enumerate() {
        mask |= ((d <= worst) as u32) << i;
    }
    mask & ((1u32 << len) - 1)
}

/// The running top-k (k ≤ 16) in fixed 16-lane arrays, sorted, padded with
/// (∞, u32::MAX): an insertion is a few vector compares and blends, no branches.
struct Top16 {
    dist2: [f32; 16],
    index: [u32; 16],
    keys: [u32; 16],
    found: usize,
    k: usize,
}

impl Top16 {
    fn new(k: usize) -> Self {
        Top16 {
            dist2: [f32::INFINITY; 16],
            index: [0; 16],
            keys: [u32::MAX; 16],
            found: 0,
            k,
        }
    }

    /// Inserts (d, key) in sorted position with lane masks and blends only (the
    /// loops vectorize to a few 16-lane compares, permutes and blends).
    #[inline(always)]
    fn insert(&mut self, d: f32, index: u32, key: u32) {
        let od = self.dist2.map(f32::to_bits);
        let (oi, ok) = (self.index, self.keys);
        // keep[j] = all ones where lane j stays before the new entry (a prefix).
        let mut keep = [0u32; 16];
        for j in 0..16 {
            let before = (self.dist2[j] < d) | ((self.dist2[j] == d) & (ok[j] < key));
            keep[j] = 0u32.wrapping_sub(before as u32);
        }
        // Lane j's value if it does not keep: the new entry where lane j−1 keeps
        // (or j = 0), else lane j−1's old value.
        let db = d.to_bits();
        let (mut sd, mut si, mut sk) = ([db; 16], [index; 16], [key; 16]);
        for j in 1..16 {
            let m = keep[j - 1];
            sd[j] = (db & m) | (od[j - 1] & !m);
            si[j] = (index & m) | (oi[j - 1] & !m);
            sk[j] = (key & m) | (ok[j - 1] & !m);
        }
        for j in 0..16 {
            let m = keep[j];
            self.dist2[j] = f32::from_bits((od[j] & m) | (sd[j] & !m));
            self.index[j] = (oi[j] & m) | (si[j] & !m);
            self.keys[j] = (ok[j] & m) | (sk[j] & !m);
        }
        self.found = (self.found + 1).min(self.k);
    }
}

impl Selection for Top16 {
    #[inline(always)]
    fn full(&self) -> bool {
        self.found == self.k
    }

    #[inline(always)]
    fn worst(&self) -> f32 {
        self.dist2[self.k - 1]
    }

    #[inline(always)]
    fn offer(&mut self, grid: &KnnGrid, (a, b): (usize, usize), q: [f32; 3]) {
        let mut s = a;
        while s < b {
            let e = (s + 16).min(b);
            let d2 = block_dist2(grid, s, e, q);
            let mut mask = candidates(&d2, e - s, self.dist2[self.k - 1]);
            while mask != 0 {
                let i = mask.trailing_zeros() as usize;
                mask &= mask - 1;
                let key = grid.sorted_tie[s + i];
                if before(d2[i], key, self.dist2[self.k - 1], self.keys[self.k - 1]) {
                    self.insert(d2[i], grid.sorted_index[s + i], key);
                }
            }
            s = e;
        }
    }
}

/// The running top-k of a query, any k ≤ [`MAX_K`] (insertion sort in slices).
struct TopK<'a> {
    index: &'a mut [u32],
    dist2: &'a mut [f32],
    keys: &'a mut [u32; MAX_K],
    found: &'a mut usize,
    k: usize,
}

impl Selection for TopK<'_> {
    #[inline(always)]
    fn full(&self) -> bool {
        *self.found == self.k
    }

    #[inline(always)]
    fn worst(&self) -> f32 {
        self.dist2[self.k - 1]
    }

    #[inline(always)]
    fn offer(&mut self, grid: &KnnGrid, (a, b): (usize, usize), q: [f32; 3]) {
        let k = self.k;
        let mut s = a;
        while s < b {
            let e = (s + 16).min(b);
            let d2 = block_dist2(grid, s, e, q);
            let worst = if *self.found == k {
                self.dist2[k - 1]
            } else {
                f32::INFINITY
            };
            let mut mask = candidates(&d2, e - s, worst);
            while mask != 0 {
                let i = mask.trailing_zeros() as usize;
                mask &= mask - 1;
                let d = d2[i];
                let key = grid.sorted_tie[s + i];
                if *self.found == k && !before(d, key, self.dist2[k - 1], self.keys[k - 1]) {
                    continue;
                }
                let mut j = if *self.found < k {
                    *self.found += 1;
                    *self.found - 1
                } else {
                    k - 1
                };
                while j > 0 && before(d, key, self.dist2[j - 1], self.keys[j - 1]) {
                    self.dist2[j] = self.dist2[j - 1];
                    self.index[j] = self.index[j - 1];
                    self.keys[j] = self.keys[j - 1];
                    j -= 1;
                }
                self.dist2[j] = d;
                self.index[j] = grid.sorted_index[s + i];
                self.keys[j] = key;
            }
            s = e;
        }
    }
}

/// Smallest cell edge h (by bisection) with Π_a (⌊e_a/h⌋ + 1) ≤ budget.
fn smallest_cell(extent: [f32; 3], budget: usize) -> f32 {
    let max_e = extent[0].max(extent[1]).max(extent[2]);
    // Extents below 1e-30 m are one point: one cell (also keeps the bisection below
    // away from subnormal sizes, whose reciprocal is infinite).
    if max_e <= 1e-30 {
        return 1.0;
    }
    let count = |h: f32| -> f64 {
        extent
            .iter()
            .map(|e| ((e / h) as f64).floor() + 1.0)
            .product()
    };
    let (mut lo, mut hi) = (max_e / budget as f32 / 2.0, max_e * 1.001);
    for _ in 0..40 {
        let mid = (lo * hi).sqrt();
        if count(mid) <= budget as f64 {
            hi = mid;
        } else {
            lo = mid;
        }
    }
    hi
}

/// Brute-force exact kNN in f64 (test oracle): indices sorted by (distance, index).
pub fn brute_force_knn(points: &[[f32; 3]], q: [f32; 3], k: usize) -> Vec<u32> {
    let mut all: Vec<(f64, u32)> = points
        .iter()
        .enumerate()
        .map(|(i, p)| {
            let d: f64 = (0..3).map(|a| (p[a] as f64 - q[a] as f64).powi(2)).sum();
            (d, i as u32)
        })
        .collect();
    all.sort_by(|a, b| a.partial_cmp(b).unwrap());
    all.truncate(k);
    all.into_iter().map(|(_, i)| i).collect()
}
