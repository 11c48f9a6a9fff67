//! Rigid pose from T-NOCS correspondences (thesis Table 3.3): each observed point and its
//! predicted canonical coordinate are a correspondence; RANSAC over Umeyama similarities
//! (inlier threshold 0.015, as the reference) gives the object's pose in the sensor frame.

use motionkit_base::Rng;
use motionkit_geometry::align::{RansacConfig, Similarity, ransac, rotation_error_degrees};
use serde::Serialize;

use crate::canonicalize::Canonicalized;

/// The reference's RANSAC settings.
pub const RANSAC: RansacConfig = RansacConfig { iterations: 200, threshold: 0.015 };

/// The pose (NOCS -> sensor) of each frame; `None` where RANSAC found no fit.
pub fn estimate_poses(c: &Canonicalized, seed: u64) -> Vec<Option<(Similarity, usize)>> {
    c.points
        .iter()
        .zip(&c.tnocs)
        .enumerate()
        .map(|(f, (points, tnocs))| {
            let a: Vec<[f64; 3]> =
                tnocs.iter().map(|p| [p[0] as f64, p[1] as f64, p[2] as f64]).collect();
            let b: Vec<[f64; 3]> = points.iter().map(|p| p.map(f64::from)).collect();
            let mut rng = Rng::for_item(seed, &format!("pose{f}"));
            ransac(&a, &b, RANSAC, |n| rng.int(0, n as i64 - 1) as usize)
                .map(|(s, inliers)| (s, inliers.len()))
        })
        .collect()
}

/// Errors of one frame's pose against the truth.
#[derive(Clone, Debug, Serialize)]
pub struct PoseErrors {
    pub frame: usize,
    /// Distance between the estimated and true positions of the NOCS centre.
    pub translation: f64,
    pub rotation_degrees: f64,
    /// Mean distance between the true canonical points placed by each pose.
    pub point: f64,
    pub scale: f64,
    pub inliers: usize,
}

fn apply4(m: &[[f64; 4]; 4], p: [f64; 3]) -> [f64; 3] {
    std::array::from_fn(|r| m[r][0] * p[0] + m[r][1] * p[1] + m[r][2] * p[2] + m[r][3])
}

/// Score `estimate` against the true NOCS -> sensor transform `truth` using the frame's true
/// canonical points.
pub fn pose_errors(
    frame: usize,
    estimate: &Similarity,
    inliers: usize,
    truth: &[[f64; 4]; 4],
    nocs: &[[f32; 3]],
) -> PoseErrors {
    let centre = [0.5, 0.5, 0.5];
    let d = |a: [f64; 3], b: [f64; 3]| ((0..3).map(|k| (a[k] - b[k]).powi(2)).sum::<f64>()).sqrt();
    let true_rotation = [
        [truth[0][0], truth[0][1], truth[0][2]],
        [truth[1][0], truth[1][1], truth[1][2]],
        [truth[2][0], truth[2][1], truth[2][2]],
    ];
    let point = nocs
        .iter()
        .map(|p| {
            let p = p.map(f64::from);
            d(estimate.apply(p), apply4(truth, p))
        })
        .sum::<f64>()
        / nocs.len().max(1) as f64;
    PoseErrors {
        frame,
        translation: d(estimate.apply(centre), apply4(truth, centre)),
        rotation_degrees: rotation_error_degrees(&estimate.rotation, &true_rotation),
        point,
        scale: estimate.scale,
        inliers,
    }
}
