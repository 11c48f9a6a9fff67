//! The body model against the reference forward pass (fixtures made by
//! `tests/fixtures/make_fixtures.py` with the humor-body study's `anny_forward_np.py`), and
//! its exports and load errors.

use motionkit_body::io::{Motion, to_bvh, write_params_npz};
use motionkit_body::model::{self, BodyModel};
use motionkit_body::{BodyTensors, Phenotype, Pose};
use motionkit_core::backend::{Device, tensor_f64, to_vec_f64};
use motionkit_geometry::rot3::{self, Mat3};
use serde::Deserialize;

#[derive(Deserialize)]
struct Case {
    betas: Vec<f64>,
    rotations: Vec<Vec<f64>>,
    translation: Vec<f64>,
    joints: Vec<Vec<f64>>,
    vertex_indices: Vec<usize>,
    vertices: Vec<Vec<f64>>,
    keypoints: Vec<Vec<f64>>,
    rest_heads: Vec<Vec<f64>>,
}

#[derive(Deserialize)]
struct Fixtures {
    cases: Vec<Case>,
}

fn fixtures() -> Fixtures {
    let text = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/fixtures/forward.json"
    ))
    .unwrap();
    serde_json::from_str(&text).unwrap()
}

fn model() -> BodyModel {
    BodyModel::load(&model::default_dir()).expect("the committed body model loads")
}

fn max_err(got: &[f64], want: &[Vec<f64>]) -> f64 {
    got.chunks_exact(3)
        .zip(want)
        .map(|(g, w)| (0..3).map(|a| (g[a] - w[a]).abs()).fold(0.0, f64::max))
        .fold(0.0, f64::max)
}

fn pose_of(cases: &[&Case], device: &Device) -> (motionkit_core::Tensor<2>, Pose) {
    let n = cases.len();
    let s = cases[0].betas.len();
    let b = cases[0].rotations.len();
    let betas = tensor_f64(cases.iter().flat_map(|c| c.betas.clone()).collect(), [n, s], device);
    let rot = tensor_f64(
        cases.iter().flat_map(|c| c.rotations.iter().flatten().copied()).collect(),
        [n, b, 3, 3],
        device,
    );
    let trans =
        tensor_f64(cases.iter().flat_map(|c| c.translation.clone()).collect(), [n, 3], device);
    (betas, Pose { rotations: rot, translation: trans })
}

#[test]
fn forward_pass_matches_the_reference_on_joints_vertices_and_keypoints() {
    let device = Device::flex();
    let m = model();
    let body = BodyTensors::new(&m, &device);
    let fx = fixtures();
    let cases: Vec<&Case> = fx.cases.iter().collect();
    let (betas, pose) = pose_of(&cases, &device);
    let k = body.kinematics(betas.clone(), &pose);
    let joints = to_vec_f64(k.joints.clone());
    let heads = to_vec_f64(k.rest_heads.clone());
    let verts = to_vec_f64(body.vertices(betas.clone(), &k));
    let kps = to_vec_f64(body.keypoints(betas.clone(), &k));
    let (b, v, nk) = (m.bone_count(), m.vertex_count(), m.keypoint_count());
    for (i, c) in fx.cases.iter().enumerate() {
        let ej = max_err(&joints[i * b * 3..(i + 1) * b * 3], &c.joints);
        let eh = max_err(&heads[i * b * 3..(i + 1) * b * 3], &c.rest_heads);
        let sampled: Vec<f64> = c
            .vertex_indices
            .iter()
            .flat_map(|&vi| verts[(i * v + vi) * 3..(i * v + vi) * 3 + 3].to_vec())
            .collect();
        let ev = max_err(&sampled, &c.vertices);
        // the same vertices skinned on their own (markers)
        let subset = motionkit_body::VertexSubset::new(&m, &c.vertex_indices, &device);
        let (bi, ki) = (
            betas.clone().narrow(0, i, 1),
            motionkit_body::Kinematics {
                rotations: k.rotations.clone().narrow(0, i, 1),
                joints: k.joints.clone().narrow(0, i, 1),
                rest_heads: k.rest_heads.clone().narrow(0, i, 1),
            },
        );
        let alone = to_vec_f64(body.subset_vertices(&subset, bi, &ki));
        let es = max_err(&alone, &c.vertices);
        assert!(es <= 1e-5, "case {i}: subset vertices {es:.2e} m");
        let ek = max_err(&kps[i * nk * 3..(i + 1) * nk * 3], &c.keypoints);
        assert!(
            ej <= 1e-5 && eh <= 1e-5 && ev <= 1e-5 && ek <= 1e-5,
            "case {i}: joints {ej:.2e} heads {eh:.2e} vertices {ev:.2e} keypoints {ek:.2e} m"
        );
    }
}

#[test]
fn smpl22_rotations_expand_onto_the_rig_with_the_other_bones_at_rest() {
    let device = Device::flex();
    let m = model();
    let body = BodyTensors::new(&m, &device);
    let fx = fixtures();
    let case = &fx.cases[1]; // only the SMPL-22 bones rotate in case 1
    let (betas, pose) = pose_of(&[case], &device);
    let r22 = pose.rotations.clone().select(
        1,
        motionkit_core::backend::int_tensor(
            m.meta.smpl22_bones.iter().map(|&i| i as i64).collect(),
            [22],
            &device,
        ),
    );
    let expanded =
        Pose { rotations: body.expand_smpl22(r22), translation: pose.translation.clone() };
    let a = to_vec_f64(body.kinematics(betas.clone(), &pose).joints);
    let e = to_vec_f64(body.kinematics(betas, &expanded).joints);
    assert!(a.iter().zip(&e).all(|(x, y)| (x - y).abs() < 1e-9));
    let j22 = to_vec_f64(
        body.smpl22_joints(body.kinematics(pose_of(&[case], &device).0, &expanded).joints),
    );
    let pelvis = &case.joints[m.meta.smpl22_bones[0]];
    assert!((0..3).all(|k| (j22[k] - pelvis[k]).abs() < 1e-5));
}

#[test]
fn joint_gradients_reach_shape_and_pose() {
    let device = Device::flex().autodiff();
    let m = model();
    let body = BodyTensors::new(&m, &device);
    let n = 2;
    let betas =
        tensor_f64(vec![0.3; n * m.beta_count()], [n, m.beta_count()], &device).require_grad();
    let aa = tensor_f64(
        (0..n * m.bone_count() * 3).map(|i| 0.1 * ((i % 7) as f64 - 3.0)).collect(),
        [n * m.bone_count(), 3],
        &device,
    )
    .require_grad();
    let rot = motionkit_core::rotation::axis_angle_to_matrix(aa.clone()).reshape([
        n,
        m.bone_count(),
        3,
        3,
    ]);
    let pose = Pose { rotations: rot, translation: tensor_f64(vec![0.0; n * 3], [n, 3], &device) };
    let k = body.kinematics(betas.clone(), &pose);
    let loss =
        body.keypoints(betas.clone(), &k).powi_scalar(2).sum() + k.joints.powi_scalar(2).sum();
    let g = loss.backward();
    let gb = to_vec_f64(betas.grad(&g).unwrap());
    let ga = to_vec_f64(aa.grad(&g).unwrap());
    assert!(gb.iter().all(|x| x.is_finite()) && gb.iter().any(|x| x.abs() > 1e-6));
    assert!(ga.iter().all(|x| x.is_finite()) && ga.iter().any(|x| x.abs() > 1e-6));
}

fn motion_of(case: &Case, m: &BodyModel) -> Motion {
    let rotations: Vec<Mat3> = case
        .rotations
        .iter()
        .map(|r| [[r[0], r[1], r[2]], [r[3], r[4], r[5]], [r[6], r[7], r[8]]])
        .collect();
    let t = [case.translation[0], case.translation[1], case.translation[2]];
    let second: Vec<Mat3> = rotations.iter().map(|r| rot3::mul(r, &rot3::rot_z(0.2))).collect();
    assert_eq!(rotations.len(), m.bone_count());
    Motion {
        betas: case.betas.clone(),
        fps: 30.0,
        translation: vec![t, rot3::add(t, [0.1, 0.0, 0.0])],
        rotations: vec![rotations, second],
    }
}

#[test]
fn bvh_export_reproduces_the_body_joints_when_read_back() {
    let device = Device::flex();
    let m = model();
    let body = BodyTensors::new(&m, &device);
    let fx = fixtures();
    let motion = motion_of(&fx.cases[2], &m);
    let text = to_bvh(&m, &motion).unwrap().to_text();
    let bvh = motionkit_data::bvh::Bvh::parse(&text, "export.bvh").unwrap();
    assert!((bvh.frame_time - 1.0 / 30.0).abs() < 1e-8);
    let k = body.kinematics(motion.betas_tensor(2, &device), &motion.pose(0..2, &device));
    let joints = to_vec_f64(k.joints);
    let b = m.bone_count();
    for t in 0..2 {
        let g = bvh.global(t);
        for c in 0..b {
            let p = g[c].1; // BVH (x, y, z) = anny (x, z, -y)
            let anny = [p[0], -p[2], p[1]];
            for a in 0..3 {
                assert!((anny[a] - joints[(t * b + c) * 3 + a]).abs() < 1e-5, "frame {t} bone {c}");
            }
        }
    }
}

#[test]
fn parameter_npz_holds_smpl_style_fields() {
    let m = model();
    let fx = fixtures();
    let motion = motion_of(&fx.cases[1], &m);
    let dir = motionkit_base::fs::ScratchPath::new("motionkit-body-npz");
    let path = dir.join("params.npz");
    write_params_npz(&path, &m, &motion).unwrap();
    let npz = motionkit_data::npz::read_npz(&path).unwrap();
    assert_eq!(npz["pose_body"].shape, vec![2, 63]);
    assert_eq!(npz["rotations"].shape, vec![2, m.bone_count(), 3, 3]);
    let root = npz["root_orient"].as_f64().unwrap();
    let want = rot3::matrix_to_axis_angle(&motion.rotations[0][m.meta.smpl22_bones[0]]);
    assert!((0..3).all(|a| (root[a] - want[a]).abs() < 1e-12));
}

#[test]
fn phenotype_sliders_map_onto_betas_that_change_stature() {
    let m = model();
    let short = m.betas_of_phenotype(&Phenotype { height: 0.0, ..Default::default() });
    let tall = m.betas_of_phenotype(&Phenotype { height: 1.0, ..Default::default() });
    let stature = |betas: &[f64]| {
        let heads = m.rest_heads(betas);
        let head = heads[m.bone("Head").unwrap()][2];
        let foot = heads[m.bone("LeftFoot").unwrap()][2];
        head - foot
    };
    assert!(stature(&tall) > stature(&short) + 0.2, "{} vs {}", stature(&tall), stature(&short));
}

#[test]
fn broken_model_directories_name_the_file_and_array() {
    let m = model();
    let dir = motionkit_base::fs::ScratchPath::new("motionkit-body-bad");
    let mut wrong = m.clone();
    wrong.meta.shape.betas = m.beta_count() - 1;
    wrong.coefficients_to_betas.truncate(0);
    // save with the arrays' true shapes but a description claiming one beta fewer
    m.save(&dir).unwrap();
    let meta = serde_json::to_string(&wrong.meta).unwrap();
    std::fs::write(dir.join(model::META_FILE), meta).unwrap();
    let err = BodyModel::load(&dir).unwrap_err().to_string();
    assert!(
        err.contains("body.safetensors")
            && err.contains("'vertex_basis'")
            && err.contains("expected [15"),
        "{err}"
    );
    let mut w = motionkit_core::arrays::ArrayWriter::new();
    w.metadata("format", model::FORMAT).f32("vertices", &[1, 3], &[0.0; 3]);
    w.write(&dir.join(model::ARRAYS_FILE)).unwrap();
    std::fs::write(dir.join(model::META_FILE), serde_json::to_string(&m.meta).unwrap()).unwrap();
    let err = BodyModel::load(&dir).unwrap_err().to_string();
    assert!(err.contains("'faces': missing"), "{err}");
    std::fs::write(dir.join(model::META_FILE), "{\"format\": 1}").unwrap();
    let err = BodyModel::load(&dir).unwrap_err().to_string();
    assert!(err.contains("body.json"), "{err}");
}
