//! Training: TPointNet++ alone on T-NOCS regression (the reference's `--pretrain-tnocs`;
//! `L_c` = mean over points of the L1 distance between predicted and true T-NOCS), and the
//! full CaSPR model (`L_r + L_c`, [`caspr_loss`]). Both share the runner, the data and the
//! sampling of frames and points.

use std::path::Path;

use burn::module::Module;
use motionkit_base::Rng;
use motionkit_core::backend::{Device, Tensor, scalar, with_seed};
use motionkit_core::progress::Progress;
use motionkit_core::train::runner::{Metric, Run, RunOptions, TrainReport, TrainTask};
use motionkit_data::objects::Split;
use serde::{Deserialize, Serialize};

use crate::batch::{LabelledBatch, Pick, Sampling, Sequences};
use crate::cnf::Trace;
use crate::model::{Caspr, CasprConfig, cnf_targets};
use crate::tpointnet::{TPointNet, TPointNetConfig};
use crate::{Error, Result};

/// Training options: the runner's and the sampling of frames and points.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CasprTrainOptions {
    pub run: RunOptions,
    /// Frames per training sequence (the thesis: 5 of 10).
    pub frames: usize,
    /// Points per frame (the thesis: 1024).
    pub points: usize,
}

impl motionkit_core::train::runner::TrainOptions for CasprTrainOptions {
    fn run(&self) -> &RunOptions {
        &self.run
    }
    fn run_mut(&mut self) -> &mut RunOptions {
        &mut self.run
    }
}

/// The L1 T-NOCS loss `[1]` and its spatial and time errors (host numbers).
pub fn tnocs_loss(predicted: Tensor<3>, target: Tensor<3>) -> Tensor<1> {
    let [b, p, _] = predicted.dims();
    (predicted - target).abs().sum_dim(2).reshape([b * p]).mean()
}

/// Mean spatial (L2) and time (absolute) errors of a prediction, per the thesis.
pub fn tnocs_errors(predicted: &[f32], target: &[f32], width: usize) -> (f64, Option<f64>) {
    let points = target.len() / 4;
    let (mut spatial, mut time) = (0.0, 0.0);
    for i in 0..points {
        let p = &predicted[i * width..i * width + width];
        let t = &target[i * 4..i * 4 + 4];
        spatial += ((0..3).map(|k| (p[k] - t[k]).powi(2)).sum::<f32>() as f64).sqrt();
        if width == 4 {
            time += (p[3] - t[3]).abs() as f64;
        }
    }
    let n = points.max(1) as f64;
    (spatial / n, (width == 4).then_some(time / n))
}

/// Validation sequences evaluated at each validation.
const VALIDATION_ITEMS: usize = 16;

/// What both training tasks draw from: the data, the sampling and the devices.
pub struct TaskData {
    pub train: Sequences,
    pub validation: Sequences,
    /// Fixed validation items: evenly spread sequences, evenly spread frames.
    pub validation_picks: Vec<Pick>,
    pub batch: usize,
    pub sampling: Sampling,
    pub device: Device,
    pub autodiff: Device,
}

pub struct CanonTask<'a> {
    pub config: &'a TPointNetConfig,
    pub data: TaskData,
}

impl CanonTask<'_> {
    fn loss_of(
        &self,
        model: &TPointNet,
        batch: &LabelledBatch,
        device: &Device,
    ) -> (Tensor<1>, Tensor<3>) {
        let out = model.forward(&batch.input);
        let target = batch.targets(self.config.tnocs_width(), device);
        (tnocs_loss(out.tnocs.clone(), target), out.tnocs)
    }
}

impl TrainTask for CanonTask<'_> {
    type Model = TPointNet;

    fn unit(&self) -> &'static str {
        "sequences"
    }

    fn batch_loss(&self, model: &TPointNet, _step: usize, rng: &mut Rng) -> Result<Tensor<1>> {
        let batch = self.data.train.sample(self.data.batch, self.data.sampling, rng);
        Ok(self.loss_of(model, &batch, &self.data.autodiff).0)
    }

    fn validate(&self, model: &TPointNet, _step: usize, rng: &mut Rng) -> Result<Vec<Metric>> {
        let model = model.valid();
        let (mut loss, mut spatial, mut time, mut chunks) = (0.0, 0.0, 0.0, 0);
        for picks in self.data.validation_picks.chunks(self.data.batch.max(1)) {
            let batch = self.data.validation.assemble(picks, self.data.sampling.points, rng);
            let (l, predicted) = self.loss_of(&model, &batch, &self.data.device);
            let predicted = motionkit_core::backend::to_vec(predicted);
            let (s, t) = tnocs_errors(&predicted, &batch.tnocs, self.config.tnocs_width());
            loss += scalar(l);
            spatial += s;
            time += t.unwrap_or(0.0);
            chunks += 1;
        }
        let k = chunks.max(1) as f64;
        Ok(vec![
            Metric::new("val_loss", loss / k),
            Metric::new("val_spatial_err", spatial / k),
            Metric::new("val_time_err", time / k),
        ])
    }
}

/// Open the run in `out`, take its saved config (a resumed run's) or `config`, validate it, and
/// load the train and val sequences of `data` for the run's sampling.
pub(crate) fn open_run<C: motionkit_core::checkpoint::ModelConfig>(
    data: &Path,
    config: C,
    options: CasprTrainOptions,
    out: &Path,
    resume: bool,
    device: &Device,
) -> Result<(Run<CasprTrainOptions>, C, TaskData)> {
    let run = Run::open(out, resume, options, vec![motionkit_base::assets::shown(data)])?;
    let config: C = run.saved_config()?.unwrap_or(config);
    config.validate().map_err(|m| Error::invalid("model config", m))?;
    let opts = run.options().clone();
    let sampling = Sampling { frames: opts.frames, points: opts.points };
    let train = Sequences::load(data, Split::Train)?;
    let validation = Sequences::load(data, Split::Val)?;
    let at = data.display().to_string();
    train.check(sampling, &at)?;
    validation.check(sampling, &at)?;
    let count = validation.items.len().min(VALIDATION_ITEMS);
    let validation_picks = (0..count)
        .map(|i| {
            let s = i * validation.items.len() / count;
            let n = validation.items[s].frames;
            let frames =
                (0..sampling.frames).map(|k| k * (n - 1) / (sampling.frames - 1).max(1)).collect();
            Pick { sequence: s, frames }
        })
        .collect();
    let task = TaskData {
        train,
        validation,
        validation_picks,
        batch: opts.run.batch,
        sampling,
        device: device.clone(),
        autodiff: device.clone().autodiff(),
    };
    Ok((run, config, task))
}

/// Train (or with `resume` continue) TPointNet++ on the dataset `data` into `out`.
pub fn train_canonicalizer(
    data: &Path,
    config: TPointNetConfig,
    options: CasprTrainOptions,
    out: &Path,
    resume: bool,
    device: &Device,
    progress: &mut dyn Progress,
) -> Result<TrainReport<CasprTrainOptions>> {
    let (run, config, data) =
        open_run::<TPointNetConfig>(data, config, options, out, resume, device)?;
    let seed = run.options().run.seed;
    let model = with_seed(&data.autodiff, seed, || config.init(&data.autodiff));
    let task = CanonTask { config: &config, data };
    run.train(&task, &config, model, progress)
}

/// The full model's loss parts of a batch.
pub struct CasprLoss {
    pub total: Tensor<1>,
    pub nll_per_point: Tensor<1>,
    pub canonical: Tensor<3>,
}

/// `L = w_r * 1024 * mean NLL + w_c * mean |T-NOCS error|` of a labelled batch.
pub fn caspr_loss(
    model: &Caspr,
    sequences: &Sequences,
    batch: &LabelledBatch,
    rng: &mut Rng,
    device: &Device,
) -> Result<CasprLoss> {
    let config = &model.config;
    let encoded = model.encode(&batch.input);
    let codes = model.codes(&encoded, &batch.canonical_times(sequences))?;
    let (b, t, n) = (batch.input.batch, batch.input.frames, batch.input.points);
    let m = config.cnf_points.min(n);
    let nocs = batch.frame_nocs(m);
    let targets = cnf_targets(nocs, b * t, m, device);
    let noise = (config.cnf.trace == Trace::Hutchinson).then(|| {
        let e: Vec<f32> = (0..b * t * m * 3).map(|_| rng.normal() as f32).collect();
        motionkit_core::backend::tensor(e, [b * t, m, 3], device)
    });
    let nll = -model.cnf.log_likelihood(targets, codes, noise)?.log_p.reshape([b * t * m]).mean();
    let width = config.tpointnet.tnocs_width();
    let canonical = encoded.canonical.tnocs;
    let mut total = nll.clone() * (config.losses.reconstruction * 1024.0);
    if config.regress_tnocs {
        let l1 = tnocs_loss(canonical.clone(), batch.targets(width, device)) / width as f64;
        total = total + l1 * config.losses.canonical;
    }
    Ok(CasprLoss { total, nll_per_point: nll, canonical })
}

pub struct CasprTask<'a> {
    pub config: &'a CasprConfig,
    pub data: TaskData,
}

impl TrainTask for CasprTask<'_> {
    type Model = Caspr;

    fn unit(&self) -> &'static str {
        "sequences"
    }

    fn batch_loss(&self, model: &Caspr, _step: usize, rng: &mut Rng) -> Result<Tensor<1>> {
        let batch = self.data.train.sample(self.data.batch, self.data.sampling, rng);
        Ok(caspr_loss(model, &self.data.train, &batch, rng, &self.data.autodiff)?.total)
    }

    fn validate(&self, model: &Caspr, _step: usize, rng: &mut Rng) -> Result<Vec<Metric>> {
        let model = model.valid();
        let (mut loss, mut nll, mut spatial, mut time, mut chunks) = (0.0, 0.0, 0.0, 0.0, 0);
        for picks in self.data.validation_picks.chunks(self.data.batch.max(1)) {
            let batch = self.data.validation.assemble(picks, self.data.sampling.points, rng);
            let l = caspr_loss(&model, &self.data.validation, &batch, rng, &self.data.device)?;
            let predicted = motionkit_core::backend::to_vec(l.canonical);
            let (s, t) =
                tnocs_errors(&predicted, &batch.tnocs, self.config.tpointnet.tnocs_width());
            loss += scalar(l.total);
            nll += scalar(l.nll_per_point);
            spatial += s;
            time += t.unwrap_or(0.0);
            chunks += 1;
        }
        let k = chunks.max(1) as f64;
        Ok(vec![
            Metric::new("val_loss", loss / k),
            Metric::new("val_nll", nll / k),
            Metric::new("val_spatial_err", spatial / k),
            Metric::new("val_time_err", time / k),
        ])
    }
}

/// Train (or with `resume` continue) the full CaSPR model on `data` into `out`.
pub fn train_caspr(
    data: &Path,
    config: CasprConfig,
    options: CasprTrainOptions,
    out: &Path,
    resume: bool,
    device: &Device,
    progress: &mut dyn Progress,
) -> Result<TrainReport<CasprTrainOptions>> {
    let mut config = config;
    if motionkit_data::objects::DatasetIndex::read(data)?.deform.is_some() {
        // a deforming set has no canonical labels: the points are the shape (Table 3.4)
        config.regress_tnocs = false;
    }
    let (run, config, data) = open_run::<CasprConfig>(data, config, options, out, resume, device)?;
    let seed = run.options().run.seed;
    let model = with_seed(&data.autodiff, seed, || config.init(&data.autodiff));
    let task = CasprTask { config: &config, data };
    run.train(&task, &config, model, progress)
}
