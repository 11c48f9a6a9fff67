//! motionkit-strive: STRIVE (thesis chapter 4), adversarial generation of accident-prone traffic
//! scenarios against a black-box planner.
//!
//! Owns: the scene-level graph CVAE traffic model decoding through a kinematic bicycle model
//! ([`model`], [`bicycle`]), its differentiable collision penalties ([`collision`]), training
//! ([`train`]), planners and the external planner protocol ([`planner`]), adversarial and
//! solution optimization ([`attack`]), the Bicycle baseline ([`baseline`]), collision
//! clustering ([`cluster`]), metrics, planner tuning ([`tune`]), pictures and the thesis
//! tables ([`report`]).
//!
//! May depend on: motionkit-core (tensors, blocks, optimizers, checkpoints), -geometry, -data
//! (traffic scenes, road networks, SUMO), -eval, -viz. Never on another method crate.
pub mod render;
pub mod bicycle;
pub mod collision;
pub mod batch;
pub mod model;
pub mod train;

pub use model::{StriveConfig, TrafficModel};

/// Errors of the strive crate: each names the file, field or flag involved.
#[derive(Debug, thiserror::Error)]
pub enum StriveError {
    #[error("{0}")]
    Usage(String),
    #[error("{path}: {source}")]
    Io { path: String, source: std::io::Error },
    #[error(transparent)]
    Core(#[from] motionkit_core::CoreError),
    #[error(transparent)]
    Data(#[from] motionkit_data::DataError),
}

impl StriveError {
    pub fn io(path: impl AsRef<std::path::Path>, source: std::io::Error) -> Self {
        Self::Io { path: path.as_ref().display().to_string(), source }
    }
}

pub type Result<T, E = StriveError> = std::result::Result<T, E>;

/// Load a trained traffic model and its config from a checkpoint directory. A checkpoint of
/// another config (shapes that do not match) is a clear error naming the tensor.
pub fn load_model(dir: &std::path::Path, device: &motionkit_core::backend::Device) -> Result<(TrafficModel, StriveConfig)> {
    let cfg: StriveConfig = motionkit_core::checkpoint::load_config(dir)?;
    let model = motionkit_core::backend::with_seed(device, 0, || cfg.init(device));
    let model = motionkit_core::checkpoint::load_weights(dir, model)?;
    Ok((model, cfg))
}
pub mod planner;
pub mod tune;
pub mod attack;
pub mod cluster;
pub mod metrics;
pub mod baseline;
pub mod generate;
pub mod evaluate;
pub mod report;
pub mod bench;
