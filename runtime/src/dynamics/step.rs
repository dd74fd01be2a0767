//! The dynamics runtime: buffers planned for a particle capacity at construction, one
//! step or an H-step rollout per call, no heap allocation after construction.

use std::sync::Arc;

use crate::aligned::AlignedVec;
use crate::config::{ModelConfig, Variant, KINEMATIC_INPUT, KINEMATIC_PARTICLES, SKELETON_STEPS};
use crate::error::{Error, InputError};
use crate::kernels::activation::fast_tanh;
use crate::kernels::linear::too_wide;
use crate::kernels::{copy_row, Activation, KernelChoice, MatmulPrecision, TILE};
use crate::limits::{check_features, check_max, check_memory, check_positions, MAX_PARTICLES};
use crate::neighbors::KnnGrid;
use crate::parallel::{
    for_each_scatter_tile2, run_each, ClaimSet, DisjointChunks, Permutation, ThreadPool,
};
use crate::rng::sample_without_replacement;
use crate::scratch::{PerThread, Scratch};
use crate::weights::Weights;

use super::attention::{
    performer_chain, performer_chain_after_keys, KeysPass, LastPass, PerformerBuffers,
};
use super::gnn::{GnnBuffers, GnnNetwork};
use super::kinematic::{kinematic_particles, Skeleton};
use super::neighbor_attender::{AfterTile, Ahead, NaBuffers, NaFusion, NaInput};
use super::network::{AttentionNetwork, Head, StepEncoder};
use super::stages::{Stage, Stages};

/// The packed dynamics network of a weights file.
enum Network {
    /// Shared with `forward` for the length of a step (an `Arc` clone, no allocation),
    /// so that its stages can borrow the buffers mutably beside it.
    Attention(Arc<AttentionNetwork>),
    Gnn(Box<GnnNetwork>, Box<GnnBuffers>),
}

/// Two particle states and the three skeletons (T−2, T−1, T) of one step.
pub struct StepInput<'a> {
    /// Positions of state T−2 (world frame, metres), one per particle: `[N]`, the same
    /// N as `x_last`.
    pub x_prev: &'a [[f32; 3]],
    /// Features of state T−2, row-major `[N, F]`.
    pub f_prev: &'a [f32],
    /// Positions of state T−1 (world frame, metres), `[N]`.
    pub x_last: &'a [[f32; 3]],
    /// Features of state T−1, row-major `[N, F]`.
    pub f_last: &'a [f32],
    /// The robot's skeletons at T−2, T−1 and T.
    pub skeletons: &'a [Skeleton; SKELETON_STEPS],
}

/// Where the Neighbor-Attender anchors come from.
#[derive(Clone, Copy, Debug)]
pub enum AnchorChoice<'a> {
    /// Sampled uniformly without replacement from this seed.
    Seeded(u64),
    /// Given by the caller: point indices for the T−2 set, the T−1 set and the merged
    /// trunk set (`[x_prev | x_last | 78 kinematic]`). Order does not matter.
    Given {
        /// Distinct indices into `x_prev`, exactly ⌈N / anchor_divisor⌉ of them.
        prev: &'a [u32],
        /// Distinct indices into `x_last`, as many as `prev`.
        last: &'a [u32],
        /// Distinct indices into the merged trunk set, ⌈(2N + 78) / d⌉ of them (d: the
        /// anchor divisor; for `gnn`, the abstract divisor).
        trunk: &'a [u32],
    },
}

/// Stages of a step, for the per-stage timing breakdown (the attention variants'
/// planned stages map onto them by `Stage::timing_slot`: the spatial sort counts in
/// the first, each state's token fill in the step encoders').
pub const STAGES: [&str; 7] = [
    "validate+anchors+sort",
    "step encoders",
    "step Performer",
    "kinematic",
    "trunk NA/GNN",
    "trunk Performer",
    "head",
];

/// The anchors a step used (sorted ascending), readable after the call.
pub struct UsedAnchors<'a> {
    /// Indices into the T−2 state.
    pub prev: &'a [u32],
    /// Indices into the T−1 state.
    pub last: &'a [u32],
    /// Indices into the merged trunk set `[x_prev | x_last | 78 kinematic]`.
    pub trunk: &'a [u32],
}

/// The dynamics runtime: a model's network, its own thread pool and every buffer for
/// up to [`Dynamics::capacity`] particles per state, allocated by [`Dynamics::new`];
/// [`Dynamics::step`] and [`Dynamics::rollout`] make no heap allocation after warm-up.
pub struct Dynamics {
    config: ModelConfig,
    network: Network,
    head: Head,
    pool: ThreadPool,
    capacity: usize,
    scratch: PerThread<Scratch>,
    token_in: Vec<f32>,
    tokens: AlignedVec<f32>,
    tokens_alt: AlignedVec<f32>,
    positions: Vec<[f32; 3]>,
    kin_in: Vec<f32>,
    na: NaBuffers,
    /// The trunk NA's fp16 gather rows, written ahead by the step encoders' last
    /// passes (see `forward`); empty where the trunk does not use them.
    trunk_rows: AlignedVec<u16>,
    /// Per-tile claims of one timestep's `trunk_rows` (the Performer pass that writes
    /// them ahead).
    trunk_claims: ClaimSet,
    performer: PerformerBuffers,
    /// Anchors in the caller's numbering (sorted) and in internal numbering.
    anchors: [Vec<u32>; 3],
    internal_anchors: [Vec<u32>; 3],
    anchor_counts: [usize; 3],
    /// Spatial order: `perm[t][i]` is the caller's index of internal particle i of
    /// input set t; the step runs on particles sorted by grid cell so that
    /// neighbour gathers hit cache (results do not depend on it: ties use `ids`).
    perm: [Vec<u32>; 2],
    /// Scratch bits for checking that `perm[1]` is a permutation before the head
    /// scatters through it (`parallel::Permutation::check`).
    perm_seen: Vec<u64>,
    inverse: Vec<u32>,
    sorted_x: [Vec<[f32; 3]>; 2],
    sorted_f: [Vec<f32>; 2],
    trunk_ids: Vec<u32>,
    sample_scratch: Vec<u32>,
    /// Per input state: the grid that sorts it, then its step NA's grid.
    sort_grids: [KnnGrid; 2],
    /// Seconds spent per stage in the last step (see [`STAGES`]).
    stage_seconds: [f64; 7],
    precision: MatmulPrecision,
    /// This instance's trunk stage-1-ahead choice.
    stage1_ahead: bool,
    /// The attention variants' step, stage by stage (see `stages`); empty for gnn.
    stages: Option<Stages>,
    /// The kernels this instance runs (active on its creator's thread at `new`).
    kernels: KernelChoice,
}

/// Number of anchors of a set of `p` points.
pub fn anchor_count(p: usize, divisor: usize) -> usize {
    p.div_ceil(divisor)
}

impl Dynamics {
    /// Packs the weights and allocates every buffer for up to `capacity` particles
    /// per state, with a pool of `threads` threads (the caller's thread included).
    /// The instance runs the kernels of the [`KernelChoice`] active on the calling
    /// thread (the default: the fastest this CPU has) for its whole life.
    pub fn new(weights: &Weights, capacity: usize, threads: usize) -> Result<Self, Error> {
        let kernels = KernelChoice::active();
        let config = weights.config().clone();
        config.validate()?;
        check_max("runtime capacity (particles)", capacity, MAX_PARTICLES)?;
        check_max("runtime threads", threads, crate::parallel::MAX_THREADS)?;
        check_memory(
            "dynamics runtime",
            runtime_bytes(&config, capacity, threads),
        )?;
        let head = Head::load(weights);
        let d = config.dynamics.width;
        let f = config.feature_dim;
        let m = 2 * capacity + KINEMATIC_PARTICLES;
        let div = config.dynamics.anchor_divisor;
        let g = &config.dynamics.gnn;
        let trunk_anchors = anchor_count(m, trunk_divisor(&config));
        let (network, net_floats) = if config.dynamics.variant == Variant::Gnn {
            let net = GnnNetwork::load(weights);
            let floats = net.scratch_floats();
            let k = g.abstract_neighbors;
            let bufs = GnnBuffers::new(m, trunk_anchors, g.latent, k);
            (Network::Gnn(Box::new(net), Box::new(bufs)), floats)
        } else {
            let net = AttentionNetwork::load(weights);
            let floats = net.scratch_floats();
            (Network::Attention(Arc::new(net)), floats)
        };
        let trunk_rows = match &network {
            Network::Attention(net) => net.trunk_na.as_ref().map_or(0, |na| m * na.half_row()),
            Network::Gnn(..) => 0,
        };
        let alt_len = if matches!(network, Network::Attention(_)) {
            m * d
        } else {
            0
        };
        // Token rows are D wide (L for gnn).
        let width = config.head_width();
        let floats = net_floats
            .max(TILE * (3 + f).max(width))
            .max(KINEMATIC_PARTICLES * (KINEMATIC_PARTICLES + 256));
        // kNN rows per anchor: s, + k kinematic ones in the trunk NA.
        let k = config.dynamics.neighbors + config.dynamics.kinematic_neighbors;
        let stages = match &network {
            Network::Attention(net) => Some(Stages::attention(net, true)),
            Network::Gnn(..) => None,
        };
        Ok(Dynamics {
            network,
            head,
            pool: ThreadPool::try_new(threads)?,
            capacity,
            scratch: PerThread::new(threads.max(1), || {
                Scratch::new(floats, k * super::neighbor_attender::ANCHOR_TILE)
            }),
            token_in: vec![0.0; capacity * (f + 3)],
            tokens: AlignedVec::zeroed(m * width),
            tokens_alt: AlignedVec::zeroed(alt_len),
            positions: vec![[0.0; 3]; m],
            kin_in: vec![0.0; KINEMATIC_PARTICLES * KINEMATIC_INPUT],
            na: NaBuffers::new(m, anchor_count(m, div), d, d.max(f + 3)),
            trunk_rows: AlignedVec::zeroed(trunk_rows),
            trunk_claims: ClaimSet::new(capacity.div_ceil(TILE)),
            performer: PerformerBuffers::new(m, config.dynamics.key_dim, d),
            anchors: [
                vec![0; anchor_count(capacity, div)],
                vec![0; anchor_count(capacity, div)],
                vec![0; trunk_anchors],
            ],
            internal_anchors: [
                vec![0; anchor_count(capacity, div)],
                vec![0; anchor_count(capacity, div)],
                vec![0; trunk_anchors],
            ],
            anchor_counts: [0; 3],
            perm: [vec![0; capacity], vec![0; capacity]],
            perm_seen: vec![0; capacity.div_ceil(64)],
            inverse: vec![0; 2 * capacity],
            sorted_x: [vec![[0.0; 3]; capacity], vec![[0.0; 3]; capacity]],
            sorted_f: [vec![0.0; capacity * f], vec![0.0; capacity * f]],
            trunk_ids: vec![0; m],
            sample_scratch: vec![0; m],
            sort_grids: [
                KnnGrid::with_capacity(capacity),
                KnnGrid::with_capacity(capacity),
            ],
            stage_seconds: [0.0; 7],
            precision: MatmulPrecision::F32,
            stage1_ahead: true,
            stages,
            kernels,
            config,
        })
    }

    /// Chooses the arithmetic of the weight matmuls (default f32, the reference).
    /// `Bf16` runs them on AMX tiles with bf16 operands and f32 accumulation (the
    /// matmuls ~3× faster, the whole step ~10 % on Sapphire Rapids: the rest of the
    /// step is neighbour search and element-wise work), within the bf16 tolerance
    /// stated in docs/model.md; an error where the CPU or OS has no AMX. Set-up
    /// time: packs the bf16 weights once.
    pub fn set_matmul_precision(&mut self, p: MatmulPrecision) -> Result<(), Error> {
        p.require()?;
        let ok = match &mut self.network {
            // No step is running (`&mut self`): the network is not shared.
            Network::Attention(net) => Arc::get_mut(net).is_some_and(|net| net.set_precision(p)),
            Network::Gnn(net, _) => net.set_precision(p),
        };
        let ok = ok && self.head.linear.set_precision(p);
        if !ok {
            // All back to the reference rather than a mixed network.
            self.set_matmul_precision(MatmulPrecision::F32)?;
            return Err(too_wide());
        }
        self.precision = p;
        // The trunk's stage 1 ahead depends on the NAs' row format (fp16 with bf16).
        self.set_trunk_stage1_ahead(self.stage1_ahead);
        Ok(())
    }

    /// The matmul arithmetic in use (see [`Dynamics::set_matmul_precision`]).
    pub fn matmul_precision(&self) -> MatmulPrecision {
        self.precision
    }

    /// Whether the step encoders' last passes do the trunk NA's stage 1 and build its
    /// index (on by default), or leave both to the trunk NA: the same bits either
    /// way, read at every step (for tests and measurement).
    pub fn set_trunk_stage1_ahead(&mut self, on: bool) {
        self.stage1_ahead = on;
        if let Network::Attention(net) = &self.network {
            // Under this instance's kernels: whether the fp16 rows exist depends on them.
            let _kernels = self.kernels.enter();
            self.stages = Some(Stages::attention(net, on));
        }
    }

    /// The stages a step of the attention variants runs, in order (None for gnn):
    /// what each reads and writes, and which fusions are on (`dynamics::stages`).
    pub fn stages(&self) -> Option<&[Stage]> {
        self.stages.as_ref().map(Stages::as_slice)
    }

    /// Whether the next step does the trunk's stage 1 ahead where it can.
    pub fn trunk_stage1_ahead(&self) -> bool {
        self.stage1_ahead
    }

    /// The kernels this instance runs.
    pub fn kernel_choice(&self) -> KernelChoice {
        self.kernels
    }

    /// The runtime's thread pool (e.g. to pin its workers, [`ThreadPool::pin_workers`]).
    pub fn pool(&self) -> &ThreadPool {
        &self.pool
    }

    /// The model's config (from the weights).
    pub fn config(&self) -> &ModelConfig {
        &self.config
    }

    /// The most particles per state a step takes (set at construction).
    pub fn capacity(&self) -> usize {
        self.capacity
    }

    /// Threads of the runtime's pool, the calling thread included.
    pub fn threads(&self) -> usize {
        self.pool.threads()
    }

    /// Seconds per stage of the last step, in [`STAGES`] order.
    pub fn stage_seconds(&self) -> &[f64; 7] {
        &self.stage_seconds
    }

    /// The anchors of the last step.
    pub fn used_anchors(&self) -> UsedAnchors<'_> {
        UsedAnchors {
            prev: &self.anchors[0][..self.anchor_counts[0]],
            last: &self.anchors[1][..self.anchor_counts[1]],
            trunk: &self.anchors[2][..self.anchor_counts[2]],
        }
    }

    /// One dynamics step: predicts `(x_T, f_T)` into `x_next` (`[N]`) and `f_next`
    /// (`[N, F]`).
    pub fn step(
        &mut self,
        input: &StepInput<'_>,
        anchors: AnchorChoice<'_>,
        x_next: &mut [[f32; 3]],
        f_next: &mut [f32],
    ) -> Result<(), Error> {
        let _kernels = self.kernels.enter();
        let start = std::time::Instant::now();
        self.stage_seconds = [0.0; 7];
        let n = self.validate(input)?;
        check_len("x_next", x_next.len(), n)?;
        check_len("f_next", f_next.len(), n * self.config.feature_dim)?;
        self.choose_anchors(n, anchors)?;
        self.stage_seconds[0] = start.elapsed().as_secs_f64();
        let in_alt = self.forward(input, n)?;
        self.apply_head(n, in_alt, x_next, f_next);
        Ok(())
    }

    /// Rolls out `H = skeletons.len() − 2` steps from two states; step h predicts
    /// state h into `x_out[h·N..]`, `f_out[h·N·F..]`, using skeletons h, h+1, h+2.
    /// Anchors of step h are seeded from `(seed, h)`.
    #[allow(clippy::too_many_arguments)]
    pub fn rollout(
        &mut self,
        x_prev: &[[f32; 3]],
        f_prev: &[f32],
        x_last: &[[f32; 3]],
        f_last: &[f32],
        skeletons: &[Skeleton],
        seed: u64,
        x_out: &mut [[f32; 3]],
        f_out: &mut [f32],
    ) -> Result<(), Error> {
        let _kernels = self.kernels.enter();
        let n = x_last.len();
        let f = self.config.feature_dim;
        let horizon = skeletons.len().saturating_sub(2);
        if horizon == 0 {
            return Err(InputError::Other("rollout needs at least 3 skeletons".into()).into());
        }
        check_len("x_out", x_out.len(), horizon * n)?;
        check_len("f_out", f_out.len(), horizon * n * f)?;
        for h in 0..horizon {
            let (x_done, x_rest) = x_out.split_at_mut(h * n);
            let (f_done, f_rest) = f_out.split_at_mut(h * n * f);
            let state = |back: usize| -> (&[[f32; 3]], &[f32]) {
                // State at output index h − back (−1 = x_last, −2 = x_prev).
                match h as isize - back as isize {
                    -2 => (x_prev, f_prev),
                    -1 => (x_last, f_last),
                    i => {
                        let i = i as usize;
                        (
                            &x_done[i * n..(i + 1) * n],
                            &f_done[i * n * f..(i + 1) * n * f],
                        )
                    }
                }
            };
            let (xp, fp) = state(2);
            let (xl, fl) = state(1);
            let skel: &[Skeleton; 3] = skeletons[h..h + 3].try_into().expect("3 skeletons");
            let input = StepInput {
                x_prev: xp,
                f_prev: fp,
                x_last: xl,
                f_last: fl,
                skeletons: skel,
            };
            let step_seed = super::seeds::rollout_step_seed(seed, h);
            self.step(
                &input,
                AnchorChoice::Seeded(step_seed),
                &mut x_rest[..n],
                &mut f_rest[..n * f],
            )?;
        }
        Ok(())
    }

    fn validate(&self, input: &StepInput<'_>) -> Result<usize, InputError> {
        let n = input.x_last.len();
        let f = self.config.feature_dim;
        if n > self.capacity {
            return Err(InputError::OverCapacity {
                what: "particle state",
                count: n,
                capacity: self.capacity,
            });
        }
        let min = self.config.min_particles();
        if n < min {
            return Err(InputError::TooFew {
                what: "particle state",
                count: n,
                min,
            });
        }
        check_len("x_prev", input.x_prev.len(), n)?;
        check_len("f_prev", input.f_prev.len(), n * f)?;
        check_len("f_last", input.f_last.len(), n * f)?;
        check_positions("x_prev", input.x_prev)?;
        check_positions("x_last", input.x_last)?;
        check_features("f_prev", input.f_prev, f)?;
        check_features("f_last", input.f_last, f)?;
        for s in input.skeletons {
            check_positions("skeleton", s)?;
        }
        Ok(n)
    }

    fn choose_anchors(&mut self, n: usize, choice: AnchorChoice<'_>) -> Result<(), InputError> {
        let div = self.config.dynamics.anchor_divisor;
        let m = 2 * n + KINEMATIC_PARTICLES;
        let sizes = [n, n, m];
        let divisors = [div, div, trunk_divisor(&self.config)];
        for i in 0..3 {
            let r = anchor_count(sizes[i], divisors[i]);
            let out = &mut self.anchors[i][..r];
            match choice {
                AnchorChoice::Seeded(seed) => {
                    let s = super::seeds::anchor_seed(seed, super::seeds::AnchorSet::ALL[i]);
                    sample_without_replacement(s, sizes[i], &mut self.sample_scratch, out);
                }
                AnchorChoice::Given { prev, last, trunk } => {
                    let given = [prev, last, trunk][i];
                    check_len(super::seeds::AnchorSet::ALL[i].label(), given.len(), r)?;
                    // Distinctness via a marker pass over the sample scratch.
                    let mark = &mut self.sample_scratch[..sizes[i]];
                    mark.fill(0);
                    for (slot, &a) in out.iter_mut().zip(given) {
                        if a as usize >= sizes[i] {
                            return Err(InputError::IndexOutOfRange {
                                what: super::seeds::AnchorSet::ALL[i].label(),
                                index: a as usize,
                                count: sizes[i],
                            });
                        }
                        if mark[a as usize] != 0 {
                            return Err(InputError::DuplicateIndex {
                                what: super::seeds::AnchorSet::ALL[i].label(),
                                index: a as usize,
                            });
                        }
                        mark[a as usize] = 1;
                        *slot = a;
                    }
                }
            }
            out.sort_unstable();
            self.anchor_counts[i] = r;
        }
        Ok(())
    }

    /// Sorts both input sets by grid cell (counting sort of the NA grid), gathers
    /// their positions and features, maps the anchors and fills the trunk's
    /// positions and tie-break ids.
    fn sort_spatially(&mut self, input: &StepInput<'_>, n: usize) -> Result<(), InputError> {
        let f = self.config.feature_dim;
        let states = [(input.x_prev, input.f_prev), (input.x_last, input.f_last)];
        // One task per state (both grids at once): build its grid, re-index it for
        // the sorted points (it then serves as the step's Neighbor-Attender grid —
        // no second build), gather the state in cell order, map its anchors.
        {
            // Task t's own slot of every per-state buffer and its half of the joint ones.
            let [g0, g1] = &mut self.sort_grids;
            let [p0, p1] = &mut self.perm;
            let [sx0, sx1] = &mut self.sorted_x;
            let [sf0, sf1] = &mut self.sorted_f;
            let [i0, i1, _] = &mut self.internal_anchors;
            let (inv0, inv1) = self.inverse[..2 * n].split_at_mut(n);
            let (pos0, pos1) = self.positions[..2 * n].split_at_mut(n);
            let (ids0, ids1) = self.trunk_ids[..2 * n].split_at_mut(n);
            let items = [
                (g0, p0, sx0, sf0, i0, inv0, pos0, ids0),
                (g1, p1, sx1, sf1, i1, inv1, pos1, ids1),
            ];
            let (anchors, counts) = (&self.anchors, &self.anchor_counts);
            let results = run_each(&self.pool, items, &|t, item| {
                let (grid, perm, sx, sf, internal, inv, positions, ids) = item;
                let (x, feats) = states[t];
                grid.build(x)?;
                perm[..n].copy_from_slice(grid.cell_order());
                grid.renumber_in_cell_order();
                for (i, &o) in perm[..n].iter().enumerate() {
                    // A gather in the caller's order: ask for the rows ahead.
                    if let Some(&a) = perm[..n].get(i + 8) {
                        let a = a as usize;
                        crate::kernels::prefetch(&feats[a * f..(a + 1) * f]);
                        crate::kernels::prefetch(&x[a]);
                    }
                    let o = o as usize;
                    inv[o] = i as u32;
                    sx[i] = x[o];
                    // Not `copy_from_slice`: a memmove call per short row.
                    copy_row(&mut sf[i * f..(i + 1) * f], &feats[o * f..(o + 1) * f]);
                }
                // Internal anchor list t (slot 2, the kinematic one, is filled after).
                for (dst, &a) in internal.iter_mut().zip(&anchors[t][..counts[t]]) {
                    *dst = inv[a as usize];
                }
                // The trunk's half for this state: positions and tie-break ids.
                positions.copy_from_slice(&sx[..n]);
                for (dst, &o) in ids.iter_mut().zip(&perm[..n]) {
                    *dst = (t * n) as u32 + o;
                }
                Ok::<(), InputError>(())
            });
            for r in results {
                r?;
            }
        }
        let m = 2 * n + KINEMATIC_PARTICLES;
        for (dst, &a) in self.internal_anchors[2]
            .iter_mut()
            .zip(&self.anchors[2][..self.anchor_counts[2]])
        {
            let a = a as usize;
            *dst = if a < 2 * n {
                (a / n * n) as u32 + self.inverse[a]
            } else {
                a as u32
            };
        }
        for (i, id) in self.trunk_ids[2 * n..m].iter_mut().enumerate() {
            *id = (2 * n + i) as u32;
        }
        Ok(())
    }

    /// Runs the network up to the head; returns whether the final tokens are in
    /// `tokens_alt` (after the trunk NA's ping-pong) rather than `tokens`. The
    /// attention variants run their planned stages in order (`dynamics::stages`).
    fn forward(&mut self, input: &StepInput<'_>, n: usize) -> Result<bool, Error> {
        let (net, stages) = match (&self.network, self.stages) {
            (Network::Attention(net), Some(stages)) => (Arc::clone(net), stages),
            _ => {
                let start = std::time::Instant::now();
                self.sort_spatially(input, n)?;
                self.stage_seconds[0] += start.elapsed().as_secs_f64();
                return self.forward_gnn(input, n).map(|()| false);
            }
        };
        for &stage in stages.as_slice() {
            let start = std::time::Instant::now();
            match stage {
                Stage::Sort => self.sort_spatially(input, n)?,
                Stage::KinematicPositions => kinematic_particles(
                    input.skeletons,
                    &mut self.positions[2 * n..2 * n + KINEMATIC_PARTICLES],
                    &mut self.kin_in,
                ),
                Stage::StepEncoder { state, keys } => self.step_encoder(&net, n, state, keys)?,
                Stage::StepBlock {
                    state,
                    after_keys,
                    trunk_rows,
                    trunk_index,
                } => self.step_block(&net, n, state, after_keys, trunk_rows, trunk_index)?,
                Stage::Kinematic => self.kinematic(&net, n),
                Stage::TrunkNa { keys, rows_ahead } => self.trunk_na(&net, n, keys, rows_ahead)?,
                Stage::TrunkBlocks { after_keys, in_alt } => {
                    self.trunk_blocks(&net, n, after_keys, in_alt)
                }
            }
            self.stage_seconds[stage.timing_slot()] += start.elapsed().as_secs_f64();
        }
        Ok(stages.ends_in_alt())
    }

    /// [`Stage::StepEncoder`].
    fn step_encoder(
        &mut self,
        net: &AttentionNetwork,
        n: usize,
        t: usize,
        keys: bool,
    ) -> Result<(), Error> {
        let (f, d) = (self.config.feature_dim, self.config.dynamics.width);
        let tf = f + 3;
        fill_tokens(
            &self.pool,
            &self.sorted_x[t][..n],
            &self.sorted_f[t],
            f,
            &mut self.token_in[..n * tf],
        );
        let stage = &net.steps[t];
        let out = &mut self.tokens[t * n * d..(t + 1) * n * d];
        match &stage.encoder {
            StepEncoder::NeighborAttender(na) => {
                // The block's pass 1 (key sums) inside the NA's update pass.
                let pass = keys.then(|| KeysPass::new(&stage.block, &mut self.performer, n));
                let after = pass.as_ref().map(|k| {
                    move |tile: usize, rows: &[f32], s: &mut Scratch| k.tile(tile, rows, s)
                });
                let input = NaInput {
                    x: &self.sorted_x[t][..n],
                    ids: &self.perm[t][..n],
                    h: &self.token_in[..n * tf],
                    anchors: &self.internal_anchors[t][..self.anchor_counts[t]],
                    grid: Some(&self.sort_grids[t]),
                    kinematic: 0..0,
                };
                let fusion = NaFusion {
                    after_tile: after.as_ref().map(|f| f as &AfterTile<'_>),
                    ahead: None,
                };
                na.forward(&self.pool, input, out, &mut self.na, &self.scratch, fusion)?;
            }
            StepEncoder::Embed(lin) => {
                let tokens_in = &self.token_in[..n * tf];
                crate::parallel::for_each_chunk(&self.pool, out, TILE * d, &|c, o, _| {
                    let r0 = c * TILE;
                    let rows = o.len() / d;
                    lin.forward(&tokens_in[r0 * tf..(r0 + rows) * tf], o, Activation::None);
                });
            }
        }
        Ok(())
    }

    /// [`Stage::StepBlock`].
    fn step_block(
        &mut self,
        net: &AttentionNetwork,
        n: usize,
        t: usize,
        after_keys: bool,
        trunk_rows: bool,
        trunk_index: bool,
    ) -> Result<(), Error> {
        let d = self.config.dynamics.width;
        let m = 2 * n + KINEMATIC_PARTICLES;
        let block = std::slice::from_ref(&net.steps[t].block);
        let out = &mut self.tokens[t * n * d..(t + 1) * n * d];
        let (pool, bufs, scratch) = (&self.pool, &mut self.performer, &self.scratch);
        let trunk = net.trunk_na.as_ref().filter(|_| trunk_rows);
        let Some(trunk) = trunk else {
            if after_keys {
                performer_chain_after_keys(block, pool, out, 0..n, bufs, scratch, None);
            } else {
                performer_chain(block, pool, out, 0..n, bufs, scratch);
            }
            return Ok(());
        };
        debug_assert!(
            after_keys,
            "trunk rows ahead come from an NA step encoder's chain"
        );
        let hr = trunk.half_row();
        // This timestep's rows, in the chain's tiles (its update covers 0..n).
        let own = &mut self.trunk_rows[t * n * hr..(t + 1) * n * hr];
        let rows = DisjointChunks::new(own, TILE * hr, &mut self.trunk_claims);
        let positions = &self.positions[..m];
        let after_rows = |r0: usize, tokens: &[f32], s: &mut Scratch| {
            let (g0, k, lo) = (t * n + r0, tokens.len() / d, r0 % TILE);
            let out = &mut rows.claim(r0 / TILE)[lo * hr..(lo + k) * hr];
            trunk.edge_rows(&positions[g0..g0 + k], tokens, out, s);
        };
        // The side task's own: the NA index and its error (one lock, once).
        let side = std::sync::Mutex::new((&mut self.na.index, None::<InputError>));
        let (ids, anchors) = (
            &self.trunk_ids[..m],
            &self.internal_anchors[2][..self.anchor_counts[2]],
        );
        let index = |_: &mut Scratch| {
            let mut own = side.lock().unwrap_or_else(|e| e.into_inner());
            let (ix, failed) = &mut *own;
            if let Err(e) = ix.prepare(positions, ids, anchors, None) {
                *failed = Some(e);
            }
        };
        let last = LastPass {
            after_rows: &after_rows,
            side_task: trunk_index.then_some(&index as &(dyn Fn(&mut Scratch) + Sync)),
        };
        performer_chain_after_keys(block, pool, out, 0..n, bufs, scratch, Some(&last));
        let (_, failed) = side.into_inner().unwrap_or_else(|e| e.into_inner());
        match failed {
            Some(e) => Err(e.into()),
            None => Ok(()),
        }
    }

    /// [`Stage::Kinematic`]: kinematic inputs → embedding → softmax block.
    fn kinematic(&mut self, net: &AttentionNetwork, n: usize) {
        let d = self.config.dynamics.width;
        let m = 2 * n + KINEMATIC_PARTICLES;
        let kin = &mut self.tokens[2 * n * d..m * d];
        net.kinematic_embed
            .forward(&self.kin_in, kin, Activation::None);
        net.kinematic_block.softmax(kin, self.scratch.get_mut(0));
    }

    /// [`Stage::TrunkNa`]: the NA over the merged set, into `tokens_alt`.
    fn trunk_na(
        &mut self,
        net: &AttentionNetwork,
        n: usize,
        keys: bool,
        rows_ahead: bool,
    ) -> Result<(), Error> {
        let d = self.config.dynamics.width;
        let m = 2 * n + KINEMATIC_PARTICLES;
        let Some(na) = &net.trunk_na else {
            return Ok(());
        };
        // The first trunk block's pass 1 inside the NA's update pass.
        let pass = net
            .trunk
            .first()
            .filter(|_| keys)
            .map(|b| KeysPass::new(b, &mut self.performer, m));
        let after = pass
            .as_ref()
            .map(|k| move |tile: usize, rows: &[f32], s: &mut Scratch| k.tile(tile, rows, s));
        let input = NaInput {
            x: &self.positions[..m],
            ids: &self.trunk_ids[..m],
            h: &self.tokens[..m * d],
            anchors: &self.internal_anchors[2][..self.anchor_counts[2]],
            grid: None,
            // The 78 kinematic tokens follow the two states, unpermuted.
            kinematic: 2 * n..m,
        };
        let fusion = NaFusion {
            after_tile: after.as_ref().map(|f| f as &AfterTile<'_>),
            ahead: rows_ahead.then(|| Ahead {
                rows: &mut self.trunk_rows[..m * na.half_row()],
                done: 0..2 * n,
            }),
        };
        let out = &mut self.tokens_alt[..m * d];
        na.forward(&self.pool, input, out, &mut self.na, &self.scratch, fusion)?;
        Ok(())
    }

    /// [`Stage::TrunkBlocks`]: only the T−1 rows' outputs are needed (the head's).
    fn trunk_blocks(&mut self, net: &AttentionNetwork, n: usize, after_keys: bool, in_alt: bool) {
        let d = self.config.dynamics.width;
        let m = 2 * n + KINEMATIC_PARTICLES;
        let cur = if in_alt {
            &mut self.tokens_alt[..m * d]
        } else {
            &mut self.tokens[..m * d]
        };
        let (blocks, pool, bufs, scratch) =
            (&net.trunk, &self.pool, &mut self.performer, &self.scratch);
        if after_keys {
            performer_chain_after_keys(blocks, pool, cur, n..2 * n, bufs, scratch, None);
        } else {
            performer_chain(blocks, pool, cur, n..2 * n, bufs, scratch);
        }
    }

    /// The head on the T−1 tokens of the final token buffer, into caller order.
    fn apply_head(&mut self, n: usize, in_alt: bool, x_next: &mut [[f32; 3]], f_next: &mut [f32]) {
        let t = std::time::Instant::now();
        let (w, f) = (self.config.head_width(), self.config.feature_dim);
        let tokens = if in_alt {
            &self.tokens_alt
        } else {
            &self.tokens
        };
        // The spatial sort writes each index once; checked (O(n), no allocation)
        // because the head's parallel scatter relies on it.
        let perm = Permutation::check(&self.perm[1][..n], &mut self.perm_seen)
            .expect("the spatial sort's order is a permutation");
        let ctx = HeadContext {
            perm,
            x_last: &self.sorted_x[1][..n],
            f_last: &self.sorted_f[1][..n * f],
            head: &self.head,
            pool: &self.pool,
            scratch: &self.scratch,
            width: w,
            features: f,
        };
        ctx.apply(&tokens[n * w..2 * n * w], x_next, f_next);
        self.stage_seconds[6] = t.elapsed().as_secs_f64();
    }

    fn forward_gnn(&mut self, input: &StepInput<'_>, n: usize) -> Result<(), Error> {
        let f = self.config.feature_dim;
        let m = 2 * n + KINEMATIC_PARTICLES;
        let tf = f + 3;
        let t0 = std::time::Instant::now();
        for t in 0..2 {
            fill_tokens(
                &self.pool,
                &self.sorted_x[t][..n],
                &self.sorted_f[t],
                f,
                &mut self.token_in[..n * tf],
            );
            let Network::Gnn(net, _) = &self.network else {
                unreachable!()
            };
            let l = net.latent;
            let out = &mut self.tokens[t * n * l..(t + 1) * n * l];
            net.encode_step(&self.pool, t, &self.token_in[..n * tf], out, &self.scratch);
        }
        let Network::Gnn(net, bufs) = &mut self.network else {
            unreachable!()
        };
        let l = net.latent;
        kinematic_particles(
            input.skeletons,
            &mut self.positions[2 * n..m],
            &mut self.kin_in,
        );
        let s = self.scratch.get_mut(0);
        net.encode_kinematic(&self.kin_in, &mut self.tokens[2 * n * l..m * l], s);
        let t1 = std::time::Instant::now();
        self.stage_seconds[1] = (t1 - t0).as_secs_f64();
        net.forward(
            &self.pool,
            &self.positions[..m],
            &mut self.tokens[..m * l],
            &self.internal_anchors[2][..self.anchor_counts[2]],
            n..2 * n,
            bufs,
            &self.scratch,
        )?;
        self.stage_seconds[4] = t1.elapsed().as_secs_f64();
        Ok(())
    }
}

/// Scene tokens h⁰ = f ⊕ x of `n` particles into `out` `[n, F+3]`.
fn fill_tokens(pool: &ThreadPool, x: &[[f32; 3]], feats: &[f32], f: usize, out: &mut [f32]) {
    // In tiles on the pool (a serial pass here left the other thread idle), rows
    // copied inline instead of a `memcpy` call per 16-value row.
    crate::parallel::for_each_chunk(pool, out, TILE * (f + 3), &|c, o, _| {
        let r0 = c * TILE;
        for (i, row) in o.chunks_exact_mut(f + 3).enumerate() {
            let p = r0 + i;
            let (fr, xr) = row.split_at_mut(f);
            copy_row(fr, &feats[p * f..(p + 1) * f]);
            xr.iter_mut().zip(&x[p]).for_each(|(o, v)| *o = *v);
        }
    });
}

/// Anchor divisor of the trunk set: abstract nodes for `gnn`.
/// Upper-bound estimate (bytes, f64: no overflow) of what [`Dynamics::new`] allocates
/// for `capacity` particles and `threads` threads, checked against the memory limit
/// before anything is allocated. Paper preset, 131072 particles, 2 threads: 685 MB
/// (interlacer) / 1055 MB (gnn) estimated; `hdvpd bench` measured a peak RSS of
/// 350 / 390 MB, scene and process included.
pub fn runtime_bytes(c: &ModelConfig, capacity: usize, threads: usize) -> f64 {
    let d = c.dynamics.width as f64;
    let f = c.feature_dim as f64;
    let k = c.dynamics.key_dim as f64;
    let g = &c.dynamics.gnn;
    let gnn = match c.dynamics.variant {
        // Per point: latents and messages; per abstract node (1 in abstract_divisor):
        // its edges.
        Variant::Gnn => {
            g.latent as f64
                * (2.0 + (g.abstract_neighbors as f64 + 4.0) / g.abstract_divisor as f64)
        }
        _ => 0.0,
    };
    let m = 2.0 * capacity as f64 + KINEMATIC_PARTICLES as f64;
    // Per trunk point: tokens (2 buffers), NA point terms and fp16 rows, trunk rows,
    // Performer features, positions and indices; per particle: inputs, sorted copies.
    let per_point =
        4.0 * d.max(c.head_width() as f64) + 2.0 * (d + f + 64.0) + 2.0 * k + 16.0 + gnn;
    let per_particle = 4.0 * (f + 3.0) + 32.0;
    let scratch = threads.max(1) as f64 * (4u64 << 20) as f64;
    4.0 * (m * per_point + capacity as f64 * per_particle) + scratch
}

fn trunk_divisor(c: &ModelConfig) -> usize {
    match c.dynamics.variant {
        Variant::Gnn => c.dynamics.gnn.abstract_divisor,
        _ => c.dynamics.anchor_divisor,
    }
}

/// What the head needs, borrowed apart from the token buffers.
struct HeadContext<'a> {
    /// Internal → caller index of the T−1 particles, and their sorted inputs.
    perm: Permutation<'a>,
    x_last: &'a [[f32; 3]],
    f_last: &'a [f32],
    head: &'a Head,
    pool: &'a ThreadPool,
    scratch: &'a PerThread<Scratch>,
    width: usize,
    features: usize,
}

impl HeadContext<'_> {
    /// Head on the T−1 tokens: x_T = x_{T−1} + bound·tanh(y₀..₂), f_T = f_{T−1} + y₃...
    fn apply(&self, tokens: &[f32], x_next: &mut [[f32; 3]], f_next: &mut [f32]) {
        let (d, f) = (self.width, self.features);
        let head = self.head;
        for_each_scatter_tile2(
            self.pool,
            self.perm,
            TILE,
            (x_next, 1),
            (f_next, f),
            self.scratch,
            &|rows, out, s| {
                let (r0, r1) = (rows.start, rows.end);
                let n = r1 - r0;
                let u = &mut s.a[..n * d];
                head.ln.forward(&tokens[r0 * d..r1 * d], u);
                let y = &mut s.b[..n * (3 + f)];
                head.linear.forward(u, y, Activation::None);
                for i in rows {
                    // Rows are written in the caller's order (a scatter): ask for the
                    // lines a few rows ahead.
                    if let Some((xa, fa)) = out.row_addresses(i + 8) {
                        crate::kernels::prefetch_raw(fa, f);
                        crate::kernels::prefetch_raw(xa.cast(), 3);
                    }
                    let (xo, fo) = out.rows(i);
                    let yr = &y[(i - r0) * (3 + f)..(i - r0 + 1) * (3 + f)];
                    let xl = self.x_last[i];
                    for a in 0..3 {
                        xo[0][a] = xl[a] + head.max_displacement * fast_tanh(yr[a]);
                    }
                    let fl = &self.f_last[i * f..(i + 1) * f];
                    for c in 0..f {
                        fo[c] = fl[c] + yr[3 + c];
                    }
                }
            },
        );
    }
}

fn check_len(what: &'static str, found: usize, expected: usize) -> Result<(), InputError> {
    if found != expected {
        return Err(InputError::Length {
            what,
            expected,
            found,
        });
    }
    Ok(())
}
