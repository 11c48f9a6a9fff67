//! The differentiable forward pass on tensors, batched over `N` frames (`N = B x T` for clips):
//! shape blending, forward kinematics (anny's `local-ref` on cmu_mb), linear blend skinning,
//! bone positions, SMPL-22 joints and the 23 keypoints.
//!
//! Kinematics runs level by level of the bone tree (10 levels for 31 bones), so a batch costs
//! a few dozen tensor operations whatever its size. Keypoints never build the mesh: a keypoint
//! is a fixed mix of skinned vertices, hence `kp_k = Σ_b (G_b p_kb(β) + m_kb t_b)` with
//! `m_kb = Σ_v R_kv w_vb`, `p_kb = Σ_v R_kv w_vb v_v(β)` precomputed per shape basis.

use motionkit_core::backend::{Device, Int, Tensor, int_tensor, tensor};

use crate::model::BodyModel;

/// Pose of `N` frames: one rotation per bone in world axes (`[N, B, 3, 3]`) and the root
/// bone's world position (`[N, 3]`).
#[derive(Clone, Debug)]
pub struct Pose {
    pub rotations: Tensor<4>,
    pub translation: Tensor<2>,
}

/// Forward kinematics of `N` frames.
#[derive(Clone, Debug)]
pub struct Kinematics {
    /// Global bone rotations `[N, B, 3, 3]`.
    pub rotations: Tensor<4>,
    /// Posed bone heads (the joints) `[N, B, 3]`.
    pub joints: Tensor<3>,
    /// Rest bone heads at the frame's shape `[N, B, 3]`.
    pub rest_heads: Tensor<3>,
}

/// One level of the bone tree: its bones and their parents, as positions in level order.
struct Level {
    bones: Tensor<1, Int>,
    parents_in_order: Tensor<1, Int>,
    parents: Tensor<1, Int>,
}

/// A fixed set of mesh vertices (markers), skinned without the rest of the mesh.
pub struct VertexSubset {
    count: usize,
    /// Skinning weights `[M, B]`.
    skin: Tensor<2>,
    mean: Tensor<2>,
    basis: Tensor<2>,
}

impl VertexSubset {
    /// The vertices `indices` of `model` on `device`.
    pub fn new(model: &BodyModel, indices: &[usize], device: &Device) -> VertexSubset {
        let (v, b, s, m) =
            (model.vertex_count(), model.bone_count(), model.beta_count(), indices.len());
        let mut skin = vec![0.0f32; m * b];
        let mut mean = Vec::with_capacity(m * 3);
        let mut basis = vec![0.0f32; s * m * 3];
        for (r, &i) in indices.iter().enumerate() {
            for k in 0..model.influences {
                let j = i * model.influences + k;
                skin[r * b + model.skin_bones[j] as usize] += model.skin_weights[j];
            }
            mean.extend_from_slice(&model.vertices[i * 3..i * 3 + 3]);
            for k in 0..s {
                for c in 0..3 {
                    basis[k * m * 3 + r * 3 + c] = model.vertex_basis[(k * v + i) * 3 + c];
                }
            }
        }
        VertexSubset {
            count: m,
            skin: tensor(skin, [m, b], device),
            mean: tensor(mean, [1, m * 3], device),
            basis: tensor(basis, [s, m * 3], device),
        }
    }

    pub fn len(&self) -> usize {
        self.count
    }

    pub fn is_empty(&self) -> bool {
        self.count == 0
    }
}

/// The body model's arrays on a device.
pub struct BodyTensors {
    device: Device,
    bones: usize,
    vertices: usize,
    betas: usize,
    keypoints: usize,
    mean_vertices: Tensor<2>,
    vertex_basis: Tensor<2>,
    mean_heads: Tensor<2>,
    head_basis: Tensor<2>,
    /// Dense skinning weights `[V, B]`.
    skin: Tensor<2>,
    levels: Vec<Level>,
    /// Bone index -> position in level order.
    order_inverse: Tensor<1, Int>,
    smpl22: Tensor<1, Int>,
    /// Bone -> its row in `[SMPL-22 rotations; identity]`.
    smpl22_expand: Tensor<1, Int>,
    keypoint_mass: Tensor<2>,
    keypoint_points: Tensor<2>,
    keypoint_point_basis: Tensor<2>,
}

impl BodyTensors {
    pub fn new(model: &BodyModel, device: &Device) -> BodyTensors {
        let (v, b, s) = (model.vertex_count(), model.bone_count(), model.beta_count());
        let mut skin = vec![0.0f32; v * b];
        for i in 0..v {
            for k in 0..model.influences {
                let j = i * model.influences + k;
                skin[i * b + model.skin_bones[j] as usize] += model.skin_weights[j];
            }
        }
        let (levels, order) = bone_levels(&model.meta.bone_parents);
        let mut inverse = vec![0i64; b];
        for (pos, &bone) in order.iter().enumerate() {
            inverse[bone] = pos as i64;
        }
        let level_tensors = levels
            .iter()
            .skip(1)
            .map(|bones| {
                let parents: Vec<i64> = bones.iter().map(|&c| model.meta.bone_parents[c]).collect();
                let in_order: Vec<i64> = parents.iter().map(|&p| inverse[p as usize]).collect();
                let ids: Vec<i64> = bones.iter().map(|&c| c as i64).collect();
                Level {
                    bones: int_tensor(ids, [bones.len()], device),
                    parents_in_order: int_tensor(in_order, [bones.len()], device),
                    parents: int_tensor(parents, [bones.len()], device),
                }
            })
            .collect();
        let (mass, points, point_basis) = keypoint_bone_mix(model, &skin);
        let nk = model.keypoint_count();
        let mut expand = vec![22i64; b];
        for (j, &bone) in model.meta.smpl22_bones.iter().enumerate() {
            expand[bone] = j as i64;
        }
        BodyTensors {
            device: device.clone(),
            bones: b,
            vertices: v,
            betas: s,
            keypoints: nk,
            mean_vertices: tensor(model.vertices.clone(), [1, v * 3], device),
            vertex_basis: tensor(model.vertex_basis.clone(), [s, v * 3], device),
            mean_heads: tensor(model.heads.clone(), [1, b * 3], device),
            head_basis: tensor(model.head_basis.clone(), [s, b * 3], device),
            skin: tensor(skin, [v, b], device),
            levels: level_tensors,
            order_inverse: int_tensor(inverse, [b], device),
            smpl22: int_tensor(
                model.meta.smpl22_bones.iter().map(|&i| i as i64).collect(),
                [22],
                device,
            ),
            smpl22_expand: int_tensor(expand, [b], device),
            keypoint_mass: tensor(mass, [nk, b], device),
            keypoint_points: tensor(points, [1, nk * b * 3], device),
            keypoint_point_basis: tensor(point_basis, [s, nk * b * 3], device),
        }
    }

    pub fn device(&self) -> &Device {
        &self.device
    }
    pub fn bone_count(&self) -> usize {
        self.bones
    }
    pub fn beta_count(&self) -> usize {
        self.betas
    }

    /// Rest bone heads `[N, B, 3]` of betas `[N, S]`.
    pub fn rest_heads(&self, betas: Tensor<2>) -> Tensor<3> {
        let n = betas.dims()[0];
        (betas.matmul(self.head_basis.clone()) + self.mean_heads.clone())
            .reshape([n, self.bones, 3])
    }

    /// Rest vertices `[N, V, 3]` of betas `[N, S]`.
    pub fn rest_vertices(&self, betas: Tensor<2>) -> Tensor<3> {
        let n = betas.dims()[0];
        (betas.matmul(self.vertex_basis.clone()) + self.mean_vertices.clone()).reshape([
            n,
            self.vertices,
            3,
        ])
    }

    /// Full bone rotations `[N, B, 3, 3]` from SMPL-22 rotations `[N, 22, 3, 3]` (the other
    /// bones at identity).
    pub fn expand_smpl22(&self, rotations: Tensor<4>) -> Tensor<4> {
        let n = rotations.dims()[0];
        let eye = Tensor::<2>::eye(3, &self.device).reshape([1, 1, 3, 3]).repeat_dim(0, n);
        Tensor::cat(vec![rotations, eye], 1).select(1, self.smpl22_expand.clone())
    }

    /// SMPL-22 joints `[N, 22, 3]` of posed bone heads `[N, B, 3]`.
    pub fn smpl22_joints(&self, joints: Tensor<3>) -> Tensor<3> {
        joints.select(1, self.smpl22.clone())
    }

    /// Forward kinematics of betas `[N, S]` and a pose.
    pub fn kinematics(&self, betas: Tensor<2>, pose: &Pose) -> Kinematics {
        let n = betas.dims()[0];
        let heads = self.rest_heads(betas);
        let root = pose.rotations.clone().narrow(1, 0, 1); // [N, 1, 3, 3]
        let mut g = root;
        let mut x = pose.translation.clone().reshape([n, 1, 3]);
        for level in &self.levels {
            let nl = level.bones.dims()[0];
            let gp = g.clone().select(1, level.parents_in_order.clone()); // [N, nl, 3, 3]
            let xp = x.clone().select(1, level.parents_in_order.clone());
            let d = pose.rotations.clone().select(1, level.bones.clone());
            let offset = heads.clone().select(1, level.bones.clone())
                - heads.clone().select(1, level.parents.clone());
            let moved = gp.clone().matmul(offset.reshape([n, nl, 3, 1])).reshape([n, nl, 3]);
            g = Tensor::cat(vec![g, gp.matmul(d)], 1);
            x = Tensor::cat(vec![x, xp + moved], 1);
        }
        Kinematics {
            rotations: g.select(1, self.order_inverse.clone()),
            joints: x.select(1, self.order_inverse.clone()),
            rest_heads: heads,
        }
    }

    /// Per-bone skinning translations `t_b = x_b - G_b h_b` `[N, B, 3]`.
    fn skin_translations(&self, k: &Kinematics) -> Tensor<3> {
        let [n, b, _] = k.joints.dims();
        k.joints.clone()
            - k.rotations
                .clone()
                .matmul(k.rest_heads.clone().reshape([n, b, 3, 1]))
                .reshape([n, b, 3])
    }

    /// Posed vertices `[N, M, 3]` of a vertex subset (the same skinning as [`Self::vertices`]).
    pub fn subset_vertices(
        &self,
        subset: &VertexSubset,
        betas: Tensor<2>,
        k: &Kinematics,
    ) -> Tensor<3> {
        let [n, b, _] = k.joints.dims();
        let m = subset.count;
        let t = self.skin_translations(k).reshape([n, b, 3, 1]);
        let transforms = Tensor::cat(vec![k.rotations.clone(), t], 3).reshape([n, b, 12]);
        let blended = subset
            .skin
            .clone()
            .matmul(transforms.swap_dims(0, 1).reshape([b, n * 12]))
            .reshape([m, n, 3, 4])
            .swap_dims(0, 1);
        let rest = (betas.matmul(subset.basis.clone()) + subset.mean.clone()).reshape([n, m, 3]);
        let ones = Tensor::<3>::ones([n, m, 1], &self.device);
        let homogeneous = Tensor::cat(vec![rest, ones], 2).reshape([n, m, 1, 4]);
        (blended * homogeneous).sum_dim(3).reshape([n, m, 3])
    }

    /// Posed vertices `[N, V, 3]` (linear blend skinning).
    pub fn vertices(&self, betas: Tensor<2>, k: &Kinematics) -> Tensor<3> {
        let [n, b, _] = k.joints.dims();
        let v = self.vertices;
        let t = self.skin_translations(k).reshape([n, b, 3, 1]);
        let transforms = Tensor::cat(vec![k.rotations.clone(), t], 3).reshape([n, b, 12]); // [N, B, 12]
        let blended = self
            .skin
            .clone()
            .matmul(transforms.swap_dims(0, 1).reshape([b, n * 12]))
            .reshape([v, n, 3, 4])
            .swap_dims(0, 1); // [N, V, 3, 4]
        let rest = self.rest_vertices(betas);
        let ones = Tensor::<3>::ones([n, v, 1], &self.device);
        let homogeneous = Tensor::cat(vec![rest, ones], 2).reshape([n, v, 1, 4]);
        (blended * homogeneous).sum_dim(3).reshape([n, v, 3])
    }

    /// The 23 keypoints `[N, 23, 3]` (exactly the regressor applied to the skinned mesh).
    pub fn keypoints(&self, betas: Tensor<2>, k: &Kinematics) -> Tensor<3> {
        let [n, b, _] = k.joints.dims();
        let nk = self.keypoints;
        let points = (betas.matmul(self.keypoint_point_basis.clone())
            + self.keypoint_points.clone())
        .reshape([n, nk, b, 1, 3]);
        let g = k.rotations.clone().reshape([n, 1, b, 3, 3]);
        let rotated = (g * points).sum_dim(4).reshape([n, nk, b, 3]).sum_dim(2).reshape([n, nk, 3]);
        let t = self.skin_translations(k).swap_dims(0, 1).reshape([b, n * 3]);
        let moved = self.keypoint_mass.clone().matmul(t).reshape([nk, n, 3]).swap_dims(0, 1);
        rotated + moved
    }
}

/// Bones grouped by depth (level 0 = the root) and the level order they give.
fn bone_levels(parents: &[i64]) -> (Vec<Vec<usize>>, Vec<usize>) {
    let mut depth = vec![0usize; parents.len()];
    for c in 1..parents.len() {
        depth[c] = depth[parents[c] as usize] + 1;
    }
    let max = depth.iter().copied().max().unwrap_or(0);
    let levels: Vec<Vec<usize>> =
        (0..=max).map(|d| (0..parents.len()).filter(|&c| depth[c] == d).collect()).collect();
    let order = levels.iter().flatten().copied().collect();
    (levels, order)
}

/// `m_kb`, `p_kb` at the mean shape, and `p_kb`'s shape basis (see the module docs).
fn keypoint_bone_mix(model: &BodyModel, skin: &[f32]) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    let (v, b, s, nk) =
        (model.vertex_count(), model.bone_count(), model.beta_count(), model.keypoint_count());
    let mut mass = vec![0.0f64; nk * b];
    let mut points = vec![0.0f64; nk * b * 3];
    let mut basis = vec![0.0f64; s * nk * b * 3];
    for ((&row, &vert), &w) in
        model.keypoint_rows.iter().zip(&model.keypoint_vertices).zip(&model.keypoint_weights)
    {
        let (k, vi) = (row as usize, vert as usize);
        for bone in 0..b {
            let wb = w as f64 * skin[vi * b + bone] as f64;
            if wb == 0.0 {
                continue;
            }
            mass[k * b + bone] += wb;
            for a in 0..3 {
                points[(k * b + bone) * 3 + a] += wb * model.vertices[vi * 3 + a] as f64;
                for j in 0..s {
                    basis[((j * nk + k) * b + bone) * 3 + a] +=
                        wb * model.vertex_basis[(j * v + vi) * 3 + a] as f64;
                }
            }
        }
    }
    let f = |x: Vec<f64>| x.into_iter().map(|v| v as f32).collect();
    (f(mass), f(points), f(basis))
}
