//! Collision clustering and labelling (Sec. 4.4.1): the adversary's direction and heading in
//! the planner's frame at the collision, clustered with k-means and labelled by geometric rules.

use motionkit_core::rng::Rng;
use motionkit_geometry::{Se2, wrap_angle};

use crate::planner::State;

/// `[cos b, sin b, cos h, sin h]`: bearing `b` of the adversary from the planner and its heading
/// `h` relative to the planner's, both in the planner's frame.
pub fn collision_feature(planner: State, adversary: State) -> [f64; 4] {
    let f = Se2::new(planner[0], planner[1], planner[2]);
    let p = f.apply_inv([adversary[0], adversary[1]]);
    let b = p[1].atan2(p[0]);
    let h = wrap_angle(adversary[2] - planner[2]);
    [b.cos(), b.sin(), h.cos(), h.sin()]
}

/// Rule-based label of a feature (or a cluster centre).
pub fn label(f: &[f64; 4]) -> &'static str {
    let b = f[1].atan2(f[0]).to_degrees();
    let h = f[3].atan2(f[2]).to_degrees();
    if b.abs() >= 135.0 {
        return "behind";
    }
    if b.abs() <= 45.0 {
        if h.abs() >= 135.0 {
            "head on"
        } else if h.abs() <= 45.0 {
            "front, same direction"
        } else if h > 0.0 {
            // moving to the planner's left: it came from the right
            "front from right"
        } else {
            "front from left"
        }
    } else if b > 0.0 {
        "side from left"
    } else {
        "side from right"
    }
}

/// k-means (k-means++ seeding, Lloyd iterations; `core::kmeans`). Returns centres and
/// assignments; with fewer points than `k`, every point is its own cluster.
pub fn kmeans(points: &[[f64; 4]], k: usize, seed: u64) -> (Vec<[f64; 4]>, Vec<usize>) {
    let rows: Vec<Vec<f64>> = points.iter().map(|p| p.to_vec()).collect();
    let km = motionkit_core::kmeans::kmeans(&rows, k, 100, &mut Rng::derive(seed, 10));
    let centres = km.centres.iter().map(|c| [c[0], c[1], c[2], c[3]]).collect();
    (centres, km.assignment)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn labels_follow_the_geometry() {
        let ego = [0.0, 0.0, 0.0, 10.0];
        // oncoming car straight ahead
        assert_eq!(
            label(&collision_feature(ego, [5.0, 0.0, std::f64::consts::PI, 10.0])),
            "head on"
        );
        // car behind, same direction
        assert_eq!(label(&collision_feature(ego, [-5.0, 0.0, 0.0, 10.0])), "behind");
        // car ahead moving left (heading +90 deg): came from the right
        assert_eq!(label(&collision_feature(ego, [4.0, -0.5, 1.57, 5.0])), "front from right");
        assert_eq!(label(&collision_feature(ego, [4.0, 0.5, -1.57, 5.0])), "front from left");
        assert_eq!(label(&collision_feature(ego, [0.0, 2.0, 0.3, 5.0])), "side from left");
        // the frame is the planner's: rotate everything by 1 rad and nothing changes
        let r = |s: [f64; 4]| {
            let (c, si) = (1f64.cos(), 1f64.sin());
            [c * s[0] - si * s[1], si * s[0] + c * s[1], s[2] + 1.0, s[3]]
        };
        assert_eq!(
            label(&collision_feature(r(ego), r([5.0, 0.0, std::f64::consts::PI, 10.0]))),
            "head on"
        );
    }

    #[test]
    fn kmeans_separates_groups_deterministically() {
        let mut pts = vec![];
        for i in 0..20 {
            let e = i as f64 * 0.01;
            pts.push([1.0 - e, e, -1.0, 0.0]);
            pts.push([-1.0, e, 1.0 - e, 0.0]);
            pts.push([0.0, 1.0, e, 1.0]);
        }
        let (c, a) = kmeans(&pts, 3, 7);
        assert_eq!(c.len(), 3);
        for g in 0..3 {
            let first = a[g];
            assert!((0..20).all(|i| a[i * 3 + g] == first), "group {g} split");
        }
        assert_ne!(a[0], a[1]);
        assert_ne!(a[1], a[2]);
        assert_eq!(kmeans(&pts, 3, 7).1, a);
        assert_eq!(kmeans(&pts[..2], 10, 1).0.len(), 2);
    }
}
