//! TRACE training: denoising loss on dynamics-rolled states and actions, classifier-free
//! dropout; the VAE baseline trains through the same path. Resume, EMA, validation, `loss.csv`
//! and checkpoints are the shared runner's ([`motionkit_core::train::runner`]).
//!
//! Checkpoint directory `OUT/`: `config.toml` + `model.safetensors` (EMA weights, used for
//! sampling), `loss.csv`, and `OUT/train/` (raw weights, Adam state, `state.json`).

use std::path::{Path, PathBuf};

use motionkit_core::backend::{Device, Tensor, scalar, with_seed};
use motionkit_core::checkpoint::ModelConfig;
use motionkit_core::diffusion::Schedule;
use motionkit_core::progress::Progress;
use motionkit_core::rng::{NormalTensor, Rng};
use motionkit_core::train::runner::{
    self, EmaOptions, Metric, Run, RunOptions, TrainReport, TrainTask,
};
use motionkit_data::{Dataset, Scene};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::config::{ContextDropout, FeatureConfig, Normalization, Preset, TraceConfig};
use crate::dynamics::unicycle_states;
use crate::features::{
    Cond, Sample, SampleRef, Target, collate, compute_normalization, extract, training_refs,
};
use crate::model::{TraceModel, norm_actions, norm_states, unnorm_actions};

/// Denoising loss: squared error of the dynamics-rolled (normalized) states and of the
/// normalized actions predicted from `x_k`, against ground truth.
pub fn loss(
    model: &TraceModel,
    cond: &Cond,
    target: &Target,
    cfg: &TraceConfig,
    sched: &Schedule,
    rng: &mut Rng,
) -> Tensor<1> {
    let features = &cfg.features;
    let dev = cond.cur.device();
    let b = cond.cur.dims()[0];
    let (ks, noise) = diffusion_draws(rng, b, features.horizon, sched, &dev);
    loss_at(model, (cond, target), cfg, sched, (&ks, noise))
}

/// [`loss`] at given diffusion steps `ks` and noise `[B, T, 2]`.
pub fn loss_at(
    model: &TraceModel,
    (cond, target): (&Cond, &Target),
    cfg: &TraceConfig,
    sched: &Schedule,
    (ks, noise): (&[usize], Tensor<3>),
) -> Tensor<1> {
    let features = &cfg.features;
    let x0 = norm_actions(target.actions.clone(), features);
    let xk = sched.q_sample(x0.clone(), ks, noise);
    let ctx = model.context(cond);
    let x0_hat = model.forward(xk, ks, &ctx, cfg);
    let wanted_states = norm_states(target.states.clone(), features);
    trajectory_loss(x0_hat, x0, wanted_states, cond, features)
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
    /// Training loss of a batch at optimizer step `step`.
    fn batch_loss(
        &self,
        cond: &Cond,
        target: &Target,
        cfg: &Self::Config,
        rng: &mut Rng,
        step: usize,
    ) -> Tensor<1>;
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
        Self { run, limit_scenes: None, init_from: None }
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
        Ok(vec![Metric::new(
            "val_loss",
            scalar(model.batch_loss(cond, target, self.config, rng, step)),
        )])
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
    preset: M::Config,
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
    let trained = match (saved, fine_tune) {
        (Some(c), _) => Some(c),
        (None, Some(dir)) => Some(motionkit_core::checkpoint::load_config::<M::Config>(dir)?),
        (None, None) => None,
    };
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
