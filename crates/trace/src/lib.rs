//! motionkit-trace: TRACE, a guided diffusion model of pedestrian trajectories (thesis chapter 5).
//!
//! Owns: the TRACE config ([`config`]), agent-centric features ([`features`]), unicycle
//! dynamics ([`dynamics`]), the denoiser ([`model`]), training ([`train`]), sampling with
//! classifier-free weighting, clean/noisy guidance and filtering ([`sample`]), guidance losses
//! ([`guidance`]), the VAE baseline ([`vae`]), Table 5.1 evaluation ([`eval`]), scene
//! pictures ([`render`]), benchmarks ([`bench`]) and a run's batches as NumPy arrays for a
//! twin in another framework ([`export`]).
//!
//! May depend on: motionkit-core, -geometry, -data, -eval, -viz. Never on another method crate.

pub mod bench;
pub mod config;
pub mod distill;
pub mod dynamics;
pub mod eval;
pub mod export;
pub mod features;
pub mod guidance;
pub mod model;
pub mod render;
pub mod sample;
pub mod train;
pub mod vae;

pub use config::TraceConfig;

/// Load a TRACE checkpoint for sampling (on the autodiff device, parameters frozen).
pub fn load_model(
    dir: &std::path::Path,
    device: &motionkit_core::Device,
) -> Result<(model::TraceModel, TraceConfig)> {
    use burn::module::Module;
    let cfg: TraceConfig = motionkit_core::checkpoint::load_config(dir)?;
    let dev = device.clone().autodiff();
    let m = motionkit_core::backend::with_seed(&dev, 0, || model::TraceModel::new(&cfg, &dev));
    let m = motionkit_core::checkpoint::load_weights(dir, m)?.no_grad();
    Ok((m, cfg))
}

pub use motionkit_base::{Error, Result};
