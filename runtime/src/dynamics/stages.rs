//! The step of the attention variants (interlacer, performer-pct) as an explicit list
//! of stages, decided once — at construction, and again when a choice that shapes it
//! changes ([`crate::Dynamics::set_trunk_stage1_ahead`]). `Dynamics::forward` runs the
//! list in order; which cross-stage fusions happen is a property of the list (the
//! flags below), not of branches inside the stages. The gnn variant has its own
//! network and is not planned here.
//!
//! Buffers (all sized at construction, see `Dynamics::new`): `sorted_x/f[t]` the input
//! states in cell order, `token_in` one state's token inputs, `tokens` the two states'
//! tokens then the kinematic ones (the merged set), `tokens_alt` the trunk NA's output
//! (ping-pong), `performer` the Performer blocks' sums and φ(q) rows, `trunk_rows` the
//! trunk NA's fp16 stage-1 gather rows, `na` the Neighbor-Attender's index and terms.

use super::network::{AttentionNetwork, StepEncoder};

/// One stage; the doc of each says what it reads and writes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Stage {
    /// Reads the input states and anchors; writes the sort grids (which then serve
    /// as the step NAs' grids), `perm`, `inverse`, `sorted_x/f`, the internal anchors
    /// of both states, and the two states' halves of the merged `positions` and
    /// tie-break ids.
    Sort,
    /// Reads the skeletons; writes the kinematic particles' rows of `positions` and
    /// their network inputs. First, so that the trunk's index can be built while the
    /// step encoders run.
    KinematicPositions,
    /// State `state`'s step encoder: fills `token_in` from `sorted_x/f[state]`, then
    /// the Neighbor-Attender or the linear embedding writes the state's rows of
    /// `tokens`. With `keys`, the following block's first pass (the key sums) runs
    /// inside the NA's update pass and leaves its sums in `performer`.
    StepEncoder {
        /// The input state: 0 for T−2, 1 for T−1.
        state: usize,
        /// Whether the following block's key sums run inside the NA's update pass.
        keys: bool,
    },
    /// State `state`'s Performer block, in place on its rows of `tokens`
    /// (`after_keys`: the key sums are already in `performer`). With `trunk_rows` its
    /// last pass also writes the trunk NA's stage-1 rows of the state into
    /// `trunk_rows` while the tokens are in cache; with `trunk_index` it also builds
    /// the trunk NA's spatial index (`na.index`) as a side task.
    StepBlock {
        /// The input state: 0 for T−2, 1 for T−1.
        state: usize,
        /// Whether the key sums are already in `performer`.
        after_keys: bool,
        /// Whether the last pass also writes the state's trunk NA stage-1 rows.
        trunk_rows: bool,
        /// Whether it also builds the trunk NA's spatial index, as a side task.
        trunk_index: bool,
    },
    /// Reads the kinematic inputs; writes the kinematic rows of `tokens`
    /// (embedding, then the softmax attention block).
    Kinematic,
    /// The trunk Neighbor-Attender over the merged set: reads `tokens`, `positions`,
    /// the trunk anchors (and `trunk_rows` where `rows_ahead`), writes `tokens_alt`;
    /// with `keys` the first trunk block's key sums run inside its update pass.
    TrunkNa {
        /// Whether the first trunk block's key sums run inside the NA's update pass.
        keys: bool,
        /// Whether the step blocks already wrote the stage-1 rows into `trunk_rows`.
        rows_ahead: bool,
    },
    /// The trunk's Performer blocks on the T−1 rows of `tokens_alt` (`in_alt`) or of
    /// `tokens`, in place (`after_keys`: the first block's key sums are done).
    TrunkBlocks {
        /// Whether the first block's key sums are already done.
        after_keys: bool,
        /// Whether the blocks run on `tokens_alt` (else on `tokens`).
        in_alt: bool,
    },
}

impl Stage {
    /// The slot of [`super::STAGES`] its time is counted in.
    pub fn timing_slot(self) -> usize {
        match self {
            Stage::Sort => 0,
            Stage::KinematicPositions => 3,
            Stage::StepEncoder { .. } => 1,
            Stage::StepBlock { .. } => 2,
            Stage::Kinematic => 3,
            Stage::TrunkNa { .. } => 4,
            Stage::TrunkBlocks { .. } => 5,
        }
    }
}

/// Stages of the longest plan: sort, kinematic positions, 2 × (encoder, block),
/// kinematic block, trunk NA, trunk blocks.
const MAX_STAGES: usize = 9;

/// A step's stages in execution order (no allocation: a fixed array).
#[derive(Clone, Copy, Debug)]
pub struct Stages {
    list: [Stage; MAX_STAGES],
    len: usize,
}

impl Stages {
    /// The plan of an attention network; `stage1_ahead` allows the trunk NA's stage 1
    /// and index to be done by the step blocks (where the network can: every step
    /// encoder is an NA and the trunk NA reads fp16 gather rows).
    pub(crate) fn attention(net: &AttentionNetwork, stage1_ahead: bool) -> Self {
        let mut plan = Stages {
            list: [Stage::Sort; MAX_STAGES],
            len: 0,
        };
        let all_na = net
            .steps
            .iter()
            .all(|s| matches!(s.encoder, StepEncoder::NeighborAttender(_)));
        let rows_ahead =
            stage1_ahead && all_na && net.trunk_na.as_ref().is_some_and(|na| na.rows_ahead());
        plan.push(Stage::Sort);
        plan.push(Stage::KinematicPositions);
        for (state, step) in net.steps.iter().enumerate() {
            let na = matches!(step.encoder, StepEncoder::NeighborAttender(_));
            plan.push(Stage::StepEncoder { state, keys: na });
            plan.push(Stage::StepBlock {
                state,
                after_keys: na,
                trunk_rows: rows_ahead,
                trunk_index: rows_ahead && state == 1,
            });
        }
        plan.push(Stage::Kinematic);
        let trunk_na = net.trunk_na.is_some();
        let keys = trunk_na && !net.trunk.is_empty();
        if trunk_na {
            plan.push(Stage::TrunkNa { keys, rows_ahead });
        }
        plan.push(Stage::TrunkBlocks {
            after_keys: keys,
            in_alt: trunk_na,
        });
        plan
    }

    fn push(&mut self, s: Stage) {
        self.list[self.len] = s;
        self.len += 1;
    }

    /// The stages, in execution order.
    pub fn as_slice(&self) -> &[Stage] {
        &self.list[..self.len]
    }

    /// Whether the final tokens are in `tokens_alt`.
    pub fn ends_in_alt(&self) -> bool {
        self.as_slice()
            .iter()
            .any(|s| matches!(s, Stage::TrunkBlocks { in_alt: true, .. }))
    }
}
