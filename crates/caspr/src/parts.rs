//! Semantic chair parts for label propagation across instances (thesis Table 3.5).
//!
//! The thesis propagates ShapeNet's semantic parts (a chair's back, seat, legs and arms). The
//! open chairs motionkit renders carry their modellers' own mesh groups, which name different
//! things in every file, so parts that mean the same across objects are found by a written rule
//! from each object's NOCS points (Y up, +Z the front, see `NOCS_RULE`):
//!
//! 1. the *seat height* is the densest 0.02-high slice of points between 20% and 75% of the
//!    object's height (the seat is the largest horizontal surface there);
//! 2. the *seat slab* spans the slices around it that hold at least a third of the peak's
//!    points, half-thickness clamped to [0.02, 0.08];
//! 3. points inside the slab are **seat**, below it **legs**; above it, points in the rear
//!    quarter of the seat's depth (or behind it) are **back**, the rest **arms**.
//!
//! The rule is fitted per object (its seat height, slab and depth), so propagating labels from
//! one chair to another through canonical space is a real test: the labelled chair's seat
//! height is not the target's.

use serde::Serialize;

/// A semantic part of a chair.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
pub enum ChairPart {
    Legs = 0,
    Seat = 1,
    Back = 2,
    Arms = 3,
}

/// The fitted rule of one chair.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct ChairPartRule {
    pub seat_height: f64,
    pub slab_half_thickness: f64,
    /// The seat's rear and front (5th and 95th percentiles of Z of the seat points).
    pub seat_rear: f64,
    pub seat_front: f64,
}

const SLICE: f64 = 0.02;

impl ChairPartRule {
    /// Fit the rule to an object's NOCS points (any number of partial views together). `None`
    /// when there are too few points to find a seat.
    pub fn fit(points: &[[f32; 3]]) -> Option<ChairPartRule> {
        if points.len() < 16 {
            return None;
        }
        let ys: Vec<f64> = points.iter().map(|p| p[1] as f64).collect();
        let (y0, y1) = ys.iter().fold((f64::MAX, f64::MIN), |(a, b), &y| (a.min(y), b.max(y)));
        let height = (y1 - y0).max(1e-6);
        let bins = (height / SLICE).ceil().max(1.0) as usize;
        let mut count = vec![0usize; bins];
        for &y in &ys {
            count[(((y - y0) / SLICE) as usize).min(bins - 1)] += 1;
        }
        let first = ((0.2 * height) / SLICE) as usize;
        let last = (((0.75 * height) / SLICE) as usize).min(bins - 1).max(first);
        let peak = (first..=last).max_by_key(|&b| (count[b], std::cmp::Reverse(b)))?;
        let (mut lo, mut hi) = (peak, peak);
        while lo > 0 && 3 * count[lo - 1] >= count[peak] {
            lo -= 1;
        }
        while hi + 1 < bins && 3 * count[hi + 1] >= count[peak] {
            hi += 1;
        }
        let seat_height = y0 + (lo + hi + 1) as f64 * 0.5 * SLICE;
        let slab_half_thickness = ((hi + 1 - lo) as f64 * 0.5 * SLICE).clamp(0.02, 0.08);
        let mut seat_z: Vec<f64> = points
            .iter()
            .filter(|p| (p[1] as f64 - seat_height).abs() <= slab_half_thickness)
            .map(|p| p[2] as f64)
            .collect();
        seat_z.sort_by(f64::total_cmp);
        let at = |q: f64| seat_z[((seat_z.len() - 1) as f64 * q).round() as usize];
        Some(ChairPartRule {
            seat_height,
            slab_half_thickness,
            seat_rear: at(0.05),
            seat_front: at(0.95),
        })
    }

    pub fn label(&self, p: [f32; 3]) -> ChairPart {
        let (y, z) = (p[1] as f64, p[2] as f64);
        if y < self.seat_height - self.slab_half_thickness {
            ChairPart::Legs
        } else if y <= self.seat_height + self.slab_half_thickness {
            ChairPart::Seat
        } else if z <= self.seat_rear + 0.25 * (self.seat_front - self.seat_rear) {
            ChairPart::Back
        } else {
            ChairPart::Arms
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use motionkit_data::objects::ObjectSequence;

    /// A chair of boxes, sampled on a grid: four legs to y = 0.45, a seat slab at 0.45..0.5
    /// spanning z 0.2..0.8, a back at z 0.2..0.25 up to 0.95 and one arm at the front right.
    fn box_chair() -> Vec<[f32; 3]> {
        let mut pts = Vec::new();
        let mut fill = |lo: [f32; 3], hi: [f32; 3], step: f32| {
            let n = |a: f32, b: f32| ((b - a) / step).ceil() as usize + 1;
            for i in 0..n(lo[0], hi[0]) {
                for j in 0..n(lo[1], hi[1]) {
                    for k in 0..n(lo[2], hi[2]) {
                        let p = [
                            lo[0] + i as f32 * step,
                            lo[1] + j as f32 * step,
                            lo[2] + k as f32 * step,
                        ];
                        pts.push([p[0].min(hi[0]), p[1].min(hi[1]), p[2].min(hi[2])]);
                    }
                }
            }
        };
        for (x, z) in [(0.2, 0.2), (0.75, 0.2), (0.2, 0.75), (0.75, 0.75)] {
            fill([x, 0.05, z], [x + 0.05, 0.45, z + 0.05], 0.02);
        }
        fill([0.2, 0.45, 0.2], [0.8, 0.5, 0.8], 0.01);
        fill([0.2, 0.5, 0.2], [0.8, 0.95, 0.25], 0.02);
        fill([0.75, 0.5, 0.5], [0.8, 0.65, 0.8], 0.02);
        pts
    }

    #[test]
    fn the_rule_finds_the_seat_and_names_the_parts_of_a_box_chair() {
        let rule = ChairPartRule::fit(&box_chair()).expect("a seat");
        assert!((rule.seat_height - 0.475).abs() < 0.03, "{rule:?}");
        assert!(rule.seat_rear < 0.25 && rule.seat_front > 0.75, "{rule:?}");
        assert_eq!(rule.label([0.22, 0.2, 0.22]), ChairPart::Legs);
        assert_eq!(rule.label([0.5, 0.48, 0.5]), ChairPart::Seat);
        assert_eq!(rule.label([0.5, 0.8, 0.22]), ChairPart::Back);
        assert_eq!(rule.label([0.77, 0.6, 0.7]), ChairPart::Arms);
        // the rule moves with the object: a taller chair's seat is higher
        let taller: Vec<[f32; 3]> =
            box_chair().iter().map(|p| [p[0], 0.1 + 0.9 * p[1], p[2]]).collect();
        let r2 = ChairPartRule::fit(&taller).unwrap();
        assert!(r2.seat_height > rule.seat_height + 0.03, "{r2:?} vs {rule:?}");
        assert!(ChairPartRule::fit(&[[0.5; 3]; 3]).is_none());
    }

    fn chair_sequence(id: &str, points: &[[f32; 3]]) -> ObjectSequence {
        let mut seq = ObjectSequence::empty(id, 0, 2, points.len());
        seq.nocs = points.iter().chain(points).flatten().copied().collect();
        seq
    }

    #[test]
    fn instance_propagation_carries_parts_between_chairs_through_canonical_space() {
        use crate::eval::{Canonical, TestSet, instance_propagation_of};
        let chair = box_chair();
        let taller: Vec<[f32; 3]> = chair.iter().map(|p| [p[0], 0.1 + 0.9 * p[1], p[2]]).collect();
        let run = |clouds: &[&Vec<[f32; 3]>], predicted: &dyn Fn(usize) -> Vec<[f32; 3]>| {
            let sequences: Vec<ObjectSequence> = clouds
                .iter()
                .enumerate()
                .map(|(k, c)| chair_sequence(&format!("chair{k}"), c))
                .collect();
            let canonical: Vec<Canonical> = (0..clouds.len())
                .map(|k| Canonical {
                    predicted: vec![predicted(k); 2],
                    truth: vec![clouds[k].clone(); 2],
                })
                .collect();
            let test = TestSet { category: "chairs".into(), deforming: false, sequences };
            instance_propagation_of(&test, &canonical, 7).expect("a row").row
        };
        // identical chairs and a perfect canonicalizer: every point keeps its part
        let same = run(&[&chair, &chair, &chair], &|_| chair.clone());
        assert_eq!((same.total_acc, same.known_acc, same.frames), (1.0, 1.0, 4));
        // a different chair: parts near the other seat height are mislabelled
        let mixed = run(&[&chair, &taller, &chair, &taller], &|k| {
            if k % 2 == 0 { chair.clone() } else { taller.clone() }
        });
        assert!(mixed.known_acc < 0.99 && mixed.known_acc > 0.5, "{mixed:?}");
        // a canonicalizer that scrambles space labels nothing right
        let scrambled = run(&[&chair, &chair, &chair], &|k| {
            if k == 0 {
                chair.clone()
            } else {
                chair.iter().map(|p| [p[0], p[1] + 0.4, p[2]]).collect()
            }
        });
        assert!(scrambled.total_acc < same.total_acc);
    }
}
