//! motionkit-caspr: CaSPR (thesis chapter 3), canonical spatiotemporal point cloud
//! representations of moving objects.
//!
//! Owns: the host point set operations of PointNet++ ([`points`]), the per-frame PointNet++
//! ([`pointnet2`]), TPointNet++ and its Table 3.1 ablations ([`tpointnet`]), the reconstruction
//! CNF ([`cnf`]), the full model with its latent ODE ([`model`]), batches of rendered sequences
//! ([`batch`]), training ([`train`]), canonicalizing, reconstructing, posing and propagating
//! labels on a sequence ([`canonicalize`], [`reconstruct`], [`pose`], [`propagate`]), Table 3.2's
//! baselines ([`baselines`]), the thesis evaluations, their per-sequence tallies and their tables
//! ([`eval`], [`tally`], [`report`]),
//! pictures of point clouds ([`render`]) and the benchmarks ([`bench`]).
//!
//! May depend on: motionkit-base, motionkit-core (backend, training runner, checkpoints),
//! motionkit-data (rendered object sequences), motionkit-viz (pictures). Never on another method crate.

pub mod baselines;
pub mod batch;
pub mod bench;
pub mod canonicalize;
pub mod cnf;
pub mod eval;
pub mod model;
pub mod parts;
pub mod pointnet2;
pub mod points;
pub mod pose;
pub mod propagate;
pub mod reconstruct;
pub mod render;
pub mod report;
pub mod tally;
pub mod tpointnet;
pub mod train;

pub use motionkit_base::{Error, Result};
