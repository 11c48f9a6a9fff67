//! The VAE baseline of Table 5.1: an agent-centric trajectory CVAE with TRACE's conditioning (histories and map), controlled by test-time latent optimization (Adam on z under the learned prior).

use burn::module::Module;
use motionkit_core::backend::{Device, Tensor};
use motionkit_core::dist::DiagGaussian;
use motionkit_core::nn::{Activation, MapEncoder, MapEncoderConfig, Mlp, MlpConfig, NormKind};
use motionkit_core::rng::Rng;
use motionkit_data::Scene;
use motionkit_geometry::P2;
use serde::{Deserialize, Serialize};

use crate::config::TraceConfig;
use crate::dynamics::rollout;
use crate::features::{Cond, Target};
use crate::guidance::GuideTerm;
use crate::model::{norm_actions, norm_states, unnorm_actions};
use crate::sample::{Plans, SceneBatch};
use crate::train::TrainModel;

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct VaeConfig {
    /// Data windows, history encoder and map encoder sizes, normalization (shared with TRACE).
    pub trace: TraceConfig,
    pub latent: usize,
    pub hidden: Vec<usize>,
    /// KL weight, annealed linearly from 0 over `kl_anneal` steps.
    pub kl_weight: f64,
    pub kl_anneal: usize,
}

impl VaeConfig {
    pub fn from_trace(trace: TraceConfig) -> Self {
        let big = trace.preset == "paper";
        Self { trace, latent: 16, hidden: if big { vec![512, 512, 512] } else { vec![256, 256] }, kl_weight: 0.01, kl_anneal: 2000 }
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
        let t = &cfg.trace;
        let hist = |d: &Device| {
            let mut w = vec![t.history * TraceConfig::HIST_FEATS];
            w.extend_from_slice(&t.hist_widths);
            MlpConfig::new(w).with_norm(NormKind::Layer).init(d)
        };
        let ctx = Self::ctx_dim(cfg);
        let mlp = |i: usize, o: usize| {
            let mut w = vec![i];
            w.extend_from_slice(&cfg.hidden);
            w.push(o);
            MlpConfig::new(w).with_norm(NormKind::Layer).with_activation(Activation::Relu).init(device)
        };
        Self {
            ego_enc: hist(device),
            neigh_enc: hist(device),
            map_enc: MapEncoderConfig { in_channels: 1, channels: t.map_channels.clone(), out_channels: t.map_feat, groups: 8 }.init(device),
            prior: mlp(ctx, 2 * cfg.latent),
            posterior: mlp(ctx + 2 * t.horizon, 2 * cfg.latent),
            decoder: mlp(ctx + cfg.latent, 2 * t.horizon),
        }
    }

    fn ctx_dim(cfg: &VaeConfig) -> usize {
        2 * cfg.trace.hist_widths.last().copied().unwrap_or(0) + cfg.trace.map_feat
    }

    /// Conditioning vector `[B, ctx]`.
    pub fn context(&self, c: &Cond) -> Tensor<2> {
        let ego = self.ego_enc.forward(c.ego_hist.clone());
        let [b, k] = c.neigh_mask.dims();
        let nf = self.neigh_enc.forward(c.neigh_hist.clone());
        let d = nf.dims()[1];
        let m = c.neigh_mask.clone().reshape([b, k, 1]);
        let pooled = (nf.reshape([b, k, d]) * m.clone() + (m.clone() - 1.0) * 1e4).max_dim(1).reshape([b, d]);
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
        self.decoder.forward(Tensor::cat(vec![z, ctx.clone()], 1)).reshape([b, cfg.trace.horizon, 2])
    }
}

impl TrainModel for VaeModel {
    type Config = VaeConfig;
    fn features(cfg: &VaeConfig) -> &TraceConfig {
        &cfg.trace
    }
    fn features_mut(cfg: &mut VaeConfig) -> &mut TraceConfig {
        &mut cfg.trace
    }
    fn init(cfg: &VaeConfig, device: &Device) -> Self {
        VaeModel::new(cfg, device)
    }
    fn batch_loss(&self, cond: &Cond, target: &Target, cfg: &VaeConfig, rng: &mut Rng, step: usize) -> Tensor<1> {
        let t = &cfg.trace;
        let b = cond.cur.dims()[0];
        let dev = cond.cur.device();
        let ctx = self.context(cond);
        let x0 = norm_actions(target.actions.clone(), t);
        let q = DiagGaussian::from_params(self.posterior.forward(Tensor::cat(vec![ctx.clone(), x0.clone().reshape([b, 2 * t.horizon])], 1)));
        let q = DiagGaussian::new(q.mean, q.logvar.clamp(-8.0, 4.0));
        let p = self.prior_dist(&ctx);
        let z = q.rsample(rng.normal_tensor([b, cfg.latent], &dev));
        let xh = self.decode(z, &ctx, cfg);
        let states = rollout(cond.cur.clone(), unnorm_actions(xh.clone(), t), t);
        let ds = norm_states(states, t) - norm_states(target.states.clone(), t);
        let recon = (ds.powi_scalar(2).sum() + (xh - x0).powi_scalar(2).sum()) / (b * t.horizon * 6) as f64;
        let beta = cfg.kl_weight * (step as f64 / cfg.kl_anneal.max(1) as f64).min(1.0);
        recon + q.kl(&p).mean() * beta
    }
}

/// Load a VAE checkpoint for inference.
pub fn load(dir: &std::path::Path, device: &Device) -> crate::Result<(VaeModel, VaeConfig)> {
    let cfg: VaeConfig = motionkit_core::checkpoint::load_config(dir)?;
    let dev = device.clone().autodiff();
    let m = motionkit_core::checkpoint::load_weights(dir, VaeModel::new(&cfg, &dev))?.no_grad();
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
    pub seed: u64,
}

/// Sample `samples` latents per agent from the prior and, when guidance terms are given,
/// optimize them with Adam on `guidance + prior_weight * (-log p(z | C))`; then filter.
pub fn plan_scene(model: &VaeModel, cfg: &VaeConfig, scene: &Scene, t: usize, agents: &[usize], goals: Option<Vec<P2>>, o: &LatentOpts, device: &Device) -> Plans {
    let dev = device.clone().autodiff();
    let tc = &cfg.trace;
    let b = agents.len() * o.samples;
    let batch = SceneBatch::new(scene, t, agents, o.samples, goals, &o.guide, tc, &dev);
    let cond = &batch.cond;
    let ctx = model.context(cond).detach();
    let prior = model.prior_dist(&ctx);
    let prior = DiagGaussian::new(prior.mean.detach(), prior.logvar.detach());
    let mut rng = Rng::new(o.seed);
    let mut z = prior.rsample(rng.normal_tensor([b, cfg.latent], &dev)).detach();
    let terms = &batch.terms;
    let local = |z: Tensor<2>| rollout(cond.cur.clone(), unnorm_actions(model.decode(z, &ctx, cfg), tc), tc);
    if !terms.is_empty() && o.iters > 0 {
        // Adam on z
        let (b1, b2, eps): (f64, f64, f64) = (0.9, 0.999, 1e-8);
        let mut m = z.zeros_like();
        let mut v = z.zeros_like();
        for it in 1..=o.iters {
            let zr = z.clone().require_grad();
            let (pos, sp) = batch.world(local(zr.clone()));
            let (_, obj) = batch.guide.total(terms, &pos, &sp);
            let nll = prior.log_prob(zr.clone()).neg().sum() * o.prior_weight;
            let g = zr.grad(&(obj + nll).backward()).expect("latent gradient");
            m = m * b1 + g.clone() * (1.0 - b1);
            v = v * b2 + g.powi_scalar(2) * (1.0 - b2);
            let mh = m.clone() / (1.0 - b1.powi(it as i32));
            let vh = v.clone() / (1.0 - b2.powi(it as i32));
            z = (z - mh / (vh.sqrt() + eps) * o.lr).detach();
        }
    }
    batch.plans(t, agents, local(z))
}
