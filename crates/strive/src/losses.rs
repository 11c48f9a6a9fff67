//! Losses shared by training and scenario optimization: collision inputs of decoded
//! trajectories, vehicle and environment penalties over a batch, masked means, and the softmin
//! weights of the adversarial loss.

use motionkit_core::backend::{Tensor, to_vec};
use motionkit_data::roadnet::MapRaster;

use crate::batch::{Batch, Inputs};
use crate::collision::{env_penalty, env_targets, upsample, vehicle_penalty};
use crate::model::Decoded;

/// Collision inputs of decoded trajectories: `(x, y, cos, sin)` with the initial state
/// prepended, upsampled 3x.
pub fn collision_traj(dec: &Decoded, inp: &Inputs) -> Tensor<4> {
    let (b, n) = (inp.b, inp.n);
    let i = &inp.init;
    let init =
        Tensor::stack::<2>(vec![i.x.clone(), i.y.clone(), i.h.clone().cos(), i.h.clone().sin()], 1)
            .reshape([b, n, 1, 4]);
    let full = Tensor::cat(vec![init, dec.xycs()], 2);
    upsample_poses(full)
}

/// Upsample `(x, y, cos, sin)` trajectories `[B, N, T, 4]` 3x in time, renormalizing the
/// interpolated heading vectors.
pub fn upsample_poses(traj: Tensor<4>) -> Tensor<4> {
    let up = upsample(traj, 3);
    let p = up.clone().narrow(3, 0, 2);
    let d = up.narrow(3, 2, 2);
    let norm = (d.clone().powi_scalar(2).sum_dim(3) + 1e-9).sqrt();
    Tensor::cat(vec![p, d / norm], 3)
}

/// Mean over valid vehicles of a `[B, N]` (or `[B*N]`) quantity.
pub fn masked_mean(x: Tensor<2>, valid: &Tensor<2>) -> Tensor<1> {
    (x * valid.clone()).sum() / valid.clone().sum().clamp_min(1.0)
}

/// Vehicle-vehicle penalty among all valid pairs of decoded trajectories, mean over scenes.
pub fn vehicle_loss(traj: &Tensor<4>, inp: &Inputs, buffer: f64) -> Tensor<1> {
    let pos = traj.clone().narrow(3, 0, 2);
    let dir = traj.clone().narrow(3, 2, 2);
    let nv = inp.valid.clone().sum_dim(1).reshape([inp.b]);
    vehicle_penalty(pos, dir, inp.lw.clone(), inp.adj.clone(), nv, buffer).mean()
}

/// Environment penalty `[B, N]` of decoded trajectories (host collision points).
pub fn env_loss(traj: &Tensor<4>, inp: &Inputs, batch: &Batch) -> Tensor<2> {
    let [b, n, t, _] = traj.dims();
    let host = to_vec(traj.clone());
    let maps: Vec<&MapRaster> = batch.maps.iter().map(|m| &m.raster).collect();
    let targets = env_targets(&host, [b, n, t], &batch.frames, &maps, &batch.lw, &batch.valid);
    env_penalty(traj.clone().narrow(3, 0, 2), inp.lw.clone(), &targets, &traj.device())
}

/// Softmin weights `exp(-(d_k - min d)) / sum` of distances `d` (1 on the nearest when they
/// are far apart; an empty input gives none).
pub fn softmin_weights(distances: &[f64]) -> Vec<f64> {
    let min = distances.iter().copied().fold(f64::INFINITY, f64::min);
    let total: f64 = distances.iter().map(|d| (-(d - min)).exp()).sum();
    distances.iter().map(|d| (-(d - min)).exp() / total).collect()
}

#[cfg(test)]
mod tests {
    use super::softmin_weights;

    #[test]
    fn softmin_weights_favour_the_nearest_and_sum_to_one() {
        let w = softmin_weights(&[3.0, 1.0, 1.0 + 2f64.ln()]);
        assert!((w.iter().sum::<f64>() - 1.0).abs() < 1e-12);
        assert!((w[1] - 2.0 * w[2]).abs() < 1e-12 && w[0] < w[2]);
        assert!(softmin_weights(&[]).is_empty());
    }
}
