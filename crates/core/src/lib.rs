//! motionkit-core: the tensor backend and the shared learning blocks of motionkit.
//!
//! Owns: backend/device selection and thread control ([`backend`]), host<->tensor helpers,
//! the tensor draw of the seeded host randomness ([`rng`], the generator itself is
//! motionkit-base's), neural blocks ([`nn`]: MLP, temporal U-Net blocks, map encoder and
//! bilinear feature queries, GRU cell), custom CPU operations with their own backward
//! ([`kernels`]: the 1D unfolding of the convolutions, GroupNorm fused with Mish), distributions ([`dist`], and full-covariance Gaussian
//! mixtures fitted by EM in [`gmm`]), diffusion schedules ([`diffusion`]), ODE solvers
//! ([`ode`]), signal temporal logic rules with differentiable robustness ([`stl`]), the kinematic bicycle
//! model of vehicles, on the host and as tensors ([`bicycle`]), test-time optimizers of host vectors ([`optim`]: masked Adam, L-BFGS), training
//! ([`train`]: EMA, global-norm gradient clipping, non-finite batch skipping, Adam re-exports,
//! and the shared [`train::runner`] every method trains with), reinforcement learning ([`rl`]: running normalizers, GAE, the PPO surrogate, the bounds loss), model size presets ([`preset`]) and checkpoints ([`checkpoint`]: safetensors weights plus the
//! validated TOML config that built them).
//!
//! May depend on: motionkit-base, burn (pinned), safetensors, serde/toml/serde_json, rayon,
//! bytemuck.
//! Never on another motionkit crate.
//!
//! All model code is written against `burn::tensor::Tensor` and a runtime [`Device`], so the
//! same code runs on the pure-Rust `flex` CPU backend (default) and on burn's GPU backends
//! (cargo features `wgpu`, `cuda`; not built by CI).

pub mod arrays;
pub mod backend;
pub mod bicycle;
pub mod checkpoint;
pub mod collision;
pub mod diffusion;
pub mod dist;
pub mod gmm;
pub mod gradcheck;
pub mod guided;
pub mod kernels;
pub mod kmeans;
pub mod linalg;
pub mod nn;
pub mod ode;
pub mod optim;
pub mod preset;
pub mod progress;
pub mod rl;
pub mod rng;
pub mod rotation;
pub mod stl;
pub mod train;

pub use backend::{Device, Tensor};
pub use burn;

pub use motionkit_base::{Error, Result};
