//! The Neighbor-Attender layer (paper §3.1, docs/model.md §4.3).
//!
//! The first linear layer of each MLP acts on a concatenation, so it is split by
//! input block and each block is evaluated where it is cheapest (an exact rewrite):
//! - edge MLP: `W·e_ij = x_i(A+C) + x_j(B−C) + ‖x_i−x_j‖·w_n + h_j·E + b`; the
//!   `h_j·E + x_j(B−C)` term is computed once per point (P rows) instead of once per
//!   edge (4P edges), the `x_i(A+C) + b` term once per anchor;
//! - update MLP: `h_p·U_h + f'_a·U_f + (x_p−x_a)·U_r + b`; the `f'_a·U_f` term once
//!   per anchor.
//!
//! The kNN of an anchor tile, its edge logits, softmax, aggregation and the anchor
//! term are fused in one task; the update of a point tile in another.

use crate::aligned::AlignedVec;
use crate::config::{EDGE_GEOMETRY, KINEMATIC_PARTICLES, MAX_NA_ROW};
use crate::error::InputError;
use crate::kernels::amx::Start;
use crate::kernels::{
    avx2_fma_available, avx512_available, prefetch, Activation, Linear, MatmulPrecision, TILE,
};
use crate::neighbors::KnnGrid;

mod edge_stage;

use super::anchor_index::AnchorIndex;
use crate::parallel::{
    for_each_row_tile, for_each_row_tile2_beside, for_each_scatter_tile, Permutation, ThreadPool,
};
use crate::schema;
use crate::scratch::{PerThread, Scratch};
use crate::weights::Weights;
use edge_stage::{anchor_aggregate, EdgeHalf, EdgeInputs};
use faer::Accum;

/// How many rows ahead a gather by index asks for its row.
pub(super) const PREFETCH_AHEAD: usize = 4;

/// Anchors handled per task in the edge stage (the scratch holds their kNN).
pub(crate) const ANCHOR_TILE: usize = 64;

pub struct NeighborAttender {
    pub din: usize,
    pub dout: usize,
    pub width: usize,
    pub neighbors: usize,
    /// Kinematic neighbours k of each anchor (docs/model.md §4.3): its k nearest
    /// points of [`NaInput::kinematic`] not among its s nearest, appended to its row
    /// (0: the paper's rows; only the trunk NA of a config that asks has k > 0).
    pub kinematic: usize,
    /// `[Din, D]` rows of the edge MLP's first layer acting on h_j (E).
    edge_h: Linear,
    /// x_j coefficient (B − C), `[3, D]`.
    edge_xj: Vec<f32>,
    /// x_i coefficient (A + C), `[3, D]`.
    edge_xi: Vec<f32>,
    /// ‖x_i − x_j‖ coefficient w_n, `[D]`.
    edge_norm: Vec<f32>,
    edge_bias: Vec<f32>,
    /// Second edge layer `D → 1`.
    edge_out: Vec<f32>,
    edge_out_bias: f32,
    /// fp16 copies of `edge_norm` and `edge_out` for the fp16 edge logits.
    #[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
    edge_half: EdgeHalf,
    /// Update MLP first layer, h_p block (with the layer's bias).
    update_h: Linear,
    /// Update MLP first layer, f'_a block `[10 + Din, D]` (no bias).
    update_f: Linear,
    /// Update MLP first layer, (x_p − x_a) block `[3, D]`.
    update_offset: Vec<f32>,
    update_out: Linear,
}

/// Buffers of one NA layer for up to `capacity` points.
pub struct NaBuffers {
    pub index: AnchorIndex,
    /// Per point: h_j·E + x_j(B−C), `[P, D]`.
    point_term: AlignedVec<f32>,
    /// Where the edge logits run in fp16: per point, one gathered row of
    /// `point_term` in fp16 (D values) and h_j in fp16 (Din padded to 32), so an edge
    /// reads 2 + ⌈Din/32⌉ cache lines instead of 2 + Din/16 (`NeighborAttender::half_row`).
    half_rows: AlignedVec<u16>,
    /// Per anchor: f'_a·U_f, `[r, D]`, rows by cell-order slot.
    anchor_term: AlignedVec<f32>,
    /// Nearest anchor (its cell-order slot) of every point.
    pub nearest: Vec<u32>,
    /// Scratch bits for checking that the point grid's cell order is a permutation
    /// before stage 2b scatters through it.
    order_seen: Vec<u64>,
}

impl NaBuffers {
    /// For layers of width `width` and inputs up to `max_din` wide.
    pub fn new(capacity: usize, max_anchors: usize, width: usize, max_din: usize) -> Self {
        NaBuffers {
            index: AnchorIndex::new(capacity, max_anchors),
            point_term: AlignedVec::zeroed(capacity * width),
            half_rows: AlignedVec::zeroed(capacity * half_row(width, max_din)),
            anchor_term: AlignedVec::zeroed(max_anchors * width),
            nearest: vec![0; capacity],
            order_seen: vec![0; capacity.div_ceil(64)],
        }
    }
}

/// A gathered fp16 row: the edge term (D, a multiple of 32) and h (Din padded to 32).
fn half_row(width: usize, din: usize) -> usize {
    width + din.div_ceil(32) * 32
}

/// Rows `r` of a `[rows, cols]` file-layout weight, transposed to `[len, out]`.
fn block(weight: &[f32], out: usize, inp: usize, cols: std::ops::Range<usize>) -> Vec<f32> {
    let mut w = Vec::with_capacity(cols.len() * out);
    for i in cols {
        for o in 0..out {
            w.push(weight[o * inp + i]);
        }
    }
    w
}

impl NeighborAttender {
    pub fn load(w: &Weights, prefix: &str, din: usize, dout: usize) -> Self {
        let c = &w.config().dynamics;
        let d = c.width;
        let g = EDGE_GEOMETRY;
        let [e0_w, e0_b, e1_w, e1_b, u0_w, u0_b, u1_w, u1_b] =
            schema::neighbor_attender_tensors(prefix);
        let e0 = w.get(&e0_w);
        let (ein, uin) = (g + din, 2 * din + g + 3);
        let a = block(e0, d, ein, 0..3);
        let b = block(e0, d, ein, 3..6);
        let cc = block(e0, d, ein, 6..9);
        let edge_xi = a.iter().zip(&cc).map(|(x, y)| x + y).collect();
        let edge_xj = b.iter().zip(&cc).map(|(x, y)| x - y).collect();
        let zeros_d = vec![0.0; d];
        let edge_norm = block(e0, d, ein, 9..10);
        let edge_out = w.get(&e1_w).to_vec();
        let u0 = w.get(&u0_w);
        let as_linear =
            |wt: Vec<f32>, bias: &[f32], rows: usize| Linear::new(rows, d, wt, bias.to_vec());
        NeighborAttender {
            din,
            dout,
            width: d,
            neighbors: c.neighbors,
            kinematic: 0,
            edge_h: as_linear(block(e0, d, ein, g..ein), &zeros_d, din),
            edge_xj,
            edge_xi,
            edge_half: EdgeHalf::new(&edge_norm, &edge_out),
            edge_norm,
            edge_bias: w.get(&e0_b).to_vec(),
            edge_out,
            edge_out_bias: w.get(&e1_b)[0],
            update_h: as_linear(block(u0, d, uin, 0..din), w.get(&u0_b), din),
            update_f: as_linear(block(u0, d, uin, din..din + g + din), &zeros_d, g + din),
            update_offset: block(u0, d, uin, din + g + din..uin),
            update_out: Linear::from_weights(w.get(&u1_w), w.get(&u1_b), dout, d),
        }
    }

    /// This layer with `k` kinematic neighbours per anchor (the trunk NA of a config
    /// with `dynamics.kinematic_neighbors` = k).
    pub fn with_kinematic_neighbors(mut self, k: usize) -> Self {
        self.kinematic = k;
        self
    }

    /// The longest row of an anchor: s + k (the scratch's kNN rows per anchor).
    pub fn row_len(&self) -> usize {
        self.neighbors + self.kinematic
    }

    /// The layer's weight matmuls in `p`; false where `p` is not available.
    pub fn set_precision(&mut self, p: MatmulPrecision) -> bool {
        [
            &mut self.edge_h,
            &mut self.update_h,
            &mut self.update_f,
            &mut self.update_out,
        ]
        .into_iter()
        .all(|l| l.set_precision(p))
    }

    /// Whether the edge logits run in fp16: beside bf16 matmuls, on a CPU with
    /// AVX512-FP16, for D a multiple of 32 up to 128 and rows of up to 16 neighbours,
    /// kinematic ones included (the fp16 kernels' shapes; stage 1 then writes only the
    /// fp16 rows, so every anchor must take the fp16 path).
    fn half_logits(&self) -> bool {
        self.edge_h.precision() == MatmulPrecision::Bf16
            && crate::kernels::half::available()
            && self.width.is_multiple_of(32)
            && self.width <= 128
            && self.row_len() <= 16
            && cfg!(target_arch = "x86_64")
    }

    /// The length of a point's row in `NaBuffers::half_rows` (u16 values).
    pub fn half_row(&self) -> usize {
        half_row(self.width, self.din)
    }

    /// Whether stage 1 can be done ahead ([`Ahead`]): the edge stage reads the
    /// fp16 gather rows (bf16 matmuls, AVX512-FP16; see `half_logits`).
    pub fn rows_ahead(&self) -> bool {
        self.half_logits()
    }

    /// Stage 1 for points of the caller's choosing: `out` (rows of
    /// [`NeighborAttender::half_row`]) gets the fp16 gather rows of the points at
    /// `x` with inputs `h` (`[rows, Din]`); `s.a` is scratch. Only where
    /// [`NeighborAttender::rows_ahead`].
    pub fn edge_rows(&self, x: &[[f32; 3]], h: &[f32], out: &mut [u16], s: &mut Scratch) {
        assert!(self.half_logits(), "fp16 gather rows off on this path");
        let (rows, d, din) = (x.len(), self.width, self.din);
        let o = &mut s.a[..rows * d];
        self.edge_h.matmul(&h[..rows * din], o, Accum::Replace);
        let hr = self.half_row();
        // SAFETY: `half_logits` says the CPU has AVX512-FP16 and D is a multiple of
        // 32; `out` holds a row of `half_row` per point.
        unsafe {
            half_edge_rows(
                o,
                x,
                &self.edge_xj,
                &h[..rows * din],
                din,
                &mut out[..rows * hr],
                hr,
            )
        };
    }

    pub fn scratch_floats(&self) -> usize {
        let edge = ANCHOR_TILE * (EDGE_GEOMETRY + self.din) + self.width;
        edge.max(TILE * self.width.max(self.dout))
    }

    /// `out = NA(x, h)` (`out` `[P, Dout]`) for the points and anchors of `input`
    /// (see [`NaInput`]), with the cross-stage work of `fusion` (see [`NaFusion`]).
    pub fn forward(
        &self,
        pool: &ThreadPool,
        input: NaInput<'_>,
        out: &mut [f32],
        bufs: &mut NaBuffers,
        scratch: &PerThread<Scratch>,
        fusion: NaFusion<'_, '_>,
    ) -> Result<(), InputError> {
        let NaInput {
            x,
            ids,
            h,
            anchors,
            grid,
            kinematic,
        } = input;
        let NaFusion { after_tile, ahead } = fusion;
        let (p, d, din) = (x.len(), self.width, self.din);
        let r = anchors.len();
        let half_logits = self.half_logits();
        assert!(
            ahead.is_none() || half_logits,
            "stage 1 ahead needs the fp16 rows"
        );
        let hr = self.half_row();
        let (rows_buf, done) = match ahead {
            Some(a) => (&mut a.rows[..p * hr], a.done),
            None => (&mut bufs.half_rows[..p * hr], 0..0),
        };

        // Task 0: the spatial index (grids, anchors in cell order), serial by
        // nature; the other tasks meanwhile: stage 1, the per-point edge term
        // h_j·E + x_j(B−C), which does not need the index.
        {
            // Task 0's own: the index and its error (a lock taken once, by task 0).
            let index = std::sync::Mutex::new((&mut bufs.index, None::<InputError>));
            let index_ahead = !done.is_empty();
            let build_index = || {
                if index_ahead {
                    return;
                }
                let mut own = index.lock().unwrap_or_else(|e| e.into_inner());
                let (ix, failed) = &mut *own;
                if let Err(e) = ix.prepare(x, ids, anchors, grid) {
                    *failed = Some(e);
                }
            };
            let terms = (&mut bufs.point_term[..p * d], d);
            let halves = (&mut *rows_buf, hr);
            let stage1 = |rows: std::ops::Range<usize>,
                          term_rows: &mut [f32],
                          half_rows: &mut [u16],
                          s: &mut Scratch| {
                let (r0, r1) = (rows.start, rows.end);
                if half_logits {
                    // The rows not done ahead: below and above `done`.
                    for (a, b) in [(r0, r1.min(done.start)), (r0.max(done.end), r1)] {
                        if a < b {
                            let rows = &mut half_rows[(a - r0) * hr..(b - r0) * hr];
                            self.edge_rows(&x[a..b], &h[a * din..b * din], rows, s);
                        }
                    }
                } else {
                    self.edge_h
                        .matmul(&h[r0 * din..r1 * din], term_rows, Accum::Replace);
                    add_xw_rows(term_rows, &x[r0..r1], &self.edge_xj);
                }
            };
            for_each_row_tile2_beside(pool, p, TILE, terms, halves, scratch, &build_index, &stage1);
            let (_, failed) = index.into_inner().unwrap_or_else(|e| e.into_inner());
            if let Some(e) = failed {
                return Err(e);
            }
        }
        let ix = &bufs.index;
        let grid = grid.unwrap_or(&ix.grid);

        // Stage 2: per tile of anchors (in cell order) — kNN, logits, softmax, f'_i,
        // then f'_i·U_f, scattered to the anchors' rows.
        let s_nb = self.neighbors.min(p);
        let k_nb = if kinematic.is_empty() {
            0
        } else {
            self.kinematic
        };
        assert!(
            kinematic.len() <= KINEMATIC_PARTICLES && kinematic.end <= p,
            "kinematic points {kinematic:?} of {p}"
        );
        let row = s_nb + k_nb;
        let ew = EDGE_GEOMETRY + din;
        {
            let (point_term, slot_pos) = (&bufs.point_term, &ix.slot_pos[..r]);
            let half_rows = half_logits.then_some(&rows_buf[..]);
            let at = (&mut bufs.anchor_term[..r * d], d);
            for_each_row_tile(pool, r, ANCHOR_TILE, at, scratch, &|rows, at, s| {
                let (a0, a1) = (rows.start, rows.end);
                let (fagg, rest) = s.a.split_at_mut((a1 - a0) * ew);
                let pre = &mut rest[..d];
                let edges = EdgeInputs {
                    x,
                    h,
                    din,
                    width: d,
                    point_term,
                    half_rows,
                    half_row: self.half_row(),
                    simd: d.is_multiple_of(16) && avx512_available(),
                    avx2: d.is_multiple_of(8) && avx2_fma_available(),
                };
                // The tile's kNN first, so that each anchor's edge rows can be
                // requested while the previous anchor's edges are computed.
                let (idx, d2) = (&mut s.idx[..], &mut s.d2[..]);
                let mut found = [0usize; ANCHOR_TILE];
                // Anchor positions by slot: contiguous for the tile.
                let tile_pos = &slot_pos[a0..a1];
                for ((&xi, f), (i, d)) in tile_pos
                    .iter()
                    .zip(&mut found)
                    .zip(idx.chunks_exact_mut(row).zip(d2.chunks_exact_mut(row)))
                {
                    *f = grid.knn(xi, s_nb, i, d);
                    if k_nb > 0 {
                        *f += kinematic_extras(x, ids, kinematic.clone(), xi, *f, i, d, k_nb);
                    }
                }
                for (a, (&xi, frow)) in tile_pos.iter().zip(fagg.chunks_exact_mut(ew)).enumerate() {
                    if a + 1 < a1 - a0 {
                        let next = &idx[(a + 1) * row..][..found[a + 1]];
                        edges.prefetch_rows(next);
                    }
                    let (i, d) = (&idx[a * row..][..found[a]], &d2[a * row..][..found[a]]);
                    anchor_aggregate(self, &edges, xi, i, d, pre, frow);
                }
                // Rows by cell-order slot: the tile's rows are contiguous. Built in
                // cache, stored past it (read only in stage 3, after every tile).
                let staged = &mut s.b[..(a1 - a0) * d];
                self.update_f.matmul(fagg, staged, Accum::Replace);
                crate::kernels::stream_row(at, staged);
                crate::kernels::stream_fence();
            });
        }

        // Stage 2b: every point's nearest anchor, in the point grid's cell order so
        // that the points of a cell share one gathered block of anchors (the anchor
        // grid answers what a block cannot prove).
        {
            let (agrid, member) = (&ix.anchor_grid, &ix.slot_anchor[..p]);
            let slot_of = &ix.slot_of[..r];
            // The grid's counting sort lists each point once; checked (O(p), no
            // allocation) because the scatter below relies on it.
            let cells = Permutation::check(grid.cell_order(), &mut bufs.order_seen)
                .expect("the point grid's cell order is a permutation");
            let near = (&mut bufs.nearest[..p], 1);
            for_each_scatter_tile(pool, cells, TILE, near, scratch, &|rows, out, s| {
                // The grids were rebuilt for this call: no stale block.
                s.nearest.reset();
                for i in rows {
                    let pt = cells.as_slice()[i] as usize;
                    let (a, _) = grid
                        .nearest_member_cached(x[pt], member, &mut s.nearest)
                        .or_else(|| agrid.nearest(x[pt]))
                        .expect("anchors are non-empty");
                    out.rows(i).0[0] = slot_of[a as usize];
                }
            });
        }

        // Stage 3: per point tile — nearest anchor, update MLP (+ residual).
        let residual = self.din == self.dout;
        let dout = self.dout;
        {
            let (near, aterm, apos) = (&bufs.nearest[..p], &bufs.anchor_term, &ix.slot_pos[..r]);
            let outs = (&mut out[..p * dout], dout);
            for_each_row_tile(pool, p, TILE, outs, scratch, &|rows, out_rows, s| {
                let (r0, r1) = (rows.start, rows.end);
                let hid = &mut s.a[..(r1 - r0) * d];
                self.update_h
                    .matmul(&h[r0 * din..r1 * din], hid, Accum::Replace);
                add_anchor_terms(
                    hid,
                    &x[r0..r1],
                    apos,
                    aterm,
                    &self.update_offset,
                    &near[r0..r1],
                );
                // The output tile is built in this thread's staging rows (in cache)
                // and stored to `out` past the cache at the end: a normal store to
                // those cold lines would first read each one in (write-allocate), and
                // the next pass over `out` starts long after this one.
                let mut stage = std::mem::take(&mut s.c);
                let o = &mut stage[..(r1 - r0) * dout];
                // bf16 + fp16: the hidden layer goes from the GELU straight to bf16.
                let h16 = &mut s.h16[..(r1 - r0) * d];
                if self.update_out.takes_bf16_rows() && self.update_h.bias_gelu_to_bf16(hid, h16) {
                    let start = if residual {
                        Start::Base(&h[r0 * din..r1 * din])
                    } else {
                        Start::Zero
                    };
                    self.update_out.forward_bf16_input(h16, start, o);
                } else {
                    self.update_h.bias_activation(hid, Activation::Gelu);
                    if residual {
                        self.update_out.forward_onto(hid, &h[r0 * din..r1 * din], o);
                    } else {
                        self.update_out.forward(hid, o, Activation::None);
                    }
                }
                if let Some(f) = after_tile {
                    f(r0 / TILE, o, s);
                }
                crate::kernels::stream_row(out_rows, o);
                crate::kernels::stream_fence();
                s.c = stage;
            });
        }
        Ok(())
    }
}

/// What [`NeighborAttender::forward`] reads: `x` `[P]`, `h` `[P, Din]`.
pub struct NaInput<'a> {
    pub x: &'a [[f32; 3]],
    /// `ids[i]` is point i's index in the caller's numbering, which breaks distance
    /// ties (docs/model.md §4.4) when points are stored permuted.
    pub ids: &'a [u32],
    pub h: &'a [f32],
    /// Distinct point indices, listed in the order of their ids.
    pub anchors: &'a [u32],
    /// A grid over `x` with these ids if the caller has one (see
    /// [`KnnGrid::renumber_in_cell_order`]); else the layer builds its own.
    pub grid: Option<&'a KnnGrid>,
    /// The kinematic points (storage indices, at most 78) whose k nearest join every
    /// anchor's row where the layer has kinematic neighbours (empty: none).
    pub kinematic: std::ops::Range<usize>,
}

/// Appends to an anchor's kNN row (`found` of its s nearest in `idx`/`d2`) its `k`
/// nearest points of `kinematic` that are not among them, ranked by (the f32 squared
/// distance of docs/model.md §4.4, id) as the trainer's `NaPlan` ranks them; returns
/// how many it appended (k, or fewer where fewer points are left).
#[allow(clippy::too_many_arguments)]
fn kinematic_extras(
    x: &[[f32; 3]],
    ids: &[u32],
    kinematic: std::ops::Range<usize>,
    q: [f32; 3],
    found: usize,
    idx: &mut [u32],
    d2: &mut [f32],
    k: usize,
) -> usize {
    // The row's points that are kinematic (usually none): only those are skipped.
    let (lo, hi) = (kinematic.start as u32, kinematic.end as u32);
    let mut taken = [0u32; MAX_NA_ROW];
    let mut n_taken = 0;
    for &j in &idx[..found] {
        if (lo..hi).contains(&j) {
            taken[n_taken] = j;
            n_taken += 1;
        }
    }
    let taken = &taken[..n_taken];
    // The k best so far, sorted by (key, id): an insertion into at most k
    // (< MAX_NA_ROW) slots per candidate, on the stack.
    let mut best = [(0f32, 0u32, 0u32); MAX_NA_ROW];
    let mut len = 0;
    for j in kinematic {
        if taken.contains(&(j as u32)) {
            continue;
        }
        let p = x[j];
        let (dx, dy, dz) = (p[0] - q[0], p[1] - q[1], p[2] - q[2]);
        let c = ((dx * dx + dy * dy) + dz * dz, ids[j], j as u32);
        let worse = |a: &(f32, u32, u32)| a.0.total_cmp(&c.0).then(a.1.cmp(&c.1)).is_gt();
        if len == k && !worse(&best[k - 1]) {
            continue;
        }
        // First slot holding a worse candidate; shift the tail down by one.
        let at = best[..len].iter().position(worse).unwrap_or(len);
        let end = len.min(k - 1);
        best.copy_within(at..end, at + 1);
        best[at] = c;
        len = (len + 1).min(k);
    }
    for (e, &(key, _, j)) in best[..len].iter().enumerate() {
        idx[found + e] = j;
        d2[found + e] = key;
    }
    len
}

/// The cross-stage work [`NeighborAttender::forward`] does for its caller (none by
/// default): the fusions of the step's plan, declared rather than threaded through.
#[derive(Default)]
pub struct NaFusion<'a, 'f> {
    /// Run on each finished output tile (`TILE` rows from `t·TILE`) while it is in
    /// cache, by the task that wrote it (the next Performer block's pass 1:
    /// [`super::attention::KeysPass`]).
    pub after_tile: Option<&'a AfterTile<'f>>,
    /// Stage 1 and the index done ahead by the caller (only where
    /// [`NeighborAttender::rows_ahead`]).
    pub ahead: Option<Ahead<'a>>,
}

/// A consumer of the NA's finished output tiles: `(tile, rows, scratch)`. The rows
/// are the task's staging rows, taken out of the scratch for the call (its `c` is
/// empty meanwhile; `a` and `b` are free to use).
pub type AfterTile<'a> = dyn Fn(usize, &[f32], &mut Scratch) + Sync + 'a;

/// Stage 1 and the spatial index of a call done ahead, by the producer of the
/// tokens while they were in cache ([`NeighborAttender::edge_rows`],
/// `NaBuffers::index` prepared for the call): `rows` holds the
/// fp16 gather rows of all P points (rows `done` written, the rest written by the
/// call); a non-empty `done` also says the index is prepared.
pub struct Ahead<'a> {
    pub rows: &'a mut [u16],
    pub done: std::ops::Range<usize>,
}

/// Stage 3's per-point part: `row += f'_a·U_f + (x_p − x_a)·U_r` with a = a(p),
/// the point's nearest anchor (a cell-order slot: `aterm` and `apos` by slot), for
/// each row of a point tile.
#[multiversion::multiversion(targets(
    "x86_64+avx512f+avx512bw+avx512vl+fma",
    "x86_64+avx2+fma",
    "aarch64+neon"
))]
#[allow(clippy::too_many_arguments)]
fn add_anchor_terms(
    hid: &mut [f32],
    tile_x: &[[f32; 3]],
    apos: &[[f32; 3]],
    aterm: &[f32],
    update_offset: &[f32],
    nearest: &[u32],
) {
    let d = update_offset.len() / 3;
    for (i, ((row, xp), &a)) in hid.chunks_exact_mut(d).zip(tile_x).zip(nearest).enumerate() {
        // The anchor rows are a gather: ask for the one needed a few points ahead.
        if let Some(&ahead) = nearest.get(i + PREFETCH_AHEAD) {
            prefetch(&aterm[ahead as usize * d..(ahead as usize + 1) * d]);
        }
        let xa = apos[a as usize];
        let off = [xp[0] - xa[0], xp[1] - xa[1], xp[2] - xa[2]];
        let term = &aterm[a as usize * d..(a as usize + 1) * d];
        row.iter_mut().zip(term).for_each(|(o, t)| *o += t);
        add_xw(row, &off, update_offset);
    }
}

/// The gathered fp16 rows of a tile, nearest even: `out_r = [fp16(rows_r + x_r·W) |
/// fp16(h_r), zero-padded]`, `stride` apart (see `half::avx512fp16::add_xw_to_bits`
/// and `rows_to_bits`).
///
/// # Safety
/// The CPU has AVX512-FP16, D is a multiple of 32 and `stride` is
/// [`half_row`]`(D, din)` (without it, on other architectures, a no-op).
unsafe fn half_edge_rows(
    rows: &[f32],
    x: &[[f32; 3]],
    w: &[f32],
    h: &[f32],
    din: usize,
    out: &mut [u16],
    stride: usize,
) {
    #[cfg(target_arch = "x86_64")]
    {
        use crate::kernels::half::avx512fp16::{add_xw_to_bits, rows_to_bits};
        let stream = crate::kernels::streaming_stores();
        let d = w.len() / 3;
        add_xw_to_bits(rows, x, w, out, stride, stream);
        rows_to_bits(h, din, &mut out[d..], stride, stream);
        // The rows were stored non-temporally; other tasks gather them next.
        crate::kernels::stream_fence();
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = (rows, x, w, h, din, out, stride);
}

/// `row_i += x_i·W` for each row of a tile (`W` `[3, D]`).
#[multiversion::multiversion(targets(
    "x86_64+avx512f+avx512bw+avx512vl+fma",
    "x86_64+avx2+fma",
    "aarch64+neon"
))]
fn add_xw_rows(rows: &mut [f32], x: &[[f32; 3]], w: &[f32]) {
    let d = w.len() / 3;
    for (row, xp) in rows.chunks_exact_mut(d).zip(x) {
        add_xw(row, xp, w);
    }
}

/// `row += v·W` for a 3-vector v and `W` `[3, D]`.
#[inline(always)]
pub(super) fn add_xw(row: &mut [f32], v: &[f32; 3], w: &[f32]) {
    let d = row.len();
    let (w0, rest) = w.split_at(d);
    let (w1, w2) = rest.split_at(d);
    // Zipped iterators: no bounds checks, so the loop vectorizes.
    for (((o, &a), &b), &c) in row.iter_mut().zip(w0).zip(w1).zip(w2) {
        *o += v[0] * a + v[1] * b + v[2] * c;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::SplitMix64;

    /// The kinematic extras are the k best of a full sort by (distance², id) of the
    /// kinematic points not in the row, with duplicated positions (equal keys, ties
    /// broken by id), kinematic points already in the row, and k past the candidates.
    #[test]
    fn kinematic_extras_match_a_full_sort() {
        let mut rng = SplitMix64::new(9);
        for case in 0..200 {
            let p = 120;
            let kin = 40..118;
            let mut x: Vec<[f32; 3]> = (0..p)
                .map(|_| {
                    let mut u = || (rng.next_f64() * 0.1) as f32;
                    [u(), u(), u()]
                })
                .collect();
            // Every third kinematic point repeats its predecessor: equal keys.
            for j in (kin.start + 1..kin.end).step_by(3) {
                x[j] = x[j - 1];
            }
            // Ids: a permutation, so ties are not broken by storage order.
            let ids: Vec<u32> = (0..p as u32).map(|i| (i * 37) % p as u32).collect();
            let q = x[case % p];
            let found = 16;
            let mut idx = [0u32; MAX_NA_ROW];
            let mut d2 = [0f32; MAX_NA_ROW];
            for (e, slot) in idx[..found].iter_mut().enumerate() {
                // Some of the row's points are kinematic ones.
                *slot = ((case * 7 + e * 11) % p) as u32;
            }
            let k = [1, 6, 16, 48][case % 4];
            let got = kinematic_extras(&x, &ids, kin.clone(), q, found, &mut idx, &mut d2, k);
            let key = |j: usize| {
                let (dx, dy, dz) = (x[j][0] - q[0], x[j][1] - q[1], x[j][2] - q[2]);
                (dx * dx + dy * dy) + dz * dz
            };
            let mut want: Vec<usize> = kin
                .clone()
                .filter(|&j| !idx[..found].contains(&(j as u32)))
                .collect();
            want.sort_by(|&a, &b| key(a).total_cmp(&key(b)).then(ids[a].cmp(&ids[b])));
            want.truncate(k);
            assert_eq!(got, want.len(), "case {case}");
            let extra: Vec<usize> = idx[found..found + got]
                .iter()
                .map(|&j| j as usize)
                .collect();
            assert_eq!(extra, want, "case {case}");
            for (e, &j) in want.iter().enumerate() {
                assert_eq!(d2[found + e].to_bits(), key(j).to_bits());
            }
        }
    }

    /// The fp16 gather rows give the bits of the f32 passes they replace — the edge
    /// term (`add_xw_rows` then fp16), then h in fp16 with zeros to the padded width —
    /// on lines and off them, for input widths with and without padding.
    #[test]
    #[cfg_attr(
        not(hdvpd_host_avx512fp16),
        ignore = "needs AVX512-FP16 (this CPU lacks it)"
    )]
    fn half_edge_rows_match_the_f32_passes() {
        assert!(
            crate::kernels::half::available(),
            "the CPU has AVX512-FP16 but the runtime does not use it"
        );
        let mut rng = SplitMix64::new(3);
        for (d, din) in [(32, 19), (64, 64), (64, 19), (128, 70)] {
            for (rows, offset) in [(1, 0), (37, 0), (37, 16)] {
                let mut rand = |n: usize| -> Vec<f32> {
                    (0..n)
                        .map(|_| (rng.next_f64() * 4.0 - 2.0) as f32)
                        .collect()
                };
                let base = rand(rows * d);
                let w = rand(3 * d);
                let h = rand(rows * din);
                let x: Vec<[f32; 3]> = rand(rows * 3)
                    .chunks(3)
                    .map(|c| [c[0], c[1], c[2]])
                    .collect();
                let mut two = base.clone();
                add_xw_rows(&mut two, &x, &w);
                let stride = half_row(d, din);
                let bits = crate::kernels::half::to_bits;
                let mut want = vec![0u16; rows * stride];
                for r in 0..rows {
                    for c in 0..d {
                        want[r * stride + c] = bits(two[r * d + c]);
                    }
                    for c in 0..din {
                        want[r * stride + d + c] = bits(h[r * din + c]);
                    }
                }
                let mut buf = AlignedVec::<u16>::zeroed(rows * stride + offset);
                buf.iter_mut().for_each(|v| *v = 0xFFFF);
                let got = &mut buf[offset..];
                // SAFETY: AVX512-FP16 asserted above; D ∈ {32, 64, 128} is a multiple of 32
                // and `stride` is `half_row(D, din)`; `got` holds rows × stride values.
                unsafe { half_edge_rows(&base, &x, &w, &h, din, got, stride) };
                assert_eq!(
                    &got[..],
                    &want[..],
                    "D = {d}, Din = {din}, rows = {rows}, offset {offset}"
                );
            }
        }
    }
}
