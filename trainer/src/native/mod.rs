//! The native training engine: layers whose forward runs the runtime's own kernels and
//! whose backward is written by hand, joined to the candle graph at tensor boundaries
//! (a native layer's output enters candle as a leaf; after candle's backward, the
//! leaf's gradient drives the native backward), or as fused candle ops that keep their
//! forward's activations for their backward. Today: the encoder U-Net (`unet`,
//! `encode`), whole Neighbor-Attender layers (`neighbor_attender` over `na_edges`),
//! Performer blocks (`performer`), the renderer's kernel features
//! (`render_features`), the renderer's NeRF MLP (`relu_mlp`), GELU and LayerNorm
//! (`elementwise`), on the row-major maths of `dense`. The kinematic (softmax) block,
//! the head, the `gnn` variant, compositing, the loss and AdamW still run in candle.

pub mod dense;
pub mod elementwise;
pub mod encode;
pub mod mlp;
pub mod na_edges;
pub mod neighbor_attender;
pub mod performer;
pub mod pool;
pub mod relu_mlp;
pub mod render_features;
mod storage;
pub mod unet;

pub use encode::NativeEncoder;
pub use unet::{GradMaps, ImageTape, NativeUnet, UnetGrads};
