//! Typed errors of the trainer. The binary prints them as one line.

use thiserror::Error;

#[derive(Debug, Error)]
pub enum TrainError {
    #[error("tensor op: {0}")]
    Candle(#[from] candle_core::Error),
    #[error(transparent)]
    Config(#[from] hdvpd_runtime::error::ConfigError),
    #[error(transparent)]
    Weights(#[from] hdvpd_runtime::WeightsError),
    #[error(transparent)]
    Input(#[from] hdvpd_runtime::InputError),
    #[error("{path}: {reason}")]
    File { path: String, reason: String },
    #[error("run config: {0}")]
    RunConfig(String),
    #[error("data: {0}")]
    Data(String),
    #[error("step {step}: {what} is {value}; training stopped before the update (the last checkpoint written is kept)")]
    NonFinite {
        step: u64,
        what: &'static str,
        value: f64,
    },
}

pub type Result<T, E = TrainError> = std::result::Result<T, E>;
