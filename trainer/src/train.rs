//! A training run = a TOML run config + `hdvpd-train train --config FILE`.
//! Every random choice of step s derives from (seed, s), so a resumed run draws the
//! same snippets, rays and jitter as an uninterrupted one.

use std::collections::HashMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use candle_core::{DType, Tensor};
use hdvpd_runtime::rng::SplitMix64;
use hdvpd_runtime::{ModelConfig, Preset, Variant};
use serde::{Deserialize, Serialize};

use crate::checkpoint::{self, Checkpoint};
use crate::data::{synthetic_snippet, Snippet, SnippetSource};
use crate::episodes::EpisodeSource;
use crate::error::{Result, TrainError};
use crate::model::{
    encode_plan, snippet_loss_from_states, snippet_loss_planned, ObjectMotion, Plans,
};
use crate::native::NativeEncoder;
use crate::optim::{clip_global_norm, AdamW, Schedule};
use crate::params::Params;
use hdvpd_runtime::limits::{
    check_image_size, read_text, MAX_BATCH, MAX_PARTICLES, MAX_PREDICTED, MAX_RAYS,
    MAX_RENDER_SAMPLES, MAX_TEXT_FILE_BYTES,
};
use hdvpd_runtime::parallel::MAX_THREADS;

/// Which model to train.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelChoice {
    /// `small` or `paper`.
    pub preset: String,
    pub variant: String,
    /// Overrides of the preset (all optional).
    pub particles: Option<usize>,
    pub feature_dim: Option<usize>,
    pub max_samples: Option<usize>,
    /// The encoder's workspace box, world frame, metres (docs/model.md "What the
    /// model covers"); the preset's [−0.1, −0.1, −0.05] … [1.1, 1.1, 0.6] otherwise.
    pub workspace_min: Option<[f32; 3]>,
    pub workspace_max: Option<[f32; 3]>,
    /// The trunk NA's kinematic neighbours (docs/model.md §4.3; the preset's 0, the
    /// paper's graph, otherwise).
    pub kinematic_neighbors: Option<usize>,
    /// The renderer's annular kernels `[radius, bandwidth]` in metres (docs/model.md
    /// §5.3; the preset's four, the paper's, otherwise).
    pub render_kernels: Option<Vec<[f32; 2]>>,
    /// The U-Net's channels (docs/model.md §2.3; the preset's otherwise).
    pub encoder_channels: Option<[usize; 8]>,
    /// The NeRF MLP's width W (docs/model.md §5.4; the preset's otherwise).
    ///
    /// A run may resume a checkpoint of a narrower U-Net or NeRF MLP, or with fewer
    /// kernels (a prefix of these): the model grows with the same function at the
    /// resume ([`crate::checkpoint::Checkpoint::grown`]).
    pub mlp_width: Option<usize>,
    /// A full config JSON file instead of preset + overrides.
    pub config_json: Option<PathBuf>,
}

impl ModelChoice {
    pub fn resolve(&self) -> Result<ModelConfig> {
        if let Some(path) = &self.config_json {
            let s = read_text(path, MAX_TEXT_FILE_BYTES).map_err(|e| TrainError::File {
                path: path.display().to_string(),
                reason: e.to_string(),
            })?;
            return ModelConfig::from_json(&s).map_err(|e| TrainError::File {
                path: path.display().to_string(),
                reason: e.to_string(),
            });
        }
        let preset: Preset = self.preset.parse()?;
        let variant: Variant = self.variant.parse()?;
        let mut c = ModelConfig::preset(preset, variant);
        if let Some(n) = self.particles {
            c.particles = n;
        }
        if let Some(f) = self.feature_dim {
            c.feature_dim = f;
        }
        if let Some(s) = self.max_samples {
            c.renderer.max_samples = s;
        }
        if let Some(lo) = self.workspace_min {
            c.encoder.workspace_min = lo;
        }
        if let Some(hi) = self.workspace_max {
            c.encoder.workspace_max = hi;
        }
        if let Some(k) = self.kinematic_neighbors {
            c.dynamics.kinematic_neighbors = k;
        }
        if let Some(k) = &self.render_kernels {
            c.renderer.kernels = k.clone();
        }
        if let Some(ch) = self.encoder_channels {
            c.encoder.channels = ch;
        }
        if let Some(w) = self.mlp_width {
            c.renderer.mlp_width = w;
        }
        let (lo, hi) = (c.encoder.workspace_min, c.encoder.workspace_max);
        if (0..3).any(|a| !(lo[a].is_finite() && hi[a].is_finite() && lo[a] < hi[a])) {
            return Err(TrainError::RunConfig(format!(
                "model.workspace_min {lo:?} must be below model.workspace_max {hi:?} on every axis"
            )));
        }
        c.validate()?;
        Ok(c)
    }
}

/// Where snippets come from.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "kebab-case", deny_unknown_fields)]
pub enum DataChoice {
    /// Analytic push scenes (tests, smoke runs): `count` snippets.
    Synthetic {
        count: usize,
        width: usize,
        height: usize,
        push: f32,
    },
    /// Windows of 2 + K steps from a dataset folder (docs/data.md).
    Episodes {
        dir: PathBuf,
        #[serde(default = "default_split")]
        split: String,
        #[serde(default = "default_stride")]
        stride: usize,
    },
}

fn default_split() -> String {
    "train".into()
}
fn default_stride() -> usize {
    1
}

/// Analytic snippets, generated on demand.
pub struct SyntheticSource {
    pub count: usize,
    pub steps: usize,
    pub width: usize,
    pub height: usize,
    pub push: f32,
}

impl SnippetSource for SyntheticSource {
    fn len(&self) -> usize {
        self.count
    }
    fn get(&self, index: usize) -> Result<Snippet> {
        Ok(synthetic_snippet(
            self.steps,
            self.width,
            self.height,
            self.push,
            index as u64,
        ))
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunConfig {
    pub name: String,
    /// Checkpoints and the JSONL log go here.
    pub out_dir: PathBuf,
    pub seed: u64,
    pub steps: u64,
    #[serde(default = "default_batch")]
    pub batch: usize,
    /// Predicted steps K (paper 6).
    #[serde(default = "default_predicted")]
    pub predicted: usize,
    /// Rays per timestep (paper 128).
    #[serde(default = "default_rays")]
    pub rays: usize,
    /// Fraction of every predicted timestep's rays drawn from its moving pixels (static
    /// cameras' pixels whose colour changed since the last input) instead of from all
    /// pixels: weights the loss towards what moves (docs/model.md §7, "motion rays").
    /// 0 (the default) = all uniform, the paper's rule.
    #[serde(default)]
    pub motion_rays: f64,
    /// Draw the uniform rays from the workspace pixels only (valid depth inside the
    /// workspace box, the pixels the headline metrics score) instead of every pixel.
    /// false (the default) = every pixel, the paper's rule.
    #[serde(default)]
    pub workspace_rays: bool,
    /// With motion rays: draw them only from the moving pixels farther than this many
    /// metres from the robot's skeleton chain at the last input and at the predicted
    /// step (docs/model.md §7, "motion rays"): the objects the robot moves rather than
    /// the robot's own body, which dominates the moving pixels. 0 (the default) = every
    /// moving pixel.
    #[serde(default)]
    pub motion_clearance: f64,
    /// Weight λ of a penalty on the dynamics' feature change: the loss adds λ · mean
    /// over the predicted steps of mean(Δf²) (docs/model.md §7, "Feature-change
    /// penalty"), so that appearance change is explained by moving particles rather
    /// than recolouring them in place. 0 (the default) = the paper's pixel loss.
    #[serde(default)]
    pub feature_change_penalty: f64,
    /// Weight μ of the simulator-only pose supervision (docs/model.md §7, "Pose
    /// supervision"): the loss adds μ · the mean squared distance (m²) of the object
    /// particles from where their object's true pose takes them (and of the background
    /// particles from where they were). It reads the episodes' evaluation-only labels,
    /// so it is a diagnostic of what the dynamics can represent and a sim-only
    /// pre-training aid, not something a robot's own logs can supply. 0 (the default) =
    /// the paper's pixel loss.
    #[serde(default)]
    pub pose_supervision: f64,
    /// What the loss is and which weights it trains (docs/model.md §7, "Dynamics
    /// pre-training"). `pixels` (the default, the paper): the pixel loss (+ the terms
    /// above) trains every weight. `poses`: the pose-supervision term alone (μ =
    /// `pose_supervision` > 0), no rendering, and only the dynamics' weights are
    /// updated (the encoder and renderer stay as loaded): a simulator-only pre-training
    /// of the dynamics at a fraction of a pixel step's cost.
    #[serde(default)]
    pub objective: Objective,
    /// Weight of every timestep's MSE in the loss, inputs first (`2 + predicted`
    /// numbers, ≥ 0, not all 0): loss = Σ w_t·MSE_t / Σ w_t (docs/model.md §7, "step
    /// weights"). None (the default) = all equal, the paper's mean.
    #[serde(default)]
    pub step_weights: Option<Vec<f64>>,
    /// Longer windows on some steps: every `every`-th step trains on windows that
    /// predict `predicted` steps (the episodes' windows of `2 + predicted` frames) instead
    /// of the run's `predicted` (docs/model.md §7, "Long windows"). A planner rolls out
    /// further than the run's K from an episode's first steps; a run of short windows
    /// alone moves objects less there, one of long windows alone (a 10-step episode has one
    /// 8-step window) less in windows that start mid-episode. None (the default): every
    /// step the run's K.
    #[serde(default)]
    pub long_windows: Option<LongWindows>,
    #[serde(default)]
    pub schedule: Schedule,
    #[serde(default = "default_wd")]
    pub weight_decay: f64,
    /// Global gradient-norm clip (paper 0.01).
    #[serde(default = "default_clip")]
    pub grad_clip: f64,
    #[serde(default = "default_every")]
    pub checkpoint_every: u64,
    /// Snippets of a batch computed at once, one thread each (0 = one per core, the
    /// default). The gradients are summed in batch order, so the result does not
    /// depend on it. `hdvpd-train` gives candle's ops the cores left to each
    /// concurrent snippet (unless CANDLE_NUM_THREADS says otherwise): on 2 loaded
    /// cores, 2 snippet threads with single-threaded candle took 3.9 s per step where
    /// 1 thread over candle's spinning pool took 12 s (docs/perf.md, "Training").
    #[serde(default = "default_threads")]
    pub threads: usize,
    /// How the gradients are computed (docs: trainer/README.md).
    #[serde(default)]
    pub engine: Engine,
    /// Stops the run (with a checkpoint) once it has trained this many minutes, counted
    /// as the process's CPU time over the cores it uses: on an idle machine that is
    /// wall time, and a machine shared with other work does not shrink the budget
    /// (equal-budget comparisons, docs/results.md "Quality vs particles"). Counted
    /// across resumes from the log's `cpu_seconds`. None (the default): `steps` only.
    #[serde(default)]
    pub budget_minutes: Option<f64>,
    /// Every this many steps (and at the last), the run's loss on `validate_count`
    /// snippets of the episodes' `val` split ([`validation_loss`]: forward only, the
    /// same snippets and rays each time) goes to `OUT/NAME-validation.jsonl`: the
    /// held-back curve to stop a run by. None (the default): no validation.
    #[serde(default)]
    pub validate_every: Option<u64>,
    /// Snippets per validation (spread evenly over the `val` split).
    #[serde(default = "default_validate_count")]
    pub validate_count: usize,
    pub model: ModelChoice,
    pub data: DataChoice,
}

/// [`RunConfig::long_windows`].
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LongWindows {
    /// Predicted steps of the long windows (more than the run's `predicted`).
    pub predicted: usize,
    /// Steps n (counted from 1) with n % every == 0 train on long windows.
    pub every: u64,
}

/// What a run's loss is ([`RunConfig::objective`]).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Objective {
    /// The pixel loss of docs/model.md §7 (+ the optional terms); every weight trains.
    #[default]
    Pixels,
    /// The pose-supervision term alone; only the dynamics' weights train.
    Poses,
}

impl Objective {
    /// Whether the optimizer updates the parameter `name` under this objective.
    pub fn trains(self, name: &str) -> bool {
        match self {
            Objective::Pixels => true,
            Objective::Poses => name.starts_with("dynamics."),
        }
    }
}

/// The training engine.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum Engine {
    /// Hand-written forward and backward passes (`native/`) for the encoder U-Net,
    /// the Neighbor-Attender layers, the Performer blocks and the renderer's kernel
    /// features, joined by candle's graph (kinematic block, head, NeRF MLP,
    /// compositing, loss). Same gradients as `candle` (tests/native_unet.rs,
    /// tests/native_dynamics.rs, tests/native_render.rs).
    #[default]
    Native,
    /// Everything in candle's autodiff (the reference).
    Candle,
}

impl RunConfig {
    /// Timesteps whose pixel MSE the loss logs: 2 inputs + K, none under the `poses`
    /// objective (nothing is rendered).
    pub fn rendered_timesteps(&self) -> usize {
        match self.objective {
            Objective::Pixels => 2 + self.predicted,
            Objective::Poses => 0,
        }
    }

    /// Whether step `n` (counted from 1) trains on the long windows.
    pub fn is_long_step(&self, n: u64) -> bool {
        self.long_windows.is_some_and(|l| n.is_multiple_of(l.every))
    }

    /// This run with every step on the long windows (what a long step computes).
    pub fn long_run(&self) -> Option<RunConfig> {
        self.long_windows.map(|l| RunConfig {
            predicted: l.predicted,
            long_windows: None,
            ..self.clone()
        })
    }

    /// Rays of each predicted timestep drawn from its moving pixels.
    pub fn motion_ray_count(&self) -> usize {
        (self.motion_rays * self.rays as f64).round() as usize
    }

    /// Snippets computed at once: `threads` (0 = one per core), at most the batch.
    pub fn concurrent_snippets(&self) -> usize {
        let threads = match self.threads {
            0 => std::thread::available_parallelism().map_or(1, |n| n.get()),
            n => n,
        };
        threads.clamp(1, self.batch.max(1))
    }

    /// The cores left to each concurrent snippet (candle's ops and the native pool).
    pub fn threads_per_snippet(&self) -> usize {
        let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
        (cores / self.concurrent_snippets()).max(1)
    }

    /// The cores the run keeps busy: concurrent snippets × their threads.
    pub fn cores_used(&self) -> usize {
        self.concurrent_snippets() * self.threads_per_snippet()
    }
}

fn default_batch() -> usize {
    16
}
fn default_predicted() -> usize {
    6
}
fn default_rays() -> usize {
    128
}
fn default_wd() -> f64 {
    1e-3
}
fn default_clip() -> f64 {
    0.01
}
fn default_threads() -> usize {
    0
}
fn default_every() -> u64 {
    500
}

impl RunConfig {
    pub fn from_toml(s: &str) -> Result<Self> {
        let c: RunConfig = toml::from_str(s).map_err(|e| TrainError::RunConfig(e.to_string()))?;
        c.validate()?;
        Ok(c)
    }

    /// Every field in its documented range (trainer/README.md, runtime limits), every
    /// float finite; the error names the field and the reason.
    pub fn validate(&self) -> Result<()> {
        let bad = |msg: String| Err(TrainError::RunConfig(msg));
        let int = |name: &str, v: u64, lo: u64, hi: u64| -> Result<()> {
            if v < lo || v > hi {
                return bad(format!("{name} = {v} not in {lo}..={hi}"));
            }
            Ok(())
        };
        let float = |name: &str, v: f64, lo: f64, hi: f64| -> Result<()> {
            if !(v.is_finite() && v >= lo && v <= hi) {
                return bad(format!("{name} = {v} must be finite and in [{lo}, {hi}]"));
            }
            Ok(())
        };
        if self.name.is_empty() || self.name.contains(['/', '\\']) || self.name.len() > 200 {
            return bad(format!(
                "name = {:?}: need 1 to 200 characters, no path separator",
                self.name
            ));
        }
        int("steps", self.steps, 1, u32::MAX as u64)?;
        int("batch", self.batch as u64, 1, MAX_BATCH as u64)?;
        int("predicted", self.predicted as u64, 0, MAX_PREDICTED as u64)?;
        int("rays", self.rays as u64, 1, MAX_RAYS as u64)?;
        int("checkpoint_every", self.checkpoint_every, 1, u64::MAX)?;
        int("threads", self.threads as u64, 0, MAX_THREADS as u64)?;
        float("weight_decay", self.weight_decay, 0.0, 1.0)?;
        float("motion_rays", self.motion_rays, 0.0, 1.0)?;
        float("motion_clearance", self.motion_clearance, 0.0, 1.0)?;
        float(
            "feature_change_penalty",
            self.feature_change_penalty,
            0.0,
            1e6,
        )?;
        float("pose_supervision", self.pose_supervision, 0.0, 1e6)?;
        if self.objective == Objective::Poses
            && (self.pose_supervision == 0.0 || self.predicted == 0)
        {
            return bad(
                "objective = \"poses\" needs pose_supervision > 0 and predicted > 0 (its loss is that term alone)"
                    .into(),
            );
        }
        if self.motion_clearance > 0.0 && self.motion_rays == 0.0 {
            return bad("motion_clearance needs motion_rays > 0".into());
        }
        if let Some(l) = self.long_windows {
            int(
                "long_windows.predicted",
                l.predicted as u64,
                self.predicted as u64 + 1,
                MAX_PREDICTED as u64,
            )?;
            int("long_windows.every", l.every, 1, u32::MAX as u64)?;
            if self.step_weights.is_some() {
                return bad(
                    "long_windows and step_weights cannot be combined (step_weights has 2 + predicted numbers)"
                        .into(),
                );
            }
        }
        if let Some(every) = self.validate_every {
            int("validate_every", every, 1, u64::MAX)?;
            int("validate_count", self.validate_count as u64, 1, 100_000)?;
            if !matches!(self.data, DataChoice::Episodes { .. }) {
                return bad(
                    "validate_every needs kind = \"episodes\" data (it reads their val split)"
                        .into(),
                );
            }
        }
        if let Some(w) = &self.step_weights {
            if w.len() != 2 + self.predicted {
                return bad(format!(
                    "step_weights has {} numbers: need 2 + predicted = {}",
                    w.len(),
                    2 + self.predicted
                ));
            }
            for (i, &x) in w.iter().enumerate() {
                float(&format!("step_weights[{i}]"), x, 0.0, 1e6)?;
            }
            if w.iter().sum::<f64>() <= 0.0 {
                return bad("step_weights are all 0".to_string());
            }
        }
        if !(self.grad_clip.is_finite() && self.grad_clip > 0.0) {
            return bad(format!(
                "grad_clip = {} must be finite and > 0",
                self.grad_clip
            ));
        }
        let sc = &self.schedule;
        for (i, &r) in sc.rates.iter().enumerate() {
            float(&format!("schedule.rates[{i}] (learning rate)"), r, 0.0, 1.0)?;
        }
        if sc.breakpoints[0] > sc.breakpoints[1] {
            return bad(format!(
                "schedule.breakpoints {:?} must be ascending",
                sc.breakpoints
            ));
        }
        int("schedule.reference_steps", sc.reference_steps, 1, u64::MAX)?;
        if let Some(b) = self.budget_minutes {
            if !(b.is_finite() && b > 0.0) {
                return bad(format!("budget_minutes = {b} must be finite and > 0"));
            }
        }
        match &self.data {
            DataChoice::Synthetic {
                count,
                width,
                height,
                push,
            } => {
                int("data.count", *count as u64, 1, u32::MAX as u64)?;
                check_image_size("data", *height, *width)
                    .map_err(|e| TrainError::RunConfig(e.to_string()))?;
                float("data.push", *push as f64, -1.0, 1.0)?;
            }
            DataChoice::Episodes { stride, .. } => {
                int("data.stride", *stride as u64, 1, u32::MAX as u64)?;
            }
        }
        if let Some(n) = self.model.particles {
            int("model.particles", n as u64, 1, MAX_PARTICLES as u64)?;
        }
        if let Some(s) = self.model.max_samples {
            int("model.max_samples", s as u64, 1, MAX_RENDER_SAMPLES as u64)?;
        }
        Ok(())
    }

    pub fn load(path: &Path) -> Result<Self> {
        let s = read_text(path, MAX_TEXT_FILE_BYTES).map_err(|e| TrainError::File {
            path: path.display().to_string(),
            reason: e.to_string(),
        })?;
        Self::from_toml(&s).map_err(|e| match e {
            TrainError::RunConfig(m) => TrainError::RunConfig(format!("{}: {m}", path.display())),
            e => e,
        })
    }

    /// The episodes' split `name` with this run's window settings (validation reads
    /// `val`); a synthetic source is the run's own.
    pub fn split_source(&self, name: &str) -> Result<Box<dyn SnippetSource>> {
        let mut v = self.clone();
        if let DataChoice::Episodes { split, .. } = &mut v.data {
            *split = name.into();
        }
        v.source()
    }

    pub fn source(&self) -> Result<Box<dyn SnippetSource>> {
        Ok(match &self.data {
            DataChoice::Synthetic {
                count,
                width,
                height,
                push,
            } => Box::new(SyntheticSource {
                count: *count,
                steps: 2 + self.predicted,
                width: *width,
                height: *height,
                push: *push,
            }),
            DataChoice::Episodes { dir, split, stride } => Box::new(EpisodeSource::open(
                dir,
                split,
                2 + self.predicted,
                *stride,
            )?),
        })
    }

    pub fn checkpoint_path(&self, step: u64) -> PathBuf {
        self.out_dir
            .join(format!("{}-step{step:07}.safetensors", self.name))
    }
}

/// Upper-bound estimate (bytes, f64: no overflow) of what one training step holds
/// at once: per snippet in flight (`threads` of them), the U-Net activations of the
/// two encoded steps, the dynamics tokens of K steps and the render samples of 2 + K
/// steps, each ×3 for the forward values, their gradients and temporaries.
pub fn training_bytes(
    c: &ModelConfig,
    r: &RunConfig,
    cameras: usize,
    height: usize,
    width: usize,
) -> f64 {
    let f = c.feature_dim as f64;
    let k = r.predicted as f64;
    let sum_c: f64 = c.encoder.channels.iter().map(|&x| x as f64).sum();
    let pixels = cameras as f64 * height as f64 * width as f64;
    let unet = 2.0 * pixels * (3.0 + 2.0 * sum_c);
    let d = c.head_width() as f64;
    let s = c.dynamics.neighbors as f64;
    let m = 2.0 * c.particles as f64 + 78.0;
    let dynamics = k * m * (d * (8.0 + 6.0 * c.dynamics.trunk_blocks as f64) + s * (d + f + 10.0));
    let rd = &c.renderer;
    let per_sample =
        rd.neighbors as f64 * (f + 10.0) + rd.kernels.len() as f64 * f + 3.0 * rd.mlp_width as f64;
    let render = (2.0 + k) * r.rays as f64 * rd.max_samples as f64 * per_sample;
    let threads = match r.threads {
        0 => std::thread::available_parallelism().map_or(1, |n| n.get()),
        n => n,
    }
    .min(r.batch) as f64;
    threads * 3.0 * 4.0 * (unet + dynamics + render)
}

/// Refuses a run whose [`training_bytes`] exceed the memory limit
/// (`hdvpd_runtime::limits::memory_limit`), with the first snippet's image size.
fn check_training_memory(c: &ModelConfig, r: &RunConfig, source: &dyn SnippetSource) -> Result<()> {
    let sn = source.get(0)?;
    let (cams, h, w) = sn
        .frames
        .first()
        .and_then(|f| f.first().map(|fr| (f.len(), fr.height, fr.width)))
        .unwrap_or((0, 0, 0));
    hdvpd_runtime::limits::check_memory("training run", training_bytes(c, r, cams, h, w))?;
    Ok(())
}

/// What one optimizer step reports.
#[derive(Clone, Debug, Serialize)]
pub struct StepLog {
    pub step: u64,
    pub loss: f64,
    pub lr: f64,
    pub grad_norm: f64,
    /// MSE per timestep (2 inputs, then predictions), averaged over the batch.
    pub per_step: Vec<f64>,
    /// Mean(Δf²) of the dynamics' feature change over the predicted steps, averaged
    /// over the batch (what `feature_change_penalty` weights).
    pub feature_change: f64,
    /// The object particles' RMS error and true displacement over the predicted steps
    /// (m), averaged over the batch's labelled snippets (absent without labels).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub object_motion: Option<ObjectMotion>,
    pub seconds: f64,
    /// Where a snippet's time went, seconds, averaged over the batch's snippets.
    pub phases: Phases,
    /// CPU seconds of the whole process during the step (all threads).
    pub cpu_seconds: f64,
    /// Wall seconds of the serial part after the snippets: summing their gradients,
    /// the global-norm clip and the AdamW update.
    pub update_seconds: f64,
}

/// Wall seconds of one snippet's phases (snippets of a batch run concurrently).
#[derive(Clone, Copy, Debug, Default, Serialize)]
pub struct Phases {
    /// Encoding the two input steps (U-Net forward, unprojection, subsampling).
    pub encode: f64,
    /// Dynamics rollout, rendering and the loss (forward).
    pub dynamics_render: f64,
    /// candle's backward over the dynamics and renderer (the native ops' backward
    /// passes run inside it).
    pub graph_backward: f64,
    /// The native U-Net's backward.
    pub encoder_backward: f64,
}

impl Phases {
    pub fn forward(&self) -> f64 {
        self.encode + self.dynamics_render
    }

    pub fn backward(&self) -> f64 {
        self.graph_backward + self.encoder_backward
    }
}

/// Loss (scaled by 1/batch) and detached gradients of one snippet of a batch.
struct SnippetGrads {
    loss: f64,
    per_step: Vec<f64>,
    feature_change: f64,
    object_motion: Option<ObjectMotion>,
    grads: Vec<(String, Tensor)>,
    phases: Phases,
}

fn default_validate_count() -> usize {
    32
}

/// The loss and, with `backward`, the parameter gradients of one snippet (without,
/// `grads` is empty and no backward pass runs: validation).
fn snippet_grads(
    params: &Params,
    r: &RunConfig,
    sn: &Snippet,
    seed: u64,
    native_threads: usize,
    slot: &mut Option<NativeEncoder>,
    backward: bool,
) -> Result<SnippetGrads> {
    // GELU and LayerNorm as fused ops on this (the snippet's) thread. For A/B runs,
    // HDVPD_NATIVE_OFF=elem,na,attn turns fused ops of the native engine off (docs/perf.md).
    let off = std::env::var("HDVPD_NATIVE_OFF").unwrap_or_default();
    let native_engine = r.engine == Engine::Native;
    let _fused =
        (native_engine && !off.contains("elem")).then(crate::native::elementwise::Enable::new);
    let mut native = match r.engine {
        Engine::Native => Some(match slot.take() {
            Some(mut enc) => {
                enc.reload(params)?;
                enc
            }
            None => NativeEncoder::new(params, native_threads)?,
        }),
        Engine::Candle => None,
    };
    // The loss's options from the run file; the native engine adds its ops below.
    let loss_plans = || Plans {
        motion_rays: r.motion_ray_count(),
        workspace_rays: r.workspace_rays,
        motion_clearance: r.motion_clearance as f32,
        feature_change_penalty: r.feature_change_penalty,
        pose_supervision: r.pose_supervision,
        poses_only: r.objective == Objective::Poses,
        step_weights: r.step_weights.clone().unwrap_or_default(),
        ..Plans::default()
    };
    let mut phases = Phases::default();
    let t0 = Instant::now();
    let out = match native.as_mut() {
        Some(enc) => {
            let mut encode = |t| -> Result<_> {
                let plan = encode_plan(params, sn, t, seed)?;
                enc.encode(&sn.frames[t], &plan)
            };
            let (s0, s1) = (encode(0)?, encode(1)?);
            phases.encode = t0.elapsed().as_secs_f64();
            let mut plans = Plans {
                native: true,
                native_na: !off.contains("na"),
                native_blocks: !off.contains("attn"),
                ..loss_plans()
            };
            snippet_loss_from_states(
                params,
                sn,
                r.predicted,
                r.rays,
                seed,
                true,
                &mut plans,
                s0,
                s1,
            )?
        }
        None => {
            let mut plans = loss_plans();
            snippet_loss_planned(params, sn, r.predicted, r.rays, seed, true, &mut plans)?
        }
    };
    let scaled = (out.loss / r.batch as f64)?;
    let loss = scaled.to_scalar::<f32>()? as f64;
    phases.dynamics_render = t0.elapsed().as_secs_f64() - phases.encode;
    if !backward {
        *slot = native;
        return Ok(SnippetGrads {
            loss,
            per_step: out.per_step,
            feature_change: out.feature_change,
            object_motion: out.object_motion,
            grads: Vec::new(),
            phases,
        });
    }
    let t1 = Instant::now();
    let g = scaled.backward()?;
    phases.graph_backward = t1.elapsed().as_secs_f64();
    let t2 = Instant::now();
    let mut grads = Vec::new();
    let mut encoder_grads = match native.as_mut() {
        // The pose term reaches the encoder only through the features the dynamics
        // reads, and the encoder does not train under it: no encoder backward.
        Some(_) if !r.objective.trains("encoder.") => HashMap::new(),
        Some(enc) => {
            let ug = enc.backward(&g)?;
            enc.grad_tensors(&ug)?
                .into_iter()
                .collect::<HashMap<_, _>>()
        }
        None => HashMap::new(),
    };
    phases.encoder_backward = t2.elapsed().as_secs_f64();
    for n in params.names() {
        if let Some(gi) = encoder_grads.remove(n) {
            grads.push((n.clone(), gi));
        } else if let Some(gi) = g.get(params.get(n)?) {
            // see AdamW::step: no graph may outlive the step
            grads.push((n.clone(), gi.detach()));
        }
    }
    *slot = native;
    Ok(SnippetGrads {
        loss,
        per_step: out.per_step,
        feature_change: out.feature_change,
        object_motion: out.object_motion,
        grads,
        phases,
    })
}

/// [`snippet_grads`] of each `(snippet, seed)` on its own thread, with the native
/// encoder of the slot beside it (`slots` has at least one per snippet); results in
/// input order.
fn concurrent_snippets(
    params: &Params,
    r: &RunConfig,
    picked: &[(Snippet, u64)],
    slots: &mut [Option<NativeEncoder>],
    native_threads: usize,
    backward: bool,
) -> Vec<Result<SnippetGrads>> {
    std::thread::scope(|scope| {
        let handles: Vec<_> = picked
            .iter()
            .zip(slots.iter_mut())
            .map(|((sn, seed), slot)| {
                scope.spawn(move || {
                    snippet_grads(params, r, sn, *seed, native_threads, slot, backward)
                })
            })
            .collect();
        handles
            .into_iter()
            .map(|h| h.join().expect("snippet thread panicked"))
            .collect()
    })
}

/// The training loss of `params` on `count` snippets of `source` spread evenly over
/// it (index `i·len/count`), each with the rays and jitter of a fixed seed per index
/// (`validate{index}` from the run's seed): the same draws for every checkpoint, so
/// that a run's checkpoints compare on the same samples. Forward passes only.
#[derive(Clone, Debug, Serialize)]
pub struct ValidationLoss {
    /// Mean over snippets of the loss the run trains (its step weights included).
    pub loss: f64,
    /// Mean MSE per timestep (inputs first, then the predicted steps).
    pub per_step: Vec<f64>,
    pub snippets: usize,
    /// The labelled snippets' object-particle motion (RMS error, true displacement,
    /// background drift, m; means over the snippets), where the split has labels.
    pub object_motion: Option<ObjectMotion>,
    /// Each snippet's own numbers, in the order scored (the means above hide whether a
    /// change is confined to a few windows, e.g. the large pushes).
    pub windows: Vec<WindowScore>,
}

/// One validation snippet's scores.
#[derive(Clone, Debug, serde::Serialize)]
pub struct WindowScore {
    /// The snippet's index in the split's source (`SnippetSource::get`).
    pub index: usize,
    pub loss: f64,
    /// MSE per timestep (inputs first, then the predicted steps).
    pub per_step: Vec<f64>,
    /// Where the snippet is labelled.
    pub object_motion: Option<ObjectMotion>,
}

pub fn validation_loss(
    params: &Params,
    r: &RunConfig,
    source: &dyn SnippetSource,
    count: usize,
) -> Result<ValidationLoss> {
    let len = source.len();
    let count = count.min(len);
    if count == 0 {
        return Err(TrainError::Data(
            "validation: the data source has no snippets".into(),
        ));
    }
    let indices: Vec<usize> = (0..count).map(|i| i * len / count).collect();
    let concurrent = r.concurrent_snippets();
    let native_threads = r.threads_per_snippet();
    let mut slots: Vec<Option<NativeEncoder>> = (0..concurrent).map(|_| None).collect();
    let (mut loss, mut per_step) = (0.0, vec![0.0; r.rendered_timesteps()]);
    let mut motions = Vec::new();
    let mut windows = Vec::with_capacity(count);
    for group in indices.chunks(concurrent) {
        let mut picked = Vec::with_capacity(group.len());
        for &i in group {
            let sn = source.get(i)?;
            sn.check(2 + r.predicted)?;
            let seed = SplitMix64::derived(r.seed, &format!("validate{i}")).next_u64();
            picked.push((sn, seed));
        }
        let outs = concurrent_snippets(params, r, &picked, &mut slots, native_threads, false);
        // Summed in index order whatever the thread count.
        for (out, &index) in outs.into_iter().zip(group) {
            let out = out?;
            // `snippet_grads` scales the loss by 1/batch (a step's mean).
            loss += out.loss * r.batch as f64;
            for (a, v) in per_step.iter_mut().zip(&out.per_step) {
                *a += v;
            }
            motions.extend(out.object_motion);
            windows.push(WindowScore {
                index,
                loss: out.loss * r.batch as f64,
                per_step: out.per_step,
                object_motion: out.object_motion,
            });
        }
    }
    let n = count as f64;
    Ok(ValidationLoss {
        loss: loss / n,
        per_step: per_step.into_iter().map(|v| v / n).collect(),
        snippets: count,
        object_motion: ObjectMotion::mean(&motions),
        windows,
    })
}

/// The run's long steps ([`RunConfig::long_windows`]): the run as they compute it
/// ([`RunConfig::long_run`]) and their windows.
type LongSteps = (RunConfig, Box<dyn SnippetSource>);

/// The run's windows and, with [`RunConfig::long_windows`], its long steps; each
/// source non-empty and within the memory limit.
fn open_sources(
    config: &ModelConfig,
    run: &RunConfig,
) -> Result<(Box<dyn SnippetSource>, Option<LongSteps>)> {
    let open = |r: &RunConfig| -> Result<Box<dyn SnippetSource>> {
        let source = r.source()?;
        if source.is_empty() {
            return Err(TrainError::Data(format!(
                "the data source has no snippets of {} frames",
                2 + r.predicted
            )));
        }
        check_training_memory(config, r, source.as_ref())?;
        Ok(source)
    };
    let long = match run.long_run() {
        Some(r) => {
            let source = open(&r)?;
            Some((r, source))
        }
        None => None,
    };
    Ok((open(run)?, long))
}

/// A run in progress: parameters, optimizer, position.
pub struct Trainer {
    pub run: RunConfig,
    pub params: Params,
    pub opt: AdamW,
    pub step: u64,
    source: Box<dyn SnippetSource>,
    /// The run's long steps, where it has [`RunConfig::long_windows`].
    long: Option<LongSteps>,
    /// The native engine's encoder per concurrent snippet, kept across steps (its
    /// pool, tapes and gradient maps are reused; the weights are repacked each step).
    native: Vec<Option<NativeEncoder>>,
}

impl Trainer {
    pub fn new(run: RunConfig) -> Result<Self> {
        run.validate()?;
        let config = run.model.resolve()?;
        let (source, long) = open_sources(&config, &run)?;
        let params = Params::init_for_training(&config, run.seed, DType::F32)?;
        let opt = AdamW::new(&params, run.weight_decay)?;
        Ok(Trainer {
            run,
            params,
            opt,
            step: 0,
            source,
            long,
            native: Vec::new(),
        })
    }

    /// Continues from a checkpoint (parameters, moments, step).
    pub fn resume(run: RunConfig, path: &Path) -> Result<Self> {
        run.validate()?;
        let ck = Checkpoint::load(path)?;
        ck.check_finite().map_err(|reason| TrainError::File {
            path: path.display().to_string(),
            reason,
        })?;
        let config = run.model.resolve()?;
        let ck = if crate::params::same_parameters(&ck.config, &config) {
            ck
        } else {
            let grown = ck.grown(&config, run.seed).map_err(|why| {
                TrainError::RunConfig(format!(
                    "{}: checkpoint model config differs from the run config's ({why})",
                    path.display()
                ))
            })?;
            let (o, n) = (&ck.config, &config);
            eprintln!(
                "note: {} grown to the run's model (encoder.channels {:?} -> {:?}, renderer.mlp_width {} -> {}, renderer kernels {} -> {}): the new units start with zero outgoing weights",
                path.display(),
                o.encoder.channels,
                n.encoder.channels,
                o.renderer.mlp_width,
                n.renderer.mlp_width,
                o.renderer.kernels.len(),
                n.renderer.kernels.len()
            );
            grown
        };
        let (source, long) = open_sources(&config, &run)?;
        let (mut params, opt) = ck.restore(run.weight_decay)?;
        if ck.config != config {
            // Same weights, another graph: the run's graph from here on.
            eprintln!(
                "note: {} has dynamics.kinematic_neighbors {} and {} particles, the run {} and {}: training on with the run's",
                path.display(),
                ck.config.dynamics.kinematic_neighbors,
                ck.config.particles,
                config.dynamics.kinematic_neighbors,
                config.particles
            );
            params.adopt_graph(&config)?;
        }
        Ok(Trainer {
            run,
            params,
            opt,
            step: ck.step,
            source,
            long,
            native: Vec::new(),
        })
    }

    /// One optimizer step over a batch; gradients are accumulated snippet by snippet
    /// (one backward each) to bound memory.
    pub fn train_step(&mut self) -> Result<StepLog> {
        let t0 = Instant::now();
        let cpu0 = hdvpd_runtime::measure::process_cpu_seconds_total();
        let mut phases = Phases::default();
        // A long step computes the run with the long windows' K, on their windows.
        let (r, source) = match &self.long {
            Some((run, source)) if self.run.is_long_step(self.step + 1) => (run, source),
            _ => (&self.run, &self.source),
        };
        let step_seed = SplitMix64::derived(r.seed, &format!("step{}", self.step)).next_u64();
        let mut pick = SplitMix64::new(step_seed);
        let mut picked = Vec::with_capacity(r.batch);
        for b in 0..r.batch {
            let sn = source.get(pick.below(source.len()))?;
            sn.check(2 + r.predicted)?;
            let seed = SplitMix64::derived(step_seed, &format!("snippet{b}")).next_u64();
            picked.push((sn, seed));
        }
        let threads = match r.threads {
            0 => std::thread::available_parallelism().map_or(1, |n| n.get()),
            n => n,
        };
        let native_threads = r.threads_per_snippet();
        let mut grads: HashMap<String, Tensor> = HashMap::new();
        let mut loss_sum = 0.0;
        let mut per_step = vec![0.0; r.rendered_timesteps()];
        let mut feature_change = 0.0;
        let mut motions = Vec::with_capacity(r.batch);
        let concurrent = r.concurrent_snippets();
        if self.native.len() != concurrent {
            self.native = (0..concurrent).map(|_| None).collect();
        }
        let params = &self.params;
        let mut update_seconds = 0.0;
        for group in picked.chunks(threads.max(1)) {
            let outs =
                concurrent_snippets(params, r, group, &mut self.native, native_threads, true);
            // Summed in batch order whatever the thread count: same bits.
            let sum_start = Instant::now();
            for out in outs {
                let out = out?;
                loss_sum += out.loss;
                let (a, b, k) = (&mut phases, &out.phases, 1.0 / r.batch as f64);
                a.encode += b.encode * k;
                a.dynamics_render += b.dynamics_render * k;
                a.graph_backward += b.graph_backward * k;
                a.encoder_backward += b.encoder_backward * k;
                for (a, v) in per_step.iter_mut().zip(&out.per_step) {
                    *a += v / r.batch as f64;
                }
                feature_change += out.feature_change / r.batch as f64;
                motions.extend(out.object_motion);
                for (n, gi) in out.grads {
                    let acc = match grads.remove(&n) {
                        Some(a) => (a + gi)?,
                        None => gi,
                    };
                    grads.insert(n, acc);
                }
            }
            update_seconds += sum_start.elapsed().as_secs_f64();
        }
        let update_start = Instant::now();
        // A non-finite loss or gradient would turn every weight (and moment) NaN:
        // stop before the update, so the last checkpoint stays the last good state.
        if !loss_sum.is_finite() {
            return Err(TrainError::NonFinite {
                step: self.step + 1,
                what: "the loss",
                value: loss_sum,
            });
        }
        let grad_norm = clip_global_norm(&mut grads, r.grad_clip)?;
        if !grad_norm.is_finite() {
            return Err(TrainError::NonFinite {
                step: self.step + 1,
                what: "the gradient norm",
                value: grad_norm,
            });
        }
        let lr = r.schedule.lr(self.step, r.steps);
        let objective = r.objective;
        self.opt
            .step_where(&self.params, &grads, lr, |n| objective.trains(n))?;
        update_seconds += update_start.elapsed().as_secs_f64();
        self.step += 1;
        Ok(StepLog {
            step: self.step,
            loss: loss_sum,
            lr,
            grad_norm,
            per_step,
            feature_change,
            object_motion: ObjectMotion::mean(&motions),
            seconds: t0.elapsed().as_secs_f64(),
            phases,
            cpu_seconds: hdvpd_runtime::measure::process_cpu_seconds_total() - cpu0,
            update_seconds,
        })
    }

    pub fn save(&self, path: &Path) -> Result<()> {
        let json = serde_json::to_string(&self.run).expect("run config serializes");
        checkpoint::save(path, &self.params, &self.opt, self.step, &json)
    }

    /// Trains to `run.steps` with a progress bar and a JSONL log in `out_dir`.
    pub fn run(&mut self, quiet: bool) -> Result<()> {
        self.run_until(quiet, self.run.steps)
    }

    /// Trains to `min(until, run.steps)` (the schedule stays that of `run.steps`),
    /// checkpointing the last step, with a progress bar and a JSONL log in `out_dir`.
    pub fn run_until(&mut self, quiet: bool, until: u64) -> Result<()> {
        let last = until.min(self.run.steps);
        let dir = self.run.out_dir.display().to_string();
        let io = |e: std::io::Error| TrainError::File {
            path: dir.clone(),
            reason: e.to_string(),
        };
        std::fs::create_dir_all(&self.run.out_dir).map_err(io)?;
        let log_path = self.run.out_dir.join(format!("{}.jsonl", self.run.name));
        let mut spent_cpu = trim_log(&log_path, self.step).map_err(io)?;
        let cores = self.run.cores_used() as f64;
        let budget_s = self.run.budget_minutes.map(|m| m * 60.0);
        let spent = |cpu: f64| budget_s.is_some_and(|b| cpu / cores >= b);
        let mut log = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&log_path)
            .map_err(io)?;
        let bar = if quiet {
            indicatif::ProgressBar::hidden()
        } else {
            indicatif::ProgressBar::new(last)
        };
        bar.set_style(
            indicatif::ProgressStyle::with_template(
                "{bar:30} {pos}/{len} [{elapsed_precise}<{eta_precise}] {msg}",
            )
            .expect("valid template"),
        );
        bar.set_position(self.step);
        // Validation: its own log, trimmed to this step on resume like the main one.
        let validation = match self.run.validate_every {
            Some(every) => {
                let path = self
                    .run
                    .out_dir
                    .join(format!("{}-validation.jsonl", self.run.name));
                trim_log(&path, self.step).map_err(io)?;
                let file = std::fs::OpenOptions::new()
                    .create(true)
                    .append(true)
                    .open(&path)
                    .map_err(io)?;
                Some((every, self.run.split_source("val")?, file))
            }
            None => None,
        };
        let mut validation = validation;
        let start = Instant::now();
        let first = self.step;
        while self.step < last && !spent(spent_cpu) {
            let s = self.train_step()?;
            // One write per line: a crash leaves whole lines (or one partial line,
            // which `trim_log` drops on resume).
            let mut line = serde_json::to_string(&s).expect("log serializes");
            line.push('\n');
            log.write_all(line.as_bytes()).map_err(io)?;
            let rate = (self.step - first) as f64 / start.elapsed().as_secs_f64();
            bar.set_message(format!(
                "loss {:.5} lr {:.1e} |g| {:.3} {:.2} steps/s",
                s.loss, s.lr, s.grad_norm, rate
            ));
            bar.set_position(self.step);
            spent_cpu += s.cpu_seconds;
            let over_budget = spent(spent_cpu);
            if self.step.is_multiple_of(self.run.checkpoint_every)
                || self.step == last
                || over_budget
            {
                self.save(&self.run.checkpoint_path(self.step))?;
            }
            if let Some((every, source, file)) = validation.as_mut() {
                if self.step.is_multiple_of(*every) || self.step == last || over_budget {
                    let t0 = Instant::now();
                    let v = validation_loss(
                        &self.params,
                        &self.run,
                        source.as_ref(),
                        self.run.validate_count,
                    )?;
                    let mut line = serde_json::json!({
                        "step": self.step,
                        "loss": v.loss,
                        "per_step": v.per_step,
                        "snippets": v.snippets,
                        "seconds": t0.elapsed().as_secs_f64(),
                    })
                    .to_string();
                    line.push('\n');
                    file.write_all(line.as_bytes()).map_err(io)?;
                    bar.println(format!(
                        "step {}: validation loss {:.5} ({} snippets)",
                        self.step, v.loss, v.snippets
                    ));
                }
            }
            if over_budget {
                bar.println(format!(
                    "time budget reached at step {} ({:.0} CPU s over {cores} cores)",
                    self.step, spent_cpu
                ));
            }
        }
        bar.finish();
        Ok(())
    }
}

/// Makes the JSONL log end at `step` before a run (re)starts there: drops a partial
/// last line (a crash mid-write) and the lines of steps after `step` (logged after the
/// checkpoint a resumed run starts from, so they would appear twice). Rewritten
/// atomically, only where something is dropped. Returns the CPU seconds the kept
/// steps logged (what a time budget has spent).
fn trim_log(path: &Path, step: u64) -> std::io::Result<f64> {
    let text = match std::fs::read_to_string(path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(0.0),
        Err(e) => return Err(e),
    };
    let mut keep = String::with_capacity(text.len());
    let mut cpu = 0.0;
    for line in text.split_inclusive('\n') {
        if !line.ends_with('\n') {
            break;
        }
        let logged = serde_json::from_str::<serde_json::Value>(line).ok();
        if logged
            .as_ref()
            .and_then(|v| v.get("step")?.as_u64())
            .is_some_and(|s| s > step)
        {
            break;
        }
        cpu += logged
            .as_ref()
            .and_then(|v| v.get("cpu_seconds")?.as_f64())
            .unwrap_or(0.0);
        keep.push_str(line);
    }
    if keep.len() != text.len() {
        hdvpd_runtime::atomic_file::write_bytes(path, keep.as_bytes())?;
    }
    Ok(cpu)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn log_is_trimmed_to_the_resume_step() {
        let dir = std::env::temp_dir().join(format!("hdvpd-trim-log-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("run.jsonl");
        let lines: String = (1..=5).map(|s| format!("{{\"step\":{s}}}\n")).collect();
        std::fs::write(&path, format!("{lines}{{\"step\":6,\"lo")).unwrap();
        trim_log(&path, 5).unwrap();
        assert_eq!(
            std::fs::read_to_string(&path).unwrap(),
            lines,
            "partial line dropped"
        );
        trim_log(&path, 3).unwrap();
        let left = std::fs::read_to_string(&path).unwrap();
        assert_eq!(
            left.lines().count(),
            3,
            "steps after the resume point dropped"
        );
        assert!(left.ends_with("{\"step\":3}\n"));
        trim_log(&path, 10).unwrap();
        assert_eq!(
            std::fs::read_to_string(&path).unwrap(),
            left,
            "nothing to drop"
        );
        trim_log(&dir.join("absent.jsonl"), 0).unwrap();
        std::fs::remove_dir_all(&dir).unwrap();
    }

    fn choice(extra: &str) -> ModelChoice {
        toml::from_str(&format!(
            "preset = \"small\"\nvariant = \"interlacer\"\n{extra}"
        ))
        .unwrap()
    }

    #[test]
    fn workspace_box_override() {
        let c = choice("").resolve().unwrap();
        assert_eq!(
            (c.encoder.workspace_min, c.encoder.workspace_max),
            ([-0.1, -0.1, -0.05], [1.1, 1.1, 0.6])
        );
        let c = choice("workspace_min = [-0.4, -0.3, -0.05]\nworkspace_max = [1.1, 1.1, 1.3]")
            .resolve()
            .unwrap();
        assert_eq!(c.encoder.workspace_min, [-0.4, -0.3, -0.05]);
        assert_eq!(c.encoder.workspace_max, [1.1, 1.1, 1.3]);
        let err = choice("workspace_max = [1.1, -0.2, 0.6]")
            .resolve()
            .unwrap_err();
        assert!(err.to_string().contains("workspace_min"), "{err}");
    }
}
