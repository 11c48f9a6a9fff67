//! `motionkit humor bench`: a training step (10-step window rolled out with every loss,
//! forward and backward) and a 90-step sampling rollout at batch 1 and 50, for the ratio
//! against the PyTorch twin `bench/pytorch/humor_cvae.py` (same sizes, same work).

use std::time::Instant;

use motionkit_body::{BodyModel, BodyTensors};
use motionkit_core::backend::{Device, scalar, tensor_f64, with_seed};
use motionkit_core::rng::Rng;

use crate::Result;
use crate::data::Clip;
use crate::model::HumorConfig;
use crate::sample::{Feedback, rollout};
use crate::state::clip_states;
use crate::train::{Windows, window_loss_for_bench};

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// Median milliseconds of one training step's forward and backward pass on `batch` windows.
pub fn train_step_ms(
    cfg: &HumorConfig,
    body: &BodyModel,
    clips: &[Clip],
    batch: usize,
    reps: usize,
    device: &Device,
) -> Result<f64> {
    let ad = device.clone().autodiff();
    let model = with_seed(&ad, 0, || cfg.init(&ad));
    let tensors = BodyTensors::new(body, &ad);
    let windows = Windows::new(clips, cfg.window + 1)?;
    let picks: Vec<usize> = (0..batch).map(|i| i * windows.count() / batch).collect();
    let mut times = Vec::new();
    for r in 0..reps + 1 {
        let t = Instant::now();
        let loss = window_loss_for_bench(
            &model,
            cfg,
            &tensors,
            &windows,
            &picks,
            &mut Rng::new(r as u64),
            &ad,
        );
        let _ = loss.clone().backward();
        let _ = scalar(loss);
        if r > 0 {
            times.push(t.elapsed().as_secs_f64() * 1e3);
        }
    }
    Ok(median(times))
}

/// Median milliseconds of a `steps`-step rollout of `batch` samples (no gradients).
pub fn rollout_ms(
    cfg: &HumorConfig,
    body: &BodyModel,
    clip: &Clip,
    batch: usize,
    steps: usize,
    reps: usize,
    device: &Device,
) -> Result<f64> {
    let model = with_seed(device, 0, || cfg.init(device));
    let tensors = BodyTensors::new(body, device);
    let start = clip_states(clip, 0, 1, device).repeat_dim(0, batch);
    let betas = tensor_f64(
        clip.betas.iter().cycle().take(batch * clip.betas.len()).copied().collect(),
        [batch, clip.betas.len()],
        device,
    );
    let mut times = Vec::new();
    for r in 0..reps + 1 {
        let t = Instant::now();
        let out = rollout(
            &model,
            &tensors,
            start.clone(),
            betas.clone(),
            steps,
            Feedback::Decoded,
            &mut Rng::new(r as u64),
        );
        let _ = scalar(out.states.last().expect("states").clone().sum());
        if r > 0 {
            times.push(t.elapsed().as_secs_f64() * 1e3);
        }
    }
    Ok(median(times))
}
