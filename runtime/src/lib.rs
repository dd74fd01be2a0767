//! hdvpd-runtime: the HD-VPD world model for robot control loops.
//!
//! Pipeline: observations → particles (encoder) → dynamics (Interlacer) → images
//! (renderer); [`Pipeline`] runs the three over one thread pool. Weights are memory-mapped and validated up front, every buffer is
//! sized at construction for a fixed particle capacity, and a step makes no heap
//! allocation after warm-up.

// Index loops mirror the formulas of docs/model.md in kernels and the f64 reference.
#![allow(clippy::needless_range_loop)]

pub mod aligned;
pub mod atomic_file;
pub mod config;
pub mod dynamics;
pub mod encode;
pub mod error;
pub mod kernels;
pub mod limits;
pub mod measure;
pub mod metrics;
pub mod neighbors;
pub mod parallel;
pub mod pipeline;
pub mod plan;
pub mod reference;
pub mod render;
pub mod rng;
pub mod schema;
pub mod scratch;
pub mod synthetic;
pub mod tensor_file;
pub mod weights;

pub use config::{ModelConfig, Preset, Variant};
pub use dynamics::{AnchorChoice, Dynamics, Skeleton, StepInput};
pub use error::{Error, InputError, Result, WeightsError};
pub use pipeline::{Pipeline, PipelineOptions};
pub use weights::{StorageDtype, Weights};
