//! Generating motion with the prior: autoregressive rollouts from a start state, sampling
//! `z ~ p(z | x_{t-1})` each step (thesis 2.5.3). HuMoR-Qual feeds the body model's joints
//! (from the decoded rotations) back instead of the decoded joints.

use motionkit_body::io::Motion;
use motionkit_body::{BodyModel, BodyTensors};
use motionkit_core::backend::{Device, Tensor, to_vec_f64};
use motionkit_core::rng::{NormalTensor, Rng};
use motionkit_core::rotation::{matrix_to_rot6d, rot6d_to_matrix};
use motionkit_geometry::rot3::{IDENTITY, Mat3};

use crate::model::Humor;
use crate::state::{BODY_ROTATIONS, Frame, JOINT_COUNT, JOINTS, POSE, ROOT, STATE, TRANS};
use crate::train::body_joints;

/// How a rollout feeds its joints back.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Feedback {
    /// The decoded joints (HuMoR, MVAE).
    Decoded,
    /// The body model's joints of the decoded rotations (HuMoR-Qual).
    BodyModel,
}

/// A rollout of `N` samples: world states and contact probabilities per step.
pub struct Rollout {
    /// `[steps + 1][N, 339]`, the start first.
    pub states: Vec<Tensor<2>>,
    /// `[steps][N, 9]` (empty for models without contacts).
    pub contacts: Vec<Tensor<2>>,
}

/// Re-orthonormalize the rotation blocks of states `[N, 339]`.
pub fn orthonormalize(x: Tensor<2>) -> Tensor<2> {
    let n = x.dims()[0];
    let fix = |at: usize, count: usize| {
        let r = x.clone().narrow(1, at, count * 9).reshape([n * count, 3, 3]);
        rot6d_to_matrix(matrix_to_rot6d(r)).reshape([n, count * 9])
    };
    Tensor::cat(
        vec![
            x.clone().narrow(1, 0, ROOT),
            fix(ROOT, 1),
            x.clone().narrow(1, ROOT + 9, POSE - ROOT - 9),
            fix(POSE, BODY_ROTATIONS),
            x.clone().narrow(1, JOINTS, STATE - JOINTS),
        ],
        1,
    )
}

/// Roll `steps` steps out from world states `start` `[N, 339]`; `betas` `[N, S]`.
pub fn rollout(
    model: &Humor,
    body: &BodyTensors,
    start: Tensor<2>,
    betas: Tensor<2>,
    steps: usize,
    feedback: Feedback,
    rng: &mut Rng,
) -> Rollout {
    let n = start.dims()[0];
    let device: Device = start.device();
    let mut x = start;
    let mut out = Rollout { states: vec![x.clone()], contacts: vec![] };
    for _ in 0..steps {
        let frame = Frame::of(&x);
        let c = frame.to_canonical(x.clone());
        let p = model.prior(c.clone());
        let z = p.rsample(rng.normal_tensor([n, model.latent], &device));
        let dec = model.decode(c, z);
        let mut next = orthonormalize(dec.state);
        if feedback == Feedback::BodyModel {
            let joints = body_joints(body, &next, betas.clone()).reshape([n, JOINT_COUNT * 3]);
            next = Tensor::cat(
                vec![
                    next.clone().narrow(1, 0, JOINTS),
                    joints,
                    next.narrow(1, JOINTS + 66, STATE - JOINTS - 66),
                ],
                1,
            );
        }
        x = frame.to_world(next);
        if let Some(l) = dec.contacts {
            out.contacts.push(burn::tensor::activation::sigmoid(l));
        }
        out.states.push(x.clone());
    }
    out
}

/// Sample `item` of a rollout as a body motion (the 9 bones outside SMPL-22 at rest).
pub fn to_motion(
    rollout: &Rollout,
    item: usize,
    betas: &[f64],
    model: &BodyModel,
    fps: f64,
) -> Motion {
    let smpl = &model.meta.smpl22_bones;
    let mut motion = Motion { betas: betas.to_vec(), fps, translation: vec![], rotations: vec![] };
    for s in &rollout.states {
        let x = to_vec_f64(s.clone().narrow(0, item, 1));
        let mat = |at: usize| -> Mat3 {
            [
                [x[at], x[at + 1], x[at + 2]],
                [x[at + 3], x[at + 4], x[at + 5]],
                [x[at + 6], x[at + 7], x[at + 8]],
            ]
        };
        let mut rotations = vec![IDENTITY; model.bone_count()];
        rotations[smpl[0]] = mat(ROOT);
        for (k, &b) in smpl[1..].iter().enumerate() {
            rotations[b] = mat(POSE + 9 * k);
        }
        motion.translation.push([x[TRANS], x[TRANS + 1], x[TRANS + 2]]);
        motion.rotations.push(rotations);
    }
    motion
}
