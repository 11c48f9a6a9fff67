//! A static 3D k-d tree for nearest-neighbour queries (point-cloud data terms, Chamfer
//! distances).

use crate::rot3::V3;

/// A k-d tree over a fixed set of points; queries return indices into that set.
#[derive(Clone, Debug)]
pub struct KdTree {
    points: Vec<V3>,
    /// Point indices in tree order: each range longer than `LEAF` has its median in the
    /// middle, split on axis `depth % 3`.
    order: Vec<usize>,
}

impl KdTree {
    pub fn new(points: &[V3]) -> KdTree {
        let mut order: Vec<usize> = (0..points.len()).collect();
        build(points, &mut order, 0);
        KdTree { points: points.to_vec(), order }
    }

    pub fn len(&self) -> usize {
        self.points.len()
    }

    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }

    /// The index of the point nearest to `q` and its squared distance (None when empty).
    pub fn nearest(&self, q: V3) -> Option<(usize, f64)> {
        let mut best = (usize::MAX, f64::INFINITY);
        self.search(q, 0, self.order.len(), 0, &mut best);
        (best.0 != usize::MAX).then_some(best)
    }

    fn search(&self, q: V3, lo: usize, hi: usize, depth: usize, best: &mut (usize, f64)) {
        if hi - lo <= LEAF {
            for &i in &self.order[lo..hi] {
                let p = self.points[i];
                let d2 = (0..3).map(|k| (p[k] - q[k]).powi(2)).sum::<f64>();
                if d2 < best.1 || (d2 == best.1 && i < best.0) {
                    *best = (i, d2);
                }
            }
            return;
        }
        let mid = lo + (hi - lo) / 2;
        let i = self.order[mid];
        let p = self.points[i];
        let d2 = (0..3).map(|k| (p[k] - q[k]).powi(2)).sum::<f64>();
        if d2 < best.1 || (d2 == best.1 && i < best.0) {
            *best = (i, d2);
        }
        let axis = depth % 3;
        let diff = q[axis] - p[axis];
        let (near, far) =
            if diff < 0.0 { ((lo, mid), (mid + 1, hi)) } else { ((mid + 1, hi), (lo, mid)) };
        self.search(q, near.0, near.1, depth + 1, best);
        if diff * diff <= best.1 {
            self.search(q, far.0, far.1, depth + 1, best);
        }
    }
}

/// Ranges of at most this many points are searched exhaustively.
const LEAF: usize = 12;

fn build(points: &[V3], order: &mut [usize], depth: usize) {
    if order.len() <= LEAF {
        return;
    }
    let axis = depth % 3;
    let mid = order.len() / 2;
    order.select_nth_unstable_by(mid, |a, b| points[*a][axis].total_cmp(&points[*b][axis]));
    let (left, right) = order.split_at_mut(mid);
    build(points, left, depth + 1);
    build(points, &mut right[1..], depth + 1);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nearest_agrees_with_brute_force() {
        // a deterministic scatter
        let pts: Vec<V3> = (0..500)
            .map(|i| {
                let f = i as f64;
                [(f * 0.731).sin() * 2.0, (f * 1.377).cos(), (f * 0.193).sin() * 0.5]
            })
            .collect();
        let tree = KdTree::new(&pts);
        for k in 0..200 {
            let f = k as f64;
            let q = [(f * 0.37).cos() * 2.5, (f * 0.91).sin() * 1.2, (f * 0.11).cos()];
            let brute = pts
                .iter()
                .enumerate()
                .map(|(i, p)| (i, (0..3).map(|a| (p[a] - q[a]).powi(2)).sum::<f64>()))
                .min_by(|a, b| a.1.total_cmp(&b.1).then(a.0.cmp(&b.0)))
                .unwrap();
            assert_eq!(tree.nearest(q).unwrap(), brute);
        }
        assert!(KdTree::new(&[]).nearest([0.0; 3]).is_none());
    }
}
