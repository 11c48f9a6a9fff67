//! Polygons and oriented boxes: area, point-in-polygon, convex clipping, box overlap area and IoU,
//! disk approximations.

use serde::{Deserialize, Serialize};

use crate::P2;
use crate::se2::Se2;

/// A simple polygon given by its vertices (either orientation, not closed).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Polygon {
    pub points: Vec<P2>,
}

impl Polygon {
    pub fn new(points: Vec<P2>) -> Self {
        Self { points }
    }

    /// Regular `n`-gon approximation of an ellipse with semi-axes `a`, `b`, rotated by `theta`.
    pub fn ellipse(center: P2, a: f64, b: f64, theta: f64, n: usize) -> Self {
        let pose = Se2::new(center[0], center[1], theta);
        Self::new(
            (0..n)
                .map(|i| {
                    let t = std::f64::consts::TAU * i as f64 / n as f64;
                    pose.apply([a * t.cos(), b * t.sin()])
                })
                .collect(),
        )
    }

    /// Signed area (positive for counter-clockwise vertices).
    pub fn signed_area(&self) -> f64 {
        let n = self.points.len();
        (0..n)
            .map(|i| {
                let (p, q) = (self.points[i], self.points[(i + 1) % n]);
                p[0] * q[1] - q[0] * p[1]
            })
            .sum::<f64>()
            * 0.5
    }

    pub fn area(&self) -> f64 {
        self.signed_area().abs()
    }

    /// Even-odd rule containment test.
    pub fn contains(&self, p: P2) -> bool {
        let n = self.points.len();
        let mut inside = false;
        let mut j = n.wrapping_sub(1);
        for i in 0..n {
            let (a, b) = (self.points[i], self.points[j]);
            if (a[1] > p[1]) != (b[1] > p[1])
                && p[0] < (b[0] - a[0]) * (p[1] - a[1]) / (b[1] - a[1]) + a[0]
            {
                inside = !inside;
            }
            j = i;
        }
        inside
    }

    /// Axis-aligned bounds `(min, max)`.
    pub fn bounds(&self) -> (P2, P2) {
        let mut lo = [f64::INFINITY; 2];
        let mut hi = [f64::NEG_INFINITY; 2];
        for p in &self.points {
            for k in 0..2 {
                lo[k] = lo[k].min(p[k]);
                hi[k] = hi[k].max(p[k]);
            }
        }
        (lo, hi)
    }

    /// Distance from `p` to the polygon boundary.
    pub fn boundary_distance(&self, p: P2) -> f64 {
        let n = self.points.len();
        (0..n)
            .map(|i| seg_dist(p, self.points[i], self.points[(i + 1) % n]))
            .fold(f64::INFINITY, f64::min)
    }

    /// Counter-clockwise copy.
    pub fn ccw(&self) -> Polygon {
        let mut p = self.clone();
        if p.signed_area() < 0.0 {
            p.points.reverse();
        }
        p
    }

    /// Intersection of two convex polygons (Sutherland-Hodgman).
    pub fn clip_convex(&self, clip: &Polygon) -> Polygon {
        let clip = clip.ccw();
        let mut out = self.ccw().points;
        let m = clip.points.len();
        for i in 0..m {
            if out.is_empty() {
                break;
            }
            let (a, b) = (clip.points[i], clip.points[(i + 1) % m]);
            let inside = |p: P2| cross(sub(b, a), sub(p, a)) >= 0.0;
            let input = std::mem::take(&mut out);
            let k = input.len();
            for j in 0..k {
                let (p, q) = (input[j], input[(j + 1) % k]);
                let (pi, qi) = (inside(p), inside(q));
                if pi {
                    out.push(p);
                }
                if pi != qi {
                    out.push(line_intersect(p, q, a, b));
                }
            }
        }
        Polygon::new(out)
    }
}

fn sub(a: P2, b: P2) -> P2 {
    [a[0] - b[0], a[1] - b[1]]
}
fn cross(a: P2, b: P2) -> f64 {
    a[0] * b[1] - a[1] * b[0]
}
fn line_intersect(p: P2, q: P2, a: P2, b: P2) -> P2 {
    let r = sub(q, p);
    let s = sub(b, a);
    let den = cross(r, s);
    if den.abs() < 1e-15 {
        return p;
    }
    let t = cross(sub(a, p), s) / den;
    [p[0] + t * r[0], p[1] + t * r[1]]
}

/// Distance from point `p` to segment `ab`.
pub fn seg_dist(p: P2, a: P2, b: P2) -> f64 {
    let ab = sub(b, a);
    let l2 = ab[0] * ab[0] + ab[1] * ab[1];
    let t = if l2 > 0.0 { ((p[0] - a[0]) * ab[0] + (p[1] - a[1]) * ab[1]) / l2 } else { 0.0 }
        .clamp(0.0, 1.0);
    let c = [a[0] + t * ab[0], a[1] + t * ab[1]];
    ((p[0] - c[0]).powi(2) + (p[1] - c[1]).powi(2)).sqrt()
}

/// An oriented rectangle: centre, heading (of the length axis), length and width.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct OrientedBox {
    pub center: P2,
    pub heading: f64,
    pub length: f64,
    pub width: f64,
}

impl OrientedBox {
    pub fn new(center: P2, heading: f64, length: f64, width: f64) -> Self {
        Self { center, heading, length, width }
    }

    pub fn pose(&self) -> Se2 {
        Se2::new(self.center[0], self.center[1], self.heading)
    }

    /// Corners, counter-clockwise: front-right, front-left, rear-left, rear-right.
    pub fn corners(&self) -> [P2; 4] {
        let (l, w) = (self.length / 2.0, self.width / 2.0);
        let p = self.pose();
        [p.apply([l, -w]), p.apply([l, w]), p.apply([-l, w]), p.apply([-l, -w])]
    }

    pub fn polygon(&self) -> Polygon {
        Polygon::new(self.corners().to_vec())
    }

    pub fn area(&self) -> f64 {
        self.length * self.width
    }

    pub fn contains(&self, p: P2) -> bool {
        let q = self.pose().apply_inv(p);
        q[0].abs() <= self.length / 2.0 && q[1].abs() <= self.width / 2.0
    }

    /// Area of the intersection with another box.
    pub fn overlap_area(&self, other: &OrientedBox) -> f64 {
        self.polygon().clip_convex(&other.polygon()).area()
    }

    /// Intersection over union.
    pub fn iou(&self, other: &OrientedBox) -> f64 {
        let i = self.overlap_area(other);
        let u = self.area() + other.area() - i;
        if u > 0.0 { i / u } else { 0.0 }
    }

    /// `n` disks of radius `width/2` spaced evenly along the length axis, covering the box.
    /// Returns centres in the world and the common radius.
    pub fn disks(&self, n: usize) -> (Vec<P2>, f64) {
        let r = self.width / 2.0;
        let p = self.pose();
        let span = (self.length - self.width).max(0.0);
        let c = (0..n)
            .map(|i| {
                let t = if n == 1 { 0.0 } else { -span / 2.0 + span * i as f64 / (n - 1) as f64 };
                p.apply([t, 0.0])
            })
            .collect();
        (c, r)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn polygon_area_and_containment() {
        let sq = Polygon::new(vec![[0.0, 0.0], [2.0, 0.0], [2.0, 2.0], [0.0, 2.0]]);
        assert!((sq.area() - 4.0).abs() < 1e-12);
        assert!(sq.contains([1.0, 1.0]) && !sq.contains([2.5, 1.0]) && !sq.contains([-0.1, 1.0]));
        let tri = Polygon::new(vec![[0.0, 0.0], [4.0, 0.0], [0.0, 3.0]]);
        assert!((tri.area() - 6.0).abs() < 1e-12);
        assert!(tri.contains([1.0, 1.0]) && !tri.contains([3.0, 2.0]));
        // concave L-shape
        let l = Polygon::new(vec![
            [0.0, 0.0],
            [2.0, 0.0],
            [2.0, 1.0],
            [1.0, 1.0],
            [1.0, 2.0],
            [0.0, 2.0],
        ]);
        assert!((l.area() - 3.0).abs() < 1e-12);
        assert!(l.contains([0.5, 1.5]) && !l.contains([1.5, 1.5]));
        assert!((sq.boundary_distance([1.0, 0.5]) - 0.5).abs() < 1e-12);
        let e = Polygon::ellipse([0.0, 0.0], 2.0, 1.0, 0.0, 256);
        assert!((e.area() - std::f64::consts::PI * 2.0).abs() < 1e-3);
    }

    #[test]
    fn box_corners_overlap_and_iou() {
        let a = OrientedBox::new([0.0, 0.0], 0.0, 4.0, 2.0);
        let c = a.corners();
        assert!((c[0][0] - 2.0).abs() < 1e-12 && (c[0][1] + 1.0).abs() < 1e-12);
        assert!((a.iou(&a) - 1.0).abs() < 1e-12);
        // shifted by half its length: overlap 2x2 = 4, union 12
        let b = OrientedBox::new([2.0, 0.0], 0.0, 4.0, 2.0);
        assert!((a.overlap_area(&b) - 4.0).abs() < 1e-9);
        assert!((a.iou(&b) - 4.0 / 12.0).abs() < 1e-9);
        // disjoint
        assert_eq!(a.overlap_area(&OrientedBox::new([10.0, 0.0], 0.3, 4.0, 2.0)), 0.0);
        // a square rotated by 45 degrees over itself: octagon of area 8(sqrt2 - 1)
        let s = OrientedBox::new([0.0, 0.0], 0.0, 2.0, 2.0);
        let r = OrientedBox::new([0.0, 0.0], std::f64::consts::FRAC_PI_4, 2.0, 2.0);
        assert!((s.overlap_area(&r) - 8.0 * (2f64.sqrt() - 1.0)).abs() < 1e-9);
        assert!(a.contains([1.9, 0.9]) && !a.contains([1.9, 1.1]));
    }

    #[test]
    fn disks_cover_the_box() {
        let b = OrientedBox::new([1.0, 2.0], 0.4, 4.5, 1.8);
        let (c, r) = b.disks(5);
        assert_eq!(c.len(), 5);
        assert!((r - 0.9).abs() < 1e-12);
        // the box centre line is covered and the end disks touch the box ends
        let front = b.pose().apply([2.25, 0.0]);
        let d = ((c[4][0] - front[0]).powi(2) + (c[4][1] - front[1]).powi(2)).sqrt();
        assert!((d - r).abs() < 1e-9);
        for k in 0..=20 {
            let t = -2.25 + 4.5 * k as f64 / 20.0;
            let p = b.pose().apply([t, 0.0]);
            assert!(
                c.iter()
                    .any(|q| ((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2)).sqrt() <= r + 1e-9)
            );
        }
    }
}
