//! motionkit-strive: STRIVE (thesis chapter 4), adversarial generation of accident-prone traffic
//! scenarios against a black-box planner.
//!
//! Owns: the config and presets ([`config`]), scene batches on the device ([`batch`]), the
//! scene-level graph CVAE traffic model decoding through a kinematic bicycle model ([`model`],
//! through `motionkit_core::bicycle`), its differentiable collision penalties ([`collision`])
//! and losses ([`losses`]), training ([`train`]) and the training twin's export ([`export`]),
//! planners and the external planner protocol ([`planner`]), adversarial and solution
//! optimization ([`attack`]), the scenario format ([`scenario`]), the Bicycle baseline
//! ([`baseline`]), collision clustering ([`cluster`]), [`metrics`], Table 4.5 ([`evaluate`]),
//! planner tuning ([`tune`], Table 4.3), the attack command's outputs and their merge
//! ([`generate`], [`index_page`]), pictures ([`render`]), Tables 4.1 and 4.2 ([`report`]) and
//! benchmarks ([`bench`](mod@bench)).
//!
//! May depend on: motionkit-core (tensors, blocks, optimizers, checkpoints), -geometry, -data
//! (traffic scenes, road networks, SUMO), -eval, -viz. Never on another method crate.
pub mod attack;
pub mod baseline;
pub mod batch;
pub mod bench;
pub mod cluster;
pub mod collision;
pub mod config;
pub mod evaluate;
pub mod export;
pub mod generate;
pub mod index_page;
pub mod losses;
pub mod metrics;
pub mod model;
pub mod planner;
pub mod render;
pub mod report;
pub mod scenario;
pub mod train;
pub mod tune;

pub use config::StriveConfig;
pub use model::TrafficModel;

pub use motionkit_base::{Error, Result};

/// Load a trained traffic model and its config from a checkpoint directory. A checkpoint of
/// another config (shapes that do not match) is a clear error naming the tensor.
pub fn load_model(
    dir: &std::path::Path,
    device: &motionkit_core::backend::Device,
) -> Result<(TrafficModel, StriveConfig)> {
    let cfg: StriveConfig = motionkit_core::checkpoint::load_config(dir)?;
    let model = motionkit_core::backend::with_seed(device, 0, || cfg.init(device));
    let model = motionkit_core::checkpoint::load_weights(dir, model)?;
    Ok((model, cfg))
}
