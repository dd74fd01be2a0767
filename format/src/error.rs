//! Typed errors of the file formats (weights, checkpoints, state and episode files).

use thiserror::Error;

/// Problems with a model config (its JSON or its values).
#[derive(Debug, Error)]
#[non_exhaustive]
pub enum ConfigError {
    /// The config is not valid JSON or does not match the config's fields; holds the
    /// parser's message.
    #[error("config JSON: {0}")]
    Json(String),
    /// A config value is out of range or inconsistent (an unknown variant or preset
    /// name, a bad size); holds the explanation.
    #[error("config: {0}")]
    Invalid(String),
}

/// Problems with a weights or checkpoint file.
#[derive(Debug, Error)]
#[non_exhaustive]
pub enum WeightsError {
    /// The file could not be opened or memory-mapped.
    #[error("cannot open {path}: {source}")]
    Io {
        /// The file's path.
        path: String,
        /// The I/O error.
        #[source]
        source: std::io::Error,
    },
    /// The file is not a regular file or its safetensors header or data are malformed.
    #[error("{path}: not a valid safetensors file ({reason})")]
    Corrupt {
        /// The file's path.
        path: String,
        /// What is wrong with it.
        reason: String,
    },
    /// The safetensors metadata has no model config, so the file is not an hdvpd
    /// weights file.
    #[error("{path}: no `{key}` in the safetensors metadata; not an hdvpd weights file")]
    MissingConfig {
        /// The file's path.
        path: String,
        /// The metadata key that holds the config.
        key: &'static str,
    },
    /// The config in the metadata (or the one given with the tensors) is invalid.
    #[error("{path}: {source}")]
    Config {
        /// The file's path, or `<memory>` for tensors built in memory.
        path: String,
        /// What is wrong with the config.
        #[source]
        source: ConfigError,
    },
    /// A tensor the config's schema needs is absent.
    #[error("tensor `{name}` is missing")]
    MissingTensor {
        /// The tensor's name.
        name: String,
    },
    /// The file (or the tensors given) holds a tensor the config's schema does not have.
    #[error("tensor `{name}` is not part of the {variant} schema")]
    UnexpectedTensor {
        /// The tensor's name.
        name: String,
        /// The dynamics variant of the config (e.g. `interlacer`).
        variant: &'static str,
    },
    /// A tensor's shape differs from the schema's.
    #[error("tensor `{name}` has shape {found:?}, expected {expected:?}")]
    Shape {
        /// The tensor's name.
        name: String,
        /// The shape the schema requires.
        expected: Vec<usize>,
        /// The shape in the file.
        found: Vec<usize>,
    },
    /// A tensor is stored in a dtype other than F16 or F32.
    #[error("tensor `{name}` has dtype {found}, expected F16 or F32")]
    Dtype {
        /// The tensor's name.
        name: String,
        /// The dtype found, as safetensors names it.
        found: String,
    },
    /// A tensor holds a NaN or infinity.
    #[error("tensor `{name}` holds a non-finite value at element {index}")]
    NonFinite {
        /// The tensor's name.
        name: String,
        /// The index of the first non-finite element in the flattened tensor.
        index: usize,
    },
    /// Serializing or writing a safetensors file failed.
    #[error("writing {path}: {reason}")]
    Write {
        /// The file's path.
        path: String,
        /// What went wrong.
        reason: String,
    },
}
