//! 1D temporal U-Net blocks: residual block (2x Conv1d k5 + GroupNorm(8) + Mish, additive conditioning, 1x1 residual), down/upsampling by 2, sinusoidal step embedding.

use burn::module::Module;
use burn::nn::conv::{Conv1d, Conv1dConfig, ConvTranspose1d, ConvTranspose1dConfig};
use burn::nn::{GroupNorm, GroupNormConfig, Linear, LinearConfig, PaddingConfig1d};
use burn::tensor::activation::mish;
use serde::{Deserialize, Serialize};

use crate::backend::{Device, Tensor, tensor};

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TemporalResBlockConfig {
    pub channels_in: usize,
    pub channels_out: usize,
    /// Width of the conditioning vector added after the first convolution.
    pub cond_dim: usize,
    #[serde(default = "default_kernel")]
    pub kernel: usize,
    #[serde(default = "default_groups")]
    pub groups: usize,
}
fn default_kernel() -> usize {
    5
}
fn default_groups() -> usize {
    8
}

impl TemporalResBlockConfig {
    pub fn new(channels_in: usize, channels_out: usize, cond_dim: usize) -> Self {
        Self { channels_in, channels_out, cond_dim, kernel: 5, groups: 8 }
    }
    pub fn init(&self, device: &Device) -> TemporalResBlock {
        let pad = self.kernel / 2;
        let conv = |cin, cout| {
            Conv1dConfig::new(cin, cout, self.kernel)
                .with_padding(PaddingConfig1d::Explicit(pad, pad))
                .init(device)
        };
        let residual = (self.channels_in != self.channels_out)
            .then(|| Conv1dConfig::new(self.channels_in, self.channels_out, 1).init(device));
        TemporalResBlock {
            conv1: conv(self.channels_in, self.channels_out),
            norm1: GroupNormConfig::new(self.groups, self.channels_out).init(device),
            conv2: conv(self.channels_out, self.channels_out),
            norm2: GroupNormConfig::new(self.groups, self.channels_out).init(device),
            cond: LinearConfig::new(self.cond_dim, self.channels_out).init(device),
            residual,
        }
    }
}

/// Residual temporal block over `[batch, channels, time]` with a `[batch, cond_dim]` conditioning vector.
#[derive(Module, Debug)]
pub struct TemporalResBlock {
    pub conv1: Conv1d,
    pub norm1: GroupNorm,
    pub conv2: Conv1d,
    pub norm2: GroupNorm,
    pub cond: Linear,
    pub residual: Option<Conv1d>,
}

impl TemporalResBlock {
    pub fn forward(&self, x: Tensor<3>, cond: Tensor<2>) -> Tensor<3> {
        let h = mish(self.norm1.forward(self.conv1.forward(x.clone())));
        let c = self.cond.forward(mish(cond)).unsqueeze_dim::<3>(2);
        let h = h + c;
        let h = mish(self.norm2.forward(self.conv2.forward(h)));
        let r = match &self.residual {
            Some(conv) => conv.forward(x),
            None => x,
        };
        h + r
    }
}

/// Halves the time length: Conv1d(k=3, stride 2, padding 1).
#[derive(Module, Debug)]
pub struct Downsample1d {
    pub conv: Conv1d,
}

impl Downsample1d {
    pub fn new(channels: usize, device: &Device) -> Self {
        Self {
            conv: Conv1dConfig::new(channels, channels, 3)
                .with_stride(2)
                .with_padding(PaddingConfig1d::Explicit(1, 1))
                .init(device),
        }
    }
    pub fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        self.conv.forward(x)
    }
}

/// Doubles the time length: ConvTranspose1d(k=4, stride 2, padding 1).
#[derive(Module, Debug)]
pub struct Upsample1d {
    pub conv: ConvTranspose1d,
}

impl Upsample1d {
    pub fn new(channels: usize, device: &Device) -> Self {
        Self {
            conv: ConvTranspose1dConfig::new([channels, channels], 4)
                .with_stride(2)
                .with_padding(1)
                .init(device),
        }
    }
    pub fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        self.conv.forward(x)
    }
}

/// Sinusoidal embedding `[sin(k w_i), cos(k w_i)]` of diffusion steps, `[batch, dim]`.
pub fn sinusoidal_embedding(steps: &[f32], dim: usize, device: &Device) -> Tensor<2> {
    let half = dim / 2;
    let scale = (10000f64).ln() / (half.max(2) - 1) as f64;
    let mut v = Vec::with_capacity(steps.len() * dim);
    for &k in steps {
        for i in 0..half {
            v.push((k as f64 * (-(i as f64) * scale).exp()).sin() as f32);
        }
        for i in 0..half {
            v.push((k as f64 * (-(i as f64) * scale).exp()).cos() as f32);
        }
        for _ in 2 * half..dim {
            v.push(0.0);
        }
    }
    tensor(v, [steps.len(), dim], device)
}
