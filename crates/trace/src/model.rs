//! The TRACE denoiser: history encoders, map feature grid queried along the noisy trajectory, and a
//! conditioned 1D temporal U-Net predicting clean actions.

use burn::module::Module;
use motionkit_core::backend::{Device, Tensor, tensor};
use motionkit_core::nn::{
    Activation, MapEncoder, MapEncoderConfig, Mlp, MlpConfig, NormKind, TemporalUnet,
    TemporalUnetConfig, bilinear_query, masked_max_pool, sinusoidal_embedding, standardize,
    unstandardize,
};

use crate::config::{ContextEncoderConfig, FeatureConfig, TraceConfig};
use crate::dynamics::unicycle_states;
use crate::features::Cond;

/// TRACE network. `forward` maps normalized noisy actions to normalized clean actions.
#[derive(Module, Debug)]
pub struct TraceModel {
    pub ego_enc: Mlp,
    pub neigh_enc: Mlp,
    pub map_enc: MapEncoder,
    pub time_mlp: Mlp,
    pub unet: TemporalUnet,
}

/// Per-batch conditioning computed once and reused at every denoising step.
#[derive(Clone, Debug)]
pub struct Context {
    /// `[B, map_feat, g, g]`
    pub grid: Tensor<4>,
    /// `[B, 2 * hist]`
    pub feat: Tensor<2>,
    /// `[B, 4]`
    pub cur: Tensor<2>,
}

impl Context {
    pub fn detach(self) -> Context {
        Context { grid: self.grid.detach(), feat: self.feat.detach(), cur: self.cur.detach() }
    }
}

/// History encoder: LayerNorm MLP over a flattened history window.
pub fn hist_mlp(history: usize, enc: &ContextEncoderConfig, device: &Device) -> Mlp {
    let mut w = vec![history * FeatureConfig::HIST_FEATS];
    w.extend_from_slice(&enc.hist_widths);
    MlpConfig::new(w).with_norm(NormKind::Layer).with_activation(Activation::Relu).init(device)
}

impl TraceModel {
    pub fn new(cfg: &TraceConfig, device: &Device) -> Self {
        let net = &cfg.denoiser;
        let enc = &net.context;
        let unet = TemporalUnetConfig {
            input: cfg.unet_in(),
            widths: net.unet_widths.clone(),
            cond_dim: net.time_dim + 2 * enc.hist_dim(),
            output: 2,
        };
        Self {
            ego_enc: hist_mlp(cfg.features.history, enc, device),
            neigh_enc: hist_mlp(cfg.features.history, enc, device),
            map_enc: map_encoder(enc, device),
            time_mlp: MlpConfig::new(vec![net.time_dim, 4 * net.time_dim, net.time_dim])
                .with_activation(Activation::Mish)
                .init(device),
            unet: unet.init(device),
        }
    }

    /// Encode histories and the map once per batch.
    pub fn context(&self, c: &Cond) -> Context {
        let ego = self.ego_enc.forward(c.ego_hist.clone());
        let neighbours =
            masked_max_pool(self.neigh_enc.forward(c.neigh_hist.clone()), c.neigh_mask.clone());
        let feat = Tensor::cat(vec![ego, neighbours], 1);
        Context { grid: self.map_enc.forward(c.map.clone()), feat, cur: c.cur.clone() }
    }

    /// Predict normalized clean actions `[B, T, 2]` from normalized noisy actions at diffusion step
    /// `k`.
    pub fn forward(
        &self,
        x_k: Tensor<3>,
        ks: &[usize],
        ctx: &Context,
        cfg: &TraceConfig,
    ) -> Tensor<3> {
        let dev = x_k.device();
        let features = &cfg.features;
        let states =
            unicycle_states(ctx.cur.clone(), unnorm_actions(x_k.clone(), features), features);
        let half = features.crop_half();
        let pos = states.clone().narrow(2, 0, 2)
            * tensor(vec![(1.0 / half) as f32, (-1.0 / half) as f32], [1, 1, 2], &dev);
        let feats = bilinear_query(ctx.grid.clone(), pos);
        let inp = Tensor::cat(vec![norm_states(states, features), x_k, feats], 2).swap_dims(1, 2);
        let steps: Vec<f32> = ks.iter().map(|&k| k as f32).collect();
        let temb = self.time_mlp.forward(sinusoidal_embedding(&steps, cfg.denoiser.time_dim, &dev));
        let cond = Tensor::cat(vec![temb, ctx.feat.clone()], 1);
        self.unet.forward(inp, cond).swap_dims(1, 2)
    }
}

/// Map encoder: stride-2 CNN over the one-channel occupancy crop.
pub fn map_encoder(enc: &ContextEncoderConfig, device: &Device) -> MapEncoder {
    MapEncoderConfig {
        in_channels: 1,
        channels: enc.map_channels.clone(),
        out_channels: enc.map_feat,
        groups: 8,
    }
    .init(device)
}

pub fn norm_states(x: Tensor<3>, cfg: &FeatureConfig) -> Tensor<3> {
    let n = &cfg.normalization;
    standardize(x, &n.state_mean, &n.state_std)
}
pub fn norm_actions(x: Tensor<3>, cfg: &FeatureConfig) -> Tensor<3> {
    let n = &cfg.normalization;
    standardize(x, &n.action_mean, &n.action_std)
}
pub fn unnorm_actions(x: Tensor<3>, cfg: &FeatureConfig) -> Tensor<3> {
    let n = &cfg.normalization;
    unstandardize(x, &n.action_mean, &n.action_std)
}
