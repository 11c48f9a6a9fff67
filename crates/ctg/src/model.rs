//! The CTG denoiser: history encoders (ego, and neighbours max-pooled), a stride-2 CNN over the
//! heading-aligned map layers whose feature grid is queried along the trajectory, and the shared
//! conditioned temporal U-Net (`core::nn::TemporalUnet`) predicting clean actions. Every
//! denoising step rolls the noisy actions out through the bicycle model first, so the network
//! sees where the vehicle would drive.

use burn::module::Module;
use motionkit_core::backend::{Device, Tensor};
use motionkit_core::nn::{
    Activation, MapEncoder, MapEncoderConfig, Mlp, MlpConfig, NormKind, TemporalUnet,
    TemporalUnetConfig, bilinear_query, masked_max_pool, sinusoidal_embedding, standardize,
    unstandardize,
};
use motionkit_data::roadnet::LAYERS;

use crate::config::{CtgConfig, FeatureConfig, Normalization};
use crate::features::{Cond, Current};

/// `forward` maps normalized noisy actions `[B, T, 2]` to normalized clean actions.
#[derive(Module, Debug)]
pub struct CtgModel {
    pub ego_enc: Mlp,
    pub neigh_enc: Mlp,
    pub map_enc: MapEncoder,
    pub time_mlp: Mlp,
    pub unet: TemporalUnet,
}

/// Per-batch conditioning, computed once and reused at every denoising step.
#[derive(Clone, Debug)]
pub struct Context {
    /// `[B, map_feat, g, g]`
    pub grid: Tensor<4>,
    /// `[B, 2 * hist_feat]`
    pub feat: Tensor<2>,
    pub current: Current,
}

impl Context {
    pub fn detach(self) -> Context {
        Context {
            grid: self.grid.detach(),
            feat: self.feat.detach(),
            current: self.current.detach(),
        }
    }
}

fn hist_mlp(cfg: &CtgConfig, device: &Device) -> Mlp {
    let mut w = vec![cfg.features.past * FeatureConfig::HIST_FEATS];
    w.extend_from_slice(&cfg.denoiser.hist_widths);
    MlpConfig::new(w).with_norm(NormKind::Layer).with_activation(Activation::Relu).init(device)
}

impl CtgModel {
    pub fn new(cfg: &CtgConfig, device: &Device) -> Self {
        let d = &cfg.denoiser;
        let hist = *d.hist_widths.last().expect("validated: hist widths");
        CtgModel {
            ego_enc: hist_mlp(cfg, device),
            neigh_enc: hist_mlp(cfg, device),
            map_enc: MapEncoderConfig {
                in_channels: LAYERS.len(),
                channels: d.map_channels.clone(),
                out_channels: d.map_feat,
                groups: 8,
            }
            .init(device),
            time_mlp: MlpConfig::new(vec![d.time_dim, 4 * d.time_dim, d.time_dim])
                .with_activation(Activation::Mish)
                .init(device),
            unet: TemporalUnetConfig {
                input: cfg.unet_in(),
                widths: d.unet_widths.clone(),
                cond_dim: d.time_dim + 2 * hist,
                output: 2,
            }
            .init(device),
        }
    }

    /// Encode the histories and the map once per batch.
    pub fn context(&self, c: &Cond) -> Context {
        let ego = self.ego_enc.forward(c.ego_hist.clone());
        let neighbours =
            masked_max_pool(self.neigh_enc.forward(c.neigh_hist.clone()), c.neigh_mask.clone());
        let feat = Tensor::cat(vec![ego, neighbours], 1);
        Context { grid: self.map_enc.forward(c.map.clone()), feat, current: c.current.clone() }
    }

    /// Predict normalized clean actions `[B, T, 2]` from normalized noisy ones at original
    /// diffusion steps `ks` (one per row).
    pub fn forward(
        &self,
        x_k: Tensor<3>,
        ks: &[usize],
        ctx: &Context,
        cfg: &CtgConfig,
    ) -> Tensor<3> {
        let dev = x_k.device();
        let f = &cfg.features;
        let states = ctx.current.rollout(unnorm_actions(x_k.clone(), &f.normalization), f.dt);
        let feats = bilinear_query(ctx.grid.clone(), crop_coordinates(states.clone(), f));
        let inp = Tensor::cat(vec![state_features(states, &f.normalization), x_k, feats], 2);
        let steps: Vec<f32> = ks.iter().map(|&k| k as f32).collect();
        let temb = self.time_mlp.forward(sinusoidal_embedding(&steps, cfg.denoiser.time_dim, &dev));
        let cond = Tensor::cat(vec![temb, ctx.feat.clone()], 1);
        self.unet.forward(inp.swap_dims(1, 2), cond).swap_dims(1, 2)
    }
}

/// Local positions of states `[B, T, 4]` as the `[-1, 1]` grid coordinates `(u, v)` of the
/// crop (`u` across columns, from the far left; `v` down rows, from the far front).
fn crop_coordinates(states: Tensor<3>, f: &FeatureConfig) -> Tensor<3> {
    let [x0, x1, y0, y1] = f.crop_extent;
    let x = states.clone().narrow(2, 0, 1);
    let y = states.narrow(2, 1, 1);
    let u = (-y + y1) * (2.0 / (y1 - y0)) - 1.0;
    let v = (-x + x1) * (2.0 / (x1 - x0)) - 1.0;
    Tensor::cat(vec![u, v], 2)
}

/// Normalized state features `(x, y, cos h, sin h, s)` of local states `[B, T, 4]`.
pub fn state_features(states: Tensor<3>, n: &Normalization) -> Tensor<3> {
    let h = states.clone().narrow(2, 2, 1);
    let raw = Tensor::cat(
        vec![states.clone().narrow(2, 0, 2), h.clone().cos(), h.sin(), states.narrow(2, 3, 1)],
        2,
    );
    standardize(raw, &n.state_mean, &n.state_std)
}

pub fn norm_actions(x: Tensor<3>, n: &Normalization) -> Tensor<3> {
    standardize(x, &n.action_mean, &n.action_std)
}

pub fn unnorm_actions(x: Tensor<3>, n: &Normalization) -> Tensor<3> {
    unstandardize(x, &n.action_mean, &n.action_std)
}
