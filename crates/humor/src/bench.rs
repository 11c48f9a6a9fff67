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

/// One timed fit of a window of noisy joints (4 cm, seeded): seconds per stage, in all, and
/// the mean joint error against the clip (cm).
#[derive(Clone, Debug)]
pub struct FitTiming {
    pub stage_seconds: Vec<f64>,
    pub seconds: f64,
    pub error_cm: f64,
    /// Mean error of the observations themselves (NaN where they are not 3D joints).
    pub observed_error_cm: f64,
}

pub fn fit_timing(
    priors: &crate::fit::Priors,
    body: &BodyModel,
    clip: &Clip,
    frames: usize,
    cfg: &crate::fit::FitConfig,
    device: &Device,
) -> Result<FitTiming> {
    use crate::fit::eval::{FitEvalConfig, Window, noisy_joints};
    let eval = FitEvalConfig::new(frames, 1, cfg.clone());
    let obs = noisy_joints(clip, &Window { clip: clip.name.clone(), start: 0 }, &eval);
    let started = Instant::now();
    let r =
        crate::fit::fit(&obs, priors, body, cfg, device, &mut motionkit_base::progress::Silent)?;
    let seconds = started.elapsed().as_secs_f64();
    let error = |joints: &[Vec<[f64; 3]>]| {
        let d: Vec<f64> = joints
            .iter()
            .flatten()
            .zip(clip.joints[..frames].iter().flatten())
            .map(|(a, b)| motionkit_geometry::rot3::norm(motionkit_geometry::rot3::sub(*a, *b)))
            .collect();
        100.0 * d.iter().sum::<f64>() / d.len() as f64
    };
    Ok(FitTiming {
        stage_seconds: r.stages.iter().map(|s| s.seconds).collect(),
        seconds,
        error_cm: error(&r.joints),
        observed_error_cm: error(&obs.points),
    })
}

/// One timed fit of a synthetic RGB (2D keypoints) or RGB-D window of `clip` (static camera,
/// occluder and rough floor as `humor eval-fit`'s, seed 0), with the reference's weights:
/// seconds per stage, in all, and the mean global joint error in the true world (cm).
pub fn rgb_fit_timing(
    priors: &crate::fit::Priors,
    body: &BodyModel,
    clip: &Clip,
    frames: usize,
    rgbd: bool,
    device: &Device,
) -> Result<FitTiming> {
    use crate::fit::{clouds, synth};
    let motion = crate::fit::motion_of_frames(clip, 0..frames, body);
    let keypoints = crate::fit::keypoints_of_motion(&motion, body, device);
    let truth = &clip.joints[..frames];
    let cfg = synth::SynthConfig::default();
    let id = format!("bench:{}", clip.name);
    let syn = synth::synthesize(&motion, &keypoints, truth, false, &cfg, (0, &id));
    let silent = &mut motionkit_base::progress::Silent;
    let started = Instant::now();
    let r = if rgbd {
        let sensor = clouds::DepthSensor::KINECT_LIKE;
        let c = synth::depth_clouds(&motion, body, &syn, &sensor, &cfg, (0, &id), device)?;
        let pair = Some((&syn.keypoints, &syn.camera));
        crate::fit::fit_clouds(
            &c,
            pair,
            priors,
            body,
            &crate::fit::config_clouds(),
            device,
            silent,
        )?
    } else {
        let fit_cfg = crate::fit::config_2d();
        crate::fit::fit_2d(&syn.keypoints, &syn.camera, priors, body, &fit_cfg, device, silent)?
    };
    let seconds = started.elapsed().as_secs_f64();
    let d: Vec<f64> = r
        .world_joints()
        .iter()
        .flatten()
        .zip(truth.iter().flatten())
        .map(|(a, b)| {
            let a = syn.rough_floor.to_floor(*a);
            motionkit_geometry::rot3::norm(motionkit_geometry::rot3::sub(a, *b))
        })
        .collect();
    Ok(FitTiming {
        stage_seconds: r.stages.iter().map(|s| s.seconds).collect(),
        seconds,
        error_cm: 100.0 * d.iter().sum::<f64>() / d.len() as f64,
        observed_error_cm: f64::NAN,
    })
}
