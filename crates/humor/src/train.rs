//! Training the CVAE through the shared runner: windows of `window + 1` frames drawn from the
//! train clips, rolled out step by step with scheduled sampling; losses of the reference
//! (reconstruction, annealed KL, body-model joints and consistency, contact BCE and contact
//! velocity).

use std::path::Path;

use burn::module::Module;
use burn::tensor::activation::sigmoid;
use motionkit_body::{BodyModel, BodyTensors, Pose};
use motionkit_core::backend::{Device, Tensor, scalar, tensor_f64, with_seed};
use motionkit_core::dist::DiagGaussian;
use motionkit_core::progress::Progress;
use motionkit_core::rng::NormalTensor;
use motionkit_core::rng::Rng;
use motionkit_core::train::runner::{Metric, Run, RunOptions, TrainReport, TrainTask};

use crate::data::clip::CONTACT_JOINTS;
use crate::data::{Clip, DatasetIndex, Split};
use crate::model::{Decoded, Humor, HumorConfig, RolledHumor};
use crate::state::{
    BODY_ROTATIONS, Frame, JOINT_COUNT, JOINTS, JOINTS_VEL, POSE, ROOT, STATE, TRANS, world_state,
};
use crate::{Error, Result};

/// Clips with their world states precomputed, and every window start.
pub struct Windows {
    states: Vec<Vec<Vec<f64>>>,
    contacts: Vec<Vec<[f64; 9]>>,
    betas: Vec<Vec<f64>>,
    starts: Vec<(usize, usize)>,
    len: usize,
}

impl Windows {
    /// Windows of `len` frames of `clips`; a clip shorter than `len` is an error naming it.
    pub fn new(clips: &[Clip], len: usize) -> Result<Windows> {
        if let Some(short) = clips.iter().find(|c| c.frames() < len) {
            return Err(Error::invalid(
                format!("clip '{}'", short.name),
                format!(
                    "{} frames, shorter than the {len} frames of a training window (remove it from dataset.json or train with a smaller window)",
                    short.frames()
                ),
            ));
        }
        let mut w =
            Windows { states: vec![], contacts: vec![], betas: vec![], starts: vec![], len };
        for (c, clip) in clips.iter().enumerate() {
            w.states.push((0..clip.frames()).map(|f| world_state(clip, f)).collect());
            w.contacts.push(clip.contacts.clone());
            w.betas.push(clip.betas.clone());
            for s in 0..(clip.frames() + 1).saturating_sub(len) {
                w.starts.push((c, s));
            }
        }
        Ok(w)
    }

    pub fn count(&self) -> usize {
        self.starts.len()
    }

    /// States `[window frames][N, 339]`, contacts `[frames][N, 9]` and betas `[N, S]` of the
    /// windows `picks`.
    fn batch(&self, picks: &[usize], device: &Device) -> WindowBatch {
        let n = picks.len();
        let s = self.betas[0].len();
        let at = |k: usize| picks.iter().map(move |&p| (self.starts[p].0, self.starts[p].1 + k));
        WindowBatch {
            states: (0..self.len)
                .map(|k| {
                    let v = at(k).flat_map(|(c, f)| self.states[c][f].iter().copied()).collect();
                    tensor_f64(v, [n, STATE], device)
                })
                .collect(),
            contacts: (0..self.len)
                .map(|k| {
                    let v = at(k).flat_map(|(c, f)| self.contacts[c][f].iter().copied()).collect();
                    tensor_f64(v, [n, 9], device)
                })
                .collect(),
            betas: tensor_f64(
                picks.iter().flat_map(|&p| self.betas[self.starts[p].0].iter().copied()).collect(),
                [n, s],
                device,
            ),
        }
    }
}

struct WindowBatch {
    states: Vec<Tensor<2>>,
    contacts: Vec<Tensor<2>>,
    betas: Tensor<2>,
}

/// The loss terms of a batch (means over the rolled-out steps).
#[derive(Clone, Debug, Default)]
pub struct LossParts {
    pub reconstruction: f64,
    pub kl: f64,
    pub body: f64,
    pub contacts: f64,
    pub contact_accuracy: f64,
}

/// Body-model joints `[N, 22, 3]` of canonical states (decoded rotations and translation).
pub fn body_joints(body: &BodyTensors, x: &Tensor<2>, betas: Tensor<2>) -> Tensor<3> {
    let n = x.dims()[0];
    let root = x.clone().narrow(1, ROOT, 9).reshape([n, 1, 3, 3]);
    let pose = x.clone().narrow(1, POSE, BODY_ROTATIONS * 9).reshape([n, BODY_ROTATIONS, 3, 3]);
    let rotations = body.expand_smpl22(Tensor::cat(vec![root, pose], 1));
    let k = body.kinematics(betas, &Pose { rotations, translation: x.clone().narrow(1, TRANS, 3) });
    body.smpl22_joints(k.joints)
}

fn mse(a: Tensor<2>, b: Tensor<2>) -> Tensor<1> {
    (a - b).powi_scalar(2).mean()
}

/// Reconstruction: the mean squared error of each state component, summed over components.
pub(crate) fn reconstruction(pred: &Tensor<2>, target: &Tensor<2>) -> Tensor<1> {
    const PARTS: [(usize, usize); 7] =
        [(0, 3), (3, 3), (6, 9), (15, 3), (18, 189), (207, 66), (273, 66)];
    PARTS
        .iter()
        .map(|&(at, len)| mse(pred.clone().narrow(1, at, len), target.clone().narrow(1, at, len)))
        .reduce(|a, b| a + b)
        .expect("parts")
}

/// What one rolled-out step contributes.
struct StepLoss {
    total: Tensor<1>,
    parts: LossParts,
}

/// The model, its config and the body model a loss is computed with.
#[derive(Clone, Copy)]
struct Parts<'a> {
    model: &'a Humor,
    cfg: &'a HumorConfig,
    body: &'a BodyTensors,
}

/// One transition in the canonical frame of its input, with its latent draw.
struct Transition<'a> {
    x_prev: Tensor<2>,
    x_next: Tensor<2>,
    contacts: Tensor<2>,
    betas: Tensor<2>,
    z: Tensor<2>,
    q: &'a DiagGaussian,
}

/// How a window is rolled out.
#[derive(Clone, Copy)]
struct RolloutMode {
    /// The optimizer step (for the KL annealing).
    step: usize,
    /// Chance that a step's input is the ground truth.
    gt_chance: f64,
    /// Sample the posterior (training) or take its mean (validation).
    sample: bool,
}

/// The loss of one transition (canonical frame of its input).
fn step_loss(
    with: Parts,
    model: &RolledHumor,
    t: Transition,
    kl_weight: f64,
) -> (StepLoss, Decoded) {
    let Parts { cfg, body, .. } = with;
    let Transition { x_prev, x_next, contacts, betas, z, q } = t;
    let w = &cfg.losses;
    let p = model.prior(x_prev.clone());
    let dec = model.decode(x_prev, z);
    let recon = reconstruction(&dec.state, &x_next);
    let kl = q.kl(&p).mean();
    let mut total = recon.clone() * w.reconstruction + kl.clone() * kl_weight;
    let n = x_next.dims()[0];
    let mut parts =
        LossParts { reconstruction: scalar(recon), kl: scalar(kl), ..Default::default() };
    if !cfg.ablations.no_body_loss {
        let joints = body_joints(body, &dec.state, betas).reshape([n, JOINT_COUNT * 3]);
        let body_term = mse(joints.clone(), x_next.clone().narrow(1, JOINTS, 66)) * w.body_joints
            + mse(joints, dec.state.clone().narrow(1, JOINTS, 66)) * w.consistency;
        parts.body = scalar(body_term.clone());
        total = total + body_term;
    }
    if let Some(logits) = &dec.contacts {
        // BCE with logits: max(l, 0) - l y + log(1 + exp(-|l|))
        let l = logits.clone();
        let bce = (l.clone().clamp_min(0.0) - l.clone() * contacts.clone()
            + (l.clone().abs().neg().exp() + 1.0).log())
        .mean();
        let idx: Vec<i64> = CONTACT_JOINTS.iter().map(|&j| j as i64).collect();
        let vel = dec
            .state
            .clone()
            .narrow(1, JOINTS_VEL, 66)
            .reshape([n, JOINT_COUNT, 3])
            .select(1, motionkit_core::backend::int_tensor(idx, [9], &l.device()));
        let speed2 = vel.powi_scalar(2).sum_dim(2).reshape([n, 9]);
        let contact_vel = (sigmoid(l.clone()) * speed2).mean();
        let predicted = l.detach().greater_elem(0.0).float();
        parts.contact_accuracy = scalar((predicted - contacts).abs().neg().add_scalar(1.0).mean());
        parts.contacts = scalar(bce.clone());
        total = total + bce * w.contact_bce + contact_vel * w.contact_velocity;
    }
    (StepLoss { total, parts }, dec)
}

/// Chance that a step's input is the ground truth at optimizer step `step`.
pub fn ground_truth_chance(cfg: &HumorConfig, step: usize) -> f64 {
    if step < cfg.ground_truth_until {
        1.0
    } else if step >= cfg.autoregressive_from {
        0.0
    } else {
        let f = (step - cfg.ground_truth_until) as f64
            / (cfg.autoregressive_from - cfg.ground_truth_until).max(1) as f64;
        1.0 - 0.9 * f
    }
}

/// Roll a batch of windows out; `gt_chance` per item and step, noise from `rng`.
fn window_loss(
    with: Parts,
    batch: &WindowBatch,
    mode: RolloutMode,
    rng: &mut Rng,
) -> (Tensor<1>, LossParts) {
    let Parts { model, cfg, .. } = with;
    let RolloutMode { step, gt_chance, sample } = mode;
    let device = batch.betas.device();
    let n = batch.betas.dims()[0];
    let kl_weight =
        cfg.losses.kl * (step as f64 / cfg.losses.kl_anneal_steps.max(1) as f64).min(1.0);
    let mut x_in = batch.states[0].clone();
    let mut total: Option<Tensor<1>> = None;
    let mut parts = LossParts::default();
    let steps = batch.states.len() - 1;
    let model = model.rolled();
    for k in 0..steps {
        let frame = Frame::of(&x_in);
        let prev = frame.to_canonical(x_in.clone());
        let next = frame.to_canonical(batch.states[k + 1].clone());
        let q = model.posterior(prev.clone(), next.clone());
        let z = if sample {
            q.rsample(rng.normal_tensor([n, cfg.latent], &device))
        } else {
            q.mean.clone()
        };
        let transition = Transition {
            x_prev: prev,
            x_next: next,
            contacts: batch.contacts[k + 1].clone(),
            betas: batch.betas.clone(),
            z,
            q: &q,
        };
        let (l, dec) = step_loss(with, &model, transition, kl_weight);
        total = Some(match total {
            None => l.total,
            Some(t) => t + l.total,
        });
        parts.reconstruction += l.parts.reconstruction / steps as f64;
        parts.kl += l.parts.kl / steps as f64;
        parts.body += l.parts.body / steps as f64;
        parts.contacts += l.parts.contacts / steps as f64;
        parts.contact_accuracy += l.parts.contact_accuracy / steps as f64;
        if k + 1 < steps {
            let predicted = frame.to_world(dec.state).detach();
            let keep: Vec<f64> =
                (0..n).map(|_| if rng.uniform(0.0, 1.0) < gt_chance { 1.0 } else { 0.0 }).collect();
            let keep = tensor_f64(keep, [n, 1], &device);
            x_in = batch.states[k + 1].clone() * keep.clone() + predicted * (keep.neg() + 1.0);
        }
    }
    (total.expect("at least one step") / steps as f64, parts)
}

/// The loss of fixed windows `picks` (training settings, fully autoregressive), for benches.
pub fn window_loss_for_bench(
    model: &Humor,
    cfg: &HumorConfig,
    body: &BodyTensors,
    windows: &Windows,
    picks: &[usize],
    rng: &mut Rng,
    device: &Device,
) -> Tensor<1> {
    let batch = windows.batch(picks, device);
    let mode = RolloutMode { step: cfg.autoregressive_from, gt_chance: 0.0, sample: true };
    window_loss(Parts { model, cfg, body }, &batch, mode, rng).0
}

/// Windows used for validation.
const VALIDATION_WINDOWS: usize = 64;

pub struct HumorTask<'a> {
    pub config: &'a HumorConfig,
    pub train: Windows,
    pub validation: Windows,
    pub batch: usize,
    pub body: BodyTensors,
    pub body_plain: BodyTensors,
    pub device: Device,
    pub autodiff: Device,
}

impl TrainTask for HumorTask<'_> {
    type Model = Humor;

    fn unit(&self) -> &'static str {
        "windows"
    }

    fn batch_loss(&self, model: &Humor, step: usize, rng: &mut Rng) -> Result<Tensor<1>> {
        let picks: Vec<usize> =
            (0..self.batch).map(|_| rng.int(0, self.train.count() as i64 - 1) as usize).collect();
        let batch = self.train.batch(&picks, &self.autodiff);
        let with = Parts { model, cfg: self.config, body: &self.body };
        let mode =
            RolloutMode { step, gt_chance: ground_truth_chance(self.config, step), sample: true };
        let (loss, _) = window_loss(with, &batch, mode, rng);
        Ok(loss)
    }

    fn validate(&self, model: &Humor, step: usize, rng: &mut Rng) -> Result<Vec<Metric>> {
        let model = model.valid();
        let count = self.validation.count().min(VALIDATION_WINDOWS);
        // evenly spread, fixed windows; fully autoregressive
        let picks: Vec<usize> =
            (0..count).map(|i| i * self.validation.count() / count.max(1)).collect();
        let mut total = 0.0;
        let mut parts = LossParts::default();
        let chunks: Vec<&[usize]> = picks.chunks(32).collect();
        for c in &chunks {
            let batch = self.validation.batch(c, &self.device);
            let with = Parts { model: &model, cfg: self.config, body: &self.body_plain };
            let mode = RolloutMode {
                step: step.max(self.config.losses.kl_anneal_steps),
                gt_chance: 0.0,
                sample: false,
            };
            let (loss, p) = window_loss(with, &batch, mode, rng);
            total += scalar(loss);
            parts.reconstruction += p.reconstruction;
            parts.kl += p.kl;
            parts.body += p.body;
            parts.contact_accuracy += p.contact_accuracy;
        }
        let k = chunks.len().max(1) as f64;
        Ok(vec![
            Metric::new("val_loss", total / k),
            Metric::new("val_recon", parts.reconstruction / k),
            Metric::new("val_kl", parts.kl / k),
            Metric::new("val_body", parts.body / k),
            Metric::new("val_contact_acc", parts.contact_accuracy / k),
        ])
    }
}

/// Train (or with `resume` continue) the prior on the dataset `data` into `out`.
#[allow(clippy::too_many_arguments)]
pub fn train(
    data: &Path,
    body_dir: &Path,
    cfg: HumorConfig,
    options: RunOptions,
    out: &Path,
    resume: bool,
    device: &Device,
    progress: &mut dyn Progress,
) -> Result<TrainReport<RunOptions>> {
    let run = Run::open(out, resume, options, vec![motionkit_base::assets::shown(data)])?;
    let cfg = run.saved_config()?.unwrap_or(cfg);
    let opts = run.options().clone();
    let index = DatasetIndex::read(data)?;
    let window = cfg.window + 1;
    let in_dataset = |e: Error| Error::invalid(data.display(), e);
    let train = Windows::new(&index.load(data, Split::Train)?, window).map_err(in_dataset)?;
    let validation = Windows::new(&index.load(data, Split::Val)?, window).map_err(in_dataset)?;
    if train.count() == 0 {
        return Err(Error::invalid(
            data.display(),
            format!("no train clip has the {window} frames a training window needs"),
        ));
    }
    if validation.count() == 0 {
        return Err(Error::invalid(
            data.display(),
            format!("no val clip has the {window} frames a validation window needs"),
        ));
    }
    let body_model = BodyModel::load(body_dir)?;
    let autodiff = device.clone().autodiff();
    let task = HumorTask {
        config: &cfg,
        train,
        validation,
        batch: opts.batch,
        body: BodyTensors::new(&body_model, &autodiff),
        body_plain: BodyTensors::new(&body_model, device),
        device: device.clone(),
        autodiff: autodiff.clone(),
    };
    let model = with_seed(&autodiff, opts.seed, || cfg.init(&autodiff));
    run.train(&task, &cfg, model, progress)
}

/// Load a trained prior.
pub fn load_model(dir: &Path, device: &Device) -> Result<(Humor, HumorConfig)> {
    let cfg: HumorConfig = motionkit_core::checkpoint::load_config(dir)?;
    let model = with_seed(device, 0, || cfg.init(device));
    Ok((motionkit_core::checkpoint::load_weights(dir, model)?, cfg))
}
