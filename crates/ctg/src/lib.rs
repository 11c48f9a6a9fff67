//! motionkit-ctg: CTG, controllable traffic generation (thesis 5.6.1): a diffusion model of
//! vehicle trajectories over bicycle-model actions, sampled under guidance from traffic rules
//! written in signal temporal logic.
//!
//! Owns: the config ([`config`]), vehicle-centric features and the action rollout
//! ([`features`]), the denoiser ([`model`]), training ([`train`]), rule files and the trajectory
//! signals they are evaluated on ([`rules`]), scene sampling with STL guidance and filtering
//! ([`sample`]), the rule evaluation of `tablectg` ([`eval`]) and pictures ([`render`]).
//!
//! May depend on: motionkit-core (STL, bicycle, guided sampling, U-Net, collision distances),
//! -geometry, -data (traffic scenes, road rasters), -eval, -viz. Never on another method crate:
//! the CVAE baseline of the evaluation is given as a [`eval::LatentModel`] by the caller.

pub mod config;
pub mod eval;
pub mod features;
pub mod model;
pub mod render;
pub mod rules;
pub mod sample;
pub mod train;

pub use config::CtgConfig;

/// Load a CTG checkpoint for sampling (on the autodiff device, parameters frozen).
pub fn load_model(
    dir: &std::path::Path,
    device: &motionkit_core::Device,
) -> Result<(model::CtgModel, CtgConfig)> {
    use burn::module::Module;
    let cfg: CtgConfig = motionkit_core::checkpoint::load_config(dir)?;
    let dev = device.clone().autodiff();
    let m = motionkit_core::backend::with_seed(&dev, 0, || model::CtgModel::new(&cfg, &dev));
    let m = motionkit_core::checkpoint::load_weights(dir, m)?.no_grad();
    Ok((m, cfg))
}

pub use motionkit_base::{Error, Result};
