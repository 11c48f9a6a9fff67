//! Table 3.2's baselines (CaSPR-Atlas and the PointFlow-style autoencoder) and the evaluation
//! helpers, with the tiny presets on the committed chairs.

use std::path::{Path, PathBuf};

use motionkit_base::Rng;
use motionkit_base::fs::ScratchPath;
use motionkit_caspr::baselines::atlas::{self, AtlasConfig, atlas_loss, chamfer_loss, train_atlas};
use motionkit_caspr::baselines::pointflow::{
    self, PointFlowConfig, pointflow_loss, train_pointflow,
};
use motionkit_caspr::batch::{Pick, Sequences};
use motionkit_caspr::eval::{median, sparse_frames};
use motionkit_caspr::train::CasprTrainOptions;
use motionkit_core::backend::{cpu, scalar, tensor, to_vec, with_seed};
use motionkit_core::checkpoint::ModelConfig;
use motionkit_core::preset::Preset;
use motionkit_core::progress::Silent;
use motionkit_core::train::runner::RunOptions;
use motionkit_data::objects::Split;

fn data() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../data/caspr-chairs")
}

fn options(steps: usize) -> CasprTrainOptions {
    CasprTrainOptions {
        run: RunOptions {
            steps,
            batch: 2,
            lr: 3e-3,
            lr_schedule: Default::default(),
            clip_norm: Some(10.0),
            seed: 1,
            val_every: steps,
            ckpt_every: steps,
            ema: None,
            max_seconds: 0.0,
        },
        frames: 3,
        points: 48,
    }
}

fn out_dir(name: &str) -> ScratchPath {
    ScratchPath::new(&format!("motionkit-{name}"))
}

#[test]
fn the_tensor_chamfer_loss_is_eq_3_3() {
    let device = cpu();
    let mut rng = Rng::new(3);
    let mut cloud = |n: usize| -> Vec<[f32; 3]> {
        (0..n).map(|_| std::array::from_fn(|_| rng.normal() as f32 * 0.3)).collect()
    };
    let (a, b) = (cloud(17), cloud(23));
    let flat = |p: &[[f32; 3]]| p.iter().flatten().copied().collect::<Vec<f32>>();
    let loss =
        chamfer_loss(tensor(flat(&a), [1, 17, 3], &device), tensor(flat(&b), [1, 23, 3], &device));
    let exact = motionkit_eval::pointsets::chamfer(&a, &b);
    assert!((scalar(loss) - exact).abs() < 1e-5 * exact.max(1.0), "{exact}");
}

#[test]
fn atlas_decodes_round_robin_over_patches_and_training_lowers_chamfer() {
    let device = cpu();
    let config = AtlasConfig::preset(Preset::Tiny);
    config.validate().unwrap();
    let bad = AtlasConfig { decode_points: 30, ..config.clone() };
    assert!(bad.validate().unwrap_err().contains("multiple of patches"));
    let model = with_seed(&device, 1, || config.init(&device));
    // 4 patches x 2 samples: point k of a frame comes from patch k % 4
    let square = tensor((0..4 * 2 * 2).map(|i| i as f32 / 16.0).collect(), [4, 1, 2, 2], &device);
    let codes = tensor(vec![0.3; config.tpointnet.latent], [1, config.tpointnet.latent], &device);
    let decoded = to_vec(model.decode(codes.clone(), square.clone()));
    assert_eq!(decoded.len(), 8 * 3);
    // moving patch 1's sample 0 moves only point 0 * 4 + 1 = 1
    let mut moved = to_vec(square);
    moved[(2) * 2] += 0.5; // [patch 1, frame 0, sample 0, u]
    let moved = to_vec(model.decode(codes, tensor(moved, [4, 1, 2, 2], &device)));
    let changed: Vec<usize> =
        (0..8).filter(|&k| decoded[k * 3..k * 3 + 3] != moved[k * 3..k * 3 + 3]).collect();
    assert_eq!(changed, vec![1]);
    let validation = Sequences::load(&data(), Split::Val).unwrap();
    let picks = vec![Pick { sequence: 0, frames: vec![0, 4, 9] }];
    let loss_of = |model: &atlas::CasprAtlas| {
        let batch = validation.assemble(&picks, 48, &mut Rng::new(7));
        let l = atlas_loss(model, &validation, &batch, &mut Rng::new(8), &device).unwrap();
        scalar(l.chamfer)
    };
    let before = loss_of(&model);
    let out = out_dir("atlas");
    train_atlas(&data(), config.clone(), options(40), &out, false, &device, &mut Silent).unwrap();
    let trained = atlas::load(&out, &device).unwrap();
    let after = loss_of(&trained);
    assert!(after < before, "{before} -> {after}");
    let seq = &validation.items[0];
    let observed: Vec<Vec<[f32; 3]>> =
        (0..3).map(|f| (0..40).map(|i| seq.point(f, i)).collect()).collect();
    let rec =
        atlas::reconstruct(&trained, &observed, &seq.world_time[..3], &[0.0, 0.7], 10, 5).unwrap();
    assert_eq!(rec.points.len(), 2);
    assert!(rec.points.iter().all(|p| p.len() == 10));
    let again =
        atlas::reconstruct(&trained, &observed, &seq.world_time[..3], &[0.7], 10, 5).unwrap();
    assert_ne!(rec.points[1], again.points[0], "each time index has its own square samples");
}

#[test]
fn pointflow_training_lowers_the_likelihood_loss_and_codes_interpolate() {
    let device = cpu();
    let config = PointFlowConfig::preset(Preset::Tiny);
    config.validate().unwrap();
    let validation = Sequences::load(&data(), Split::Val).unwrap();
    let picks = vec![Pick { sequence: 0, frames: vec![0, 4, 9] }];
    let loss_of = |model: &pointflow::PointFlow| {
        let batch = validation.assemble(&picks, 48, &mut Rng::new(7));
        scalar(pointflow_loss(model, &batch, &mut Rng::new(8), &device).unwrap())
    };
    let before = loss_of(&with_seed(&device, 1, || config.init(&device)));
    let out = out_dir("pointflow");
    train_pointflow(&data(), config, options(40), &out, false, &device, &mut Silent).unwrap();
    let trained = pointflow::load(&out, &device).unwrap();
    let after = loss_of(&trained);
    assert!(after < before, "{before} -> {after}");
    let seq = &validation.items[0];
    let canonical: Vec<Vec<[f32; 3]>> =
        [0, 9].iter().map(|&f| (0..40).map(|i| seq.nocs_of(f, i)).collect()).collect();
    let times = [seq.canonical_time[0], seq.canonical_time[9]];
    // at an observed time the code is that frame's own: same as observing it alone
    let both = pointflow::reconstruct(&trained, &canonical, &times, &[times[0]], 12, 3).unwrap();
    let alone =
        pointflow::reconstruct(&trained, &canonical[..1], &times[..1], &[times[0]], 12, 3).unwrap();
    assert_eq!(both.points, alone.points);
    let unsorted = [times[1], times[0]];
    assert!(pointflow::reconstruct(&trained, &canonical, &unsorted, &[0.5], 12, 3).is_err());
}

#[test]
fn medians_and_the_sparse_frames_of_the_split_setting() {
    assert_eq!(median(vec![3.0, 1.0, 2.0]), 2.0);
    assert_eq!(median(vec![4.0, 1.0, 2.0, 3.0]), 2.5);
    assert!(median(vec![]).is_nan());
    assert_eq!(median(vec![f64::NAN, 1.0]), 1.0);
    assert_eq!(sparse_frames(10), vec![0, 5, 9]);
    assert_eq!(sparse_frames(4), vec![0, 2, 3]);
    assert_eq!(sparse_frames(2), vec![0, 1]);
    assert_eq!(sparse_frames(1), vec![0]);
}
