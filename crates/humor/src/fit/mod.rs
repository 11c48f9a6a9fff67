//! Test-time fitting (thesis 2.4): recover the motion, body shape and contacts of a person
//! from noisy, partial observations, with HuMoR as the motion prior.
//!
//! Three stages, as the reference runs them (L-BFGS with a strong-Wolfe line search):
//! 1. root translation and orientation on the data term (with joint smoothing);
//! 2. plus shape and per-frame body pose under the single-frame pose prior ([`pose_prior`])
//!    and joint smoothing; stopping here is the "VPoser-t" baseline;
//! 3. the latent motion: the initial state, one latent per transition and the shape,
//!    decoded by rolling the CVAE out; energies: data, motion prior `-log p(z_t | x_{t-1})`,
//!    initial-state GMM, joint consistency (body-model joints against the decoded joints),
//!    bone-length constancy, contact velocity and contact height. Its schedule: the first
//!    15 frames only; then the initial state frozen and the contact terms off; then all.
//!
//! The fitted motion lives in its floor's frame: Z up, the floor at z = 0, metres. For 3D
//! joints, keypoints and markers that frame is the observations' world. For 2D keypoints and
//! point clouds (whose world is a camera's, with a floor known only roughly, as the
//! reference's PlaneRCNN estimate) stage 3 also estimates the floor: a tilt and a height that
//! map the floor's frame into the observations' world ([`Floor`]), held near the initial
//! guess by the floor regularizer.

pub mod camera;
pub mod clouds;
pub mod eval;
pub mod eval_rgb;
pub mod markers;
pub mod observations;
pub mod pose_prior;
pub mod synth;

use std::collections::BTreeMap;
use std::path::Path;
use std::time::Instant;

use burn::module::Module;
use burn::tensor::activation::{relu, sigmoid};
use motionkit_base::progress::Progress;
use motionkit_body::io::Motion;
use motionkit_body::{BodyModel, BodyTensors, Kinematics, Pose, VertexSubset};
use motionkit_core::backend::{Device, Tensor, scalar, tensor_f64, to_vec_f64};
use motionkit_core::gmm::Gmm;
use motionkit_core::optim::{LbfgsConfig, Termination, lbfgs};
use motionkit_core::rotation::axis_angle_to_matrix;
use motionkit_geometry::rot3::{self, Mat3, V3};
use serde::{Deserialize, Serialize};

use crate::data::Clip;
use crate::data::clip::CONTACT_JOINTS;
use crate::model::{Humor, HumorConfig};
use crate::sample::orthonormalize;
use crate::state::{BODY_ROTATIONS, Frame, JOINT_COUNT, JOINTS, POSE, ROOT, STATE, TRANS};
use crate::{Error, Result};
pub use observations::{Observations, PointLayout};

/// Parents of the SMPL-22 joints (for bone lengths).
const SMPL22_PARENTS: [i64; 22] =
    [-1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19];

/// Energy weights (the reference's, per input type).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FitWeights {
    /// 3D data: points (`0.5 * sum conf * d^2`) or point clouds (bisquare-weighted one-way
    /// Chamfer `sum w * d^2`).
    pub data: f64,
    /// 2D keypoints (Geman-McClure on the reprojection, confidence squared).
    #[serde(default)]
    pub data_2d: f64,
    /// Stage 2 pose prior (negative log GMM density per frame).
    pub pose_prior: f64,
    /// `|betas|^2 * T`.
    pub shape_prior: f64,
    /// Joint smoothing in stages 1 and 2.
    pub smooth: f64,
    pub motion_prior: f64,
    pub init_prior: f64,
    pub consistency: f64,
    pub bone_length: f64,
    pub contact_velocity: f64,
    pub contact_height: f64,
    /// Floor regularizer `|floor - initial floor|^2 * T` (stage 3, when the floor is estimated).
    #[serde(default)]
    pub floor: f64,
}

/// Settings of a fit.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FitConfig {
    /// L-BFGS outer iterations of stages 1, 2 and 3 (each runs `lbfgs.max_iters` inner ones).
    pub iterations: [usize; 3],
    pub lbfgs: LbfgsConfig,
    pub weights: FitWeights,
    /// Frames of the first phase of stage 3.
    pub warmup_frames: usize,
    /// Stop after stage 2 (the VPoser-t baseline).
    pub skip_motion_prior: bool,
    pub motion_prior: MotionPriorMode,
    #[serde(default)]
    pub optimizer: Optimizer,
    /// Estimate the floor in stage 3 (2D and point-cloud inputs).
    #[serde(default)]
    pub estimate_floor: bool,
}

/// Where the floor is: the fit's frame (Z up, floor z = 0) maps into the observations' world
/// by `p -> R p + (0, 0, height)`, `R` the rotation of axis-angle `(tilt[0], tilt[1], 0)`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Floor {
    /// Radians about the world's x and y axes.
    pub tilt: [f64; 2],
    /// Metres along the world's z axis.
    pub height: f64,
}

impl Floor {
    pub fn rotation(&self) -> Mat3 {
        rot3::axis_angle_to_matrix([self.tilt[0], self.tilt[1], 0.0])
    }

    /// A point of the fit's frame in the observations' world.
    pub fn to_world(&self, p: V3) -> V3 {
        rot3::add(rot3::apply(&self.rotation(), p), [0.0, 0.0, self.height])
    }

    /// A point of the observations' world in the fit's frame.
    pub fn to_floor(&self, p: V3) -> V3 {
        rot3::apply(&rot3::transpose(&self.rotation()), rot3::sub(p, [0.0, 0.0, self.height]))
    }

    /// The plane `n . x = d` in the observations' world, as `[n, d]`.
    pub fn plane(&self) -> [f64; 4] {
        let n = rot3::apply(&self.rotation(), [0.0, 0.0, 1.0]);
        [n[0], n[1], n[2], n[2] * self.height]
    }

    /// The 4x4 matrix of `to_world`, row-major.
    pub fn to_world_matrix(&self) -> [f64; 16] {
        let r = self.rotation();
        let mut m = [0.0; 16];
        for i in 0..3 {
            m[4 * i..4 * i + 3].copy_from_slice(&r[i]);
        }
        m[11] = self.height;
        m[15] = 1.0;
        m
    }
}

/// The optimizer of every stage.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Optimizer {
    /// L-BFGS with `FitConfig::lbfgs` (the reference's).
    #[default]
    Lbfgs,
    /// Adam with this learning rate, one step per inner iteration.
    Adam { lr: f64 },
}

/// How stage 3 uses the motion prior.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum MotionPriorMode {
    /// The reference: optimize the initial state and one latent per step, decoding by a
    /// sequential rollout inside every energy evaluation.
    Rollout,
    /// Optimize the per-frame poses and score every transition of the sequence against the
    /// CVAE in one batch: `KL(q(z | x_{t-1}, x_t) || p(z | x_{t-1}))` plus the decoder's
    /// reconstruction of `x_t` from the posterior mean (scaled by the training KL weight),
    /// the negative ELBO of each transition. Joints come from the body model, so joint
    /// consistency and bone lengths hold by construction.
    Transitions,
}

impl FitConfig {
    /// The reference's settings for 3D joints (`amass_joints`) or partial keypoints
    /// (`amass_keypts`), with the inner L-BFGS iterations cut from 20 to 4 (see bench).
    pub fn for_layout(layout: PointLayout) -> FitConfig {
        let joints = FitWeights {
            data: 1.0,
            data_2d: 0.0,
            pose_prior: 2e-4,
            shape_prior: 1.67e-4,
            smooth: 10.0,
            motion_prior: 1e-3,
            init_prior: 1e-3,
            consistency: 1.0,
            bone_length: 10.0,
            contact_velocity: 1.0,
            contact_height: 1.0,
            floor: 0.0,
        };
        let weights = match layout {
            PointLayout::Joints22 => joints,
            PointLayout::Keypoints23 | PointLayout::Markers43 => {
                FitWeights { smooth: 0.1, motion_prior: 5e-4, init_prior: 5e-4, ..joints }
            }
        };

        FitConfig {
            iterations: [30, 70, 70],
            lbfgs: LbfgsConfig { max_iters: 4, ..LbfgsConfig::default() },
            weights,
            warmup_frames: 15,
            skip_motion_prior: false,
            motion_prior: MotionPriorMode::Transitions,
            optimizer: Optimizer::Lbfgs,
            estimate_floor: false,
        }
    }
}

/// The priors a fit needs: the CVAE, its initial-state GMM and the pose GMM.
pub struct Priors {
    pub model: Humor,
    pub config: HumorConfig,
    pub init: Gmm,
    pub pose: Gmm,
}

impl Priors {
    /// Load from a checkpoint directory (on an autodiff device).
    pub fn load(dir: &Path, device: &Device) -> Result<Priors> {
        let (model, config) = crate::train::load_model(dir, device)?;
        let pose = pose_prior::load(dir).map_err(|e| {
            Error::invalid(
                dir.display(),
                format!("{e} (fit it with `motionkit humor fit-gmm --ckpt DIR`)"),
            )
        })?;
        Ok(Priors { model: model.no_grad(), config, init: crate::init_gmm::load(dir)?, pose })
    }
}

/// What one stage did.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct StageReport {
    pub stage: String,
    pub seconds: f64,
    pub evaluations: usize,
    pub energy: f64,
    /// Each weighted term at the end.
    pub terms: BTreeMap<String, f64>,
    pub termination: String,
}

impl StageReport {
    fn new(
        stage: &str,
        started: Instant,
        evaluations: usize,
        terms: &Terms,
        end: Termination,
    ) -> StageReport {
        StageReport {
            stage: stage.to_string(),
            seconds: started.elapsed().as_secs_f64(),
            evaluations,
            energy: scalar(total(terms)),
            terms: term_values(terms),
            termination: termination_name(end).into(),
        }
    }
}

/// The fitted motion.
#[derive(Clone, Debug)]
pub struct FitResult {
    pub motion: Motion,
    /// `[T][22]` body-model joints.
    pub joints: Vec<Vec<V3>>,
    /// `[T][9]` contact probabilities (stage 3; empty otherwise).
    pub contacts: Vec<[f64; 9]>,
    pub stages: Vec<StageReport>,
    /// Root-mean-square distance of the fitted points to the observed ones: metres for 3D
    /// observations, pixels for 2D.
    pub data_rms: f64,
    /// A stage ended on non-finite energy, or the fit ended farther from the data than it
    /// started: the result is the last finite point and should not be trusted.
    pub diverged: bool,
    /// The floor: `motion`, `joints` and `contacts` are in its frame.
    pub floor: Floor,
}

impl FitResult {
    /// The fitted joints in the observations' world.
    pub fn world_joints(&self) -> Vec<Vec<V3>> {
        self.joints.iter().map(|f| f.iter().map(|p| self.floor.to_world(*p)).collect()).collect()
    }
}

/// Observations and body on the autodiff device.
struct Problem<'a> {
    priors: &'a Priors,
    body: BodyTensors,
    device: Device,
    frames: usize,
    betas: usize,
    data: Vec<DataTerm>,
    weights: FitWeights,
    /// Stage 3 has three more parameters, the floor's (tilt x, tilt y, height), last.
    floor: bool,
}

/// What the fitted points are compared with.
#[allow(clippy::large_enum_variant)] // one per fit
enum DataTerm {
    /// 3D points `[T, P, 3]` of a layout with confidences `[T, P, 1]`: squared distances.
    /// Markers need their vertices.
    Points { layout: PointLayout, obs: Tensor<3>, conf: Tensor<3>, markers: Option<VertexSubset> },
    /// Point clouds `[T, N, 3]` (padded; `valid` `[T, N, 1]` is 1 on real points): each point
    /// to its nearest body vertex of `vertices`, squared, with bisquare weights.
    Cloud { obs: Tensor<3>, valid: Vec<Vec<bool>>, vertices: VertexSubset },
    /// Pixels `[T, P, 2]` with confidences squared `[T, P, 1]`, seen by a camera (world ->
    /// camera `R` `[T, 3, 3]`, `t` `[T, 1, 3]`): Geman-McClure on each pixel coordinate.
    Pixels {
        obs: Tensor<3>,
        conf2: Tensor<3>,
        rotation: Tensor<3>,
        translation: Tensor<3>,
        intrinsics: camera::Intrinsics,
        sigma: f64,
    },
}

/// Named weighted terms of an energy.
type Terms = Vec<(&'static str, Tensor<1>)>;

fn total(terms: &Terms) -> Tensor<1> {
    terms.iter().map(|t| t.1.clone()).reduce(|a, b| a + b).expect("at least one term")
}

impl Problem<'_> {
    /// Forward kinematics and SMPL-22 joints `[F, 22, 3]` of `pose`.
    fn kinematics(&self, betas: Tensor<2>, pose: &Pose) -> (Kinematics, Tensor<3>) {
        let k = self.body.kinematics(betas, pose);
        let joints = self.body.smpl22_joints(k.joints.clone());
        (k, joints)
    }

    /// The floor's rotation `[3, 3]` and offset `[1, 3]` from its parameters `[3]`.
    fn floor_transform(&self, f: Tensor<1>) -> (Tensor<2>, Tensor<2>) {
        let zero = Tensor::zeros([1], &self.device);
        let aa = Tensor::cat(vec![f.clone().narrow(0, 0, 2), zero.clone()], 0).reshape([1, 3]);
        let r = axis_angle_to_matrix(aa).reshape([3, 3]);
        let o = Tensor::cat(vec![zero.clone(), zero, f.narrow(0, 2, 1)], 0).reshape([1, 3]);
        (r, o)
    }

    /// Every data term of the first `frames` frames, the body's points moved into the
    /// observations' world by `floor` (rotation, offset) when it is estimated.
    fn data_terms(
        &self,
        betas: Tensor<2>,
        k: &Kinematics,
        joints: &Tensor<3>,
        frames: usize,
        floor: Option<&(Tensor<2>, Tensor<2>)>,
    ) -> Terms {
        let world = |p: Tensor<3>| match floor {
            None => p,
            Some((r, o)) => {
                let [f, n, _] = p.dims();
                (p.reshape([f * n, 3]).matmul(r.clone().transpose()) + o.clone()).reshape([f, n, 3])
            }
        };
        let w = &self.weights;
        let mut terms = Terms::new();
        for term in &self.data {
            match term {
                DataTerm::Points { layout, obs, conf, markers } => {
                    let points = match layout {
                        PointLayout::Joints22 => joints.clone(),
                        PointLayout::Keypoints23 => self.body.keypoints(betas.clone(), k),
                        PointLayout::Markers43 => {
                            let m = markers.as_ref().expect("marker vertices of a marker fit");
                            self.body.subset_vertices(m, betas.clone(), k)
                        }
                    };
                    let obs = obs.clone().narrow(0, 0, frames);
                    let conf = conf.clone().narrow(0, 0, frames);
                    let e = ((world(points) - obs).powi_scalar(2) * conf).sum() * 0.5;
                    terms.push(("data", e * w.data));
                }
                DataTerm::Pixels { obs, conf2, rotation, translation, intrinsics: i, sigma } => {
                    let points = world(self.body.keypoints(betas.clone(), k));
                    let r = rotation.clone().narrow(0, 0, frames);
                    let c =
                        points.matmul(r.swap_dims(1, 2)) + translation.clone().narrow(0, 0, frames);
                    let z = c.clone().narrow(2, 2, 1).clamp_min(1e-3);
                    let u = c.clone().narrow(2, 0, 1) / z.clone() * i.fx + i.cx;
                    let v = c.narrow(2, 1, 1) / z * i.fy + i.cy;
                    let d = Tensor::cat(vec![u, v], 2) - obs.clone().narrow(0, 0, frames);
                    let d2 = d.powi_scalar(2);
                    let robust = d2.clone() * (sigma * sigma) / (d2 + sigma * sigma);
                    let e = (robust * conf2.clone().narrow(0, 0, frames)).sum();
                    terms.push(("data_2d", e * w.data_2d));
                }
                DataTerm::Cloud { obs, valid, vertices } => {
                    let v = world(self.body.subset_vertices(vertices, betas.clone(), k));
                    let e = chamfer_to_body(obs.clone().narrow(0, 0, frames), &valid[..frames], v);
                    terms.push(("data_cloud", e * w.data));
                }
            }
        }
        terms
    }

    fn betas_rows(&self, betas: Tensor<1>, n: usize) -> Tensor<2> {
        betas.reshape([1, self.betas]).repeat_dim(0, n)
    }

    /// Stages 1-2: `x` = translations `[T, 3]`, root axis-angles `[T, 3]`, body axis-angles
    /// `[T, 63]`, betas `[S]`, flattened.
    fn pose_terms(&self, x: Tensor<1>, stage: usize) -> Terms {
        let (t, w) = (self.frames, &self.weights);
        let trans = x.clone().narrow(0, 0, 3 * t).reshape([t, 3]);
        let root = x.clone().narrow(0, 3 * t, 3 * t).reshape([t, 1, 3]);
        let body = x.clone().narrow(0, 6 * t, 63 * t).reshape([t, 21, 3]);
        let aa = Tensor::cat(vec![root, body], 1).reshape([t * 22, 3]);
        let betas = x.clone().narrow(0, 69 * t, self.betas);
        let rotations = axis_angle_to_matrix(aa).reshape([t, 22, 3, 3]);
        let pose = Pose { rotations: self.body.expand_smpl22(rotations), translation: trans };
        let rows = self.betas_rows(betas.clone(), t);
        let (k, joints) = self.kinematics(rows.clone(), &pose);
        let mut terms = self.data_terms(rows, &k, &joints, t, None);
        if t > 1 {
            let d = joints.clone().narrow(0, 1, t - 1) - joints.narrow(0, 0, t - 1);
            terms.push(("smooth", d.powi_scalar(2).sum() * (0.5 * w.smooth)));
        }
        if stage >= 2 {
            let body = x.narrow(0, 6 * t, 63 * t).reshape([t, 63]);
            let nll = self.priors.pose.log_prob_tensor(body).sum().neg();
            terms.push(("pose_prior", nll * w.pose_prior));
            terms.push(("shape_prior", betas.powi_scalar(2).sum() * (w.shape_prior * t as f64)));
        }
        terms
    }

    /// World states `[T, 339]`, body joints, kinematics and betas rows of stage-2 parameters
    /// (velocities by central differences, one-sided at the ends, as the training data's).
    fn states_of_pose(&self, x: &Tensor<1>) -> (Tensor<2>, Tensor<3>, Kinematics, Tensor<2>) {
        let t = self.frames;
        let trans = x.clone().narrow(0, 0, 3 * t).reshape([t, 3]);
        let root_aa = x.clone().narrow(0, 3 * t, 3 * t).reshape([t, 1, 3]);
        let body_aa = x.clone().narrow(0, 6 * t, 63 * t).reshape([t, 21, 3]);
        let betas = self.betas_rows(x.clone().narrow(0, 69 * t, self.betas), t);
        let rotations =
            axis_angle_to_matrix(Tensor::cat(vec![root_aa, body_aa], 1).reshape([t * 22, 3]))
                .reshape([t, 22, 3, 3]);
        let pose = Pose {
            rotations: self.body.expand_smpl22(rotations.clone()),
            translation: trans.clone(),
        };
        let (k, joints) = self.kinematics(betas.clone(), &pose);
        let a: Vec<i64> = (0..t).map(|f| f.saturating_sub(1) as i64).collect();
        let b: Vec<i64> = (0..t).map(|f| (f + 1).min(t - 1) as i64).collect();
        let inv_dt: Vec<f64> =
            a.iter().zip(&b).map(|(a, b)| crate::data::clip::FPS / (b - a).max(1) as f64).collect();
        let ia = motionkit_core::backend::int_tensor(a, [t], &self.device);
        let ib = motionkit_core::backend::int_tensor(b, [t], &self.device);
        let inv_dt = tensor_f64(inv_dt, [t, 1], &self.device);
        let vel = |v: Tensor<2>| {
            (v.clone().select(0, ib.clone()) - v.select(0, ia.clone())) * inv_dt.clone()
        };
        let root = rotations.clone().narrow(1, 0, 1).reshape([t, 3, 3]);
        let turn = root
            .clone()
            .select(0, ib.clone())
            .matmul(root.clone().select(0, ia.clone()).swap_dims(1, 2));
        let root_vel = motionkit_core::rotation::matrix_to_axis_angle(turn) * inv_dt.clone();
        let flat_joints = joints.clone().reshape([t, JOINT_COUNT * 3]);
        let states = Tensor::cat(
            vec![
                trans.clone(),
                vel(trans),
                root.reshape([t, 9]),
                root_vel,
                rotations.narrow(1, 1, BODY_ROTATIONS).reshape([t, BODY_ROTATIONS * 9]),
                flat_joints.clone(),
                vel(flat_joints),
            ],
            1,
        );
        (states, joints, k, betas)
    }

    /// Stage 3 in [`MotionPriorMode::Transitions`] on stage-2 parameters.
    fn transition_terms(&self, x: Tensor<1>, contacts_on: bool) -> (Terms, Tensor<2>) {
        let (t, w) = (self.frames, &self.weights);
        let model = &self.priors.model;
        let (states, joints, k, rows) = self.states_of_pose(&x);
        let floor =
            self.floor.then(|| self.floor_transform(x.clone().narrow(0, 69 * t + self.betas, 3)));
        let prev = states.clone().narrow(0, 0, t - 1);
        let next = states.clone().narrow(0, 1, t - 1);
        let frame = Frame::tracked(&prev);
        let (cp, cn) = (frame.to_canonical(prev), frame.to_canonical(next));
        let q = model.posterior(cp.clone(), cn.clone());
        let kl = q.kl(&model.prior(cp.clone())).sum();
        let dec = model.decode(cp, q.mean.clone());
        let rec = crate::train::reconstruction(&dec.state, &cn) * ((t - 1) as f64);
        let beta = self.priors.config.losses.kl.max(1e-12);
        let betas = x.clone().narrow(0, 69 * t, self.betas);
        let mut terms = self.data_terms(rows, &k, &joints, t, floor.as_ref());
        terms.extend([
            ("motion_prior", (kl + rec / beta) * w.motion_prior),
            (
                "init_prior",
                self.priors
                    .init
                    .log_prob_tensor(crate::init_gmm::features(states.narrow(0, 0, 1)))
                    .sum()
                    .neg()
                    * (w.init_prior * t as f64 / 15.0),
            ),
            ("shape_prior", betas.powi_scalar(2).sum() * (w.shape_prior * t as f64)),
        ]);
        if self.floor {
            terms.push(self.floor_term(x.narrow(0, 69 * t + self.betas, 3)));
        }
        let contacts = match dec.contacts {
            Some(l) => sigmoid(l),
            None => Tensor::zeros([t - 1, 9], &self.device),
        };
        if contacts_on {
            terms.extend(self.contact_terms(joints, contacts.clone(), t));
        }
        (terms, contacts)
    }

    /// The floor regularizer on the floor's parameters `[3]` (their initial value is 0).
    fn floor_term(&self, f: Tensor<1>) -> (&'static str, Tensor<1>) {
        ("floor", f.powi_scalar(2).sum() * (self.weights.floor * self.frames as f64))
    }

    /// Contact velocity and height of body joints `[F, 22, 3]` with contact probabilities
    /// `[F - 1, 9]` of frames `1..F`.
    fn contact_terms(&self, joints: Tensor<3>, contacts: Tensor<2>, frames: usize) -> Terms {
        let w = &self.weights;
        let index = motionkit_core::backend::int_tensor(
            CONTACT_JOINTS.iter().map(|&j| j as i64).collect(),
            [9],
            &self.device,
        );
        let cj = joints.select(1, index); // [frames, 9, 3]
        let moved = (cj.clone().narrow(0, 1, frames - 1) - cj.clone().narrow(0, 0, frames - 1))
            .powi_scalar(2)
            .sum_dim(2)
            .reshape([frames - 1, 9]);
        let height = cj.narrow(0, 1, frames - 1).narrow(2, 2, 1).reshape([frames - 1, 9]).abs();
        vec![
            ("contact_velocity", (moved * contacts.clone()).sum() * (0.5 * w.contact_velocity)),
            ("contact_height", (relu(height - 0.08) * contacts).sum() * w.contact_height),
        ]
    }

    /// Stage 3: `x` = initial state `[339]`, latents `[T - 1, L]`, betas `[S]`; the first
    /// `frames` frames are rolled out. Returns the terms, the states and the contact
    /// probabilities.
    fn motion_terms(
        &self,
        x: Tensor<1>,
        frames: usize,
        phase: Phase,
    ) -> (Terms, Tensor<2>, Tensor<2>) {
        let (t, w, latent) = (self.frames, &self.weights, self.priors.config.latent);
        let model = &self.priors.model;
        let x0 = orthonormalize(x.clone().narrow(0, 0, STATE).reshape([1, STATE]));
        let z = x.clone().narrow(0, STATE, (t - 1) * latent).reshape([t - 1, latent]);
        let betas = x.clone().narrow(0, STATE + (t - 1) * latent, self.betas);
        let floor_params =
            self.floor.then(|| x.clone().narrow(0, STATE + (t - 1) * latent + self.betas, 3));
        let floor = floor_params.clone().map(|f| self.floor_transform(f));
        let mut states = vec![x0.clone()];
        let mut contacts = Vec::new();
        let mut motion_nll = Vec::new();
        let mut prev = x0.clone();
        for step in 1..frames {
            let frame = Frame::tracked(&prev);
            let c = frame.to_canonical(prev);
            let zt = z.clone().narrow(0, step - 1, 1);
            motion_nll.push(model.prior(c.clone()).log_prob(zt.clone()).neg());
            let dec = model.decode(c, zt);
            prev = frame.to_world(orthonormalize(dec.state));
            if let Some(l) = dec.contacts {
                contacts.push(sigmoid(l));
            }
            states.push(prev.clone());
        }
        let s = Tensor::cat(states, 0); // [frames, 339]
        let rotations = Tensor::cat(
            vec![
                s.clone().narrow(1, ROOT, 9).reshape([frames, 1, 3, 3]),
                s.clone().narrow(1, POSE, BODY_ROTATIONS * 9).reshape([
                    frames,
                    BODY_ROTATIONS,
                    3,
                    3,
                ]),
            ],
            1,
        );
        let pose = Pose {
            rotations: self.body.expand_smpl22(rotations),
            translation: s.clone().narrow(1, TRANS, 3),
        };
        let rows = self.betas_rows(betas.clone(), frames);
        let (k, body_joints) = self.kinematics(rows.clone(), &pose);
        let state_joints =
            s.clone().narrow(1, JOINTS, JOINT_COUNT * 3).reshape([frames, JOINT_COUNT, 3]);
        let mut terms = self.data_terms(rows, &k, &body_joints, frames, floor.as_ref());
        if let Some(f) = floor_params {
            terms.push(self.floor_term(f));
        }
        if frames > 1 {
            terms.push(("motion_prior", Tensor::cat(motion_nll, 0).sum() * w.motion_prior));
        }
        let init_weight = w.init_prior * if phase == Phase::Warmup { 1.0 } else { t as f64 / 15.0 };
        let init_nll = self.priors.init.log_prob_tensor(crate::init_gmm::features(x0)).sum().neg();
        terms.push(("init_prior", init_nll * init_weight));
        terms.push((
            "consistency",
            (body_joints.clone() - state_joints.clone()).powi_scalar(2).sum()
                * (0.5 * w.consistency),
        ));
        if frames > 1 {
            let lengths = bone_lengths(state_joints, &self.device);
            let d = lengths.clone().narrow(0, 1, frames - 1) - lengths.narrow(0, 0, frames - 1);
            terms.push(("bone_length", d.powi_scalar(2).sum() * (0.5 * w.bone_length)));
        }
        terms.push(("shape_prior", betas.powi_scalar(2).sum() * (w.shape_prior * t as f64)));
        let contacts = if contacts.is_empty() {
            Tensor::zeros([frames.saturating_sub(1), 9], &self.device)
        } else {
            Tensor::cat(contacts, 0)
        };
        if phase != Phase::NoContacts
            && frames > 1
            && self.priors.config.out_dim() > crate::model::DELTA
        {
            terms.extend(self.contact_terms(body_joints, contacts.clone(), frames));
        }
        (terms, s, contacts)
    }
}

/// Lengths `[T, 21]` of the SMPL-22 bones of joints `[T, 22, 3]`.
fn bone_lengths(joints: Tensor<3>, device: &Device) -> Tensor<2> {
    let t = joints.dims()[0];
    let child: Vec<i64> = (1..22).collect();
    let parent: Vec<i64> = SMPL22_PARENTS[1..].to_vec();
    let c = joints.clone().select(1, motionkit_core::backend::int_tensor(child, [21], device));
    let p = joints.select(1, motionkit_core::backend::int_tensor(parent, [21], device));
    ((c - p).powi_scalar(2).sum_dim(2) + 1e-12).sqrt().reshape([t, 21])
}

/// The phases of stage 3.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Phase {
    /// The first frames only, everything free.
    Warmup,
    /// All frames, the initial state frozen, no contact terms.
    NoContacts,
    /// All frames, everything.
    Full,
}

/// Value and gradient of an energy of a host parameter vector; entries where `mask` is 0 get
/// no gradient (they stay fixed).
fn evaluate(
    device: &Device,
    x: &[f64],
    mask: &[f64],
    energy: impl Fn(Tensor<1>) -> Terms,
) -> (f64, Vec<f64>) {
    let p = tensor_f64(x.to_vec(), [x.len()], device).require_grad();
    let e = total(&energy(p.clone()));
    let value = scalar(e.clone());
    let grads = e.backward();
    let g = p.grad(&grads).map(to_vec_f64).unwrap_or_else(|| vec![0.0; x.len()]);
    (value, g.iter().zip(mask).map(|(g, m)| g * m).collect())
}

fn term_values(terms: &Terms) -> BTreeMap<String, f64> {
    terms.iter().map(|(n, v)| (n.to_string(), scalar(v.clone()))).collect()
}

fn termination_name(t: Termination) -> &'static str {
    match t {
        Termination::Gradient => "gradient",
        Termination::Stalled => "stalled",
        Termination::IterationLimit => "iteration_limit",
        Termination::EvaluationLimit => "evaluation_limit",
        Termination::NonFinite => "non_finite",
    }
}

/// Minimize `iterations` x `lbfgs.max_iters` iterations: one L-BFGS run (the history kept
/// throughout, as PyTorch's optimizer keeps it across `step` calls) or as many Adam steps;
/// returns evaluations, the termination and whether a non-finite value was met (`x` then
/// holds the last finite point).
fn minimize(
    x: &mut [f64],
    iterations: usize,
    cfg: &FitConfig,
    mut eval: impl FnMut(&[f64]) -> (f64, Vec<f64>),
    progress: &mut dyn Progress,
) -> (usize, Termination, bool) {
    if iterations == 0 {
        return (0, Termination::IterationLimit, false);
    }
    let max_iters = iterations * cfg.lbfgs.max_iters;
    let mut count = 0u64;
    let mut counted = |v: &[f64]| {
        let (f, g) = eval(v);
        count += 1;
        progress.inc(1);
        if count.is_multiple_of(10) {
            progress.message(&format!("energy {f:.5}"));
        }
        (f, g)
    };
    match cfg.optimizer {
        Optimizer::Lbfgs => {
            let lbfgs_cfg =
                LbfgsConfig { max_iters, max_evals: max_iters * 5 / 4, ..cfg.lbfgs.clone() };
            let report = lbfgs(&mut counted, x, &lbfgs_cfg);
            (report.evaluations, report.termination, report.termination == Termination::NonFinite)
        }
        Optimizer::Adam { lr } => {
            let mut adam = motionkit_core::optim::HostAdam::new(x.len(), lr);
            let mut v: Vec<f32> = x.iter().map(|a| *a as f32).collect();
            let mask = vec![1.0f32; x.len()];
            for step in 0..max_iters {
                let here: Vec<f64> = v.iter().map(|a| *a as f64).collect();
                let (f, g) = counted(&here);
                if !f.is_finite() {
                    return (step + 1, Termination::NonFinite, true);
                }
                x.copy_from_slice(&here);
                let g: Vec<f32> = g.iter().map(|a| *a as f32).collect();
                adam.step(&mut v, &g, &mask);
            }
            (max_iters, Termination::IterationLimit, false)
        }
    }
}

/// Initial translation and root orientation of each frame: from the first left/right pair
/// of points observed (hips, else shoulders, lowered to the pelvis), held where none is.
fn initial_root(obs: &Observations) -> (Vec<V3>, Vec<V3>) {
    // (left, right, drop to the pelvis): SMPL-22 hips 1/2, shoulders 16/17; COCO hips 11/12,
    // shoulders 5/6; markers LASI/RASI 25/26, LPSI/RPSI 27/28, LSHO/RSHO 11/12
    let pairs: &[(usize, usize, f64)] = match obs.layout {
        PointLayout::Joints22 => &[(1, 2, 0.0), (16, 17, 0.42)],
        PointLayout::Keypoints23 => &[(11, 12, 0.0), (5, 6, 0.5)],
        PointLayout::Markers43 => &[(25, 26, 0.0), (27, 28, 0.0), (11, 12, 0.5)],
    };
    let pelvis = (obs.layout == PointLayout::Joints22).then_some(0);
    let mut trans = Vec::new();
    let mut roots = Vec::new();
    let mut last: Option<(V3, V3)> = None;
    for f in 0..obs.frames() {
        let seen = |j: usize| obs.confidence[f][j] > 0.0;
        let p = &obs.points[f];
        if let Some(&(l, r, drop)) = pairs.iter().find(|(l, r, _)| seen(*l) && seen(*r)) {
            let mid = rot3::scale(rot3::add(p[l], p[r]), 0.5);
            let centre = match pelvis.filter(|&j| seen(j)) {
                Some(j) => p[j],
                None => [mid[0], mid[1], mid[2] - drop],
            };
            let left = rot3::sub(p[l], p[r]);
            last = Some((centre, [0.0, 0.0, left[1].atan2(left[0])])); // anny's left is +X
        }
        trans.push(last.map_or([0.0, 0.0, 0.9], |l| l.0));
        roots.push(last.map_or([0.0; 3], |l| l.1));
    }
    // frames before the first sighting take the first one
    if let Some(first) = (0..obs.frames()).find(|&f| {
        pairs.iter().any(|(l, r, _)| obs.confidence[f][*l] > 0.0 && obs.confidence[f][*r] > 0.0)
    }) {
        for f in 0..first {
            trans[f] = trans[first];
            roots[f] = roots[first];
        }
    }
    (trans, roots)
}

/// Stage 1-2 parameters as a clip (joints through the body model, contacts unknown).
fn pose_clip(x: &[f64], t: usize, s: usize, model: &BodyModel, device: &Device) -> Clip {
    let mats: Vec<Mat3> = x[3 * t..69 * t]
        .chunks_exact(3)
        .map(|r| rot3::axis_angle_to_matrix([r[0], r[1], r[2]]))
        .collect();
    let betas = x[69 * t..69 * t + s].to_vec();
    let body = BodyTensors::new(model, device);
    let root: Vec<Mat3> = (0..t).map(|f| mats[f]).collect();
    let pose_body: Vec<Vec<Mat3>> =
        (0..t).map(|f| mats[t + 21 * f..t + 21 * (f + 1)].to_vec()).collect();
    let trans: Vec<V3> = x[..3 * t].chunks_exact(3).map(|p| [p[0], p[1], p[2]]).collect();
    let joints = body_joints_of(&body, &betas, &trans, &root, &pose_body, device);
    Clip {
        name: "fit".into(),
        source: "fit".into(),
        betas,
        trans,
        root_orient: root,
        pose_body,
        joints,
        contacts: vec![[0.0; 9]; t],
    }
}

/// Body-model SMPL-22 joints of per-frame parameters.
fn body_joints_of(
    body: &BodyTensors,
    betas: &[f64],
    trans: &[V3],
    root: &[Mat3],
    pose_body: &[Vec<Mat3>],
    device: &Device,
) -> Vec<Vec<V3>> {
    let t = trans.len();
    let rot: Vec<f64> = (0..t)
        .flat_map(|f| {
            std::iter::once(&root[f])
                .chain(pose_body[f].iter())
                .flat_map(|m| m.iter().flatten().copied())
        })
        .collect();
    let rotations = body.expand_smpl22(tensor_f64(rot, [t, 22, 3, 3], device));
    let pose = Pose {
        rotations,
        translation: tensor_f64(trans.iter().flatten().copied().collect(), [t, 3], device),
    };
    let s = betas.len();
    let b = tensor_f64(betas.iter().copied().cycle().take(t * s).collect(), [t, s], device);
    let j = to_vec_f64(body.smpl22_joints(body.kinematics(b, &pose).joints));
    j.chunks_exact(66).map(|f| f.chunks_exact(3).map(|p| [p[0], p[1], p[2]]).collect()).collect()
}

fn motion_of_clip(clip: &Clip, model: &BodyModel) -> Motion {
    motion_of_frames(clip, 0..clip.frames(), model)
}

/// Frames `range` of a clip as a body motion (the bones outside SMPL-22 at rest).
pub fn motion_of_frames(clip: &Clip, range: std::ops::Range<usize>, model: &BodyModel) -> Motion {
    let smpl = &model.meta.smpl22_bones;
    Motion {
        betas: clip.betas.clone(),
        fps: crate::data::clip::FPS,
        translation: clip.trans[range.clone()].to_vec(),
        rotations: range
            .map(|f| {
                let mut r = vec![rot3::IDENTITY; model.bone_count()];
                r[smpl[0]] = clip.root_orient[f];
                for (k, &b) in smpl[1..].iter().enumerate() {
                    r[b] = clip.pose_body[f][k];
                }
                r
            })
            .collect(),
    }
}

/// RMS distance of `joints`-layout points to the observations (observed points only).
fn data_rms(obs: &Observations, points: &[Vec<V3>]) -> f64 {
    let (mut sum, mut n) = (0.0f64, 0.0f64);
    for f in 0..obs.frames() {
        for (j, c) in obs.confidence[f].iter().enumerate() {
            if *c > 0.0 {
                sum += rot3::dot(
                    rot3::sub(points[f][j], obs.points[f][j]),
                    rot3::sub(points[f][j], obs.points[f][j]),
                );
                n += 1.0;
            }
        }
    }
    (sum / n.max(1.0)).sqrt()
}

/// Fit motion, shape and contacts to 3D points `obs`. `device` is a plain device (its
/// autodiff twin is used for the energies).
pub fn fit(
    obs: &Observations,
    priors: &Priors,
    model: &BodyModel,
    cfg: &FitConfig,
    device: &Device,
    progress: &mut dyn Progress,
) -> Result<FitResult> {
    let t = obs.frames();
    if t < 2 {
        return Err(Error::invalid("observations", format!("{t} frames, expected at least 2")));
    }
    let ad = device.clone().autodiff();
    let p = obs.layout.count();
    let data = DataTerm::Points {
        layout: obs.layout,
        obs: tensor_f64(obs.points.iter().flatten().flatten().copied().collect(), [t, p, 3], &ad),
        conf: tensor_f64(obs.confidence.iter().flatten().copied().collect(), [t, p, 1], &ad),
        markers: (obs.layout == PointLayout::Markers43)
            .then(|| VertexSubset::new(model, &markers::marker_vertices(model), &ad)),
    };
    let (trans, roots) = initial_root(obs);
    let rms = |c: &Clip, _: &Floor| rms_of(obs, c, model, device);
    let cfg = FitConfig { estimate_floor: false, ..cfg.clone() };
    run(t, vec![data], (trans, roots), &rms, priors, model, &cfg, device, progress)
}

/// Fit to 2D keypoints seen by `camera`. `data_rms` of the result is in pixels.
pub fn fit_2d(
    keypoints: &camera::Keypoints2d,
    camera: &camera::Camera,
    priors: &Priors,
    model: &BodyModel,
    cfg: &FitConfig,
    device: &Device,
    progress: &mut dyn Progress,
) -> Result<FitResult> {
    let t = keypoints.frames();
    if t < 2 {
        return Err(Error::invalid("keypoints", format!("{t} frames, expected at least 2")));
    }
    camera.check_frames(t, "camera")?;
    let ad = device.clone().autodiff();
    let data = pixel_term(keypoints, camera, &ad);
    let start = initial_root_2d(keypoints, camera);
    let rms = |c: &Clip, floor: &Floor| {
        pixel_rms(keypoints, camera, &in_world(&keypoints_of(c, model, device), floor))
    };
    run(t, vec![data], start, &rms, priors, model, cfg, device, progress)
}

/// The 2D data term of keypoints seen by a camera.
fn pixel_term(keypoints: &camera::Keypoints2d, camera: &camera::Camera, ad: &Device) -> DataTerm {
    let t = keypoints.frames();
    let rot: Vec<f64> = (0..t).flat_map(|f| camera.at(f).rotation.into_iter().flatten()).collect();
    let tr: Vec<f64> = (0..t).flat_map(|f| camera.at(f).translation).collect();
    DataTerm::Pixels {
        obs: tensor_f64(
            keypoints.points.iter().flatten().flatten().copied().collect(),
            [t, 23, 2],
            ad,
        ),
        conf2: tensor_f64(
            keypoints.confidence.iter().flatten().map(|c| c * c).collect(),
            [t, 23, 1],
            ad,
        ),
        rotation: tensor_f64(rot, [t, 3, 3], ad),
        translation: tensor_f64(tr, [t, 1, 3], ad),
        intrinsics: camera.intrinsics,
        sigma: 100.0,
    }
}

/// Points of the fit's frame in the observations' world.
fn in_world(points: &[Vec<V3>], floor: &Floor) -> Vec<Vec<V3>> {
    points.iter().map(|f| f.iter().map(|p| floor.to_world(*p)).collect()).collect()
}

/// Body vertices the point-cloud term matches: farthest-point samples of the rest mesh.
pub const CLOUD_VERTICES: usize = 1024;

/// The vertices of [`CLOUD_VERTICES`] (deterministic).
pub fn cloud_vertices(model: &BodyModel) -> Vec<usize> {
    let rest: Vec<V3> =
        model.vertices.chunks_exact(3).map(|v| [v[0] as f64, v[1] as f64, v[2] as f64]).collect();
    motionkit_geometry::sampling::farthest_points(&rest, CLOUD_VERTICES, 0)
}

/// Fit to point clouds (metres, in the world of `keypoints`' camera when given), optionally
/// with 2D keypoints of the same frames (RGB-D). `data_rms` is the mean distance of the
/// observed points to the nearest of the body's [`CLOUD_VERTICES`] vertices (m).
pub fn fit_clouds(
    clouds: &clouds::PointClouds,
    keypoints: Option<(&camera::Keypoints2d, &camera::Camera)>,
    priors: &Priors,
    model: &BodyModel,
    cfg: &FitConfig,
    device: &Device,
    progress: &mut dyn Progress,
) -> Result<FitResult> {
    let t = clouds.frames();
    if t < 2 {
        return Err(Error::invalid("point clouds", format!("{t} frames, expected at least 2")));
    }
    let ad = device.clone().autodiff();
    let indices = cloud_vertices(model);
    let (obs, valid) = clouds.padded();
    let n = valid[0].len();
    let mut data = vec![DataTerm::Cloud {
        obs: tensor_f64(obs.iter().flatten().flatten().copied().collect(), [t, n, 3], &ad),
        valid,
        vertices: VertexSubset::new(model, &indices, &ad),
    }];
    let start = match keypoints {
        Some((kp, camera)) => {
            if kp.frames() != t {
                return Err(Error::invalid(
                    "keypoints",
                    format!("{} frames of 2D keypoints for {t} point clouds", kp.frames()),
                ));
            }
            camera.check_frames(t, "camera")?;
            data.push(pixel_term(kp, camera, &ad));
            initial_root_2d(kp, camera)
        }
        None => clouds.initial_root(),
    };
    let rms = |c: &Clip, floor: &Floor| {
        let v = clouds::subset_vertices_of(&motion_of_clip(c, model), model, &indices, device);
        clouds.mean_distance(&in_world(&v, floor))
    };
    run(t, data, start, &rms, priors, model, cfg, device, progress)
}

/// One-way Chamfer from observed points `[F, N, 3]` (real where `valid`) to body vertices
/// `[F, M, 3]`: `sum w d^2` over each point and its nearest vertex, with Tukey's bisquare
/// weights `w = (1 - (d / c)^2)^2` (0 beyond `c`), `c = 4.6851 s`, `s = 1.4826 * median(d)`
/// per frame (the residuals' MAD), held fixed, as the reference's.
fn chamfer_to_body(obs: Tensor<3>, valid: &[Vec<bool>], vertices: Tensor<3>) -> Tensor<1> {
    use motionkit_geometry::kdtree::KdTree;
    let [f, n, _] = obs.dims();
    let m = vertices.dims()[1];
    let device = obs.device();
    // nearest vertices on the host (a k-d tree per frame), then the distances on the tape
    let v = to_vec_f64(vertices.clone().detach());
    let o = to_vec_f64(obs.clone());
    let as_points =
        |x: &[f64]| -> Vec<V3> { x.chunks_exact(3).map(|p| [p[0], p[1], p[2]]).collect() };
    let mut index = Vec::with_capacity(f * n * 3);
    let mut w = vec![0.0; f * n];
    for frame in 0..f {
        let tree = KdTree::new(&as_points(&v[frame * m * 3..(frame + 1) * m * 3]));
        let found: Vec<(usize, f64)> = as_points(&o[frame * n * 3..(frame + 1) * n * 3])
            .iter()
            .map(|q| tree.nearest(*q).expect("body vertices"))
            .collect();
        index.extend(found.iter().flat_map(|(i, _)| [*i as i64; 3]));
        let ok = &valid[frame];
        let mut seen: Vec<f64> =
            found.iter().zip(ok).filter(|(_, v)| **v).map(|((_, d2), _)| d2.sqrt()).collect();
        if seen.is_empty() {
            continue;
        }
        let half = seen.len() / 2;
        let median = *seen.select_nth_unstable_by(half, f64::total_cmp).1;
        let c = 4.6851 * (1.4826 * median).max(1e-3);
        for (k, ((_, d2), v)) in found.iter().zip(ok).enumerate() {
            let d = d2.sqrt();
            if *v && d < c {
                w[frame * n + k] = (1.0 - (d / c).powi(2)).powi(2);
            }
        }
    }
    let index = motionkit_core::backend::int_tensor(index, [f, n, 3], &device);
    let e2 = (vertices.gather(1, index) - obs).powi_scalar(2).sum_dim(2).reshape([f, n]);
    (e2 * tensor_f64(w, [f, n], &device)).sum()
}

/// The reference's weights for 2D joints (`fit_rgb_demo`), with our inner iterations; the
/// floor estimated.
pub fn config_2d() -> FitConfig {
    FitConfig {
        weights: FitWeights {
            data: 0.0,
            data_2d: 1e-3,
            pose_prior: 0.04,
            shape_prior: 0.05,
            smooth: 100.0,
            motion_prior: 0.075,
            init_prior: 0.075,
            consistency: 100.0,
            bone_length: 2000.0,
            contact_velocity: 100.0,
            contact_height: 10.0,
            floor: 0.167,
        },
        estimate_floor: true,
        ..FitConfig::for_layout(PointLayout::Keypoints23)
    }
}

/// The reference's weights for point clouds with 2D keypoints (`fit_proxd`: RGB-D), with our
/// inner iterations; the floor estimated. Without keypoints `data_2d` has nothing to weigh.
pub fn config_clouds() -> FitConfig {
    FitConfig {
        weights: FitWeights {
            data: 1.0,
            pose_prior: 0.1,
            shape_prior: 0.034,
            floor: 1.0,
            ..config_2d().weights
        },
        ..config_2d()
    }
}

/// Initial pelvis and heading from 2D hips: the depth that makes the hip-to-shoulder span
/// 0.5 m, the body facing the camera (turned round when the left hip is on the image's
/// left).
fn initial_root_2d(kp: &camera::Keypoints2d, camera: &camera::Camera) -> (Vec<V3>, Vec<V3>) {
    let mut trans = Vec::new();
    let mut roots = Vec::new();
    let mut last: Option<(V3, V3)> = None;
    for f in 0..kp.frames() {
        let seen = |j: usize| kp.confidence[f][j] > 0.0;
        let p = &kp.points[f];
        if [5, 6, 11, 12].iter().all(|&j| seen(j)) {
            let mid = |a: usize, b: usize| [(p[a][0] + p[b][0]) / 2.0, (p[a][1] + p[b][1]) / 2.0];
            let (hip, sho) = (mid(11, 12), mid(5, 6));
            let span = ((hip[0] - sho[0]).powi(2) + (hip[1] - sho[1]).powi(2)).sqrt().max(1.0);
            let depth = camera.intrinsics.fy * 0.5 / span;
            let centre = camera.back_project(f, hip, depth);
            // camera forward in the world, flattened: the body faces against it
            let e = camera.at(f);
            let fwd = rot3::apply(&rot3::transpose(&e.rotation), [0.0, 0.0, 1.0]);
            let facing = (-fwd[0]).atan2(fwd[1]); // heading whose -Y points along -fwd
            let turned = if p[11][0] < p[12][0] { std::f64::consts::PI } else { 0.0 };
            last = Some((centre, [0.0, 0.0, facing + turned]));
        }
        trans.push(last.map_or([0.0, 0.0, 0.9], |l| l.0));
        roots.push(last.map_or([0.0; 3], |l| l.1));
    }
    (trans, roots)
}

/// RMS pixel distance of projected keypoints to the detections (confidence > 0).
fn pixel_rms(kp: &camera::Keypoints2d, camera: &camera::Camera, points: &[Vec<V3>]) -> f64 {
    let (mut sum, mut n) = (0.0f64, 0.0f64);
    for f in 0..kp.frames() {
        for j in 0..23 {
            if kp.confidence[f][j] > 0.0 {
                let Some(uv) = camera.project(f, points[f][j]) else { return f64::INFINITY };
                sum += (uv[0] - kp.points[f][j][0]).powi(2) + (uv[1] - kp.points[f][j][1]).powi(2);
                n += 1.0;
            }
        }
    }
    (sum / n.max(1.0)).sqrt()
}

/// The three stages on a prepared data term.
#[allow(clippy::too_many_arguments)]
fn run(
    t: usize,
    data: Vec<DataTerm>,
    (trans, roots): (Vec<V3>, Vec<V3>),
    rms: &dyn Fn(&Clip, &Floor) -> f64,
    priors: &Priors,
    model: &BodyModel,
    cfg: &FitConfig,
    device: &Device,
    progress: &mut dyn Progress,
) -> Result<FitResult> {
    let ad = device.clone().autodiff();
    let s = model.beta_count();
    let problem = Problem {
        priors,
        body: BodyTensors::new(model, &ad),
        device: ad.clone(),
        frames: t,
        betas: s,
        data,
        weights: cfg.weights.clone(),
        floor: cfg.estimate_floor,
    };
    let mut stages = Vec::new();
    let mut diverged = false;

    // stages 1 and 2 on per-frame parameters
    let mut x: Vec<f64> = trans.iter().flatten().copied().collect();
    x.extend(roots.iter().flatten());
    x.extend(std::iter::repeat_n(0.0, 63 * t + s));
    let start_rms = rms(&pose_clip(&x, t, s, model, device), &Floor::default());
    for stage in [1usize, 2] {
        let started = Instant::now();
        let mask: Vec<f64> =
            (0..x.len()).map(|i| if stage == 1 && i >= 6 * t { 0.0 } else { 1.0 }).collect();
        let evals = (cfg.iterations[stage - 1] * cfg.lbfgs.max_iters * 5 / 4) as u64;
        progress.start(&format!("fit stage {stage}"), evals);
        let (evaluations, termination, bad) = minimize(
            &mut x,
            cfg.iterations[stage - 1],
            cfg,
            |v| evaluate(&ad, v, &mask, |p| problem.pose_terms(p, stage)),
            progress,
        );
        progress.finish();
        diverged |= bad;
        let terms = problem.pose_terms(tensor_f64(x.clone(), [x.len()], &ad), stage);
        stages.push(StageReport::new(
            &format!("stage{stage}"),
            started,
            evaluations,
            &terms,
            termination,
        ));
    }
    let mut clip = pose_clip(&x, t, s, model, device);
    let mut contacts = Vec::new();
    let mut floor = Floor::default();
    let floor_of = |v: &[f64]| Floor { tilt: [v[0], v[1]], height: v[2] };

    if !cfg.skip_motion_prior && cfg.motion_prior == MotionPriorMode::Transitions {
        let started = Instant::now();
        let n3 = cfg.iterations[2];
        progress.start(
            "fit stage 3 (motion prior, transitions)",
            (n3 * cfg.lbfgs.max_iters * 5 / 4) as u64,
        );
        if cfg.estimate_floor {
            x.extend([0.0; 3]);
        }
        let mask = vec![1.0; x.len()];
        let (evaluations, termination, bad) = minimize(
            &mut x,
            n3,
            cfg,
            |v| evaluate(&ad, v, &mask, |p| problem.transition_terms(p, true).0),
            progress,
        );
        progress.finish();
        diverged |= bad;
        let (terms, probs) = problem.transition_terms(tensor_f64(x.clone(), [x.len()], &ad), true);
        stages.push(StageReport::new("stage3", started, evaluations, &terms, termination));
        clip = pose_clip(&x, t, s, model, device);
        if cfg.estimate_floor {
            floor = floor_of(&x[x.len() - 3..]);
        }
        if priors.config.out_dim() > crate::model::DELTA {
            contacts = with_first_frame(&to_vec_f64(probs));
        }
    }
    if !cfg.skip_motion_prior && cfg.motion_prior == MotionPriorMode::Rollout {
        let started = Instant::now();
        let states = crate::state::clip_states(&clip, 0, t, &ad);
        let z0 = {
            let prev = states.clone().narrow(0, 0, t - 1);
            let next = states.clone().narrow(0, 1, t - 1);
            let frame = Frame::of(&prev);
            priors.model.posterior(frame.to_canonical(prev), frame.to_canonical(next)).mean
        };
        let mut y = to_vec_f64(states.narrow(0, 0, 1));
        y.extend(to_vec_f64(z0));
        y.extend(&clip.betas);
        let betas_at = y.len() - s;
        if cfg.estimate_floor {
            y.extend([0.0; 3]);
        }
        let n3 = cfg.iterations[2];
        let (warm_end, frozen_end) = ((n3 * 30).div_ceil(70), (n3 * 55).div_ceil(70));
        let warm_frames = cfg.warmup_frames.clamp(2, t);
        progress.start("fit stage 3 (motion prior)", (n3 * cfg.lbfgs.max_iters * 5 / 4) as u64);
        let mut evaluations = 0;
        let mut termination = Termination::IterationLimit;
        for (phase, iters) in [
            (Phase::Warmup, warm_end),
            (Phase::NoContacts, frozen_end - warm_end),
            (Phase::Full, n3 - frozen_end),
        ] {
            let frames = if phase == Phase::Warmup { warm_frames } else { t };
            let mask: Vec<f64> = (0..y.len())
                .map(|i| if phase == Phase::NoContacts && i < STATE { 0.0 } else { 1.0 })
                .collect();
            let (e, last, bad) = minimize(
                &mut y,
                iters,
                cfg,
                |v| evaluate(&ad, v, &mask, |p| problem.motion_terms(p, frames, phase).0),
                progress,
            );
            evaluations += e;
            termination = last;
            diverged |= bad;
        }
        progress.finish();
        let (terms, states, probs) =
            problem.motion_terms(tensor_f64(y.clone(), [y.len()], &ad), t, Phase::Full);
        stages.push(StageReport::new("stage3", started, evaluations, &terms, termination));
        clip = clip_of_states(&to_vec_f64(states), t, &y[betas_at..betas_at + s], model, device);
        if cfg.estimate_floor {
            floor = floor_of(&y[y.len() - 3..]);
        }
        if priors.config.out_dim() > crate::model::DELTA {
            contacts = with_first_frame(&to_vec_f64(probs));
        }
    }
    let rms = rms(&clip, &floor);
    diverged |= !rms.is_finite() || rms > start_rms;
    Ok(FitResult {
        motion: motion_of_clip(&clip, model),
        joints: clip.joints.clone(),
        contacts,
        stages,
        data_rms: rms,
        diverged,
        floor,
    })
}

/// Per-frame contact probabilities from those of frames `1..T` (frame 0 copies frame 1).
fn with_first_frame(probs: &[f64]) -> Vec<[f64; 9]> {
    let rows: Vec<[f64; 9]> = probs.chunks_exact(9).map(|c| c.try_into().unwrap()).collect();
    rows.first().copied().into_iter().chain(rows).collect()
}

/// Observation-layout points of a clip's parameters, and their RMS distance to `obs`.
fn rms_of(obs: &Observations, clip: &Clip, model: &BodyModel, device: &Device) -> f64 {
    let points = match obs.layout {
        PointLayout::Joints22 => clip.joints.clone(),
        PointLayout::Keypoints23 => keypoints_of(clip, model, device),
        PointLayout::Markers43 => markers_of(&motion_of_clip(clip, model), model, device),
    };
    data_rms(obs, &points)
}

/// The 23 keypoints of a clip's parameters.
pub fn keypoints_of(clip: &Clip, model: &BodyModel, device: &Device) -> Vec<Vec<V3>> {
    keypoints_of_motion(&motion_of_clip(clip, model), model, device)
}

/// The 23 keypoints of a motion.
pub fn keypoints_of_motion(motion: &Motion, model: &BodyModel, device: &Device) -> Vec<Vec<V3>> {
    let body = BodyTensors::new(model, device);
    let t = motion.frames();
    let b = motion.betas_tensor(t, device);
    let k = body.kinematics(b.clone(), &motion.pose(0..t, device));
    let v = to_vec_f64(body.keypoints(b, &k));
    v.chunks_exact(69).map(|f| f.chunks_exact(3).map(|p| [p[0], p[1], p[2]]).collect()).collect()
}

/// The 23 keypoints of a fit in the observations' world.
pub fn world_keypoints(result: &FitResult, model: &BodyModel, device: &Device) -> Vec<Vec<V3>> {
    in_world(&keypoints_of_motion(&result.motion, model, device), &result.floor)
}

/// The 43 markers of a motion.
pub fn markers_of(motion: &Motion, model: &BodyModel, device: &Device) -> Vec<Vec<V3>> {
    clouds::subset_vertices_of(motion, model, &markers::marker_vertices(model), device)
}

/// A clip of world states `[T * 339]` (joints recomputed through the body model).
fn clip_of_states(s: &[f64], t: usize, betas: &[f64], model: &BodyModel, device: &Device) -> Clip {
    let mat = |x: &[f64]| -> Mat3 { [[x[0], x[1], x[2]], [x[3], x[4], x[5]], [x[6], x[7], x[8]]] };
    let rows: Vec<&[f64]> = s.chunks_exact(STATE).collect();
    let trans: Vec<V3> = rows.iter().map(|r| [r[TRANS], r[TRANS + 1], r[TRANS + 2]]).collect();
    let root: Vec<Mat3> = rows.iter().map(|r| mat(&r[ROOT..ROOT + 9])).collect();
    let pose_body: Vec<Vec<Mat3>> = rows
        .iter()
        .map(|r| (0..BODY_ROTATIONS).map(|k| mat(&r[POSE + 9 * k..POSE + 9 * k + 9])).collect())
        .collect();
    let body = BodyTensors::new(model, device);
    let joints = body_joints_of(&body, betas, &trans, &root, &pose_body, device);
    Clip {
        name: "fit".into(),
        source: "fit".into(),
        betas: betas.to_vec(),
        trans,
        root_orient: root,
        pose_body,
        joints,
        contacts: vec![[0.0; 9]; t],
    }
}

/// What a fit was given.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum InputKind {
    Joints3d,
    Keypoints3d,
    Markers3d,
    Joints2d,
    Points3d,
    Points3dJoints2d,
}

/// `fit.json`: what was fitted, how, and how it ended.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct FitSummary {
    pub observations: String,
    pub input: InputKind,
    pub frames: usize,
    /// Points that were NaN or missing in the input (fitted with confidence 0).
    pub masked_points: usize,
    pub config: FitConfig,
    pub stages: Vec<StageReport>,
    pub seconds: f64,
    /// RMS distance of the fitted points to the observed ones, in `data_rms_unit`.
    pub data_rms: f64,
    /// "m" for 3D observations, "px" for 2D.
    pub data_rms_unit: String,
    pub diverged: bool,
    /// The floor in the observations' world (the motion is in its frame).
    pub floor: Floor,
    /// The floor as the plane `n . x = d`: `[n, d]`.
    pub floor_plane: [f64; 4],
}

/// The optional outputs of [`write_fit`].
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct FitOutputs {
    /// `fit.gif`.
    pub gif: bool,
    /// `vertices` `[T, V, 3]` (float32, the floor's frame) in `fit.npz`.
    pub vertices: bool,
}

impl FitSummary {
    /// The summary of `result`, fitted to `observations` (a name) of kind `input` in
    /// `seconds`.
    pub fn new(
        observations: String,
        input: InputKind,
        masked_points: usize,
        config: FitConfig,
        result: &FitResult,
        seconds: f64,
    ) -> FitSummary {
        FitSummary {
            observations,
            input,
            frames: result.motion.frames(),
            masked_points,
            config,
            stages: result.stages.clone(),
            seconds,
            data_rms: result.data_rms,
            data_rms_unit: if input == InputKind::Joints2d { "px" } else { "m" }.into(),
            diverged: result.diverged,
            floor: result.floor,
            floor_plane: result.floor.plane(),
        }
    }
}

/// Write a fit: `fit.npz` (per-frame parameters, joints and contact probabilities in the
/// floor's frame; `floor` the plane `[n, d]` and `floor_to_world` the 4x4 map into the
/// observations' world; `vertices` on request), `fit.bvh`, `fit.json`, `index.html` and, unless `gif` is false,
/// `fit.gif` with the observed points (world, per frame) drawn over the body.
pub fn write_fit(
    dir: &Path,
    result: &FitResult,
    summary: &FitSummary,
    observed: Option<&[Vec<V3>]>,
    model: &BodyModel,
    outputs: FitOutputs,
    device: &Device,
) -> Result<()> {
    let gif = outputs.gif;
    use motionkit_data::npz::{Npy, write_npz};
    std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, "create", e))?;
    let t = result.motion.frames();
    let mut npz = motionkit_body::io::params_npz(model, &result.motion)?;
    npz.insert(
        "joints".into(),
        Npy::f64(vec![t, 22, 3], result.joints.iter().flatten().flatten().copied().collect()),
    );
    if !result.contacts.is_empty() {
        npz.insert(
            "contact_probabilities".into(),
            Npy::f64(vec![t, 9], result.contacts.iter().flatten().copied().collect()),
        );
    }
    if outputs.vertices {
        let body = BodyTensors::new(model, device);
        let v = motionkit_body::io::posed_vertices(model, &body, &result.motion, device)?;
        let n = model.vertex_count();
        npz.insert(
            "vertices".into(),
            Npy { shape: vec![t, n, 3], data: motionkit_data::npz::NpyData::F32(v.concat()) },
        );
    }
    npz.insert("floor".into(), Npy::f64(vec![4], result.floor.plane().to_vec()));
    npz.insert(
        "floor_to_world".into(),
        Npy::f64(vec![4, 4], result.floor.to_world_matrix().to_vec()),
    );
    write_npz(&dir.join("fit.npz"), &npz)?;
    motionkit_body::io::to_bvh(model, &result.motion)?.write(&dir.join("fit.bvh"))?;
    let json = serde_json::to_string_pretty(summary).expect("summary serializes");
    motionkit_base::fs::write_atomic(&dir.join("fit.json"), json.as_bytes())?;
    let mut page = motionkit_viz::html::Page::new("motionkit humor fit");
    page.heading(1, "HuMoR fit").paragraph(&format!(
        "{}: {} frames of {:?}, {} points masked; {:.1} {} RMS from the observed points in {:.1} s{}.",
        summary.observations,
        summary.frames,
        summary.input,
        summary.masked_points,
        if summary.data_rms_unit == "m" { 1000.0 * summary.data_rms } else { summary.data_rms },
        if summary.data_rms_unit == "m" { "mm" } else { "px" },
        summary.seconds,
        if summary.diverged { " (DIVERGED: do not trust this motion)" } else { "" }
    ));
    let header: Vec<String> = ["stage", "seconds", "evaluations", "energy", "termination", "terms"]
        .map(String::from)
        .to_vec();
    let rows: Vec<Vec<String>> = summary
        .stages
        .iter()
        .map(|s| {
            vec![
                s.stage.clone(),
                format!("{:.1}", s.seconds),
                s.evaluations.to_string(),
                format!("{:.4}", s.energy),
                s.termination.clone(),
                s.terms.iter().map(|(k, v)| format!("{k} {v:.4}")).collect::<Vec<_>>().join(", "),
            ]
        })
        .collect();
    page.table(&header, &rows);
    if gif {
        page.image_grid(
            &[(
                "fit.gif".to_string(),
                "body (blue), contacts (red), observations (green)".to_string(),
            )],
            480,
        );
    }
    motionkit_base::fs::write_atomic(&dir.join("index.html"), page.render().as_bytes())?;
    if gif {
        // the observations into the floor's frame, where the body is drawn
        let observed: Option<Vec<Vec<V3>>> = observed.map(|o| {
            o.iter().map(|f| f.iter().map(|p| result.floor.to_floor(*p)).collect()).collect()
        });
        let overlay = crate::render::Overlay {
            contacts: (!result.contacts.is_empty()).then_some(result.contacts.as_slice()),
            points: observed.as_deref(),
            path: None,
        };
        let body = BodyTensors::new(model, device);
        crate::render::write_gif(
            &dir.join("fit.gif"),
            model,
            &body,
            &result.motion,
            overlay,
            device,
        )?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::{DatasetIndex, Split};
    use motionkit_core::preset::Preset;

    fn setup() -> (BodyModel, Clip, Priors, Device) {
        let model = BodyModel::load(&motionkit_body::model::default_dir()).unwrap();
        let data = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../data/humor-deepmimic");
        let clip = DatasetIndex::read(&data).unwrap().load(&data, Split::Val).unwrap().remove(0);
        let device = Device::flex();
        let ad = device.clone().autodiff();
        let config = HumorConfig::preset(Preset::Tiny);
        let net = motionkit_core::backend::with_seed(&ad, 1, || config.init(&ad)).no_grad();
        let gmm_cfg = motionkit_core::gmm::GmmConfig {
            components: 2,
            max_iters: 20,
            tol: 1e-4,
            reg_covar: 1e-3,
            kmeans_iters: 5,
            seed: 0,
        };
        let init = crate::init_gmm::fit(std::slice::from_ref(&clip), &gmm_cfg, &device).unwrap();
        let pose = Gmm::fit(&pose_prior::poses(std::slice::from_ref(&clip)), &gmm_cfg).unwrap();
        (model, clip, Priors { model: net, config, init, pose }, device)
    }

    /// Every term of every stage decreases along its own negative gradient.
    #[test]
    fn each_energy_term_decreases_along_its_gradient() {
        let (model, clip, priors, device) = setup();
        let t = 8;
        let obs = Observations {
            layout: PointLayout::Joints22,
            fps: 30.0,
            points: clip.joints[..t].to_vec(),
            confidence: vec![vec![1.0; 22]; t],
            masked: 0,
        };
        let ad = device.clone().autodiff();
        // every kind of data term at once: joints, a point cloud (the true body's vertices,
        // moved) and 2D keypoints (the true ones seen by a camera, moved)
        let motion = motion_of_frames(&clip, 0..t, &model);
        let indices = cloud_vertices(&model);
        let cloud = clouds::PointClouds {
            fps: 30.0,
            frames: clouds::subset_vertices_of(&motion, &model, &indices[..200], &device)
                .into_iter()
                .map(|f| f.into_iter().map(|p| rot3::add(p, [0.02, -0.01, 0.03])).collect())
                .collect(),
        };
        let (cloud_points, valid) = cloud.padded();
        let camera = camera::Camera {
            intrinsics: camera::Intrinsics { fx: 1000.0, fy: 1000.0, cx: 960.0, cy: 540.0 },
            extrinsics: vec![camera::Extrinsic {
                rotation: [[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]],
                translation: [0.0, 1.2, 4.0],
            }],
            moving: false,
        };
        let keypoints = camera::Keypoints2d {
            fps: 30.0,
            points: keypoints_of_motion(&motion, &model, &device)
                .iter()
                .enumerate()
                .map(|(f, k)| {
                    k.iter()
                        .map(|p| camera.project(f, rot3::add(*p, [0.05, 0.0, 0.0])).unwrap())
                        .collect()
                })
                .collect(),
            confidence: vec![vec![0.8; 23]; t],
            empty_frames: 0,
        };
        let n = valid[0].len();
        let data = vec![
            DataTerm::Points {
                layout: PointLayout::Joints22,
                obs: tensor_f64(
                    obs.points.iter().flatten().flatten().copied().collect(),
                    [t, 22, 3],
                    &ad,
                ),
                conf: Tensor::ones([t, 22, 1], &ad),
                markers: None,
            },
            DataTerm::Cloud {
                obs: tensor_f64(
                    cloud_points.iter().flatten().flatten().copied().collect(),
                    [t, n, 3],
                    &ad,
                ),
                valid,
                vertices: VertexSubset::new(&model, &indices, &ad),
            },
            pixel_term(&keypoints, &camera, &ad),
        ];
        let problem = Problem {
            priors: &priors,
            body: BodyTensors::new(&model, &ad),
            device: ad.clone(),
            frames: t,
            betas: model.beta_count(),
            data,
            weights: FitWeights {
                data_2d: 1e-3,
                floor: 0.5,
                ..FitConfig::for_layout(obs.layout).weights
            },
            floor: true,
        };
        // a perturbed pose: every term away from its minimum
        let (trans, roots) = initial_root(&obs);
        let mut x: Vec<f64> = trans.iter().flatten().copied().collect();
        x.extend(roots.iter().flatten());
        x.extend((0..63 * t + model.beta_count()).map(|i| 0.2 * ((i as f64) * 0.7).sin()));
        x.extend([0.05, -0.03, 0.1]); // the floor (stage 3)
        let mask = vec![1.0; x.len()];
        type Energy<'a> = Box<dyn Fn(Tensor<1>) -> Terms + 'a>;
        let energies: Vec<(&str, Energy)> = vec![
            ("stage 2", Box::new(|p| problem.pose_terms(p, 2))),
            ("transitions", Box::new(|p| problem.transition_terms(p, true).0)),
        ];
        for (stage, energy) in &energies {
            let names: Vec<&str> =
                energy(tensor_f64(x.clone(), [x.len()], &ad)).iter().map(|t| t.0).collect();
            for name in names {
                let one = |p: Tensor<1>| -> Terms {
                    energy(p).into_iter().filter(|(n, _)| *n == name).collect()
                };
                let (f0, g) = evaluate(&ad, &x, &mask, one);
                let norm = g.iter().map(|v| v * v).sum::<f64>().sqrt();
                assert!(norm > 0.0, "{stage}: '{name}' has no gradient");
                let step = 1e-3 / norm.max(1.0);
                let y: Vec<f64> = x.iter().zip(&g).map(|(x, g)| x - step * g).collect();
                let (f1, _) = evaluate(&ad, &y, &mask, one);
                assert!(f1 < f0, "{stage}: '{name}' did not decrease: {f0} -> {f1}");
            }
        }
        // and the rollout energy of stage 3
        let states = crate::state::clip_states(&clip, 0, t, &ad);
        let mut y = to_vec_f64(states.narrow(0, 0, 1));
        y.extend((0..(t - 1) * priors.config.latent).map(|i| 0.3 * (i as f64).cos()));
        y.extend(vec![0.1; model.beta_count()]);
        y.extend([0.05, -0.03, 0.1]);
        let mask = vec![1.0; y.len()];
        for name in [
            "data",
            "data_cloud",
            "data_2d",
            "floor",
            "motion_prior",
            "init_prior",
            "consistency",
            "bone_length",
        ] {
            let one = |p: Tensor<1>| -> Terms {
                problem
                    .motion_terms(p, t, Phase::Full)
                    .0
                    .into_iter()
                    .filter(|(n, _)| *n == name)
                    .collect()
            };
            let (f0, g) = evaluate(&ad, &y, &mask, one);
            let norm = g.iter().map(|v| v * v).sum::<f64>().sqrt();
            let step = 1e-3 / norm.max(1.0);
            let z: Vec<f64> = y.iter().zip(&g).map(|(x, g)| x - step * g).collect();
            let (f1, _) = evaluate(&ad, &z, &mask, one);
            assert!(f1 < f0, "rollout: '{name}' did not decrease: {f0} -> {f1}");
        }
    }
}
