//! Typed errors of the runtime. Binaries print them as one line.

use thiserror::Error;

pub use hdvpd_format::error::{ConfigError, WeightsError};

/// Problems with the inputs of a call (never a panic).
#[derive(Debug, Error)]
#[non_exhaustive]
pub enum InputError {
    /// More particles than the stage was sized for at construction.
    #[error("{what}: {count} particles exceed the runtime's capacity of {capacity}")]
    OverCapacity {
        /// The stage or input refused (e.g. `particle state`).
        what: &'static str,
        /// The particles given.
        count: usize,
        /// The most particles the stage takes.
        capacity: usize,
    },
    /// Fewer particles (or iterations) than the call needs.
    #[error("{what}: need at least {min} particles, got {count}")]
    TooFew {
        /// The stage or input refused.
        what: &'static str,
        /// The count given.
        count: usize,
        /// The least count accepted.
        min: usize,
    },
    /// A slice has the wrong length.
    #[error("{what}: length {found}, expected {expected}")]
    Length {
        /// The input's name (e.g. `x_prev`).
        what: &'static str,
        /// The length required.
        expected: usize,
        /// The length given.
        found: usize,
    },
    /// A position or feature is NaN or infinite.
    #[error("{what}: non-finite value at particle {index}")]
    NonFinite {
        /// The input's name.
        what: &'static str,
        /// The index of the first particle (or point) with a non-finite value.
        index: usize,
    },
    /// A finite coordinate exceeds [`crate::limits::MAX_ABS_COORDINATE`] in magnitude.
    #[error("{what}: point {index} has coordinate {value:e} m, beyond the limit of ±{bound:e} m")]
    OutOfRange {
        /// The input's name.
        what: &'static str,
        /// The index of the first point out of range.
        index: usize,
        /// The offending coordinate, in metres.
        value: f32,
        /// The largest magnitude allowed, in metres.
        bound: f32,
    },
    /// A finite feature exceeds [`crate::limits::MAX_ABS_FEATURE`] in magnitude.
    #[error("{what}: particle {index} has feature {value:e}, beyond the limit of ±{bound:e}")]
    FeatureOutOfRange {
        /// The input's name.
        what: &'static str,
        /// The index of the first particle with a feature out of range.
        index: usize,
        /// The offending feature value.
        value: f32,
        /// The largest magnitude allowed.
        bound: f32,
    },
    /// An index (an anchor or a selected particle) is not below the number of points.
    #[error("{what}: index {index} out of range for {count} points")]
    IndexOutOfRange {
        /// The index list's name (e.g. an anchor set's label).
        what: &'static str,
        /// The offending index.
        index: usize,
        /// The number of points the indices refer to.
        count: usize,
    },
    /// An index appears twice in a list that must not repeat.
    #[error("{what}: index {index} repeated (anchors are sampled without replacement)")]
    DuplicateIndex {
        /// The index list's name.
        what: &'static str,
        /// The repeated index.
        index: usize,
    },
    /// Any other invalid input; holds the explanation.
    #[error("{0}")]
    Other(String),
    /// A size exceeds its documented maximum in [`crate::limits`].
    #[error("{what} {value} exceeds the limit of {max} (runtime/src/limits.rs)")]
    TooLarge {
        /// The quantity's name.
        what: &'static str,
        /// The value given.
        value: usize,
        /// The largest value allowed.
        max: usize,
    },
    /// The buffers a construction would allocate exceed the memory limit
    /// ([`crate::limits::memory_limit`]).
    #[error("{what} would need about {:.0} MiB, more than the memory limit of {:.0} MiB (set HDVPD_MEMORY_LIMIT to change it)", .needed / 1048576.0, *.limit as f64 / 1048576.0)]
    Memory {
        /// What was being sized.
        what: &'static str,
        /// The estimated allocation, in bytes.
        needed: f64,
        /// The memory limit, in bytes.
        limit: u64,
    },
    /// An image buffer's element count does not match the camera's size.
    #[error(
        "camera {camera}: {what} has {found} elements, expected {expected} for {height}×{width}"
    )]
    ImageSize {
        /// The camera's index in the observation.
        camera: usize,
        /// The buffer's name (e.g. `depth image`).
        what: &'static str,
        /// The camera's image height, in pixels.
        height: usize,
        /// The camera's image width, in pixels.
        width: usize,
        /// The element count required.
        expected: usize,
        /// The element count given.
        found: usize,
    },
    /// An image side is not a multiple of `multiple` (8: the U-Net pools three times).
    #[error("camera {camera}: image {height}×{width} is not divisible by {multiple} (the U-Net pools three times)")]
    ImageNotDivisible {
        /// The camera's index in the observation.
        camera: usize,
        /// The image height, in pixels.
        height: usize,
        /// The image width, in pixels.
        width: usize,
        /// The multiple both sides must be.
        multiple: usize,
    },
    /// An image is larger than the encoder was sized for at construction.
    #[error("camera {camera}: image {height}×{width} exceeds the capacity {max_height}×{max_width} set at construction")]
    ImageTooLarge {
        /// The camera's index in the observation.
        camera: usize,
        /// The image height, in pixels.
        height: usize,
        /// The image width, in pixels.
        width: usize,
        /// The largest height accepted, in pixels.
        max_height: usize,
        /// The largest width accepted, in pixels.
        max_width: usize,
    },
    /// A camera's intrinsics are malformed, non-finite or have a focal length ≤ 0.
    #[error("camera {camera}: invalid intrinsics ({reason})")]
    Intrinsics {
        /// The camera's index in the observation.
        camera: usize,
        /// What is wrong with them.
        reason: String,
    },
    /// A camera-to-world matrix is not a finite rigid transform.
    #[error("camera {camera}: camera-to-world matrix is not a rigid transform ({reason})")]
    NonRigidPose {
        /// The camera's index in the observation.
        camera: usize,
        /// What is wrong with it.
        reason: String,
    },
    /// A camera's depth image has no usable pixel.
    #[error(
        "camera {camera}: no valid depth (every pixel is 0, non-finite or beyond {max_depth} m)"
    )]
    NoValidDepth {
        /// The camera's index in the observation.
        camera: usize,
        /// The largest depth accepted, in metres.
        max_depth: f32,
    },
    /// No back-projected depth pixel of any camera falls inside the workspace box.
    #[error("no valid point inside the workspace box from any camera; cannot make particles")]
    NoPointsInWorkspace,
    /// An observation has no camera or more cameras than allowed.
    #[error("{what}: {found} cameras, expected 1..={max}")]
    CameraCount {
        /// The stage or input refused.
        what: &'static str,
        /// The cameras given.
        found: usize,
        /// The most cameras accepted.
        max: usize,
    },
    /// The renderer's occupancy grid over the particles' bounding box would need more
    /// cells than it was sized for.
    #[error("{what}: occupancy grid of {cells} cells over the particles' bounding box exceeds the capacity of {capacity} cells (particles spread over {extent_m:?} m)")]
    GridTooLarge {
        /// The stage refused.
        what: &'static str,
        /// The cells the grid would need (`usize::MAX` on overflow).
        cells: usize,
        /// The most cells the grid holds.
        capacity: usize,
        /// The grid's extent along x, y and z, in metres.
        extent_m: [f32; 3],
    },
}

/// Any error of the runtime.
#[derive(Debug, Error)]
#[non_exhaustive]
pub enum Error {
    /// An invalid model config.
    #[error(transparent)]
    Config(#[from] ConfigError),
    /// A bad weights or checkpoint file.
    #[error(transparent)]
    Weights(#[from] WeightsError),
    /// Invalid inputs to a call.
    #[error(transparent)]
    Input(#[from] InputError),
    /// Writing an output file (an image, an observation) failed.
    #[error("writing {path}: {reason}")]
    Output {
        /// The file's path.
        path: String,
        /// What went wrong.
        reason: String,
    },
    /// Reading an input file (an image, `cameras.json`) failed.
    #[error("reading {path}: {reason}")]
    Read {
        /// The file's path.
        path: String,
        /// What went wrong.
        reason: String,
    },
    /// The request needs something this machine or model lacks (e.g. AMX for bf16
    /// matmuls); holds the explanation.
    #[error("{0}")]
    Unsupported(String),
    /// The thread pool could not be created or its workers pinned.
    #[error(transparent)]
    Pool(#[from] crate::parallel::PoolError),
}

/// A result whose error defaults to [`Error`](enum@Error).
pub type Result<T, E = Error> = std::result::Result<T, E>;
