//! motionkit-humor: HuMoR (thesis chapter 2), a conditional VAE over 3D human pose
//! transitions with an initial-state GMM, on motionkit's open body model.
//!
//! Owns: motion data import and the dataset of processed clips ([`data`]; the clips themselves
//! are `motionkit_body::clip`), the per-frame state and its canonical frame ([`state`]), the
//! CVAE ([`model`]) and its training ([`train`]), the initial-state GMM ([`init_gmm`]),
//! sampling from the prior ([`sample`]), Table 2.1 ([`eval`]), test-time fitting to 3D joints,
//! markers, 2D keypoints and point clouds with Tables 2.2-2.4 ([`fit`]), pictures ([`render`],
//! re-exported from `motionkit_body::render`) and benchmarks ([`bench`](mod@bench)).
//!
//! May depend on: motionkit-base, -core, -geometry, -data, -body, -viz. Never on another
//! method.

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
