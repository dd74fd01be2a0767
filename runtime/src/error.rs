//! Typed errors of the runtime. Binaries print them as one line.

use thiserror::Error;

#[derive(Debug, Error)]
#[non_exhaustive]
pub enum ConfigError {
    #[error("config JSON: {0}")]
    Json(String),
    #[error("config: {0}")]
    Invalid(String),
}

/// Problems with a weights or checkpoint file.
#[derive(Debug, Error)]
#[non_exhaustive]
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
#[non_exhaustive]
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
    #[error("{what}: point {index} has coordinate {value:e} m, beyond the limit of ±{bound:e} m")]
    OutOfRange {
        what: &'static str,
        index: usize,
        value: f32,
        bound: f32,
    },
    #[error("{what}: particle {index} has feature {value:e}, beyond the limit of ±{bound:e}")]
    FeatureOutOfRange {
        what: &'static str,
        index: usize,
        value: f32,
        bound: f32,
    },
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
    #[error("{what} {value} exceeds the limit of {max} (runtime/src/limits.rs)")]
    TooLarge {
        what: &'static str,
        value: usize,
        max: usize,
    },
    #[error("{what} would need about {:.0} MiB, more than the memory limit of {:.0} MiB (set HDVPD_MEMORY_LIMIT to change it)", .needed / 1048576.0, *.limit as f64 / 1048576.0)]
    Memory {
        what: &'static str,
        needed: f64,
        limit: u64,
    },
    #[error(
        "camera {camera}: {what} has {found} elements, expected {expected} for {height}×{width}"
    )]
    ImageSize {
        camera: usize,
        what: &'static str,
        height: usize,
        width: usize,
        expected: usize,
        found: usize,
    },
    #[error("camera {camera}: image {height}×{width} is not divisible by {multiple} (the U-Net pools three times)")]
    ImageNotDivisible {
        camera: usize,
        height: usize,
        width: usize,
        multiple: usize,
    },
    #[error("camera {camera}: image {height}×{width} exceeds the capacity {max_height}×{max_width} set at construction")]
    ImageTooLarge {
        camera: usize,
        height: usize,
        width: usize,
        max_height: usize,
        max_width: usize,
    },
    #[error("camera {camera}: invalid intrinsics ({reason})")]
    Intrinsics { camera: usize, reason: String },
    #[error("camera {camera}: camera-to-world matrix is not a rigid transform ({reason})")]
    NonRigidPose { camera: usize, reason: String },
    #[error(
        "camera {camera}: no valid depth (every pixel is 0, non-finite or beyond {max_depth} m)"
    )]
    NoValidDepth { camera: usize, max_depth: f32 },
    #[error("no valid point inside the workspace box from any camera; cannot make particles")]
    NoPointsInWorkspace,
    #[error("{what}: {found} cameras, expected 1..={max}")]
    CameraCount {
        what: &'static str,
        found: usize,
        max: usize,
    },
    #[error("{what}: occupancy grid of {cells} cells over the particles' bounding box exceeds the capacity of {capacity} cells (particles spread over {extent_m:?} m)")]
    GridTooLarge {
        what: &'static str,
        cells: usize,
        capacity: usize,
        extent_m: [f32; 3],
    },
}

#[derive(Debug, Error)]
#[non_exhaustive]
pub enum Error {
    #[error(transparent)]
    Config(#[from] ConfigError),
    #[error(transparent)]
    Weights(#[from] WeightsError),
    #[error(transparent)]
    Input(#[from] InputError),
    #[error("writing {path}: {reason}")]
    Output { path: String, reason: String },
    #[error("reading {path}: {reason}")]
    Read { path: String, reason: String },
    #[error("{0}")]
    Unsupported(String),
    #[error(transparent)]
    Pool(#[from] crate::parallel::PoolError),
}

pub type Result<T, E = Error> = std::result::Result<T, E>;
