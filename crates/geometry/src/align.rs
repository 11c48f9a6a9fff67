//! Aligning corresponding 3D point sets: the least-squares similarity (Umeyama; the rotation by
//! Horn's quaternion method, the largest eigenvector of a symmetric 4x4 found by Jacobi
//! rotations) and RANSAC over it, for object pose from predicted canonical correspondences;
//! and ICP (with scale, multi-start over the cube's rotations) where no correspondences are
//! known.

use crate::rot3::{self, Mat3, V3};

/// `b ≈ scale * rotation * a + translation`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Similarity {
    pub scale: f64,
    pub rotation: Mat3,
    pub translation: V3,
}

impl Similarity {
    pub fn apply(&self, p: V3) -> V3 {
        rot3::add(rot3::scale(rot3::apply(&self.rotation, p), self.scale), self.translation)
    }
}

fn centroid(p: &[V3]) -> V3 {
    let n = p.len().max(1) as f64;
    let s = p.iter().fold([0.0; 3], |a, &q| rot3::add(a, q));
    rot3::scale(s, 1.0 / n)
}

/// Eigenvector of the largest eigenvalue of a symmetric 4x4 (cyclic Jacobi).
fn top_eigenvector(mut a: [[f64; 4]; 4]) -> [f64; 4] {
    let mut v = [[0.0; 4]; 4];
    for (i, row) in v.iter_mut().enumerate() {
        row[i] = 1.0;
    }
    for _ in 0..50 {
        let off: f64 = (0..4)
            .flat_map(|i| (0..4).filter(move |&j| j != i).map(move |j| (i, j)))
            .map(|(i, j)| a[i][j] * a[i][j])
            .sum();
        if off < 1e-30 {
            break;
        }
        for p in 0..4 {
            for q in p + 1..4 {
                if a[p][q].abs() < 1e-300 {
                    continue;
                }
                let theta = (a[q][q] - a[p][p]) / (2.0 * a[p][q]);
                let t = theta.signum().max(0.0).mul_add(2.0, -1.0)
                    / (theta.abs() + (theta * theta + 1.0).sqrt());
                let c = 1.0 / (t * t + 1.0).sqrt();
                let s = t * c;
                for k in 0..4 {
                    let (akp, akq) = (a[k][p], a[k][q]);
                    a[k][p] = c * akp - s * akq;
                    a[k][q] = s * akp + c * akq;
                }
                for k in 0..4 {
                    let (apk, aqk) = (a[p][k], a[q][k]);
                    a[p][k] = c * apk - s * aqk;
                    a[q][k] = s * apk + c * aqk;
                }
                for k in 0..4 {
                    let (vkp, vkq) = (v[k][p], v[k][q]);
                    v[k][p] = c * vkp - s * vkq;
                    v[k][q] = s * vkp + c * vkq;
                }
            }
        }
    }
    let best = (0..4).max_by(|&i, &j| a[i][i].total_cmp(&a[j][j])).unwrap();
    [v[0][best], v[1][best], v[2][best], v[3][best]]
}

/// The least-squares similarity taking `a` onto `b` (corresponding points; at least 3 not on a
/// line, else `None`).
pub fn umeyama(a: &[V3], b: &[V3]) -> Option<Similarity> {
    assert_eq!(a.len(), b.len(), "umeyama: corresponding sets");
    if a.len() < 3 {
        return None;
    }
    let (ca, cb) = (centroid(a), centroid(b));
    let mut s = [[0.0; 3]; 3]; // cross-covariance sum (a_i - ca)(b_i - cb)^T
    let mut var_a = 0.0;
    for (p, q) in a.iter().zip(b) {
        let (x, y) = (rot3::sub(*p, ca), rot3::sub(*q, cb));
        var_a += rot3::dot(x, x);
        for i in 0..3 {
            for j in 0..3 {
                s[i][j] += x[i] * y[j];
            }
        }
    }
    if var_a < 1e-18 {
        return None;
    }
    let [[sxx, sxy, sxz], [syx, syy, syz], [szx, szy, szz]] = s;
    let n = [
        [sxx + syy + szz, syz - szy, szx - sxz, sxy - syx],
        [syz - szy, sxx - syy - szz, sxy + syx, szx + sxz],
        [szx - sxz, sxy + syx, -sxx + syy - szz, syz + szy],
        [sxy - syx, szx + sxz, syz + szy, -sxx - syy + szz],
    ];
    let q = top_eigenvector(n);
    let rotation = rot3::quaternion_to_matrix(q);
    let rotated: f64 = a
        .iter()
        .zip(b)
        .map(|(p, q)| rot3::dot(rot3::apply(&rotation, rot3::sub(*p, ca)), rot3::sub(*q, cb)))
        .sum();
    let scale = rotated / var_a;
    if scale.is_nan() || scale <= 0.0 {
        return None;
    }
    let translation = rot3::sub(cb, rot3::scale(rot3::apply(&rotation, ca), scale));
    Some(Similarity { scale, rotation, translation })
}

/// RANSAC settings.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RansacConfig {
    pub iterations: usize,
    /// Inlier distance in `b`'s units (the reference: 0.015).
    pub threshold: f64,
}

/// RANSAC over minimal samples of 4 correspondences, then a least-squares refit on the inliers
/// of the best; `sample` draws an index below its argument. Returns the fit and its inliers.
pub fn ransac(
    a: &[V3],
    b: &[V3],
    config: RansacConfig,
    mut sample: impl FnMut(usize) -> usize,
) -> Option<(Similarity, Vec<usize>)> {
    let n = a.len();
    if n < 4 {
        return umeyama(a, b).map(|s| (s, (0..n).collect()));
    }
    let inliers_of = |s: &Similarity| -> Vec<usize> {
        (0..n).filter(|&i| rot3::norm(rot3::sub(s.apply(a[i]), b[i])) <= config.threshold).collect()
    };
    let mut best: Option<(Similarity, Vec<usize>)> = None;
    for _ in 0..config.iterations {
        let picks: Vec<usize> = (0..4).map(|_| sample(n)).collect();
        let (pa, pb): (Vec<V3>, Vec<V3>) = picks.iter().map(|&i| (a[i], b[i])).unzip();
        let Some(s) = umeyama(&pa, &pb) else { continue };
        let inliers = inliers_of(&s);
        if best.as_ref().is_none_or(|(_, b)| inliers.len() > b.len()) {
            best = Some((s, inliers));
        }
    }
    let (s, inliers) = best?;
    if inliers.len() < 3 {
        return Some((s, inliers));
    }
    let (ia, ib): (Vec<V3>, Vec<V3>) = inliers.iter().map(|&i| (a[i], b[i])).unzip();
    let refit = umeyama(&ia, &ib).unwrap_or(s);
    let refit_inliers = inliers_of(&refit);
    Some((refit, refit_inliers))
}

/// The angle (degrees) of `a^T b`.
pub fn rotation_error_degrees(a: &Mat3, b: &Mat3) -> f64 {
    let r = rot3::mul(&rot3::transpose(a), b);
    let c = ((r[0][0] + r[1][1] + r[2][2] - 1.0) / 2.0).clamp(-1.0, 1.0);
    c.acos().to_degrees()
}

/// ICP settings.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct IcpConfig {
    pub iterations: usize,
    /// Stop when the RMS distance improves by less than this.
    pub tolerance: f64,
}

/// An ICP fit: the similarity taking the source onto the target and its final RMS distance to
/// the nearest target points.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct IcpFit {
    pub transform: Similarity,
    pub rms: f64,
    pub iterations: usize,
}

/// Point-to-point ICP from `initial`: match each transformed source point to its nearest
/// target point, refit the rotation and translation on the matches (the scale stays
/// `initial`'s), repeat. No correspondences are given; the sets need not have the same size.
pub fn icp(source: &[V3], target: &[V3], initial: Similarity, config: IcpConfig) -> Option<IcpFit> {
    if source.len() < 3 || target.is_empty() {
        return None;
    }
    let tree = crate::kdtree::KdTree::new(target);
    let mut transform = initial;
    let mut previous = f64::INFINITY;
    let mut rms = f64::INFINITY;
    let mut iterations = 0;
    for _ in 0..config.iterations {
        iterations += 1;
        let mut matched = Vec::with_capacity(source.len());
        let mut sum = 0.0;
        for &p in source {
            let (i, d2) = tree.nearest(transform.apply(p))?;
            matched.push(target[i]);
            sum += d2;
        }
        rms = (sum / source.len() as f64).sqrt();
        if previous - rms < config.tolerance {
            break;
        }
        previous = rms;
        // rotation from the least-squares fit; the scale stays (re-estimating it lets ICP
        // shrink the source onto a patch of the target)
        let fit = umeyama(source, &matched)?;
        let scale = transform.scale;
        let (cs, cm) = (centroid(source), centroid(&matched));
        let translation = rot3::sub(cm, rot3::scale(rot3::apply(&fit.rotation, cs), scale));
        transform = Similarity { scale, rotation: fit.rotation, translation };
    }
    Some(IcpFit { transform, rms, iterations })
}

/// The 24 rotations of the cube (every axis-aligned orientation).
pub fn cube_rotations() -> Vec<Mat3> {
    let mut out = Vec::with_capacity(24);
    let axes = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
    for a in 0..3 {
        for b in 0..3 {
            if a == b {
                continue;
            }
            for sa in [1.0, -1.0] {
                for sb in [1.0, -1.0] {
                    let x = rot3::scale(axes[a], sa);
                    let y = rot3::scale(axes[b], sb);
                    let z = rot3::cross(x, y);
                    out.push([[x[0], y[0], z[0]], [x[1], y[1], z[1]], [x[2], y[2], z[2]]]);
                }
            }
        }
    }
    out
}

/// ICP from each of the 24 cube rotations about the centroids, at the scale of the two sets'
/// RMS spreads (both samples of the same surface); the fit with the smallest RMS distance wins
/// (a global search a single ICP lacks).
pub fn icp_multistart(source: &[V3], target: &[V3], config: IcpConfig) -> Option<IcpFit> {
    let (cs, ct) = (centroid(source), centroid(target));
    let spread = |p: &[V3], c: V3| {
        (p.iter().map(|&q| rot3::dot(rot3::sub(q, c), rot3::sub(q, c))).sum::<f64>()
            / p.len().max(1) as f64)
            .sqrt()
    };
    let scale = spread(target, ct) / spread(source, cs).max(1e-12);
    cube_rotations()
        .into_iter()
        .filter_map(|rotation| {
            let translation = rot3::sub(ct, rot3::scale(rot3::apply(&rotation, cs), scale));
            icp(source, target, Similarity { scale, rotation, translation }, config)
        })
        .min_by(|a, b| a.rms.total_cmp(&b.rms))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cloud(n: usize) -> Vec<V3> {
        (0..n)
            .map(|i| {
                let t = i as f64;
                [(t * 0.37).sin(), (t * 0.71).cos() * 0.5, (t * 1.3).sin() * 0.8]
            })
            .collect()
    }

    #[test]
    fn umeyama_recovers_a_similarity_and_ransac_ignores_outliers() {
        let truth = Similarity {
            scale: 1.7,
            rotation: rot3::axis_angle_to_matrix([0.3, -1.2, 0.8]),
            translation: [0.5, -2.0, 3.0],
        };
        let a = cloud(60);
        let mut b: Vec<V3> = a.iter().map(|&p| truth.apply(p)).collect();
        let fit = umeyama(&a, &b).unwrap();
        assert!((fit.scale - 1.7).abs() < 1e-9);
        assert!(rotation_error_degrees(&fit.rotation, &truth.rotation) < 1e-6);
        assert!(rot3::norm(rot3::sub(fit.translation, truth.translation)) < 1e-9);
        // a third of the correspondences wrong: least squares breaks, RANSAC does not
        for (i, p) in b.iter_mut().enumerate().step_by(3) {
            let t = i as f64;
            *p = rot3::add(*p, [(t * 2.1).cos(), (t * 0.3).sin() * 1.5, -(t * 1.7).cos()]);
        }
        let plain = umeyama(&a, &b).unwrap();
        assert!(rotation_error_degrees(&plain.rotation, &truth.rotation) > 1.0);
        let mut k = 12345u64;
        let (robust, inliers) =
            ransac(&a, &b, RansacConfig { iterations: 200, threshold: 0.01 }, |n| {
                k = k.wrapping_mul(6364136223846793005).wrapping_add(1);
                ((k >> 33) % n as u64) as usize
            })
            .unwrap();
        assert_eq!(inliers.len(), 40);
        assert!(rotation_error_degrees(&robust.rotation, &truth.rotation) < 1e-6);
        assert!(umeyama(&a[..2], &b[..2]).is_none());
    }

    #[test]
    fn cube_rotations_are_24_distinct_proper_rotations() {
        let r = cube_rotations();
        assert_eq!(r.len(), 24);
        for (i, a) in r.iter().enumerate() {
            let det = rot3::dot(
                rot3::cross([a[0][0], a[1][0], a[2][0]], [a[0][1], a[1][1], a[2][1]]),
                [a[0][2], a[1][2], a[2][2]],
            );
            assert!((det - 1.0).abs() < 1e-12);
            assert!(r[..i].iter().all(|b| rot3::max_abs_diff(a, b) > 0.5));
        }
    }

    #[test]
    fn icp_aligns_without_correspondences_and_multistart_escapes_a_bad_start() {
        let truth = Similarity {
            scale: 0.8,
            rotation: rot3::axis_angle_to_matrix([0.2, 2.6, -0.3]),
            translation: [1.0, 0.5, -0.2],
        };
        // an asymmetric object: three boxes of different sizes, filled by a fixed LCG
        let mut k = 7u64;
        let mut u = || {
            k = k.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            (k >> 11) as f64 / (1u64 << 53) as f64
        };
        let boxes = [
            ([0.0, 0.0, 0.0], [1.0, 0.2, 0.6]),
            ([0.0, 0.2, 0.0], [0.2, 0.9, 0.6]),
            ([0.8, 0.2, 0.4], [1.0, 0.5, 0.6]),
        ];
        let full: Vec<V3> = (0..600)
            .map(|i| {
                let (lo, hi) = boxes[i % 3];
                std::array::from_fn(|d| lo[d] + (hi[d] - lo[d]) * u())
            })
            .collect();
        // the source is every other point, the target all of them, shuffled
        let source: Vec<V3> = full.iter().step_by(2).copied().collect();
        let mut target: Vec<V3> = full.iter().map(|&p| truth.apply(p)).collect();
        target.reverse();
        let config = IcpConfig { iterations: 100, tolerance: 1e-12 };
        let identity = Similarity {
            scale: 1.0,
            rotation: rot3::axis_angle_to_matrix([0.0; 3]),
            translation: [0.0; 3],
        };
        let single = icp(&source, &target, identity, config).unwrap();
        assert!(rotation_error_degrees(&single.transform.rotation, &truth.rotation) > 10.0);
        let fit = icp_multistart(&source, &target, config).unwrap();
        assert!(fit.rms < 0.02, "rms {}", fit.rms);
        assert!(rotation_error_degrees(&fit.transform.rotation, &truth.rotation) < 2.0);
        assert!((fit.transform.scale - 0.8).abs() < 0.02, "scale {}", fit.transform.scale);
        // from the truth, ICP stays there and keeps the scale
        let near = icp(&source, &target, truth, config).unwrap();
        assert!(rotation_error_degrees(&near.transform.rotation, &truth.rotation) < 0.5);
        assert_eq!(near.transform.scale, 0.8);
        assert!(icp(&source[..2], &target, identity, config).is_none());
    }
}
