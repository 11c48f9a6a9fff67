//! The kinematic bicycle model through which every decoded trajectory passes.
//!
//! State `(x, y, h, s, k)`: position of the box centre, heading, speed and a steering state
//! `k` (yaw rate per unit of `|s| / L`, the reference code's "hdot"). One step of `dt` with
//! controls acceleration `a` and steering rate `u`:
//! ```text
//! k' = clamp(k + u dt, -2 pi, 2 pi)
//! h' = h + dt |s| / L k'
//! s' = clamp(s + a dt, 0, 50)
//! (x', y') = (x, y) + dt s' (cos h', sin h')
//! ```
//! with `L` the vehicle length. A stopped vehicle cannot turn, and speed never goes negative.
//! The tensor version passes gradients straight through the speed clamp.

use crate::backend::Tensor;

pub const K_MAX: f64 = 2.0 * std::f64::consts::PI;
pub const S_MAX: f64 = 50.0;

/// Host state of one vehicle.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct BikeState {
    pub x: f64,
    pub y: f64,
    pub h: f64,
    pub s: f64,
    pub k: f64,
}

impl BikeState {
    pub fn step(self, a: f64, u: f64, length: f64, dt: f64) -> BikeState {
        let k = (self.k + u * dt).clamp(-K_MAX, K_MAX);
        let h = self.h + dt * self.s.abs() / length * k;
        let s = (self.s + a * dt).clamp(0.0, S_MAX);
        BikeState { x: self.x + dt * s * h.cos(), y: self.y + dt * s * h.sin(), h, s, k }
    }

    /// Steering state that reproduces the yaw change `dh` over `dt` at speed `s`.
    pub fn k_from_yaw(dh: f64, s: f64, length: f64, dt: f64) -> f64 {
        (dh * length / (dt * s.max(1.0))).clamp(-K_MAX, K_MAX)
    }

    pub fn xyhs(&self) -> [f64; 4] {
        [self.x, self.y, self.h, self.s]
    }
}

/// Tensor state: every field has the same shape `[R]` (one row per vehicle).
#[derive(Clone, Debug)]
pub struct BikeTensor {
    pub x: Tensor<1>,
    pub y: Tensor<1>,
    pub h: Tensor<1>,
    pub s: Tensor<1>,
    pub k: Tensor<1>,
}

impl BikeTensor {
    /// One differentiable step; `length` is `[R]`.
    pub fn step(&self, a: Tensor<1>, u: Tensor<1>, length: &Tensor<1>, dt: f64) -> BikeTensor {
        let k = (self.k.clone() + u * dt).clamp(-K_MAX, K_MAX);
        let h = self.h.clone() + self.s.clone() * k.clone() / length.clone() * dt;
        // clamp in the forward pass, identity gradient (straight-through): a vehicle braking
        // to a stop still gets a learning signal for when it starts again
        let raw = self.s.clone() + a * dt;
        let s = raw.clone() + (raw.clone().clamp(0.0, S_MAX) - raw).detach();
        let x = self.x.clone() + s.clone() * h.clone().cos() * dt;
        let y = self.y.clone() + s.clone() * h.clone().sin() * dt;
        BikeTensor { x, y, h, s, k }
    }
}

/// Roll controls `[R, T, 2]` (acceleration, steering rate) out from `init`; returns states
/// `[R, T, 4]` = `(x, y, h, s)` after each step.
pub fn bicycle_states(
    init: &BikeTensor,
    controls: Tensor<3>,
    length: &Tensor<1>,
    dt: f64,
) -> Tensor<3> {
    let [r, t, _] = controls.dims();
    let mut st = init.clone();
    let mut out = Vec::with_capacity(t);
    for i in 0..t {
        let c = controls.clone().narrow(1, i, 1).reshape([r, 2]);
        st = st.step(
            c.clone().narrow(1, 0, 1).reshape([r]),
            c.narrow(1, 1, 1).reshape([r]),
            length,
            dt,
        );
        out.push(Tensor::stack::<2>(
            vec![st.x.clone(), st.y.clone(), st.h.clone(), st.s.clone()],
            1,
        ));
    }
    Tensor::stack(out, 1)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::backend::{cpu, tensor, to_vec};

    #[test]
    fn straight_turning_and_stopped_vehicles() {
        // constant speed straight line
        let mut s = BikeState { x: 0.0, y: 0.0, h: 0.0, s: 10.0, k: 0.0 };
        for _ in 0..4 {
            s = s.step(0.0, 0.0, 4.5, 0.5);
        }
        assert!((s.x - 20.0).abs() < 1e-12 && s.y.abs() < 1e-12);
        // braking never reverses
        let s2 = s.step(-100.0, 0.0, 4.5, 0.5);
        assert_eq!(s2.s, 0.0);
        assert_eq!((s2.x, s2.y), (s.x, s.y));
        // a stopped car does not turn, however hard it steers
        let s3 = s2.step(0.0, 5.0, 4.5, 0.5);
        assert_eq!(s3.h, s2.h);
        assert!(s3.k > 0.0);
        // steady steering at speed drives a circle of radius L / k
        let (l, k) = (4.0, 0.4);
        let mut c = BikeState { x: 0.0, y: 0.0, h: 0.0, s: 5.0, k };
        let dt = 0.001;
        for _ in 0..((2.0 * std::f64::consts::PI * l / k / 5.0) / dt).round() as usize {
            c = c.step(0.0, 0.0, l, dt);
        }
        assert!(c.x.abs() < 0.05 && c.y.abs() < 0.05, "full circle returns to start: {c:?}");
        // the steering clamp
        let d = BikeState { x: 0.0, y: 0.0, h: 0.0, s: 1.0, k: 6.0 }.step(0.0, 100.0, 4.0, 0.5);
        assert_eq!(d.k, K_MAX);
    }

    #[test]
    fn tensor_rollout_matches_host() {
        let dev = cpu();
        let init_h = [
            BikeState { x: 1.0, y: -2.0, h: 0.3, s: 7.0, k: 0.1 },
            BikeState { x: 0.0, y: 0.0, h: -1.0, s: 0.5, k: 0.0 },
        ];
        let lens = [4.5, 8.5];
        let ctrl: Vec<f64> = (0..2 * 6 * 2).map(|i| ((i * 37 % 11) as f64 - 5.0) * 0.3).collect();
        let t1 = |v: Vec<f64>| tensor(v.iter().map(|&x| x as f32).collect(), [2], &dev);
        let init = BikeTensor {
            x: t1(init_h.iter().map(|s| s.x).collect()),
            y: t1(init_h.iter().map(|s| s.y).collect()),
            h: t1(init_h.iter().map(|s| s.h).collect()),
            s: t1(init_h.iter().map(|s| s.s).collect()),
            k: t1(init_h.iter().map(|s| s.k).collect()),
        };
        let out = to_vec(bicycle_states(
            &init,
            tensor(ctrl.iter().map(|&x| x as f32).collect(), [2, 6, 2], &dev),
            &t1(lens.to_vec()),
            0.5,
        ));
        for r in 0..2 {
            let mut s = init_h[r];
            for t in 0..6 {
                s = s.step(ctrl[(r * 6 + t) * 2], ctrl[(r * 6 + t) * 2 + 1], lens[r], 0.5);
                for (k, v) in s.xyhs().iter().enumerate() {
                    assert!((out[(r * 6 + t) * 4 + k] as f64 - v).abs() < 1e-3, "r{r} t{t} k{k}");
                }
            }
        }
    }
}
