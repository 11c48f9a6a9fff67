//! TRACE training: denoising loss on dynamics-rolled states and actions, classifier-free
//! dropout; the VAE baseline trains through the same path. Resume, EMA, validation, `loss.csv`
//! and checkpoints are the shared runner's ([`motionkit_core::train::runner`]).
//!
//! Checkpoint directory `OUT/`: `config.toml` + `model.safetensors` (EMA weights, used for
//! sampling), `loss.csv`, and `OUT/train/` (raw weights, Adam state, `state.json`).

use std::path::{Path, PathBuf};

use motionkit_core::backend::{Device, Tensor, scalar, tensor, to_vec, with_seed};
use motionkit_core::checkpoint::ModelConfig;
use motionkit_core::diffusion::Schedule;
use motionkit_core::nn::map::bilinear_query;
use motionkit_core::progress::Progress;
use motionkit_core::rng::{NormalTensor, Rng};
use motionkit_core::train::runner::{
    self, EmaOptions, Metric, Run, RunOptions, TrainReport, TrainTask,
};
use motionkit_data::{Dataset, Scene};
use motionkit_geometry::{Grid, Raster};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::config::{ContextDropout, FeatureConfig, Normalization, Preset, TraceConfig};
use crate::dynamics::unicycle_states;
use crate::features::{
    Cond, Sample, SampleRef, Target, collate, compute_normalization, extract, training_refs,
};
use crate::model::{TraceModel, norm_actions, norm_states, unnorm_actions};

/// Training loss: squared error of the dynamics-rolled (normalized) states and of the
/// normalized actions predicted from `x_k`, against ground truth, plus the obstacle term when
/// the config weighs it; the diffusion steps and noise drawn from `rng`.
pub fn loss(
    model: &TraceModel,
    cond: &Cond,
    target: &Target,
    cfg: &TraceConfig,
    sched: &Schedule,
    rng: &mut Rng,
) -> Tensor<1> {
    drawn_loss_parts(model, (cond, target), cfg, sched, rng).total(cfg)
}

/// The terms of [`loss`], apart, at steps and noise drawn from `rng`.
fn drawn_loss_parts(
    model: &TraceModel,
    batch: (&Cond, &Target),
    cfg: &TraceConfig,
    sched: &Schedule,
    rng: &mut Rng,
) -> LossParts {
    let cur = &batch.0.cur;
    let (ks, noise) =
        diffusion_draws(rng, cur.dims()[0], cfg.features.horizon, sched, &cur.device());
    loss_parts(model, batch, cfg, sched, (&ks, noise))
}

/// [`loss`] at given diffusion steps `ks` and noise `[B, T, 2]`.
pub fn loss_at(
    model: &TraceModel,
    batch: (&Cond, &Target),
    cfg: &TraceConfig,
    sched: &Schedule,
    draws: (&[usize], Tensor<3>),
) -> Tensor<1> {
    loss_parts(model, batch, cfg, sched, draws).total(cfg)
}

/// The terms of TRACE's training loss on one batch.
pub struct LossParts {
    /// The reference's denoising loss ([`trajectory_loss`]).
    pub denoising: Tensor<1>,
    /// The unweighted obstacle term ([`obstacle_overlap`]), when the config weighs it.
    pub obstacle: Option<Tensor<1>>,
}

impl LossParts {
    pub fn total(self, cfg: &TraceConfig) -> Tensor<1> {
        match self.obstacle {
            Some(o) => self.denoising + o * cfg.loss.obstacle_weight,
            None => self.denoising,
        }
    }
}

/// The terms of [`loss_at`], apart.
pub fn loss_parts(
    model: &TraceModel,
    (cond, target): (&Cond, &Target),
    cfg: &TraceConfig,
    sched: &Schedule,
    (ks, noise): (&[usize], Tensor<3>),
) -> LossParts {
    let features = &cfg.features;
    let x0 = norm_actions(target.actions.clone(), features);
    let xk = sched.q_sample(x0.clone(), ks, noise);
    let ctx = model.context(cond);
    let x0_hat = model.forward(xk, ks, &ctx, cfg);
    let wanted_states = norm_states(target.states.clone(), features);
    let obstacle = (cfg.loss.obstacle_weight > 0.0)
        .then(|| obstacle_overlap(x0_hat.clone(), cond, target, features));
    LossParts { denoising: trajectory_loss(x0_hat, x0, wanted_states, cond, features), obstacle }
}

/// The obstacle term of [`crate::config::LossConfig`]: how far (m) the agent's disk, along the
/// states the normalized actions `predicted` `[B, T, 2]` roll out to, overlaps the obstacles of
/// its own map crop (the crop's signed distances, read bilinearly), summed over the steps of
/// the samples whose map the model saw and divided by `B * T`.
pub(crate) fn obstacle_overlap(
    predicted: Tensor<3>,
    cond: &Cond,
    target: &Target,
    features: &FeatureConfig,
) -> Tensor<1> {
    let [b, t, _] = predicted.dims();
    let dev = predicted.device();
    let (p, res) = (features.crop_px, features.crop_res);
    let half = p as f64 * res / 2.0;
    let crops = to_vec(cond.map.clone());
    let sdf: Vec<f32> = crops
        .par_chunks(p * p)
        .zip(&target.map_seen)
        .flat_map_iter(|(crop, &seen)| crop_clearance(crop, seen, p, res, half))
        .collect();
    let states = unicycle_states(cond.cur.clone(), unnorm_actions(predicted, features), features);
    // the crop's pixel centres are at x = (col + 0.5 - p/2) res, y = (p/2 - row - 0.5) res
    let u = states.clone().narrow(2, 0, 1) / half;
    let v = states.narrow(2, 1, 1).neg() / half;
    let distance = bilinear_query(tensor(sdf, [b, 1, p, p], &dev), Tensor::cat(vec![u, v], 2));
    let radius = tensor(target.radius.clone(), [b, 1, 1], &dev);
    (radius - distance).clamp_min(0.0).sum() / (b * t) as f64
}

/// Signed distance (m) to the obstacles of one occupancy crop (row-major, `p x p`, 1 where
/// blocked), capped at `far`; `far` everywhere when the model did not see the crop.
fn crop_clearance(crop: &[f32], seen: bool, p: usize, res: f64, far: f64) -> Vec<f32> {
    if !seen {
        return vec![far as f32; p * p];
    }
    let grid = Grid { origin: [0.0, 0.0], res, width: p, height: p };
    let raster = Raster { grid, data: crop.iter().map(|&v| u8::from(v > 0.75)).collect() };
    raster.signed_distance(1).into_iter().map(|d| d.min(far) as f32).collect()
}

/// The random part of [`loss`] for a batch of `b`: a diffusion step per sample and the noise
/// `[b, horizon, 2]`, drawn in this order from `rng` (the training twin's export replays it).
pub(crate) fn diffusion_draws(
    rng: &mut Rng,
    b: usize,
    horizon: usize,
    sched: &Schedule,
    dev: &Device,
) -> (Vec<usize>, Tensor<3>) {
    let ks: Vec<usize> = (0..b).map(|_| rng.int(0, sched.steps() as i64 - 1) as usize).collect();
    let noise = rng.normal_tensor([b, horizon, 2], dev);
    (ks, noise)
}

/// TRACE's loss of predicted normalized actions `[B, T, 2]` against `wanted` ones and their
/// normalized states `[B, T, 4]`: the mean squared error of the actions and of the states the
/// prediction rolls out to from `cond.cur` (6 numbers per step).
pub(crate) fn trajectory_loss(
    predicted: Tensor<3>,
    wanted: Tensor<3>,
    wanted_states: Tensor<3>,
    cond: &Cond,
    features: &FeatureConfig,
) -> Tensor<1> {
    let b = predicted.dims()[0];
    let states =
        unicycle_states(cond.cur.clone(), unnorm_actions(predicted.clone(), features), features);
    let ds = norm_states(states, features) - wanted_states;
    let da = predicted - wanted;
    (ds.powi_scalar(2).sum() + da.powi_scalar(2).sum()) / (b * features.horizon * 6) as f64
}

/// A model trainable on agent-centric samples: TRACE itself and the VAE baseline.
pub trait SampleModel: burn::module::Module + Sized {
    type Config: ModelConfig + Clone;
    fn features(cfg: &Self::Config) -> &FeatureConfig;
    fn dropout(cfg: &Self::Config) -> &ContextDropout;
    /// The config with the normalization measured on the training data.
    fn with_normalization(cfg: Self::Config, normalization: Normalization) -> Self::Config;
    fn init(cfg: &Self::Config, device: &Device) -> Self;
    /// The config with the obstacle term at `weight`; `Err` where the model has none.
    fn with_obstacle_weight(cfg: Self::Config, weight: f64) -> crate::Result<Self::Config>;
    /// Training loss of a batch at optimizer step `step`.
    fn batch_loss(
        &self,
        cond: &Cond,
        target: &Target,
        cfg: &Self::Config,
        rng: &mut Rng,
        step: usize,
    ) -> Tensor<1>;
    /// The validation rows of `loss.csv` for a batch: `val_loss`, the loss itself, by default.
    fn validation_metrics(
        &self,
        (cond, target): (&Cond, &Target),
        cfg: &Self::Config,
        rng: &mut Rng,
        step: usize,
    ) -> Vec<Metric> {
        vec![Metric::new("val_loss", scalar(self.batch_loss(cond, target, cfg, rng, step)))]
    }
}

impl SampleModel for TraceModel {
    type Config = TraceConfig;
    fn features(cfg: &TraceConfig) -> &FeatureConfig {
        &cfg.features
    }
    fn dropout(cfg: &TraceConfig) -> &ContextDropout {
        &cfg.dropout
    }
    fn with_normalization(mut cfg: TraceConfig, normalization: Normalization) -> TraceConfig {
        cfg.features.normalization = normalization;
        cfg
    }
    fn init(cfg: &TraceConfig, device: &Device) -> Self {
        TraceModel::new(cfg, device)
    }
    fn with_obstacle_weight(mut cfg: TraceConfig, weight: f64) -> crate::Result<TraceConfig> {
        cfg.loss.obstacle_weight = weight;
        cfg.validate().map_err(|e| crate::Error::invalid("--obstacle-weight", e))?;
        Ok(cfg)
    }
    fn batch_loss(
        &self,
        cond: &Cond,
        target: &Target,
        cfg: &TraceConfig,
        rng: &mut Rng,
        _step: usize,
    ) -> Tensor<1> {
        loss(self, cond, target, cfg, &Schedule::cosine_default(cfg.diffusion.steps), rng)
    }
    /// `val_loss`, and with an obstacle term also its parts, `val_denoising` (comparable with
    /// the runs without it) and `val_obstacle` (unweighted), from one draw of steps and noise.
    fn validation_metrics(
        &self,
        batch: (&Cond, &Target),
        cfg: &TraceConfig,
        rng: &mut Rng,
        _step: usize,
    ) -> Vec<Metric> {
        let sched = Schedule::cosine_default(cfg.diffusion.steps);
        let parts = drawn_loss_parts(self, batch, cfg, &sched, rng);
        let denoising = scalar(parts.denoising);
        let Some(obstacle) = parts.obstacle.map(scalar) else {
            return vec![Metric::new("val_loss", denoising)];
        };
        vec![
            Metric::new("val_loss", denoising + cfg.loss.obstacle_weight * obstacle),
            Metric::new("val_denoising", denoising),
            Metric::new("val_obstacle", obstacle),
        ]
    }
}

/// Training options: the runner's and how much data to load.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct TraceTrainOptions {
    pub run: RunOptions,
    /// Scenes per split to load (None = all).
    pub limit_scenes: Option<usize>,
    /// Fine-tuning: the checkpoint (as shown) whose config, normalization and weights the run
    /// starts from, instead of a fresh model.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub init_from: Option<String>,
    /// The weight of the obstacle term for this run, in place of its config's
    /// (`loss.obstacle_weight`): how a fine-tuning run adds the term to a trained model.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub obstacle_weight: Option<f64>,
}

impl runner::TrainOptions for TraceTrainOptions {
    fn run(&self) -> &RunOptions {
        &self.run
    }
    fn run_mut(&mut self) -> &mut RunOptions {
        &mut self.run
    }
}

impl TraceTrainOptions {
    pub fn for_preset(preset: Preset) -> Self {
        let run = match preset {
            Preset::Tiny => RunOptions {
                steps: 50,
                batch: 16,
                lr: 1e-3,
                lr_schedule: Default::default(),
                clip_norm: Some(10.0),
                seed: 0,
                val_every: 25,
                ckpt_every: 25,
                ema: Some(EmaOptions { decay: 0.9, start: 10, every: 1 }),
                max_seconds: 0.0,
            },
            Preset::Small | Preset::Paper => {
                let paper = preset == Preset::Paper;
                RunOptions {
                    steps: if paper { 100_000 } else { 20_000 },
                    batch: if paper { 400 } else { 64 },
                    lr: 2e-4,
                    lr_schedule: Default::default(),
                    clip_norm: Some(10.0),
                    seed: 0,
                    val_every: 250,
                    ckpt_every: 500,
                    ema: Some(EmaOptions {
                        decay: 0.995,
                        start: if paper { 2000 } else { 500 },
                        every: 10,
                    }),
                    max_seconds: 0.0,
                }
            }
        };
        Self { run, limit_scenes: None, init_from: None, obstacle_weight: None }
    }

    /// Fine-tuning a trained checkpoint on new data: 2000 steps at half the learning rate,
    /// the EMA averaging from the first step (the start is already a good model).
    pub fn fine_tune(mut self, from: &Path) -> Self {
        self.run.steps = 2000;
        self.run.lr *= 0.5;
        if let Some(ema) = self.run.ema.as_mut() {
            ema.start = 0;
        }
        self.init_from = Some(motionkit_base::assets::shown(from));
        self
    }
}

/// The train and val splits of every dataset directory.
pub struct TrainData {
    pub train: Vec<Scene>,
    pub val: Vec<Scene>,
}

/// Load the train and val splits of every dataset directory.
pub fn load_data(dirs: &[PathBuf], limit: Option<usize>) -> crate::Result<TrainData> {
    let mut data = TrainData { train: Vec::new(), val: Vec::new() };
    for d in dirs {
        data.train.extend(Dataset::load_split(d, "train", limit)?);
        data.val.extend(Dataset::load_split(d, "val", limit.map(|l| l.div_ceil(8)))?);
    }
    Ok(data)
}

fn batch_samples(scenes: &[Scene], refs: &[SampleRef], cfg: &FeatureConfig) -> Vec<Sample> {
    refs.par_iter().map(|r| extract(scenes, *r, cfg)).collect()
}

/// The samples of a training batch: `batch` uniform draws from `refs`.
pub(crate) fn draw_picks(refs: &[SampleRef], batch: usize, rng: &mut Rng) -> Vec<SampleRef> {
    rng.draws(refs, batch)
}

/// A training batch of `batch` samples drawn from `refs`, collated with classifier-free
/// context dropout.
pub(crate) fn draw_batch(
    scenes: &[Scene],
    refs: &[SampleRef],
    batch: usize,
    (features, dropout): (&FeatureConfig, &ContextDropout),
    device: &Device,
    rng: &mut Rng,
) -> (Cond, Target) {
    let picks = draw_picks(refs, batch, rng);
    let samples = batch_samples(scenes, &picks, features);
    let (cond, target) = collate(&samples, features, device, Some((rng, dropout)));
    (cond, target.expect("training samples have futures"))
}

/// The validation batch of a dataset's val split (fixed samples, no dropout); `Err` naming
/// the data when the split has no sample.
pub(crate) fn validation_batch(
    data: &[PathBuf],
    val: &[Scene],
    features: &FeatureConfig,
    device: &Device,
) -> crate::Result<(Cond, Target)> {
    let refs: Vec<SampleRef> =
        training_refs(val, features, 7).into_iter().take(VALIDATION_SAMPLES).collect();
    if refs.is_empty() {
        return Err(crate::Error::invalid(
            format!("{data:?}"),
            format!(
                "no validation samples: the val split needs tracks of at least {} frames",
                features.history + features.horizon
            ),
        ));
    }
    let (cond, target) = collate(&batch_samples(val, &refs, features), features, device, None);
    Ok((cond, target.expect("val samples have futures")))
}

/// Validation samples per run.
const VALIDATION_SAMPLES: usize = 256;
/// Samples the normalization is measured on.
const NORMALIZATION_SAMPLES: usize = 4096;

/// TRACE's (or the VAE's) part of a training run.
struct SampleTask<'a, M: SampleModel> {
    config: &'a M::Config,
    scenes: &'a [Scene],
    refs: Vec<SampleRef>,
    batch: usize,
    device: Device,
    validation: (Cond, Target),
}

impl<M: SampleModel> TrainTask for SampleTask<'_, M> {
    type Model = M;
    fn batch_loss(&self, model: &M, step: usize, rng: &mut Rng) -> crate::Result<Tensor<1>> {
        let (cond, target) = draw_batch(
            self.scenes,
            &self.refs,
            self.batch,
            (M::features(self.config), M::dropout(self.config)),
            &self.device,
            rng,
        );
        Ok(model.batch_loss(&cond, &target, self.config, rng, step))
    }
    fn validate(&self, model: &M, step: usize, rng: &mut Rng) -> crate::Result<Vec<Metric>> {
        let (cond, target) = &self.validation;
        Ok(model.validation_metrics((cond, target), self.config, rng, step))
    }
}

/// What a run trains on: its scenes, their samples, the config (the normalization measured on
/// the training data) and the validation batch.
pub(crate) struct Prepared<C> {
    pub scenes: TrainData,
    pub refs: Vec<SampleRef>,
    pub config: C,
    pub validation: (Cond, Target),
}

/// Load `data` and settle the config: `trained` (a resumed or fine-tuned run's) as it is, or
/// `preset` with the normalization measured on a seeded probe of the training samples.
pub(crate) fn prepare<M: SampleModel>(
    data: &[PathBuf],
    preset: M::Config,
    trained: Option<M::Config>,
    opts: &TraceTrainOptions,
    device: &Device,
) -> crate::Result<Prepared<M::Config>> {
    let scenes = load_data(data, opts.limit_scenes)?;
    let features = M::features(trained.as_ref().unwrap_or(&preset)).clone();
    let refs = training_refs(&scenes.train, &features, 1);
    if refs.is_empty() {
        return Err(crate::Error::invalid(
            format!("{data:?}"),
            format!(
                "no training samples: scenes need tracks of at least {} frames",
                features.history + features.horizon
            ),
        ));
    }
    let config = match trained {
        Some(c) => c,
        None => {
            let mut r = Rng::derive(opts.run.seed, 77);
            let probe = r.draws(&refs, NORMALIZATION_SAMPLES.min(refs.len()));
            M::with_normalization(
                preset,
                compute_normalization(&batch_samples(&scenes.train, &probe, &features)),
            )
        }
    };
    let validation = validation_batch(data, &scenes.val, M::features(&config), device)?;
    Ok(Prepared { scenes, refs, config, validation })
}

/// A fresh run's weights before its first step (on the autodiff `device` it trains on).
pub(crate) fn initial_model<M: SampleModel>(config: &M::Config, seed: u64, device: &Device) -> M {
    with_seed(device, seed, || M::init(config, device))
}

/// How a training run starts.
#[derive(Clone, Copy, Debug)]
pub enum Start<'a> {
    /// A fresh model of the preset, its normalization measured on the training data.
    New,
    /// Continue the run in `out`.
    Resume,
    /// Fine-tuning: the config, normalization and weights of this checkpoint (the preset is
    /// not used).
    FineTune(&'a Path),
}

/// Train (or continue) a model into checkpoint directory `out`, as `start` says; the config
/// (with its normalization) is stored beside the weights.
pub fn train<M: SampleModel>(
    data: &[PathBuf],
    mut preset: M::Config,
    options: TraceTrainOptions,
    out: &Path,
    start: Start,
    device: &Device,
    progress: &mut dyn Progress,
) -> crate::Result<TrainReport<TraceTrainOptions>> {
    let names = data.iter().map(|p| motionkit_base::assets::shown(p)).collect();
    let run = Run::open(out, matches!(start, Start::Resume), options, names)?;
    let opts = run.options().clone();
    // a run's config: the one it saved, or a fine-tuning checkpoint's (its normalization
    // included), or the preset's with the normalization measured below
    let saved: Option<M::Config> = run.saved_config()?;
    let fine_tune = match (&saved, start) {
        (None, Start::FineTune(dir)) => Some(dir),
        _ => None,
    };
    let resumed = saved.is_some();
    let mut trained = match (saved, fine_tune) {
        (Some(c), _) => Some(c),
        (None, Some(dir)) => Some(motionkit_core::checkpoint::load_config::<M::Config>(dir)?),
        (None, None) => None,
    };
    // a resumed run keeps the weight its saved config has
    if let (Some(w), false) = (opts.obstacle_weight, resumed) {
        match trained.take() {
            Some(c) => trained = Some(M::with_obstacle_weight(c, w)?),
            None => preset = M::with_obstacle_weight(preset, w)?,
        }
    }
    let Prepared { scenes, refs, config, validation } =
        prepare::<M>(data, preset, trained, &opts, device)?;
    let autodiff = device.clone().autodiff();
    let task = SampleTask::<M> {
        config: &config,
        scenes: &scenes.train,
        refs,
        batch: opts.run.batch,
        device: autodiff.clone(),
        validation,
    };
    let mut model = initial_model::<M>(&config, opts.run.seed, &autodiff);
    if let Some(dir) = fine_tune {
        model = motionkit_core::checkpoint::load_weights(dir, model)?;
    }
    run.train(&task, &config, model, progress)
}

#[cfg(test)]
mod tests {
    use motionkit_core::backend::{cpu, tensor};

    use super::*;

    /// Two samples walking along +x at `speed` from the crop centre, a block filling the tiny
    /// preset's 16 m crop from 3 m ahead (columns 11 on), and the actions that hold their speed.
    fn walkers_and_wall(speed: f32, seen: [bool; 2], dev: &Device) -> (Tensor<3>, Cond, Target) {
        let cfg = TraceConfig::tiny();
        let f = &cfg.features;
        let (p, t) = (f.crop_px, f.horizon);
        let crop: Vec<f32> = (0..p * p).map(|i| if i % p >= 11 { 1.0 } else { 0.0 }).collect();
        let cond = Cond {
            ego_hist: Tensor::zeros([2, f.history * 8], dev),
            neigh_hist: Tensor::zeros([2 * f.max_neighbors, f.history * 8], dev),
            neigh_mask: Tensor::zeros([2, f.max_neighbors], dev),
            map: tensor([crop.clone(), crop].concat(), [2, 1, p, p], dev),
            cur: tensor(vec![0.0, 0.0, speed, 0.0, 0.0, 0.0, speed, 0.0], [2, 4], dev),
        };
        let target = Target {
            states: Tensor::zeros([2, t, 4], dev),
            actions: Tensor::zeros([2, t, 2], dev),
            map_seen: seen.to_vec(),
            radius: vec![0.3; 2],
        };
        let hold = norm_actions(Tensor::zeros([2, t, 2], dev), f);
        (hold, cond, target)
    }

    #[test]
    fn the_obstacle_term_measures_overlap_with_the_seen_crop_and_slows_the_walker() {
        let dev = cpu().autodiff();
        let f = TraceConfig::tiny().features;
        let overlap = |speed, seen| {
            let (actions, cond, target) = walkers_and_wall(speed, seen, &dev);
            scalar(obstacle_overlap(actions, &cond, &target, &f))
        };
        // at 1 m/s the 5.2 s path runs into the block, whose face is at x = 3 m: the disk
        // overlaps it from x = 2.7 m to the end of the path
        let one = overlap(1.0, [true, false]);
        let both = overlap(1.0, [true, true]);
        assert!(one > 0.05, "a path through the wall overlaps it, found {one}");
        assert!((both - 2.0 * one).abs() < 1e-5, "each seen sample adds its own overlap");
        assert_eq!(overlap(1.0, [false, false]), 0.0, "an unseen crop costs nothing");
        assert_eq!(overlap(0.3, [true, true]), 0.0, "1.6 m of path stops short of the block");

        // the gradient asks the walker to brake: d overlap / d acceleration > 0 early on
        let (actions, cond, target) = walkers_and_wall(1.0, [true, true], &dev);
        let actions = actions.require_grad();
        let grads = obstacle_overlap(actions.clone(), &cond, &target, &f).backward();
        let g = to_vec(actions.grad(&grads).expect("the term depends on the actions"));
        assert!(g[0] > 0.0, "braking at the first step lowers the overlap, found {}", g[0]);
    }
}
