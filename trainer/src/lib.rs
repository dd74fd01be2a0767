//! hdvpd-trainer: the HD-VPD model of docs/model.md in candle (reverse-mode autodiff),
//! with the training loop, checkpoints and evaluation. Tensor names and shapes come
//! from `hdvpd_runtime::schema`, so a checkpoint exports straight to runtime weights.

pub mod checkpoint;
pub mod data;
pub mod dynamics;
pub mod dynamics_io;
pub mod encoder;
pub mod episodes;
pub mod error;
pub mod eval;
pub mod gnn;
pub mod gradcheck;
pub mod knn;
pub mod model;
pub mod native;
pub mod nn;
pub mod optim;
pub mod params;
pub mod plot;
pub mod render;
pub mod train;

pub use error::{Result, TrainError};
pub use params::Params;
