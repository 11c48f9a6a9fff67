//! HuMoR's data pipeline, state, training and sampling on tiny settings.

use std::path::{Path, PathBuf};

use motionkit_base::fs::ScratchPath;
use motionkit_body::io::Motion;
use motionkit_body::{BodyModel, BodyTensors, model as body_model};
use motionkit_core::backend::{Device, tensor_f64, to_vec_f64};
use motionkit_core::preset::Preset;
use motionkit_core::rng::Rng;
use motionkit_core::train::runner::RunOptions;
use motionkit_geometry::rot3::{self, V3};
use motionkit_humor::data::clip::{self, Clip, label_contacts, mirror_motion};
use motionkit_humor::data::deepmimic::{self, DeepMimicClip, TO_ANNY};
use motionkit_humor::model::HumorConfig;
use motionkit_humor::sample::{Feedback, rollout};
use motionkit_humor::state::{self, Frame, STATE};

fn body() -> BodyModel {
    BodyModel::load(&body_model::default_dir()).unwrap()
}

fn dataset() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../data/humor-deepmimic")
}

fn temp(name: &str) -> ScratchPath {
    let d = ScratchPath::new(&format!("motionkit-humor-{name}"));
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// A DeepMimic clip file: a knee bend and a turned, tilted root over 3 frames.
fn write_deepmimic(dir: &Path) -> PathBuf {
    let mut frames = Vec::new();
    for k in 0..3 {
        let mut f = vec![0.0; 44];
        f[0] = 1.0 / 30.0;
        f[1] = 0.1 * k as f64;
        f[2] = 0.85;
        let (s, c) = (0.2 * k as f64).sin_cos();
        f[4..8].copy_from_slice(&[c, 0.1, s, 0.0]);
        for col in [8, 12, 16, 21, 25, 30, 35, 39] {
            f[col] = 1.0;
        }
        f[17] = 0.3; // right hip
        f[20] = -0.8 * k as f64; // right knee flexion
        f[29] = 0.5; // right elbow
        frames.push(f);
    }
    let path = dir.join("humanoid3d_test.txt");
    std::fs::write(&path, serde_json::json!({"Loop": "none", "Frames": frames}).to_string())
        .unwrap();
    path
}

#[test]
fn retargeted_segments_point_where_deepmimic_segments_point() {
    let dir = temp("retarget");
    let m = body();
    let dm = DeepMimicClip::read(&write_deepmimic(&dir)).unwrap();
    let betas = deepmimic::fit_betas(&m);
    let motion = deepmimic::retarget(&dm, &m, &betas, 30.0);
    let device = Device::flex();
    let bt = BodyTensors::new(&m, &device);
    let joints = to_vec_f64(
        bt.kinematics(motion.betas_tensor(3, &device), &motion.pose(0..3, &device)).joints,
    );
    let b = m.bone_count();
    let pairs = [
        ("right_hip", "right_knee", "RightUpLeg", "RightLeg"),
        ("right_knee", "right_ankle", "RightLeg", "RightFoot"),
        ("right_shoulder", "right_elbow", "RightArm", "RightForeArm"),
    ];
    for t in 0..3 {
        let g = dm.global(t);
        // DeepMimic link positions by forward kinematics
        let mut pos: Vec<V3> = Vec::new();
        for (i, l) in deepmimic::LINKS.iter().enumerate() {
            pos.push(match l.1 {
                None => dm.root[t],
                Some(p) => rot3::add(pos[p], rot3::apply(&g[p], l.2)),
            });
            let _ = i;
        }
        let link = |n: &str| deepmimic::LINKS.iter().position(|l| l.0 == n).unwrap();
        for (a, c, ba, bc) in pairs {
            let want = rot3::apply(&TO_ANNY, rot3::sub(pos[link(c)], pos[link(a)]));
            let (ia, ic) = (m.bone(ba).unwrap(), m.bone(bc).unwrap());
            let got: V3 = std::array::from_fn(|k| {
                joints[(t * b + ic) * 3 + k] - joints[(t * b + ia) * 3 + k]
            });
            let cos = rot3::dot(want, got) / (rot3::norm(want) * rot3::norm(got));
            assert!(cos > 1.0 - 1e-9, "frame {t} {ba}: cos {cos}");
        }
    }
}

#[test]
fn malformed_deepmimic_clips_name_the_field() {
    let dir = temp("bad-dm");
    let path = dir.join("humanoid3d_bad.txt");
    std::fs::write(&path, r#"{"Loop": "none", "Frames": [[0.03, 1, 2], [0.03, 1, 2]]}"#).unwrap();
    let e = DeepMimicClip::read(&path).unwrap_err().to_string();
    assert!(
        e.contains("humanoid3d_bad.txt") && e.contains("'Frames'[0]") && e.contains("expected 44"),
        "{e}"
    );
    std::fs::write(&path, "{\"Frames\": 3}").unwrap();
    assert!(DeepMimicClip::read(&path).unwrap_err().to_string().contains("not a DeepMimic clip"));
}

#[test]
fn mirroring_reflects_and_swaps_the_joints() {
    let dir = temp("mirror");
    let m = body();
    let dm = DeepMimicClip::read(&write_deepmimic(&dir)).unwrap();
    let motion = deepmimic::retarget(&dm, &m, &vec![0.0; m.beta_count()], 30.0);
    let device = Device::flex();
    let bt = BodyTensors::new(&m, &device);
    let a = Clip::from_motion("a", "test", &motion, &m, &bt, &device).unwrap();
    let b = Clip::from_motion("b", "test", &mirror_motion(&m, &motion), &m, &bt, &device).unwrap();
    let swap = [0usize, 2, 1, 3, 5, 4, 6, 8, 7, 9, 11, 10, 12, 14, 13, 15, 17, 16, 19, 18, 21, 20];
    for t in 0..3 {
        for j in 0..22 {
            let (p, q) = (a.joints[t][j], b.joints[t][swap[j]]);
            // anny's rest skeleton is symmetric to about 0.05 mm
            assert!(
                (p[0] + q[0]).abs() < 2e-4
                    && (p[1] - q[1]).abs() < 2e-4
                    && (p[2] - q[2]).abs() < 2e-4,
                "frame {t} joint {j}: {p:?} vs {q:?}"
            );
        }
    }
}

#[test]
fn contacts_need_a_still_low_joint() {
    // 5 frames: the left toe still at 2 cm, the right toe sliding at 2 cm, the left hand still at 50 cm
    let joints: Vec<Vec<V3>> = (0..5)
        .map(|t| {
            let mut j = vec![[0.0, 0.0, 1.0]; 22];
            j[10] = [0.0, 0.0, 0.02];
            j[11] = [0.05 * t as f64, 0.0, 0.02];
            j[20] = [0.3, 0.0, 0.5];
            j
        })
        .collect();
    let c = label_contacts(&joints);
    let k = |name: &str| clip::CONTACT_NAMES.iter().position(|n| *n == name).unwrap();
    assert!(
        c.iter().all(|f| f[k("left_toe")] == 1.0
            && f[k("right_toe")] == 0.0
            && f[k("left_hand")] == 0.0)
    );
    assert!((clip::floor_height(&joints) - 0.01).abs() < 1e-12);
}

#[test]
fn canonical_frame_centres_and_turns_the_body_and_inverts_exactly() {
    let index = motionkit_humor::data::DatasetIndex::read(&dataset()).unwrap();
    let clips = index.load(&dataset(), motionkit_humor::data::Split::Val).unwrap();
    let device = Device::flex();
    let x = state::clip_states(&clips[0], 0, 20, &device);
    let f = Frame::of(&x);
    let c = f.to_canonical(x.clone());
    let back = to_vec_f64(f.to_world(c.clone()));
    let orig = to_vec_f64(x);
    assert!(back.iter().zip(&orig).all(|(a, b)| (a - b).abs() < 1e-4));
    let cv = to_vec_f64(c);
    for i in 0..20 {
        let s = &cv[i * STATE..(i + 1) * STATE];
        assert!(s[0].abs() < 1e-5 && s[1].abs() < 1e-5, "root at the origin");
        // heading (forward plus right turned) along -Y
        let (hx, hy) = (-s[6 + 1] + s[6 + 3], -s[6 + 4] - s[6]);
        assert!(hx.abs() < 1e-4 && hy < 0.0, "heading ({hx}, {hy})");
    }
    // velocities are central differences
    let (a, b) = (state::world_state(&clips[0], 4), [&clips[0].trans[3], &clips[0].trans[5]]);
    assert!((a[3] - (b[1][0] - b[0][0]) * 15.0).abs() < 1e-9);
}

#[test]
fn processed_clips_with_nan_or_a_bad_rate_are_refused() {
    let index = motionkit_humor::data::DatasetIndex::read(&dataset()).unwrap();
    let mut c = index.load(&dataset(), motionkit_humor::data::Split::Val).unwrap().remove(0);
    let dir = temp("badclip");
    c.joints[3][2][1] = f64::NAN;
    c.write(&dir.join("x.npz")).unwrap();
    let e = Clip::read(&dir.join("x.npz")).unwrap_err().to_string();
    assert!(e.contains("x.npz") && e.contains("'joints'") && e.contains("NaN"), "{e}");
    let mut z = c.to_npz();
    z.insert("mocap_framerate".into(), motionkit_data::npz::Npy::f64(vec![], vec![0.0]));
    motionkit_data::npz::write_npz(&dir.join("y.npz"), &z).unwrap();
    let e = Clip::read(&dir.join("y.npz")).unwrap_err().to_string();
    assert!(e.contains("'mocap_framerate'"), "{e}");
}

#[test]
fn tiny_prior_trains_and_samples_finite_motion() {
    let out = temp("train");
    let cfg = HumorConfig::preset(Preset::Tiny);
    let opts = RunOptions {
        steps: 40,
        batch: 8,
        lr: 3e-3,
        lr_schedule: Default::default(),
        clip_norm: Some(5.0),
        seed: 3,
        val_every: 20,
        ckpt_every: 20,
        ema: None,
        max_seconds: 0.0,
    };
    let device = Device::flex();
    let report = motionkit_humor::train::train(
        &dataset(),
        &body_model::default_dir(),
        cfg,
        opts,
        &out,
        false,
        &device,
        &mut motionkit_core::progress::Silent,
    )
    .unwrap();
    let h = &report.state.history;
    let first = h.first().unwrap().get("val_loss").unwrap();
    let last = h.last().unwrap().get("val_loss").unwrap();
    assert!(last.is_finite() && last < first, "validation loss {first} -> {last}");
    let (model, _) = motionkit_humor::train::load_model(&out, &device).unwrap();
    let m = body();
    let bt = BodyTensors::new(&m, &device);
    let index = motionkit_humor::data::DatasetIndex::read(&dataset()).unwrap();
    let clip = index.load(&dataset(), motionkit_humor::data::Split::Test).unwrap().remove(0);
    let start = state::clip_states(&clip, 0, 1, &device).repeat_dim(0, 2);
    let betas = tensor_f64(
        clip.betas.iter().chain(&clip.betas).copied().collect(),
        [2, m.beta_count()],
        &device,
    );
    let r = rollout(&model, &bt, start, betas.clone(), 5, Feedback::BodyModel, &mut Rng::new(1));
    assert_eq!(r.states.len(), 6);
    assert_eq!(r.contacts.len(), 5);
    let last = r.states.last().unwrap().clone();
    assert!(to_vec_f64(last.clone()).iter().all(|v| v.is_finite()));
    // with body-model feedback the joints are the body model's joints of the rotations
    let motion: Motion = motionkit_humor::sample::to_motion(&r, 1, &clip.betas, &m, clip::FPS);
    let fk = to_vec_f64(bt.smpl22_joints(
        bt.kinematics(motion.betas_tensor(1, &device), &motion.pose(5..6, &device)).joints,
    ));
    let state_joints = to_vec_f64(last.narrow(0, 1, 1).narrow(1, state::JOINTS, 66));
    assert!(fk.iter().zip(&state_joints).all(|(a, b)| (a - b).abs() < 1e-4));
    // a Table 2.1 row: finite errors, diverse samples, contacts from a model with contacts;
    // the same seed gives the same row
    let cfg = motionkit_humor::eval::EvalConfig {
        samples: 4,
        stride: 60,
        diversity_seconds: 1.0,
        ..Default::default()
    };
    let evaluate = || {
        let clips = std::slice::from_ref(&clip);
        motionkit_humor::eval::evaluate(
            &model,
            motionkit_humor::eval::Method::Humor,
            &bt,
            clips,
            &cfg,
            &device,
        )
        .unwrap()
    };
    let row = evaluate();
    assert!(
        row.ade_cm.is_finite() && row.fde_cm > 0.0 && row.apd_cm > 0.0 && row.contact.is_some()
    );
    let again = evaluate();
    assert_eq!(row, again);
}

#[test]
fn initial_state_gmm_round_trips_through_its_file() {
    let index = motionkit_humor::data::DatasetIndex::read(&dataset()).unwrap();
    let clips = index.load(&dataset(), motionkit_humor::data::Split::Val).unwrap();
    let device = Device::flex();
    let cfg = motionkit_core::gmm::GmmConfig {
        components: 3,
        max_iters: 5,
        tol: 1e-9,
        reg_covar: 1e-4,
        kmeans_iters: 5,
        seed: 1,
    };
    let gmm = motionkit_humor::init_gmm::fit(&clips[..1], &cfg, &device).unwrap();
    assert!(
        gmm.history.windows(2).all(|w| w[1] >= w[0] - 1e-6),
        "EM never lowers the likelihood: {:?}",
        gmm.history
    );
    let dir = temp("gmm");
    motionkit_humor::init_gmm::save(&gmm, &dir).unwrap();
    let back = motionkit_humor::init_gmm::load(&dir).unwrap();
    let x = motionkit_humor::init_gmm::features(state::clip_states(&clips[0], 0, 4, &device));
    let (a, b) = (to_vec_f64(gmm.log_prob_tensor(x.clone())), to_vec_f64(back.log_prob_tensor(x)));
    assert!(
        a.iter().zip(&b).all(|(p, q)| (p - q).abs() < 1e-2 * p.abs().max(1.0)),
        "{a:?} vs {b:?}"
    );
}
