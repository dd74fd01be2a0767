//! The native training engine: layers whose forward runs the runtime's own kernels and
//! whose backward is written by hand, joined to the candle graph at tensor boundaries
//! (a native layer's output enters candle as a leaf; after candle's backward, the
//! leaf's gradient drives the native backward). Today: the encoder U-Net (the part of
//! a snippet candle spent most of its time on, in its conv backward) and the
//! renderer's kernel features, the Neighbor-Attender's edge stage, GELU and LayerNorm
//! (fused candle ops). Linear layers, the Performer's attention, the NeRF MLP and
//! compositing still run in candle.

pub mod dense;
pub mod elementwise;
pub mod encode;
pub mod na_edges;
pub mod neighbor_attender;
pub mod performer;
pub mod render_features;
mod storage;
pub mod unet;

pub use encode::NativeEncoder;
pub use unet::{GradMaps, ImageTape, NativeUnet, UnetGrads};
