//! motionkit-humor: HuMoR (thesis chapter 2), a conditional VAE over 3D human pose
//! transitions with an initial-state GMM, on motionkit's open body model.
//!
//! Owns: motion data import and processed clips ([`data`]), the per-frame state and its
//! canonical frame ([`state`]), the CVAE ([`model`]) and its training ([`train`]).
//!
//! May depend on: motionkit-base, -core, -geometry, -data, -body. Never on another method.

pub mod bench;
pub mod data;
pub mod eval;
pub mod fit;
pub mod init_gmm;
pub mod model;
pub use motionkit_body::render;
pub mod sample;
pub mod state;
pub mod train;

pub use motionkit_base::{Error, Result};
