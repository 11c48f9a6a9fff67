//! The initial-state prior (thesis 2.4): a full-covariance GMM (12 components, EM from a
//! k-means start; `motionkit_core::gmm`) over a frame's canonical joints, joint velocities,
//! root velocity and root angular velocity (138 numbers), fitted on the train clips.

use std::path::Path;

use motionkit_core::arrays::{ArrayFile, ArrayWriter};
use motionkit_core::backend::{Device, Tensor, to_vec_f64};
use motionkit_core::gmm::{Gmm, GmmConfig};

use crate::data::Clip;
use crate::state::{Frame, JOINTS, JOINTS_VEL, ROOT_VEL, TRANS_VEL, clip_states};
use crate::{Error, Result};

pub const FEATURES: usize = 138;
pub const FILE: &str = "init_gmm.safetensors";

/// Initial-state features `[N, 138]` of world states `[N, 339]` (each in its own canonical
/// frame): joints, joint velocities, root velocity, root angular velocity.
pub fn features(x: Tensor<2>) -> Tensor<2> {
    let c = Frame::tracked(&x).to_canonical(x);
    Tensor::cat(
        vec![
            c.clone().narrow(1, JOINTS, 66),
            c.clone().narrow(1, JOINTS_VEL, 66),
            c.clone().narrow(1, TRANS_VEL, 3),
            c.narrow(1, ROOT_VEL, 3),
        ],
        1,
    )
}

/// Fit the GMM on every frame of `clips`.
pub fn fit(clips: &[Clip], cfg: &GmmConfig, device: &Device) -> Result<Gmm> {
    let mut points = Vec::new();
    for clip in clips {
        let f = to_vec_f64(features(clip_states(clip, 0, clip.frames(), device)));
        points.extend(f.chunks_exact(FEATURES).map(|p| p.to_vec()));
    }
    if points.len() < cfg.components * 2 {
        return Err(Error::invalid(
            "initial-state GMM",
            format!("{} frames for {} components", points.len(), cfg.components),
        ));
    }
    Gmm::fit(&points, cfg)
}

/// Write the initial-state GMM into a checkpoint directory.
pub fn save(gmm: &Gmm, dir: &Path) -> Result<()> {
    save_gmm(gmm, &dir.join(FILE))
}

/// Read the initial-state GMM of a checkpoint directory.
pub fn load(dir: &Path) -> Result<Gmm> {
    load_gmm(&dir.join(FILE), FEATURES)
}

/// Write weights, means and covariances (float32; the factors are recomputed at load).
pub fn save_gmm(gmm: &Gmm, path: &Path) -> Result<()> {
    let (k, d) = (gmm.components.len(), gmm.dim);
    let f = |v: &mut dyn Iterator<Item = f64>| v.map(|x| x as f32).collect::<Vec<f32>>();
    let mut w = ArrayWriter::new();
    w.metadata("format", "motionkit-gmm-v1")
        .metadata("em_iterations", gmm.history.len().to_string())
        .metadata(
            "mean_log_likelihood",
            format!("{}", gmm.history.last().copied().unwrap_or(f64::NAN)),
        )
        .f32("weights", &[k], &f(&mut gmm.components.iter().map(|c| c.weight)))
        .f32("means", &[k, d], &f(&mut gmm.components.iter().flat_map(|c| c.mean.clone())))
        .f32(
            "covariances",
            &[k, d, d],
            &f(&mut gmm.components.iter().flat_map(|c| c.covariance.clone())),
        );
    w.write(path)
}

/// Read a GMM of dimension `d` written by [`save_gmm`].
pub fn load_gmm(path: &Path, d: usize) -> Result<Gmm> {
    let a = ArrayFile::read(path)?;
    let (ws, weights) = a.f32("weights", &[None])?;
    let k = ws[0];
    let (_, means) = a.f32("means", &[Some(k), Some(d)])?;
    let (_, cov) = a.f32("covariances", &[Some(k), Some(d), Some(d)])?;
    let to64 = |v: &[f32]| v.iter().map(|x| *x as f64).collect::<Vec<f64>>();
    let means: Vec<Vec<f64>> = means.chunks_exact(d).map(to64).collect();
    let covs: Vec<Vec<f64>> = cov.chunks_exact(d * d).map(to64).collect();
    Gmm::from_parts(&to64(&weights), &means, &covs).ok_or_else(|| {
        Error::invalid(path.display(), "array 'covariances': a covariance is not positive definite")
    })
}

/// The settings of the reference: 12 components, 200 EM iterations.
pub fn reference_config(seed: u64) -> GmmConfig {
    GmmConfig { components: 12, max_iters: 200, tol: 1e-5, reg_covar: 1e-4, kmeans_iters: 20, seed }
}
