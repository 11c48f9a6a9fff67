//! motionkit-core: the tensor backend and the shared learning blocks of motionkit.
//!
//! Owns: backend/device selection and thread control ([`backend`]), host<->tensor helpers,
//! seeded host randomness ([`rng`]), neural blocks ([`nn`]: MLP, temporal U-Net blocks, map
//! encoder and bilinear feature queries, GRU cell), distributions ([`dist`]), diffusion
//! schedules ([`diffusion`]), training utilities ([`train`]: EMA, global-norm gradient
//! clipping, non-finite batch skipping, Adam/AdamW re-exports) and checkpoints
//! ([`checkpoint`]: safetensors weights plus the TOML config that built them).
//!
//! May depend on: burn (pinned), safetensors, serde/toml, rand, rayon. Never on another
//! motionkit crate: every other crate depends on this one.
//!
//! All model code is written against `burn::tensor::Tensor` and a runtime [`Device`], so the
//! same code runs on the pure-Rust `flex` CPU backend (default) and on burn's GPU backends
//! (cargo features `wgpu`, `cuda`; not built by CI).

pub mod backend;
pub mod checkpoint;
pub mod diffusion;
pub mod gradcheck;
pub mod dist;
pub mod nn;
pub mod progress;
pub mod rng;
pub mod train;

pub use backend::{Device, Tensor};
pub use burn;

/// Errors of the core crate. Every message names the file or field involved.
#[derive(Debug, thiserror::Error)]
pub enum CoreError {
    #[error("{0}")]
    Backend(String),
    #[error("{path}: {msg}")]
    Checkpoint { path: String, msg: String },
    #[error("{path}: cannot {what}: {source}")]
    Io {
        path: String,
        what: &'static str,
        #[source]
        source: std::io::Error,
    },
}

pub type Result<T, E = CoreError> = std::result::Result<T, E>;
