//! Point subsets: farthest-point sampling.

use crate::rot3::{self, V3};

/// Indices of `count` points of `points` chosen by farthest-point sampling from point
/// `first`: each next point is the one farthest from those chosen (ties to the lowest index).
/// Deterministic; returns every index when `count >= points.len()`.
pub fn farthest_points(points: &[V3], count: usize, first: usize) -> Vec<usize> {
    if points.is_empty() || count == 0 {
        return Vec::new();
    }
    if count >= points.len() {
        return (0..points.len()).collect();
    }
    let mut nearest = vec![f64::INFINITY; points.len()];
    let mut chosen = Vec::with_capacity(count);
    let mut next = first.min(points.len() - 1);
    for _ in 0..count {
        chosen.push(next);
        let c = points[next];
        let mut best = (f64::NEG_INFINITY, 0);
        for (i, p) in points.iter().enumerate() {
            let d = {
                let e = rot3::sub(*p, c);
                rot3::dot(e, e)
            };
            if d < nearest[i] {
                nearest[i] = d;
            }
            if nearest[i] > best.0 {
                best = (nearest[i], i);
            }
        }
        next = best.1;
    }
    chosen
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn farthest_points_spread_over_clusters() {
        // three clusters of 10 points: 3 samples take one from each
        let mut pts = Vec::new();
        for c in [[0.0, 0.0, 0.0], [5.0, 0.0, 0.0], [0.0, 5.0, 0.0]] {
            for k in 0..10 {
                pts.push([c[0] + 0.01 * k as f64, c[1], c[2]]);
            }
        }
        let mut clusters: Vec<usize> = farthest_points(&pts, 3, 0).iter().map(|i| i / 10).collect();
        clusters.sort();
        assert_eq!(clusters, vec![0, 1, 2]);
        assert_eq!(farthest_points(&pts, 40, 0).len(), 30);
    }
}
