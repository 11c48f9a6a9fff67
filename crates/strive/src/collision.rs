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
use motionkit_data::roadnet::MapRaster;
use motionkit_geometry::{OrientedBox, Se2};

/// IoU above which two boxes collide.
pub const COLLISION_IOU: f64 = 0.02;
/// Drivable fraction below which a box is in an environment collision.
pub const ENV_DRIVABLE: f64 = 0.95;
pub const DISKS: usize = 5;

/// Linear 3x (or `f`x) upsampling along time of `[B, N, T, C]` -> `[B, N, f (T - 1) + 1, C]`.
pub fn upsample(x: Tensor<4>, f: usize) -> Tensor<4> {
    let [b, n, t, c] = x.dims();
    if f <= 1 || t < 2 {
        return x;
    }
    let a = x.clone().narrow(2, 0, t - 1);
    let d = x.clone().narrow(2, 1, t - 1) - a.clone();
    let parts: Vec<Tensor<4>> =
        (0..f).map(|k| a.clone() + d.clone() * (k as f64 / f as f64)).collect();
    let inter = Tensor::stack::<5>(parts, 3).reshape([b, n, (t - 1) * f, c]);
    Tensor::cat(vec![inter, x.narrow(2, t - 1, 1)], 2)
}

/// Disk centres `[B, N, T, DISKS, 2]` of boxes at `pos` `[B, N, T, 2]` with unit heading
/// vectors `dir` `[B, N, T, 2]` and sizes `lw` `[B, N, 2]`.
fn disks(pos: Tensor<4>, dir: Tensor<4>, lw: Tensor<3>) -> Tensor<5> {
    let [b, n, _t, _] = pos.dims();
    let dev = pos.device();
    let span = lw.clone().narrow(2, 0, 1) - lw.narrow(2, 1, 1); // [B, N, 1]
    let span = span.clamp_min(0.0);
    let fr: Vec<f32> = (0..DISKS).map(|k| k as f32 / (DISKS - 1) as f32 - 0.5).collect();
    let fr = tensor(fr, [1, 1, DISKS], &dev);
    let off = (span * fr).reshape([b, n, 1, DISKS, 1]); // [B, N, 1, 5, 1]
    pos.unsqueeze_dim::<5>(3) + dir.unsqueeze_dim::<5>(3) * off
}

/// Vehicle-vehicle penalty per scene, `[B]`. `pairs` `[B, N, N]` weights each ordered pair
/// (0 on the diagonal and for padding); the sum is divided by `n_valid^2` per scene.
pub fn vehicle_penalty(
    pos: Tensor<4>,
    dir: Tensor<4>,
    lw: Tensor<3>,
    pairs: Tensor<3>,
    n_valid: Tensor<1>,
    buffer: f64,
) -> Tensor<1> {
    let [b, n, t, _] = pos.dims();
    let c = disks(pos, dir, lw.clone()); // [B, N, T, 5, 2]
    let c = c.swap_dims(1, 2).reshape([b, t, n * DISKS, 2]);
    let diff = c.clone().unsqueeze_dim::<5>(3) - c.unsqueeze_dim::<5>(2); // [B, T, N5, N5, 2]
    let d2 = diff.powi_scalar(2).sum_dim(4).reshape([b, t, n, DISKS, n, DISKS]);
    let d2 = d2.min_dim(5).min_dim(3).reshape([b, t, n, n]);
    let d = (d2 + 1e-6).sqrt();
    let r = lw.narrow(2, 1, 1).reshape([b, n]) * 0.5;
    // padding has zero size: keep the ratio finite there (its pairs weigh 0)
    let rsum = (r.clone().reshape([b, 1, n, 1]) + r.reshape([b, 1, 1, n]) + buffer).clamp_min(1e-3);
    let pen = (-(d / rsum) + 1.0).clamp_min(0.0) * pairs.unsqueeze_dim::<4>(1);
    pen.sum_dim(3).sum_dim(2).sum_dim(1).reshape([b]) / n_valid.powi_scalar(2).clamp_min(1.0)
}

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

/// Box of a vehicle state `[x, y, h, _]`.
pub fn state_box(s: &[f64; 4], length: f64, width: f64) -> OrientedBox {
    OrientedBox::new([s[0], s[1]], s[2], length, width)
}

/// First step at which two trajectories' boxes overlap with IoU > 0.02.
pub fn first_collision(
    a: &[[f64; 4]],
    alw: (f64, f64),
    b: &[[f64; 4]],
    blw: (f64, f64),
) -> Option<usize> {
    a.iter().zip(b).position(|(sa, sb)| {
        let (pa, pb) = ([sa[0], sa[1]], [sb[0], sb[1]]);
        // cheap reject: farther apart than both half-diagonals
        let reach = 0.5 * (alw.0.hypot(alw.1) + blw.0.hypot(blw.1));
        if (pa[0] - pb[0]).hypot(pa[1] - pb[1]) > reach {
            return false;
        }
        state_box(sa, alw.0, alw.1).iou(&state_box(sb, blw.0, blw.1)) > COLLISION_IOU
    })
}

/// Whether a trajectory ever leaves the road (drivable fraction < 0.95 at some step), in world
/// coordinates.
pub fn env_collision(traj: &[[f64; 4]], lw: (f64, f64), map: &MapRaster) -> bool {
    traj.iter().any(|s| map.drivable_fraction(&state_box(s, lw.0, lw.1), 6) < ENV_DRIVABLE)
}

#[cfg(test)]
mod tests {
    use super::*;
    use motionkit_core::backend::{cpu, scalar, to_vec};

    fn two_cars(gap: f32, dev: &Device) -> (Tensor<4>, Tensor<4>, Tensor<3>, Tensor<3>, Tensor<1>) {
        // car 0 at the origin heading +x, car 1 ahead at x = gap, for 2 steps
        let pos = tensor(vec![0.0, 0.0, 0.0, 0.0, gap, 0.0, gap, 0.0], [1, 2, 2, 2], dev);
        let dir = tensor(vec![1.0, 0.0, 1.0, 0.0, 1.0, 0.0, 1.0, 0.0], [1, 2, 2, 2], dev);
        let lw = tensor(vec![4.0, 2.0, 4.0, 2.0], [1, 2, 2], dev);
        let pairs = tensor(vec![0.0, 1.0, 1.0, 0.0], [1, 2, 2], dev);
        (pos, dir, lw, pairs, tensor(vec![2.0], [1], dev))
    }

    #[test]
    fn vehicle_penalty_values() {
        let dev = cpu();
        // disks at -1..1 (span 2) with r = 1: nearest centres are gap - 2 apart
        for (gap, want) in [(10.0f32, 0.0f64), (3.0, 1.0 - 1.0 / 2.0), (2.5, 1.0 - 0.5 / 2.0)] {
            let (pos, dir, lw, pairs, n) = two_cars(gap, &dev);
            let p = scalar(vehicle_penalty(pos, dir, lw, pairs, n, 0.0));
            // 2 ordered pairs x 2 steps / N^2 = 4 / 4
            assert!((p - want).abs() < 1e-3, "gap {gap}: {p} vs {want}");
        }
        // the buffer widens the reach
        let (pos, dir, lw, pairs, n) = two_cars(4.0, &dev);
        assert!(scalar(vehicle_penalty(pos, dir, lw, pairs, n, 0.5)) > 0.0);
    }

    #[test]
    fn vehicle_penalty_gradient_pushes_cars_apart_and_matches_differences() {
        let dev = cpu().autodiff();
        let (pos, dir, lw, pairs, n) = two_cars(3.0, &dev);
        let pos = pos.require_grad();
        let loss =
            vehicle_penalty(pos.clone(), dir.clone(), lw.clone(), pairs.clone(), n.clone(), 0.0);
        let g = to_vec(pos.grad(&loss.sum().backward()).unwrap());
        // car 0 pushed back (-x), car 1 forward (+x); no lateral component
        assert!(g[0] > 0.0 && g[4] < 0.0, "{g:?}");
        assert!(g[1].abs() < 1e-6);
        // central difference on car 1's x at step 0
        let h = 1e-2;
        let f = |dx: f32| {
            let (p, d, l, pr, nn) = two_cars(3.0, &cpu());
            let mut v = to_vec(p);
            v[4] += dx;
            scalar(vehicle_penalty(tensor(v, [1, 2, 2, 2], &cpu()), d, l, pr, nn, 0.0))
        };
        let fd = (f(h) - f(-h)) / (2.0 * h as f64);
        assert!((fd - g[4] as f64).abs() < 1e-3, "fd {fd} vs {}", g[4]);
    }

    #[test]
    fn upsample_interpolates() {
        let x = tensor(vec![0.0, 3.0, 6.0], [1, 1, 3, 1], &cpu());
        assert_eq!(to_vec(upsample(x, 3)), vec![0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0]);
    }
}
