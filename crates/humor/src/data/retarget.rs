//! Retargeting the motion of a source skeleton (DeepMimic's humanoid, a BVH file, SMPL) onto
//! the cmu_mb rig of the body model.
//!
//! Both skeletons have rest poses whose joint frames are aligned with their body axes. Each
//! cmu_mb bone takes its world rotation from a source joint, expressed in anny's axes; where
//! the two rest poses point a segment differently (anny's arms hang about 45 degrees down, a
//! BVH T-pose holds them level) an *aim* adds the smallest rotation that takes the anny
//! segment's rest direction onto the source segment's:
//!
//! `G_anny = W G_source B^T Q`, with `W` the source world axes in anny's world, `B` the source
//! body axes in anny's body axes and `Q = rotation_between(anny direction, B source direction)`.
//!
//! Local rotations follow as `D_c = G_parent^T G_c` (anny's `local-ref`).

use motionkit_body::BodyModel;
use motionkit_body::io::Motion;
use motionkit_geometry::rot3::{self, Mat3, V3};

/// One frame of the source: root position and every joint's world rotation (source axes).
#[derive(Clone, Debug)]
pub struct SourceFrame {
    pub root: V3,
    pub global: Vec<Mat3>,
}

/// Where a segment of the source points at rest.
#[derive(Clone, Copy, Debug)]
pub struct Aim {
    /// The cmu_mb bone at the far end of the segment.
    pub anny_child: usize,
    /// The source segment's rest direction in the source body axes.
    pub source_direction: V3,
}

/// How one cmu_mb bone gets its world rotation.
#[derive(Clone, Copy, Debug)]
pub enum BoneSource {
    /// A source joint's world rotation, corrected by `aim` when the rest poses differ.
    Joint { joint: usize, aim: Option<Aim> },
    /// A fraction of the rotation from source joint `from` to `to` (one source chest spread
    /// over several spine bones).
    Blend { from: usize, to: usize, fraction: f64 },
    /// The parent bone's world rotation (bones the source lacks).
    Parent,
}

/// A complete mapping of a source skeleton onto the rig.
#[derive(Clone, Debug)]
pub struct Retargeting {
    /// Source world axes -> anny world axes.
    pub world_axes: Mat3,
    /// Source body (rest pose) axes -> anny body axes (left +X, up +Z, forward -Y).
    pub body_axes: Mat3,
    /// One entry per cmu_mb bone.
    pub bones: Vec<BoneSource>,
    /// Source units -> metres for the root position.
    pub root_scale: f64,
    /// Added to the root position (metres, anny world).
    pub root_offset: V3,
}

impl Retargeting {
    /// The body motion at shape `betas` of the source frames (sampled at `fps`).
    pub fn apply(
        &self,
        frames: &[SourceFrame],
        model: &BodyModel,
        betas: &[f64],
        fps: f64,
    ) -> Motion {
        let heads = model.rest_heads(betas);
        let parents = &model.meta.bone_parents;
        let corrections: Vec<Mat3> = self
            .bones
            .iter()
            .enumerate()
            .map(|(c, s)| match s {
                BoneSource::Joint { aim: Some(aim), .. } => rot3::rotation_between(
                    rot3::sub(heads[aim.anny_child], heads[c]),
                    rot3::apply(&self.body_axes, aim.source_direction),
                ),
                _ => rot3::IDENTITY,
            })
            .collect();
        let body_t = rot3::transpose(&self.body_axes);
        let to_anny = |m: &Mat3| rot3::mul(&rot3::mul(&self.world_axes, m), &body_t);
        let mut motion =
            Motion { betas: betas.to_vec(), fps, translation: vec![], rotations: vec![] };
        for frame in frames {
            let mut g: Vec<Mat3> = Vec::with_capacity(parents.len());
            for (c, s) in self.bones.iter().enumerate() {
                g.push(match *s {
                    BoneSource::Joint { joint, .. } => {
                        rot3::mul(&to_anny(&frame.global[joint]), &corrections[c])
                    }
                    BoneSource::Blend { from, to, fraction } => {
                        let a = &frame.global[from];
                        let rel = rot3::mul(&rot3::transpose(a), &frame.global[to]);
                        to_anny(&rot3::mul(a, &rot3::power(&rel, fraction)))
                    }
                    BoneSource::Parent => g[parents[c] as usize],
                });
            }
            motion.rotations.push(local_rotations(&g, parents));
            let p = rot3::apply(&self.world_axes, frame.root);
            motion.translation.push(rot3::add(rot3::scale(p, self.root_scale), self.root_offset));
        }
        motion
    }
}

/// `D_c = G_parent^T G_c` (the root keeps its world rotation).
pub fn local_rotations(global: &[Mat3], parents: &[i64]) -> Vec<Mat3> {
    (0..global.len())
        .map(|c| match parents[c] {
            p if p < 0 => global[c],
            p => rot3::mul(&rot3::transpose(&global[p as usize]), &global[c]),
        })
        .collect()
}

/// Body axes of a rest skeleton from its up axis and a left-pointing vector (say right hip to
/// left hip): the matrix taking them to anny's +Z and +X, forward to -Y.
pub fn body_axes_from(up: V3, left: V3) -> Option<Mat3> {
    let u = rot3::scale(up, 1.0 / rot3::norm(up));
    let l = rot3::sub(left, rot3::scale(u, rot3::dot(left, u)));
    let len = rot3::norm(l);
    if len.is_nan() || len <= 1e-9 {
        return None;
    }
    let l = rot3::scale(l, 1.0 / len);
    let forward = rot3::cross(l, u);
    // rows: the source vectors that become anny's x (left), y (backward), z (up)
    Some([l, rot3::scale(forward, -1.0), u])
}

/// Limb lengths (metres) to fit a shape to: bone pairs of the rig and their target lengths.
#[derive(Clone, Debug)]
pub struct LimbTargets {
    pub limbs: Vec<(usize, usize, f64)>,
    /// Height of the `LeftArm` head above the pelvis, when known.
    pub shoulder_height: Option<f64>,
}

/// Betas whose limb lengths best match `targets` (Gauss-Newton with a small ridge on the
/// betas).
pub fn fit_betas(model: &BodyModel, targets: &LimbTargets) -> Vec<f64> {
    let s = model.beta_count();
    let arm = model.bone("LeftArm").expect("cmu_mb bone");
    let residuals = |b: &[f64]| -> Vec<f64> {
        let h = model.rest_heads(b);
        let mut r: Vec<f64> =
            targets.limbs.iter().map(|&(a, c, l)| rot3::norm(rot3::sub(h[c], h[a])) - l).collect();
        if let Some(height) = targets.shoulder_height {
            r.push(h[arm][2] - h[0][2] - height);
        }
        r.extend(b.iter().map(|x| 0.01 * x));
        r
    };
    let mut b = vec![0.0; s];
    for _ in 0..20 {
        let r0 = residuals(&b);
        let jac: Vec<Vec<f64>> = (0..s)
            .map(|k| {
                let mut bk = b.clone();
                bk[k] += 1e-4;
                residuals(&bk).iter().zip(&r0).map(|(x, y)| (x - y) / 1e-4).collect()
            })
            .collect();
        // normal equations (J^T J) d = -J^T r
        let mut a = vec![0.0; s * s];
        let mut g = vec![0.0; s];
        for i in 0..s {
            for j in 0..s {
                a[i * s + j] = jac[i].iter().zip(&jac[j]).map(|(x, y)| x * y).sum();
            }
            g[i] = -jac[i].iter().zip(&r0).map(|(x, y)| x * y).sum::<f64>();
        }
        let Some(l) = motionkit_core::linalg::cholesky(&a, s) else { break };
        let y = motionkit_core::linalg::forward_solve(&l, &g, s);
        let d = motionkit_core::linalg::backward_solve_transposed(&l, &y, s);
        for k in 0..s {
            b[k] += d[k];
        }
        if d.iter().map(|x| x * x).sum::<f64>() < 1e-12 {
            break;
        }
    }
    b
}

/// Resample a motion at `fps` (rotations interpolated on the sphere, positions linearly).
pub fn resample(motion: &Motion, fps: f64) -> Motion {
    let t = motion.frames();
    if (motion.fps - fps).abs() < 1e-9 || t < 2 {
        return Motion { fps, ..motion.clone() };
    }
    let duration = (t - 1) as f64 / motion.fps;
    let n_out = (duration * fps + 1e-9).floor() as usize + 1;
    let mut out =
        Motion { betas: motion.betas.clone(), fps, translation: vec![], rotations: vec![] };
    for k in 0..n_out {
        let x = k as f64 / fps * motion.fps;
        let i = (x.floor() as usize).min(t - 2);
        let alpha = (x - i as f64).clamp(0.0, 1.0);
        let (a, b) = (motion.translation[i], motion.translation[i + 1]);
        out.translation.push(rot3::add(a, rot3::scale(rot3::sub(b, a), alpha)));
        out.rotations.push(
            motion.rotations[i]
                .iter()
                .zip(&motion.rotations[i + 1])
                .map(|(ra, rb)| {
                    rot3::mul(ra, &rot3::power(&rot3::mul(&rot3::transpose(ra), rb), alpha))
                })
                .collect(),
        );
    }
    out
}
