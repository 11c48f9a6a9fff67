//! Gradient checks of every shared block against central finite differences, run in f64.

use std::sync::OnceLock;

use motionkit_core::backend::{Device, Tensor, tensor_f64};
use motionkit_core::dist::DiagGaussian;
use motionkit_core::gradcheck::{check_input, check_params};
use motionkit_core::nn::*;
use motionkit_core::rng::Rng;

const TOL: f64 = 1e-4; // f64 with h = 1e-6 gives ~1e-7; the issue bound is 1e-2 in f32
const H: f64 = 1e-6;

fn dev() -> Device {
    static D: OnceLock<Device> = OnceLock::new();
    D.get_or_init(|| {
        let mut d = Device::flex();
        d.configure(burn::tensor::FloatDType::F64).expect("f64 on flex");
        d.seed(3);
        d.autodiff()
    })
    .clone()
}

fn randn(n: usize, seed: u64) -> Vec<f64> {
    let mut r = Rng::new(seed);
    (0..n).map(|_| r.normal()).collect()
}

/// A loss that weights every output differently, so that wrong gradients cannot cancel.
fn weighted_sum<const D: usize>(y: Tensor<D>, seed: u64) -> Tensor<1> {
    let dims = y.dims();
    let n = y.shape().num_elements();
    let w = tensor_f64(randn(n, seed), dims, &y.device());
    (y * w).sum()
}

#[test]
fn mlp_groupnorm_and_layernorm_with_skip() {
    let d = dev();
    for norm in [NormKind::Group { groups: 4 }, NormKind::Layer, NormKind::None] {
        for act in [Activation::Mish, Activation::Tanh, Activation::Relu] {
            let mlp = MlpConfig::new(vec![6, 8, 8, 3])
                .with_norm(norm)
                .with_activation(act)
                .with_skip(6)
                .init(&d);
            let e = check_input(
                &d,
                randn(5 * 6, 1),
                [5, 6],
                |x| weighted_sum(mlp.forward(x), 2),
                H,
                30,
            );
            assert!(e < TOL, "{norm:?} {act:?}: input grad rel err {e}");
            let x = tensor_f64(randn(5 * 6, 3), [5, 6], &d);
            let (e, at) = check_params(&mlp, |m| weighted_sum(m.forward(x.clone()), 4), H, 6);
            assert!(e < TOL, "{norm:?} {act:?}: param grad rel err {e} at {at}");
        }
    }
}

/// An MLP applied at three steps of a rollout, at batch 1 and 3: each weight's gradient is
/// summed over its uses in place (`kernels::linear`), in f64 here.
#[test]
fn mlp_rollout_sums_each_weights_gradient_over_its_steps() {
    let d = dev();
    let mlp = MlpConfig::new(vec![6, 8, 6])
        .with_norm(NormKind::Layer)
        .with_activation(Activation::Tanh)
        .init(&d);
    for batch in [1, 3] {
        let x0 = tensor_f64(randn(batch * 6, 60 + batch as u64), [batch, 6], &d);
        let rollout = |m: &Mlp| {
            let x = (0..3).fold(x0.clone(), |x, _| x.clone() + m.forward(x) * 0.5);
            weighted_sum(x, 61)
        };
        let (e, at) = check_params(&mlp, rollout, H, 6);
        assert!(e < TOL, "batch {batch}: param grad rel err {e} at {at}");
    }
}

#[test]
fn temporal_res_block_and_resampling() {
    let d = dev();
    let block = TemporalResBlockConfig::new(4, 8, 5).init(&d);
    let down = Downsample1d::new(8, &d);
    let up = Upsample1d::new(8, &d);
    let cond = tensor_f64(randn(2 * 5, 9), [2, 5], &d);
    let f = |x: Tensor<3>| {
        let h = block.forward(x, cond.clone());
        let h2 = up.forward(down.forward(h.clone()));
        assert_eq!(h2.dims(), h.dims(), "down then up restores the length");
        weighted_sum(h2 + h, 5)
    };
    let e = check_input(&d, randn(2 * 4 * 12, 6), [2, 4, 12], f, H, 40);
    assert!(e < TOL, "temporal block input grad rel err {e}");
    let x = tensor_f64(randn(2 * 4 * 12, 7), [2, 4, 12], &d);
    let (e, at) =
        check_params(&block, |b| weighted_sum(b.forward(x.clone(), cond.clone()), 8), H, 4);
    assert!(e < TOL, "temporal block param grad rel err {e} at {at}");
    // conditioning gradient
    let e = check_input(
        &d,
        randn(10, 11),
        [2, 5],
        |c| weighted_sum(block.forward(x.clone(), c), 12),
        H,
        10,
    );
    assert!(e < TOL, "temporal block cond grad rel err {e}");
    // 52 -> 26 -> 13 -> 26 -> 52 as in TRACE
    let x = tensor_f64(randn(8 * 52, 1), [1, 8, 52], &d);
    let a = down.forward(x);
    assert_eq!(a.dims(), [1, 8, 26]);
    let b = down.forward(a);
    assert_eq!(b.dims(), [1, 8, 13]);
    assert_eq!(up.forward(up.forward(b)).dims(), [1, 8, 52]);
}

#[test]
fn map_encoder_and_bilinear_query() {
    let d = dev();
    let enc = MapEncoderConfig { in_channels: 2, channels: vec![8, 8], out_channels: 4, groups: 4 }
        .init(&d);
    let pos = tensor_f64(
        randn(2 * 3 * 2, 21).into_iter().map(|v| 0.6 * v.tanh()).collect(),
        [2, 3, 2],
        &d,
    );
    let f = |img: Tensor<4>| weighted_sum(bilinear_query(enc.forward(img), pos.clone()), 22);
    let e = check_input(&d, randn(2 * 2 * 16 * 16, 23), [2, 2, 16, 16], f, H, 40);
    assert!(e < TOL, "map encoder image grad rel err {e}");
    let img = tensor_f64(randn(2 * 2 * 16 * 16, 24), [2, 2, 16, 16], &d);
    let (e, at) = check_params(
        &enc,
        |m| weighted_sum(bilinear_query(m.forward(img.clone()), pos.clone()), 25),
        H,
        3,
    );
    assert!(e < TOL, "map encoder param grad rel err {e} at {at}");
    // gradient with respect to the query positions
    let grid = tensor_f64(randn(2 * 4 * 5 * 7, 26), [2, 4, 5, 7], &d);
    let p0: Vec<f64> = randn(2 * 6 * 2, 27).into_iter().map(|v| 0.8 * v.tanh()).collect();
    let e = check_input(
        &d,
        p0,
        [2, 6, 2],
        |p| weighted_sum(bilinear_query(grid.clone(), p), 28),
        H,
        24,
    );
    assert!(e < TOL, "bilinear query position grad rel err {e}");
    let p = tensor_f64(
        randn(2 * 6 * 2, 29).into_iter().map(|v| 0.8 * v.tanh()).collect(),
        [2, 6, 2],
        &d,
    );
    let e = check_input(
        &d,
        randn(2 * 4 * 5 * 7, 30),
        [2, 4, 5, 7],
        |g| weighted_sum(bilinear_query(g, p.clone()), 31),
        H,
        30,
    );
    assert!(e < TOL, "bilinear query grid grad rel err {e}");
}

#[test]
fn gru_cell() {
    let d = dev();
    let cell = GruCellConfig::new(3, 4).init(&d);
    let h0 = tensor_f64(randn(2 * 4, 41), [2, 4], &d);
    let f = |x: Tensor<2>| {
        let h1 = cell.forward(x.clone(), h0.clone());
        weighted_sum(cell.forward(x, h1), 42)
    };
    let e = check_input(&d, randn(6, 43), [2, 3], f, H, 6);
    assert!(e < TOL, "gru input grad rel err {e}");
    let x = tensor_f64(randn(6, 44), [2, 3], &d);
    let (e, at) = check_params(&cell, |c| weighted_sum(c.forward(x.clone(), h0.clone()), 45), H, 6);
    assert!(e < TOL, "gru param grad rel err {e} at {at}");
}

#[test]
fn gaussian_log_prob_kl_and_rsample() {
    let d = dev();
    let other = DiagGaussian::new(
        tensor_f64(randn(6, 51), [2, 3], &d),
        tensor_f64(randn(6, 52), [2, 3], &d) * 0.3,
    );
    let eps = tensor_f64(randn(6, 53), [2, 3], &d);
    let f = |p: Tensor<2>| {
        let g = DiagGaussian::from_params(p);
        let z = g.rsample(eps.clone());
        (g.kl(&other) * 0.7 + other.log_prob(z) * 0.3 + g.log_prob(other.mean.clone())).sum()
    };
    let e = check_input(&d, randn(12, 54), [2, 6], f, H, 12);
    assert!(e < TOL, "gaussian grad rel err {e}");
}

#[test]
fn im2col_conv_matches_direct_convolution() {
    use burn::tensor::ops::ConvOptions;
    let d = dev();
    for (k, s, cin, cout, l) in [
        (5usize, 1usize, 3usize, 4usize, 11usize),
        (3, 2, 4, 4, 12),
        (3, 2, 2, 3, 13),
        (1, 1, 3, 5, 7),
    ] {
        let conv = Conv1d::new(cin, cout, k, s, &d);
        let x = tensor_f64(randn(2 * cin * l, 61), [2, cin, l], &d);
        // burn's direct conv wants [out, in, k]; ours is [k*in, out] with row k*in + c
        let w = conv.weight.val().reshape([k, cin, cout]).permute([2, 1, 0]);
        let want = burn::tensor::module::conv1d(
            x.clone(),
            w,
            Some(conv.bias.val()),
            ConvOptions::new([s], [k / 2], [1], 1),
        );
        let got = conv.forward(x);
        assert_eq!(got.dims(), want.dims(), "k{k} s{s}");
        let diff = motionkit_core::backend::scalar((got - want).abs().max().reshape([1]));
        assert!(diff < 1e-12, "k{k} s{s}: max diff {diff}");
    }
    // upsampling interleaves the two output phases: output 2m+r comes from phase r at step m
    let up = Upsample1d::new(2, &d);
    let x = tensor_f64(randn(2 * 5, 62), [1, 2, 5], &d);
    let y = motionkit_core::backend::to_vec_f64(up.forward(x.clone()));
    let phases = motionkit_core::backend::to_vec_f64(up.conv.forward(x)); // [1, 4, 5]
    for m in 0..5 {
        for r in 0..2 {
            for c in 0..2 {
                assert!((y[c * 10 + 2 * m + r] - phases[(r * 2 + c) * 5 + m]).abs() < 1e-12);
            }
        }
    }
}

#[test]
fn stl_robustness_smooth_and_exact() {
    use motionkit_core::stl::{Semantics, SignalRef, SignalTable, parse, robustness_at_start};
    let d = dev();
    let rule = parse("always[0,3](a <= 1.5) and (a >= -1 U[1,4] 2 * b - a >= 0.5)").unwrap();
    let loss = |semantics: Semantics| {
        let rule = rule.clone();
        move |x: Tensor<3>| {
            let mut t = SignalTable::new();
            t.insert(SignalRef::new("a"), x.clone().narrow(0, 0, 1).reshape([2, 8]));
            t.insert(SignalRef::new("b"), x.narrow(0, 1, 1).reshape([2, 8]));
            weighted_sum(robustness_at_start(&rule, &t, semantics).unwrap(), 71)
        }
    };
    let smooth = Semantics::Smooth { temperature: 0.3 };
    let e = check_input(&d, randn(2 * 2 * 8, 70), [2, 2, 8], loss(smooth), H, 32);
    assert!(e < TOL, "smooth STL robustness: input grad rel err {e}");
    // Exact min/max are piecewise linear: away from ties the gradient is exact too.
    let e = check_input(&d, randn(2 * 2 * 8, 72), [2, 2, 8], loss(Semantics::Exact), H, 32);
    assert!(e < TOL, "exact STL robustness: input grad rel err {e}");
}
