//! Nearest-point queries in batches that share candidates: the Neighbor-Attender
//! asks for the nearest anchor of every point, and points of one cell share the
//! anchors of that cell's 3×3×3 block. With the anchor grid in the point grid's cell
//! geometry ([`KnnGrid::build_like`]) and queries in that grid's cell order, a block
//! is gathered once per cell (~4 points) instead of walking rings per query.
//! Exact: a block's nearest candidate is the answer when it is closer than the
//! block's faces (no unvisited point can be closer); otherwise the plain query runs.

use super::{before, KnnGrid};
use crate::error::InputError;

/// Candidates of one cell's 3×3×3 block, sized once.
pub struct NearestCache {
    /// Cached cell, `usize::MAX` when none.
    cell: usize,
    /// Candidates, or [`OVERFLOW`] when the block holds more than fit.
    n: usize,
    x: Vec<f32>,
    y: Vec<f32>,
    z: Vec<f32>,
    index: Vec<u32>,
    tie: Vec<u32>,
    /// Faces of the block per axis (±∞ where no cells lie beyond).
    lo: [f32; 3],
    hi: [f32; 3],
}

const OVERFLOW: usize = usize::MAX;

impl NearestCache {
    pub fn new(capacity: usize) -> Self {
        NearestCache {
            cell: usize::MAX,
            n: 0,
            x: vec![0.0; capacity],
            y: vec![0.0; capacity],
            z: vec![0.0; capacity],
            index: vec![0; capacity],
            tie: vec![0; capacity],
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
    /// Indexes `points` in `template`'s cell geometry (origin, cell edge, dims) so
    /// that cells of the two grids coincide. Falls back to a normal build (and
    /// returns false) when a point lies outside the template's box or the cells
    /// exceed this grid's budget.
    pub fn build_like(
        &mut self,
        points: &[[f32; 3]],
        template: &KnnGrid,
    ) -> Result<bool, InputError> {
        let cells = template.cells();
        let inside = points.iter().all(|p| {
            (0..3).all(|a| {
                p[a] >= template.origin[a]
                    && p[a] <= template.origin[a] + template.dims[a] as f32 * template.cell
            })
        });
        if template.n == 0 || cells > self.max_cells || !inside || points.len() > self.max_points {
            self.build(points)?;
            return Ok(false);
        }
        for (i, p) in points.iter().enumerate() {
            if !(p[0].is_finite() && p[1].is_finite() && p[2].is_finite()) {
                return Err(InputError::NonFinite {
                    what: "neighbour search positions",
                    index: i,
                });
            }
        }
        self.n = points.len();
        self.origin = template.origin;
        self.cell = template.cell;
        self.inv_cell = template.inv_cell;
        self.dims = template.dims;
        self.count_cells(points);
        self.scatter(points, None);
        Ok(true)
    }

    /// As [`KnnGrid::nearest`] (same answer, ties included), reusing `cache`'s
    /// candidates while consecutive queries stay in one cell. The cache must be
    /// [`NearestCache::reset`] after each rebuild.
    pub fn nearest_cached(&self, q: [f32; 3], cache: &mut NearestCache) -> Option<(u32, f32)> {
        if self.n == 0 {
            return None;
        }
        let c = [self.coord(&q, 0), self.coord(&q, 1), self.coord(&q, 2)];
        let cell = (c[2] * self.dims[1] + c[1]) * self.dims[0] + c[0];
        if cache.cell != cell {
            self.fill_block(c, cache);
            cache.cell = cell;
        }
        if cache.n == OVERFLOW || cache.n == 0 {
            return self.nearest(q);
        }
        let (best, d) = nearest_in(cache, q);
        let mut bound = f32::INFINITY;
        for a in 0..3 {
            bound = bound.min(q[a] - cache.lo[a]).min(cache.hi[a] - q[a]);
        }
        let bound = (bound - 1e-4 * self.cell).max(0.0);
        if d < bound * bound {
            Some((cache.index[best], d))
        } else {
            self.nearest(q)
        }
    }

    /// Copies the points of the 3×3×3 cells around cell `c` into `cache`.
    fn fill_block(&self, c: [usize; 3], cache: &mut NearestCache) {
        let cap = cache.x.len();
        let lo_c = c.map(|v| v.saturating_sub(1));
        let hi_c = [0, 1, 2].map(|a| (c[a] + 1).min(self.dims[a] - 1));
        let mut n = 0;
        for z in lo_c[2]..=hi_c[2] {
            for y in lo_c[1]..=hi_c[1] {
                let (a, b) = self.run(lo_c[0] as isize, hi_c[0] as isize, y as isize, z as isize);
                let m = b - a;
                if n + m > cap {
                    cache.n = OVERFLOW;
                    return;
                }
                cache.x[n..n + m].copy_from_slice(&self.sx[a..b]);
                cache.y[n..n + m].copy_from_slice(&self.sy[a..b]);
                cache.z[n..n + m].copy_from_slice(&self.sz[a..b]);
                cache.index[n..n + m].copy_from_slice(&self.sorted_index[a..b]);
                cache.tie[n..n + m].copy_from_slice(&self.sorted_tie[a..b]);
                n += m;
            }
        }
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

/// Nearest cached candidate by (distance², tie key): its slot and distance².
#[multiversion::multiversion(targets(
    "x86_64+avx512f+avx512bw+avx512vl+fma",
    "x86_64+avx2+fma",
    "aarch64+neon"
))]
fn nearest_in(cache: &NearestCache, q: [f32; 3]) -> (usize, f32) {
    let n = cache.n;
    let (xs, ys, zs) = (&cache.x[..n], &cache.y[..n], &cache.z[..n]);
    let (mut best, mut best_d, mut best_key) = (0usize, f32::INFINITY, u32::MAX);
    let mut s = 0;
    while s < n {
        let e = (s + 16).min(n);
        let mut d2 = [f32::INFINITY; 16];
        for i in 0..e - s {
            let (dx, dy, dz) = (xs[s + i] - q[0], ys[s + i] - q[1], zs[s + i] - q[2]);
            d2[i] = dx * dx + dy * dy + dz * dz;
        }
        let m = d2.iter().fold(f32::INFINITY, |a, &b| a.min(b));
        if m <= best_d {
            for (i, &d) in d2.iter().enumerate().take(e - s) {
                let key = cache.tie[s + i];
                if before(d, key, best_d, best_key) {
                    (best, best_d, best_key) = (s + i, d, key);
                }
            }
        }
        s = e;
    }
    (best, best_d)
}
