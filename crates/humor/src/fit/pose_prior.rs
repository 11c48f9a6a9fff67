//! The single-frame pose prior of stage 2 (the thesis's "VPoser-t" baseline uses VPoser,
//! which is not open): a full-covariance GMM over the 21 body rotations as axis-angle (63
//! numbers), fitted on the train clips, as SMPLify's pose prior is. Stored beside the motion
//! prior as `pose_gmm.safetensors`.

use std::path::Path;

use motionkit_core::gmm::{Gmm, GmmConfig};
use motionkit_geometry::rot3;

use crate::Result;
use crate::data::Clip;
use crate::init_gmm::{load_gmm, save_gmm};

pub const FILE: &str = "pose_gmm.safetensors";
pub const DIM: usize = 63;

/// The settings: 8 components (SMPLify's count), 200 EM iterations.
pub fn config(seed: u64) -> GmmConfig {
    GmmConfig { components: 8, max_iters: 200, tol: 1e-5, reg_covar: 1e-3, kmeans_iters: 20, seed }
}

/// The 63 axis-angle numbers of every frame of `clips`.
pub fn poses(clips: &[Clip]) -> Vec<Vec<f64>> {
    clips
        .iter()
        .flat_map(|c| {
            c.pose_body.iter().map(|f| f.iter().flat_map(rot3::matrix_to_axis_angle).collect())
        })
        .collect()
}

pub fn fit(clips: &[Clip], seed: u64) -> Result<Gmm> {
    Gmm::fit(&poses(clips), &config(seed))
}

pub fn save(gmm: &Gmm, dir: &Path) -> Result<()> {
    save_gmm(gmm, &dir.join(FILE))
}

pub fn load(dir: &Path) -> Result<Gmm> {
    load_gmm(&dir.join(FILE), DIM)
}
