//! Rigid objects seen by a moving depth sensor, for CaSPR (thesis section 3.5).
//!
//! - [`catalog`]: where meshes come from: the open Debian packages by category (chairs from
//!   `sweethome3d-furniture`, airplanes from `flightgear-data-ai`, cars from `torcs-data`) or
//!   a directory of mesh files.
//! - [`nocs`]: the rule that puts each mesh into NOCS (normalized object coordinate space).
//! - [`render`]: random smooth camera trajectories, depth rendering and back-projection to
//!   partial point clouds with per-point T-NOCS and part labels.
//! - [`deform`]: deforming sequences (Warping Cars style): full point clouds of a mesh bent
//!   over time by a smooth random field, corresponding by index.
//! - [`dataset`]: a whole dataset directory, split by object instance.
//! - [`frames`]: a user's own sequence, one point cloud file per frame, with timestamps.
//! - [`sequence`]: one rendered sequence as a record and an NPZ file, and the dataset
//!   directory (`dataset.json` plus `train/`, `val/`, `test/`).

pub mod catalog;
pub mod dataset;
pub mod deform;
pub mod frames;
pub mod nocs;
pub mod render;
pub mod sequence;

pub use catalog::{Category, MeshSource, SourceObject};
pub use dataset::{DatasetConfig, render_dataset};
pub use nocs::{AxisRule, SignedAxis};
pub use render::{CameraPath, RenderConfig, render_sequence};
pub use sequence::{DatasetIndex, ObjectSequence, Split};
