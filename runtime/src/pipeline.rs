//! The whole world model behind one handle: camera frames → particles (encoder) →
//! predicted particles (dynamics) → images (renderer), sharing one thread pool and
//! one set of buffers sized once for a camera rig and a particle count.
//!
//! A control loop calls [`Pipeline::observe`] with each new set of frames and the
//! robot's measured skeleton, [`Pipeline::predict`] with the skeleton a plan puts the
//! robot in next (repeated calls roll the prediction out), and [`Pipeline::render`] to
//! look at the latest state. After the first call of each, none of them allocates
//! (`tests/pipeline.rs`).
//!
//! Threads: every call runs on the caller's thread plus the pool's `threads − 1`
//! parked workers, which only the pipeline's calls wake. Results are deterministic for
//! given inputs and seeds, for any thread count.

use crate::config::SKELETON_STEPS;
use crate::dynamics::{AnchorChoice, Skeleton, StepInput};
use crate::encode::{Camera, EncodeStats, Encoder, Observation};
use crate::error::{Error, InputError};
use crate::kernels::{KernelChoice, MatmulPrecision};
use crate::render::{RenderStats, Renderer, DEFAULT_GRID_CELLS};
use crate::weights::Weights;
use crate::Dynamics;

/// What a [`Pipeline`] is built for.
#[derive(Clone, Debug)]
pub struct PipelineOptions {
    /// Particles per state (the encoder draws exactly this many).
    pub particles: usize,
    /// Threads per call, the caller's included.
    pub threads: usize,
    /// Largest camera image the encoder takes (sides multiples of 8).
    pub max_height: usize,
    /// Largest camera image width the encoder takes, in pixels (a multiple of 8).
    pub max_width: usize,
    /// Cameras per observation, at most.
    pub max_cameras: usize,
    /// Matmul arithmetic of the encoder and the dynamics (f32 by default; bf16 needs AMX).
    pub precision: MatmulPrecision,
    /// The kernels of every stage (default: the fastest this CPU has). Per pipeline:
    /// other instances in the process keep their own.
    pub kernels: KernelChoice,
}

impl PipelineOptions {
    /// `particles` per state from up to `max_cameras` images of `max_height ×
    /// max_width`, 2 threads, f32.
    pub fn new(particles: usize, max_height: usize, max_width: usize, max_cameras: usize) -> Self {
        PipelineOptions {
            particles,
            threads: 2,
            max_height,
            max_width,
            max_cameras,
            precision: MatmulPrecision::F32,
            kernels: KernelChoice::DEFAULT,
        }
    }
}

/// One particle state: positions `[N]`, features `[N·F]` and the robot's skeleton.
#[derive(Default)]
struct State {
    x: Vec<[f32; 3]>,
    f: Vec<f32>,
    skeleton: Skeleton,
}

/// Slots: two observed states, two of a rollout and the one being written.
const SLOTS: usize = 5;

/// Encoder, dynamics and renderer over one pool, with the two latest observed states
/// and the rollout predicted from them.
///
/// - **Allocation**: every buffer (the stages' and the five state slots) is made by
///   [`Pipeline::new`], sized by [`PipelineOptions`]; [`observe`](Pipeline::observe),
///   [`predict`](Pipeline::predict) and [`render`](Pipeline::render) make no heap
///   allocation after the first call of each (`runtime/tests/pipeline.rs` counts them
///   over three control periods).
/// - **Threading**: one pool of `threads − 1` parked workers, shared by the three
///   stages; a call runs on the calling thread plus those workers and returns when all
///   its work is done. Methods take `&mut self`: one control loop drives a pipeline;
///   several pipelines in one process share neither threads nor kernel choices.
/// - **Errors**: bad sizes, non-finite inputs and poses come back as typed
///   [`Error`]s; nothing panics on input.
pub struct Pipeline {
    encoder: Encoder,
    dynamics: Dynamics,
    renderer: Renderer,
    states: [State; SLOTS],
    /// Slots of the observed T−2 and T−1 states.
    observed: [usize; 2],
    /// Observed states held so far (0, 1 or 2): a prediction needs two.
    held: usize,
    /// Slots of the rollout's two latest states, once `predict` ran.
    rollout: Option<[usize; 2]>,
}

impl Pipeline {
    /// Builds every buffer; sizes are checked against the documented limits and the
    /// memory limit first (typed errors).
    pub fn new(weights: &Weights, options: &PipelineOptions) -> Result<Self, Error> {
        let PipelineOptions {
            particles: n,
            threads,
            max_height,
            max_width,
            max_cameras,
            precision,
            kernels,
        } = *options;
        // The stages keep the choice active at their construction.
        let _kernels = kernels.enter();
        let mut dynamics = Dynamics::new(weights, n, threads)?;
        dynamics.set_matmul_precision(precision)?;
        let threads = dynamics.pool().threads();
        let mut encoder =
            Encoder::try_new(weights, max_height, max_width, max_cameras, n, threads)?;
        encoder.set_matmul_precision(precision)?;
        let renderer = Renderer::try_new(weights, n, threads, DEFAULT_GRID_CELLS)?;
        let f = weights.config().feature_dim;
        let state = || State {
            x: vec![[0.0; 3]; n],
            f: vec![0.0; n * f],
            skeleton: Skeleton::default(),
        };
        Ok(Pipeline {
            encoder,
            dynamics,
            renderer,
            states: std::array::from_fn(|_| state()),
            observed: [0, 1],
            held: 0,
            rollout: None,
        })
    }

    /// The first slot not in `busy`.
    fn unused(busy: &[usize]) -> usize {
        (0..SLOTS).find(|i| !busy.contains(i)).unwrap_or(SLOTS - 1)
    }

    /// Encodes one timestep's frames (all cameras, taken with the robot at `skeleton`)
    /// as the latest observed state; the latest so far becomes the previous one, and a
    /// rollout predicted before is dropped.
    pub fn observe(
        &mut self,
        frames: &[Observation<'_>],
        skeleton: &Skeleton,
        seed: u64,
    ) -> Result<EncodeStats, Error> {
        crate::limits::check_positions("pipeline skeleton", skeleton)?;
        let slot = Self::unused(&self.observed);
        let s = &mut self.states[slot];
        let stats = self
            .encoder
            .encode(self.dynamics.pool(), frames, seed, &mut s.x, &mut s.f)?;
        s.skeleton = *skeleton;
        self.observed = [self.observed[1], slot];
        self.held = (self.held + 1).min(2);
        self.rollout = None;
        Ok(stats)
    }

    /// Predicts the state after the robot moves to `skeleton` and makes it the latest:
    /// the first call after [`Pipeline::observe`] starts from the two observed
    /// states, each further call continues the rollout (a plan, one step per call).
    pub fn predict(&mut self, skeleton: &Skeleton, seed: u64) -> Result<(), Error> {
        if self.held < 2 {
            return Err(InputError::Other(format!(
                "pipeline: a prediction needs two observed states, {} held",
                self.held
            ))
            .into());
        }
        let [p, l] = self.rollout.unwrap_or(self.observed);
        let slot = Self::unused(&[self.observed[0], self.observed[1], p, l]);
        // Moved out and back (no allocation): the step reads two slots, writes a third.
        let mut next = std::mem::take(&mut self.states[slot]);
        let (prev, last) = (&self.states[p], &self.states[l]);
        let skeletons: [Skeleton; SKELETON_STEPS] = [prev.skeleton, last.skeleton, *skeleton];
        let input = StepInput {
            x_prev: &prev.x,
            f_prev: &prev.f,
            x_last: &last.x,
            f_last: &last.f,
            skeletons: &skeletons,
        };
        let stepped =
            self.dynamics
                .step(&input, AnchorChoice::Seeded(seed), &mut next.x, &mut next.f);
        next.skeleton = *skeleton;
        self.states[slot] = next;
        stepped?;
        self.rollout = Some([l, slot]);
        Ok(())
    }

    /// Drops the rollout: the latest state is the latest observed one again (e.g. to
    /// evaluate another plan from the same observations).
    pub fn clear_prediction(&mut self) {
        self.rollout = None;
    }

    fn latest_slot(&self) -> usize {
        self.rollout.map_or(self.observed[1], |r| r[1])
    }

    /// Renders the latest state (predicted, else observed) as `camera` sees it: `rgb`
    /// (`H·W·3`, in [0, 1]) and `depth` (`H·W`, metres, 0 = nothing hit).
    pub fn render(
        &mut self,
        camera: &Camera,
        rgb: &mut [f32],
        depth: &mut [f32],
    ) -> Result<RenderStats, Error> {
        if self.held == 0 {
            return Err(InputError::Other("pipeline: nothing observed yet".into()).into());
        }
        let s = &self.states[self.latest_slot()];
        Ok(self
            .renderer
            .render(self.dynamics.pool(), camera, &s.x, &s.f, rgb, depth)?)
    }

    /// The latest state (predicted, else observed): positions `[N]`, features `[N·F]`.
    pub fn latest(&self) -> (&[[f32; 3]], &[f32]) {
        let s = &self.states[self.latest_slot()];
        (&s.x, &s.f)
    }

    /// The latest observed state (`None` before the first observation).
    pub fn observed(&self) -> Option<(&[[f32; 3]], &[f32])> {
        (self.held > 0).then(|| {
            let s = &self.states[self.observed[1]];
            (&s.x[..], &s.f[..])
        })
    }

    /// Forgets every state (e.g. after the robot was moved by hand).
    pub fn reset(&mut self) {
        self.held = 0;
        self.rollout = None;
    }

    /// Particles per state.
    pub fn particles(&self) -> usize {
        self.states[0].x.len()
    }

    /// The dynamics stage, for what the pipeline does not wrap (rollouts of many
    /// steps at once, plan evaluation, statistics, pinning the pool's workers).
    pub fn dynamics(&mut self) -> &mut Dynamics {
        &mut self.dynamics
    }

    /// The renderer, e.g. to set its transmittance cutoff.
    pub fn renderer(&mut self) -> &mut Renderer {
        &mut self.renderer
    }
}
