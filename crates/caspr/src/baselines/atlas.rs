//! CaSPR-Atlas (thesis Table 3.2): CaSPR with the reconstruction CNF replaced by an AtlasNet
//! decoder. TPointNet++ and the latent ODE give the code `[z_static, z_dynamic(t)]` as in
//! CaSPR; the code is projected once (shared) and each of `patches` small MLPs maps a point of
//! the unit square plus the projected code to a canonical point. Trained with `L_c` and the
//! Chamfer distance instead of the CNF's likelihood.
//!
//! Shapes: codes `[F, latent]`, square samples `[P, F, M, 2]`, decoded points `[F, P * M, 3]`
//! (NOCS).

use burn::module::{Module, Param};
use burn::nn::{Linear, LinearConfig};
use burn::tensor::activation::relu;
use motionkit_base::Rng;
use motionkit_core::backend::{Device, Tensor, scalar, tensor, to_vec, with_seed};
use motionkit_core::checkpoint::ModelConfig;
use motionkit_core::preset::Preset;
use motionkit_core::train::runner::{Metric, TrainReport, TrainTask};
use serde::{Deserialize, Serialize};

use crate::batch::{LabelledBatch, Sequences};
use crate::cnf::Solver;
use crate::model::{CasprConfig, Encoded, init_dynamics, latent_codes, split_latent};
use crate::reconstruct::{Draw, Reconstruction, per_time_draws};
use crate::tpointnet::{SequenceBatch, TPointNet, TPointNetConfig};
use crate::train::{CasprTrainOptions, TaskData, open_run, tnocs_errors, tnocs_loss};
use crate::{Error, Result};

/// Loss weights.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AtlasLosses {
    /// On the Chamfer distance (eq. 3.3) of the decoded frame.
    pub chamfer: f64,
    /// On the mean L1 T-NOCS error (CaSPR's `w_c`).
    pub canonical: f64,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AtlasConfig {
    pub preset: Preset,
    pub tpointnet: TPointNetConfig,
    /// Leading dimensions of `z0` the latent ODE evolves (as CaSPR).
    pub dynamic: usize,
    pub ode_hidden: Vec<usize>,
    pub ode_solver: Solver,
    /// AtlasNet patches (the thesis: 64).
    pub patches: usize,
    /// Width the code is projected to before the patches.
    pub code_width: usize,
    /// Hidden widths of each patch's MLP.
    pub patch_hidden: Vec<usize>,
    pub losses: AtlasLosses,
    /// Points decoded per frame in training (a multiple of `patches`).
    pub decode_points: usize,
}

impl AtlasConfig {
    /// CaSPR's encoder and dynamics of the same preset, with the decoder sized to match the
    /// CNF's cost.
    pub fn preset(preset: Preset) -> AtlasConfig {
        let caspr = CasprConfig::preset(preset);
        let (patches, code_width, patch_hidden, decode_points) = match preset {
            Preset::Paper => (64, 512, vec![512, 256, 128], 1024),
            Preset::Small => (64, 64, vec![48, 48], 128),
            Preset::Tiny => (4, 8, vec![8], 32),
        };
        AtlasConfig {
            preset,
            tpointnet: caspr.tpointnet,
            dynamic: caspr.dynamic,
            ode_hidden: caspr.ode_hidden,
            ode_solver: caspr.ode_solver,
            patches,
            code_width,
            patch_hidden,
            losses: AtlasLosses { chamfer: 1000.0, canonical: 100.0 },
            decode_points,
        }
    }

    pub fn init(&self, device: &Device) -> CasprAtlas {
        let p = self.patches;
        let first = self.patch_hidden[0];
        let mut layers = Vec::new();
        let mut w = first;
        for &o in self.patch_hidden[1..].iter().chain([&3]) {
            layers.push(PatchLayer::init(p, w, o, true, device));
            w = o;
        }
        CasprAtlas {
            tpointnet: self.tpointnet.init(device),
            dynamics: init_dynamics(self.dynamic, &self.ode_hidden, device),
            project: LinearConfig::new(self.tpointnet.latent, self.code_width).init(device),
            square: PatchLayer::init(p, 2, first, true, device),
            code: PatchLayer::init(p, self.code_width, first, false, device),
            layers,
            config: self.clone(),
        }
    }
}

impl ModelConfig for AtlasConfig {
    fn validate(&self) -> std::result::Result<(), String> {
        self.tpointnet.validate()?;
        if self.dynamic == 0 || self.dynamic >= self.tpointnet.latent {
            return Err(format!(
                "dynamic must be in 1..{} (the latent width)",
                self.tpointnet.latent
            ));
        }
        if self.patches == 0 || self.code_width == 0 || self.patch_hidden.is_empty() {
            return Err("atlas: patches, a code width and patch hidden widths are needed".into());
        }
        if self.decode_points == 0 || !self.decode_points.is_multiple_of(self.patches) {
            return Err(format!(
                "decode_points ({}) must be a positive multiple of patches ({})",
                self.decode_points, self.patches
            ));
        }
        Ok(())
    }
}

/// One linear layer per patch: `weight [P, in, out]`, `bias [P, 1, out]`.
#[derive(Module, Debug)]
pub struct PatchLayer {
    pub weight: Param<Tensor<3>>,
    pub bias: Option<Param<Tensor<3>>>,
}

impl PatchLayer {
    fn init(patches: usize, inputs: usize, outputs: usize, bias: bool, device: &Device) -> Self {
        let std = (1.0 / inputs as f64).sqrt();
        let weight = Tensor::<3>::random(
            [patches, inputs, outputs],
            burn::tensor::Distribution::Normal(0.0, std),
            device,
        );
        PatchLayer {
            weight: Param::from_tensor(weight),
            bias: bias.then(|| Param::from_tensor(Tensor::zeros([patches, 1, outputs], device))),
        }
    }

    /// `[P, M, in] -> [P, M, out]`
    fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        let y = x.matmul(self.weight.val());
        match &self.bias {
            Some(b) => y + b.val(),
            None => y,
        }
    }
}

#[derive(Module, Debug)]
pub struct CasprAtlas {
    pub tpointnet: TPointNet,
    pub dynamics: Vec<Linear>,
    pub project: Linear,
    /// The first layer's unit-square part.
    pub square: PatchLayer,
    /// The first layer's code part.
    pub code: PatchLayer,
    pub layers: Vec<PatchLayer>,
    #[module(skip)]
    pub config: AtlasConfig,
}

impl CasprAtlas {
    pub fn encode(&self, input: &SequenceBatch) -> Encoded {
        split_latent(self.tpointnet.forward(input), self.config.dynamic)
    }

    /// Codes `[B * K, latent]` at each item's canonical times (CaSPR's latent ODE).
    pub fn codes(&self, encoded: &Encoded, times: &[Vec<f64>]) -> Result<Tensor<2>> {
        latent_codes(&self.dynamics, &self.config.ode_solver, encoded, times)
    }

    /// Decode codes `[F, latent]` at unit-square samples `[P, F, M, 2]` to NOCS points
    /// `[F, P * M, 3]`.
    pub fn decode(&self, codes: Tensor<2>, square: Tensor<4>) -> Tensor<3> {
        let [p, f, m, _] = square.dims();
        let code = relu(self.project.forward(codes));
        let c = code.dims()[1];
        let from_square = self.square.forward(square.reshape([p, f * m, 2]));
        let from_code = self.code.forward(code.reshape([1, f, c]).expand([p, f, c]));
        let h = from_code.dims()[2];
        let from_code = from_code.reshape([p, f, 1, h]).expand([p, f, m, h]).reshape([p, f * m, h]);
        let mut x = relu(from_square + from_code);
        let last = self.layers.len() - 1;
        for (k, layer) in self.layers.iter().enumerate() {
            x = layer.forward(x);
            if k < last {
                x = relu(x);
            }
        }
        // round-robin over patches within a frame, so cutting a frame short drops whole rounds
        x.reshape([p, f, m, 3]).permute([1, 2, 0, 3]).reshape([f, m * p, 3]) + 0.5
    }

    /// Unit-square samples for `frames` frames of `per_frame` points (rounded up to whole
    /// patches), drawn from `draws` in 0..1.
    fn square(
        &self,
        frames: usize,
        per_patch: usize,
        draws: Vec<f32>,
        device: &Device,
    ) -> Tensor<4> {
        let p = self.config.patches;
        // draws are per frame; the tensor wants patches first
        tensor(draws, [frames, p, per_patch, 2], device).swap_dims(0, 1)
    }
}

/// Chamfer distance (eq. 3.3) of each pair of point sets `[F, N, 3]`, `[F, M, 3]`, averaged over
/// `F`: `[1]`.
pub fn chamfer_loss(a: Tensor<3>, b: Tensor<3>) -> Tensor<1> {
    let [f, n, _] = a.dims();
    let m = b.dims()[1];
    let aa = a.clone().powi_scalar(2).sum_dim(2); // [F, N, 1]
    let bb = b.clone().powi_scalar(2).sum_dim(2).reshape([f, 1, m]);
    let ab = a.matmul(b.swap_dims(1, 2)); // [F, N, M]
    let d = (aa + bb - ab * 2.0).clamp_min(0.0);
    let to_b = d.clone().min_dim(2).reshape([f * n]).mean();
    let to_a = d.min_dim(1).reshape([f * m]).mean();
    to_b + to_a
}

/// The loss parts of a labelled batch.
pub struct AtlasLoss {
    pub total: Tensor<1>,
    pub chamfer: Tensor<1>,
    pub canonical: Tensor<3>,
}

pub fn atlas_loss(
    model: &CasprAtlas,
    sequences: &Sequences,
    batch: &LabelledBatch,
    rng: &mut Rng,
    device: &Device,
) -> Result<AtlasLoss> {
    let config = &model.config;
    let encoded = model.encode(&batch.input);
    let codes = model.codes(&encoded, &batch.canonical_times(sequences))?;
    let (b, t, n) = (batch.input.batch, batch.input.frames, batch.input.points);
    let per_patch = config.decode_points / config.patches;
    let draws = (0..b * t * config.decode_points * 2).map(|_| rng.uniform(0.0, 1.0) as f32);
    let square = model.square(b * t, per_patch, draws.collect(), device);
    let decoded = model.decode(codes, square);
    let truth = tensor(batch.frame_nocs(n), [b * t, n, 3], device);
    let chamfer = chamfer_loss(decoded, truth);
    let width = config.tpointnet.tnocs_width();
    let canonical = encoded.canonical.tnocs;
    let l1 = tnocs_loss(canonical.clone(), batch.targets(width, device)) / width as f64;
    let total = chamfer.clone() * config.losses.chamfer + l1 * config.losses.canonical;
    Ok(AtlasLoss { total, chamfer, canonical })
}

pub struct AtlasTask<'a> {
    pub config: &'a AtlasConfig,
    pub data: TaskData,
}

impl TrainTask for AtlasTask<'_> {
    type Model = CasprAtlas;

    fn unit(&self) -> &'static str {
        "sequences"
    }

    fn batch_loss(&self, model: &CasprAtlas, _step: usize, rng: &mut Rng) -> Result<Tensor<1>> {
        let batch = self.data.train.sample(self.data.batch, self.data.sampling, rng);
        Ok(atlas_loss(model, &self.data.train, &batch, rng, &self.data.autodiff)?.total)
    }

    fn validate(&self, model: &CasprAtlas, _step: usize, rng: &mut Rng) -> Result<Vec<Metric>> {
        let model = model.valid();
        let (mut loss, mut chamfer, mut spatial, mut chunks) = (0.0, 0.0, 0.0, 0);
        for picks in self.data.validation_picks.chunks(self.data.batch.max(1)) {
            let batch = self.data.validation.assemble(picks, self.data.sampling.points, rng);
            let l = atlas_loss(&model, &self.data.validation, &batch, rng, &self.data.device)?;
            let predicted = to_vec(l.canonical);
            let width = self.config.tpointnet.tnocs_width();
            spatial += tnocs_errors(&predicted, &batch.tnocs, width).0;
            loss += scalar(l.total);
            chamfer += scalar(l.chamfer);
            chunks += 1;
        }
        let k = chunks.max(1) as f64;
        Ok(vec![
            Metric::new("val_loss", loss / k),
            Metric::new("val_chamfer_x1000", 1000.0 * chamfer / k),
            Metric::new("val_spatial_err", spatial / k),
        ])
    }
}

/// Train (or with `resume` continue) CaSPR-Atlas on `data` into `out`.
pub fn train_atlas(
    data: &std::path::Path,
    config: AtlasConfig,
    options: CasprTrainOptions,
    out: &std::path::Path,
    resume: bool,
    device: &Device,
    progress: &mut dyn motionkit_core::progress::Progress,
) -> Result<TrainReport<CasprTrainOptions>> {
    let (run, config, data) = open_run::<AtlasConfig>(data, config, options, out, resume, device)?;
    let seed = run.options().run.seed;
    let model = with_seed(&data.autodiff, seed, || config.init(&data.autodiff));
    let task = AtlasTask { config: &config, data };
    run.train(&task, &config, model, progress)
}

/// Load a trained CaSPR-Atlas.
pub fn load(dir: &std::path::Path, device: &Device) -> Result<CasprAtlas> {
    let config: AtlasConfig = motionkit_core::checkpoint::load_config(dir)?;
    let model = with_seed(device, 0, || config.init(device));
    motionkit_core::checkpoint::load_weights(dir, model)
}

/// Reconstruct `count` points (rounded up to whole patches, then cut) at each canonical time
/// from observed points `[T][N]` at model times `[T]`.
pub fn reconstruct(
    model: &CasprAtlas,
    observed: &[Vec<[f32; 3]>],
    model_times: &[f64],
    times: &[f64],
    count: usize,
    seed: u64,
) -> Result<Reconstruction> {
    if times.is_empty() || count == 0 {
        return Err(Error::invalid("reconstruct", "ask for at least one time and one point"));
    }
    let device = model.project.weight.device();
    let input = SequenceBatch::single(observed, model_times);
    let encoded = model.encode(&input);
    let codes = model.codes(&encoded, &[times.to_vec()])?;
    let per_patch = count.div_ceil(model.config.patches);
    let per_frame = per_patch * model.config.patches;
    let draws = per_time_draws(seed, times.len(), per_frame * 2, Draw::Uniform);
    let square = model.square(times.len(), per_patch, draws, &device);
    let decoded = to_vec(model.decode(codes, square));
    Ok(Reconstruction::from_flat_keep(times, &decoded, per_frame, count))
}
