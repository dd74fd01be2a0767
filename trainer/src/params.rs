//! The trainable parameters: one candle `Var` per schema tensor, named as in
//! `hdvpd_runtime::schema`, initialized by the runtime's seeded rules so that trainer
//! and runtime start from the same numbers.

use std::collections::HashMap;

use candle_core::{DType, Device, Tensor, Var};
use hdvpd_runtime::schema::schema;
use hdvpd_runtime::{ModelConfig, Weights};

use crate::error::{Result, TrainError};

/// Whether two configs describe the same parameters, differing at most in the
/// dynamics' graph (`dynamics.kinematic_neighbors`, which adds edges, not weights) and
/// the particle count (the state's size, not the weights').
pub fn same_parameters(a: &ModelConfig, b: &ModelConfig) -> bool {
    let mut b = b.clone();
    b.dynamics.kinematic_neighbors = a.dynamics.kinematic_neighbors;
    b.particles = a.particles;
    *a == b
}

/// Named tensors as (shape, values), the form `Weights::from_tensors` takes.
pub type NamedTensors = HashMap<String, (Vec<usize>, Vec<f32>)>;

pub struct Params {
    config: ModelConfig,
    /// Schema order; the optimizer and checkpoints walk this list.
    names: Vec<String>,
    vars: HashMap<String, Var>,
    dtype: DType,
}

impl Params {
    /// Parameters initialized from validated weights, in `dtype` (F32 to train, F64 for
    /// gradient checks).
    pub fn from_weights(w: &Weights, dtype: DType) -> Result<Self> {
        let config = w.config().clone();
        let mut names = Vec::new();
        let mut vars = HashMap::new();
        for spec in schema(&config) {
            let t = Tensor::from_slice(w.get(&spec.name), spec.shape.as_slice(), &Device::Cpu)?
                .to_dtype(dtype)?;
            vars.insert(spec.name.clone(), Var::from_tensor(&t)?);
            names.push(spec.name);
        }
        Ok(Params {
            config,
            names,
            vars,
            dtype,
        })
    }

    /// Takes `config`'s dynamics graph (docs/model.md §4.3 "kinematic neighbours") and
    /// particle count where it describes the same parameters as this one's: training on
    /// from a checkpoint with another graph or density over the same weights.
    pub fn adopt_graph(&mut self, config: &ModelConfig) -> Result<()> {
        if !same_parameters(&self.config, config) {
            return Err(TrainError::RunConfig(
                "the new config's parameters differ from these, not only its graph".into(),
            ));
        }
        config.validate()?;
        self.config = config.clone();
        Ok(())
    }

    /// Fresh parameters (schema init rules, seeded). `zero_head` as in
    /// [`Weights::init`]: true for training, false where tests need a live head.
    pub fn init(config: &ModelConfig, seed: u64, zero_head: bool, dtype: DType) -> Result<Self> {
        config.validate()?;
        Self::from_weights(&Weights::init(config, seed, zero_head), dtype)
    }

    /// Training start: the schema's init, except that the U-Net's convolutions use He
    /// initialization (weights U(±√(6/fan_in)), i.e. the schema's bound ×√6; biases 0).
    /// With the PyTorch default and no normalization layers, 17 ReLU convolutions shrink
    /// the per-pixel signal until every pixel gets nearly the same feature, and the
    /// renderer can only learn the mean colour (measured: the overfit test plateaus).
    pub fn init_for_training(config: &ModelConfig, seed: u64, dtype: DType) -> Result<Self> {
        let p = Self::init(config, seed, true, dtype)?;
        p.he_init_encoder()?;
        Ok(p)
    }

    /// Rescales the U-Net's schema init to He init in place (see `init_for_training`).
    pub fn he_init_encoder(&self) -> Result<()> {
        for n in self.names.clone() {
            if !n.starts_with("encoder.") {
                continue;
            }
            let v = &self.vars[&n];
            let t = if n.ends_with(".bias") {
                v.as_tensor().zeros_like()?
            } else {
                (v.as_tensor() * 6f64.sqrt())?
            };
            v.set(&t)?;
        }
        Ok(())
    }

    pub fn config(&self) -> &ModelConfig {
        &self.config
    }

    pub fn dtype(&self) -> DType {
        self.dtype
    }

    pub fn names(&self) -> &[String] {
        &self.names
    }

    pub fn var(&self, name: &str) -> Result<&Var> {
        self.vars.get(name).ok_or_else(|| {
            TrainError::RunConfig(format!("parameter `{name}` is not in the schema"))
        })
    }

    /// The tensor of parameter `name` (a schema name), as used in a forward pass.
    pub fn get(&self, name: &str) -> candle_core::Result<&Tensor> {
        self.vars
            .get(name)
            .map(|v| v.as_tensor())
            .ok_or_else(|| candle_core::Error::Msg(format!("no parameter `{name}`")))
    }

    /// Named f32 copies, for checkpoints and export.
    pub fn to_named_f32(&self) -> Result<NamedTensors> {
        let mut out = HashMap::new();
        for n in &self.names {
            let t = self.vars[n].as_tensor();
            let v = t.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?;
            out.insert(n.clone(), (t.dims().to_vec(), v));
        }
        Ok(out)
    }

    /// Validated weights (the runtime's view) of the current values.
    pub fn to_weights(&self) -> Result<Weights> {
        Ok(Weights::from_tensors(
            self.config.clone(),
            self.to_named_f32()?,
        )?)
    }
}
