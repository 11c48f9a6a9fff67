//! 1D temporal U-Net blocks: residual block (2x Conv1d k5 + GroupNorm(8) + Mish, additive
//! conditioning, 1x1 residual), down/upsampling by 2, sinusoidal step embedding.
//! A stride-1 convolution is one matrix product over its windows, which gemm reads in place
//! from the padded sequence ([`crate::kernels::conv1d_same`]); the stride-2 downsampling is one
//! product over unfolded windows (im2col). On the CPU backend both are faster than burn's direct
//! convolution, forward and backward. Between blocks, sequences are time-major
//! `[batch, time, channels]` (`*_time_major`).

use burn::module::{Module, Param};
use burn::nn::{GroupNorm, GroupNormConfig, Initializer, Linear, LinearConfig};
use serde::{Deserialize, Serialize};

use crate::backend::{Device, Tensor, tensor};
use crate::kernels::{Addend, group_norm_act_add};
use crate::nn::Activation;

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
        let conv = |cin, cout| Conv1d::new(cin, cout, self.kernel, 1, device);
        let residual = (self.channels_in != self.channels_out)
            .then(|| Conv1d::new(self.channels_in, self.channels_out, 1, 1, device));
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

/// Residual temporal block over `[batch, channels, time]` with a `[batch, cond_dim]` conditioning
/// vector.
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
    /// The conditioning is added after the first normalization's activation and the residual
    /// after the second's, inside the fused kernel ([`group_norm_act_add`]), whose outputs are
    /// stored channels last like the convolutions' products.
    pub fn forward(&self, x: Tensor<3>, cond: Tensor<2>) -> Tensor<3> {
        self.forward_activated(x, mish(cond))
    }

    /// [`TemporalResBlock::forward`] from the conditioning after its Mish, `mish(cond)`: a
    /// network whose blocks share one conditioning computes it once.
    pub fn forward_activated(&self, x: Tensor<3>, activated_cond: Tensor<2>) -> Tensor<3> {
        self.forward_time_major(x.swap_dims(1, 2), activated_cond).swap_dims(1, 2)
    }

    /// [`TemporalResBlock::forward_activated`] over time-major sequences: `[batch, time,
    /// channels_in]` -> `[batch, time, channels_out]`, contiguous. The input reaches the first
    /// convolution and the residual as one tensor, so that the backward adds their two
    /// gradients as contiguous tensors of one layout (burn-flex adds strided operands on one
    /// thread).
    pub fn forward_time_major(&self, x: Tensor<3>, activated_cond: Tensor<2>) -> Tensor<3> {
        let c = crate::kernels::linear(&self.cond, activated_cond);
        let h = group_norm_act_add(
            &self.norm1,
            self.conv1.forward_tc(x.clone()).swap_dims(1, 2),
            Some(Activation::Mish),
            Addend::PerChannel(c),
        );
        let r = match &self.residual {
            Some(conv) => conv.forward_tc(x),
            None => x,
        };
        group_norm_act_add(
            &self.norm2,
            self.conv2.forward_tc(h.swap_dims(1, 2)).swap_dims(1, 2),
            Some(Activation::Mish),
            Addend::Full(r.swap_dims(1, 2)),
        )
        .swap_dims(1, 2)
    }
}

/// Mish, `x * tanh(softplus(x))`: the fast CPU kernel on flex ([`crate::nn::activation`]),
/// else [`mish_composite`].
pub fn mish<const D: usize>(x: Tensor<D>) -> Tensor<D> {
    crate::nn::activation::mish(x)
}

/// Mish written as `x * n / (n + 2)` with `n = e^x (e^x + 2)`: the same function with a third of
/// the operations (and of the backward work) of the textbook form, in burn ops.
pub fn mish_composite<const D: usize>(x: Tensor<D>) -> Tensor<D> {
    let e = x.clone().clamp_max(20.0).exp();
    let n = e.clone() * (e + 2.0);
    x * n.clone() / (n + 2.0)
}

/// 1D convolution over `[batch, channels, time]` with zero padding `kernel / 2` on both sides
/// (length-preserving for odd kernels at stride 1) and any stride, computed as one matmul.
#[derive(Module, Debug)]
pub struct Conv1d {
    /// `[kernel * channels_in, channels_out]`, row `k * channels_in + c`.
    pub weight: Param<Tensor<2>>,
    pub bias: Param<Tensor<1>>,
    #[module(skip)]
    pub kernel: usize,
    #[module(skip)]
    pub stride: usize,
}

impl Conv1d {
    /// PyTorch's default initialization: U(-1/sqrt(fan_in), 1/sqrt(fan_in)).
    pub fn new(
        channels_in: usize,
        channels_out: usize,
        kernel: usize,
        stride: usize,
        device: &Device,
    ) -> Self {
        let bound = 1.0 / ((channels_in * kernel) as f64).sqrt();
        let init = Initializer::Uniform { min: -bound, max: bound };
        Self {
            weight: init.init_with([kernel * channels_in, channels_out], None, None, device),
            bias: init.init_with([channels_out], None, None, device),
            kernel,
            stride,
        }
    }

    /// Time-major core: `[batch, time, channels_in]` -> `[batch, time_out, channels_out]`. At
    /// stride 1 (odd kernels) one product over the windows read in place
    /// ([`crate::kernels::conv1d_same`]); otherwise the unfolded windows
    /// ([`crate::kernels::unfold`]) times the weight.
    pub fn forward_tc(&self, xt: Tensor<3>) -> Tensor<3> {
        if self.stride == 1 && self.kernel % 2 == 1 {
            let (weight, bias) = (self.weight.val(), self.bias.val());
            return crate::kernels::conv1d_same(xt, weight, bias, self.kernel);
        }
        let b = xt.dims()[0];
        let unfolded = crate::kernels::unfold_time(xt, self.kernel, self.stride);
        let rows = unfolded.dims()[0];
        let y = crate::kernels::affine(unfolded, self.weight.val(), self.bias.val());
        let co = y.dims()[1];
        y.reshape([b, rows / b, co])
    }

    /// `[batch, channels_in, time]` -> `[batch, channels_out, time_out]`.
    pub fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        self.forward_tc(x.swap_dims(1, 2)).swap_dims(1, 2)
    }
}

/// Halves the time length: Conv1d(k=3, stride 2, padding 1).
#[derive(Module, Debug)]
pub struct Downsample1d {
    pub conv: Conv1d,
}

impl Downsample1d {
    pub fn new(channels: usize, device: &Device) -> Self {
        Self { conv: Conv1d::new(channels, channels, 3, 2, device) }
    }
    pub fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        self.conv.forward(x)
    }
    /// [`Downsample1d::forward`] over time-major sequences `[batch, time, channels]`.
    pub fn forward_time_major(&self, x: Tensor<3>) -> Tensor<3> {
        self.conv.forward_tc(x)
    }
}

/// Doubles the time length. A ConvTranspose1d(k=4, stride 2, padding 1) makes output `2m` from
/// inputs `m-1, m` and output `2m+1` from `m, m+1`; this computes the same family (a superset:
/// every tap free) as one k=3 convolution to `2 * channels` whose two halves are interleaved in
/// time.
#[derive(Module, Debug)]
pub struct Upsample1d {
    pub conv: Conv1d,
}

impl Upsample1d {
    pub fn new(channels: usize, device: &Device) -> Self {
        Self { conv: Conv1d::new(channels, 2 * channels, 3, 1, device) }
    }
    pub fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        self.forward_time_major(x.swap_dims(1, 2)).swap_dims(1, 2)
    }
    /// [`Upsample1d::forward`] over time-major sequences: `[batch, time, channels]` ->
    /// `[batch, 2 * time, channels]`.
    pub fn forward_time_major(&self, x: Tensor<3>) -> Tensor<3> {
        let [b, l, c] = x.dims();
        let y = self.conv.forward_tc(x); // [b, l, 2c] = phases (even, odd)
        y.reshape([b, 2 * l, c])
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
        v.extend(std::iter::repeat_n(0.0, dim - 2 * half));
    }
    tensor(v, [steps.len(), dim], device)
}
