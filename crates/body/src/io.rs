//! Motion of the body model on the host, and its exports: BVH (opens in Blender and other DCC
//! tools), one OBJ or PLY mesh per frame, and an NPZ of per-frame parameters.

use std::path::Path;

use motionkit_core::backend::{Device, tensor_f64, to_vec};
use motionkit_data::bvh::{Bvh, BvhJoint, Channel};
use motionkit_data::npz::{Npy, NpyData, Npz, write_npz};
use motionkit_geometry::rot3::{self, Mat3, V3};

use crate::forward::{BodyTensors, Pose};
use crate::model::BodyModel;
use crate::{Error, Result};

/// A clip of the body: one shape, and per frame the root position and one rotation per bone
/// (anny's `local-ref`: world axes, relative to the rest pose; see [`crate::model`]).
#[derive(Clone, Debug, PartialEq)]
pub struct Motion {
    pub betas: Vec<f64>,
    pub fps: f64,
    pub translation: Vec<V3>,
    /// `[T][B]` rotations.
    pub rotations: Vec<Vec<Mat3>>,
}

impl Motion {
    pub fn frames(&self) -> usize {
        self.translation.len()
    }

    /// The pose of frames `range` as tensors.
    pub fn pose(&self, range: std::ops::Range<usize>, device: &Device) -> Pose {
        let n = range.len();
        let b = self.rotations[0].len();
        let rot: Vec<f64> = self.rotations[range.clone()]
            .iter()
            .flatten()
            .flat_map(|m| m.iter().flatten().copied())
            .collect();
        let trans: Vec<f64> = self.translation[range].iter().flatten().copied().collect();
        Pose {
            rotations: tensor_f64(rot, [n, b, 3, 3], device),
            translation: tensor_f64(trans, [n, 3], device),
        }
    }

    pub fn betas_tensor(&self, n: usize, device: &Device) -> motionkit_core::Tensor<2> {
        let s = self.betas.len();
        tensor_f64(self.betas.iter().copied().cycle().take(n * s).collect(), [n, s], device)
    }

    fn check(&self, model: &BodyModel) -> Result<()> {
        let b = model.bone_count();
        if self.frames() == 0
            || self.rotations.len() != self.frames()
            || self.rotations.iter().any(|r| r.len() != b)
        {
            return Err(Error::invalid(
                "motion",
                format!("expected at least one frame with {b} bone rotations each"),
            ));
        }
        if self.betas.len() != model.beta_count() {
            return Err(Error::invalid(
                "motion",
                format!("{} betas, the model has {}", self.betas.len(), model.beta_count()),
            ));
        }
        if !(self.fps > 0.0 && self.fps.is_finite()) {
            return Err(Error::invalid(
                "motion",
                format!("frame rate {}, expected a positive number", self.fps),
            ));
        }
        Ok(())
    }
}

/// anny (Z up, facing -Y) -> BVH/Blender import convention (Y up, facing +Z... as Blender's
/// default `-Z forward, Y up` import puts it back to Z up facing -Y): `(x, y, z) -> (x, z, -y)`.
const TO_BVH: Mat3 = [[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]];

/// The motion as a BVH clip on the model's skeleton (metres, Y up; the rest pose is anny's
/// reference A-pose).
pub fn to_bvh(model: &BodyModel, motion: &Motion) -> Result<Bvh> {
    motion.check(model)?;
    let heads = model.rest_heads(&motion.betas);
    let parents = &model.meta.bone_parents;
    let b = model.bone_count();
    let conv = |v: V3| rot3::apply(&TO_BVH, v);
    let mut joints = Vec::with_capacity(b);
    let mut first = 0;
    for c in 0..b {
        let parent = (parents[c] >= 0).then(|| parents[c] as usize);
        let offset = parent.map_or([0.0; 3], |p| conv(rot3::sub(heads[c], heads[p])));
        let channels = if parent.is_none() {
            vec![
                Channel::Xposition,
                Channel::Yposition,
                Channel::Zposition,
                Channel::Zrotation,
                Channel::Xrotation,
                Channel::Yrotation,
            ]
        } else {
            vec![Channel::Zrotation, Channel::Xrotation, Channel::Yrotation]
        };
        let leaf = !parents.contains(&(c as i64));
        // an end site continuing the bone by half its length (cosmetic: DCC tools draw it)
        let end_site = leaf.then(|| rot3::scale(offset, 0.5));
        joints.push(BvhJoint {
            name: model.meta.bone_names[c].clone(),
            parent,
            offset,
            channels: channels.clone(),
            end_site,
            first_channel: first,
        });
        first += channels.len();
    }
    let to_t = rot3::transpose(&TO_BVH);
    let frames = (0..motion.frames())
        .map(|t| {
            let mut row = conv(motion.translation[t]).to_vec();
            for c in 0..b {
                let local = rot3::mul(&rot3::mul(&TO_BVH, &motion.rotations[t][c]), &to_t);
                let [z, x, y] = rot3::euler_zxy(&local);
                row.extend([z.to_degrees(), x.to_degrees(), y.to_degrees()]);
            }
            row
        })
        .collect();
    Ok(Bvh { joints, frame_time: 1.0 / motion.fps, frames })
}

/// Per-frame parameters as NPZ: `betas [S]`, `trans [T, 3]` (root position), `root_orient
/// [T, 3]` and `pose_body [T, 63]` (axis-angle of the SMPL-22 bones after the root, in SMPL
/// order), `rotations [T, B, 3, 3]` (every bone), `mocap_framerate`, `bone_names`.
pub fn write_params_npz(path: &Path, model: &BodyModel, motion: &Motion) -> Result<()> {
    write_npz(path, &params_npz(model, motion)?)
}

/// The arrays [`write_params_npz`] writes (callers may add their own before writing).
pub fn params_npz(model: &BodyModel, motion: &Motion) -> Result<Npz> {
    motion.check(model)?;
    let t = motion.frames();
    let b = model.bone_count();
    let mut npz = Npz::new();
    npz.insert("betas".into(), Npy::f64(vec![motion.betas.len()], motion.betas.clone()));
    npz.insert(
        "trans".into(),
        Npy::f64(vec![t, 3], motion.translation.iter().flatten().copied().collect()),
    );
    let aa = |m: &Mat3| rot3::matrix_to_axis_angle(m);
    let smpl = &model.meta.smpl22_bones;
    npz.insert(
        "root_orient".into(),
        Npy::f64(vec![t, 3], motion.rotations.iter().flat_map(|r| aa(&r[smpl[0]])).collect()),
    );
    npz.insert(
        "pose_body".into(),
        Npy::f64(
            vec![t, 63],
            motion
                .rotations
                .iter()
                .flat_map(|r| smpl[1..].iter().flat_map(|&i| aa(&r[i])).collect::<Vec<f64>>())
                .collect(),
        ),
    );
    npz.insert(
        "rotations".into(),
        Npy::f64(
            vec![t, b, 3, 3],
            motion.rotations.iter().flatten().flat_map(|m| m.iter().flatten().copied()).collect(),
        ),
    );
    npz.insert("mocap_framerate".into(), Npy::f64(vec![], vec![motion.fps]));
    npz.insert(
        "bone_names".into(),
        Npy { shape: vec![b], data: NpyData::Str(model.meta.bone_names.clone()) },
    );
    Ok(npz)
}

/// Mesh file formats.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum MeshFormat {
    Obj,
    Ply,
}

/// Posed vertices `[V * 3]` of every frame, computed in chunks of 64 frames.
pub fn posed_vertices(
    model: &BodyModel,
    body: &BodyTensors,
    motion: &Motion,
    device: &Device,
) -> Result<Vec<Vec<f32>>> {
    motion.check(model)?;
    let mut out = Vec::with_capacity(motion.frames());
    let mut start = 0;
    while start < motion.frames() {
        let end = (start + 64).min(motion.frames());
        let pose = motion.pose(start..end, device);
        let betas = motion.betas_tensor(end - start, device);
        let k = body.kinematics(betas.clone(), &pose);
        let v = to_vec(body.vertices(betas, &k));
        let per = v.len() / (end - start);
        out.extend(v.chunks_exact(per).map(|c| c.to_vec()));
        start = end;
    }
    Ok(out)
}

/// One mesh per frame into `dir` (`frame_00000.obj` ...); returns the paths written.
pub fn write_meshes(
    dir: &Path,
    format: MeshFormat,
    model: &BodyModel,
    body: &BodyTensors,
    motion: &Motion,
    device: &Device,
) -> Result<Vec<std::path::PathBuf>> {
    let frames = posed_vertices(model, body, motion, device)?;
    let mut paths = Vec::with_capacity(frames.len());
    for (t, v) in frames.iter().enumerate() {
        let path = dir.join(format!(
            "frame_{t:05}.{}",
            if format == MeshFormat::Obj { "obj" } else { "ply" }
        ));
        match format {
            MeshFormat::Obj => motionkit_data::mesh::write_obj(&path, v, &model.faces)?,
            MeshFormat::Ply => motionkit_data::mesh::write_ply(&path, v, None, &model.faces)?,
        }
        paths.push(path);
    }
    Ok(paths)
}
