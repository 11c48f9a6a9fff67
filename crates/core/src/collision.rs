//! Differentiable vehicle-vehicle proximity on tensors (STRIVE's collision penalty of Eqs.
//! 4.7-4.8, CTG's `no_collision` signal): each box of length `l` and width `w` is covered by
//! [`DISKS`] disks of radius `w/2` along its length; the distance of two vehicles is that of
//! their closest disk centres.

#[cfg(test)]
use crate::backend::Device;
use crate::backend::{Tensor, tensor};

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
pub fn disks(pos: Tensor<4>, dir: Tensor<4>, lw: Tensor<3>) -> Tensor<5> {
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
/// Distances `[B, T, N, N]` between the closest disk centres of every pair of boxes.
pub fn pair_distances(pos: Tensor<4>, dir: Tensor<4>, lw: Tensor<3>) -> Tensor<4> {
    let [b, n, t, _] = pos.dims();
    let c = disks(pos, dir, lw); // [B, N, T, 5, 2]
    let c = c.swap_dims(1, 2).reshape([b, t, n * DISKS, 2]);
    let diff = c.clone().unsqueeze_dim::<5>(3) - c.unsqueeze_dim::<5>(2); // [B, T, N5, N5, 2]
    let d2 = diff.powi_scalar(2).sum_dim(4).reshape([b, t, n, DISKS, n, DISKS]);
    let d2 = d2.min_dim(5).min_dim(3).reshape([b, t, n, n]);
    (d2 + 1e-6).sqrt()
}

/// Clearance `[B, N, T]` of each box to its nearest other box: the closest disk distance minus
/// both radii (negative when the disk covers overlap). `valid` `[B, N]` (1 real, 0 padding);
/// a box with no valid other gets `far`.
pub fn disk_clearance(
    pos: Tensor<4>,
    dir: Tensor<4>,
    lw: Tensor<3>,
    valid: Tensor<2>,
    far: f64,
) -> Tensor<3> {
    let [b, n, t, _] = pos.dims();
    let dev = pos.device();
    let d = pair_distances(pos, dir, lw.clone()); // [B, T, N, N]
    let r = lw.narrow(2, 1, 1).reshape([b, n]) * 0.5;
    let gap = d - r.clone().reshape([b, 1, n, 1]) - r.reshape([b, 1, 1, n]);
    let eye = Tensor::<2>::eye(n, &dev).reshape([1, 1, n, n]);
    let other = valid.clone().reshape([b, 1, n, 1]) * valid.reshape([b, 1, 1, n]) * (-eye + 1.0);
    // pairs that do not count are pushed to `far` before the minimum
    let gap = gap * other.clone() + (-other + 1.0) * far;
    gap.min_dim(3).reshape([b, t, n]).swap_dims(1, 2).clamp_max(far)
}

pub fn vehicle_penalty(
    pos: Tensor<4>,
    dir: Tensor<4>,
    lw: Tensor<3>,
    pairs: Tensor<3>,
    n_valid: Tensor<1>,
    buffer: f64,
) -> Tensor<1> {
    let [b, n, _, _] = pos.dims();
    let d = pair_distances(pos, dir, lw.clone());
    let r = lw.narrow(2, 1, 1).reshape([b, n]) * 0.5;
    // padding has zero size: keep the ratio finite there (its pairs weigh 0)
    let rsum = (r.clone().reshape([b, 1, n, 1]) + r.reshape([b, 1, 1, n]) + buffer).clamp_min(1e-3);
    let pen = (-(d / rsum) + 1.0).clamp_min(0.0) * pairs.unsqueeze_dim::<4>(1);
    pen.sum_dim(3).sum_dim(2).sum_dim(1).reshape([b]) / n_valid.powi_scalar(2).clamp_min(1.0)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::backend::{cpu, scalar, to_vec};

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

    #[test]
    fn clearance_is_the_gap_between_disk_covers() {
        let dev = cpu();
        let (pos, dir, lw, _, _) = two_cars(5.0, &dev);
        // nearest disk centres 5 - 2 = 3 apart, radii 1 + 1: clearance 1 for both, both steps
        let valid = tensor(vec![1.0, 1.0], [1, 2], &dev);
        let c = to_vec(disk_clearance(pos.clone(), dir.clone(), lw.clone(), valid, 100.0));
        assert!(c.iter().all(|v| (v - 1.0).abs() < 1e-3), "{c:?}");
        // a padded partner does not count
        let alone = tensor(vec![1.0, 0.0], [1, 2], &dev);
        let c = to_vec(disk_clearance(pos, dir, lw, alone, 100.0));
        assert!((c[0] - 100.0).abs() < 1e-3, "{c:?}");
    }
}
