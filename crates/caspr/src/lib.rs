//! motionkit-caspr: CaSPR (thesis chapter 3), canonical spatiotemporal point cloud
//! representations of moving objects.
//!
//! Owns: the host point set operations of PointNet++ ([`points`]), the per-frame PointNet++
//! ([`pointnet2`]), TPointNet++ and its Table 3.1 ablations ([`tpointnet`]), batches of
//! rendered sequences ([`batch`]), canonicalization training ([`train`]), canonicalizing a
//! sequence ([`canonicalize`]) and pictures of point clouds ([`render`]).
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
pub mod pointnet2;
pub mod points;
pub mod pose;
pub mod propagate;
pub mod reconstruct;
pub mod render;
pub mod report;
pub mod tpointnet;
pub mod train;

pub use motionkit_base::{Error, Result};
