//! TPointNet++ end to end on the committed chair set, with the tiny preset.

use std::path::{Path, PathBuf};

use burn::module::{Module, ModuleVisitor, Param};
use motionkit_base::Rng;
use motionkit_base::fs::ScratchPath;
use motionkit_caspr::batch::{Sampling, Sequences};
use motionkit_caspr::tpointnet::{TPointNetConfig, Variant};
use motionkit_caspr::train::{CasprTrainOptions, tnocs_errors, tnocs_loss, train_canonicalizer};
use motionkit_core::backend::{Tensor, cpu, scalar, to_vec, with_seed};
use motionkit_core::checkpoint::read_weights;
use motionkit_core::preset::Preset;
use motionkit_core::progress::Silent;
use motionkit_core::train::GradientsParams;
use motionkit_core::train::runner::RunOptions;
use motionkit_data::objects::Split;

fn data() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../data/caspr-chairs")
}

fn temp(name: &str) -> ScratchPath {
    ScratchPath::new(&format!("motionkit-caspr-{name}"))
}

const SAMPLING: Sampling = Sampling { frames: 3, points: 64 };

#[test]
fn every_variant_regresses_its_width_and_every_parameter_gets_a_gradient() {
    let train = Sequences::load(&data(), Split::Train).unwrap();
    let device = cpu().autodiff();
    for variant in Variant::ALL {
        let config = TPointNetConfig::preset(Preset::Tiny, variant);
        motionkit_core::checkpoint::ModelConfig::validate(&config).unwrap();
        let model = with_seed(&device, 1, || config.init(&device));
        let batch = train.sample(2, SAMPLING, &mut Rng::new(5));
        let out = model.forward(&batch.input);
        assert_eq!(out.tnocs.dims(), [2, 3 * 64, config.tnocs_width()], "{variant:?}");
        assert_eq!(out.z0.dims(), [2, config.latent]);
        let values = to_vec(out.tnocs.clone());
        assert!(values.iter().all(|v| (0.0..=1.0).contains(v)), "sigmoid output");
        let loss = tnocs_loss(out.tnocs, batch.targets(config.tnocs_width(), &device));
        let grads = GradientsParams::from_grads(loss.backward(), &model);
        struct Check<'a> {
            grads: &'a GradientsParams,
            missing: usize,
            total: usize,
        }
        impl ModuleVisitor for Check<'_> {
            fn visit_float<const D: usize>(&mut self, p: &Param<Tensor<D>>) {
                self.total += 1;
                let nonzero =
                    self.grads.get::<D>(p.id).is_some_and(|g| scalar(g.abs().sum()) > 0.0);
                self.missing += (!nonzero) as usize;
            }
        }
        let mut check = Check { grads: &grads, missing: 0, total: 0 };
        model.visit(&mut check);
        assert!(check.total > 10);
        assert_eq!(check.missing, 0, "{variant:?}: parameters without gradient");
    }
}

#[test]
fn tnocs_errors_are_the_thesis_distances() {
    // two points: spatial errors 0.5 and 0 (L2), time errors 0.25 and 0.75
    let target = [0.0, 0.0, 0.0, 0.5, 1.0, 1.0, 1.0, 0.0];
    let predicted = [0.3, 0.4, 0.0, 0.75, 1.0, 1.0, 1.0, 0.75];
    let (s, t) = tnocs_errors(&predicted, &target, 4);
    assert!((s - 0.25).abs() < 1e-6 && (t.unwrap() - 0.5).abs() < 1e-6);
    let no_time = [0.3, 0.4, 0.0, 1.0, 1.0, 1.0];
    assert_eq!(tnocs_errors(&no_time, &target, 3).1, None);
}

fn options(steps: usize) -> CasprTrainOptions {
    CasprTrainOptions {
        run: RunOptions {
            steps,
            batch: 2,
            lr: 3e-3,
            lr_schedule: Default::default(),
            clip_norm: Some(10.0),
            seed: 3,
            val_every: 15,
            ckpt_every: 15,
            ema: None,
            max_seconds: 0.0,
        },
        frames: SAMPLING.frames,
        points: SAMPLING.points,
    }
}

#[test]
fn training_lowers_the_validation_error_and_resumes_exactly() {
    let config = TPointNetConfig::preset(Preset::Tiny, Variant::TPointNet2);
    let device = cpu();
    let whole = temp("whole");
    let r = train_canonicalizer(
        &data(),
        config.clone(),
        options(60),
        &whole,
        false,
        &device,
        &mut Silent,
    )
    .unwrap();
    let first = r.state.history.first().unwrap().get("val_loss").unwrap();
    let last = r.state.history.last().unwrap().get("val_loss").unwrap();
    assert!(last < first * 0.9, "validation loss {first} -> {last}");
    // a run stopped at 30 steps and resumed to 60 ends with the same weights
    let parts = temp("parts");
    train_canonicalizer(&data(), config.clone(), options(30), &parts, false, &device, &mut Silent)
        .unwrap();
    let err = train_canonicalizer(
        &data(),
        config.clone(),
        options(60),
        &parts,
        false,
        &device,
        &mut Silent,
    );
    assert!(err.is_err(), "an existing run is not overwritten");
    train_canonicalizer(&data(), config, options(60), &parts, true, &device, &mut Silent).unwrap();
    let a = read_weights(&whole.join("model.safetensors")).unwrap().tensors;
    let b = read_weights(&parts.join("model.safetensors")).unwrap().tensors;
    assert_eq!(a.len(), b.len());
    for (k, (_, va)) in &a {
        assert_eq!(va, &b[k].1, "{k} differs after resume");
    }
}
