//! hdvpd-runtime: the HD-VPD world model for robot control loops.
//!
//! Pipeline: observations → particles (encoder) → dynamics (Interlacer) → images
//! (renderer); [`Pipeline`] runs the three over one thread pool. Weights are memory-mapped and validated up front, every buffer is
//! sized at construction for a fixed particle capacity, and a step makes no heap
//! allocation after warm-up.
//!
//! Kernels: every stage runs the [`KernelChoice`] that was active on the
//! thread that created it (by default the fastest kernels the CPU has); there is no
//! process-wide switch.
//!
//! Feature `dev-tools` (off by default): the f64 reference implementation
//! (`reference`), synthetic scenes and views (`synthetic`, `encode::synthetic`) and the
//! benchmark helpers (`encode::bench`, `render::bench`), which the tests, benchmarks,
//! the CLI and the C ABI's demo functions use. A robot's crate needs none of them.
//!
//! Feature `internals` (off by default): the building blocks the workspace's own
//! trainer, exporter, CLI, C ABI and probes use — kernels, the thread pool's tiled
//! helpers, neighbour search, the tensor schema and file formats, the stages'
//! submodules. Without it the public surface is the embedding API: [`Pipeline`], the
//! stages ([`encode::Encoder`], [`Dynamics`], [`render::Renderer`], [`plan::Planner`]),
//! their inputs and outputs, [`metrics`], [`limits`], [`config`] and the errors. No
//! stability promise is made for what `internals` exposes.

#![deny(missing_docs)]
// Index loops mirror the formulas of docs/model.md in kernels and the f64 reference.
#![allow(clippy::needless_range_loop)]

/// Declares a module that is public with feature `internals` (the workspace's own
/// trainer, exporter, CLI, C ABI and probes build on the kernels, the thread pool's
/// tiled helpers, the schema and the file formats) and crate-private without it, so a
/// robot's crate sees only the embedding API. No stability promise is made for what
/// `internals` exposes.
macro_rules! internal_mod {
    ($(#[$attr:meta])* $name:ident) => {
        $(#[$attr])*
        #[cfg(feature = "internals")]
        pub mod $name;
        $(#[$attr])*
        #[cfg(not(feature = "internals"))]
        #[allow(dead_code, unused_imports)]
        pub(crate) mod $name;
    };
}

pub(crate) mod aligned;
/// A re-export that is public with feature `internals` and crate-private without it
/// (see `internal_mod!`).
macro_rules! internal_use {
    ($($path:tt)*) => {
        #[cfg(feature = "internals")]
        pub use $($path)*;
        #[cfg(not(feature = "internals"))]
        #[allow(unused_imports)]
        pub(crate) use $($path)*;
    };
}

internal_use!(hdvpd_format::atomic_file);
pub mod config;
pub mod dynamics;
pub mod encode;
pub mod error;
internal_mod!(kernels);
pub mod limits;
internal_mod!(measure);
pub mod metrics;
internal_mod!(neighbors);
internal_mod!(parallel);
pub mod pipeline;
pub mod plan;
// The dev tools (feature `dev-tools`): the f64 reference, synthetic scenes, bench
// helpers. Not part of the embedding API; the planner's warm-up uses one synthetic
// scene internally.
#[cfg(any(test, feature = "dev-tools"))]
pub mod reference;
pub mod render;
internal_mod!(rng);
internal_mod!(schema);
internal_mod!(scratch);
#[cfg(feature = "dev-tools")]
pub mod synthetic;
#[cfg(not(feature = "dev-tools"))]
#[allow(dead_code)]
pub(crate) mod synthetic;
internal_use!(hdvpd_format::tensor_file);
pub mod weights;

pub use config::{ModelConfig, Preset, Variant};
pub use dynamics::{AnchorChoice, Dynamics, Skeleton, StepInput};
pub use error::{Error, InputError, Result, WeightsError};
pub use kernels::{KernelChoice, KernelScope, KernelSet, MatmulPrecision};
pub use parallel::{PoolError, ThreadPool, MAX_THREADS};
pub use pipeline::{Pipeline, PipelineOptions};
pub use weights::{StorageDtype, Weights};
