//! HuMoR's per-frame state and the canonical frame each transition is modelled in.
//!
//! State (339 numbers, rotations as row-major matrices): root translation 3, its velocity 3,
//! root orientation 9, root angular velocity 3 (world axes), 21 body rotations 189, 22 joint
//! positions 66 and velocities 66. Velocities are central differences at 30 fps (one-sided at
//! clip ends). A transition `x_{t-1} -> x_t` is expressed in the canonical frame of `x_{t-1}`:
//! its root at the origin in x and y (z, the height above the floor, kept), turned about z so
//! that the body's heading points along -Y (anny's facing direction).

use motionkit_core::backend::{Device, Tensor, tensor_f64};
use motionkit_core::rotation::small_matmul;
use motionkit_geometry::rot3::{self, V3};

use crate::data::Clip;

pub const STATE: usize = 339;
pub const TRANS: usize = 0;
pub const TRANS_VEL: usize = 3;
pub const ROOT: usize = 6;
pub const ROOT_VEL: usize = 15;
pub const POSE: usize = 18;
pub const JOINTS: usize = 207;
pub const JOINTS_VEL: usize = 273;
pub const BODY_ROTATIONS: usize = 21;
pub const JOINT_COUNT: usize = 22;

/// The world-frame state of `clip` at `frame`.
pub fn world_state(clip: &Clip, frame: usize) -> Vec<f64> {
    let t = clip.frames();
    let (a, b) = (frame.saturating_sub(1), (frame + 1).min(t - 1));
    let dt = (b - a).max(1) as f64 / crate::data::clip::FPS;
    let vel = |p: V3, q: V3| rot3::scale(rot3::sub(q, p), 1.0 / dt);
    let mut x = Vec::with_capacity(STATE);
    x.extend(clip.trans[frame]);
    x.extend(vel(clip.trans[a], clip.trans[b]));
    x.extend(clip.root_orient[frame].iter().flatten());
    let w = rot3::matrix_to_axis_angle(&rot3::mul(
        &clip.root_orient[b],
        &rot3::transpose(&clip.root_orient[a]),
    ));
    x.extend(rot3::scale(w, 1.0 / dt));
    for r in &clip.pose_body[frame] {
        x.extend(r.iter().flatten());
    }
    for j in &clip.joints[frame] {
        x.extend(j);
    }
    for j in 0..JOINT_COUNT {
        x.extend(vel(clip.joints[a][j], clip.joints[b][j]));
    }
    debug_assert_eq!(x.len(), STATE);
    x
}

/// The canonical frame of a batch of states: `canonical = A (world - origin)` for positions,
/// `A v` for velocities, `A R` for the root orientation.
#[derive(Clone, Debug)]
pub struct Frame {
    /// `[N, 3, 3]`.
    pub rotation: Tensor<3>,
    /// `[N, 1, 3]` (z = 0).
    pub origin: Tensor<3>,
}

impl Frame {
    /// The canonical frame of states `[N, 339]` (computed without gradients). The heading
    /// mixes the body's forward axis and the one implied by its right axis, so that it stays
    /// defined lying face down or on the side.
    pub fn of(x: &Tensor<2>) -> Frame {
        Frame::tracked(&x.clone().detach())
    }

    /// The canonical frame of states `[N, 339]` with gradients flowing into it (test-time
    /// optimization differentiates through the frame of each rolled-out state).
    pub fn tracked(x: &Tensor<2>) -> Frame {
        let x = x.clone();
        let n = x.dims()[0];
        let r = x.clone().narrow(1, ROOT, 9).reshape([n, 3, 3]);
        // forward = R (0, -1, 0) = -column 1; right = R (-1, 0, 0) = -column 0
        let col =
            |c: usize, row: usize| r.clone().narrow(1, row, 1).narrow(2, c, 1).reshape([n, 1]);
        let hx = col(1, 0).neg() + col(0, 1);
        let hy = col(1, 1).neg() - col(0, 0);
        let len = (hx.clone().powi_scalar(2) + hy.clone().powi_scalar(2)).sqrt().clamp_min(1e-9);
        let (ux, uy) = (hx / len.clone(), hy / len);
        let zero = ux.zeros_like();
        let one = zero.clone() + 1.0;
        let rotation = Tensor::cat(
            vec![
                uy.clone().neg(),
                ux.clone(),
                zero.clone(),
                ux.neg(),
                uy.neg(),
                zero.clone(),
                zero.clone(),
                zero.clone(),
                one,
            ],
            1,
        )
        .reshape([n, 3, 3]);
        let origin =
            Tensor::cat(vec![x.clone().narrow(1, TRANS, 2), x.narrow(1, 0, 1).zeros_like()], 1)
                .reshape([n, 1, 3]);
        Frame { rotation, origin }
    }

    fn points(&self, p: Tensor<2>, count: usize, inverse: bool, shift: bool) -> Tensor<2> {
        let n = p.dims()[0];
        let p = p.reshape([n, count, 3]);
        let out = if inverse {
            let v = small_matmul(p, self.rotation.clone());
            if shift { v + self.origin.clone() } else { v }
        } else {
            let p = if shift { p - self.origin.clone() } else { p };
            small_matmul(p, self.rotation.clone().swap_dims(1, 2))
        };
        out.reshape([n, count * 3])
    }

    fn map(&self, x: Tensor<2>, inverse: bool) -> Tensor<2> {
        let n = x.dims()[0];
        let part = |at: usize, len: usize| x.clone().narrow(1, at, len);
        let root = part(ROOT, 9).reshape([n, 3, 3]);
        let a = if inverse { self.rotation.clone().swap_dims(1, 2) } else { self.rotation.clone() };
        Tensor::cat(
            vec![
                self.points(part(TRANS, 3), 1, inverse, true),
                self.points(part(TRANS_VEL, 3), 1, inverse, false),
                small_matmul(a, root).reshape([n, 9]),
                self.points(part(ROOT_VEL, 3), 1, inverse, false),
                part(POSE, BODY_ROTATIONS * 9),
                self.points(part(JOINTS, 66), JOINT_COUNT, inverse, true),
                self.points(part(JOINTS_VEL, 66), JOINT_COUNT, inverse, false),
            ],
            1,
        )
    }

    /// World states `[N, 339]` in this frame.
    pub fn to_canonical(&self, x: Tensor<2>) -> Tensor<2> {
        self.map(x, false)
    }

    /// Canonical states `[N, 339]` back in the world.
    pub fn to_world(&self, x: Tensor<2>) -> Tensor<2> {
        self.map(x, true)
    }
}

/// States of frames `start..start+len` of `clip` as a tensor `[len, 339]`.
pub fn clip_states(clip: &Clip, start: usize, len: usize, device: &Device) -> Tensor<2> {
    let v: Vec<f64> = (start..start + len).flat_map(|f| world_state(clip, f)).collect();
    tensor_f64(v, [len, STATE], device)
}
