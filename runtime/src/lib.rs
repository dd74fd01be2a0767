//! hdvpd-runtime: the HD-VPD world model for robot control loops.
//!
//! Pipeline: observations → particles (encoder) → dynamics (Interlacer) → images
//! (renderer); [`Pipeline`] runs the three over one thread pool. Weights are memory-mapped and validated up front, every buffer is
//! sized at construction for a fixed particle capacity, and a step makes no heap
//! allocation after warm-up.
//!
//! Kernels: every stage runs the [`kernels::KernelChoice`] that was active on the
//! thread that created it (by default the fastest kernels the CPU has); there is no
//! process-wide switch.
//!
//! Feature `dev-tools` (off by default): the f64 reference implementation
//! (`reference`), synthetic scenes and views (`synthetic`, `encode::synthetic`) and the
//! benchmark helpers (`encode::bench`, `render::bench`), which the tests, benchmarks,
//! the CLI and the C ABI's demo functions use. A robot's crate needs none of them.

#![deny(missing_docs)]
// Index loops mirror the formulas of docs/model.md in kernels and the f64 reference.
#![allow(clippy::needless_range_loop)]

pub(crate) mod aligned;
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
// The dev tools (feature `dev-tools`): the f64 reference, synthetic scenes, bench
// helpers. Not part of the embedding API; the planner's warm-up uses one synthetic
// scene internally.
#[cfg(any(test, feature = "dev-tools"))]
pub mod reference;
pub mod render;
pub mod rng;
pub mod schema;
pub mod scratch;
#[cfg(feature = "dev-tools")]
pub mod synthetic;
#[cfg(not(feature = "dev-tools"))]
#[allow(dead_code)]
pub(crate) mod synthetic;
pub mod tensor_file;
pub mod weights;

pub use config::{ModelConfig, Preset, Variant};
pub use dynamics::{AnchorChoice, Dynamics, Skeleton, StepInput};
pub use error::{Error, InputError, Result, WeightsError};
pub use pipeline::{Pipeline, PipelineOptions};
pub use weights::{StorageDtype, Weights};
