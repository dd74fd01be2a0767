//! Plan evaluation (the paper's "Downstream robotic applications") and scene
//! editing ([`apply_edit`]). The planner encodes the scene
//! once, roll every candidate plan out from the shared state, score each with a
//! pluggable [`Cost`], rank them.
//!
//! ```no_run
//! # use hdvpd_runtime::plan::{Planner, Plans, PushCost, Region};
//! # fn demo(w: &hdvpd_runtime::Weights, x0: &[[f32; 3]], f0: &[f32], x1: &[[f32; 3]],
//! #         f1: &[f32], skel: [[[f32; 3]; 26]; 2], plans: &[[[f32; 3]; 26]])
//! #         -> Result<(), hdvpd_runtime::Error> {
//! // Buffers for 16384 particles and up to 64 candidates, 2 threads.
//! let mut planner = Planner::new(w, 16384, 64, 2)?;
//! planner.set_state(x0, f0, x1, f1, skel)?;                // an encoded pair
//! let box_particles = Region::Box { min: [0.2, 0.3, 0.0], max: [0.3, 0.4, 0.1] }
//!     .select(planner.initial_x())?;
//! let mut cost = PushCost::new(box_particles, [0.0, 1.0, 0.0], 0.05)?;
//! let deadline = std::time::Instant::now() + std::time::Duration::from_millis(500);
//! let plans = Plans::new(plans, 9)?;                      // M candidates × 9 steps
//! let ev = planner.evaluate(&plans, &mut cost, Some(deadline))?;
//! println!("best {:?} of {} evaluated", ev.best(), ev.evaluated);
//! # Ok(()) }
//! ```
//!
//! A plan is the robot's skeleton at each of the H future steps; the input pair
//! carries its own two skeletons, so step h of a candidate uses the skeletons
//! `(h−2, h−1, h)` with −2 and −1 the inputs' (docs/model.md §3).
//!
//! Every candidate runs with the **same anchor seeds** per step (common random
//! numbers): differences in cost come from the plans, not from the anchor draw, and
//! [`Planner::rollout_candidate`] reproduces exactly the state a cost saw.
//!
//! Memory: three working states and the input pair, sized at construction; the
//! evaluation makes no heap allocation per candidate (tested in
//! `runtime/tests/plan_alloc.rs`; a [`Cost`] must keep its scratch in itself).

internal_mod!(cost);
internal_mod!(edit);
internal_mod!(select);

use std::time::Instant;

use crate::config::SKELETON_STEPS;
use crate::dynamics::{AnchorChoice, Dynamics, Skeleton, StepInput};
use crate::encode::{Encoder, Observation};
use crate::error::{Error, InputError};
use crate::kernels::MatmulPrecision;
use crate::limits::check_max;
use crate::parallel::ThreadPool;
use crate::weights::Weights;

pub use cost::{Cost, GraspCost, PushCost, Rolled};
internal_use!(cost::median_in_place);
pub use edit::{apply_edit, Edit};
pub use select::{centroid, select_by_object_id, IdView, Region};

/// Most candidates one planner holds (costs and ranking are sized by it).
pub const MAX_CANDIDATES: usize = 1 << 20;

/// M candidate plans of H steps each, candidate-major: candidate k's skeleton at
/// future step h is `skeletons[k·H + h]`.
#[derive(Clone, Copy)]
pub struct Plans<'a> {
    skeletons: &'a [Skeleton],
    horizon: usize,
}

impl<'a> Plans<'a> {
    /// An error unless `horizon ≥ 1` and the skeletons are a whole number (≥ 1) of
    /// plans.
    pub fn new(skeletons: &'a [Skeleton], horizon: usize) -> Result<Self, InputError> {
        if horizon == 0 {
            return Err(InputError::Other("plans: horizon must be ≥ 1 step".into()));
        }
        if skeletons.is_empty() || !skeletons.len().is_multiple_of(horizon) {
            return Err(InputError::Other(format!(
                "plans: {} skeletons are not a whole number of {horizon}-step plans",
                skeletons.len()
            )));
        }
        Ok(Plans { skeletons, horizon })
    }

    /// H, the steps of each plan.
    pub fn horizon(&self) -> usize {
        self.horizon
    }

    /// M, the number of candidate plans.
    pub fn len(&self) -> usize {
        self.skeletons.len() / self.horizon
    }

    /// Whether there is no candidate (never, for plans made by [`Plans::new`]).
    pub fn is_empty(&self) -> bool {
        self.skeletons.is_empty()
    }

    /// Candidate k's H skeletons.
    pub fn candidate(&self, k: usize) -> &'a [Skeleton] {
        &self.skeletons[k * self.horizon..(k + 1) * self.horizon]
    }
}

#[derive(Default)]
struct StateBuf {
    x: Vec<[f32; 3]>,
    f: Vec<f32>,
}

impl StateBuf {
    fn zeros(n: usize, f: usize) -> Self {
        StateBuf {
            x: vec![[0.0; 3]; n],
            f: vec![0.0; n * f],
        }
    }
}

/// What [`Planner::evaluate`] found.
#[derive(Debug)]
pub struct Evaluation<'a> {
    /// Cost of each evaluated candidate, in candidate order (`costs[k]` for
    /// `k < evaluated`).
    pub costs: &'a [f32],
    /// The evaluated candidates from best (lowest cost) to worst; ties by index,
    /// non-finite costs last.
    pub ranking: &'a [u32],
    /// Wall seconds of each evaluated candidate's rollout + cost.
    pub candidate_seconds: &'a [f64],
    /// Candidates evaluated: all of them unless the deadline stopped the loop.
    pub evaluated: usize,
    /// Candidates given.
    pub candidates: usize,
    /// True when the deadline stopped the loop before every candidate was evaluated.
    pub deadline_hit: bool,
}

impl Evaluation<'_> {
    /// The best candidate evaluated (None when the deadline left time for none).
    pub fn best(&self) -> Option<usize> {
        self.ranking.first().map(|&k| k as usize)
    }

    /// Rank (0 = best) of each evaluated candidate, in candidate order.
    pub fn rank_of(&self, k: usize) -> Option<usize> {
        self.ranking.iter().position(|&r| r as usize == k)
    }
}

/// Rolls candidate plans from one shared encoded state; see the module docs.
pub struct Planner {
    rt: Dynamics,
    feature_dim: usize,
    capacity: usize,
    max_candidates: usize,
    /// Particles of the current input pair (0 before `set_state` / `encode_inputs`).
    n: usize,
    inputs: [StateBuf; 2],
    input_skeletons: [Skeleton; 2],
    work: [StateBuf; 3],
    /// Which `work` slot holds the final state of the last rollout.
    final_slot: usize,
    costs: Vec<f32>,
    ranking: Vec<u32>,
    seconds: Vec<f64>,
    seed: u64,
}

impl Planner {
    /// A planner for states of up to `capacity` particles and up to
    /// `max_candidates` candidates per evaluation, with `threads` threads.
    pub fn new(
        weights: &Weights,
        capacity: usize,
        max_candidates: usize,
        threads: usize,
    ) -> Result<Self, Error> {
        check_max("planner candidates", max_candidates, MAX_CANDIDATES)?;
        if max_candidates == 0 {
            return Err(InputError::Other("planner: need room for ≥ 1 candidate".into()).into());
        }
        let rt = Dynamics::new(weights, capacity, threads)?;
        let f = rt.config().feature_dim;
        Ok(Planner {
            rt,
            feature_dim: f,
            capacity,
            max_candidates,
            n: 0,
            inputs: [StateBuf::zeros(capacity, f), StateBuf::zeros(capacity, f)],
            input_skeletons: [[[0.0; 3]; 26]; 2],
            work: std::array::from_fn(|_| StateBuf::zeros(capacity, f)),
            final_slot: 0,
            costs: vec![0.0; max_candidates],
            ranking: vec![0; max_candidates],
            seconds: vec![0.0; max_candidates],
            seed: 0,
        })
    }

    /// Matmul arithmetic of the dynamics (see [`Dynamics::set_matmul_precision`]).
    pub fn set_matmul_precision(&mut self, p: MatmulPrecision) -> Result<(), Error> {
        self.rt.set_matmul_precision(p)
    }

    /// Seed of the anchor draws (the same for every candidate; default 0).
    pub fn set_seed(&mut self, seed: u64) {
        self.seed = seed;
    }

    /// The most particles an input state may have (set at construction).
    pub fn capacity(&self) -> usize {
        self.capacity
    }

    /// The most candidates one evaluation takes (set at construction).
    pub fn max_candidates(&self) -> usize {
        self.max_candidates
    }

    /// Features per particle, F (from the config).
    pub fn feature_dim(&self) -> usize {
        self.feature_dim
    }

    /// The dynamics runtime (config, per-stage timings of the last step).
    pub fn runtime(&self) -> &Dynamics {
        &self.rt
    }

    /// Copies an encoded input pair (states T−2 and T−1, the same particle count, at
    /// most the capacity) and their skeletons. Values are checked by the first step.
    pub fn set_state(
        &mut self,
        x_prev: &[[f32; 3]],
        f_prev: &[f32],
        x_last: &[[f32; 3]],
        f_last: &[f32],
        skeletons: [Skeleton; 2],
    ) -> Result<(), InputError> {
        let n = x_last.len();
        let f = self.feature_dim;
        if n > self.capacity {
            return Err(InputError::OverCapacity {
                what: "planner state",
                count: n,
                capacity: self.capacity,
            });
        }
        for (what, found, expected) in [
            ("planner x_prev", x_prev.len(), n),
            ("planner f_prev", f_prev.len(), n * f),
            ("planner f_last", f_last.len(), n * f),
        ] {
            if found != expected {
                return Err(InputError::Length {
                    what,
                    expected,
                    found,
                });
            }
        }
        self.inputs[0].x[..n].copy_from_slice(x_prev);
        self.inputs[0].f[..n * f].copy_from_slice(f_prev);
        self.inputs[1].x[..n].copy_from_slice(x_last);
        self.inputs[1].f[..n * f].copy_from_slice(f_last);
        self.input_skeletons = skeletons;
        self.n = n;
        Ok(())
    }

    /// Encodes the two input observations straight into the input pair (the
    /// encoder's particle count must be the capacity; seeds `seed` and `seed + 1`).
    #[allow(clippy::too_many_arguments)]
    pub fn encode_inputs(
        &mut self,
        encoder: &mut Encoder,
        pool: &ThreadPool,
        prev: &[Observation<'_>],
        last: &[Observation<'_>],
        seed: u64,
        skeletons: [Skeleton; 2],
    ) -> Result<(), Error> {
        self.n = 0;
        for (i, obs) in [prev, last].into_iter().enumerate() {
            let s = &mut self.inputs[i];
            encoder.encode(pool, obs, seed.wrapping_add(i as u64), &mut s.x, &mut s.f)?;
        }
        self.input_skeletons = skeletons;
        self.n = self.capacity;
        Ok(())
    }

    /// Rolls one step of a synthetic table scene of `capacity` particles (where the
    /// capacity holds at least the model's minimum) on the calling thread and the
    /// pool, so that what the first step makes lazily (the matmul library's
    /// per-thread packing buffers, first touches of the working states) is made now,
    /// not in the first evaluation. Leaves no input state. For callers that promise
    /// no allocation after construction (the C ABI's planner); per thread: another
    /// calling thread makes its own buffers on its first step.
    pub fn warm_up(&mut self) -> Result<(), Error> {
        let n = self.capacity;
        if n < self.rt.config().min_particles() {
            return Ok(());
        }
        let s = crate::synthetic::table_scene(n, self.feature_dim, 0);
        self.set_state(
            &s.x_prev,
            &s.f_prev,
            &s.x_last,
            &s.f_last,
            [s.skeletons[0], s.skeletons[1]],
        )?;
        let r = self.roll(&s.skeletons[2..], None);
        self.n = 0;
        r.map(|_| ())
    }

    /// Particles of the current input pair.
    pub fn particles(&self) -> usize {
        self.n
    }

    /// The last input state's positions (where object selections are made).
    pub fn initial_x(&self) -> &[[f32; 3]] {
        &self.inputs[1].x[..self.n]
    }

    /// The last input state's features, row-major `[N, F]`.
    pub fn initial_f(&self) -> &[f32] {
        &self.inputs[1].f[..self.n * self.feature_dim]
    }

    /// The final state of the last rollout (evaluated or [`Self::rollout_candidate`]).
    pub fn final_state(&self) -> (&[[f32; 3]], &[f32]) {
        let s = &self.work[self.final_slot];
        (&s.x[..self.n], &s.f[..self.n * self.feature_dim])
    }

    fn require_state(&self) -> Result<(), InputError> {
        if self.n == 0 {
            return Err(InputError::Other(
                "planner: no input state (call set_state or encode_inputs first)".into(),
            ));
        }
        Ok(())
    }

    /// Anchor seed of step h: the same for every candidate.
    fn step_seed(&self, h: usize) -> u64 {
        crate::dynamics::seeds::plan_step_seed(self.seed, h)
    }

    /// Rolls one plan (H skeletons) from the input pair; the final state is then
    /// [`Self::final_state`]. Returns false when `deadline` passed between steps (the
    /// rollout is abandoned; the final state is not valid).
    fn roll(&mut self, plan: &[Skeleton], deadline: Option<Instant>) -> Result<bool, Error> {
        let (n, f) = (self.n, self.feature_dim);
        let inputs = self.input_skeletons;
        let skel = |h: isize| -> Skeleton {
            match h {
                -2 => inputs[0],
                -1 => inputs[1],
                h => plan[h as usize],
            }
        };
        for h in 0..plan.len() {
            if h > 0 && deadline.is_some_and(|d| Instant::now() >= d) {
                return Ok(false);
            }
            let hi = h as isize;
            let skeletons: [Skeleton; SKELETON_STEPS] = [skel(hi - 2), skel(hi - 1), skel(hi)];
            let slot = h % 3;
            let seed = self.step_seed(h);
            // The target slot is taken out so that the two source states can be
            // borrowed beside it (moving a Vec does not allocate).
            let mut out = std::mem::take(&mut self.work[slot]);
            let state = |back: usize| -> (&[[f32; 3]], &[f32]) {
                let s = match h as isize - back as isize {
                    -2 => &self.inputs[0],
                    -1 => &self.inputs[1],
                    i => &self.work[i as usize % 3],
                };
                (&s.x[..n], &s.f[..n * f])
            };
            let (x_prev, f_prev) = state(2);
            let (x_last, f_last) = state(1);
            let input = StepInput {
                x_prev,
                f_prev,
                x_last,
                f_last,
                skeletons: &skeletons,
            };
            let r = self.rt.step(
                &input,
                AnchorChoice::Seeded(seed),
                &mut out.x[..n],
                &mut out.f[..n * f],
            );
            self.work[slot] = out;
            r?;
            self.final_slot = slot;
        }
        Ok(true)
    }

    /// Rolls candidate plan `plan` (H skeletons) exactly as [`Self::evaluate`] does and
    /// returns its final state (e.g. to render the chosen plan's outcome).
    pub fn rollout_candidate(&mut self, plan: &[Skeleton]) -> Result<(&[[f32; 3]], &[f32]), Error> {
        self.require_state()?;
        if plan.is_empty() {
            return Err(InputError::Other("planner: a plan needs ≥ 1 step".into()).into());
        }
        self.roll(plan, None)?;
        Ok(self.final_state())
    }

    /// Rolls every candidate from the input pair and scores it with `cost`.
    ///
    /// With a `deadline`, candidate k starts only if the deadline is at least the
    /// mean duration of the candidates so far away (so the call returns close to the
    /// deadline, not one whole candidate after it); a rollout in progress is
    /// abandoned at a step boundary past the deadline. The result then covers the
    /// candidates evaluated so far (`evaluated`, `deadline_hit`); with a deadline
    /// already past, none.
    pub fn evaluate(
        &mut self,
        plans: &Plans<'_>,
        cost: &mut dyn Cost,
        deadline: Option<Instant>,
    ) -> Result<Evaluation<'_>, Error> {
        self.require_state()?;
        let m = plans.len();
        if m > self.max_candidates {
            return Err(InputError::Other(format!(
                "planner: {m} candidates exceed the {} set at construction",
                self.max_candidates
            ))
            .into());
        }
        cost.check(self.n)?;
        let mut evaluated = 0;
        let mut spent = 0f64;
        for k in 0..m {
            let start = Instant::now();
            if let Some(d) = deadline {
                let mean = if k == 0 { 0.0 } else { spent / k as f64 };
                let left = d.saturating_duration_since(start).as_secs_f64();
                if left <= 0.0 || left < mean {
                    break;
                }
            }
            if !self.roll(plans.candidate(k), deadline)? {
                break;
            }
            let (n, f) = (self.n, self.feature_dim);
            let fin = &self.work[self.final_slot];
            let c = cost.cost(&Rolled {
                candidate: k,
                initial_x: &self.inputs[1].x[..n],
                final_x: &fin.x[..n],
                final_f: &fin.f[..n * f],
            });
            self.costs[k] = c;
            let s = start.elapsed().as_secs_f64();
            self.seconds[k] = s;
            spent += s;
            evaluated = k + 1;
        }
        let costs = &self.costs[..evaluated];
        let ranking = &mut self.ranking[..evaluated];
        for (i, r) in ranking.iter_mut().enumerate() {
            *r = i as u32;
        }
        // Non-finite costs rank last; sort_unstable does not allocate and the index
        // tie-break makes it deterministic.
        let key = |k: u32| {
            let c = costs[k as usize];
            (if c.is_finite() { c } else { f32::INFINITY }, k)
        };
        ranking.sort_unstable_by(|&a, &b| {
            let (ca, ia) = key(a);
            let (cb, ib) = key(b);
            ca.total_cmp(&cb).then(ia.cmp(&ib))
        });
        Ok(Evaluation {
            costs,
            ranking: &self.ranking[..evaluated],
            candidate_seconds: &self.seconds[..evaluated],
            evaluated,
            candidates: m,
            deadline_hit: evaluated < m,
        })
    }
}
