//! The full CaSPR model (TPointNet++, latent ODE, CNF) with the tiny preset on the committed
//! chairs.

use std::path::{Path, PathBuf};

use motionkit_base::Rng;
use motionkit_caspr::batch::{Pick, Sampling, Sequences};
use motionkit_caspr::model::CasprConfig;
use motionkit_caspr::train::{CasprTrainOptions, caspr_loss, train_caspr};
use motionkit_core::backend::{cpu, scalar, tensor, to_vec, with_seed};
use motionkit_core::preset::Preset;
use motionkit_core::progress::Silent;
use motionkit_core::train::runner::RunOptions;
use motionkit_data::objects::Split;

fn data() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../data/caspr-chairs")
}

#[test]
fn codes_move_with_time_and_reconstructions_have_the_asked_shape() {
    let device = cpu();
    let config = CasprConfig::preset(Preset::Tiny);
    motionkit_core::checkpoint::ModelConfig::validate(&config).unwrap();
    let model = with_seed(&device, 1, || config.init(&device));
    let train = Sequences::load(&data(), Split::Train).unwrap();
    let batch = train.sample(2, Sampling { frames: 3, points: 48 }, &mut Rng::new(2));
    let encoded = model.encode(&batch.input);
    let times = vec![vec![0.0, 0.5, 1.5], vec![0.2, 0.2, 1.0]];
    let codes = model.codes(&encoded, &times).unwrap();
    let latent = config.tpointnet.latent;
    assert_eq!(codes.dims(), [6, latent]);
    let c = to_vec(codes.clone());
    let row = |k: usize| &c[k * latent..(k + 1) * latent];
    // time 0 is z0 itself; the static part never changes; the dynamic part moves with time
    let z0 = to_vec(encoded.canonical.z0.clone());
    let d = config.dynamic;
    let s = latent - d;
    assert_eq!(&row(0)[s..], &z0[..d]);
    assert_eq!(&row(0)[..s], &row(2)[..s]);
    assert_ne!(&row(0)[s..], &row(1)[s..]);
    assert_eq!(row(4), row(4)); // same time twice gives the same code
    assert_eq!(&row(3)[s..], &row(4)[s..]);
    // extrapolation past 1 is allowed, negative times are not
    assert!(model.codes(&encoded, &[vec![-0.1, 0.0, 0.0], vec![0.0; 3]]).is_err());
    let z = tensor(vec![0.1; 6 * 20 * 3], [6, 20, 3], &device);
    let points = model.reconstruct(codes, z).unwrap();
    assert_eq!(points.dims(), [6, 20, 3]);
    assert!(to_vec(points).iter().all(|v| v.is_finite()));
}

#[test]
fn training_the_full_model_lowers_both_losses() {
    let device = cpu();
    let config = CasprConfig::preset(Preset::Tiny);
    let out = motionkit_base::fs::ScratchPath::new("motionkit-caspr-full");
    let options = CasprTrainOptions {
        run: RunOptions {
            steps: 40,
            batch: 2,
            lr: 3e-3,
            lr_schedule: Default::default(),
            clip_norm: Some(10.0),
            seed: 1,
            val_every: 20,
            ckpt_every: 20,
            ema: None,
            max_seconds: 0.0,
        },
        frames: 3,
        points: 48,
    };
    // the loss of an untrained model on the validation items, then after training
    let validation = Sequences::load(&data(), Split::Val).unwrap();
    let picks = vec![Pick { sequence: 0, frames: vec![0, 4, 9] }];
    let loss_of = |model: &motionkit_caspr::model::Caspr| {
        let batch = validation.assemble(&picks, 48, &mut Rng::new(7));
        let l = caspr_loss(model, &validation, &batch, &mut Rng::new(8), &device).unwrap();
        (scalar(l.nll_per_point), scalar(l.total))
    };
    let before = loss_of(&with_seed(&device, 1, || config.init(&device)));
    train_caspr(&data(), config, options, &out, false, &device, &mut Silent).unwrap();
    let (trained, _) = motionkit_caspr::reconstruct::load(&out, &device).unwrap();
    let after = loss_of(&trained);
    assert!(after.0 < before.0 && after.1 < before.1, "{before:?} -> {after:?}");
}

#[test]
fn transfer_takes_the_shape_from_one_sequence_and_the_motion_from_the_other() {
    use motionkit_caspr::reconstruct::{reconstruct, transfer};
    let device = cpu();
    let config = CasprConfig::preset(Preset::Tiny);
    let model = with_seed(&device, 1, || config.init(&device));
    let train = Sequences::load(&data(), Split::Train).unwrap();
    let frames = |s: usize| -> Vec<Vec<[f32; 3]>> {
        (0..3).map(|f| (0..32).map(|i| train.items[s].point(f * 4, i)).collect()).collect()
    };
    let (a, b) = (frames(0), frames(1));
    let times = [0.0, 2.5, 5.0];
    let at = [0.0, 0.5, 1.0];
    // with itself as both, transfer is plain reconstruction
    let own = transfer(&model, (&a, &times), (&a, &times), &at, 16, 4).unwrap();
    assert_eq!(own.points, reconstruct(&model, &a, &times, &at, 16, 4).unwrap().points);
    // mixing two sequences differs from either, and the order matters
    let ab = transfer(&model, (&a, &times), (&b, &times), &at, 16, 4).unwrap();
    let ba = transfer(&model, (&b, &times), (&a, &times), &at, 16, 4).unwrap();
    assert_ne!(ab.points, own.points);
    assert_ne!(ab.points, ba.points);
}
