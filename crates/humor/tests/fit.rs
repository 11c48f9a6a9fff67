//! Test-time fitting end to end with the shipped prior, and the observation parsers.

use std::path::{Path, PathBuf};

use motionkit_base::fs::ScratchPath;
use motionkit_body::{BodyModel, model as body_model};
use motionkit_core::backend::Device;
use motionkit_core::rng::Rng;
use motionkit_data::npz::{Npy, Npz, write_npz};
use motionkit_geometry::rot3;
use motionkit_humor::data::{DatasetIndex, Split};
use motionkit_humor::fit::{self, FitConfig, MotionPriorMode, Observations, PointLayout, Priors};

fn temp(name: &str) -> ScratchPath {
    let d = ScratchPath::new(&format!("motionkit-fit-{name}"));
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

fn mean_error(a: &[Vec<[f64; 3]>], b: &[Vec<[f64; 3]>]) -> f64 {
    let e: Vec<f64> = a
        .iter()
        .flatten()
        .zip(b.iter().flatten())
        .map(|(p, q)| rot3::norm(rot3::sub(*p, *q)))
        .collect();
    e.iter().sum::<f64>() / e.len() as f64
}

#[test]
fn fitting_noisy_joints_recovers_the_motion() {
    let data = root().join("data/humor-deepmimic");
    let index = DatasetIndex::read(&data).unwrap();
    let clip = index
        .load(&data, Split::Test)
        .unwrap()
        .into_iter()
        .find(|c| c.name == "turn_right1")
        .unwrap();
    let t = 20;
    let truth: Vec<Vec<[f64; 3]>> = clip.joints[10..10 + t].to_vec();
    let mut rng = Rng::for_item(7, "turn_right1");
    let noisy: Vec<Vec<[f64; 3]>> = truth
        .iter()
        .map(|f| f.iter().map(|p| std::array::from_fn(|k| p[k] + 0.04 * rng.normal())).collect())
        .collect();
    let mut confidence = vec![vec![1.0; 22]; t];
    confidence[5][7] = 0.0; // one unobserved ankle
    let obs = Observations {
        layout: PointLayout::Joints22,
        fps: 30.0,
        points: noisy.clone(),
        confidence,
        masked: 1,
    };
    let device = Device::flex();
    let model = BodyModel::load(&body_model::default_dir()).unwrap();
    let priors =
        Priors::load(&root().join("models/humor-small"), &device.clone().autodiff()).unwrap();
    let mut cfg = FitConfig::for_layout(PointLayout::Joints22);
    cfg.iterations = [10, 30, 20];
    cfg.lbfgs.max_iters = 5;
    let observed = mean_error(&noisy, &truth);
    let mut errors = Vec::new();
    let vposer_t = {
        let c = FitConfig { skip_motion_prior: true, ..cfg.clone() };
        let r = fit::fit(&obs, &priors, &model, &c, &device, &mut motionkit_core::progress::Silent)
            .unwrap();
        assert_eq!(r.stages.len(), 2);
        mean_error(&r.joints, &truth)
    };
    for mode in [MotionPriorMode::Transitions, MotionPriorMode::Rollout] {
        cfg.motion_prior = mode;
        let r =
            fit::fit(&obs, &priors, &model, &cfg, &device, &mut motionkit_core::progress::Silent)
                .unwrap();
        assert!(!r.diverged, "{mode:?}");
        assert_eq!(r.stages.len(), 3);
        assert_eq!(r.contacts.len(), t);
        assert_eq!(r.motion.frames(), t);
        errors.push(mean_error(&r.joints, &truth));
    }
    // Adam instead of L-BFGS gets there too
    let adam = FitConfig {
        motion_prior: MotionPriorMode::Transitions,
        optimizer: fit::Optimizer::Adam { lr: 0.01 },
        ..cfg.clone()
    };
    let r = fit::fit(&obs, &priors, &model, &adam, &device, &mut motionkit_core::progress::Silent)
        .unwrap();
    assert!(mean_error(&r.joints, &truth) < 0.5 * observed, "adam");
    // a walking turn under 4 cm noise (6 cm mean error): the motion prior halves the error
    // and beats per-frame poses under the pose prior (VPoser-t)
    for (e, mode) in errors.iter().zip(["transitions", "rollout"]) {
        assert!(*e < 0.5 * observed, "{mode}: fit error {e} vs observations {observed}");
        assert!(*e < vposer_t, "{mode}: fit error {e} vs VPoser-t {vposer_t}");
    }
}

#[test]
fn observation_files_parse_and_bad_ones_are_named() {
    let dir = temp("parse");
    let t = 3;
    let points: Vec<f64> = (0..t * 22 * 3).map(|i| i as f64 * 0.01).collect();
    let mut z = Npz::from([("points".to_string(), Npy::f64(vec![t, 22, 3], points.clone()))]);
    z.insert(
        "visible".into(),
        Npy::f64(vec![t, 22], (0..t * 22).map(|i| (i != 5) as u8 as f64).collect()),
    );
    write_npz(&dir.join("ok.npz"), &z).unwrap();
    let o = Observations::read(&dir.join("ok.npz")).unwrap();
    assert_eq!((o.layout, o.frames()), (PointLayout::Joints22, 3));
    assert_eq!(o.confidence[0][5], 0.0);
    assert_eq!(o.points[1][2], [points[72], points[73], points[74]]);
    // JSON with a missing point and NaN: both masked and counted
    let mut frames = vec![vec![serde_json::json!([0.0, 0.0, 1.0]); 23]; 2];
    frames[0][3] = serde_json::Value::Null;
    std::fs::write(dir.join("k.json"), serde_json::json!({"points": frames}).to_string()).unwrap();
    let o = Observations::read(&dir.join("k.json")).unwrap();
    assert_eq!((o.layout, o.masked), (PointLayout::Keypoints23, 1));
    // at 60 fps: resampled to 30 (every other frame here), confidences kept
    let frames60: Vec<Vec<[f64; 3]>> = (0..5).map(|f| vec![[f as f64, 0.0, 1.0]; 22]).collect();
    std::fs::write(
        dir.join("r60.json"),
        serde_json::json!({"fps": 60, "points": frames60}).to_string(),
    )
    .unwrap();
    let o = Observations::read(&dir.join("r60.json")).unwrap();
    assert_eq!((o.frames(), o.fps), (3, 30.0));
    assert_eq!(o.points[2][0], [4.0, 0.0, 1.0]);
    let o = Observations { fps: 20.0, ..o }.resampled(30.0);
    assert_eq!(o.frames(), 4, "3 frames at 20 fps span 0.1 s: 4 frames at 30 fps");
    assert!((o.points[1][0][0] - 4.0 / 3.0).abs() < 1e-9, "{:?}", o.points[1][0]);
    // CSV: rows per observed point
    let mut csv = String::from("frame,point,x,y,z,confidence\n");
    for f in 0..2 {
        for j in 0..22 {
            if (f, j) != (1, 4) {
                csv += &format!("{f},{j},0.1,0.2,0.3,0.9\n");
            }
        }
    }
    std::fs::write(dir.join("j.csv"), &csv).unwrap();
    let o = Observations::read(&dir.join("j.csv")).unwrap();
    assert_eq!((o.frames(), o.masked, o.confidence[0][0]), (2, 1, 0.9));
    let bad: Vec<(&str, String, &str)> = vec![
        (
            "count.json",
            serde_json::json!({"points": [vec![[0, 0, 0]; 5]]}).to_string(),
            "match no known layout",
        ),
        (
            "nan.json",
            serde_json::json!({"points": [vec![serde_json::Value::Null; 22]]}).to_string(),
            "no point is observed",
        ),
        (
            "rate.json",
            serde_json::json!({"fps": 0, "points": [vec![[0, 0, 0]; 22]]}).to_string(),
            "fps 0",
        ),
        (
            "short.json",
            serde_json::json!({"points": [vec![[0, 0]; 22]]}).to_string(),
            "'points'[0][0]: 2 numbers",
        ),
        ("head.csv", "f,p,x,y,z\n".to_string(), "header must be"),
        ("cell.csv", "frame,point,x,y,z\n0,1,a,0,0\n".to_string(), ":2: 'a'"),
        ("obs.txt", String::new(), "unknown observation format"),
    ];
    for (name, text, want) in bad {
        std::fs::write(dir.join(name), text).unwrap();
        let e = Observations::read(&dir.join(name)).unwrap_err().to_string();
        assert!(e.contains(name) && e.contains(want), "{name}: {e}");
    }
    let z = Npz::from([("points".to_string(), Npy::f64(vec![2, 22], vec![0.0; 44]))]);
    write_npz(&dir.join("flat.npz"), &z).unwrap();
    let e = Observations::read(&dir.join("flat.npz")).unwrap_err().to_string();
    assert!(e.contains("'points'") && e.contains("[T, P, 3]"), "{e}");
}

#[test]
fn fitting_2d_keypoints_through_a_camera_recovers_the_motion() {
    use motionkit_humor::fit::camera::{Camera, Extrinsic, Intrinsics, Keypoints2d};
    let data = root().join("data/humor-deepmimic");
    let index = DatasetIndex::read(&data).unwrap();
    let clip = index
        .load(&data, Split::Test)
        .unwrap()
        .into_iter()
        .find(|c| c.name == "turn_right1")
        .unwrap();
    let t = 20;
    let device = Device::flex();
    let model = BodyModel::load(&body_model::default_dir()).unwrap();
    let part = motionkit_humor::data::Clip {
        trans: clip.trans[..t].to_vec(),
        root_orient: clip.root_orient[..t].to_vec(),
        pose_body: clip.pose_body[..t].to_vec(),
        joints: clip.joints[..t].to_vec(),
        contacts: clip.contacts[..t].to_vec(),
        ..clip.clone()
    };
    let keypoints3d = fit::keypoints_of(&part, &model, &device);
    // a camera 4 m in front of the walk's start, 1.2 m up, looking along +Y
    let c = [part.trans[0][0], part.trans[0][1] - 4.0, 1.2];
    let rotation = [[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]];
    let translation = rot3::scale(rot3::apply(&rotation, c), -1.0);
    let camera = Camera {
        intrinsics: Intrinsics { fx: 1000.0, fy: 1000.0, cx: 640.0, cy: 360.0 },
        extrinsics: vec![Extrinsic { rotation, translation }],
        moving: false,
    };
    let mut rng = Rng::for_item(3, "2d");
    let points: Vec<Vec<[f64; 2]>> = (0..t)
        .map(|f| {
            keypoints3d[f]
                .iter()
                .map(|p| {
                    let uv = camera.project(f, *p).unwrap();
                    [uv[0] + 2.0 * rng.normal(), uv[1] + 2.0 * rng.normal()]
                })
                .collect()
        })
        .collect();
    let kp = Keypoints2d { fps: 30.0, points, confidence: vec![vec![0.9; 23]; t], empty_frames: 0 };
    let priors =
        Priors::load(&root().join("models/humor-small"), &device.clone().autodiff()).unwrap();
    let mut cfg = fit::config_2d();
    cfg.iterations = [10, 30, 20];
    let r = fit::fit_2d(
        &kp,
        &camera,
        &priors,
        &model,
        &cfg,
        &device,
        &mut motionkit_core::progress::Silent,
    )
    .unwrap();
    let e = mean_error(&r.world_joints(), &part.joints);
    println!("2D fit: {:.1} px RMS, {:.1} cm 3D joint error", r.data_rms, 100.0 * e);
    assert!(!r.diverged);
    assert!(r.data_rms < 10.0, "{} px", r.data_rms);
    // monocular: depth is the weak direction (the thesis's global error on i3DB is 28 cm)
    assert!(e < 0.25, "3D joint error {e} m");
}

#[test]
fn fitting_rgbd_recovers_the_motion_and_moves_the_floor_toward_the_truth() {
    use motionkit_humor::fit::{clouds, synth};
    let data = root().join("data/humor-deepmimic");
    let index = DatasetIndex::read(&data).unwrap();
    let clip = index
        .load(&data, Split::Test)
        .unwrap()
        .into_iter()
        .find(|c| c.name == "turn_right1")
        .unwrap();
    let t = 20;
    let device = Device::flex();
    let model = BodyModel::load(&body_model::default_dir()).unwrap();
    let motion = fit::motion_of_frames(&clip, 0..t, &model);
    let keypoints = fit::keypoints_of_motion(&motion, &model, &device);
    let truth = &clip.joints[..t];
    // no occluder; the floor error is set below
    let cfg = synth::SynthConfig {
        occluded_fraction: 0.0,
        floor_tilt_deg: 0.0,
        floor_height: 0.0,
        ..synth::SynthConfig::default()
    };
    let mut syn = synth::synthesize(&motion, &keypoints, truth, false, &cfg, (0, "rgbd-test"));
    assert!(syn.occluded.iter().flatten().all(|o| !o));
    let floor = fit::Floor { tilt: [0.05, 0.0], height: 0.04 };
    // the camera given in a world whose floor is off by 3 degrees and 4 cm
    syn.camera = synth::camera_in_rough_world(&syn.true_camera, &floor);
    syn.rough_floor = floor;
    let sensor = clouds::DepthSensor { max_points: 256, ..clouds::DepthSensor::KINECT_LIKE };
    let c = synth::depth_clouds(&motion, &model, &syn, &sensor, &cfg, (0, "rgbd-test"), &device)
        .unwrap();
    assert_eq!(c.frames(), t);
    assert!(c.frames.iter().all(|f| f.len() == 256), "every frame sees the body");
    let priors =
        Priors::load(&root().join("models/humor-small"), &device.clone().autodiff()).unwrap();
    let mut fit_cfg = fit::config_clouds();
    fit_cfg.iterations = [10, 30, 20];
    let r = fit::fit_clouds(
        &c,
        Some((&syn.keypoints, &syn.camera)),
        &priors,
        &model,
        &fit_cfg,
        &device,
        &mut motionkit_core::progress::Silent,
    )
    .unwrap();
    let world: Vec<Vec<[f64; 3]>> =
        r.world_joints().iter().map(|f| f.iter().map(|p| floor.to_floor(*p)).collect()).collect();
    let e = mean_error(&world, truth);
    println!(
        "RGB-D fit: {:.1} mm to the cloud, {:.1} cm joint error, floor {:?}",
        1000.0 * r.data_rms,
        100.0 * e,
        r.floor
    );
    assert!(!r.diverged);
    assert!(r.data_rms < 0.04, "{} m from the cloud", r.data_rms);
    // depth pins down what 2D alone cannot
    assert!(e < 0.08, "3D joint error {e} m");
    assert!((r.floor.height - floor.height).abs() < floor.height, "{:?}", r.floor);
    assert!((r.floor.tilt[0] - floor.tilt[0]).abs() < floor.tilt[0], "{:?}", r.floor);
}

#[test]
fn openpose_directories_and_cameras_parse_and_bad_ones_are_named() {
    use motionkit_humor::fit::camera::{Camera, read_openpose};
    let dir = temp("openpose");
    let op = dir.join("op");
    std::fs::create_dir_all(&op).unwrap();
    // BODY_25: keypoint k at pixel (k, 100 + k), confidence 0.5; two people, the second weaker
    let strong: Vec<f64> = (0..25).flat_map(|k| [k as f64, 100.0 + k as f64, 0.5]).collect();
    let weak: Vec<f64> = (0..25).flat_map(|k| [0.0, 0.0, 0.1 + 0.0 * k as f64]).collect();
    for f in 0..3 {
        let people = if f == 1 {
            serde_json::json!([])
        } else {
            serde_json::json!([{"pose_keypoints_2d": weak}, {"pose_keypoints_2d": strong}])
        };
        let frame = serde_json::json!({"version": 1.3, "people": people});
        std::fs::write(op.join(format!("clip_{f:012}_keypoints.json")), frame.to_string()).unwrap();
    }
    let kp = read_openpose(&op, 30.0).unwrap();
    assert_eq!((kp.frames(), kp.empty_frames), (3, 1));
    // ours: 5 left shoulder = BODY_25 5, 11 left hip = 12, 21 left heel = 21, 22 right heel = 24
    for (ours, theirs) in [(5, 5), (6, 2), (11, 12), (12, 9), (21, 21), (22, 24)] {
        assert_eq!(kp.points[0][ours], [theirs as f64, 100.0 + theirs as f64]);
    }
    assert!(kp.confidence[1].iter().all(|c| *c == 0.0), "an empty frame is unobserved");
    std::fs::write(
        op.join("clip_000000000003_keypoints.json"),
        r#"{"people": [{"pose_keypoints_2d": [1, 2]}]}"#,
    )
    .unwrap();
    let e = read_openpose(&op, 30.0).unwrap_err().to_string();
    assert!(e.contains("000003_keypoints.json") && e.contains("75 (BODY_25)"), "{e}");
    // cameras
    let cam = dir.join("cam.toml");
    let good = "[intrinsics]\nfx = 1000.0\nfy = 1000.0\ncx = 640.0\ncy = 360.0\n";
    std::fs::write(&cam, format!("{good}[extrinsics]\nrotation = [[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]]\ntranslation = [0.0, 1.2, 4.0]\n")).unwrap();
    let c = Camera::read(&cam).unwrap();
    let uv = c.project(0, [0.0, 0.0, 1.2]).unwrap();
    assert!((uv[0] - 640.0).abs() < 1e-9 && (uv[1] - 360.0).abs() < 1e-9, "{uv:?}");
    let back = c.back_project(0, [700.0, 300.0], 4.0);
    let again = c.project(0, back).unwrap();
    assert!((again[0] - 700.0).abs() < 1e-9 && (again[1] - 300.0).abs() < 1e-9);
    assert!(c.check_frames(10, "cam").is_ok());
    let moving = format!(
        "{good}[[frames]]\nrotation = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]\ntranslation = [0.0, 0.0, 3.0]\n"
    );
    std::fs::write(&cam, moving).unwrap();
    let e = Camera::read(&cam).unwrap().check_frames(10, "cam.toml").unwrap_err().to_string();
    assert!(e.contains("1 per-frame extrinsics for 10 frames"), "{e}");
    for (text, want) in [
        (good.to_string(), "missing [extrinsics]"),
        (
            format!(
                "{good}[extrinsics]\nrotation = [[2.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]\ntranslation = [0.0, 0.0, 0.0]\n"
            ),
            "not a rotation",
        ),
        ("[intrinsics]\nfx = 1.0\n".to_string(), "not a camera file"),
    ] {
        std::fs::write(&cam, text).unwrap();
        let e = Camera::read(&cam).unwrap_err().to_string();
        assert!(e.contains("cam.toml") && e.contains(want), "{e}");
    }
}
