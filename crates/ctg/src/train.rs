//! CTG training: the denoising loss on normalized actions and on the states they roll out to
//! through the bicycle model, as TRACE's; resume, EMA, validation, `loss.csv` and checkpoints
//! are the shared runner's ([`motionkit_core::train::runner`]).

use std::path::{Path, PathBuf};
use std::sync::Arc;

use motionkit_core::backend::{Device, Tensor, scalar, with_seed};
use motionkit_core::diffusion::Schedule;
use motionkit_core::progress::Progress;
use motionkit_core::rng::{NormalTensor, Rng};
use motionkit_core::train::runner::{
    self, EmaOptions, Metric, Run, RunOptions, TrainReport, TrainTask,
};
use motionkit_data::traffic::{TrafficDataset, TrafficMap, TrafficScene};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::config::{CtgConfig, Preset};
use crate::features::{
    Cond, Sample, SampleRef, Target, collate, compute_normalization, extract, scene_refs,
};
use crate::model::{CtgModel, norm_actions, state_features, unnorm_actions};

/// Scenes with their maps, from one or more dataset directories.
pub struct Scenes {
    pub scenes: Vec<TrafficScene>,
    pub maps: Vec<Arc<TrafficMap>>,
}

impl Scenes {
    /// The `split` of every dataset directory in `dirs`, each scene with its map.
    pub fn load(dirs: &[PathBuf], split: &str) -> crate::Result<Scenes> {
        let mut out = Scenes { scenes: Vec::new(), maps: Vec::new() };
        for d in dirs {
            let ds = TrafficDataset::open(d)?;
            for s in ds.load_split(split)? {
                out.maps.push(ds.map(&s.map)?);
                out.scenes.push(s);
            }
        }
        Ok(out)
    }

    /// Check that every scene has the windows `cfg` expects.
    pub fn check_windows(&self, what: &str, cfg: &CtgConfig) -> crate::Result<()> {
        let f = &cfg.features;
        match self
            .scenes
            .iter()
            .find(|s| s.past < f.past || s.future < f.future || (s.dt - f.dt).abs() > 1e-9)
        {
            Some(s) => Err(crate::Error::invalid(
                what,
                format!(
                    "scene `{}` has dt {} s, past {}, future {}; the model expects dt {} s, past >= {}, future >= {}",
                    s.id, s.dt, s.past, s.future, f.dt, f.past, f.future
                ),
            )),
            None => Ok(()),
        }
    }

    pub fn samples(&self, refs: &[SampleRef], cfg: &CtgConfig) -> Vec<Sample> {
        refs.par_iter()
            .map(|r| extract(&self.scenes[r.scene], &self.maps[r.scene].raster, *r, &cfg.features))
            .collect()
    }
}

/// Denoising loss of a batch: mean squared error of the normalized actions and of the
/// normalized state features they roll out to (7 numbers per step).
pub fn loss(
    model: &CtgModel,
    cond: &Cond,
    target: &Target,
    cfg: &CtgConfig,
    rng: &mut Rng,
) -> Tensor<1> {
    let f = &cfg.features;
    let sched = Schedule::cosine_default(cfg.diffusion.steps);
    let dev = target.actions.device();
    let b = target.actions.dims()[0];
    let ks: Vec<usize> = (0..b).map(|_| rng.int(0, sched.steps() as i64 - 1) as usize).collect();
    let x0 = norm_actions(target.actions.clone(), &f.normalization);
    let noise = rng.normal_tensor([b, f.future, 2], &dev);
    let xk = sched.q_sample(x0.clone(), &ks, noise);
    let ctx = model.context(cond);
    let predicted = model.forward(xk, &ks, &ctx, cfg);
    let states = ctx.current.rollout(unnorm_actions(predicted.clone(), &f.normalization), f.dt);
    let ds = state_features(states, &f.normalization)
        - state_features(target.states.clone(), &f.normalization);
    let da = predicted - x0;
    (ds.powi_scalar(2).sum() + da.powi_scalar(2).sum()) / (b * f.future * 7) as f64
}

/// Training options: the runner's.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct CtgTrainOptions {
    pub run: RunOptions,
}

impl runner::TrainOptions for CtgTrainOptions {
    fn run(&self) -> &RunOptions {
        &self.run
    }
    fn run_mut(&mut self) -> &mut RunOptions {
        &mut self.run
    }
}

impl CtgTrainOptions {
    pub fn for_preset(preset: Preset) -> Self {
        let run = match preset {
            Preset::Tiny => RunOptions {
                steps: 40,
                batch: 16,
                lr: 1e-3,
                lr_schedule: Default::default(),
                clip_norm: Some(10.0),
                seed: 0,
                val_every: 20,
                ckpt_every: 20,
                ema: Some(EmaOptions { decay: 0.9, start: 10, every: 1 }),
                max_seconds: 0.0,
            },
            Preset::Small | Preset::Paper => RunOptions {
                steps: if preset == Preset::Paper { 100_000 } else { 8_000 },
                batch: if preset == Preset::Paper { 100 } else { 64 },
                lr: 2e-4,
                lr_schedule: Default::default(),
                clip_norm: Some(10.0),
                seed: 0,
                val_every: 250,
                ckpt_every: 500,
                ema: Some(EmaOptions { decay: 0.995, start: 500, every: 10 }),
                max_seconds: 0.0,
            },
        };
        CtgTrainOptions { run }
    }
}

const VALIDATION_SAMPLES: usize = 256;
const NORMALIZATION_SAMPLES: usize = 4096;

struct CtgTask<'a> {
    config: &'a CtgConfig,
    train: &'a Scenes,
    refs: Vec<SampleRef>,
    batch: usize,
    device: Device,
    validation: (Cond, Target),
}

impl TrainTask for CtgTask<'_> {
    type Model = CtgModel;
    fn batch_loss(
        &self,
        model: &CtgModel,
        _step: usize,
        rng: &mut Rng,
    ) -> crate::Result<Tensor<1>> {
        let picks = rng.draws(&self.refs, self.batch);
        let (cond, target) =
            collate(&self.train.samples(&picks, self.config), &self.config.features, &self.device);
        Ok(loss(model, &cond, &target.expect("training scenes hold the future"), self.config, rng))
    }
    fn validate(
        &self,
        model: &CtgModel,
        _step: usize,
        rng: &mut Rng,
    ) -> crate::Result<Vec<Metric>> {
        let (cond, target) = &self.validation;
        Ok(vec![Metric::new("val_loss", scalar(loss(model, cond, target, self.config, rng)))])
    }
}

/// Train (or, with `resume`, continue) CTG on the traffic datasets `data` into `out`. A new run
/// measures the normalization on the training data and stores it in the config.
pub fn train(
    data: &[PathBuf],
    preset: CtgConfig,
    options: CtgTrainOptions,
    out: &Path,
    resume: bool,
    device: &Device,
    progress: &mut dyn Progress,
) -> crate::Result<TrainReport<CtgTrainOptions>> {
    let names = data.iter().map(|p| motionkit_base::assets::shown(p)).collect();
    let run = Run::open(out, resume, options, names)?;
    let opts = run.options().clone();
    let saved: Option<CtgConfig> = run.saved_config()?;
    let what = format!("{data:?}");
    let train = Scenes::load(data, "train")?;
    let val = Scenes::load(data, "val")?;
    let refs = scene_refs(&train.scenes);
    if refs.is_empty() || val.scenes.is_empty() {
        return Err(crate::Error::invalid(
            &what,
            "no training or validation scenes (train.jsonl and val.jsonl must hold scenes)",
        ));
    }
    let config = match saved {
        Some(c) => c,
        None => {
            let mut r = Rng::derive(opts.run.seed, 77);
            let probe = r.draws(&refs, NORMALIZATION_SAMPLES.min(refs.len()));
            let mut c = preset;
            // the windows are the data's: its frame time, history and future
            let first = &train.scenes[0];
            (c.features.dt, c.features.past, c.features.future) =
                (first.dt, first.past, first.future);
            motionkit_core::checkpoint::ModelConfig::validate(&c).map_err(|m| {
                crate::Error::invalid(
                    &what,
                    format!("the data's windows do not suit the model: {m}"),
                )
            })?;
            c.features.normalization = compute_normalization(&train.samples(&probe, &c));
            c
        }
    };
    train.check_windows(&what, &config)?;
    val.check_windows(&what, &config)?;
    let autodiff = device.clone().autodiff();
    let val_refs: Vec<SampleRef> =
        scene_refs(&val.scenes).into_iter().step_by(3).take(VALIDATION_SAMPLES).collect();
    let (vc, vt) = collate(&val.samples(&val_refs, &config), &config.features, &autodiff);
    let task = CtgTask {
        config: &config,
        train: &train,
        refs,
        batch: opts.run.batch,
        device: autodiff.clone(),
        validation: (vc, vt.expect("validation scenes hold the future")),
    };
    let model = with_seed(&autodiff, opts.run.seed, || CtgModel::new(&config, &autodiff));
    run.train(&task, &config, model, progress)
}
