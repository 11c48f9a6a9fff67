//! Paths to follow: the reference's procedural generator (pacer.md §8) and user paths.
//!
//! A path is a polyline of vertices every `dt` seconds, linearly interpolated; past its last
//! vertex it stays there. The generator starts at the given point with a uniform heading and
//! speed, then at every 0.1 s vertex turns by up to `turn_rate_max * dt` (with probability
//! `sharp_turn_prob` by a uniform angle in (-pi, pi) instead) and changes speed by up to
//! `accel_max * dt`, clipped to `[speed_min, speed_max]`.

use motionkit_base::Rng;
use serde::{Deserialize, Serialize};

/// Settings of the procedural generator.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrajectoryConfig {
    pub vertices: usize,
    pub dt: f64,
    pub speed_min: f64,
    pub speed_max: f64,
    pub accel_max: f64,
    pub turn_rate_max: f64,
    pub sharp_turn_prob: f64,
}

impl Default for TrajectoryConfig {
    fn default() -> Self {
        TrajectoryConfig {
            vertices: 101,
            dt: 0.1,
            speed_min: 0.0,
            speed_max: 3.0,
            accel_max: 2.0,
            turn_rate_max: 2.0,
            sharp_turn_prob: 0.02,
        }
    }
}

/// A path in the ground plane.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Path2 {
    pub dt: f64,
    pub points: Vec<[f64; 2]>,
}

impl Path2 {
    /// The point at time `t` (seconds from the path's start).
    pub fn at(&self, t: f64) -> [f64; 2] {
        let n = self.points.len();
        let s = (t / self.dt).max(0.0);
        let i = s.floor() as usize;
        if i + 1 >= n {
            return self.points[n - 1];
        }
        let f = s - i as f64;
        let (a, b) = (self.points[i], self.points[i + 1]);
        [a[0] + f * (b[0] - a[0]), a[1] + f * (b[1] - a[1])]
    }

    pub fn duration(&self) -> f64 {
        (self.points.len().max(1) - 1) as f64 * self.dt
    }

    /// Mean speed over the path.
    pub fn mean_speed(&self) -> f64 {
        let len: f64 = self
            .points
            .windows(2)
            .map(|w| ((w[1][0] - w[0][0]).powi(2) + (w[1][1] - w[0][1]).powi(2)).sqrt())
            .sum();
        len / self.duration().max(1e-9)
    }
}

impl TrajectoryConfig {
    /// A random path from `start`.
    pub fn generate(&self, start: [f64; 2], rng: &mut Rng) -> Path2 {
        use std::f64::consts::PI;
        let mut heading = rng.uniform(-PI, PI);
        let mut speed = rng.uniform(self.speed_min, self.speed_max);
        let mut points = Vec::with_capacity(self.vertices);
        let mut p = start;
        points.push(p);
        for _ in 1..self.vertices {
            if rng.bernoulli(self.sharp_turn_prob) {
                heading += rng.uniform(-PI, PI);
            } else {
                heading += rng.uniform(-1.0, 1.0) * self.turn_rate_max * self.dt;
            }
            speed = (speed + rng.uniform(-1.0, 1.0) * self.accel_max * self.dt)
                .clamp(self.speed_min, self.speed_max);
            p = [p[0] + speed * self.dt * heading.cos(), p[1] + speed * self.dt * heading.sin()];
            points.push(p);
        }
        Path2 { dt: self.dt, points }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn generated_paths_keep_their_speed_bounds_and_interpolate() {
        let cfg = TrajectoryConfig { speed_max: 2.0, ..Default::default() };
        for seed in 0..20 {
            let p = cfg.generate([1.0, -2.0], &mut Rng::new(seed));
            assert_eq!(p.points.len(), 101);
            assert_eq!(p.at(0.0), [1.0, -2.0]);
            for w in p.points.windows(2) {
                let step = ((w[1][0] - w[0][0]).powi(2) + (w[1][1] - w[0][1]).powi(2)).sqrt();
                assert!(step <= 2.0 * 0.1 + 1e-12);
            }
            let mid = p.at(0.15);
            for a in 0..2 {
                assert!((mid[a] - 0.5 * (p.points[1][a] + p.points[2][a])).abs() < 1e-12);
            }
            assert_eq!(p.at(99.0), p.points[100]);
        }
    }
}
