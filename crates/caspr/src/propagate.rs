//! Label propagation over time through canonicalization (thesis Table 3.5): every frame is
//! mapped to T-NOCS; a point takes the label of the nearest labelled point of the first frame
//! in canonical space, or `Unknown` when none is within 0.05 (parts hidden in the first frame).

use motionkit_geometry::kdtree::KdTree;
use serde::Serialize;

/// The reference's distance for a label to carry over.
pub const MAX_DISTANCE: f64 = 0.05;

/// A propagated label: a part index, or unknown.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
pub enum Label {
    Part(u8),
    Unknown,
}

/// Labels of every point of every frame from the labels of frame 0, through predicted canonical
/// coordinates `[T][N]`.
pub fn propagate(canonical: &[Vec<[f32; 3]>], first_labels: &[u8]) -> Vec<Vec<Label>> {
    propagate_from(&canonical[0], first_labels, canonical)
}

/// Labels of every point of `target` `[T][N]` from labelled canonical points `source`: the
/// nearest source point's label, or `Unknown` beyond [`MAX_DISTANCE`].
pub fn propagate_from(
    source: &[[f32; 3]],
    source_labels: &[u8],
    target: &[Vec<[f32; 3]>],
) -> Vec<Vec<Label>> {
    let first: Vec<[f64; 3]> = source.iter().map(|p| p.map(f64::from)).collect();
    let tree = KdTree::new(&first);
    target
        .iter()
        .map(|frame| {
            frame
                .iter()
                .map(|p| match tree.nearest(p.map(f64::from)) {
                    Some((i, d2)) if d2.sqrt() <= MAX_DISTANCE => Label::Part(source_labels[i]),
                    _ => Label::Unknown,
                })
                .collect()
        })
        .collect()
}

/// Per frame: the fraction of points labelled correctly and the fraction left unknown.
#[derive(Clone, Debug, Serialize)]
pub struct FrameAccuracy {
    pub frame: usize,
    pub accuracy: f64,
    pub unknown: f64,
}

pub fn accuracy(labels: &[Vec<Label>], truth: &[Vec<u8>]) -> Vec<FrameAccuracy> {
    labels
        .iter()
        .zip(truth)
        .enumerate()
        .map(|(frame, (l, t))| {
            let n = l.len().max(1) as f64;
            let correct = l.iter().zip(t).filter(|(a, b)| **a == Label::Part(**b)).count() as f64;
            let unknown = l.iter().filter(|a| **a == Label::Unknown).count() as f64;
            FrameAccuracy { frame, accuracy: correct / n, unknown: unknown / n }
        })
        .collect()
}

/// A rendered sequence's labels carried from its first frame through T-NOCS predicted by
/// `model` on the first `points` points of each frame.
pub struct Propagated {
    pub canonicalized: crate::canonicalize::Canonicalized,
    pub labels: Vec<Vec<Label>>,
    /// The true part of every point `[T][N]`.
    pub truth: Vec<Vec<u8>>,
    pub accuracy: Vec<FrameAccuracy>,
}

pub fn propagate_rendered(
    model: &crate::tpointnet::TPointNet,
    seq: &motionkit_data::objects::ObjectSequence,
    points: usize,
) -> Propagated {
    let (c, _, _) = crate::canonicalize::canonicalize_rendered(model, seq, points);
    propagate_canonicalized(c, seq)
}

/// [`propagate_rendered`] from a canonicalization `c` of `seq` already made.
pub fn propagate_canonicalized(
    c: crate::canonicalize::Canonicalized,
    seq: &motionkit_data::objects::ObjectSequence,
) -> Propagated {
    let n = c.points[0].len();
    let per = seq.points_per_frame;
    let truth: Vec<Vec<u8>> =
        (0..seq.frames).map(|f| seq.parts[f * per..f * per + n].to_vec()).collect();
    let canonical: Vec<Vec<[f32; 3]>> =
        c.tnocs.iter().map(|f| f.iter().map(|p| [p[0], p[1], p[2]]).collect()).collect();
    let labels = propagate(&canonical, &truth[0]);
    let accuracy = accuracy(&labels, &truth);
    Propagated { canonicalized: c, labels, truth, accuracy }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn labels_follow_the_nearest_canonical_point_within_reach() {
        let canonical = vec![
            vec![[0.1, 0.1, 0.1], [0.9, 0.9, 0.9]],
            vec![[0.12, 0.1, 0.1], [0.5, 0.5, 0.5], [0.88, 0.9, 0.9]],
        ];
        let labels = propagate(&canonical, &[3, 7]);
        assert_eq!(labels[1], vec![Label::Part(3), Label::Unknown, Label::Part(7)]);
        // the reach is a distance of 0.05, not a squared one
        let near_far = vec![canonical[0].clone(), vec![[0.14, 0.1, 0.1], [0.16, 0.1, 0.1]]];
        assert_eq!(propagate(&near_far, &[3, 7])[1], vec![Label::Part(3), Label::Unknown]);
        let acc = accuracy(&labels, &[vec![3, 7], vec![3, 3, 7]]);
        assert_eq!(acc[0].accuracy, 1.0);
        assert!(
            (acc[1].accuracy - 2.0 / 3.0).abs() < 1e-12
                && (acc[1].unknown - 1.0 / 3.0).abs() < 1e-12
        );
    }
}
