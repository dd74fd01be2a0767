//! Checkpoints: parameters and AdamW moments as f32 safetensors (written by the
//! runtime's `tensor_file`, which keeps `__metadata__`: candle's save drops it), with
//! the model config, training step, optimizer step and run config in the metadata.

use std::collections::HashMap;
use std::path::Path;

use candle_core::{DType, Device, Tensor};
use hdvpd_runtime::config::{FORMAT_VERSION, METADATA_CONFIG_KEY, METADATA_FORMAT_KEY};
use hdvpd_runtime::tensor_file::{self, read_f32, MappedFile, TensorData, TensorOut};
use hdvpd_runtime::{ModelConfig, Weights};

use crate::error::{Result, TrainError};
use crate::optim::AdamW;
use crate::params::Params;

pub const METADATA_STEP: &str = "hdvpd_step";
pub const METADATA_ADAM_T: &str = "hdvpd_adam_t";
pub const METADATA_RUN: &str = "hdvpd_run";
const M_PREFIX: &str = "adam.m.";
const V_PREFIX: &str = "adam.v.";

fn values(t: &Tensor) -> Result<Vec<f32>> {
    Ok(t.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?)
}

/// Writes parameters, optimizer state and metadata to `path` (atomic rename).
/// A checkpoint holding a NaN or infinite parameter or moment is refused (it could
/// only spread NaN on resume or export).
pub fn save(path: &Path, p: &Params, opt: &AdamW, step: u64, run_json: &str) -> Result<()> {
    let mut owned: Vec<(String, Vec<usize>, Vec<f32>)> = Vec::new();
    for n in p.names() {
        let dims = p.get(n)?.dims().to_vec();
        owned.push((n.clone(), dims.clone(), values(p.get(n)?)?));
        owned.push((format!("{M_PREFIX}{n}"), dims.clone(), values(&opt.m[n])?));
        owned.push((format!("{V_PREFIX}{n}"), dims, values(&opt.v[n])?));
    }
    for (name, _, v) in &owned {
        if let Some(i) = v.iter().position(|x| !x.is_finite()) {
            return Err(TrainError::File {
                path: path.display().to_string(),
                reason: format!("not written: tensor `{name}` holds {} at element {i}", v[i]),
            });
        }
    }
    let tensors: Vec<TensorOut> = owned
        .iter()
        .map(|(name, shape, v)| TensorOut {
            name: name.clone(),
            shape: shape.clone(),
            data: TensorData::F32(v),
        })
        .collect();
    let mut meta = HashMap::new();
    meta.insert(METADATA_CONFIG_KEY.to_string(), p.config().to_json());
    meta.insert(METADATA_FORMAT_KEY.to_string(), FORMAT_VERSION.to_string());
    meta.insert(METADATA_STEP.to_string(), step.to_string());
    meta.insert(METADATA_ADAM_T.to_string(), opt.t.to_string());
    meta.insert(METADATA_RUN.to_string(), run_json.to_string());
    tensor_file::write_tensors(path, &tensors, &meta)?;
    Ok(())
}

/// A loaded checkpoint.
pub struct Checkpoint {
    pub config: ModelConfig,
    pub step: u64,
    pub adam_t: u64,
    pub run_json: String,
    /// Every tensor of the file (parameters and `adam.*`), as f32.
    pub tensors: HashMap<String, (Vec<usize>, Vec<f32>)>,
}

impl Checkpoint {
    pub fn load(path: &Path) -> Result<Self> {
        let file = MappedFile::open(path)?;
        let (st, meta) = file.parse()?;
        let bad = |reason: String| TrainError::File {
            path: path.display().to_string(),
            reason,
        };
        let get = |k: &str| {
            meta.get(k)
                .cloned()
                .ok_or_else(|| bad(format!("no `{k}` in metadata; not a trainer checkpoint")))
        };
        let config = ModelConfig::from_json(&get(METADATA_CONFIG_KEY)?)?;
        let step = get(METADATA_STEP)?
            .parse()
            .map_err(|e| bad(format!("step: {e}")))?;
        let adam_t = get(METADATA_ADAM_T)?
            .parse()
            .map_err(|e| bad(format!("adam_t: {e}")))?;
        let mut tensors = HashMap::new();
        for name in st.names() {
            if !name.starts_with(tensor_file::PAD_PREFIX) {
                tensors.insert(name.to_string(), read_f32(&st, name)?);
            }
        }
        Ok(Checkpoint {
            config,
            step,
            adam_t,
            run_json: get(METADATA_RUN)?,
            tensors,
        })
    }

    /// Every tensor finite, second moments ≥ 0 (what `--resume` needs; a NaN moment
    /// would turn every weight NaN at the first step). The reason names the tensor.
    pub fn check_finite(&self) -> std::result::Result<(), String> {
        let mut names: Vec<&String> = self.tensors.keys().collect();
        names.sort();
        for name in names {
            let v = &self.tensors[name].1;
            if let Some(i) = v.iter().position(|x| !x.is_finite()) {
                return Err(format!("tensor `{name}` holds {} at element {i}", v[i]));
            }
            if name.starts_with(V_PREFIX) {
                if let Some(i) = v.iter().position(|&x| x < 0.0) {
                    return Err(format!(
                        "tensor `{name}` (a second moment) holds {} < 0 at element {i}",
                        v[i]
                    ));
                }
            }
        }
        Ok(())
    }

    /// The model weights alone, validated against the schema.
    pub fn weights(&self) -> Result<Weights> {
        let named = self
            .tensors
            .iter()
            .filter(|(n, _)| !n.starts_with("adam."))
            .map(|(n, v)| (n.clone(), v.clone()))
            .collect();
        Ok(Weights::from_tensors(self.config.clone(), named)?)
    }

    /// The mean of the parameters of `checkpoints` (equal weights, the stochastic-weight
    /// average of one run's late checkpoints), with the last one's optimizer moments,
    /// steps and run config, so the average resumes like the last. Refused where the
    /// model configs or a tensor's shape differ, or with fewer than 2 checkpoints.
    pub fn average(checkpoints: &[Checkpoint]) -> std::result::Result<Checkpoint, String> {
        let (last, rest) = match checkpoints.split_last() {
            Some((last, rest)) if !rest.is_empty() => (last, rest),
            _ => return Err("averaging needs at least 2 checkpoints".into()),
        };
        let mut tensors = last.tensors.clone();
        for (i, c) in rest.iter().enumerate() {
            if c.config != last.config {
                return Err(format!(
                    "checkpoint {} (step {}) has another model config than the last (step {})",
                    i + 1,
                    c.step,
                    last.step
                ));
            }
        }
        let n = checkpoints.len() as f64;
        for (name, (shape, v)) in tensors.iter_mut() {
            if name.starts_with("adam.") {
                continue;
            }
            // Summed in f64 in the order given: the same bits for the same files.
            let mut sum: Vec<f64> = v.iter().map(|&x| x as f64).collect();
            for c in rest {
                match c.tensors.get(name) {
                    Some((s, w)) if s == shape => {
                        sum.iter_mut().zip(w).for_each(|(a, &b)| *a += b as f64);
                    }
                    Some((s, _)) => {
                        return Err(format!(
                            "tensor `{name}`: shape {s:?} at step {} vs {shape:?} at step {}",
                            c.step, last.step
                        ))
                    }
                    None => return Err(format!("tensor `{name}` missing at step {}", c.step)),
                }
            }
            v.iter_mut()
                .zip(&sum)
                .for_each(|(o, &s)| *o = (s / n) as f32);
        }
        Ok(Checkpoint {
            config: last.config.clone(),
            step: last.step,
            adam_t: last.adam_t,
            run_json: last.run_json.clone(),
            tensors,
        })
    }

    /// This checkpoint under `config`, whose renderer kernels are this one's followed by
    /// more, everything else equal: the NeRF MLP's first layer (and its Adam moments)
    /// gets zero columns for the new kernels' inputs, inserted after the old kernels'
    /// `kernels · (F + 1)` inputs and before the 3 of the ray direction (docs/model.md
    /// §5.3 input order). With zero weights there the model computes the same function,
    /// and training starts from where the checkpoint stopped. Refused (the reason says
    /// why) for any other difference.
    pub fn with_added_render_kernels(
        &self,
        config: &ModelConfig,
    ) -> std::result::Result<Checkpoint, String> {
        let (old, new) = (&self.config.renderer.kernels, &config.renderer.kernels);
        if new.len() <= old.len() || new[..old.len()] != old[..] {
            return Err(format!(
                "renderer kernels {old:?} -> {new:?}: only kernels appended to the checkpoint's can be added"
            ));
        }
        let mut same = config.clone();
        same.renderer.kernels = old.clone();
        if !crate::params::same_parameters(&self.config, &same) {
            return Err("more differs than the renderer kernels".into());
        }
        let f1 = self.config.feature_dim + 1;
        let (at, extra) = (old.len() * f1, (new.len() - old.len()) * f1);
        let name = "renderer.mlp.0.weight";
        let mut tensors = self.tensors.clone();
        for key in [
            name.to_string(),
            format!("{M_PREFIX}{name}"),
            format!("{V_PREFIX}{name}"),
        ] {
            let (shape, v) = tensors
                .get_mut(&key)
                .ok_or_else(|| format!("no tensor `{key}`"))?;
            let (rows, cols) = match shape[..] {
                [r, c] if c == at + 3 && v.len() == r * c => (r, c),
                _ => {
                    return Err(format!(
                        "`{key}` has shape {shape:?}, expected [W, {}]",
                        at + 3
                    ))
                }
            };
            let mut w = Vec::with_capacity(rows * (cols + extra));
            for row in v.chunks_exact(cols) {
                w.extend_from_slice(&row[..at]);
                w.extend(std::iter::repeat_n(0.0, extra));
                w.extend_from_slice(&row[at..]);
            }
            *shape = vec![rows, cols + extra];
            *v = w;
        }
        Ok(Checkpoint {
            config: config.clone(),
            tensors,
            ..self.clone_meta()
        })
    }

    fn clone_meta(&self) -> Checkpoint {
        Checkpoint {
            config: self.config.clone(),
            step: self.step,
            adam_t: self.adam_t,
            run_json: self.run_json.clone(),
            tensors: HashMap::new(),
        }
    }

    /// Parameters and optimizer state to continue training exactly where it stopped.
    pub fn restore(&self, weight_decay: f64) -> Result<(Params, AdamW)> {
        let p = Params::from_weights(&self.weights()?, DType::F32)?;
        let mut opt = AdamW::new(&p, weight_decay)?;
        opt.t = self.adam_t;
        for n in p.names() {
            for (prefix, map) in [(M_PREFIX, &mut opt.m), (V_PREFIX, &mut opt.v)] {
                let key = format!("{prefix}{n}");
                let (shape, v) = self
                    .tensors
                    .get(&key)
                    .ok_or(hdvpd_runtime::WeightsError::MissingTensor { name: key.clone() })?;
                map.insert(
                    n.clone(),
                    Tensor::from_slice(v, shape.as_slice(), &Device::Cpu)?,
                );
            }
        }
        Ok((p, opt))
    }
}
