//! The PointFlow-style baseline of thesis Table 3.2: a deterministic autoencoder of a *single,
//! already canonical* partial point cloud (a PointNet encoder, max-pooled, to a shape code,
//! and a conditional CNF decoder trained on the likelihood of the frame's points). It has no
//! notion of time: a frame at canonical time `t` between two observed frames is decoded from
//! the linear interpolation of their codes (clamped to the first and last outside them).
//!
//! Shapes: canonical frames `[F, N, 3]` (NOCS), codes `[F, latent]`.

use burn::module::Module;
use burn::nn::{Linear, LinearConfig};
use burn::tensor::activation::relu;
use motionkit_base::Rng;
use motionkit_core::backend::{Device, Tensor, scalar, tensor, to_vec, with_seed};
use motionkit_core::checkpoint::ModelConfig;
use motionkit_core::preset::Preset;
use motionkit_core::train::runner::{Metric, TrainReport, TrainTask};
use serde::{Deserialize, Serialize};

use crate::batch::LabelledBatch;
use crate::cnf::{Cnf, CnfConfig, Trace};
use crate::model::{CasprConfig, cnf_targets};
use crate::reconstruct::{Draw, Reconstruction, per_time_draws};
use crate::train::{CasprTrainOptions, TaskData, open_run};
use crate::{Error, Result};

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PointFlowConfig {
    pub preset: Preset,
    /// Widths of the shared per-point MLP (PointFlow: 128, 128, 256, 512).
    pub encoder: Vec<usize>,
    /// Width of the shape code (CaSPR's latent width, for a like-for-like decoder).
    pub latent: usize,
    /// The decoder: CaSPR's CNF of the same preset, conditioned on the shape code.
    pub cnf: CnfConfig,
    /// Points per frame the likelihood is trained on.
    pub cnf_points: usize,
}

impl PointFlowConfig {
    pub fn preset(preset: Preset) -> PointFlowConfig {
        let caspr = CasprConfig::preset(preset);
        let encoder = match preset {
            Preset::Paper => vec![128, 128, 256, 512],
            Preset::Small => vec![64, 128, 256],
            Preset::Tiny => vec![16],
        };
        let latent = caspr.tpointnet.latent;
        PointFlowConfig {
            preset,
            encoder,
            latent,
            cnf: CnfConfig { context: latent, ..caspr.cnf },
            cnf_points: caspr.cnf_points,
        }
    }

    pub fn init(&self, device: &Device) -> PointFlow {
        let mut encoder = Vec::new();
        let mut w = 3;
        for &o in &self.encoder {
            encoder.push(LinearConfig::new(w, o).init(device));
            w = o;
        }
        PointFlow {
            encoder,
            head: LinearConfig::new(w, self.latent).init(device),
            cnf: self.cnf.init(device),
            config: self.clone(),
        }
    }
}

impl ModelConfig for PointFlowConfig {
    fn validate(&self) -> std::result::Result<(), String> {
        self.cnf.validate()?;
        if self.encoder.is_empty() || self.encoder.contains(&0) || self.latent == 0 {
            return Err("pointflow: encoder widths and a latent width are needed".into());
        }
        if self.cnf.context != self.latent {
            return Err("pointflow: the CNF's context width must equal the latent width".into());
        }
        if self.cnf_points == 0 {
            return Err("cnf_points must be positive".into());
        }
        Ok(())
    }
}

#[derive(Module, Debug)]
pub struct PointFlow {
    pub encoder: Vec<Linear>,
    pub head: Linear,
    pub cnf: Cnf,
    #[module(skip)]
    pub config: PointFlowConfig,
}

impl PointFlow {
    /// Shape codes `[F, latent]` of canonical frames `[F, N, 3]` (NOCS).
    pub fn encode(&self, frames: Tensor<3>) -> Tensor<2> {
        let [f, _, _] = frames.dims();
        let mut h = frames - 0.5;
        for layer in &self.encoder {
            h = relu(layer.forward(h));
        }
        let w = h.dims()[2];
        self.head.forward(h.max_dim(1).reshape([f, w]))
    }
}

/// Mean negative log-likelihood per point of each frame's first `cnf_points` points given its
/// own code: `[1]`.
pub fn pointflow_loss(
    model: &PointFlow,
    batch: &LabelledBatch,
    rng: &mut Rng,
    device: &Device,
) -> Result<Tensor<1>> {
    let config = &model.config;
    let (frames, n) = (batch.input.batch * batch.input.frames, batch.input.points);
    let codes = model.encode(tensor(batch.frame_nocs(n), [frames, n, 3], device));
    let m = config.cnf_points.min(n);
    let targets = cnf_targets(batch.frame_nocs(m), frames, m, device);
    let noise = (config.cnf.trace == Trace::Hutchinson).then(|| {
        let e: Vec<f32> = (0..frames * m * 3).map(|_| rng.normal() as f32).collect();
        tensor(e, [frames, m, 3], device)
    });
    let log_p = model.cnf.log_likelihood(targets, codes, noise)?.log_p;
    Ok(-log_p.reshape([frames * m]).mean())
}

pub struct PointFlowTask<'a> {
    pub config: &'a PointFlowConfig,
    pub data: TaskData,
}

impl TrainTask for PointFlowTask<'_> {
    type Model = PointFlow;

    fn unit(&self) -> &'static str {
        "sequences"
    }

    fn batch_loss(&self, model: &PointFlow, _step: usize, rng: &mut Rng) -> Result<Tensor<1>> {
        let batch = self.data.train.sample(self.data.batch, self.data.sampling, rng);
        pointflow_loss(model, &batch, rng, &self.data.autodiff)
    }

    fn validate(&self, model: &PointFlow, _step: usize, rng: &mut Rng) -> Result<Vec<Metric>> {
        let model = model.valid();
        let (mut nll, mut chunks) = (0.0, 0);
        for picks in self.data.validation_picks.chunks(self.data.batch.max(1)) {
            let batch = self.data.validation.assemble(picks, self.data.sampling.points, rng);
            nll += scalar(pointflow_loss(&model, &batch, rng, &self.data.device)?);
            chunks += 1;
        }
        let k = chunks.max(1) as f64;
        Ok(vec![Metric::new("val_loss", nll / k), Metric::new("val_nll", nll / k)])
    }
}

/// Train (or with `resume` continue) the PointFlow-style baseline on `data` into `out`.
pub fn train_pointflow(
    data: &std::path::Path,
    config: PointFlowConfig,
    options: CasprTrainOptions,
    out: &std::path::Path,
    resume: bool,
    device: &Device,
    progress: &mut dyn motionkit_core::progress::Progress,
) -> Result<TrainReport<CasprTrainOptions>> {
    let (run, config, data) =
        open_run::<PointFlowConfig>(data, config, options, out, resume, device)?;
    let seed = run.options().run.seed;
    let model = with_seed(&data.autodiff, seed, || config.init(&data.autodiff));
    let task = PointFlowTask { config: &config, data };
    run.train(&task, &config, model, progress)
}

/// Load a trained PointFlow-style baseline.
pub fn load(dir: &std::path::Path, device: &Device) -> Result<PointFlow> {
    let config: PointFlowConfig = motionkit_core::checkpoint::load_config(dir)?;
    let model = with_seed(device, 0, || config.init(device));
    motionkit_core::checkpoint::load_weights(dir, model)
}

/// Interpolation weights of canonical time `t` between the observed `times` (sorted): the
/// two frames and the weight of the second.
pub fn bracket(times: &[f64], t: f64) -> (usize, usize, f64) {
    let last = times.len() - 1;
    if t <= times[0] {
        return (0, 0, 0.0);
    }
    if t >= times[last] {
        return (last, last, 0.0);
    }
    let j = times.partition_point(|&s| s <= t).min(last);
    let i = j - 1;
    (i, j, (t - times[i]) / (times[j] - times[i]))
}

/// Reconstruct `count` points at each canonical time from the *true canonical* points of the
/// observed frames `[T][N]` at their canonical times `[T]` (sorted).
pub fn reconstruct(
    model: &PointFlow,
    canonical: &[Vec<[f32; 3]>],
    canonical_times: &[f64],
    times: &[f64],
    count: usize,
    seed: u64,
) -> Result<Reconstruction> {
    if times.is_empty() || count == 0 {
        return Err(Error::invalid("reconstruct", "ask for at least one time and one point"));
    }
    if canonical_times.windows(2).any(|w| w[1] <= w[0]) {
        return Err(Error::invalid("observed canonical times", "must increase strictly"));
    }
    let device = model.head.weight.device();
    let (t, n) = (canonical.len(), canonical[0].len());
    let flat: Vec<f32> = canonical.iter().flatten().flatten().copied().collect();
    let observed = to_vec(model.encode(tensor(flat, [t, n, 3], &device)));
    let w = model.config.latent;
    let mut codes = Vec::with_capacity(times.len() * w);
    for &time in times {
        let (i, j, a) = bracket(canonical_times, time);
        let (ci, cj) = (&observed[i * w..(i + 1) * w], &observed[j * w..(j + 1) * w]);
        codes.extend(ci.iter().zip(cj).map(|(x, y)| x * (1.0 - a as f32) + y * a as f32));
    }
    let k = times.len();
    let base = per_time_draws(seed, k, count * 3, Draw::Normal);
    let sampled =
        model.cnf.sample(tensor(base, [k, count, 3], &device), tensor(codes, [k, w], &device))?
            + 0.5;
    Ok(Reconstruction::from_flat(times, &to_vec(sampled), count))
}

#[cfg(test)]
mod tests {
    use super::bracket;

    #[test]
    fn codes_interpolate_between_the_neighbouring_observed_frames() {
        let times = [0.0, 0.5, 1.0];
        assert_eq!(bracket(&times, 0.25), (0, 1, 0.5));
        assert_eq!(bracket(&times, 0.5), (1, 2, 0.0));
        let (i, j, a) = bracket(&times, 0.875);
        assert_eq!((i, j), (1, 2));
        assert!((a - 0.75).abs() < 1e-12);
        assert_eq!(bracket(&times, -1.0), (0, 0, 0.0));
        assert_eq!(bracket(&times, 1.5), (2, 2, 0.0));
    }
}
