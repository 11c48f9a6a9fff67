//! Training utilities: the stepper skips non-finite batches without touching the model, clipping
//! bounds the update, EMA averages, optimizer state resumes.

use motionkit_core::backend::{cpu, scalar, tensor, to_vec};
use motionkit_core::checkpoint;
use motionkit_core::nn::{Mlp, MlpConfig};
use motionkit_core::train::{AdamConfig, Ema, StepOutcome, Stepper};

fn setup() -> (MlpConfig, Mlp) {
    let d = cpu().autodiff();
    let cfg = MlpConfig::new(vec![2, 16, 1]);
    let m = motionkit_core::backend::with_seed(&d, 5, || cfg.init(&d));
    (cfg, m)
}

fn loss(m: &Mlp, scale: f32) -> motionkit_core::Tensor<1> {
    let d = cpu().autodiff();
    let x = tensor(vec![0.0, 1.0, 1.0, 0.0, 1.0, 1.0, 0.0, 0.0], [4, 2], &d);
    let y = tensor(vec![1.0, 1.0, 0.0, 0.0], [4, 1], &d);
    (m.forward(x) - y).powi_scalar(2).mean() * scale
}

#[test]
fn stepper_learns_and_skips_non_finite_batches() {
    let (_, m) = setup();
    let mut s = Stepper::new(m, AdamConfig::new().init(), 1e-2, Some(1.0));
    let first = scalar(loss(s.model(), 1.0));
    let before = checkpoint::named_params(s.model());
    assert_eq!(s.step(loss(s.model(), f32::NAN)), StepOutcome::Skipped);
    assert_eq!(s.skipped, 1);
    assert_eq!(s.steps, 0);
    let after = checkpoint::named_params(s.model());
    assert!(
        before.iter().zip(&after).all(|(a, b)| a.2 == b.2),
        "a skipped batch must not change the model"
    );
    for _ in 0..300 {
        let l = loss(s.model(), 1.0);
        assert!(matches!(s.step(l), StepOutcome::Stepped { .. }));
    }
    let last = scalar(loss(s.model(), 1.0));
    assert!(last < 0.2 * first, "XOR-ish fit should improve: {first} -> {last}");
}

#[test]
fn clipping_reports_norm_before_clipping() {
    let (_, m) = setup();
    let mut s = Stepper::new(m, AdamConfig::new().init(), 1e-3, Some(1e-3));
    match s.step(loss(s.model(), 1000.0)) {
        StepOutcome::Stepped { grad_norm, .. } => assert!(grad_norm > 1e-3),
        o => panic!("unexpected {o:?}"),
    }
    // after clipping, the norm of the gradient actually applied is at most the bound
    let model = s.model().clone();
    let mut grads =
        motionkit_core::train::GradientsParams::from_grads(loss(&model, 1000.0).backward(), &model);
    let n = motionkit_core::train::clip_grad_norm(&model, &mut grads, 1e-3);
    assert!(n > 1e-3);
    let clipped = motionkit_core::train::grad_norm(&model, &grads);
    assert!((clipped - 1e-3).abs() < 1e-6, "clipped norm {clipped}");
}

#[test]
fn ema_tracks_parameters() {
    let (_, m) = setup();
    let mut ema = Ema::new(&m, 0.9, 1);
    let p0 = checkpoint::named_params(&m);
    let mut s = Stepper::new(m, AdamConfig::new().init(), 1e-1, None);
    ema.update(s.model()); // first update copies (start = 1)
    s.step(loss(s.model(), 1.0));
    ema.update(s.model());
    let pm = checkpoint::named_params(s.model());
    let pe = checkpoint::named_params(&ema.model);
    let (a, b, e) = (p0[0].2[0], pm[0].2[0], pe[0].2[0]);
    assert!((e - (0.9 * a + 0.1 * b)).abs() < 1e-6, "ema {e} from {a} and {b}");
}

#[test]
fn optimizer_state_round_trips_for_resume() {
    let (cfg, m) = setup();
    let mut s = Stepper::new(m, AdamConfig::new().init(), 1e-2, None);
    for _ in 0..5 {
        s.step(loss(s.model(), 1.0));
    }
    let dir = motionkit_base::fs::ScratchPath::new("mk-resume");
    checkpoint::save(&dir, s.model(), &cfg).unwrap();
    let bytes = s.optim_bytes().unwrap();
    // continue the original run one step
    s.step(loss(s.model(), 1.0));
    let want = to_vec(s.model().forward(tensor(vec![0.3, 0.7], [1, 2], &cpu().autodiff())));
    // resume from disk and take the same step
    let d = cpu().autodiff();
    let m2 = checkpoint::load_weights(&dir, cfg.init(&d)).unwrap();
    let mut s2 = Stepper::new(m2, AdamConfig::new().init(), 1e-2, None);
    s2.load_optim_bytes(bytes, "optim").unwrap();
    s2.step(loss(s2.model(), 1.0));
    let got = to_vec(s2.model().forward(tensor(vec![0.3, 0.7], [1, 2], &d)));
    assert!((got[0] - want[0]).abs() < 1e-6, "resumed {got:?} vs continued {want:?}");
}
