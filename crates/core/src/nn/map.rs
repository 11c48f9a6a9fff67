//! Small 2D CNN map encoder producing a feature grid, and a differentiable bilinear query of a grid
//! at continuous positions.

use burn::module::Module;
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::{GroupNorm, GroupNormConfig, PaddingConfig2d};
use serde::{Deserialize, Serialize};

use crate::backend::{Device, Tensor};
use crate::kernels::{self, Layout, Windows2d, group_norm_act, group_norm_act_channels_last};
use crate::nn::Activation;

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct MapEncoderConfig {
    /// Raster layers in.
    pub in_channels: usize,
    /// Channels of each 3x3 stride-2 convolution (each halves the resolution).
    pub channels: Vec<usize>,
    /// Channels of the output feature grid (1x1 convolution).
    pub out_channels: usize,
    #[serde(default = "default_groups")]
    pub groups: usize,
}
fn default_groups() -> usize {
    8
}

impl MapEncoderConfig {
    pub fn init(&self, device: &Device) -> MapEncoder {
        let mut convs = Vec::new();
        let mut norms = Vec::new();
        let mut cin = self.in_channels;
        for &c in &self.channels {
            convs.push(
                Conv2dConfig::new([cin, c], [3, 3])
                    .with_stride([2, 2])
                    .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1))
                    .init(device),
            );
            let g = if c % self.groups == 0 { self.groups } else { 1 };
            norms.push(GroupNormConfig::new(g, c).init(device));
            cin = c;
        }
        let head = Conv2dConfig::new([cin, self.out_channels], [1, 1]).init(device);
        MapEncoder { convs, norms, head }
    }
    /// Downsampling factor from raster to feature grid.
    pub fn stride(&self) -> usize {
        1 << self.channels.len()
    }
}

/// `[batch, in, H, W]` raster -> `[batch, out, H/2^n, W/2^n]` feature grid.
#[derive(Module, Debug)]
pub struct MapEncoder {
    pub convs: Vec<Conv2d>,
    pub norms: Vec<GroupNorm>,
    pub head: Conv2d,
}

impl MapEncoder {
    /// Each convolution is one unfolding and one product ([`conv2d_unfolded`]). The maps stay
    /// channels last from layer to layer: GroupNorm reads the product's channels-last output
    /// through a channel-major view and stores its own output (and, backward, the product's
    /// gradient) channels last too, and the next unfolding reads each pixel's channels
    /// together and gives its gradient back in the same layout. So no pass of either direction
    /// transposes a map.
    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let (mut h, mut stored) = (x, Layout::ChannelMajor);
        for (c, n) in self.convs.iter().zip(&self.norms) {
            let y = conv2d_unfolded(c, h, stored);
            let [batch, rows, cols, channels] = y.dims();
            // GroupNorm's statistics run over a group's channels and all pixels, so the
            // fused kernel sees the grid as [batch, channels, pixels]
            let y = y.reshape([batch, rows * cols, channels]).swap_dims(1, 2);
            let y = group_norm_act_channels_last(n, y, Some(Activation::Relu));
            h = y.swap_dims(1, 2).reshape([batch, rows, cols, channels]).permute([0, 3, 1, 2]);
            stored = Layout::ChannelsLast;
        }
        conv2d_unfolded(&self.head, h, stored).permute([0, 3, 1, 2])
    }

    /// [`MapEncoder::forward`] with burn's `conv2d` (the reference the tests compare with).
    pub fn forward_composite(&self, x: Tensor<4>) -> Tensor<4> {
        let mut h = x;
        for (c, n) in self.convs.iter().zip(&self.norms) {
            let y = c.forward(h);
            let [batch, channels, rows, cols] = y.dims();
            let y = y.reshape([batch, channels, rows * cols]);
            h = group_norm_act(n, y, Some(Activation::Relu)).reshape([batch, channels, rows, cols]);
        }
        self.head.forward(h)
    }
}

/// `conv` over `x [batch, channels, height, width]` (any strides) -> `[batch, height_out,
/// width_out, out_channels]` (channels last): the unfolded windows times the weight, plus the
/// bias. `stored` says how `x` is stored, so that its gradient is stored alike (any layout gives
/// the same numbers). Convolutions this does not cover (dilated, grouped, `Same` padding) and
/// other backends run burn's `conv2d`.
pub fn conv2d_unfolded(conv: &Conv2d, x: Tensor<4>, stored: Layout) -> Tensor<4> {
    let [batch, channels, height, width] = x.dims();
    let pads = match conv.padding {
        PaddingConfig2d::Valid => Some(([0, 0], [0, 0])),
        PaddingConfig2d::Explicit(top, left, bottom, right) => Some(([top, left], [bottom, right])),
        PaddingConfig2d::Same => None,
    };
    let covered = conv.groups == 1 && conv.dilation == [1, 1] && kernels::native(&x);
    let (Some((pad_before, pad_after)), true) = (pads, covered) else {
        return conv.forward(x).permute([0, 2, 3, 1]);
    };
    let windows = Windows2d {
        batch,
        height,
        width,
        channels,
        kernel: conv.kernel_size,
        stride: conv.stride,
        pad_before,
        pad_after,
        layout: stored,
    };
    let columns = kernels::unfold_2d(x, windows);
    let [out_channels, _, kernel_rows, kernel_cols] = conv.weight.dims();
    // rows in the unfolding's column order: (tap row, tap column, input channel)
    let weight = conv
        .weight
        .val()
        .permute([2, 3, 1, 0])
        .reshape([kernel_rows * kernel_cols * channels, out_channels]);
    let y = match &conv.bias {
        Some(bias) => kernels::affine(columns, weight, bias.val()),
        None => kernels::product(columns, weight),
    };
    let [rows, cols] = windows.size_out();
    y.reshape([batch, rows, cols, out_channels])
}

/// Bilinear query of `grid` (`[batch, C, H, W]`) at `pos` (`[batch, N, 2]`, normalized (x, y) in
/// [-1, 1], (-1, -1) the top-left corner of the raster and (1, 1) its bottom-right corner; pixel
/// centres at `(2j + 1)/W - 1`). Positions outside are clamped to the border. Returns `[batch, N,
/// C]`.
/// Differentiable with respect to both the grid values and the positions.
pub fn bilinear_query(grid: Tensor<4>, pos: Tensor<3>) -> Tensor<3> {
    kernels::bilinear_query(grid, pos)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::backend::{cpu, tensor, to_vec};

    /// The query reads the grid bilinearly between pixel centres, clamped at the border, as a
    /// host formula of the same convention computes it, per channel.
    #[test]
    fn bilinear_query_matches_the_host_formula() {
        let device = cpu();
        let (b, c, h, w, n) = (2, 3, 5, 7, 9);
        let grid: Vec<f32> =
            (0..b * c * h * w).map(|i| ((i * 29) % 23) as f32 / 4.0 - 2.0).collect();
        // inside, on pixel centres, on the border and outside (clamped)
        let pos: Vec<f32> = (0..b * n * 2).map(|i| ((i * 17) % 25) as f32 / 10.0 - 1.2).collect();
        let out = to_vec(bilinear_query(
            tensor(grid.clone(), [b, c, h, w], &device),
            tensor(pos.clone(), [b, n, 2], &device),
        ));
        let coordinate = |p: f32, size: usize| -> (usize, f32) {
            let x = (((p + 1.0) * size as f32 - 1.0) * 0.5).clamp(0.0, (size - 1) as f32);
            let x0 = x.floor().min((size.max(2) - 2) as f32);
            (x0 as usize, x - x0)
        };
        for bi in 0..b {
            for q in 0..n {
                let (u0, fu) = coordinate(pos[(bi * n + q) * 2], w);
                let (v0, fv) = coordinate(pos[(bi * n + q) * 2 + 1], h);
                for ch in 0..c {
                    let at = |row: usize, col: usize| grid[((bi * c + ch) * h + row) * w + col];
                    let expected = at(v0, u0) * (1.0 - fu) * (1.0 - fv)
                        + at(v0, u0 + 1) * fu * (1.0 - fv)
                        + at(v0 + 1, u0) * (1.0 - fu) * fv
                        + at(v0 + 1, u0 + 1) * fu * fv;
                    let got = out[(bi * n + q) * c + ch];
                    assert!(
                        (got - expected).abs() < 1e-5,
                        "[{bi}, {q}, {ch}]: {got} vs {expected}"
                    );
                }
            }
        }
    }

    /// The channels-last forward (unfolding + product) computes what burn's `conv2d` does:
    /// values, and the gradients of the raster and of every convolution's weight and bias.
    #[test]
    fn unfolded_forward_equals_burn_conv2d() {
        let device = cpu().autodiff();
        let cfg =
            MapEncoderConfig { in_channels: 2, channels: vec![8, 16], out_channels: 6, groups: 4 };
        let encoder = crate::backend::with_seed(&device, 3, || cfg.init(&device));
        let (b, h, w) = (2, 9, 8);
        let raster: Vec<f32> =
            (0..b * 2 * h * w).map(|i| ((i * 37) % 17) as f32 / 8.0 - 1.0).collect();
        let run = |unfolded: bool| {
            let x = tensor(raster.clone(), [b, 2, h, w], &device).require_grad();
            let y = if unfolded {
                encoder.forward(x.clone())
            } else {
                encoder.forward_composite(x.clone())
            };
            let [_, c, rows, cols] = y.dims();
            let probe: Vec<f32> =
                (0..b * c * rows * cols).map(|i| ((i * 13) % 7) as f32 - 3.0).collect();
            let grads = (y.clone() * tensor(probe, y.dims(), &device)).sum().backward();
            let mut grad_values = vec![to_vec(x.grad(&grads).unwrap())];
            for conv in encoder.convs.iter().chain([&encoder.head]) {
                grad_values.push(to_vec(conv.weight.val().grad(&grads).unwrap()));
                grad_values.push(to_vec(conv.bias.as_ref().unwrap().val().grad(&grads).unwrap()));
            }
            (y.dims(), to_vec(y), grad_values)
        };
        let (fast, reference) = (run(true), run(false));
        assert_eq!(fast.0, reference.0);
        let close = |a: &[f32], b: &[f32], what: &str| {
            assert_eq!(a.len(), b.len(), "{what}");
            let scale = b.iter().fold(0f32, |m, v| m.max(v.abs())).max(1.0);
            for (i, (x, y)) in a.iter().zip(b).enumerate() {
                assert!((x - y).abs() <= 2e-5 * scale, "{what}[{i}]: {x} vs {y}");
            }
        };
        close(&fast.1, &reference.1, "grid");
        for (k, (a, b)) in fast.2.iter().zip(&reference.2).enumerate() {
            close(a, b, &format!("gradient {k}"));
        }
    }
}
