//! Typed errors of the episode reader. Every message names the file it is about.

use thiserror::Error;

#[derive(Debug, Error)]
pub enum DataError {
    #[error("cannot read {path}: {reason}")]
    Io { path: String, reason: String },
    #[error("{path}: not a valid safetensors file ({reason})")]
    Corrupt { path: String, reason: String },
    #[error("{path}: required tensor `{name}` is missing")]
    MissingTensor { path: String, name: &'static str },
    #[error("{path}: tensor `{name}` has dtype {found}, expected {expected}")]
    Dtype {
        path: String,
        name: String,
        found: String,
        expected: &'static str,
    },
    #[error("{path}: tensor `{name}` has shape {found:?}, expected {expected}")]
    Shape {
        path: String,
        name: String,
        found: Vec<usize>,
        expected: String,
    },
    #[error("{path}: episode metadata: {reason}")]
    Metadata { path: String, reason: String },
    #[error("{path}: tensor `{name}` holds a non-finite value at element {index}")]
    NonFinite {
        path: String,
        name: String,
        index: usize,
    },
    #[error("{path}: tensor `{name}`: {reason}")]
    Invalid {
        path: String,
        name: String,
        reason: String,
    },
    #[error("{path}: manifest: {reason}")]
    Manifest { path: String, reason: String },
    #[error("{what} {index} out of range (have {len})")]
    OutOfRange {
        what: &'static str,
        index: usize,
        len: usize,
    },
    #[error("snippets: {0}")]
    Snippet(String),
}

pub type Result<T, E = DataError> = std::result::Result<T, E>;
