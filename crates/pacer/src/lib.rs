//! motionkit-pacer: PACER (thesis 5.3.2), a physics-simulated humanoid of any body shape that
//! follows the paths it is given.
//!
//! Owns: the simulator behind one module ([`sim`]: MuJoCo's C library loaded at run time, the
//! few calls and fields used, finding or fetching the pinned library) and the humanoid built
//! from the body model ([`humanoid`]: 24 bodies, 69 hinges, fitted geoms, masses, mass-scaled
//! PD gains, MJCF), reference clips retargeted onto it ([`motion`]), the procedural paths
//! ([`trajectory`]), the observations and their mirrors ([`features`]), the vectorized
//! path-following environment ([`env`]), the actor, critic and AMP discriminator ([`policy`]),
//! PPO + AMP training with exact resume ([`train`]), a trained controller walking a path and
//! its outputs ([`follow`]), Table 5.3's metrics from per-episode tallies ([`eval`]) and the
//! simulator and training benchmark ([`bench`]).
//!
//! May depend on: motionkit-base, -core, -geometry, -data, -body. Never on another method
//! crate.
//!
//! Frame: the body model's (metres, +Z up, the rest body faces -Y, its left is +X).

pub mod bench;
pub mod env;
pub mod eval;
pub mod features;
pub mod follow;
pub mod humanoid;
pub mod motion;
pub mod policy;
pub mod sim;
pub mod train;
pub mod trajectory;

pub use humanoid::Humanoid;
pub use motionkit_base::{Error, Result};
