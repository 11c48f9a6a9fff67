//! TRACE training: denoising loss on dynamics-rolled states and actions, classifier-free dropout, EMA, validation, checkpoints and exact resume.
//!
//! Checkpoint directory `OUT/`: `config.toml` + `model.safetensors` (EMA weights, used for
//! sampling) and `OUT/train/` (`model.safetensors` raw weights, `optim.bin` Adam state,
//! `state.json` step and loss history). `OUT/loss.csv` holds the curves.

use std::path::{Path, PathBuf};
use std::time::Instant;

use motionkit_core::backend::{Device, Tensor, scalar};
use motionkit_core::checkpoint;
use motionkit_core::diffusion::Schedule;
use motionkit_core::progress::Progress;
use motionkit_core::rng::Rng;
use motionkit_core::train::{AdamConfig, Ema, StepOutcome, Stepper};
use motionkit_data::{Dataset, Scene};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::config::TraceConfig;
use crate::dynamics::rollout;
use crate::features::{Cond, Sample, SampleRef, Target, collate, compute_norm, extract, training_refs};
use crate::model::{TraceModel, norm_actions, norm_states, unnorm_actions};

/// Denoising loss: squared error of the dynamics-rolled (normalized) states and of the
/// normalized actions predicted from `x_k`, against ground truth.
pub fn loss(model: &TraceModel, cond: &Cond, target: &Target, cfg: &TraceConfig, sched: &Schedule, rng: &mut Rng) -> Tensor<1> {
    let dev = cond.cur.device();
    let b = cond.cur.dims()[0];
    let ks: Vec<usize> = (0..b).map(|_| rng.int(0, sched.steps() as i64 - 1) as usize).collect();
    let x0 = norm_actions(target.actions.clone(), cfg);
    let noise = rng.normal_tensor([b, cfg.horizon, 2], &dev);
    let xk = sched.q_sample(x0.clone(), &ks, noise);
    let ctx = model.context(cond);
    let x0_hat = model.forward(xk, &ks, &ctx, cfg);
    let states = rollout(cond.cur.clone(), unnorm_actions(x0_hat.clone(), cfg), cfg);
    let ds = norm_states(states, cfg) - norm_states(target.states.clone(), cfg);
    let da = x0_hat - x0;
    (ds.powi_scalar(2).sum() + da.powi_scalar(2).sum()) / (b * cfg.horizon * 6) as f64
}

/// A model trainable by [`train`]: TRACE itself and the VAE baseline.
pub trait TrainModel: burn::module::Module + Sized {
    type Config: Clone + Serialize + serde::de::DeserializeOwned;
    fn features(cfg: &Self::Config) -> &TraceConfig;
    fn features_mut(cfg: &mut Self::Config) -> &mut TraceConfig;
    fn init(cfg: &Self::Config, device: &Device) -> Self;
    /// Training loss of a batch at optimizer step `step`.
    fn batch_loss(&self, cond: &Cond, target: &Target, cfg: &Self::Config, rng: &mut Rng, step: usize) -> Tensor<1>;
}

impl TrainModel for TraceModel {
    type Config = TraceConfig;
    fn features(cfg: &TraceConfig) -> &TraceConfig {
        cfg
    }
    fn features_mut(cfg: &mut TraceConfig) -> &mut TraceConfig {
        cfg
    }
    fn init(cfg: &TraceConfig, device: &Device) -> Self {
        TraceModel::new(cfg, device)
    }
    fn batch_loss(&self, cond: &Cond, target: &Target, cfg: &TraceConfig, rng: &mut Rng, _step: usize) -> Tensor<1> {
        loss(self, cond, target, cfg, &Schedule::cosine_default(cfg.steps), rng)
    }
}

/// Training options (not part of the model config).
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct TrainOpts {
    pub steps: usize,
    pub batch: usize,
    pub lr: f64,
    pub ema_decay: f64,
    pub ema_start: usize,
    pub ema_every: usize,
    pub val_every: usize,
    pub ckpt_every: usize,
    pub seed: u64,
    /// Stop after this many seconds (a checkpoint is written first); 0 = no limit.
    pub max_seconds: f64,
    /// Scenes per split to load (None = all).
    pub limit_scenes: Option<usize>,
}

impl TrainOpts {
    pub fn for_preset(preset: &str) -> Self {
        let paper = preset == "paper";
        if preset == "tiny" {
            return Self { steps: 50, batch: 16, lr: 1e-3, ema_decay: 0.9, ema_start: 10, ema_every: 1, val_every: 25, ckpt_every: 25, seed: 0, max_seconds: 0.0, limit_scenes: None };
        }
        Self {
            steps: if paper { 100_000 } else { 20_000 },
            batch: if paper { 400 } else { 64 },
            lr: 2e-4,
            ema_decay: 0.995,
            ema_start: if paper { 2000 } else { 500 },
            ema_every: 10,
            val_every: 250,
            ckpt_every: 500,
            seed: 0,
            max_seconds: 0.0,
            limit_scenes: None,
        }
    }
}

#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct TrainState {
    pub step: usize,
    pub skipped: usize,
    pub seconds: f64,
    /// (step, mean train loss since the last record, val loss)
    pub history: Vec<(usize, f64, Option<f64>)>,
    pub opts: Option<TrainOpts>,
    pub data: Vec<String>,
}

/// Result of a training run.
pub struct TrainReport {
    pub state: TrainState,
    pub out: PathBuf,
    pub samples_per_s: f64,
}

/// Load the train and val splits of every dataset directory.
pub fn load_data(dirs: &[PathBuf], limit: Option<usize>) -> crate::Result<(Vec<Scene>, Vec<Scene>)> {
    let mut train = Vec::new();
    let mut val = Vec::new();
    for d in dirs {
        train.extend(Dataset::load_split(d, "train", limit)?);
        val.extend(Dataset::load_split(d, "val", limit.map(|l| l.div_ceil(8)))?);
    }
    Ok((train, val))
}

fn batch_samples(scenes: &[Scene], refs: &[SampleRef], cfg: &TraceConfig) -> Vec<Sample> {
    refs.par_iter().map(|r| extract(scenes, *r, cfg)).collect()
}

fn state_path(out: &Path) -> PathBuf {
    out.join("train").join("state.json")
}

/// Train (or, with `resume`, continue) a model into checkpoint directory `out`.
pub fn train<M: TrainModel>(
    data: &[PathBuf],
    preset: M::Config,
    mut opts: TrainOpts,
    out: &Path,
    resume: bool,
    device: &Device,
    progress: &mut dyn Progress,
) -> crate::Result<TrainReport> {
    let dev = device.clone().autodiff();
    let has_ckpt = state_path(out).is_file();
    if has_ckpt && !resume {
        return Err(crate::TraceError::Usage(format!(
            "{}: already holds a training checkpoint; pass --resume to continue it, or choose another --out",
            out.display()
        )));
    }
    if resume && !has_ckpt {
        return Err(crate::TraceError::Usage(format!("{}: --resume given but there is no checkpoint to resume (train/state.json)", out.display())));
    }
    let (mut state, cfg) = if resume {
        let st: TrainState = serde_json::from_str(&std::fs::read_to_string(state_path(out)).map_err(|e| crate::TraceError::io(state_path(out), e))?)
            .map_err(|e| crate::TraceError::Usage(format!("{}: corrupt training state: {e}", state_path(out).display())))?;
        let cfg: M::Config = checkpoint::load_config(out)?;
        if let Some(o) = &st.opts {
            let steps = opts.steps;
            let max_seconds = opts.max_seconds;
            opts = o.clone();
            opts.steps = steps.max(o.steps);
            opts.max_seconds = max_seconds;
        }
        (st, cfg)
    } else {
        (TrainState::default(), preset)
    };
    let (train_scenes, val_scenes) = load_data(data, opts.limit_scenes)?;
    let fcfg = M::features(&cfg).clone();
    let refs = training_refs(&train_scenes, &fcfg, 1);
    let val_refs: Vec<SampleRef> = training_refs(&val_scenes, &fcfg, 7).into_iter().take(256).collect();
    if refs.is_empty() {
        return Err(crate::TraceError::Usage(format!(
            "no training samples in {:?}: scenes need tracks of at least {} frames",
            data,
            fcfg.history + fcfg.horizon
        )));
    }
    let mut cfg = cfg;
    if !resume {
        let mut r = Rng::derive(opts.seed, 77);
        let probe: Vec<SampleRef> = (0..4096.min(refs.len())).map(|_| refs[r.int(0, refs.len() as i64 - 1) as usize]).collect();
        M::features_mut(&mut cfg).norm = compute_norm(&batch_samples(&train_scenes, &probe, &fcfg));
        state.data = data.iter().map(|p| p.display().to_string()).collect();
    }
    let fcfg = M::features(&cfg).clone();
    let mut model = motionkit_core::backend::with_seed(&dev, opts.seed, || M::init(&cfg, &dev));
    // the average copies the weights until `ema_start` steps, then decays
    let mut ema = Ema::new(&model, opts.ema_decay, opts.ema_start / opts.ema_every.max(1));
    let mut stepper;
    if resume {
        model = checkpoint::load_weights(&out.join("train"), model)?;
        ema.model = checkpoint::load_weights(out, ema.model)?;
        ema.updates = state.step / opts.ema_every.max(1);
        stepper = Stepper::new(model, AdamConfig::new().init(), opts.lr, Some(10.0));
        let ob = out.join("train").join("optim.bin");
        stepper.load_optim_bytes(std::fs::read(&ob).map_err(|e| crate::TraceError::io(ob.clone(), e))?, &ob.display().to_string())?;
    } else {
        stepper = Stepper::new(model, AdamConfig::new().init(), opts.lr, Some(10.0));
    }
    stepper.steps = state.step;
    stepper.skipped = state.skipped;
    opts.steps = opts.steps.max(state.step);
    state.opts = Some(opts.clone());
    let (val_cond, val_target) = {
        let s = batch_samples(&val_scenes, &val_refs, &fcfg);
        let (c, t) = collate(&s, &fcfg, device, None);
        (c, t)
    };
    let t0 = Instant::now();
    let seconds_before = state.seconds;
    let start_step = state.step;
    let mut acc = (0.0, 0usize);
    progress.start("train", opts.steps as u64);
    progress.inc(state.step as u64);
    let save = |state: &mut TrainState, stepper: &Stepper<M>, ema: &Ema<M>, secs: f64| -> crate::Result<()> {
        state.step = stepper.steps;
        state.skipped = stepper.skipped;
        state.seconds = secs;
        checkpoint::save(&out.join("train"), stepper.model(), &cfg)?;
        checkpoint::write_atomic(&out.join("train").join("optim.bin"), &stepper.optim_bytes()?)?;
        checkpoint::save(out, &ema.model, &cfg)?;
        let mut csv = String::from("step,train_loss,val_loss\n");
        for (s, l, v) in &state.history {
            csv.push_str(&format!("{s},{l:.6},{}\n", v.map(|v| format!("{v:.6}")).unwrap_or_default()));
        }
        checkpoint::write_atomic(&out.join("loss.csv"), csv.as_bytes())?;
        checkpoint::write_atomic(&state_path(out), serde_json::to_string_pretty(state).expect("state serializes").as_bytes())?;
        Ok(())
    };
    while stepper.steps < opts.steps {
        let step = stepper.steps;
        let mut rng = Rng::derive(opts.seed, 1_000_003 + step as u64);
        let idx: Vec<SampleRef> = (0..opts.batch).map(|_| refs[rng.int(0, refs.len() as i64 - 1) as usize]).collect();
        let samples = batch_samples(&train_scenes, &idx, &fcfg);
        let (cond, target) = collate(&samples, &fcfg, &dev, Some(&mut rng));
        let l = stepper.model().batch_loss(&cond, &target.expect("training samples have futures"), &cfg, &mut rng, step);
        if let StepOutcome::Stepped { loss, .. } = stepper.step(l) {
            acc.0 += loss;
            acc.1 += 1;
        }
        let done = stepper.steps;
        if done % opts.ema_every.max(1) == 0 {
            ema.update(stepper.model());
        }
        progress.inc(1);
        let elapsed = t0.elapsed().as_secs_f64();
        let rate = (done - start_step) as f64 * opts.batch as f64 / elapsed.max(1e-9);
        if done % 10 == 0 {
            progress.message(&format!("loss {:.4}  {:.0} samples/s", acc.0 / acc.1.max(1) as f64, rate));
        }
        let out_of_time = opts.max_seconds > 0.0 && elapsed > opts.max_seconds;
        let val_due = done % opts.val_every.max(1) == 0 || done == opts.steps || out_of_time;
        if val_due {
            let vt = val_target.as_ref().expect("val samples have futures");
            let mut vr = Rng::derive(opts.seed, 999);
            let v = scalar(ema.model.batch_loss(&val_cond, vt, &cfg, &mut vr, done));
            state.history.push((done, acc.0 / acc.1.max(1) as f64, Some(v)));
            acc = (0.0, 0);
        }
        if done % opts.ckpt_every.max(1) == 0 || done == opts.steps || out_of_time {
            save(&mut state, &stepper, &ema, seconds_before + elapsed)?;
        }
        if out_of_time {
            break;
        }
    }
    progress.finish();
    let elapsed = t0.elapsed().as_secs_f64();
    let sps = (stepper.steps - start_step) as f64 * opts.batch as f64 / elapsed.max(1e-9);
    state.step = stepper.steps;
    Ok(TrainReport { state, out: out.to_path_buf(), samples_per_s: sps })
}

