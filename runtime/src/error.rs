//! Typed errors of the runtime. Binaries print them as one line.

use thiserror::Error;

#[derive(Debug, Error)]
pub enum ConfigError {
    #[error("config JSON: {0}")]
    Json(String),
    #[error("config: {0}")]
    Invalid(String),
}

/// Problems with a weights or checkpoint file.
#[derive(Debug, Error)]
pub enum WeightsError {
    #[error("cannot open {path}: {source}")]
    Io {
        path: String,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: not a valid safetensors file ({reason})")]
    Corrupt { path: String, reason: String },
    #[error("{path}: no `{key}` in the safetensors metadata; not an hdvpd weights file")]
    MissingConfig { path: String, key: &'static str },
    #[error("{path}: {source}")]
    Config {
        path: String,
        #[source]
        source: ConfigError,
    },
    #[error("tensor `{name}` is missing")]
    MissingTensor { name: String },
    #[error("tensor `{name}` is not part of the {variant} schema")]
    UnexpectedTensor { name: String, variant: &'static str },
    #[error("tensor `{name}` has shape {found:?}, expected {expected:?}")]
    Shape {
        name: String,
        expected: Vec<usize>,
        found: Vec<usize>,
    },
    #[error("tensor `{name}` has dtype {found}, expected F16 or F32")]
    Dtype { name: String, found: String },
    #[error("tensor `{name}` holds a non-finite value at element {index}")]
    NonFinite { name: String, index: usize },
    #[error("writing {path}: {reason}")]
    Write { path: String, reason: String },
}

/// Problems with the inputs of a call (never a panic).
#[derive(Debug, Error)]
pub enum InputError {
    #[error("{what}: {count} particles exceed the runtime's capacity of {capacity}")]
    OverCapacity {
        what: &'static str,
        count: usize,
        capacity: usize,
    },
    #[error("{what}: need at least {min} particles, got {count}")]
    TooFew {
        what: &'static str,
        count: usize,
        min: usize,
    },
    #[error("{what}: length {found}, expected {expected}")]
    Length {
        what: &'static str,
        expected: usize,
        found: usize,
    },
    #[error("{what}: non-finite value at particle {index}")]
    NonFinite { what: &'static str, index: usize },
    #[error("{what}: index {index} out of range for {count} points")]
    IndexOutOfRange {
        what: &'static str,
        index: usize,
        count: usize,
    },
    #[error("{what}: index {index} repeated (anchors are sampled without replacement)")]
    DuplicateIndex { what: &'static str, index: usize },
    #[error("{0}")]
    Other(String),
}

#[derive(Debug, Error)]
pub enum Error {
    #[error(transparent)]
    Config(#[from] ConfigError),
    #[error(transparent)]
    Weights(#[from] WeightsError),
    #[error(transparent)]
    Input(#[from] InputError),
}

pub type Result<T, E = Error> = std::result::Result<T, E>;
