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
    /// Median distance between the true canonical points placed by each pose (the thesis:
    /// the median distance to the input points, which the true pose places exactly).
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
    let mut distances: Vec<f64> = nocs
        .iter()
        .map(|p| {
            let p = p.map(f64::from);
            d(estimate.apply(p), apply4(truth, p))
        })
        .collect();
    distances.sort_by(f64::total_cmp);
    let point = distances.get(distances.len() / 2).copied().unwrap_or(f64::NAN);
    PoseErrors {
        frame,
        translation: d(estimate.apply(centre), apply4(truth, centre)),
        rotation_degrees: rotation_error_degrees(&estimate.rotation, &true_rotation),
        point,
        scale: estimate.scale,
        inliers,
    }
}

/// Pose every frame of a rendered sequence from T-NOCS predicted by `model` on its first
/// `points` points, scored against the truth; frames RANSAC could not fit are counted.
pub fn pose_rendered(
    model: &crate::tpointnet::TPointNet,
    seq: &motionkit_data::objects::ObjectSequence,
    points: usize,
    seed: u64,
) -> (Vec<PoseErrors>, usize) {
    let (c, _, truth) = crate::canonicalize::canonicalize_rendered(model, seq, points);
    pose_canonicalized(&c, &truth, seq, seed)
}

/// [`pose_rendered`] from a canonicalization `c` of `seq` already made, with the true NOCS
/// `truth[T][N]` of its points.
pub fn pose_canonicalized(
    c: &Canonicalized,
    truth: &[Vec<[f32; 3]>],
    seq: &motionkit_data::objects::ObjectSequence,
    seed: u64,
) -> (Vec<PoseErrors>, usize) {
    let mut errors = Vec::new();
    let mut failed = 0;
    for (f, e) in estimate_poses(c, seed).iter().enumerate() {
        match e {
            Some((s, inliers)) => {
                errors.push(pose_errors(f, s, *inliers, &seq.nocs_to_points[f], &truth[f]))
            }
            None => failed += 1,
        }
    }
    (errors, failed)
}

/// The ICP baseline: each frame's true canonical points (one half of its points, without the
/// correspondences) registered onto its observed points (the other half) by multi-start ICP
/// with scale.
pub fn icp_rendered(
    seq: &motionkit_data::objects::ObjectSequence,
    points: usize,
) -> (Vec<PoseErrors>, usize) {
    use motionkit_geometry::align::{IcpConfig, icp_multistart};
    let n = points.min(seq.points_per_frame);
    let config = IcpConfig { iterations: 50, tolerance: 1e-7 };
    let mut errors = Vec::new();
    let mut failed = 0;
    for f in 0..seq.frames {
        let nocs: Vec<[f32; 3]> = (0..n).map(|i| seq.nocs_of(f, i)).collect();
        let source: Vec<[f64; 3]> = nocs.iter().step_by(2).map(|p| p.map(f64::from)).collect();
        let target: Vec<[f64; 3]> =
            (1..n).step_by(2).map(|i| seq.point(f, i).map(f64::from)).collect();
        match icp_multistart(&source, &target, config) {
            Some(fit) => {
                errors.push(pose_errors(f, &fit.transform, 0, &seq.nocs_to_points[f], &nocs))
            }
            None => failed += 1,
        }
    }
    (errors, failed)
}
