//! Benchmarks of the shared blocks (hand-rolled harness: warm-up, repetitions, median/min/max).
//! Same workloads as bench/pytorch/blocks.py; bench/compare.sh prints the ratios.
//!
//! cargo bench -p motionkit-core [-- FILTER]

use std::time::Instant;

use motionkit_core::backend::{Device, Tensor, cpu, scalar};
use motionkit_core::kernels as unfold;
use motionkit_core::nn::{
    Activation, Conv1d, Downsample1d, MapEncoderConfig, Mlp, MlpConfig, NormKind, TemporalResBlock,
    TemporalResBlockConfig,
};
use motionkit_core::rng::{NormalTensor, Rng};
use motionkit_core::train::{AdamConfig, GradientsParams, ModuleOptimizer};

fn bench(name: &str, warmup: usize, reps: usize, mut f: impl FnMut()) {
    let filter = std::env::args().skip(1).find(|a| !a.starts_with('-'));
    if let Some(fl) = filter
        && !name.contains(&fl)
    {
        return;
    }
    for _ in 0..warmup {
        f();
    }
    let mut t: Vec<f64> = (0..reps)
        .map(|_| {
            let s = Instant::now();
            f();
            s.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    t.sort_by(|a, b| a.total_cmp(b));
    println!(
        "bench {name:<32} median_ms={:>9.3} min_ms={:>9.3} max_ms={:>9.3} reps={reps}",
        t[t.len() / 2],
        t[0],
        t[t.len() - 1]
    );
}

fn mlp_step(dev: &Device) -> impl FnMut() {
    let mut model: Option<Mlp> =
        Some(MlpConfig::new(vec![512; 5]).with_activation(Activation::Relu).init(dev));
    let mut opt: ModuleOptimizer = AdamConfig::new().init();
    let mut rng = Rng::new(1);
    let x = rng.normal_tensor([256, 512], dev);
    let y = rng.normal_tensor([256, 512], dev);
    move || {
        let m = model.take().unwrap();
        let loss = (m.forward(x.clone()) - y.clone()).powi_scalar(2).mean();
        let g = GradientsParams::from_grads(loss.backward(), &m);
        model = Some(opt.step(1e-3, m, g));
        let _ = scalar(loss_probe(&model));
    }
}

fn loss_probe(m: &Option<Mlp>) -> Tensor<1> {
    // force execution of the update (reading one parameter) so that timings include it
    m.as_ref().unwrap().layers[0].weight.val().slice([0..1, 0..1]).reshape([1])
}

fn temporal_step(dev: &Device) -> impl FnMut() {
    let block: TemporalResBlock = TemporalResBlockConfig::new(64, 128, 128).init(dev);
    let down = Downsample1d::new(128, dev);
    let mut rng = Rng::new(2);
    let x = rng.normal_tensor([64, 64, 50], dev);
    let c = rng.normal_tensor([64, 128], dev);
    move || {
        let h = down.forward(block.forward(x.clone(), c.clone()));
        let loss = h.powi_scalar(2).mean();
        let g = loss.backward();
        let _ = scalar(block.conv1.weight.val().grad(&g).unwrap().slice([0..1, 0..1]).reshape([1]));
    }
}

/// One k=5 convolution 64 -> 128 over `[64, 64, 50]` (channel-major in, as in the temporal
/// blocks), forward and backward, with the unfolding as the custom op or as burn ops.
fn conv_step(dev: &Device, custom: bool) -> impl FnMut() {
    let conv = Conv1d::new(64, 128, 5, 1, dev);
    let mut rng = Rng::new(4);
    let x: Tensor<3> = rng.normal_tensor([64, 64, 50], dev).require_grad();
    move || {
        let xt = x.clone().swap_dims(1, 2);
        let unfolded = if custom {
            unfold::unfold_time(xt, 5, 1)
        } else {
            unfold::unfold_time_composite(xt, 5, 1)
        };
        let y = unfolded.matmul(conv.weight.val());
        let loss = y.powi_scalar(2).mean();
        let g = loss.backward();
        let _ = scalar(x.grad(&g).unwrap().slice([0..1, 0..1, 0..1]).reshape([1]));
    }
}

/// The same convolution as [`conv_step`] through `Conv1d` (one product over the windows read in
/// place, `kernels::conv1d_same`, with the bias).
fn conv_window_step(dev: &Device) -> impl FnMut() {
    let conv = Conv1d::new(64, 128, 5, 1, dev);
    let mut rng = Rng::new(4);
    let x: Tensor<3> = rng.normal_tensor([64, 64, 50], dev).require_grad();
    move || {
        let y = conv.forward_tc(x.clone().swap_dims(1, 2));
        let loss = y.powi_scalar(2).mean();
        let g = loss.backward();
        let _ = scalar(x.grad(&g).unwrap().slice([0..1, 0..1, 0..1]).reshape([1]));
    }
}

/// One plain matrix product `[m, k] x [k, n]` (no autodiff): the GEMM throughput under all rows.
fn matmul(dev: &Device, m: usize, k: usize, n: usize) -> impl FnMut() {
    let dev = dev.clone().without_autodiff();
    let mut rng = Rng::new(5);
    let a: Tensor<2> = rng.normal_tensor([m, k], &dev);
    let b: Tensor<2> = rng.normal_tensor([k, n], &dev);
    move || {
        let _ = scalar(a.clone().matmul(b.clone()).slice([0..1, 0..1]).reshape([1]));
    }
}

/// The TRACE small map CNN on 64 rasters of 64 x 64 (3x3 stride-2 convolutions 1 -> 16 -> 32
/// with GroupNorm + ReLU, a 1x1 convolution to 32 features), forward and backward.
fn map_encoder_step(dev: &Device) -> impl FnMut() {
    let encoder =
        MapEncoderConfig { in_channels: 1, channels: vec![16, 32], out_channels: 32, groups: 8 }
            .init(dev);
    let mut rng = Rng::new(6);
    let x: Tensor<4> = rng.normal_tensor([64, 1, 64, 64], dev);
    move || {
        let g = encoder.forward(x.clone()).powi_scalar(2).mean().backward();
        let w = encoder.convs[0].weight.val().grad(&g).unwrap();
        let _ = scalar(w.slice([0..1, 0..1, 0..1, 0..1]).reshape([1]));
    }
}

/// One 1072 -> 1024 layer at batch 16 (the rollout's widest), gradients of input and weight.
fn linear_b16_step(dev: &Device) -> impl FnMut() {
    let layer = burn::nn::LinearConfig::new(1072, 1024).init(dev);
    let mut rng = Rng::new(7);
    let x: Tensor<2> = rng.normal_tensor([16, 1072], dev).require_grad();
    move || {
        let y = motionkit_core::kernels::linear(&layer, x.clone());
        let g = y.powi_scalar(2).mean().backward();
        let _ = scalar(x.grad(&g).unwrap().slice([0..1, 0..1]).reshape([1]));
    }
}

/// The 90-step rollout; `rolled` opens the MLP once per rollout (`Mlp::rolled`: the weight
/// gradients deferred to one product over all steps).
fn rollout(dev: &Device, batch: usize, rolled: bool) -> impl FnMut() {
    let mlp = MlpConfig::new(vec![387, 1024, 1024, 512, 339])
        .with_norm(NormKind::Group { groups: 16 })
        .with_skip(48)
        .init(dev);
    let mut rng = Rng::new(3);
    let x0 = rng.normal_tensor([batch, 339], dev);
    let zs: Vec<Tensor<2>> = (0..90).map(|_| rng.normal_tensor([batch, 48], dev)).collect();
    move || {
        let mut x = x0.clone();
        let opened = mlp.rolled();
        for z in &zs {
            let inp = Tensor::cat(vec![x.clone(), z.clone()], 1);
            let step = if rolled {
                opened.forward_skip(inp, Some(z.clone()))
            } else {
                mlp.forward_skip(inp, Some(z.clone()))
            };
            x = x + step * 0.01;
        }
        let loss = x.powi_scalar(2).mean();
        let g = loss.backward();
        let _ =
            scalar(mlp.layers[0].weight.val().grad(&g).unwrap().slice([0..1, 0..1]).reshape([1]));
    }
}

fn main() {
    // the kernels' parallel loops split within the pool (backend::in_pool)
    motionkit_core::backend::in_pool(run_all)
}

fn run_all() {
    // MOTIONKIT_GLIBC_DEFAULTS=1 measures without the allocator tuning, for comparison.
    if std::env::var_os("MOTIONKIT_GLIBC_DEFAULTS").is_none() {
        motionkit_core::backend::tune_allocator();
    }
    // `cargo bench` passes --bench; ignore flags.
    let dev = cpu().autodiff();
    dev.seed(0);
    println!(
        "# motionkit-core benchmarks: burn flex backend, {} threads",
        motionkit_core::backend::threads()
    );
    bench("mlp4x512_b256_fwd_bwd_adam", 5, 30, mlp_step(&dev));
    bench("temporal_block_b64_64to128_L50", 3, 20, temporal_step(&dev));
    bench("conv1d_k5_b64_64to128_L50_unfold_custom", 3, 20, conv_step(&dev, true));
    bench("conv1d_k5_b64_64to128_L50_unfold_burn_ops", 3, 20, conv_step(&dev, false));
    bench("conv1d_k5_b64_64to128_L50_window", 3, 20, conv_window_step(&dev));
    for (m, k, n) in [(3200, 640, 128), (3200, 320, 128), (640, 3200, 128), (3200, 128, 640)] {
        bench(&format!("matmul_{m}x{k}x{n}"), 5, 50, matmul(&dev, m, k, n));
    }
    bench("map_encoder_b64_64px_fwd_bwd", 3, 20, map_encoder_step(&dev));
    bench("linear_b16_1072to1024_fwd_bwd", 5, 50, linear_b16_step(&dev));
    bench("rollout90_b1_fwd_bwd", 1, 5, rollout(&dev, 1, false));
    bench("rollout90_b16_fwd_bwd", 1, 5, rollout(&dev, 16, false));
    bench("rollout90_b1_fwd_bwd_rolled", 1, 5, rollout(&dev, 1, true));
    bench("rollout90_b16_fwd_bwd_rolled", 1, 5, rollout(&dev, 16, true));
}
