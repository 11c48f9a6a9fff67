//! Training the traffic model (Eq. 4.3): reconstruction of posterior samples, annealed KL, and
//! vehicle and environment collision penalties on a prior sample.
//!
//! `OUT/` holds the model (`model.safetensors` + `config.toml`), `loss.csv` and `train/`
//! (`optim.bin` Adam state, `state.json` step, history and options) for `--resume`. Batches
//! are drawn with an RNG derived from (seed, step), so a resumed run continues exactly.

use std::path::{Path, PathBuf};
use std::time::Instant;

use burn::module::Module;
use motionkit_core::backend::{Device, Tensor, scalar, tensor, to_vec};
use motionkit_core::checkpoint;
use motionkit_core::progress::Progress;
use motionkit_core::rng::Rng;
use motionkit_core::train::{AdamConfig, StepOutcome, Stepper};
use motionkit_data::traffic::{TrafficDataset, TrafficScene};
use serde::{Deserialize, Serialize};

use crate::batch::Batch;
use crate::collision::{env_penalty, env_targets, upsample, vehicle_penalty};
use crate::model::{Decoded, Inputs, StriveConfig, TrafficModel};
use crate::{Result, StriveError};

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct TrainOpts {
    pub steps: usize,
    pub batch: usize,
    pub lr: f64,
    pub seed: u64,
    pub val_every: usize,
    pub max_seconds: f64,
}

impl Default for TrainOpts {
    fn default() -> Self {
        TrainOpts { steps: 20_000, batch: 8, lr: 3e-4, seed: 0, val_every: 200, max_seconds: 0.0 }
    }
}

#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct TrainState {
    pub step: usize,
    pub skipped: usize,
    pub seconds: f64,
    /// (step, train loss, val loss, val recon, val kl, val vehicle, val env)
    pub history: Vec<(usize, f64, f64, f64, f64, f64, f64)>,
    pub opts: Option<TrainOpts>,
    pub data: String,
}

/// Loss parts of one batch.
#[derive(Clone, Copy, Debug, Default)]
pub struct Parts {
    pub recon: f64,
    pub kl: f64,
    pub vehicle: f64,
    pub env: f64,
}

/// Collision inputs of decoded trajectories: `(x, y, cos, sin)` with the initial state
/// prepended, upsampled 3x.
pub fn collision_traj(dec: &Decoded, inp: &Inputs) -> Tensor<4> {
    let (b, n) = (inp.b, inp.n);
    let i = &inp.init;
    let init = Tensor::stack::<2>(vec![i.x.clone(), i.y.clone(), i.h.clone().cos(), i.h.clone().sin()], 1).reshape([b, n, 1, 4]);
    let full = Tensor::cat(vec![init, dec.xycs()], 2);
    let up = upsample(full, 3);
    // renormalize the interpolated heading vectors
    let dims = up.dims();
    let p = up.clone().narrow(3, 0, 2);
    let d = up.narrow(3, 2, 2);
    let norm = (d.clone().powi_scalar(2).sum_dim(3) + 1e-9).sqrt();
    let _ = dims;
    Tensor::cat(vec![p, d / norm], 3)
}

/// Mean over valid vehicles of a `[B, N]` (or `[B*N]`) quantity.
pub fn masked_mean(x: Tensor<2>, valid: &Tensor<2>) -> Tensor<1> {
    (x * valid.clone()).sum() / valid.clone().sum().clamp_min(1.0)
}

/// Vehicle-vehicle penalty among all valid pairs of decoded trajectories, mean over scenes.
pub fn vehicle_loss(traj: &Tensor<4>, inp: &Inputs, buffer: f64) -> Tensor<1> {
    let pos = traj.clone().narrow(3, 0, 2);
    let dir = traj.clone().narrow(3, 2, 2);
    let nv = inp.valid.clone().sum_dim(1).reshape([inp.b]);
    vehicle_penalty(pos, dir, inp.lw.clone(), inp.adj.clone(), nv, buffer).mean()
}

/// Environment penalty `[B, N]` of decoded trajectories (host collision points).
pub fn env_loss(traj: &Tensor<4>, inp: &Inputs, batch: &Batch) -> Tensor<2> {
    let [b, n, t, _] = traj.dims();
    let host = to_vec(traj.clone());
    let maps: Vec<&motionkit_data::roadnet::MapRaster> = batch.maps.iter().map(|m| &m.raster).collect();
    let tg = env_targets(&host, [b, n, t], &batch.frames, &maps, &batch.lw, &batch.valid);
    env_penalty(traj.clone().narrow(3, 0, 2), inp.lw.clone(), &tg, &traj.device())
}

/// Reconstruction: unit-variance Gaussian NLL on (x/15, y/15, cos h, sin h), summed over
/// time, mean over vehicles.
pub fn recon_loss(dec: &Decoded, inp: &Inputs, cfg: &StriveConfig) -> Tensor<1> {
    let (b, n) = (inp.b, inp.n);
    let pred = dec.xycs();
    let t = pred.dims()[2];
    let dev = pred.device();
    let scale = tensor(vec![(1.0 / cfg.pos_scale) as f32, (1.0 / cfg.pos_scale) as f32, 1.0, 1.0], [1, 1, 1, 4], &dev);
    let d = (pred - inp.future.clone().narrow(2, 0, t)) * scale;
    let per = d.powi_scalar(2).sum_dim(3).sum_dim(2).reshape([b, n]) * 0.5;
    masked_mean(per, &inp.valid)
}

/// The full training loss of a batch at `step`.
pub fn batch_loss(model: &TrafficModel, cfg: &StriveConfig, batch: &Batch, inp: &Inputs, rng: &mut Rng, step: usize) -> (Tensor<1>, Parts) {
    let dev = inp.valid.device();
    let r = inp.b * inp.n;
    let ctx = model.context(inp);
    let q = model.posterior(&ctx, inp, cfg);
    let p = model.prior(&ctx, inp, cfg);
    let zq = q.rsample(rng.normal_tensor([r, cfg.latent], &dev));
    let dec = model.decode(&ctx, zq, inp, cfg, batch.future);
    let recon = recon_loss(&dec, inp, cfg);
    let kl = masked_mean(q.kl(&p).reshape([inp.b, inp.n]), &inp.valid);
    let zp = p.rsample(rng.normal_tensor([r, cfg.latent], &dev));
    let dp = model.decode(&ctx, zp, inp, cfg, batch.future);
    let traj = collision_traj(&dp, inp);
    let veh = vehicle_loss(&traj, inp, 0.0);
    let env = if cfg.env_loss { masked_mean(env_loss(&traj, inp, batch), &inp.valid) } else { veh.zeros_like() };
    let anneal = if cfg.kl_anneal == 0 { 1.0 } else { (step as f64 / cfg.kl_anneal as f64).min(1.0) };
    let total = recon.clone() + kl.clone() * (cfg.kl_weight * anneal) + veh.clone() * cfg.w_vehicle + env.clone() * cfg.w_env;
    let parts = Parts { recon: scalar(recon), kl: scalar(kl), vehicle: scalar(veh), env: scalar(env) };
    (total, parts)
}

fn state_path(out: &Path) -> PathBuf {
    out.join("train").join("state.json")
}

pub struct TrainReport {
    pub state: TrainState,
    pub scenes_per_s: f64,
}

/// Train (or with `resume` continue) the traffic model on `data` into `out`.
pub fn train(data: &Path, cfg: StriveConfig, mut opts: TrainOpts, out: &Path, resume: bool, device: &Device, progress: &mut dyn Progress) -> Result<TrainReport> {
    let dev = device.clone().autodiff();
    let has = state_path(out).is_file();
    if has && !resume {
        return Err(StriveError::Usage(format!("{}: already holds a training run; pass --resume to continue it, or choose another --out", out.display())));
    }
    if resume && !has {
        return Err(StriveError::Usage(format!("{}: --resume given but there is no run to resume ({} is missing)", out.display(), state_path(out).display())));
    }
    let (mut state, cfg) = if resume {
        let sp = state_path(out);
        let st: TrainState = serde_json::from_str(&std::fs::read_to_string(&sp).map_err(|e| StriveError::io(&sp, e))?)
            .map_err(|e| StriveError::Usage(format!("{}: corrupt training state: {e}", sp.display())))?;
        let c: StriveConfig = checkpoint::load_config(out)?;
        if let Some(o) = &st.opts {
            let (steps, secs) = (opts.steps, opts.max_seconds);
            opts = o.clone();
            opts.steps = steps.max(o.steps);
            opts.max_seconds = secs;
        }
        (st, c)
    } else {
        (TrainState { data: data.display().to_string(), ..Default::default() }, cfg)
    };
    let ds = TrafficDataset::open(data)?;
    let train_scenes = ds.load_split("train")?;
    let val_scenes = ds.load_split("val")?;
    if train_scenes.is_empty() {
        return Err(StriveError::Usage(format!("{}: the train split has no scenes", ds.split_path("train").display())));
    }
    let check = |s: &TrafficScene| s.past == crate::model::PAST_STEPS && s.future == crate::model::FUTURE_STEPS;
    if let Some(s) = train_scenes.iter().chain(&val_scenes).find(|s| !check(s)) {
        return Err(StriveError::Usage(format!(
            "{}: scene `{}` has past/future {}/{}, the traffic model needs {}/{} (2 s past, 6 s future at 2 Hz)",
            data.display(),
            s.id,
            s.past,
            s.future,
            crate::model::PAST_STEPS,
            crate::model::FUTURE_STEPS
        )));
    }
    let model = motionkit_core::backend::with_seed(&dev, opts.seed, || cfg.init(&dev));
    let mut stepper;
    if resume {
        let m = checkpoint::load_weights(out, model)?;
        stepper = Stepper::new(m, AdamConfig::new().init(), opts.lr, Some(5.0));
        let ob = out.join("train").join("optim.bin");
        stepper.load_optim_bytes(std::fs::read(&ob).map_err(|e| StriveError::io(&ob, e))?, &ob.display().to_string())?;
    } else {
        stepper = Stepper::new(model, AdamConfig::new().init(), opts.lr, Some(5.0));
    }
    stepper.steps = state.step;
    stepper.skipped = state.skipped;
    state.opts = Some(opts.clone());
    // fixed validation batches
    let val: Vec<&TrafficScene> = val_scenes.iter().take(64).collect();
    let val_batches: Vec<Batch> = val.chunks(opts.batch).map(|c| Batch::new(c, &ds, &cfg)).collect::<motionkit_data::Result<_>>()?;
    let t0 = Instant::now();
    let secs_before = state.seconds;
    let start = state.step;
    let mut acc = (0.0, 0usize);
    progress.start("train", opts.steps as u64);
    progress.inc(state.step as u64);
    let save = |state: &mut TrainState, stepper: &Stepper<TrafficModel>, secs: f64| -> Result<()> {
        state.step = stepper.steps;
        state.skipped = stepper.skipped;
        state.seconds = secs;
        checkpoint::save(out, stepper.model(), &cfg)?;
        checkpoint::write_atomic(&out.join("train").join("optim.bin"), &stepper.optim_bytes()?)?;
        let mut csv = String::from("step,train_loss,val_loss,val_recon,val_kl,val_vehicle,val_env\n");
        for h in &state.history {
            csv.push_str(&format!("{},{:.6},{:.6},{:.6},{:.6},{:.6},{:.6}\n", h.0, h.1, h.2, h.3, h.4, h.5, h.6));
        }
        checkpoint::write_atomic(&out.join("loss.csv"), csv.as_bytes())?;
        checkpoint::write_atomic(&state_path(out), serde_json::to_string_pretty(state).expect("state serializes").as_bytes())?;
        Ok(())
    };
    while stepper.steps < opts.steps {
        let step = stepper.steps;
        // skipped (non-finite) batches advance the draw so the next attempt differs
        let mut rng = Rng::derive(opts.seed, 1_000_003 + (step + stepper.skipped) as u64);
        let idx: Vec<&TrafficScene> = (0..opts.batch).map(|_| &train_scenes[rng.int(0, train_scenes.len() as i64 - 1) as usize]).collect();
        let batch = Batch::new(&idx, &ds, &cfg)?;
        let inp = Inputs::new(&batch, &cfg, &dev, Some((&mut rng, cfg.input_noise)));
        let (loss, _) = batch_loss(stepper.model(), &cfg, &batch, &inp, &mut rng, step);
        if let StepOutcome::Stepped { loss, .. } = stepper.step(loss) {
            acc.0 += loss;
            acc.1 += 1;
        }
        if stepper.steps == step {
            if stepper.skipped > 100 + step / 10 {
                return Err(StriveError::Usage(format!("training diverged: {} batches had non-finite losses or gradients (try a smaller --lr)", stepper.skipped)));
            }
            continue;
        }
        progress.inc(1);
        let done = stepper.steps;
        let elapsed = t0.elapsed().as_secs_f64();
        if done % 10 == 0 {
            progress.message(&format!("loss {:.4}  {:.1} scenes/s", acc.0 / acc.1.max(1) as f64, (done - start) as f64 * opts.batch as f64 / elapsed.max(1e-9)));
        }
        let out_of_time = opts.max_seconds > 0.0 && elapsed > opts.max_seconds;
        if done % opts.val_every.max(1) == 0 || done == opts.steps || out_of_time {
            let mut vr = Rng::derive(opts.seed, 999);
            let (mut tot, mut pa, mut k) = (0.0, Parts::default(), 0.0);
            let m = stepper.model().valid();
            for vb in &val_batches {
                let vi = Inputs::new(vb, &cfg, device, None);
                let (l, p) = batch_loss(&m, &cfg, vb, &vi, &mut vr, usize::MAX);
                tot += scalar(l);
                pa.recon += p.recon;
                pa.kl += p.kl;
                pa.vehicle += p.vehicle;
                pa.env += p.env;
                k += 1.0;
            }
            let k: f64 = f64::max(k, 1.0);
            state.history.push((done, acc.0 / acc.1.max(1) as f64, tot / k, pa.recon / k, pa.kl / k, pa.vehicle / k, pa.env / k));
            acc = (0.0, 0);
            save(&mut state, &stepper, secs_before + elapsed)?;
        }
        if out_of_time {
            break;
        }
    }
    progress.finish();
    let el = t0.elapsed().as_secs_f64();
    state.step = stepper.steps;
    Ok(TrainReport { scenes_per_s: (stepper.steps - start) as f64 * opts.batch as f64 / el.max(1e-9), state })
}
