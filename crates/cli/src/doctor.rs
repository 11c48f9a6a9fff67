//! `motionkit doctor`: versions, backend, threads, and a tiny forward+backward+Adam step proving
//! the stack.

use std::time::Instant;

use motionkit_core::backend::{self, scalar, threads};
use motionkit_core::nn::{MlpConfig, NormKind, TemporalResBlockConfig};
use motionkit_core::rng::{NormalTensor, Rng};
use motionkit_core::train::{AdamConfig, StepOutcome, Stepper};

use crate::ui::Ctx;

pub fn run(ctx: &Ctx) -> anyhow::Result<()> {
    println!("motionkit {}", env!("CARGO_PKG_VERSION"));
    println!("tensor framework: burn 0.22.1");
    println!("backend: {}", ctx.kind.name());
    let avail: Vec<&str> = backend::BackendKind::available().iter().map(|k| k.name()).collect();
    println!("backends compiled in: {}", avail.join(", "));
    println!("cpu threads: {}", threads());
    println!("float dtype: {:?}", ctx.device.settings().float_dtype);
    // PACER's simulator: found, or where it was looked for (no download here).
    match motionkit_pacer::sim::locate() {
        Ok(mj) => println!("MuJoCo (pacer): {} at {}", mj.version(), mj.path().display()),
        Err(e) => println!("MuJoCo (pacer): {e}"),
    }

    let dev = ctx.device.clone().autodiff();
    let mut rng = Rng::new(ctx.seed);
    #[derive(burn::module::Module, Debug)]
    struct Tiny {
        block: motionkit_core::nn::TemporalResBlock,
        head: motionkit_core::nn::Mlp,
    }
    let model = backend::with_seed(&dev, ctx.seed, || Tiny {
        block: TemporalResBlockConfig::new(4, 16, 8).init(&dev),
        head: MlpConfig::new(vec![16 * 12, 32, 1]).with_norm(NormKind::Layer).init(&dev),
    });
    let x = rng.normal_tensor([8, 4, 12], &dev);
    let c = rng.normal_tensor([8, 8], &dev);
    let y = rng.normal_tensor([8, 1], &dev);
    let loss = |m: &Tiny| {
        (m.head.forward(m.block.forward(x.clone(), c.clone()).reshape([8, 16 * 12])) - y.clone())
            .powi_scalar(2)
            .mean()
    };
    let mut s = Stepper::new(model, AdamConfig::new().init(), 1e-2, Some(1.0));
    let first = scalar(loss(s.model()));
    let t = Instant::now();
    for _ in 0..20 {
        if s.step(loss(s.model())) == StepOutcome::Skipped {
            anyhow::bail!(
                "doctor: a training step produced a non-finite loss; the tensor backend is broken"
            );
        }
    }
    let dt = t.elapsed().as_secs_f64() / 20.0;
    let last = scalar(loss(s.model()));
    println!(
        "tiny U-Net block + MLP: loss {first:.4} -> {last:.4} after 20 Adam steps ({:.2} ms/step)",
        dt * 1e3
    );
    if last.partial_cmp(&first) != Some(std::cmp::Ordering::Less) {
        anyhow::bail!(
            "doctor: 20 Adam steps did not lower the loss ({first} -> {last}); gradients are wrong"
        );
    }
    println!("ok");
    Ok(())
}
