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
use crate::model::snippet_loss;
use crate::optim::{clip_global_norm, AdamW, Schedule};
use crate::params::Params;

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
    /// A full config JSON file instead of preset + overrides.
    pub config_json: Option<PathBuf>,
}

impl ModelChoice {
    pub fn resolve(&self) -> Result<ModelConfig> {
        if let Some(path) = &self.config_json {
            let s = std::fs::read_to_string(path).map_err(|e| TrainError::File {
                path: path.display().to_string(),
                reason: e.to_string(),
            })?;
            return Ok(ModelConfig::from_json(&s)?);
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
    #[serde(default)]
    pub schedule: Schedule,
    #[serde(default = "default_wd")]
    pub weight_decay: f64,
    /// Global gradient-norm clip (paper 0.01).
    #[serde(default = "default_clip")]
    pub grad_clip: f64,
    #[serde(default = "default_every")]
    pub checkpoint_every: u64,
    /// Snippets of a batch computed at once, one thread each (0 = one per core).
    /// The gradients are summed in batch order, so the result does not depend on it.
    /// Default 1: candle's CPU kernels already use every core (measured on 2 cores:
    /// 2 threads were no faster and used twice the memory).
    #[serde(default = "default_threads")]
    pub threads: usize,
    pub model: ModelChoice,
    pub data: DataChoice,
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
    1
}
fn default_every() -> u64 {
    500
}

impl RunConfig {
    pub fn from_toml(s: &str) -> Result<Self> {
        let c: RunConfig = toml::from_str(s).map_err(|e| TrainError::RunConfig(e.to_string()))?;
        if c.batch == 0 || c.rays == 0 || c.steps == 0 || c.checkpoint_every == 0 {
            return Err(TrainError::RunConfig(
                "batch, rays, steps and checkpoint_every must be > 0".into(),
            ));
        }
        Ok(c)
    }

    pub fn load(path: &Path) -> Result<Self> {
        let s = std::fs::read_to_string(path).map_err(|e| TrainError::File {
            path: path.display().to_string(),
            reason: e.to_string(),
        })?;
        Self::from_toml(&s)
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

/// What one optimizer step reports.
#[derive(Clone, Debug, Serialize)]
pub struct StepLog {
    pub step: u64,
    pub loss: f64,
    pub lr: f64,
    pub grad_norm: f64,
    /// MSE per timestep (2 inputs, then predictions), averaged over the batch.
    pub per_step: Vec<f64>,
    pub seconds: f64,
}

/// Loss (scaled by 1/batch) and detached gradients of one snippet of a batch.
struct SnippetGrads {
    loss: f64,
    per_step: Vec<f64>,
    grads: Vec<(String, Tensor)>,
}

fn snippet_grads(params: &Params, r: &RunConfig, sn: &Snippet, seed: u64) -> Result<SnippetGrads> {
    let out = snippet_loss(params, sn, r.predicted, r.rays, seed, true)?;
    let scaled = (out.loss / r.batch as f64)?;
    let loss = scaled.to_scalar::<f32>()? as f64;
    let g = scaled.backward()?;
    let mut grads = Vec::new();
    for n in params.names() {
        if let Some(gi) = g.get(params.get(n)?) {
            // see AdamW::step: no graph may outlive the step
            grads.push((n.clone(), gi.detach()));
        }
    }
    Ok(SnippetGrads {
        loss,
        per_step: out.per_step,
        grads,
    })
}

/// A run in progress: parameters, optimizer, position.
pub struct Trainer {
    pub run: RunConfig,
    pub params: Params,
    pub opt: AdamW,
    pub step: u64,
    source: Box<dyn SnippetSource>,
}

impl Trainer {
    pub fn new(run: RunConfig) -> Result<Self> {
        let config = run.model.resolve()?;
        let params = Params::init_for_training(&config, run.seed, DType::F32)?;
        let opt = AdamW::new(&params, run.weight_decay)?;
        let source = run.source()?;
        if source.is_empty() {
            return Err(TrainError::Data("the data source has no snippets".into()));
        }
        Ok(Trainer {
            run,
            params,
            opt,
            step: 0,
            source,
        })
    }

    /// Continues from a checkpoint (parameters, moments, step).
    pub fn resume(run: RunConfig, path: &Path) -> Result<Self> {
        let ck = Checkpoint::load(path)?;
        let config = run.model.resolve()?;
        if ck.config != config {
            return Err(TrainError::RunConfig(format!(
                "{}: checkpoint model config differs from the run config's",
                path.display()
            )));
        }
        let (params, opt) = ck.restore(run.weight_decay)?;
        let source = run.source()?;
        Ok(Trainer {
            run,
            params,
            opt,
            step: ck.step,
            source,
        })
    }

    /// One optimizer step over a batch; gradients are accumulated snippet by snippet
    /// (one backward each) to bound memory.
    pub fn train_step(&mut self) -> Result<StepLog> {
        let t0 = Instant::now();
        let r = &self.run;
        let step_seed = SplitMix64::derived(r.seed, &format!("step{}", self.step)).next_u64();
        let mut pick = SplitMix64::new(step_seed);
        let mut picked = Vec::with_capacity(r.batch);
        for b in 0..r.batch {
            let sn = self.source.get(pick.below(self.source.len()))?;
            sn.check(2 + r.predicted)?;
            let seed = SplitMix64::derived(step_seed, &format!("snippet{b}")).next_u64();
            picked.push((sn, seed));
        }
        let threads = match r.threads {
            0 => std::thread::available_parallelism().map_or(1, |n| n.get()),
            n => n,
        };
        let mut grads: HashMap<String, Tensor> = HashMap::new();
        let mut loss_sum = 0.0;
        let mut per_step = vec![0.0; 2 + r.predicted];
        for group in picked.chunks(threads.max(1)) {
            let outs: Vec<Result<SnippetGrads>> = std::thread::scope(|scope| {
                let handles: Vec<_> = group
                    .iter()
                    .map(|(sn, seed)| {
                        let params = &self.params;
                        scope.spawn(move || snippet_grads(params, r, sn, *seed))
                    })
                    .collect();
                handles
                    .into_iter()
                    .map(|h| h.join().expect("snippet thread panicked"))
                    .collect()
            });
            // Summed in batch order whatever the thread count: same bits.
            for out in outs {
                let out = out?;
                loss_sum += out.loss;
                for (a, v) in per_step.iter_mut().zip(&out.per_step) {
                    *a += v / r.batch as f64;
                }
                for (n, gi) in out.grads {
                    let acc = match grads.remove(&n) {
                        Some(a) => (a + gi)?,
                        None => gi,
                    };
                    grads.insert(n, acc);
                }
            }
        }
        let grad_norm = clip_global_norm(&mut grads, r.grad_clip)?;
        let lr = r.schedule.lr(self.step, r.steps);
        self.opt.step(&self.params, &grads, lr)?;
        self.step += 1;
        Ok(StepLog {
            step: self.step,
            loss: loss_sum,
            lr,
            grad_norm,
            per_step,
            seconds: t0.elapsed().as_secs_f64(),
        })
    }

    pub fn save(&self, path: &Path) -> Result<()> {
        let json = serde_json::to_string(&self.run).expect("run config serializes");
        checkpoint::save(path, &self.params, &self.opt, self.step, &json)
    }

    /// Trains to `run.steps` with a progress bar and a JSONL log in `out_dir`.
    pub fn run(&mut self, quiet: bool) -> Result<()> {
        let dir = self.run.out_dir.display().to_string();
        let io = |e: std::io::Error| TrainError::File {
            path: dir.clone(),
            reason: e.to_string(),
        };
        std::fs::create_dir_all(&self.run.out_dir).map_err(io)?;
        let log_path = self.run.out_dir.join(format!("{}.jsonl", self.run.name));
        let mut log = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&log_path)
            .map_err(io)?;
        let bar = if quiet {
            indicatif::ProgressBar::hidden()
        } else {
            indicatif::ProgressBar::new(self.run.steps)
        };
        bar.set_style(
            indicatif::ProgressStyle::with_template(
                "{bar:30} {pos}/{len} [{elapsed_precise}<{eta_precise}] {msg}",
            )
            .expect("valid template"),
        );
        bar.set_position(self.step);
        let start = Instant::now();
        let first = self.step;
        while self.step < self.run.steps {
            let s = self.train_step()?;
            writeln!(
                log,
                "{}",
                serde_json::to_string(&s).expect("log serializes")
            )
            .map_err(io)?;
            let rate = (self.step - first) as f64 / start.elapsed().as_secs_f64();
            bar.set_message(format!(
                "loss {:.5} lr {:.1e} |g| {:.3} {:.2} steps/s",
                s.loss, s.lr, s.grad_norm, rate
            ));
            bar.set_position(self.step);
            if self.step.is_multiple_of(self.run.checkpoint_every) || self.step == self.run.steps {
                self.save(&self.run.checkpoint_path(self.step))?;
            }
        }
        bar.finish();
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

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
