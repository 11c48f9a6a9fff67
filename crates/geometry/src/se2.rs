//! SE(2) poses: composition, inverse, point transforms, heading-aligned local frames.

use serde::{Deserialize, Serialize};

use crate::P2;

/// Wrap an angle to (-pi, pi].
pub fn wrap_angle(a: f64) -> f64 {
    let t = std::f64::consts::TAU;
    let mut r = a % t;
    if r <= -std::f64::consts::PI {
        r += t;
    } else if r > std::f64::consts::PI {
        r -= t;
    }
    r
}

/// A rigid planar transform: rotate by `theta`, then translate by `(x, y)`.
/// As a pose it maps points of the local frame into the world.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize, Default)]
pub struct Se2 {
    pub x: f64,
    pub y: f64,
    pub theta: f64,
}

impl Se2 {
    pub const IDENTITY: Se2 = Se2 { x: 0.0, y: 0.0, theta: 0.0 };

    pub fn new(x: f64, y: f64, theta: f64) -> Self {
        Self { x, y, theta }
    }

    /// `self * other`: apply `other` first, then `self`.
    pub fn compose(&self, other: &Se2) -> Se2 {
        let [x, y] = self.apply([other.x, other.y]);
        Se2 { x, y, theta: wrap_angle(self.theta + other.theta) }
    }

    pub fn inverse(&self) -> Se2 {
        let (s, c) = self.theta.sin_cos();
        Se2 {
            x: -(c * self.x + s * self.y),
            y: -(-s * self.x + c * self.y),
            theta: wrap_angle(-self.theta),
        }
    }

    /// Local -> world.
    pub fn apply(&self, p: P2) -> P2 {
        let (s, c) = self.theta.sin_cos();
        [c * p[0] - s * p[1] + self.x, s * p[0] + c * p[1] + self.y]
    }

    /// World -> local.
    pub fn apply_inv(&self, p: P2) -> P2 {
        let (s, c) = self.theta.sin_cos();
        let (dx, dy) = (p[0] - self.x, p[1] - self.y);
        [c * dx + s * dy, -s * dx + c * dy]
    }

    /// Rotate a vector (no translation).
    pub fn rotate(&self, v: P2) -> P2 {
        let (s, c) = self.theta.sin_cos();
        [c * v[0] - s * v[1], s * v[0] + c * v[1]]
    }

    /// Express a world pose in this frame.
    pub fn to_local(&self, pose: &Se2) -> Se2 {
        self.inverse().compose(pose)
    }

    /// Express a pose of this frame in the world.
    pub fn to_world(&self, pose: &Se2) -> Se2 {
        self.compose(pose)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: P2, b: P2) -> bool {
        (a[0] - b[0]).abs() < 1e-9 && (a[1] - b[1]).abs() < 1e-9
    }

    #[test]
    fn compose_inverse_and_apply() {
        let a = Se2::new(1.0, 2.0, 0.7);
        let b = Se2::new(-3.0, 0.5, -2.1);
        let p = [0.3, -1.2];
        assert!(close(a.compose(&b).apply(p), a.apply(b.apply(p))));
        let id = a.compose(&a.inverse());
        assert!(id.x.abs() < 1e-12 && id.y.abs() < 1e-12 && id.theta.abs() < 1e-12);
        assert!(close(a.apply_inv(a.apply(p)), p));
        // a quarter turn maps +x to +y
        assert!(close(
            Se2::new(0.0, 0.0, std::f64::consts::FRAC_PI_2).apply([1.0, 0.0]),
            [0.0, 1.0]
        ));
    }

    #[test]
    fn local_frame_puts_agent_at_origin_facing_x() {
        let ego = Se2::new(5.0, -2.0, 2.5);
        let ahead = ego.apply([3.0, 0.0]);
        assert!(close(ego.apply_inv(ahead), [3.0, 0.0]));
        let other = Se2::new(6.0, -1.0, 0.3);
        let l = ego.to_local(&other);
        let back = ego.to_world(&l);
        assert!((back.x - other.x).abs() < 1e-12 && (back.y - other.y).abs() < 1e-12);
        assert!((wrap_angle(back.theta - other.theta)).abs() < 1e-12);
    }

    #[test]
    fn wraps_angles() {
        assert!((wrap_angle(3.0 * std::f64::consts::PI) - std::f64::consts::PI).abs() < 1e-12);
        assert!((wrap_angle(-0.5 - std::f64::consts::TAU) + 0.5).abs() < 1e-12);
    }
}
