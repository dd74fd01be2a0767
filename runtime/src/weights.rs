//! Model weights: loaded from a memory-mapped safetensors file, validated against the
//! schema before anything runs, and unpacked once to f32.
//!
//! Why unpack: the whole paper-preset dynamics network is ~0.3 M parameters (1.2 MB
//! as f32) and stays in L2; the kernels are bound by activations, not weight traffic,
//! so reading f16 weights in place would add a conversion to every FMA for no
//! bandwidth gain. Measured figures are in docs/perf.md.

use std::collections::HashMap;
use std::path::Path;

use crate::config::{ModelConfig, FORMAT_VERSION, METADATA_CONFIG_KEY, METADATA_FORMAT_KEY};
use crate::error::WeightsError;
use crate::rng::SplitMix64;
use crate::schema::{schema, Init};
use crate::tensor_file::{self, read_f32, MappedFile, TensorData, TensorOut, PAD_PREFIX};

/// Storage precision of a weights file.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum StorageDtype {
    /// IEEE half precision (2 bytes per value); values are rounded to nearest even when saved.
    F16,
    /// IEEE single precision (4 bytes per value), exact.
    F32,
}

impl std::str::FromStr for StorageDtype {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "f16" => Ok(StorageDtype::F16),
            "f32" => Ok(StorageDtype::F32),
            o => Err(format!("unknown dtype `{o}` (expected f16 or f32)")),
        }
    }
}

/// Validated weights of a whole model, as f32, in file layout.
#[derive(Clone, Debug)]
pub struct Weights {
    config: ModelConfig,
    tensors: HashMap<String, Vec<f32>>,
    /// Extra metadata found in the file (trainer step, provenance), kept for reports.
    pub metadata: HashMap<String, String>,
}

impl Weights {
    /// Memory-maps `path`, checks it against the schema of the config in its metadata.
    pub fn load(path: &Path) -> Result<Self, WeightsError> {
        let file = MappedFile::open(path)?;
        Self::from_bytes(file.path(), file.bytes())
    }

    /// As [`Weights::load`], from bytes already in memory (`origin` names them in errors).
    pub fn from_bytes(origin: &str, bytes: &[u8]) -> Result<Self, WeightsError> {
        let (st, metadata) = tensor_file::parse_bytes(origin, bytes)?;
        let json =
            metadata
                .get(METADATA_CONFIG_KEY)
                .ok_or_else(|| WeightsError::MissingConfig {
                    path: origin.to_string(),
                    key: METADATA_CONFIG_KEY,
                })?;
        let config = ModelConfig::from_json(json).map_err(|source| WeightsError::Config {
            path: origin.to_string(),
            source,
        })?;
        let mut tensors = HashMap::new();
        for spec in schema(&config) {
            let (shape, values) = read_f32(&st, &spec.name)?;
            tensors.insert(
                spec.name.clone(),
                check(&spec.name, &spec.shape, shape, values)?,
            );
        }
        for name in st.names() {
            let name: &str = name;
            if !name.starts_with(PAD_PREFIX) && !tensors.contains_key(name) {
                return Err(WeightsError::UnexpectedTensor {
                    name: name.to_string(),
                    variant: config.dynamics.variant.name(),
                });
            }
        }
        Ok(Weights {
            config,
            tensors,
            metadata,
        })
    }

    /// Builds weights from named f32 tensors (trainer → exporter path), with the same
    /// validation as a file.
    pub fn from_tensors(
        config: ModelConfig,
        mut named: HashMap<String, (Vec<usize>, Vec<f32>)>,
    ) -> Result<Self, WeightsError> {
        config.validate().map_err(|source| WeightsError::Config {
            path: "<memory>".into(),
            source,
        })?;
        let mut tensors = HashMap::new();
        for spec in schema(&config) {
            let (shape, values) =
                named
                    .remove(&spec.name)
                    .ok_or_else(|| WeightsError::MissingTensor {
                        name: spec.name.clone(),
                    })?;
            tensors.insert(
                spec.name.clone(),
                check(&spec.name, &spec.shape, shape, values)?,
            );
        }
        if let Some(name) = named.keys().find(|n| !n.starts_with(PAD_PREFIX)) {
            return Err(WeightsError::UnexpectedTensor {
                name: name.clone(),
                variant: config.dynamics.variant.name(),
            });
        }
        Ok(Weights {
            config,
            tensors,
            metadata: HashMap::new(),
        })
    }

    /// Random initialization with the trainer's rules (each tensor's schema initializer), seeded.
    /// `zero_head: false` replaces the zero-initialized head with uniform values, so
    /// that tests and benchmarks see non-trivial displacements.
    pub fn init(config: &ModelConfig, seed: u64, zero_head: bool) -> Self {
        let mut tensors = HashMap::new();
        for spec in schema(config) {
            let mut rng = SplitMix64::derived(seed, &spec.name);
            let init = match spec.init {
                Init::Zeros if !zero_head && spec.name.starts_with(crate::schema::HEAD_LINEAR) => {
                    Init::Uniform {
                        fan_in: config.head_width(),
                    }
                }
                i => i,
            };
            let values = (0..spec.numel())
                .map(|_| match init {
                    Init::Uniform { fan_in } => {
                        let b = 1.0 / (fan_in as f64).sqrt();
                        ((rng.next_f64() * 2.0 - 1.0) * b) as f32
                    }
                    Init::Zeros => 0.0,
                    Init::Ones => 1.0,
                })
                .collect();
            tensors.insert(spec.name, values);
        }
        Weights {
            config: config.clone(),
            tensors,
            metadata: HashMap::new(),
        }
    }

    /// The model's config (from the file's metadata, or as given).
    pub fn config(&self) -> &ModelConfig {
        &self.config
    }

    /// A tensor by name (file layout). Panics on a name outside the schema, which
    /// validation rules out for every name the model uses.
    pub fn get(&self, name: &str) -> &[f32] {
        self.tensors
            .get(name)
            .unwrap_or_else(|| panic!("schema tensor `{name}` absent after validation"))
    }

    /// Rounds every tensor through f16, as storing and reloading an f16 file does.
    pub fn round_to_f16(&mut self) {
        for v in self.tensors.values_mut() {
            for x in v.iter_mut() {
                *x = half::f16::from_f32(*x).to_f32();
            }
        }
    }

    /// Writes an aligned safetensors file with the config in its metadata.
    pub fn save(
        &self,
        path: &Path,
        dtype: StorageDtype,
        extra_metadata: &HashMap<String, String>,
    ) -> Result<(), WeightsError> {
        let specs = schema(&self.config);
        let tensors: Vec<TensorOut> = specs
            .iter()
            .map(|s| {
                let d = self.get(&s.name);
                TensorOut {
                    name: s.name.clone(),
                    shape: s.shape.clone(),
                    data: match dtype {
                        StorageDtype::F16 => TensorData::F16(d),
                        StorageDtype::F32 => TensorData::F32(d),
                    },
                }
            })
            .collect();
        let mut meta = extra_metadata.clone();
        meta.insert(METADATA_CONFIG_KEY.into(), self.config.to_json());
        meta.insert(METADATA_FORMAT_KEY.into(), FORMAT_VERSION.into());
        tensor_file::write_tensors(path, &tensors, &meta)
    }
}

fn check(
    name: &str,
    expected: &[usize],
    shape: Vec<usize>,
    values: Vec<f32>,
) -> Result<Vec<f32>, WeightsError> {
    if shape != expected {
        return Err(WeightsError::Shape {
            name: name.to_string(),
            expected: expected.to_vec(),
            found: shape,
        });
    }
    if let Some(index) = values.iter().position(|v| !v.is_finite()) {
        return Err(WeightsError::NonFinite {
            name: name.to_string(),
            index,
        });
    }
    Ok(values)
}
