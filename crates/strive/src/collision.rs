//! Differentiable collision penalties (Eqs. 4.7-4.10) and the exact success tests.
//!
//! * Vehicle-vehicle: each box is 5 disks of radius `w/2` along its length; for a pair the
//!   penalty is `1 - d / (r_i + r_j + buffer)` when the closest disk centres are nearer than
//!   that, else 0; summed over time and pairs and divided by `N^2`.
//! * Environment: where a box partly overlaps non-drivable ground, the collision point `c` is
//!   the mean of the box's off-road sample points (host side, held constant) and the penalty
//!   `1 - |centre - c| / d_max` (`d_max` half the box diagonal) pushes the centre away from it;
//!   boxes wholly on or wholly off the road get no penalty (no useful gradient).
//! * Both are applied on trajectories upsampled 3x by linear interpolation.
//! * Success tests (exact, host): a collision is box IoU > 0.02, an environment collision a
//!   drivable fraction < 0.95.

use motionkit_core::backend::{Device, Tensor, tensor};
pub use motionkit_core::collision::{DISKS, upsample, vehicle_penalty};
use motionkit_data::roadnet::MapRaster;
pub use motionkit_data::traffic::{
    COLLISION_IOU, ENV_DRIVABLE, env_collision, first_collision, state_box,
};
use motionkit_geometry::Se2;

/// Host side of the environment penalty for boxes in scene frames: collision points and
/// which (scene, vehicle, time) are in partial collision.
pub struct EnvTargets {
    /// `[B, N, T, 2]` collision points in the scene frame (0 where not partial).
    pub points: Vec<f32>,
    /// `[B, N, T]` 1 where the box partly overlaps non-drivable ground.
    pub partial: Vec<f32>,
}

/// Sample grid (along x across) used for the environment penalty's collision point.
const ENV_GRID: (usize, usize) = (8, 4);

/// Find partial environment collisions. `traj` is `[B, N, T, 4]` `(x, y, cos h, sin h)` in
/// each scene's frame, `frames[b]` maps scene `b`'s frame to the world, `lw` `[B, N, 2]`,
/// `valid` `[B, N]`.
pub fn env_targets(
    traj: &[f32],
    dims: [usize; 3],
    frames: &[Se2],
    maps: &[&MapRaster],
    lw: &[f32],
    valid: &[f32],
) -> EnvTargets {
    let [b, n, t] = dims;
    let mut points = vec![0.0; b * n * t * 2];
    let mut partial = vec![0.0; b * n * t];
    for bi in 0..b {
        for i in 0..n {
            if valid[bi * n + i] == 0.0 {
                continue;
            }
            let (l, w) = (lw[(bi * n + i) * 2] as f64, lw[(bi * n + i) * 2 + 1] as f64);
            for ti in 0..t {
                let o = ((bi * n + i) * t + ti) * 4;
                let (x, y) = (traj[o] as f64, traj[o + 1] as f64);
                let h = (traj[o + 3] as f64).atan2(traj[o + 2] as f64);
                let pose = Se2::new(x, y, h);
                let mut off = [0.0; 2];
                let mut cnt = 0;
                for gi in 0..ENV_GRID.0 {
                    for gj in 0..ENV_GRID.1 {
                        let u = ((gi as f64 + 0.5) / ENV_GRID.0 as f64 - 0.5) * l;
                        let v = ((gj as f64 + 0.5) / ENV_GRID.1 as f64 - 0.5) * w;
                        let p = pose.apply([u, v]);
                        if !maps[bi].drivable(frames[bi].apply(p)) {
                            off[0] += p[0];
                            off[1] += p[1];
                            cnt += 1;
                        }
                    }
                }
                if cnt > 0 && cnt < ENV_GRID.0 * ENV_GRID.1 {
                    let k = (bi * n + i) * t + ti;
                    partial[k] = 1.0;
                    points[k * 2] = (off[0] / cnt as f64) as f32;
                    points[k * 2 + 1] = (off[1] / cnt as f64) as f32;
                }
            }
        }
    }
    EnvTargets { points, partial }
}

/// Environment penalty `[B, N]` (mean over time) given host targets.
pub fn env_penalty(
    pos: Tensor<4>,
    lw: Tensor<3>,
    targets: &EnvTargets,
    device: &Device,
) -> Tensor<2> {
    let [b, n, t, _] = pos.dims();
    let c = tensor(targets.points.clone(), [b, n, t, 2], device);
    let m = tensor(targets.partial.clone(), [b, n, t], device);
    let dmax = (lw.powi_scalar(2).sum_dim(2) + 1e-6).sqrt().reshape([b, n, 1]) * 0.5;
    let d = ((pos - c).powi_scalar(2).sum_dim(3).reshape([b, n, t]) + 1e-6).sqrt();
    ((-(d / dmax) + 1.0).clamp_min(0.0) * m).mean_dim(2).reshape([b, n])
}
