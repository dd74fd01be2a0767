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

    /// This checkpoint grown to `config`: wider U-Net blocks (`encoder.channels`), a
    /// wider NeRF MLP (`renderer.mlp_width`) and renderer kernels appended to this one's,
    /// everything else equal (anything else is refused, with the reason). Every grown
    /// tensor holds the old values at the old indices; the weights from a new input to
    /// an old output are 0, and the rest of the new entries take the training init
    /// (`Params::init_for_training` with `seed`: He for the U-Net, U(±1/√fan_in) for the
    /// MLP; U-Net biases 0), so the old outputs, and with them the model's function,
    /// are unchanged at the resume, while the new units compute from the start and their
    /// outgoing weights (at 0) receive gradient (Net2Net's function-preserving widening
    /// with zero outgoing weights). Adam moments of new entries start at 0.
    pub fn grown(
        &self,
        config: &ModelConfig,
        seed: u64,
    ) -> std::result::Result<Checkpoint, String> {
        let (old, new) = (&self.config, config);
        let (ok, nk) = (&old.renderer.kernels, &new.renderer.kernels);
        if nk.len() < ok.len() || nk[..ok.len()] != ok[..] {
            return Err(format!(
                "renderer kernels {ok:?} -> {nk:?}: only kernels appended to the checkpoint's can be added"
            ));
        }
        if (0..8).any(|i| new.encoder.channels[i] < old.encoder.channels[i])
            || new.renderer.mlp_width < old.renderer.mlp_width
        {
            return Err("encoder.channels and renderer.mlp_width can only grow".into());
        }
        let mut same = new.clone();
        same.renderer.kernels = ok.clone();
        same.encoder.channels = old.encoder.channels;
        same.renderer.mlp_width = old.renderer.mlp_width;
        if !crate::params::same_parameters(old, &same) {
            return Err(
                "more differs than encoder.channels, renderer.mlp_width and the renderer kernels"
                    .into(),
            );
        }
        let init = Weights::init(new, seed, true);
        let mut tensors = HashMap::new();
        for spec in hdvpd_runtime::schema::schema(new) {
            let name = &spec.name;
            let (old_shape, old_v) = self
                .tensors
                .get(name)
                .ok_or_else(|| format!("no tensor `{name}`"))?;
            let put = |t: &mut HashMap<String, (Vec<usize>, Vec<f32>)>, k: String, v: Vec<f32>| {
                t.insert(k, (spec.shape.clone(), v));
            };
            if *old_shape == spec.shape {
                for key in [
                    name.clone(),
                    format!("{M_PREFIX}{name}"),
                    format!("{V_PREFIX}{name}"),
                ] {
                    let v = self
                        .tensors
                        .get(&key)
                        .ok_or_else(|| format!("no tensor `{key}`"))?;
                    put(&mut tensors, key, v.1.clone());
                }
                continue;
            }
            let maps = grown_axes(name, old, new).ok_or_else(|| {
                format!("`{name}` changes shape {old_shape:?} -> {:?}", spec.shape)
            })?;
            if maps.len() != old_shape.len()
                || maps.iter().zip(old_shape).any(|(m, &n)| m.len() != n)
                || old_v.len() != old_shape.iter().product::<usize>()
            {
                return Err(format!(
                    "`{name}`: shape {old_shape:?} does not match its config"
                ));
            }
            // The new entries' init, as training from scratch would draw them.
            let encoder = name.starts_with("encoder.");
            let fresh: Vec<f32> = init
                .get(name)
                .iter()
                .map(|&x| match (encoder, name.ends_with(".bias")) {
                    (true, true) => 0.0,
                    (true, false) => x * 6f32.sqrt(),
                    _ => x,
                })
                .collect();
            let new_len = spec.numel();
            let strides: Vec<usize> = (0..spec.shape.len())
                .map(|a| spec.shape[a + 1..].iter().product())
                .collect();
            let mut value = fresh;
            // Weights (≥ 2 axes: [out, in, …]) from a new input into an old output: 0.
            if spec.shape.len() >= 2 {
                let old_out = &maps[0];
                let old_in: std::collections::HashSet<usize> = maps[1].iter().copied().collect();
                for &o in old_out {
                    for i in (0..spec.shape[1]).filter(|i| !old_in.contains(i)) {
                        let base = o * strides[0] + i * strides[1];
                        value[base..base + strides[1]].fill(0.0);
                    }
                }
            }
            let mut m = vec![0.0f32; new_len];
            let mut v = vec![0.0f32; new_len];
            let moment = |prefix: &str| {
                let key = format!("{prefix}{name}");
                match self.tensors.get(&key) {
                    Some((shape, v)) if shape == old_shape => Ok(v),
                    Some((shape, _)) => {
                        Err(format!("`{key}` has shape {shape:?}, not {old_shape:?}"))
                    }
                    None => Err(format!("no tensor `{key}`")),
                }
            };
            let (om, ov) = (moment(M_PREFIX)?, moment(V_PREFIX)?);
            let mut idx = vec![0usize; old_shape.len()];
            for flat in 0..old_v.len() {
                let mut r = flat;
                for a in (0..old_shape.len()).rev() {
                    idx[a] = r % old_shape[a];
                    r /= old_shape[a];
                }
                let at: usize = (0..idx.len()).map(|a| maps[a][idx[a]] * strides[a]).sum();
                value[at] = old_v[flat];
                m[at] = om[flat];
                v[at] = ov[flat];
            }
            put(&mut tensors, name.clone(), value);
            put(&mut tensors, format!("{M_PREFIX}{name}"), m);
            put(&mut tensors, format!("{V_PREFIX}{name}"), v);
        }
        Ok(Checkpoint {
            config: config.clone(),
            step: self.step,
            adam_t: self.adam_t,
            run_json: self.run_json.clone(),
            tensors,
        })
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

/// Where each old index of every axis of tensor `name` sits after growing `old` to
/// `new` ([`Checkpoint::grown`]), for the tensors growth may reshape; None for others.
fn grown_axes(name: &str, old: &ModelConfig, new: &ModelConfig) -> Option<Vec<Vec<usize>>> {
    use hdvpd_runtime::schema::{renderer_mlp, unet_block_channels, unet_conv, ENCODER_OUT};
    let prefix = |n: usize| (0..n).collect::<Vec<usize>>();
    // Old channels of concatenated segments, each segment at its new offset.
    let segments = |parts: &[(usize, usize)]| {
        let mut map = Vec::new();
        let mut at = 0;
        for &(o, n) in parts {
            map.extend(at..at + o);
            at += n;
        }
        map
    };
    let weight = |out: Vec<usize>, inp: Vec<usize>, taps: usize| {
        let mut v = vec![out, inp];
        if taps > 0 {
            v.extend([prefix(taps), prefix(taps)]);
        }
        v
    };
    let (oc, nc) = (old.encoder.channels, new.encoder.channels);
    let blocks = unet_block_channels(old);
    for (i, (block, _, cout)) in blocks.iter().enumerate() {
        // Input segments of the block's first conv: the previous block, and for
        // up1..up3 the skip connection after the upsampled path.
        let input: Vec<(usize, usize)> = match i {
            0 => vec![(3, 3)],
            1..=4 => vec![(oc[i - 1], nc[i - 1])],
            _ => vec![(oc[i - 1], nc[i - 1]), (oc[7 - i], nc[7 - i])],
        };
        for conv in 0..2 {
            let base = unet_conv(block, conv);
            let inp = if conv == 0 {
                segments(&input)
            } else {
                prefix(*cout)
            };
            if name == format!("{base}.weight") {
                return Some(weight(prefix(*cout), inp, 3));
            }
            if name == format!("{base}.bias") {
                return Some(vec![prefix(*cout)]);
            }
        }
    }
    let (ow, f1) = (old.renderer.mlp_width, old.feature_dim + 1);
    let nerf_in = {
        let (ok, nk) = (old.renderer.kernels.len(), new.renderer.kernels.len());
        segments(&[(ok * f1, nk * f1), (3, 3)])
    };
    let layers = [
        (
            format!("{ENCODER_OUT}.weight"),
            weight(prefix(old.feature_dim), prefix(oc[7]), 1),
        ),
        (format!("{ENCODER_OUT}.bias"), vec![prefix(old.feature_dim)]),
        (
            format!("{}.weight", renderer_mlp(0)),
            weight(prefix(ow), nerf_in, 0),
        ),
        (format!("{}.bias", renderer_mlp(0)), vec![prefix(ow)]),
        (
            format!("{}.weight", renderer_mlp(1)),
            weight(prefix(ow), prefix(ow), 0),
        ),
        (format!("{}.bias", renderer_mlp(1)), vec![prefix(ow)]),
        (
            format!("{}.weight", renderer_mlp(2)),
            weight(prefix(4), prefix(ow), 0),
        ),
        (format!("{}.bias", renderer_mlp(2)), vec![prefix(4)]),
    ];
    layers.into_iter().find(|(n, _)| n == name).map(|(_, m)| m)
}
