//! Training the traffic model (Eq. 4.3): reconstruction of posterior samples, annealed KL, and
//! vehicle and environment collision penalties on a prior sample. The reductions and the
//! scope of the penalties follow the reference's `TrafficModelLoss` (`StriveConfig::recon`,
//! `StriveConfig::training_collisions`); `bench/pytorch/strive_train_twin.py` trains the same
//! model in PyTorch on `strive export`'s tensors to check this training. Resume, validation,
//! `loss.csv` and checkpoints are the shared runner's ([`motionkit_core::train::runner`]).
//!
//! `OUT/` holds the model (`model.safetensors` + `config.toml`), `loss.csv` and `train/`
//! (`optim.bin` Adam state, `state.json` step, history and options) for `--resume`.

use std::path::Path;

use burn::module::Module;
use motionkit_core::backend::{Device, Tensor, scalar, tensor, with_seed};
use motionkit_core::dist::DiagGaussian;
use motionkit_core::progress::Progress;
use motionkit_core::rng::{NormalTensor, Rng};
use motionkit_core::train::runner::{Metric, Run, RunOptions, TrainReport, TrainTask};
use motionkit_data::traffic::{TrafficDataset, TrafficScene};

use crate::Result;
use crate::batch::{Batch, Inputs};
use crate::config::{
    CollisionGradient, FUTURE_STEPS, PAST_STEPS, ReconReduction, StriveConfig, TrainingCollisions,
};
use crate::evaluate::off_road;
use crate::losses::{collision_traj, env_loss, masked_mean, vehicle_loss};
use crate::model::{Decoded, TrafficModel};

/// The runner's options with the traffic model's defaults.
pub fn default_options() -> RunOptions {
    RunOptions {
        steps: 20_000,
        batch: 8,
        lr: 3e-4,
        lr_schedule: Default::default(),
        clip_norm: Some(5.0),
        seed: 0,
        val_every: 200,
        ckpt_every: 200,
        ema: None,
        max_seconds: 0.0,
    }
}

/// Loss parts of one batch.
#[derive(Clone, Copy, Debug, Default)]
pub struct LossParts {
    pub recon: f64,
    pub kl: f64,
    pub vehicle: f64,
    pub env: f64,
    /// The environment penalty of the posterior sample (`StriveConfig::w_env_posterior`).
    pub env_posterior: f64,
}

/// Reconstruction: unit-variance Gaussian NLL (without its constant) on (x/15, y/15, cos h,
/// sin h), reduced over time by `cfg.recon` (the reference's mean, or the older sum), mean over
/// vehicles.
pub fn recon_loss(dec: &Decoded, inp: &Inputs, cfg: &StriveConfig) -> Tensor<1> {
    let (b, n) = (inp.b, inp.n);
    let pred = dec.xycs();
    let t = pred.dims()[2];
    let dev = pred.device();
    let scale = tensor(
        vec![(1.0 / cfg.pos_scale) as f32, (1.0 / cfg.pos_scale) as f32, 1.0, 1.0],
        [1, 1, 1, 4],
        &dev,
    );
    let d = (pred - inp.future.clone().narrow(2, 0, t)) * scale;
    let per = d.powi_scalar(2).sum_dim(3).sum_dim(2).reshape([b, n]) * 0.5;
    let per = match cfg.recon {
        ReconReduction::StepMean => per / t as f64,
        ReconReduction::StepSum => per,
    };
    masked_mean(per, &inp.valid)
}

/// A weight that is 0 before `start` and rises linearly to 1 over `steps` steps (1 from
/// `start` on when `steps` is 0).
fn ramp(step: usize, start: usize, steps: usize) -> f64 {
    match step.checked_sub(start) {
        None => 0.0,
        Some(_) if steps == 0 => 1.0,
        Some(k) => (k as f64 / steps as f64).min(1.0),
    }
}

/// `[B, N]` 1 on each scene's ego vehicle (slot 0).
fn ego_mask(inp: &Inputs) -> Tensor<2> {
    let mut m = vec![0.0; inp.b * inp.n];
    for row in m.chunks_mut(inp.n) {
        row[0] = 1.0;
    }
    tensor(m, [inp.b, inp.n], &inp.valid.device()) * inp.valid.clone()
}

/// `[B, N]` 1 on each valid vehicle whose recorded future stays on the road (the exact test of
/// Table 4.5): the vehicles a reconstruction can be asked to keep on it.
fn recorded_on_road(batch: &Batch, inp: &Inputs) -> Tensor<2> {
    let mut m = vec![0.0; batch.b * batch.n];
    for b in 0..batch.b {
        for i in (0..batch.n).filter(|&i| batch.is_valid(b, i)) {
            m[b * batch.n + i] = !off_road(batch, &batch.future_states, b, i) as u8 as f32;
        }
    }
    tensor(m, [batch.b, batch.n], &inp.valid.device())
}

/// Vehicle and environment penalties of one prior sample, decoded.
fn prior_sample_penalties(
    model: &TrafficModel,
    cfg: &StriveConfig,
    batch: &Batch,
    inp: &Inputs,
    ctx: &Tensor<3>,
    prior: &DiagGaussian,
    rng: &mut Rng,
) -> (Tensor<1>, Tensor<1>) {
    let eps = rng.normal_tensor([inp.b * inp.n, cfg.latent], &inp.valid.device());
    let zp = match cfg.collision_gradient {
        CollisionGradient::PriorAndDecoder => prior.rsample(eps),
        CollisionGradient::DecoderOnly => prior.rsample(eps).detach(),
    };
    let dp = model.decode(ctx, zp, inp, cfg, batch.future);
    let (traj, env_vehicles) = match cfg.training_collisions {
        TrainingCollisions::Reference => (dp.xycs(), ego_mask(inp)),
        TrainingCollisions::AllVehiclesUpsampled => (collision_traj(&dp, inp), inp.valid.clone()),
    };
    let veh = vehicle_loss(&traj, inp, 0.0);
    let env = if cfg.env_loss {
        masked_mean(env_loss(&traj, inp, batch), &env_vehicles)
    } else {
        veh.zeros_like()
    };
    (veh, env)
}

/// The full training loss of a batch at `step`.
pub fn batch_loss(
    model: &TrafficModel,
    cfg: &StriveConfig,
    batch: &Batch,
    inp: &Inputs,
    rng: &mut Rng,
    step: usize,
) -> (Tensor<1>, LossParts) {
    let dev = inp.valid.device();
    let r = inp.b * inp.n;
    let ctx = model.context(inp);
    let q = model.posterior(&ctx, inp, cfg);
    let p = model.prior(&ctx, inp, cfg);
    let zq = q.rsample(rng.normal_tensor([r, cfg.latent], &dev));
    let dec = model.decode(&ctx, zq, inp, cfg, batch.future);
    let recon = recon_loss(&dec, inp, cfg);
    let kl = masked_mean(q.kl(&p).reshape([inp.b, inp.n]), &inp.valid);
    let collisions = ramp(step, cfg.collision_start, cfg.kl_anneal);
    let env_posterior = if cfg.w_env_posterior > 0.0 && collisions > 0.0 {
        masked_mean(env_loss(&dec.xycs(), inp, batch), &recorded_on_road(batch, inp))
    } else {
        recon.zeros_like()
    };
    let weighed = cfg.w_vehicle > 0.0 || (cfg.env_loss && cfg.w_env > 0.0);
    // a prior sample costs a second decoding: in training only when its penalties weigh
    // something; validation always measures them
    let (veh, env) = if (collisions > 0.0 && weighed) || step == VALIDATION_STEP {
        prior_sample_penalties(model, cfg, batch, inp, &ctx, &p, rng)
    } else {
        (recon.zeros_like(), recon.zeros_like())
    };
    let anneal = ramp(step, 0, cfg.kl_anneal);
    let total = recon.clone()
        + kl.clone() * (cfg.kl_weight * anneal)
        + veh.clone() * (cfg.w_vehicle * collisions)
        + env.clone() * (cfg.w_env * collisions)
        + env_posterior.clone() * (cfg.w_env_posterior * collisions);
    let parts = LossParts {
        recon: scalar(recon),
        kl: scalar(kl),
        vehicle: scalar(veh),
        env: scalar(env),
        env_posterior: scalar(env_posterior),
    };
    (total, parts)
}

/// The step `batch_loss` is given in validation: every weight at its full value.
const VALIDATION_STEP: usize = usize::MAX;

/// Validation scenes (the first of the val split).
const VALIDATION_SCENES: usize = 64;

struct TrafficTask<'a> {
    config: &'a StriveConfig,
    dataset: &'a TrafficDataset,
    scenes: &'a [TrafficScene],
    batch: usize,
    autodiff: Device,
    device: Device,
    validation: Vec<Batch>,
}

impl TrainTask for TrafficTask<'_> {
    type Model = TrafficModel;
    fn unit(&self) -> &'static str {
        "scenes"
    }
    fn batch_loss(&self, model: &TrafficModel, step: usize, rng: &mut Rng) -> Result<Tensor<1>> {
        let cfg = self.config;
        let picks: Vec<&TrafficScene> = (0..self.batch).map(|_| rng.pick(self.scenes)).collect();
        let batch = Batch::new(&picks, self.dataset, cfg)?;
        let inp = Inputs::new(&batch, cfg, &self.autodiff, Some((&mut *rng, cfg.input_noise)));
        Ok(batch_loss(model, cfg, &batch, &inp, rng, step).0)
    }
    fn validate(&self, model: &TrafficModel, _step: usize, rng: &mut Rng) -> Result<Vec<Metric>> {
        let cfg = self.config;
        let (mut total, mut parts) = (0.0, LossParts::default());
        let model = model.valid();
        for batch in &self.validation {
            let inp = Inputs::new(batch, cfg, &self.device, None);
            let (loss, p) = batch_loss(&model, cfg, batch, &inp, rng, VALIDATION_STEP);
            total += scalar(loss);
            parts.recon += p.recon;
            parts.kl += p.kl;
            parts.vehicle += p.vehicle;
            parts.env += p.env;
            parts.env_posterior += p.env_posterior;
        }
        let k = self.validation.len().max(1) as f64;
        let mut metrics = vec![
            Metric::new("val_loss", total / k),
            Metric::new("val_recon", parts.recon / k),
            Metric::new("val_kl", parts.kl / k),
            Metric::new("val_vehicle", parts.vehicle / k),
            Metric::new("val_env", parts.env / k),
        ];
        // a run with the term has the column from its first record on; runs without keep
        // the columns they always had
        if cfg.w_env_posterior > 0.0 {
            metrics.push(Metric::new("val_env_posterior", parts.env_posterior / k));
        }
        Ok(metrics)
    }
}

/// Check that every scene has the windows the traffic model is built for.
fn check_windows(data: &Path, scenes: &[TrafficScene]) -> Result<()> {
    match scenes.iter().find(|s| s.past != PAST_STEPS || s.future != FUTURE_STEPS) {
        None => Ok(()),
        Some(s) => Err(crate::Error::invalid(
            data.display(),
            format!(
                "scene `{}` has past/future {}/{}, the traffic model needs {PAST_STEPS}/{FUTURE_STEPS} (2 s past, 6 s future at 2 Hz)",
                s.id, s.past, s.future
            ),
        )),
    }
}

/// Train (or with `resume` continue) the traffic model on `data` into `out`.
pub fn train(
    data: &Path,
    cfg: StriveConfig,
    options: RunOptions,
    out: &Path,
    resume: bool,
    device: &Device,
    progress: &mut dyn Progress,
) -> Result<TrainReport<RunOptions>> {
    let run = Run::open(out, resume, options, vec![motionkit_base::assets::shown(data)])?;
    let cfg = run.saved_config()?.unwrap_or(cfg);
    let opts = run.options().clone();
    let ds = TrafficDataset::open(data)?;
    let train_scenes = ds.load_split("train")?;
    let val_scenes = ds.load_split("val")?;
    if train_scenes.is_empty() {
        return Err(crate::Error::invalid(
            ds.split_path("train").display(),
            "the train split has no scenes",
        ));
    }
    check_windows(data, &train_scenes)?;
    check_windows(data, &val_scenes)?;
    let val: Vec<&TrafficScene> = val_scenes.iter().take(VALIDATION_SCENES).collect();
    let validation =
        val.chunks(opts.batch.max(1)).map(|c| Batch::new(c, &ds, &cfg)).collect::<Result<_>>()?;
    let autodiff = device.clone().autodiff();
    let task = TrafficTask {
        config: &cfg,
        dataset: &ds,
        scenes: &train_scenes,
        batch: opts.batch,
        autodiff: autodiff.clone(),
        device: device.clone(),
        validation,
    };
    let model = with_seed(&autodiff, opts.seed, || cfg.init(&autodiff));
    run.train(&task, &cfg, model, progress)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::batch::SceneMaps;
    use crate::config::{Preset, StepMapConfig};
    use motionkit_core::backend::{cpu, to_vec};

    fn val_batch(cfg: &StriveConfig) -> (Batch, Inputs) {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../data/strive-sample");
        let ds = TrafficDataset::open(&dir).unwrap();
        let scenes = ds.load_split("val").unwrap();
        let picks: Vec<&TrafficScene> = scenes.iter().take(3).collect();
        let batch = Batch::new(&picks, &ds, cfg).unwrap();
        let inp = Inputs::new(&batch, cfg, &cpu(), None);
        (batch, inp)
    }

    #[test]
    fn the_step_mean_is_the_step_sum_over_the_future_steps() {
        let mut cfg = StriveConfig::preset(Preset::Tiny);
        assert_eq!(cfg.recon, ReconReduction::StepMean, "new runs follow the reference");
        let (batch, inp) = val_batch(&cfg);
        let model = with_seed(&cpu(), 1, || cfg.init(&cpu()));
        let ctx = model.context(&inp);
        let z = Tensor::<2>::zeros([inp.b * inp.n, cfg.latent], &cpu());
        let dec = model.decode(&ctx, z, &inp, &cfg, batch.future);
        let mean = scalar(recon_loss(&dec, &inp, &cfg));
        cfg.recon = ReconReduction::StepSum;
        let sum = scalar(recon_loss(&dec, &inp, &cfg));
        assert!(mean > 0.0);
        assert!((sum - mean * FUTURE_STEPS as f64).abs() < 1e-5 * sum, "{sum} vs {mean}");
    }

    #[test]
    fn the_step_map_patch_is_read_at_each_vehicles_pose_and_trains_with_the_decoder() {
        let mut cfg = StriveConfig::preset(Preset::Tiny);
        assert_eq!(cfg.step_map, None, "the presets read no step map");
        let m = StepMapConfig { rows: 3, cols: 5, ..StepMapConfig::standard() };
        cfg.step_map = Some(m.clone());
        let (batch, inp) = val_batch(&cfg);
        let host = |t: &Tensor<1>| to_vec(t.clone());
        let (x, y, h) = (host(&inp.init.x), host(&inp.init.y), host(&inp.init.h));
        let points = m.points();
        let patches = inp.maps.patches(&x, &y, &h, &points, false).values;
        let per = m.inputs();
        let mut nonzero = 0;
        for b in 0..inp.b {
            for i in 0..inp.n {
                let row = &patches[(b * inp.n + i) * per..(b * inp.n + i + 1) * per];
                if !batch.is_valid(b, i) {
                    assert!(row.iter().all(|v| *v == 0.0), "padding reads nothing");
                    continue;
                }
                // the vehicle's last past state in the map's frame, read directly
                let last = batch.to_world(b, &[batch.past_states[b][i][batch.past - 1]])[0];
                let mut direct = vec![0.0; per];
                let pose = motionkit_geometry::Se2::new(last[0], last[1], last[2]);
                batch.maps[b].raster.patch(pose, &points, &mut direct, None);
                for (a, d) in row.iter().zip(&direct) {
                    assert!((a - d).abs() < 1e-4, "scene {b} vehicle {i}: {a} vs {d}");
                }
                nonzero += row.iter().any(|v| *v > 0.0) as usize;
            }
        }
        assert!(nonzero > 0, "the vehicles stand on the road");
        assert!(inp.maps.patches(&x, &y, &h, &points, false).gradients.is_none());
        // the gradients are the reads' change as the vehicles move in the scene frame, away
        // from the lattice of pixel centres, where a bilinear read has a kink (SUMO's
        // positions have two decimals and can sit on it)
        let off_lattice = |v: &[f32], by: f32| v.iter().map(|a| a + by).collect::<Vec<f32>>();
        let (x, y) = (off_lattice(&x, 0.037), off_lattice(&y, 0.013));
        for (axis, shift) in [(0, [0.005f32, 0.0]), (1, [0.0, 0.005])] {
            let moved = |sign: f32| {
                let xs = off_lattice(&x, sign * shift[0]);
                let ys = off_lattice(&y, sign * shift[1]);
                inp.maps.patches(&xs, &ys, &h, &points, false).values
            };
            let (ahead, behind) = (moved(1.0), moved(-1.0));
            let read = inp.maps.patches(&x, &y, &h, &points, true);
            let gradients = read.gradients.expect("asked for");
            let change: f32 = ahead.iter().zip(&behind).map(|(a, b)| (a - b) / 2.0).sum();
            let slope: f32 = gradients.chunks(2).map(|g| g[axis] * 0.005).sum();
            assert!(change.abs() > 0.005, "axis {axis}: some reads are on an edge");
            assert!(
                (change - slope).abs() < 0.02 * change.abs(),
                "axis {axis}: {change} vs {slope}"
            );
        }
        // the decoder's loss reaches the patch encoder
        let dev = cpu().autodiff();
        let inp = Inputs::new(&batch, &cfg, &dev, None);
        let mut model = with_seed(&dev, 1, || cfg.init(&dev));
        // the control head starts at zero, which stops every gradient behind it
        model.dec_head =
            with_seed(&dev, 2, || burn::nn::LinearConfig::new(cfg.hidden, 2).init(&dev));
        let ctx = model.context(&inp);
        let z = Tensor::<2>::zeros([inp.b * inp.n, cfg.latent], &dev);
        let loss = recon_loss(&model.decode(&ctx, z, &inp, &cfg, batch.future), &inp, &cfg);
        let grads = loss.backward();
        let enc = model.step_map_enc.as_ref().unwrap();
        let g = enc.layers[0].weight.grad(&grads).expect("a gradient for the patch encoder");
        assert!(to_vec(g.abs().sum())[0] > 0.0);
        // and what the patch says changes the decoded future
        let decode = |maps: SceneMaps| {
            let inp = Inputs { maps, ..inp.clone() };
            to_vec(
                model
                    .decode(&ctx, Tensor::zeros([inp.b * inp.n, cfg.latent], &dev), &inp, &cfg, 4)
                    .states,
            )
        };
        let with_map = decode(inp.maps.clone());
        let mut blank = (*inp.maps.maps[0]).clone();
        blank.raster.data.iter_mut().for_each(|v| *v = 0);
        let mut maps = inp.maps.clone();
        let blank = std::sync::Arc::new(blank);
        maps.maps = (0..inp.b).map(|_| blank.clone()).collect();
        let without = decode(maps);
        assert!(with_map.iter().zip(&without).any(|(a, b)| (a - b).abs() > 1e-6));
        // the pose gradient's linearization adds nothing forward
        let mut linearized = cfg.clone();
        linearized.step_map.as_mut().unwrap().pose_gradient = true;
        let z = Tensor::zeros([inp.b * inp.n, cfg.latent], &dev);
        let states = to_vec(model.decode(&ctx, z, &inp, &linearized, 4).states);
        assert!(states.iter().zip(&with_map).all(|(a, b)| (a - b).abs() < 1e-5));
    }

    #[test]
    fn the_posterior_environment_term_weighs_on_road_vehicles_and_adds_to_the_loss() {
        let mut cfg = StriveConfig::preset(Preset::Tiny);
        let (mut batch, inp) = val_batch(&cfg);
        // vehicle 1 of scene 0 is recorded 40 m off to the side: the term leaves it out
        for s in batch.future_states[0][1].iter_mut() {
            s[1] += 40.0;
        }
        let mask = to_vec(recorded_on_road(&batch, &inp));
        assert_eq!(mask[1], 0.0);
        assert_eq!(mask[0], 1.0, "the ego's recorded future is on the road");
        let valid = to_vec(inp.valid.clone());
        assert!(mask.iter().zip(&valid).all(|(m, v)| *m <= *v), "padding is left out");
        // an untrained decoder drives straight on: some of its futures leave the road
        let model = with_seed(&cpu(), 1, || cfg.init(&cpu()));
        let step = 50;
        let loss = |cfg: &StriveConfig| {
            let mut rng = Rng::new(7);
            let (total, parts) = batch_loss(&model, cfg, &batch, &inp, &mut rng, step);
            (scalar(total), parts)
        };
        let (without, parts) = loss(&cfg);
        assert_eq!(parts.env_posterior, 0.0, "off by default");
        cfg.w_env_posterior = 2.0;
        let (with, parts) = loss(&cfg);
        assert!(parts.env_posterior > 0.0, "no partial off-road step in {} scenes", inp.b);
        let expected = without + 2.0 * parts.env_posterior;
        assert!((with - expected).abs() < 1e-5, "{with} vs {expected}");
    }

    #[test]
    fn the_reference_environment_term_is_the_egos_alone() {
        let cfg = StriveConfig::preset(Preset::Tiny);
        let (_, inp) = val_batch(&cfg);
        let m = to_vec(ego_mask(&inp));
        let valid = to_vec(inp.valid.clone());
        for b in 0..inp.b {
            let row = &m[b * inp.n..(b + 1) * inp.n];
            assert_eq!(row[0], 1.0, "scene {b}: the ego is slot 0");
            assert!(row[1..].iter().all(|v| *v == 0.0));
            assert!(valid[b * inp.n + 1] > 0.0, "scene {b} has other vehicles the term leaves out");
        }
    }

    #[test]
    fn collision_penalties_wait_for_their_start_and_then_ramp_up() {
        assert_eq!(ramp(1999, 2000, 2000), 0.0);
        assert_eq!(ramp(3000, 2000, 2000), 0.5);
        assert_eq!(ramp(9000, 2000, 2000), 1.0);
        assert_eq!(ramp(5, 0, 10), 0.5);
        assert_eq!(ramp(0, 0, 0), 1.0);
        assert_eq!(ramp(VALIDATION_STEP, 2000, 2000), 1.0, "validation weighs everything fully");
    }

    #[test]
    fn a_config_written_before_the_reference_losses_keeps_its_old_meaning() {
        let mut old = toml::Value::try_from(StriveConfig::preset(Preset::Small)).unwrap();
        let table = old.as_table_mut().unwrap();
        table.remove("recon");
        table.remove("training_collisions");
        table.remove("collision_start");
        table.remove("collision_gradient");
        table.remove("step_map");
        let cfg: StriveConfig = old.try_into().unwrap();
        assert_eq!(cfg.step_map, None, "the decoder of an older model reads no map patch");
        assert_eq!(cfg.collision_start, 0);
        assert_eq!(cfg.collision_gradient, CollisionGradient::PriorAndDecoder);
        assert_eq!(cfg.recon, ReconReduction::StepSum);
        assert_eq!(cfg.training_collisions, TrainingCollisions::AllVehiclesUpsampled);
    }
}
