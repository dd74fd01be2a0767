//! Sample placement (docs/model.md §5.2): the particles' occupancy grid (2 cm cells, cell
//! index `⌊p / cell⌋` in world coordinates, dilated by one cell in all 26 directions)
//! and a cell-by-cell march (Amanatides–Woo DDA) that yields exactly the candidate
//! samples `t_k = near + (k + ½)·δ` whose point lies in an occupied cell, front to
//! back, the first `S_max` of them.
//!
//! The grid is dense over the dilated bounding box of the particles, one byte per
//! cell, in buffers sized at construction (`max_cells`); a spread too wide for them
//! is a typed error. Rays are clipped to the box, so empty space outside it costs
//! nothing and empty space inside costs one DDA step per 2 cm cell.
//!
//! Exactness: the DDA only proposes candidates; each proposed k is accepted by the
//! same predicate a brute-force loop uses ([`SamplePlacement::candidate_occupied`],
//! f32 arithmetic as written there), with a one-sample margin on each side of every
//! occupied cell's ray interval to absorb rounding in the interval ends.
//!
//! Guarantee (tested): a candidate point within `cell` (Euclidean, hence Chebyshev) of
//! a particle is in a cell whose index differs from the particle's by at most one per
//! axis, i.e. in the dilated set; so no candidate within 2 cm of a particle is skipped
//! unless S_max earlier samples were kept.

use crate::error::InputError;

/// Parameters of the candidate samples along a ray.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SampleParams {
    /// Camera depth (metres) from which candidate samples start.
    pub near: f32,
    /// Camera depth (metres) no candidate sample goes beyond: `near + (k+1)·δ ≤ far`.
    pub far: f32,
    /// δ (metres of camera depth).
    pub step: f32,
    /// Offset u within a step (½ at inference).
    pub offset: f32,
    /// Most samples kept per ray, S_max.
    pub max_samples: usize,
}

impl SampleParams {
    /// Number of candidates K: `k = 0..K` with `near + (k+1)·δ ≤ far`, computed in f64
    /// with 1e-6 slack so that (2.0 − 0.1) / 0.005 counts 380.
    pub fn candidates(&self) -> usize {
        ((self.far as f64 - self.near as f64) / self.step as f64 + 1e-6).floor() as usize
    }

    /// `t_k` exactly as placement computes it (f32).
    #[inline]
    pub fn t(&self, k: usize) -> f32 {
        self.near + (k as f32 + self.offset) * self.step
    }
}

/// Dense occupancy grid over the dilated bounding box of the particles.
pub struct SamplePlacement {
    cell: f32,
    max_cells: usize,
    /// Cell index range [lo, hi] (inclusive) per axis, dilation included.
    lo: [i64; 3],
    dims: [usize; 3],
    occupied: Vec<u8>,
    tmp: Vec<u8>,
    empty: bool,
}

impl SamplePlacement {
    /// An empty grid of `cell`-metre cells with buffers for up to `max_cells` cells,
    /// allocated here once.
    pub fn with_capacity(cell: f32, max_cells: usize) -> Self {
        SamplePlacement {
            cell,
            max_cells,
            lo: [0; 3],
            dims: [0; 3],
            occupied: crate::scratch::resident_vec(max_cells),
            tmp: crate::scratch::resident_vec(max_cells),
            empty: true,
        }
    }

    #[inline]
    fn cell_of(&self, p: [f32; 3]) -> [i64; 3] {
        std::array::from_fn(|a| (p[a] / self.cell).floor() as i64)
    }

    /// Marks the particles' cells and dilates them by one cell.
    pub fn build(&mut self, points: &[[f32; 3]]) -> Result<(), InputError> {
        self.empty = points.is_empty();
        if self.empty {
            self.dims = [0; 3];
            return Ok(());
        }
        let mut lo = [i64::MAX; 3];
        let mut hi = [i64::MIN; 3];
        // Bounded coordinates keep every cell index (and `lo − 1` below) in range.
        crate::limits::check_positions("render positions", points)?;
        for p in points {
            let c = self.cell_of(*p);
            for a in 0..3 {
                lo[a] = lo[a].min(c[a]);
                hi[a] = hi[a].max(c[a]);
            }
        }
        // Checked: cell indices of far-away points saturate near i64::MAX.
        let span = |a: usize| {
            hi[a]
                .checked_sub(lo[a])
                .and_then(|s| s.checked_add(3))
                .and_then(|s| usize::try_from(s).ok())
        };
        let dims: [usize; 3] = std::array::from_fn(|a| span(a).unwrap_or(usize::MAX));
        let cells = dims.iter().try_fold(1usize, |acc, &d| acc.checked_mul(d));
        if cells.is_none_or(|c| c > self.max_cells) {
            return Err(InputError::GridTooLarge {
                what: "renderer",
                cells: cells.unwrap_or(usize::MAX),
                capacity: self.max_cells,
                extent_m: std::array::from_fn(|a| dims[a] as f32 * self.cell),
            });
        }
        let cells = cells.unwrap_or(0);
        self.lo = std::array::from_fn(|a| lo[a] - 1);
        self.dims = dims;
        let (cell, lo) = (self.cell, self.lo);
        let core = &mut self.tmp[..cells];
        core.fill(0);
        let [dx, dy, _] = dims;
        for p in points {
            let c: [i64; 3] = std::array::from_fn(|a| (p[a] / cell).floor() as i64);
            let i = [0, 1, 2].map(|a| (c[a] - lo[a]) as usize);
            core[(i[2] * dy + i[1]) * dx + i[0]] = 1;
        }
        // Separable dilation: x into `occupied`, y back into `tmp`, z into `occupied`.
        let occ = &mut self.occupied[..cells];
        dilate(core, occ, 1, dx, cells);
        dilate(occ, core, dx, dy, cells);
        dilate(core, occ, dx * dy, dims[2], cells);
        Ok(())
    }

    /// Whether cell `c` (world cell index) is occupied after dilation.
    #[inline]
    pub fn occupied(&self, c: [i64; 3]) -> bool {
        if self.empty {
            return false;
        }
        let mut i = [0usize; 3];
        for a in 0..3 {
            let r = c[a] - self.lo[a];
            if r < 0 || r >= self.dims[a] as i64 {
                return false;
            }
            i[a] = r as usize;
        }
        self.occupied[(i[2] * self.dims[1] + i[1]) * self.dims[0] + i[0]] != 0
    }

    /// The placement predicate: is candidate k of ray (o, d) in an occupied cell?
    #[inline]
    pub fn candidate_occupied(&self, o: [f32; 3], d: [f32; 3], s: &SampleParams, k: usize) -> bool {
        let t = s.t(k);
        let p = [o[0] + t * d[0], o[1] + t * d[1], o[2] + t * d[2]];
        self.occupied(self.cell_of(p))
    }

    /// Brute force over all K candidates (the definition; for tests and the trainer).
    pub fn place_reference(
        &self,
        o: [f32; 3],
        d: [f32; 3],
        s: &SampleParams,
        out: &mut [u32],
    ) -> usize {
        let mut n = 0;
        for k in 0..s.candidates() {
            if n == s.max_samples.min(out.len()) {
                break;
            }
            if self.candidate_occupied(o, d, s, k) {
                out[n] = k as u32;
                n += 1;
            }
        }
        n
    }

    /// The kept candidate indices k of ray (o, d), front to back, into `out`; returns
    /// how many (≤ S_max and ≤ `out.len()`). Same result as [`Self::place_reference`].
    pub fn place(&self, o: [f32; 3], d: [f32; 3], s: &SampleParams, out: &mut [u32]) -> usize {
        let cap = s.max_samples.min(out.len());
        let kc = s.candidates();
        if self.empty || kc == 0 || cap == 0 {
            return 0;
        }
        // Clip [t_0, t_{K−1}] to the grid box.
        let (mut t0, mut t1) = (s.t(0), s.t(kc - 1));
        let mut bmin = [0f32; 3];
        let mut bmax = [0f32; 3];
        for a in 0..3 {
            bmin[a] = self.lo[a] as f32 * self.cell;
            bmax[a] = (self.lo[a] + self.dims[a] as i64) as f32 * self.cell;
            if d[a] == 0.0 {
                if o[a] < bmin[a] || o[a] > bmax[a] {
                    return 0;
                }
            } else {
                let ta = (bmin[a] - o[a]) / d[a];
                let tb = (bmax[a] - o[a]) / d[a];
                t0 = t0.max(ta.min(tb));
                t1 = t1.min(ta.max(tb));
            }
        }
        if t0.partial_cmp(&t1).is_none_or(|o| o.is_gt()) {
            return 0;
        }
        // DDA from the cell at t0.
        let p0 = [o[0] + t0 * d[0], o[1] + t0 * d[1], o[2] + t0 * d[2]];
        let mut c = [0i64; 3];
        let mut step = [0i64; 3];
        let mut t_next = [f32::INFINITY; 3];
        let mut t_delta = [f32::INFINITY; 3];
        for a in 0..3 {
            let hi = self.lo[a] + self.dims[a] as i64 - 1;
            c[a] = ((p0[a] / self.cell).floor() as i64).clamp(self.lo[a], hi);
            if d[a] > 0.0 {
                step[a] = 1;
                t_next[a] = ((c[a] + 1) as f32 * self.cell - o[a]) / d[a];
                t_delta[a] = self.cell / d[a];
            } else if d[a] < 0.0 {
                step[a] = -1;
                t_next[a] = (c[a] as f32 * self.cell - o[a]) / d[a];
                t_delta[a] = -self.cell / d[a];
            }
        }
        let (inv_step, mut k_next, mut n) = (1.0 / s.step, 0usize, 0usize);
        let mut t_enter = t0;
        loop {
            let a = if t_next[0] <= t_next[1] && t_next[0] <= t_next[2] {
                0
            } else if t_next[1] <= t_next[2] {
                1
            } else {
                2
            };
            let t_exit = t_next[a].min(t1);
            if self.occupied(c) {
                let lo = ((t_enter - s.near) * inv_step - s.offset).floor() as i64 - 1;
                let hi = ((t_exit - s.near) * inv_step - s.offset).ceil() as i64 + 1;
                let lo = (lo.max(0) as usize).max(k_next);
                let hi = (hi.max(-1) + 1).min(kc as i64).max(0) as usize;
                for k in lo..hi {
                    if self.candidate_occupied(o, d, s, k) {
                        out[n] = k as u32;
                        n += 1;
                        k_next = k + 1;
                        if n == cap {
                            return n;
                        }
                    }
                }
            }
            if t_next[a] >= t1 {
                break;
            }
            c[a] += step[a];
            let r = c[a] - self.lo[a];
            if r < 0 || r >= self.dims[a] as i64 {
                break;
            }
            t_enter = t_next[a];
            t_next[a] += t_delta[a];
        }
        n
    }
}

/// `dst[i] = src[i − s] | src[i] | src[i + s]` along one axis of length `len` with
/// stride `s` (no wrap across that axis).
fn dilate(src: &[u8], dst: &mut [u8], s: usize, len: usize, cells: usize) {
    for i in 0..cells {
        let pos = (i / s) % len;
        let mut v = src[i];
        if pos > 0 {
            v |= src[i - s];
        }
        if pos + 1 < len {
            v |= src[i + s];
        }
        dst[i] = v;
    }
}
