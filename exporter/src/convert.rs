//! `hdvpd-export convert`: a trainer checkpoint (f32 parameters + AdamW moments +
//! metadata) → runtime weights (f16 or f32), validated against the schema of the
//! config in the checkpoint, with a per-tensor conversion-error report.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use hdvpd_runtime::config::METADATA_CONFIG_KEY;
use hdvpd_runtime::schema::schema;
use hdvpd_runtime::tensor_file::{read_f32, MappedFile, PAD_PREFIX};
use hdvpd_runtime::{ModelConfig, StorageDtype, Weights, WeightsError};

/// Tensors whose names start with this are optimizer state, not weights.
pub const OPTIMIZER_PREFIX: &str = "adam.";
/// Metadata keys carried over from the checkpoint into the weights file.
pub const CARRIED_METADATA: [&str; 2] = ["hdvpd_step", "hdvpd_run"];

#[derive(Debug, thiserror::Error)]
pub enum ConvertError {
    #[error(transparent)]
    Weights(#[from] WeightsError),
    #[error("{path}: {source}")]
    Config {
        path: String,
        #[source]
        source: hdvpd_runtime::error::ConfigError,
    },
}

/// One row of the report.
#[derive(Clone, Debug)]
pub struct TensorReport {
    pub name: String,
    pub params: usize,
    pub bytes: usize,
    /// max |stored − checkpoint| after reloading the written file.
    pub max_error: f32,
    pub rms_error: f32,
}

#[derive(Clone, Debug)]
pub struct ConvertReport {
    pub tensors: Vec<TensorReport>,
    pub step: Option<String>,
    pub config: ModelConfig,
}

impl ConvertReport {
    pub fn params(&self) -> usize {
        self.tensors.iter().map(|t| t.params).sum()
    }
    pub fn bytes(&self) -> usize {
        self.tensors.iter().map(|t| t.bytes).sum()
    }
    pub fn max_error(&self) -> f32 {
        self.tensors.iter().map(|t| t.max_error).fold(0.0, f32::max)
    }

    /// A plain-text table, one line per tensor plus totals.
    pub fn table(&self) -> String {
        let mut s = format!(
            "{:<52} {:>9} {:>10} {:>10} {:>10}\n",
            "tensor", "params", "bytes", "max err", "rms err"
        );
        for t in &self.tensors {
            s += &format!(
                "{:<52} {:>9} {:>10} {:>10.3e} {:>10.3e}\n",
                t.name, t.params, t.bytes, t.max_error, t.rms_error
            );
        }
        s += &format!(
            "{} tensors, {} parameters, {} bytes of tensor data, max error {:.3e} ({} variant, step {})\n",
            self.tensors.len(),
            self.params(),
            self.bytes(),
            self.max_error(),
            self.config.dynamics.variant.name(),
            self.step.as_deref().unwrap_or("?")
        );
        s
    }
}

/// Reads a checkpoint's config and weight tensors (optimizer state dropped).
pub fn read_checkpoint(path: &Path) -> Result<(Weights, HashMap<String, String>), ConvertError> {
    let file = MappedFile::open(path)?;
    let (st, meta) = file.parse()?;
    let origin = path.display().to_string();
    let json = meta
        .get(METADATA_CONFIG_KEY)
        .ok_or(WeightsError::MissingConfig {
            path: origin.clone(),
            key: METADATA_CONFIG_KEY,
        })?;
    let config = ModelConfig::from_json(json).map_err(|source| ConvertError::Config {
        path: origin,
        source,
    })?;
    let mut named = HashMap::new();
    for name in st.names() {
        if name.starts_with(PAD_PREFIX) || name.starts_with(OPTIMIZER_PREFIX) {
            continue;
        }
        named.insert(name.to_string(), read_f32(&st, name)?);
    }
    Ok((Weights::from_tensors(config, named)?, meta))
}

/// Converts `checkpoint` to a weights file at `out` in `dtype`, then reloads the file
/// and measures the conversion error of every tensor.
pub fn convert(
    checkpoint: &Path,
    out: &Path,
    dtype: StorageDtype,
) -> Result<ConvertReport, ConvertError> {
    let (weights, meta) = read_checkpoint(checkpoint)?;
    let mut extra = HashMap::new();
    for k in CARRIED_METADATA {
        if let Some(v) = meta.get(k) {
            extra.insert(k.to_string(), v.clone());
        }
    }
    extra.insert("hdvpd_source".into(), checkpoint.display().to_string());
    weights.save(out, dtype, &extra)?;
    let stored = Weights::load(out)?;
    let elem = match dtype {
        StorageDtype::F16 => 2,
        StorageDtype::F32 => 4,
    };
    let tensors = schema(weights.config())
        .iter()
        .map(|spec| {
            let (a, b) = (weights.get(&spec.name), stored.get(&spec.name));
            let (mut max, mut sq) = (0f32, 0f64);
            for (x, y) in a.iter().zip(b) {
                let e = (x - y).abs();
                max = max.max(e);
                sq += (e as f64).powi(2);
            }
            TensorReport {
                name: spec.name.clone(),
                params: a.len(),
                bytes: a.len() * elem,
                max_error: max,
                rms_error: (sq / a.len().max(1) as f64).sqrt() as f32,
            }
        })
        .collect();
    Ok(ConvertReport {
        tensors,
        step: meta.get("hdvpd_step").cloned(),
        config: weights.config().clone(),
    })
}

/// Arguments of the `convert` subcommand.
#[derive(clap::Args, Debug)]
pub struct ConvertArgs {
    /// Trainer checkpoint (.safetensors).
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// Output weights file, e.g. weights/NAME.safetensors.
    #[arg(short = 'o', long = "output")]
    pub output: PathBuf,
    /// Storage precision: f16 or f32.
    #[arg(long, default_value = "f16")]
    pub dtype: String,
}

/// Runs the subcommand: converts and prints the report.
pub fn run(args: &ConvertArgs) -> Result<(), String> {
    let dtype: StorageDtype = args.dtype.parse()?;
    let report = convert(&args.checkpoint, &args.output, dtype).map_err(|e| e.to_string())?;
    print!("{}", report.table());
    println!("wrote {}", args.output.display());
    Ok(())
}
