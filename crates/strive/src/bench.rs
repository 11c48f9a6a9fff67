//! `motionkit strive bench`: the traffic model's training step (for the kernel ratio against
//! `bench/pytorch/strive_model.py`) and scenario-generation throughput, one scenario per batch
//! against many optimized together.

use std::time::Instant;

use motionkit_core::backend::Device;
use motionkit_core::progress::Silent;
use motionkit_core::rng::{NormalTensor, Rng};
use motionkit_data::traffic::TrafficDataset;

use crate::attack::{AttackConfig, Job, attack_batch};
use crate::batch::Batch;
use crate::batch::Inputs;
use crate::config::StriveConfig;
use crate::model::TrafficModel;

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// Median milliseconds of one forward+backward pass (context, posterior, 12-step decoder,
/// reconstruction and KL) on 8 scenes padded to 12 vehicles, as in the PyTorch twin.
pub fn model_step_ms(
    model: &TrafficModel,
    cfg: &StriveConfig,
    ds: &TrafficDataset,
    device: &Device,
    reps: usize,
) -> crate::Result<f64> {
    let dev = device.clone().autodiff();
    let scenes = ds.load_split("test")?;
    let mut picked: Vec<_> =
        scenes.iter().filter(|s| s.vehicles.len() >= cfg.max_agents).take(8).collect();
    if picked.len() < 8 {
        picked = scenes.iter().take(8).collect();
    }
    let batch = Batch::new(&picked, ds, cfg)?;
    let mut times = vec![];
    for r in 0..reps + 2 {
        let t = Instant::now();
        let inp = Inputs::new(&batch, cfg, &dev, None);
        let mut rng = Rng::new(r as u64);
        let ctx = model.context(&inp);
        let q = model.posterior(&ctx, &inp, cfg);
        let p = model.prior(&ctx, &inp, cfg);
        let z = q.rsample(rng.normal_tensor([batch.b * batch.n, cfg.latent], &dev));
        let d = model.decode(&ctx, z, &inp, cfg, batch.future);
        let loss = crate::train::recon_loss(&d, &inp, cfg)
            + crate::losses::masked_mean(q.kl(&p).reshape([batch.b, batch.n]), &inp.valid) * 0.004;
        let _ = loss.backward();
        if r >= 2 {
            times.push(t.elapsed().as_secs_f64() * 1e3);
        }
    }
    Ok(median(times))
}

/// Seconds per scenario when `scenes` scenes are optimized `batch` at a time.
pub fn attack_seconds(job: Job, scenes: usize, batch: usize) -> crate::Result<(f64, usize)> {
    let Job { attack_cfg, ds, .. } = job;
    let all = ds.load_split("test")?;
    // scenes that pass the feasibility test (so each does the full optimization)
    let picked = crate::generate::pick_scenes(&all, scenes, 1);
    let attack_cfg = AttackConfig { feasibility_radius: 1e6, ..attack_cfg.clone() };
    let t = Instant::now();
    let mut optimized = 0;
    for chunk in picked.chunks(batch) {
        let out = attack_batch(Job { attack_cfg: &attack_cfg, ..job }, chunk, 0, &mut Silent)?;
        optimized += out.scenarios.iter().filter(|s| s.status.optimized()).count();
    }
    Ok((t.elapsed().as_secs_f64() / picked.len() as f64, optimized))
}
