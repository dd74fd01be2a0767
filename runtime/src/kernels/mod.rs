//! CPU kernels: the matmul core (faer, sequential per tile) with fused epilogues, and
//! the element-wise math they need. Element-wise loops are written once as plain
//! slices and compiled for several instruction sets by `multiversion` (AVX-512,
//! AVX2+FMA, NEON; generic fallback), chosen at run time.
//!
//! Every kernel has a naive f64 reference in `crate::reference` and a test.

pub mod activation;
pub mod amx;
pub mod linear;
pub mod norm;
pub mod peak;

pub use activation::{fast_exp, gelu, Activation};
pub use linear::{Linear, MatmulPrecision};
pub use norm::{layer_norm_rows, LayerNorm};

/// Rows per tile: a tile's activations (≤ 256 × 128 f32 = 128 KiB) stay in L2
/// between the fused stages of a layer.
pub const TILE: usize = 256;
