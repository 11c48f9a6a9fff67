//! motionkit-eval: metrics on trajectories, independent of any model.
//!
//! Owns: displacement errors (ADE/FDE and their minimum over samples), kinematic statistics
//! (speed, longitudinal and lateral acceleration), 1D histogram earth mover's distance, collision
//! rates (agent-agent disks, agent-map via a signed-distance lookup), waypoint errors; and
//! distances between 3D point sets ([`pointsets`]: Chamfer, exact and auction EMD).
//!
//! May depend on: nothing but std. Inputs are plain `[x, y]` arrays in metres.

pub mod pointsets;

pub type P2 = [f64; 2];

fn dist(a: P2, b: P2) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt()
}

/// Average and final displacement error of one predicted trajectory against ground truth.
pub fn ade_fde(pred: &[P2], gt: &[P2]) -> (f64, f64) {
    let n = pred.len().min(gt.len());
    if n == 0 {
        return (0.0, 0.0);
    }
    let ade = (0..n).map(|i| dist(pred[i], gt[i])).sum::<f64>() / n as f64;
    (ade, dist(pred[n - 1], gt[n - 1]))
}

/// Minimum ADE and minimum FDE over samples (each minimized independently).
pub fn min_ade_fde(samples: &[Vec<P2>], gt: &[P2]) -> (f64, f64) {
    samples
        .iter()
        .map(|s| ade_fde(s, gt))
        .fold((f64::INFINITY, f64::INFINITY), |acc, (a, f)| (acc.0.min(a), acc.1.min(f)))
}

/// Closest approach to a goal over the trajectory.
pub fn waypoint_error(traj: &[P2], goal: P2) -> f64 {
    traj.iter().map(|&p| dist(p, goal)).fold(f64::INFINITY, f64::min)
}

/// Kinematics of a trajectory sampled every `dt` s, after keeping every `every`-th point:
/// speeds, and the longitudinal / lateral components of acceleration relative to the velocity.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Kinematics {
    pub speed: Vec<f64>,
    pub lon_acc: Vec<f64>,
    pub lat_acc: Vec<f64>,
}

pub fn kinematics(traj: &[P2], dt: f64, every: usize) -> Kinematics {
    let pts: Vec<P2> = traj.iter().step_by(every.max(1)).copied().collect();
    let h = dt * every.max(1) as f64;
    let vel: Vec<P2> =
        pts.windows(2).map(|w| [(w[1][0] - w[0][0]) / h, (w[1][1] - w[0][1]) / h]).collect();
    let mut k = Kinematics {
        speed: vel.iter().map(|v| (v[0] * v[0] + v[1] * v[1]).sqrt()).collect(),
        ..Default::default()
    };
    for w in vel.windows(2) {
        let a = [(w[1][0] - w[0][0]) / h, (w[1][1] - w[0][1]) / h];
        let m = [(w[0][0] + w[1][0]) / 2.0, (w[0][1] + w[1][1]) / 2.0];
        let s = (m[0] * m[0] + m[1] * m[1]).sqrt();
        if s < 1e-6 {
            k.lon_acc.push(0.0);
            k.lat_acc.push(0.0);
            continue;
        }
        let u = [m[0] / s, m[1] / s];
        k.lon_acc.push(a[0] * u[0] + a[1] * u[1]);
        k.lat_acc.push(u[0] * a[1] - u[1] * a[0]);
    }
    k
}

/// Normalized histogram of `v` over `[lo, hi]` in `bins` bins (values outside are clipped into the
/// end bins).
pub fn histogram(v: &[f64], lo: f64, hi: f64, bins: usize) -> Vec<f64> {
    let mut counts = vec![0u64; bins];
    for &x in v {
        if let Some(b) = bin_of(x, lo, hi, bins) {
            counts[b] += 1;
        }
    }
    normalized(&counts)
}

/// The bin of `x` among `bins` equal bins over `[lo, hi]` (values outside go to the end
/// bins; non-finite values to none).
pub fn bin_of(x: f64, lo: f64, hi: f64, bins: usize) -> Option<usize> {
    x.is_finite()
        .then(|| (((x - lo) / (hi - lo) * bins as f64).floor().max(0.0) as usize).min(bins - 1))
}

/// Bin counts as a normalized histogram (all zeros when empty).
pub fn normalized(counts: &[u64]) -> Vec<f64> {
    let n: u64 = counts.iter().sum();
    counts.iter().map(|&c| if n > 0 { c as f64 / n as f64 } else { 0.0 }).collect()
}

/// Earth mover's distance between two normalized 1D histograms on the same bins, as a fraction
/// of the histogram range (0 = identical, 1 = all mass moved across the whole range).
pub fn emd_1d(a: &[f64], b: &[f64]) -> f64 {
    let n = a.len().max(1) as f64;
    let (mut ca, mut cb, mut s) = (0.0, 0.0, 0.0);
    for i in 0..a.len() {
        ca += a[i];
        cb += b[i];
        s += (ca - cb).abs();
    }
    s / n
}

/// Histogram EMD between two sets of values over `[lo, hi]` with 40 bins (TRACE's realism metric).
pub fn realism_emd(generated: &[f64], data: &[f64], lo: f64, hi: f64) -> f64 {
    emd_1d(&histogram(generated, lo, hi, 40), &histogram(data, lo, hi, 40))
}

/// Per agent: does its disk ever come closer than `r_i + r_j - tol` to another agent's at the same
/// step?
pub fn agent_collisions(trajs: &[Vec<P2>], radius: &[f64], tol: f64) -> Vec<bool> {
    let n = trajs.len();
    let mut hit = vec![false; n];
    for i in 0..n {
        for j in i + 1..n {
            let t = trajs[i].len().min(trajs[j].len());
            if (0..t).any(|k| dist(trajs[i][k], trajs[j][k]) < radius[i] + radius[j] - tol) {
                hit[i] = true;
                hit[j] = true;
            }
        }
    }
    hit
}

/// Per agent: does its disk ever penetrate an obstacle by more than `tol`? `sdf` is the signed
/// distance to the nearest obstacle (negative inside).
pub fn obstacle_collisions(
    trajs: &[Vec<P2>],
    radius: &[f64],
    tol: f64,
    sdf: impl Fn(P2) -> f64,
) -> Vec<bool> {
    trajs.iter().zip(radius).map(|(t, &r)| t.iter().any(|&p| sdf(p) < r - tol)).collect()
}

/// Fraction of `true` (0 for an empty slice).
pub fn rate(v: &[bool]) -> f64 {
    if v.is_empty() { 0.0 } else { v.iter().filter(|&&b| b).count() as f64 / v.len() as f64 }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn line(v: f64, n: usize, dt: f64, y: f64) -> Vec<P2> {
        (0..n).map(|i| [v * i as f64 * dt, y]).collect()
    }

    #[test]
    fn displacement_errors() {
        let gt = line(1.0, 11, 0.1, 0.0);
        let pred = line(1.0, 11, 0.1, 0.3);
        let (a, f) = ade_fde(&pred, &gt);
        assert!((a - 0.3).abs() < 1e-12 && (f - 0.3).abs() < 1e-12);
        let far = line(2.0, 11, 0.1, 0.0);
        let (ma, mf) = min_ade_fde(&[far, pred], &gt);
        assert!((ma - 0.3).abs() < 1e-12 && (mf - 0.3).abs() < 1e-12);
        assert!((waypoint_error(&gt, [0.5, 0.4]) - 0.4).abs() < 1e-12);
    }

    #[test]
    fn kinematics_of_known_motions() {
        // constant speed 1.5 m/s: zero accelerations
        let k = kinematics(&line(1.5, 51, 0.1, 0.0), 0.1, 5);
        assert!(k.speed.iter().all(|s| (s - 1.5).abs() < 1e-9));
        assert!(k.lon_acc.iter().chain(&k.lat_acc).all(|a| a.abs() < 1e-9));
        // uniform circle, speed v, radius R: lateral acceleration ~ v^2 / R, longitudinal ~ 0
        let (v, r) = (1.0, 4.0);
        let circ: Vec<P2> = (0..200)
            .map(|i| {
                let th = v * i as f64 * 0.1 / r;
                [r * th.sin(), r * (1.0 - th.cos())]
            })
            .collect();
        let k = kinematics(&circ, 0.1, 5);
        for a in &k.lat_acc {
            assert!((a - v * v / r).abs() < 0.02, "lat {a}");
        }
        assert!(k.lon_acc.iter().all(|a| a.abs() < 1e-6));
        // constant acceleration along x: longitudinal = a
        let acc: Vec<P2> = (0..51)
            .map(|i| {
                let t = i as f64 * 0.1;
                [0.5 + t + 0.5 * 0.8 * t * t, 0.0]
            })
            .collect();
        let k = kinematics(&acc, 0.1, 5);
        assert!(k.lon_acc.iter().all(|a| (a - 0.8).abs() < 1e-9));
    }

    #[test]
    fn histogram_emd() {
        let a = histogram(&[0.1, 0.1, 0.1], 0.0, 1.0, 10);
        assert!((a[1] - 1.0).abs() < 1e-12);
        let b = histogram(&[0.6, 0.6], 0.0, 1.0, 10);
        // all mass moved by 5 bins of 10: EMD = 0.5 of the range
        assert!((emd_1d(&a, &b) - 0.5).abs() < 1e-12);
        assert_eq!(emd_1d(&a, &a), 0.0);
        assert!((realism_emd(&[0.25; 5], &[0.75; 5], 0.0, 1.0) - 0.5).abs() < 1e-12);
        // clipping into end bins
        let c = histogram(&[-5.0, 5.0], 0.0, 1.0, 4);
        assert_eq!(c, vec![0.5, 0.0, 0.0, 0.5]);
    }

    #[test]
    fn collision_rates() {
        let a = line(1.0, 10, 0.1, 0.0);
        let b = line(1.0, 10, 0.1, 0.5); // 0.5 m apart, radii 0.4: overlap by 0.3
        let c = line(1.0, 10, 0.1, 5.0);
        let hit = agent_collisions(&[a.clone(), b.clone(), c.clone()], &[0.4, 0.4, 0.4], 0.1);
        assert_eq!(hit, vec![true, true, false]);
        assert!((rate(&hit) - 2.0 / 3.0).abs() < 1e-12);
        // obstacle: half-plane y > 3 (sdf = 3 - y)
        let hit = obstacle_collisions(&[a, c], &[0.4, 0.4], 0.1, |p| 3.0 - p[1]);
        assert_eq!(hit, vec![false, true]);
    }
}
