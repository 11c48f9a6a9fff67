//! motionkit-body: an open, differentiable human body model built from anny 0.6.2 (rig
//! `cmu_mb`: 31 bones named like CMU mocap; MakeHuman mesh of 13718 vertices).
//!
//! Owns: the compact model files and their checked loading ([`model`]), anny's phenotype
//! sliders ([`phenotype`]), the export from anny's full data ([`export`]), the batched tensor
//! forward pass (shape, kinematics, skinning, SMPL-22 joints, 23 keypoints; [`forward`]) and
//! the motion/mesh writers (BVH, OBJ, PLY, NPZ; [`io`]) and processed 30 fps motion clips
//! with floor and contact labels ([`clip`], shared by HuMoR's prior and PACER's reference
//! motion), and GIFs of the skinned body in motion ([`render`]).
//!
//! May depend on: motionkit-base, -core (tensors, arrays), -geometry (host rotations),
//! -data (NPZ, BVH), -viz (the pictures of [`render`]). Used by humor (fitting, prior) and pacer (the simulated humanoid, its reference motion).
//!
//! Frame: metres, +Z up, the body faces -Y, its left is +X.

pub mod clip;
pub mod export;
pub mod forward;
pub mod io;
pub mod model;
pub mod phenotype;
pub mod render;

pub use forward::{BodyTensors, Kinematics, Pose, VertexSubset};
pub use model::BodyModel;
pub use motionkit_base::{Error, Result};
pub use phenotype::Phenotype;
