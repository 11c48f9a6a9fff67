//! The VAE baseline of Table 5.1: an agent-centric trajectory CVAE with TRACE's conditioning
//! (histories and map), controlled by test-time latent optimization (Adam on z under the learned
//! prior).

use burn::module::Module;
use motionkit_core::backend::{Device, Tensor, tensor, to_vec};
use motionkit_core::checkpoint::ModelConfig;
use motionkit_core::dist::DiagGaussian;
use motionkit_core::nn::{Activation, MapEncoder, Mlp, MlpConfig, NormKind};
use motionkit_core::optim::HostAdam;
use motionkit_core::rng::{NormalTensor, Rng};
use serde::{Deserialize, Serialize};

use crate::config::{
    ContextDropout, ContextEncoderConfig, FeatureConfig, Normalization, Preset, TraceConfig,
};
use crate::dynamics::unicycle_states;
use crate::features::{Cond, Target};
use crate::guidance::GuideTerm;
use crate::model::{hist_mlp, map_encoder, norm_actions, norm_states, unnorm_actions};
use crate::sample::{PlanRequest, Plans, SceneBatch};
use crate::train::SampleModel;

/// The VAE baseline: TRACE's features and context encoders, and its own latent, MLP widths and
/// KL schedule. Saved as the checkpoint's `config.toml`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct VaeConfig {
    pub preset: Preset,
    pub features: FeatureConfig,
    pub context: ContextEncoderConfig,
    /// Context dropout during training (as TRACE's).
    pub dropout: ContextDropout,
    pub latent: usize,
    /// Hidden widths of the prior, posterior and decoder MLPs.
    pub hidden: Vec<usize>,
    /// KL weight, annealed linearly from 0 over `kl_anneal` steps.
    pub kl_weight: f64,
    pub kl_anneal: usize,
}

impl VaeConfig {
    /// The VAE that matches a TRACE preset (same data windows and encoders).
    pub fn from_trace(trace: &TraceConfig) -> Self {
        let big = trace.preset == Preset::Paper;
        Self {
            preset: trace.preset,
            features: trace.features.clone(),
            context: trace.denoiser.context.clone(),
            dropout: trace.dropout.clone(),
            latent: 16,
            hidden: if big { vec![512, 512, 512] } else { vec![256, 256] },
            kl_weight: 0.01,
            kl_anneal: 2000,
        }
    }
}

impl ModelConfig for VaeConfig {
    fn validate(&self) -> Result<(), String> {
        self.features.validate()?;
        self.context.validate("context", self.features.crop_px)?;
        self.dropout.validate("dropout")?;
        if self.latent == 0 || self.hidden.contains(&0) {
            return Err(format!(
                "latent and hidden: expected positive widths, found {} and {:?}",
                self.latent, self.hidden
            ));
        }
        if !(self.kl_weight.is_finite() && self.kl_weight >= 0.0) {
            return Err(format!(
                "kl_weight: expected a non-negative number, found {}",
                self.kl_weight
            ));
        }
        Ok(())
    }
}

#[derive(Module, Debug)]
pub struct VaeModel {
    pub ego_enc: Mlp,
    pub neigh_enc: Mlp,
    pub map_enc: MapEncoder,
    pub prior: Mlp,
    pub posterior: Mlp,
    pub decoder: Mlp,
}

impl VaeModel {
    pub fn new(cfg: &VaeConfig, device: &Device) -> Self {
        let history = cfg.features.history;
        let ctx = Self::ctx_dim(cfg);
        let mlp = |i: usize, o: usize| {
            let mut w = vec![i];
            w.extend_from_slice(&cfg.hidden);
            w.push(o);
            MlpConfig::new(w)
                .with_norm(NormKind::Layer)
                .with_activation(Activation::Relu)
                .init(device)
        };
        Self {
            ego_enc: hist_mlp(history, &cfg.context, device),
            neigh_enc: hist_mlp(history, &cfg.context, device),
            map_enc: map_encoder(&cfg.context, device),
            prior: mlp(ctx, 2 * cfg.latent),
            posterior: mlp(ctx + 2 * cfg.features.horizon, 2 * cfg.latent),
            decoder: mlp(ctx + cfg.latent, 2 * cfg.features.horizon),
        }
    }

    fn ctx_dim(cfg: &VaeConfig) -> usize {
        2 * cfg.context.hist_dim() + cfg.context.map_feat
    }

    /// Conditioning vector `[B, ctx]`.
    pub fn context(&self, c: &Cond) -> Tensor<2> {
        let ego = self.ego_enc.forward(c.ego_hist.clone());
        let [b, k] = c.neigh_mask.dims();
        let nf = self.neigh_enc.forward(c.neigh_hist.clone());
        let d = nf.dims()[1];
        let m = c.neigh_mask.clone().reshape([b, k, 1]);
        let pooled = (nf.reshape([b, k, d]) * m.clone() + (m.clone() - 1.0) * 1e4)
            .max_dim(1)
            .reshape([b, d]);
        let any = m.max_dim(1).reshape([b, 1]);
        let g = self.map_enc.forward(c.map.clone());
        let [_, f, h, w] = g.dims();
        let map = g.reshape([b, f, h * w]).mean_dim(2).reshape([b, f]);
        Tensor::cat(vec![ego, pooled * any, map], 1)
    }

    pub fn prior_dist(&self, ctx: &Tensor<2>) -> DiagGaussian {
        let p = DiagGaussian::from_params(self.prior.forward(ctx.clone()));
        DiagGaussian::new(p.mean, p.logvar.clamp(-8.0, 4.0))
    }

    /// Normalized actions `[B, T, 2]` from latents.
    pub fn decode(&self, z: Tensor<2>, ctx: &Tensor<2>, cfg: &VaeConfig) -> Tensor<3> {
        let b = z.dims()[0];
        self.decoder.forward(Tensor::cat(vec![z, ctx.clone()], 1)).reshape([
            b,
            cfg.features.horizon,
            2,
        ])
    }
}

impl SampleModel for VaeModel {
    type Config = VaeConfig;
    fn features(cfg: &VaeConfig) -> &FeatureConfig {
        &cfg.features
    }
    fn dropout(cfg: &VaeConfig) -> &ContextDropout {
        &cfg.dropout
    }
    fn with_normalization(mut cfg: VaeConfig, normalization: Normalization) -> VaeConfig {
        cfg.features.normalization = normalization;
        cfg
    }
    fn init(cfg: &VaeConfig, device: &Device) -> Self {
        VaeModel::new(cfg, device)
    }
    fn with_obstacle_weight(_: VaeConfig, _: f64) -> crate::Result<VaeConfig> {
        Err(crate::Error::invalid(
            "--obstacle-weight",
            "the VAE baseline trains without an obstacle term (TRACE only)",
        ))
    }
    fn batch_loss(
        &self,
        cond: &Cond,
        target: &Target,
        cfg: &VaeConfig,
        rng: &mut Rng,
        step: usize,
    ) -> Tensor<1> {
        let t = &cfg.features;
        let b = cond.cur.dims()[0];
        let dev = cond.cur.device();
        let ctx = self.context(cond);
        let x0 = norm_actions(target.actions.clone(), t);
        let q = DiagGaussian::from_params(
            self.posterior
                .forward(Tensor::cat(vec![ctx.clone(), x0.clone().reshape([b, 2 * t.horizon])], 1)),
        );
        let q = DiagGaussian::new(q.mean, q.logvar.clamp(-8.0, 4.0));
        let p = self.prior_dist(&ctx);
        let z = q.rsample(rng.normal_tensor([b, cfg.latent], &dev));
        let xh = self.decode(z, &ctx, cfg);
        let states = unicycle_states(cond.cur.clone(), unnorm_actions(xh.clone(), t), t);
        let ds = norm_states(states, t) - norm_states(target.states.clone(), t);
        let recon =
            (ds.powi_scalar(2).sum() + (xh - x0).powi_scalar(2).sum()) / (b * t.horizon * 6) as f64;
        let beta = cfg.kl_weight * (step as f64 / cfg.kl_anneal.max(1) as f64).min(1.0);
        recon + q.kl(&p).mean() * beta
    }
}

/// Load a VAE checkpoint for inference.
pub fn load(dir: &std::path::Path, device: &Device) -> crate::Result<(VaeModel, VaeConfig)> {
    let cfg: VaeConfig = motionkit_core::checkpoint::load_config(dir)?;
    let dev = device.clone().autodiff();
    let m = motionkit_core::backend::with_seed(&dev, 0, || VaeModel::new(&cfg, &dev));
    let m = motionkit_core::checkpoint::load_weights(dir, m)?.no_grad();
    Ok((m, cfg))
}

/// Latent optimization settings.
#[derive(Clone, Debug)]
pub struct LatentOpts {
    pub samples: usize,
    pub iters: usize,
    pub lr: f64,
    /// Weight of the prior negative log-likelihood of z.
    pub prior_weight: f64,
    pub guide: Vec<GuideTerm>,
    /// How filtering picks the samples when a term couples agents.
    pub selection: crate::sample::Selection,
    pub seed: u64,
}

/// Sample `samples` latents per agent from the prior and, when guidance terms are given,
/// optimize them with Adam on `guidance + prior_weight * (-log p(z | C))`; then filter.
pub fn plan_scene(
    model: &VaeModel,
    cfg: &VaeConfig,
    request: &PlanRequest,
    o: &LatentOpts,
    device: &Device,
) -> Plans {
    let dev = device.clone().autodiff();
    let tc = &cfg.features;
    let b = request.agents.len() * o.samples;
    let batch = SceneBatch::new(request, o.samples, &o.guide, tc, &dev);
    let cond = &batch.cond;
    let ctx = model.context(cond).detach();
    let prior = model.prior_dist(&ctx);
    let prior = DiagGaussian::new(prior.mean.detach(), prior.logvar.detach());
    let mut rng = Rng::new(o.seed);
    let mut z = prior.rsample(rng.normal_tensor([b, cfg.latent], &dev)).detach();
    let terms = &batch.terms;
    let local = |z: Tensor<2>| {
        unicycle_states(cond.cur.clone(), unnorm_actions(model.decode(z, &ctx, cfg), tc), tc)
    };
    if !terms.is_empty() && o.iters > 0 {
        let mut host = to_vec(z);
        let mut adam = HostAdam::new(host.len(), o.lr);
        let every = vec![1.0; host.len()];
        for _ in 0..o.iters {
            let zr = tensor(host.clone(), [b, cfg.latent], &dev).require_grad();
            let (pos, sp) = batch.world(local(zr.clone()));
            let (_, obj) = batch.guide.total(terms, &pos, &sp);
            let nll = prior.log_prob(zr.clone()).neg().sum() * o.prior_weight;
            let g = to_vec(zr.grad(&(obj + nll).backward()).expect("latent gradient"));
            adam.step(&mut host, &g, &every);
        }
        z = tensor(host, [b, cfg.latent], &dev);
    }
    batch.plans(request.frame, request.agents, local(z), o.selection)
}
