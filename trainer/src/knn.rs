//! Exact k-nearest neighbours on a uniform grid, the contract of the runtime's
//! `neighbors::KnnGrid`: results sorted by (distance², index), ties broken by index.
//! Neighbour indices carry no gradient, so this is plain f32 CPU code.
//! (Kept local until `hdvpd_runtime::neighbors` lands on main; same API shape.)

use hdvpd_runtime::InputError;

pub struct KnnGrid {
    points: Vec<[f32; 3]>,
    origin: [f32; 3],
    cell: f32,
    dims: [usize; 3],
    /// Counting-sort layout: points of cell c are `order[start[c]..start[c + 1]]`.
    start: Vec<u32>,
    order: Vec<u32>,
}

impl KnnGrid {
    pub fn new(points: &[[f32; 3]]) -> Result<Self, InputError> {
        if let Some(index) = points.iter().position(|p| p.iter().any(|v| !v.is_finite())) {
            return Err(InputError::NonFinite {
                what: "knn points",
                index,
            });
        }
        if points.is_empty() {
            return Err(InputError::TooFew {
                what: "knn points",
                count: 0,
                min: 1,
            });
        }
        let mut lo = [f32::INFINITY; 3];
        let mut hi = [f32::NEG_INFINITY; 3];
        for p in points {
            for a in 0..3 {
                lo[a] = lo[a].min(p[a]);
                hi[a] = hi[a].max(p[a]);
            }
        }
        let ext: Vec<f32> = (0..3).map(|a| (hi[a] - lo[a]).max(1e-6)).collect();
        // About two points per cell if they filled the box; at most 2^21 cells.
        let vol = ext[0] * ext[1] * ext[2];
        let mut cell = (vol / (points.len() as f32 / 2.0).max(1.0)).cbrt();
        cell = cell.max(ext.iter().cloned().fold(0.0, f32::max) / 128.0);
        let dims = [0, 1, 2].map(|a| ((ext[a] / cell) as usize + 1).min(128));
        let ncell = dims[0] * dims[1] * dims[2];
        let mut grid = KnnGrid {
            points: points.to_vec(),
            origin: lo,
            cell,
            dims,
            start: vec![0; ncell + 1],
            order: vec![0; points.len()],
        };
        let cells: Vec<usize> = points.iter().map(|p| grid.cell_of(*p)).collect();
        for &c in &cells {
            grid.start[c + 1] += 1;
        }
        for c in 0..ncell {
            grid.start[c + 1] += grid.start[c];
        }
        let mut fill = grid.start.clone();
        for (i, &c) in cells.iter().enumerate() {
            grid.order[fill[c] as usize] = i as u32;
            fill[c] += 1;
        }
        Ok(grid)
    }

    pub fn len(&self) -> usize {
        self.points.len()
    }

    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }

    fn coord(&self, p: [f32; 3]) -> [i64; 3] {
        [0, 1, 2].map(|a| {
            let c = ((p[a] - self.origin[a]) / self.cell).floor() as i64;
            c.clamp(0, self.dims[a] as i64 - 1)
        })
    }

    fn cell_of(&self, p: [f32; 3]) -> usize {
        let c = self.coord(p);
        (c[0] as usize * self.dims[1] + c[1] as usize) * self.dims[2] + c[2] as usize
    }

    /// The `k` nearest points to `q` (fewer if the set is smaller), sorted by
    /// (distance², index); writes indices and squared distances, returns the count.
    pub fn knn(&self, q: [f32; 3], k: usize, idx: &mut [u32], d2: &mut [f32]) -> usize {
        let k = k.min(self.points.len()).min(idx.len()).min(d2.len());
        let mut n = 0usize;
        let qc = self.coord(q);
        let maxr = *self.dims.iter().max().unwrap() as i64;
        for r in 0..=maxr {
            for x in qc[0] - r..=qc[0] + r {
                for y in qc[1] - r..=qc[1] + r {
                    for z in qc[2] - r..=qc[2] + r {
                        let on_shell = (x - qc[0]).abs() == r
                            || (y - qc[1]).abs() == r
                            || (z - qc[2]).abs() == r;
                        let inside = x >= 0
                            && y >= 0
                            && z >= 0
                            && (x as usize) < self.dims[0]
                            && (y as usize) < self.dims[1]
                            && (z as usize) < self.dims[2];
                        if !on_shell || !inside {
                            continue;
                        }
                        let c = (x as usize * self.dims[1] + y as usize) * self.dims[2] + z as usize;
                        for &i in &self.order[self.start[c] as usize..self.start[c + 1] as usize] {
                            let p = self.points[i as usize];
                            let dd = (p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) + (p[2] - q[2]).powi(2);
                            insert_sorted(idx, d2, &mut n, k, i, dd);
                        }
                    }
                }
            }
            // Points outside the (2r+1)³ block are at least this far from q (q may lie
            // outside the grid box, hence the distance to the clamped cell's faces).
            if n == k {
                let bound = self.shell_bound(q, qc, r);
                if d2[k - 1] <= bound * bound {
                    break;
                }
            }
        }
        n
    }

    /// Lower bound on the distance from q to any cell outside the block of radius r.
    fn shell_bound(&self, q: [f32; 3], qc: [i64; 3], r: i64) -> f32 {
        let mut b = f32::INFINITY;
        for a in 0..3 {
            let lo = self.origin[a] + (qc[a] - r) as f32 * self.cell;
            let hi = self.origin[a] + (qc[a] + r + 1) as f32 * self.cell;
            if qc[a] - r > 0 {
                b = b.min(q[a] - lo);
            }
            if ((qc[a] + r + 1) as usize) < self.dims[a] {
                b = b.min(hi - q[a]);
            }
        }
        b.max(0.0)
    }

    /// The nearest point (lowest index among equals) and its squared distance.
    pub fn nearest(&self, q: [f32; 3]) -> (u32, f32) {
        let mut i = [0u32];
        let mut d = [0f32];
        self.knn(q, 1, &mut i, &mut d);
        (i[0], d[0])
    }
}

fn insert_sorted(idx: &mut [u32], d2: &mut [f32], n: &mut usize, k: usize, i: u32, dd: f32) {
    let worse = |a: usize| (d2[a], idx[a]) > (dd, i);
    if *n == k && !worse(k - 1) {
        return;
    }
    let mut pos = if *n < k { *n } else { k - 1 };
    while pos > 0 && worse(pos - 1) {
        idx[pos] = idx[pos - 1];
        d2[pos] = d2[pos - 1];
        pos -= 1;
    }
    idx[pos] = i;
    d2[pos] = dd;
    if *n < k {
        *n += 1;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use hdvpd_runtime::rng::SplitMix64;

    #[test]
    fn grid_knn_matches_brute_force() {
        let mut rng = SplitMix64::new(3);
        let mut pts: Vec<[f32; 3]> = (0..700)
            .map(|_| [0, 0, 0].map(|_: i32| rng.next_f64() as f32))
            .collect();
        pts[5] = pts[9]; // an exact duplicate exercises the index tie-break
        let g = KnnGrid::new(&pts).unwrap();
        for t in 0..200 {
            let q = if t < 20 { pts[t] } else { [0, 0, 0].map(|_: i32| rng.next_f64() as f32 * 1.4 - 0.2) };
            let mut all: Vec<(f32, u32)> = pts
                .iter()
                .enumerate()
                .map(|(i, p)| ((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) + (p[2] - q[2]).powi(2), i as u32))
                .collect();
            all.sort_by(|a, b| a.partial_cmp(b).unwrap());
            let mut idx = [0u32; 16];
            let mut d2 = [0f32; 16];
            assert_eq!(g.knn(q, 16, &mut idx, &mut d2), 16);
            let want: Vec<u32> = all[..16].iter().map(|x| x.1).collect();
            assert_eq!(idx.to_vec(), want, "query {t}");
        }
        assert!(KnnGrid::new(&[[f32::NAN, 0.0, 0.0]]).is_err());
    }
}
