//! The batched k-nearest search (8 ≤ k ≤ 16) shared by the instruction sets that
//! implement its candidate buffer (`knn_block_avx512`, `knn_block_avx2`): the first
//! batch is the query's cell (where it is dense) or its 3×3×3 block; further rings'
//! points within the k-th distance join until the ring search's stopping bound holds.
//! Same rings, pruning and stopping rule as `KnnGrid::search`, so the same answers.

use super::KnnGrid;

/// A query's candidate buffer on one instruction set.
pub(super) trait BlockCandidates {
    /// Appends the points of sorted slots `run` within distance² `limit` of the
    /// query; false (nothing appended past capacity) where they might not fit.
    ///
    /// # Safety
    /// The CPU has the implementation's features; `run` lies within the grid.
    unsafe fn push_run(&mut self, grid: &KnnGrid, run: (usize, usize), limit: f32) -> bool;

    /// Keeps the k best by (distance², tie key), in order, as elements 0..k; false
    /// where the batch cannot decide. Needs `len() ≥ k`.
    ///
    /// # Safety
    /// As [`BlockCandidates::push_run`]; every stored slot is within the grid.
    unsafe fn select(&mut self, grid: &KnnGrid, k: usize) -> bool;

    /// Candidates held.
    fn len(&self) -> usize;

    /// Element `i`'s distance² and sorted slot.
    ///
    /// # Safety
    /// `i < len()`.
    unsafe fn get(&self, i: usize) -> (f32, u32);
}

/// Dense cells: a query's cell with at least this many times k points is searched
/// alone first.
const DENSE_CELL: usize = 2;

/// `KnnGrid::knn` for `8 ≤ k ≤ 16` through `cand` (empty, for query `q`), or `None`
/// where a batch cannot decide (the caller then runs the ring search). Inlined into
/// each instruction set's entry point, so the buffer's methods inline with it.
///
/// # Safety
/// The CPU has `C`'s features; `1 ≤ k ≤ 16`, `k ≤ index.len(), dist2.len()`.
#[inline(always)]
pub(super) unsafe fn knn_block<C: BlockCandidates>(
    grid: &KnnGrid,
    q: [f32; 3],
    k: usize,
    cand: &mut C,
    index: &mut [u32],
    dist2: &mut [f32],
) -> Option<usize> {
    let c = [grid.coord(&q, 0), grid.coord(&q, 1), grid.coord(&q, 2)];
    // The first batch: the query's cell alone where it is dense (it then usually
    // holds the answer, and ring 1 joins pruned to the k-th distance below), else
    // rings 0 and 1 (the 3×3×3 block).
    let centre = grid.run(c[0] as isize, c[0] as isize, c[1] as isize, c[2] as isize);
    let first = if centre.1 - centre.0 >= DENSE_CELL * k {
        1
    } else {
        2
    };
    let mut fits = true;
    // SAFETY (push_run, select, get): the features are the caller's; runs come from
    // the grid; `get` reads below k ≤ len after a successful select.
    for r in 0..first {
        for (x0, x1, y, z) in grid.ring_rows(c, r) {
            fits &= unsafe { cand.push_run(grid, grid.run(x0, x1, y, z), f32::INFINITY) };
        }
    }
    // SAFETY: as above; select needs len ≥ k (checked first).
    if !fits || cand.len() < k || !unsafe { cand.select(grid, k) } {
        return None;
    }
    // Further rings until nothing unvisited can come before the k-th; only their
    // points within the k-th distance join (rows pruned as the ring search does).
    let max_ring = grid.dims.into_iter().max().unwrap_or(0) as isize;
    for r in first..=max_ring + 1 {
        // SAFETY: k − 1 < len: the last select succeeded.
        let worst = unsafe { cand.get(k - 1) }.0;
        match grid.unvisited_bound(q, c, r as usize - 1) {
            Some(b) if worst >= b * b => {}
            _ => break,
        }
        for (x0, x1, y, z) in grid.ring_rows(c, r) {
            if let Some((x0, x1)) = grid.pruned_row(x0, x1, y, z, q, worst) {
                // SAFETY: the caller's features; the run comes from the grid.
                fits &= unsafe { cand.push_run(grid, grid.run(x0, x1, y, z), worst) };
            }
        }
        // SAFETY: as above; select needs len ≥ k (checked first).
        if !fits || (cand.len() > k && !unsafe { cand.select(grid, k) }) {
            return None;
        }
    }
    for i in 0..k {
        // SAFETY: i < k ≤ len after the last successful select.
        let (d, slot) = unsafe { cand.get(i) };
        dist2[i] = d;
        index[i] = grid.sorted_index[slot as usize];
    }
    Some(k)
}
