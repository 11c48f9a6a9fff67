//! k-means clustering (k-means++ seeding, Lloyd iterations until no assignment changes), shared
//! by the GMM's start and STRIVE's collision clusters.

use crate::rng::Rng;

/// Centres and the centre of every point.
#[derive(Clone, Debug, PartialEq)]
pub struct KMeans {
    pub centres: Vec<Vec<f64>>,
    pub assignment: Vec<usize>,
}

fn dist2(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| (x - y) * (x - y)).sum()
}

/// Cluster `points` into at most `k` clusters (fewer when there are fewer points, or fewer
/// distinct points, than `k`), drawing the seeding from `rng`.
pub fn kmeans(points: &[Vec<f64>], k: usize, max_iters: usize, rng: &mut Rng) -> KMeans {
    if points.is_empty() || k == 0 {
        return KMeans { centres: vec![], assignment: vec![0; points.len()] };
    }
    let k = k.min(points.len());
    let mut centres = vec![points[rng.int(0, points.len() as i64 - 1) as usize].clone()];
    while centres.len() < k {
        let w: Vec<f64> = points
            .iter()
            .map(|p| centres.iter().map(|c| dist2(p, c)).fold(f64::INFINITY, f64::min))
            .collect();
        let total: f64 = w.iter().sum();
        if total <= 0.0 {
            break;
        }
        let mut u = rng.uniform(0.0, total);
        let mut pick = points.len() - 1;
        for (i, wi) in w.iter().enumerate() {
            if u < *wi {
                pick = i;
                break;
            }
            u -= wi;
        }
        centres.push(points[pick].clone());
    }
    let mut assignment = vec![0; points.len()];
    for _ in 0..max_iters.max(1) {
        let mut changed = false;
        for (i, p) in points.iter().enumerate() {
            let a = (0..centres.len())
                .min_by(|&x, &y| dist2(p, &centres[x]).total_cmp(&dist2(p, &centres[y])))
                .unwrap_or(0);
            if a != assignment[i] {
                assignment[i] = a;
                changed = true;
            }
        }
        for (c, centre) in centres.iter_mut().enumerate() {
            let members: Vec<&Vec<f64>> =
                points.iter().zip(&assignment).filter(|(_, a)| **a == c).map(|(p, _)| p).collect();
            if !members.is_empty() {
                for (d, v) in centre.iter_mut().enumerate() {
                    *v = members.iter().map(|p| p[d]).sum::<f64>() / members.len() as f64;
                }
            }
        }
        if !changed {
            break;
        }
    }
    KMeans { centres, assignment }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn separates_clear_clusters_and_handles_few_points() {
        let mut rng = Rng::new(1);
        let points: Vec<Vec<f64>> = (0..60)
            .map(|i| {
                let c = (i % 3) as f64 * 10.0;
                vec![c + rng.normal() * 0.1, -c + rng.normal() * 0.1]
            })
            .collect();
        let km = kmeans(&points, 3, 100, &mut Rng::new(2));
        assert_eq!(km.centres.len(), 3);
        for i in 0..60 {
            assert_eq!(km.assignment[i], km.assignment[i % 3], "point {i}");
        }
        let two = kmeans(&points[..2], 5, 100, &mut Rng::new(2));
        assert_eq!(two.centres.len(), 2);
        let same = kmeans(&[vec![1.0], vec![1.0], vec![1.0]], 2, 100, &mut Rng::new(2));
        assert_eq!((same.centres.len(), same.assignment), (1, vec![0, 0, 0]));
    }
}
