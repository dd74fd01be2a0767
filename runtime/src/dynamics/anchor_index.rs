//! The Neighbor-Attender's spatial index of one call: the point grid, the anchor
//! grid, and the anchors in the point grid's cell order. Built by one pool task while
//! the others compute the layer's per-point edge term (the two do not depend on
//! each other), so the serial build no longer leaves a core idle.

use crate::error::InputError;
use crate::neighbors::KnnGrid;

pub struct AnchorIndex {
    pub grid: KnnGrid,
    pub anchor_grid: KnnGrid,
    anchor_pos: Vec<[f32; 3]>,
    /// Anchor-list position of each point, or `u32::MAX` (marker for `order`).
    anchor_slot: Vec<u32>,
    /// The same per slot of the point grid's cell order (blocks read it in order).
    pub slot_anchor: Vec<u32>,
    /// Anchor-list positions in grid cell order (slot → anchor): the edge stage
    /// walks anchors in space, so the rows its neighbours gather are still in cache.
    order: Vec<u32>,
    /// Inverse of `order`: the cell-order slot of each anchor-list position.
    /// Per-anchor rows are stored by slot, so that points (stored in space order)
    /// read their nearest anchor's rows from nearby memory, not at random.
    pub slot_of: Vec<u32>,
    /// Anchor positions by slot.
    pub slot_pos: Vec<[f32; 3]>,
}

impl AnchorIndex {
    pub fn new(capacity: usize, max_anchors: usize) -> Self {
        AnchorIndex {
            grid: KnnGrid::with_capacity(capacity),
            // Coarse: it answers only the points whose own block could not prove
            // their nearest anchor (sparse regions), where a fine grid walks many
            // empty rings (24 vs 2 per cell: the fallbacks' share 4.0 → 2.5 %).
            anchor_grid: KnnGrid::with_occupancy(max_anchors, 24.0),
            anchor_pos: vec![[0.0; 3]; max_anchors],
            anchor_slot: vec![u32::MAX; capacity],
            slot_anchor: vec![u32::MAX; capacity],
            order: vec![0; max_anchors],
            slot_of: vec![0; max_anchors],
            slot_pos: vec![[0.0; 3]; max_anchors],
        }
    }

    /// Indexes points `x` (tie-break `ids`) and `anchors` (point indices, in the
    /// order of their ids). `prebuilt`: a grid over `x` with these ids the caller
    /// already has; else the own grid is built.
    pub fn prepare(
        &mut self,
        x: &[[f32; 3]],
        ids: &[u32],
        anchors: &[u32],
        prebuilt: Option<&KnnGrid>,
    ) -> Result<(), InputError> {
        let r = anchors.len();
        let grid = match prebuilt {
            Some(g) => {
                debug_assert_eq!(g.len(), x.len());
                g
            }
            None => {
                self.grid.build_with_ids(x, Some(ids))?;
                &self.grid
            }
        };
        for (slot, &a) in self.anchor_pos[..r].iter_mut().zip(anchors) {
            *slot = x[a as usize];
        }
        self.anchor_grid.build(&self.anchor_pos[..r])?;
        for (slot, &a) in anchors.iter().enumerate() {
            self.anchor_slot[a as usize] = slot as u32;
        }
        let mut next = 0;
        for (s, &pt) in grid.cell_order().iter().enumerate() {
            let slot = std::mem::replace(&mut self.anchor_slot[pt as usize], u32::MAX);
            self.slot_anchor[s] = slot;
            if slot != u32::MAX {
                self.order[next] = slot;
                next += 1;
            }
        }
        debug_assert_eq!(next, r);
        for (t, &a) in self.order[..r].iter().enumerate() {
            self.slot_of[a as usize] = t as u32;
            self.slot_pos[t] = self.anchor_pos[a as usize];
        }
        Ok(())
    }
}
