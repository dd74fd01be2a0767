//! Exact k-NN (k ≤ 16) for a sequence of nearby queries, such as the samples of one
//! ray front to back (the renderer's): the same neighbours as [`KnnGrid::knn`]
//! (sorted by distance², then tie key), found from a cached candidate set.
//!
//! The cache is the points of a box of grid cells, gathered once (copied into a
//! contiguous structure of arrays) around a query and the ray segment ahead of it.
//! A query is answered from the cache when the cache proves the answer:
//!
//! * the k-th best candidate is strictly closer (distance², f32 as everywhere in
//!   `neighbors`) than the box's nearest inner face (less the same rounding slack
//!   as the ring search), so every point outside the box is strictly worse; faces
//!   on the grid's boundary count as infinitely far (no point lies beyond them);
//! * only candidates within a bound `u` of the query are offered to the selection
//!   (the previous answer's neighbours, re-measured from the new query, bound the
//!   k-th distance²); a bound that is too small leaves fewer than k candidates and
//!   the query falls through, so any `u` gives the exact answer.
//!
//! Otherwise the box is rebuilt around the query (radius from `u` or the last
//! answer), and if that still proves nothing (too many points for the cache, no
//! usable radius yet) the query is [`KnnGrid::knn`]'s. The cache changes only the
//! cost, never the answer, so answers do not depend on query order or threads.

use super::{before, KnnGrid, Top16};

/// Default candidate capacity: 8192 points (160 KiB of cache per thread).
pub const DEFAULT_RAY_CANDIDATES: usize = 8192;

/// What the cache did (for tuning and tests).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct RayKnnStats {
    pub queries: u64,
    /// Answered from the box that was already there.
    pub cached: u64,
    /// Boxes gathered, and points copied into them.
    pub boxes: u64,
    pub gathered: u64,
    /// Answered by [`KnnGrid::knn`] instead.
    pub fallbacks: u64,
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
    x: Vec<f32>,
    y: Vec<f32>,
    z: Vec<f32>,
    index: Vec<u32>,
    tie: Vec<u32>,
    len: usize,
    /// The gathered box (`None`: nothing cached, or the grid was rebuilt).
    cells: Option<CellBox>,
    /// Build count of the grid the cache was gathered from.
    grid_build: u64,
    /// Positions of the last answer's neighbours (`prev_len` of them).
    prev: [[f32; 3]; 16],
    prev_len: usize,
    /// The last answer's query and k-th distance, where `prev` is unknown.
    last: Option<([f32; 3], f32)>,
    pub stats: RayKnnStats,
}

impl RayKnn {
    /// A cache of up to `capacity` candidate points (allocated here, once).
    pub fn with_capacity(capacity: usize) -> Self {
        RayKnn {
            capacity,
            x: vec![0.0; capacity],
            y: vec![0.0; capacity],
            z: vec![0.0; capacity],
            index: vec![0; capacity],
            tie: vec![0; capacity],
            len: 0,
            cells: None,
            grid_build: u64::MAX,
            prev: [[0.0; 3]; 16],
            prev_len: 0,
            last: None,
            stats: RayKnnStats::default(),
        }
    }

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

    /// Copies the points of the cells within `r` (Chebyshev) of the segment
    /// `q … q + ahead` into the cache; false (cache emptied) when they exceed its
    /// capacity.
    fn gather(&mut self, grid: &KnnGrid, q: [f32; 3], ahead: [f32; 3], r: f32) -> bool {
        self.cells = None;
        self.len = 0;
        let cell = |v: f32, a: usize| -> usize {
            let c = ((v - grid.origin[a]) * grid.inv_cell).max(0.0);
            // NaN and huge values clamp to the last cell.
            (c.min((grid.dims[a] - 1) as f32) as usize).min(grid.dims[a] - 1)
        };
        let lo: [usize; 3] = std::array::from_fn(|a| cell(q[a].min(q[a] + ahead[a]) - r, a));
        let hi: [usize; 3] = std::array::from_fn(|a| cell(q[a].max(q[a] + ahead[a]) + r, a));
        let mut total = 0usize;
        for z in lo[2]..=hi[2] {
            for y in lo[1]..=hi[1] {
                let (s, e) = grid.run(lo[0] as isize, hi[0] as isize, y as isize, z as isize);
                total += e - s;
            }
        }
        if total > self.capacity {
            return false;
        }
        let mut n = 0;
        for z in lo[2]..=hi[2] {
            for y in lo[1]..=hi[1] {
                let (s, e) = grid.run(lo[0] as isize, hi[0] as isize, y as isize, z as isize);
                let m = e - s;
                self.x[n..n + m].copy_from_slice(&grid.sx[s..e]);
                self.y[n..n + m].copy_from_slice(&grid.sy[s..e]);
                self.z[n..n + m].copy_from_slice(&grid.sz[s..e]);
                self.index[n..n + m].copy_from_slice(&grid.sorted_index[s..e]);
                self.tie[n..n + m].copy_from_slice(&grid.sorted_tie[s..e]);
                n += m;
            }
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
        let top = select_dispatch(
            &self.x[..self.len],
            &self.y[..self.len],
            &self.z[..self.len],
            &self.tie[..self.len],
            q,
            k,
            u,
        );
        if top.found < k {
            return false;
        }
        let worst = top.dist2[k - 1];
        if !(bound == f32::INFINITY || worst < bound * bound) {
            return false;
        }
        for j in 0..k {
            let slot = top.index[j] as usize;
            index[j] = self.index[slot];
            dist2[j] = top.dist2[j];
            self.prev[j] = [self.x[slot], self.y[slot], self.z[slot]];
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

/// The selection scan compiled for several instruction sets, chosen at run time.
#[multiversion::multiversion(targets(
    "x86_64+avx512f+avx512bw+avx512vl+fma",
    "x86_64+avx2+fma",
    "aarch64+neon"
))]
fn select_dispatch(
    x: &[f32],
    y: &[f32],
    z: &[f32],
    tie: &[u32],
    q: [f32; 3],
    k: usize,
    u: f32,
) -> Top16 {
    select_inline(x, y, z, tie, q, k, u)
}

/// Top-k (by distance², tie key) of the candidates within distance² `u`, in a
/// [`Top16`] whose `index` holds candidate slots. Distances as `block_dist2`.
#[inline(always)]
fn select_inline(
    x: &[f32],
    y: &[f32],
    z: &[f32],
    tie: &[u32],
    q: [f32; 3],
    k: usize,
    u: f32,
) -> Top16 {
    let mut top = Top16::new(k);
    let n = x.len().min(y.len()).min(z.len()).min(tie.len());
    let mut s = 0;
    while s < n {
        let e = (s + 16).min(n);
        let mut d2 = [f32::INFINITY; 16];
        let (xs, ys, zs) = (&x[s..e], &y[s..e], &z[s..e]);
        for i in 0..e - s {
            let (dx, dy, dz) = (xs[i] - q[0], ys[i] - q[1], zs[i] - q[2]);
            d2[i] = dx * dx + dy * dy + dz * dz;
        }
        let limit = u.min(top.dist2[k - 1]);
        let mut mask = 0u32;
        for (i, &d) in d2.iter().enumerate() {
            mask |= ((d <= limit) as u32) << i;
        }
        mask &= (1u32 << (e - s)) - 1;
        while mask != 0 {
            let i = mask.trailing_zeros() as usize;
            mask &= mask - 1;
            let key = tie[s + i];
            if before(d2[i], key, top.dist2[k - 1], top.keys[k - 1]) {
                top.insert(d2[i], (s + i) as u32, key);
            }
        }
        s = e;
    }
    top
}
