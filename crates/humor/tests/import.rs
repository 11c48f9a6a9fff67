//! Motion import: BVH and AMASS-style NPZ onto the cmu_mb rig, dataset merging, the heading
//! invariance that replaces a heading augmentation, and refusals of bad input.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use motionkit_base::fs::ScratchPath;
use motionkit_body::io::{Motion, to_bvh};
use motionkit_body::{BodyModel, BodyTensors, model as body_model};
use motionkit_core::backend::{Device, to_vec_f64};
use motionkit_data::bvh::Bvh;
use motionkit_data::npz::{Npy, Npz, write_npz};
use motionkit_geometry::rot3::{self, V3};
use motionkit_humor::data::amass::AmassImport;
use motionkit_humor::data::bvh::BvhImport;
use motionkit_humor::data::{
    self, Clip, DatasetIndex, Split, SplitChoice, clip_path, import_amass_files, import_bvh_files,
};
use motionkit_humor::state::{Frame, clip_states};
use motionkit_humor::train::Windows;

fn body() -> BodyModel {
    BodyModel::load(&body_model::default_dir()).unwrap()
}

fn temp(name: &str) -> ScratchPath {
    let d = ScratchPath::new(&format!("motionkit-import-{name}"));
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// A moving, bending motion of the mean body.
fn test_motion(m: &BodyModel, frames: usize, fps: f64) -> Motion {
    let b = m.bone_count();
    let t = |f: usize| f as f64 / fps;
    Motion {
        betas: vec![0.0; m.beta_count()],
        fps,
        translation: (0..frames)
            .map(|f| [0.3 * t(f), -0.2 * t(f), 0.9 + 0.02 * (3.0 * t(f)).sin()])
            .collect(),
        rotations: (0..frames)
            .map(|f| {
                (0..b)
                    .map(|c| {
                        let (x, c) = (t(f), c as f64);
                        rot3::axis_angle_to_matrix([
                            0.3 * (2.0 * x + c).sin(),
                            0.2 * (3.0 * x + 2.0 * c).cos(),
                            0.25 * (x + c).sin(),
                        ])
                    })
                    .collect()
            })
            .collect(),
    }
}

fn clip_of(m: &BodyModel, motion: &Motion) -> Clip {
    let device = Device::flex();
    Clip::from_motion("x", "test", motion, m, &BodyTensors::new(m, &device), &device).unwrap()
}

fn max_joint_error(a: &Clip, b: &Clip) -> f64 {
    assert_eq!(a.frames(), b.frames());
    a.joints
        .iter()
        .flatten()
        .zip(b.joints.iter().flatten())
        .map(|(p, q)| rot3::norm(rot3::sub(*p, *q)))
        .fold(0.0, f64::max)
}

fn import_bvh(files: &[PathBuf], out: &Path, opts: &BvhImport) -> motionkit_base::Result<Clip> {
    let m = body();
    import_bvh_files(
        files,
        out,
        opts,
        SplitChoice::Fixed(Split::Train),
        false,
        &m,
        &Device::flex(),
    )?;
    Clip::read(&clip_path(out, &data::clip_name(&files[0])))
}

#[test]
fn bvh_of_the_rig_imports_back_to_the_same_joints() {
    let dir = temp("bvh-roundtrip");
    let m = body();
    let motion = test_motion(&m, 40, 30.0);
    let want = clip_of(&m, &motion);
    let bvh = to_bvh(&m, &motion).unwrap();
    let plain = dir.join("plain.bvh");
    bvh.write(&plain).unwrap();
    let got =
        import_bvh(std::slice::from_ref(&plain), &dir.join("set"), &BvhImport::default()).unwrap();
    assert!(max_joint_error(&got, &want) < 1e-5, "{}", max_joint_error(&got, &want));
    // BVH stores offsets to 1e-6 m: a short segment's aim is off by some 1e-5 rad
    for (a, b) in got.pose_body.iter().flatten().zip(want.pose_body.iter().flatten()) {
        assert!(rot3::max_abs_diff(a, b) < 2e-4, "{}", rot3::max_abs_diff(a, b));
    }
    // the same skeleton under Mixamo's namespace, in centimetres, imports to the same motion
    let mut mixamo = bvh.clone();
    for j in mixamo.joints.iter_mut() {
        j.name = format!("mixamorig:{}", j.name);
        j.offset = rot3::scale(j.offset, 100.0);
    }
    for row in mixamo.frames.iter_mut() {
        for v in row.iter_mut().take(3) {
            *v *= 100.0;
        }
    }
    let path = dir.join("mixamo.bvh");
    mixamo.write(&path).unwrap();
    let got = import_bvh(&[path], &dir.join("set"), &BvhImport::default()).unwrap();
    assert!(max_joint_error(&got, &want) < 1e-5, "{}", max_joint_error(&got, &want));
    let index = DatasetIndex::read(&dir.join("set")).unwrap();
    assert_eq!(index.clips.len(), 2, "the second import adds to the dataset");
    // with its units given, the shape is fitted to the file's limbs: the mean body again
    let opts = BvhImport { metres_per_unit: Some(0.01), ..Default::default() };
    let fitted = import_bvh(&[dir.join("mixamo.bvh")], &dir.join("fitted"), &opts).unwrap();
    assert!(fitted.betas.iter().all(|b| b.abs() < 0.05), "{:?}", fitted.betas);
    assert!(max_joint_error(&fitted, &want) < 5e-3, "{}", max_joint_error(&fitted, &want));
}

#[test]
fn a_t_pose_bvh_raises_the_arms_level() {
    let dir = temp("bvh-tpose");
    let m = body();
    let motion = test_motion(&m, 3, 30.0);
    let mut bvh = to_bvh(&m, &motion).unwrap();
    for j in bvh.joints.iter_mut() {
        let len = rot3::norm(j.offset);
        match j.name.as_str() {
            "LeftForeArm" | "LeftHand" => j.offset = [len, 0.0, 0.0],
            "RightForeArm" | "RightHand" => j.offset = [-len, 0.0, 0.0],
            _ => {}
        }
    }
    for row in bvh.frames.iter_mut() {
        row.iter_mut().skip(3).for_each(|v| *v = 0.0);
    }
    let path = dir.join("tpose.bvh");
    bvh.write(&path).unwrap();
    let clip = import_bvh(&[path], &dir.join("set"), &BvhImport::default()).unwrap();
    let dir_of = |a: usize, b: usize| {
        let d = rot3::sub(clip.joints[1][b], clip.joints[1][a]);
        rot3::scale(d, 1.0 / rot3::norm(d))
    };
    // SMPL-22: 16/17 shoulders, 18/19 elbows, 20/21 wrists; anny's left is +X
    for (a, b, x) in [(16, 18, 1.0), (18, 20, 1.0), (17, 19, -1.0), (19, 21, -1.0)] {
        let d = dir_of(a, b);
        assert!((d[0] - x).abs() < 1e-6, "segment {a}->{b} points {d:?}");
    }
}

#[test]
fn unknown_bvh_joint_names_are_refused_until_mapped() {
    let dir = temp("bvh-names");
    let m = body();
    let motion = test_motion(&m, 10, 30.0);
    let want = clip_of(&m, &motion);
    let mut bvh = to_bvh(&m, &motion).unwrap();
    bvh.joints.iter_mut().find(|j| j.name == "LeftLeg").unwrap().name = "knee_l".into();
    let path = dir.join("renamed.bvh");
    bvh.write(&path).unwrap();
    let set = dir.join("set");
    let e = import_bvh(std::slice::from_ref(&path), &set, &BvhImport::default())
        .unwrap_err()
        .to_string();
    assert!(e.contains("renamed.bvh") && e.contains("LeftLeg") && e.contains("--joint-map"), "{e}");
    assert!(!set.join("dataset.json").exists(), "nothing written after a refusal");
    let map = |bone: &str, joint: &str| BvhImport {
        joint_map: BTreeMap::from([(bone.to_string(), joint.to_string())]),
        ..Default::default()
    };
    let e = import_bvh(std::slice::from_ref(&path), &set, &map("LeftLeg", "nothere"))
        .unwrap_err()
        .to_string();
    assert!(e.contains("nothere") && e.contains("lacks"), "{e}");
    let e = import_bvh(std::slice::from_ref(&path), &set, &map("LeftKnee", "knee_l"))
        .unwrap_err()
        .to_string();
    assert!(e.contains("'LeftKnee' is not a cmu_mb bone"), "{e}");
    let got = import_bvh(&[path], &set, &map("LeftLeg", "knee_l")).unwrap();
    assert!(max_joint_error(&got, &want) < 1e-5);
    // a BVH whose frame rate is 0 names the line
    let text: String = bvh
        .to_text()
        .lines()
        .map(|l| {
            if l.starts_with("Frame Time:") {
                "Frame Time: 0\n".to_string()
            } else {
                format!("{l}\n")
            }
        })
        .collect();
    let e = Bvh::parse(&text, "zero.bvh").unwrap_err().to_string();
    assert!(e.contains("zero.bvh") && e.contains("Frame Time"), "{e}");
}

/// An AMASS-style file: SMPL-H layout at 60 fps, the body stood up in AMASS's Z-up world
/// (root +90 degrees about X), the left knee bent 90 degrees, walking along +X at 1 m/s.
fn amass_npz(frames: usize) -> Npz {
    let half_pi = std::f64::consts::FRAC_PI_2;
    let mut poses = vec![0.0; frames * 156];
    let mut trans = Vec::new();
    for f in 0..frames {
        poses[f * 156] = half_pi;
        poses[f * 156 + 12] = half_pi; // joint 4: left knee
        trans.extend([f as f64 / 60.0, 0.0, 0.9]);
    }
    Npz::from([
        ("poses".to_string(), Npy::f64(vec![frames, 156], poses)),
        ("trans".to_string(), Npy::f64(vec![frames, 3], trans)),
        ("betas".to_string(), Npy::f64(vec![16], vec![0.0; 16])),
        ("mocap_framerate".to_string(), Npy::f64(vec![], vec![60.0])),
    ])
}

#[test]
fn amass_npz_maps_smpl_rotations_with_the_rest_pose_correction() {
    let dir = temp("amass");
    let m = body();
    let path = dir.join("walk_knee.npz");
    write_npz(&path, &amass_npz(60)).unwrap();
    let set = dir.join("set");
    let opts = AmassImport::default();
    import_amass_files(
        std::slice::from_ref(&path),
        &set,
        &opts,
        SplitChoice::ByName,
        true,
        &m,
        &Device::flex(),
    )
    .unwrap();
    let clip = Clip::read(&clip_path(&set, "walk_knee")).unwrap();
    assert_eq!(clip.frames(), 30, "60 frames at 60 fps resample to 30 at 30 fps");
    let unit = |a: V3, b: V3| {
        let d = rot3::sub(b, a);
        rot3::scale(d, 1.0 / rot3::norm(d))
    };
    for f in [0, 15, 29] {
        assert!(rot3::max_abs_diff(&clip.root_orient[f], &rot3::IDENTITY) < 1e-9, "stands upright");
        let j = &clip.joints[f];
        // anny's rest shin turned 90 degrees about the body's left (+X): back, towards +Y
        let heads = m.rest_heads(&clip.betas);
        let bone = |n: &str| heads[m.bone(n).unwrap()];
        let want = rot3::apply(
            &rot3::rot_x(std::f64::consts::FRAC_PI_2),
            unit(bone("LeftLeg"), bone("LeftFoot")),
        );
        let shin = unit(j[4], j[7]);
        assert!(rot3::norm(rot3::sub(shin, want)) < 1e-6 && shin[1] > 0.98, "{shin:?}");
        let other = unit(j[5], j[8]);
        assert!(other[2] < -0.98, "the other shin hangs down: {other:?}");
        for (a, b, x) in [(16, 18, 1.0), (18, 20, 1.0), (17, 19, -1.0), (19, 21, -1.0)] {
            assert!((unit(j[a], j[b])[0] - x).abs() < 1e-6, "T-pose arm {a}->{b} level");
        }
    }
    let walked = rot3::sub(clip.trans[29], clip.trans[0]);
    assert!((walked[0] - 29.0 / 30.0).abs() < 1e-6 && walked[1].abs() < 1e-9, "{walked:?}");
    let index = DatasetIndex::read(&set).unwrap();
    assert_eq!(index.clips.len(), 2);
    assert_eq!(index.clips[0].split, index.clips[1].split, "a mirror shares its clip's split");
    // the same file again replaces its clips; another file under the same name is refused
    import_amass_files(
        std::slice::from_ref(&path),
        &set,
        &opts,
        SplitChoice::ByName,
        true,
        &m,
        &Device::flex(),
    )
    .unwrap();
    assert_eq!(DatasetIndex::read(&set).unwrap().clips.len(), 2);
    let other = dir.join("other");
    std::fs::create_dir_all(&other).unwrap();
    std::fs::copy(&path, other.join("walk_knee.npz")).unwrap();
    let e = import_amass_files(
        &[other.join("walk_knee.npz")],
        &set,
        &opts,
        SplitChoice::ByName,
        false,
        &m,
        &Device::flex(),
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("already there"), "{e}");
}

type Edit = Box<dyn Fn(&mut Npz)>;

#[test]
fn malformed_amass_files_name_the_field() {
    let dir = temp("amass-bad");
    let m = body();
    let cases: Vec<(&str, Edit, &str)> = vec![
        ("noposes", Box::new(|z: &mut Npz| drop(z.remove("poses"))), "'poses': missing"),
        (
            "narrow",
            Box::new(|z: &mut Npz| {
                z.insert("poses".into(), Npy::f64(vec![60, 10], vec![0.0; 600]));
            }),
            "'poses': shape [60, 10]",
        ),
        (
            "zerorate",
            Box::new(|z: &mut Npz| {
                z.insert("mocap_framerate".into(), Npy::f64(vec![], vec![0.0]));
            }),
            "'mocap_framerate'",
        ),
        (
            "nan",
            Box::new(|z: &mut Npz| {
                z.insert("trans".into(), Npy::f64(vec![60, 3], vec![f64::NAN; 180]));
            }),
            "'trans': NaN",
        ),
        (
            "short",
            Box::new(|z: &mut Npz| {
                z.insert("trans".into(), Npy::f64(vec![59, 3], vec![0.0; 177]));
            }),
            "'trans': shape [59, 3]",
        ),
    ];
    for (name, edit, want) in cases {
        let mut z = amass_npz(60);
        edit(&mut z);
        let path = dir.join(format!("{name}.npz"));
        write_npz(&path, &z).unwrap();
        let e = motionkit_humor::data::amass::import(&path, &m, &AmassImport::default())
            .unwrap_err()
            .to_string();
        assert!(e.contains(&format!("{name}.npz")) && e.contains(want), "{name}: {e}");
    }
}

fn val_clip() -> Clip {
    let data = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../data/humor-deepmimic");
    let index = DatasetIndex::read(&data).unwrap();
    index.load(&data, Split::Val).unwrap().remove(0)
}

#[test]
fn turning_a_clip_changes_no_canonical_transition() {
    let device = Device::flex();
    let clip = val_clip();
    let canonical = |c: &Clip| {
        let n = 30;
        let x = clip_states(c, 0, n + 1, &device);
        let frame = Frame::of(&x.clone().narrow(0, 0, n));
        to_vec_f64(frame.to_canonical(x.narrow(0, 1, n)))
    };
    let (a, b) = (canonical(&clip), canonical(&clip.turned(1.1)));
    let worst = a.iter().zip(&b).map(|(x, y)| (x - y).abs()).fold(0.0, f64::max);
    // float32 tensors: equal to rounding
    assert!(worst < 1e-5, "heading leaks into the canonical frame: {worst}");
    // and the turn itself is not the identity
    let moved = clip.turned(1.1);
    assert!(rot3::norm(rot3::sub(moved.joints[5][0], clip.joints[5][0])) > 1e-3);
}

#[test]
fn clips_shorter_than_a_window_are_named() {
    let mut clip = val_clip();
    clip.name = "tiny".into();
    clip.trans.truncate(5);
    clip.root_orient.truncate(5);
    clip.pose_body.truncate(5);
    clip.joints.truncate(5);
    clip.contacts.truncate(5);
    let e = Windows::new(&[clip], 11).err().expect("a short clip is refused").to_string();
    assert!(e.contains("'tiny'") && e.contains("5 frames") && e.contains("11"), "{e}");
}
