//! The conditioned 1D temporal U-Net of Diffuser-style trajectory models (TRACE's denoiser and
//! CTG's): per level two residual blocks and a stride-2 downsampling, two middle blocks, the
//! mirrored up path with skip connections, then Conv1d k5 + GroupNorm + Mish and a 1x1 output.

use burn::module::Module;
use burn::nn::{GroupNorm, GroupNormConfig};

use crate::backend::{Device, Tensor};
use crate::nn::{Conv1d, Downsample1d, TemporalResBlock, TemporalResBlockConfig, Upsample1d};

/// Shape of a [`TemporalUnet`].
#[derive(Clone, Debug, PartialEq)]
pub struct TemporalUnetConfig {
    /// Channels of the input sequence.
    pub input: usize,
    /// Channels of each level, finest first (the time axis halves between levels).
    pub widths: Vec<usize>,
    /// Width of the conditioning vector every residual block receives.
    pub cond_dim: usize,
    /// Channels of the output sequence.
    pub output: usize,
}

#[derive(Module, Debug)]
pub struct DownLevel {
    pub res1: TemporalResBlock,
    pub res2: TemporalResBlock,
    pub down: Option<Downsample1d>,
}

#[derive(Module, Debug)]
pub struct UpLevel {
    pub res1: TemporalResBlock,
    pub res2: TemporalResBlock,
    pub up: Option<Upsample1d>,
}

/// `forward`: `[B, input, T]` and a `[B, cond_dim]` condition -> `[B, output, T]`; `T` must be
/// divisible by `2^(levels - 1)`.
#[derive(Module, Debug)]
pub struct TemporalUnet {
    pub downs: Vec<DownLevel>,
    pub mid1: TemporalResBlock,
    pub mid2: TemporalResBlock,
    pub ups: Vec<UpLevel>,
    pub final_conv: Conv1d,
    pub final_norm: GroupNorm,
    pub out: Conv1d,
}

impl TemporalUnetConfig {
    pub fn init(&self, device: &Device) -> TemporalUnet {
        let rb = |a: usize, b: usize| TemporalResBlockConfig::new(a, b, self.cond_dim).init(device);
        let mut dims = vec![self.input];
        dims.extend_from_slice(&self.widths);
        let pairs: Vec<(usize, usize)> = dims.windows(2).map(|w| (w[0], w[1])).collect();
        let n = pairs.len();
        let downs = pairs
            .iter()
            .enumerate()
            .map(|(i, &(a, b))| DownLevel {
                res1: rb(a, b),
                res2: rb(b, b),
                down: (i + 1 < n).then(|| Downsample1d::new(b, device)),
            })
            .collect();
        let mid = *dims.last().expect("at least one width");
        let ups = pairs[1..]
            .iter()
            .rev()
            .enumerate()
            .map(|(i, &(a, b))| UpLevel {
                res1: rb(2 * b, a),
                res2: rb(a, a),
                up: (i + 1 < n).then(|| Upsample1d::new(a, device)),
            })
            .collect();
        let base = dims[1];
        TemporalUnet {
            downs,
            mid1: rb(mid, mid),
            mid2: rb(mid, mid),
            ups,
            final_conv: Conv1d::new(base, base, 5, 1, device),
            final_norm: GroupNormConfig::new(8, base).init(device),
            out: Conv1d::new(base, self.output, 1, 1, device),
        }
    }
}

impl TemporalUnet {
    /// The blocks run over time-major sequences `[B, T, channels]`
    /// ([`TemporalResBlock::forward_time_major`]), contiguous from one to the next; the input
    /// and the output are transposed once.
    pub fn forward(&self, input: Tensor<3>, cond: Tensor<2>) -> Tensor<3> {
        // every block applies Mish to the conditioning first: once here
        let cond = crate::nn::temporal::mish(cond);
        let block = |b: &TemporalResBlock, x: Tensor<3>| b.forward_time_major(x, cond.clone());
        let mut x = input.swap_dims(1, 2);
        let mut skips = Vec::new();
        for l in &self.downs {
            x = block(&l.res2, block(&l.res1, x));
            skips.push(x.clone());
            if let Some(d) = &l.down {
                x = d.forward_time_major(x);
            }
        }
        x = block(&self.mid2, block(&self.mid1, x));
        for l in &self.ups {
            let s = skips.pop().expect("skip per level");
            x = block(&l.res2, block(&l.res1, Tensor::cat(vec![x, s], 2)));
            if let Some(u) = &l.up {
                x = u.forward_time_major(x);
            }
        }
        let x = crate::kernels::group_norm_act_channels_last(
            &self.final_norm,
            self.final_conv.forward_tc(x).swap_dims(1, 2),
            Some(crate::nn::Activation::Mish),
        );
        self.out.forward(x)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::backend::{cpu, scalar};

    #[test]
    fn shapes_and_condition_change_the_output() {
        let dev = cpu();
        let cfg = TemporalUnetConfig { input: 5, widths: vec![16, 32], cond_dim: 6, output: 2 };
        let net = cfg.init(&dev);
        let x = Tensor::<3>::ones([3, 5, 12], &dev);
        let c0 = Tensor::<2>::zeros([3, 6], &dev);
        let y0 = net.forward(x.clone(), c0.clone());
        assert_eq!(y0.dims(), [3, 2, 12]);
        let y1 = net.forward(x, c0 + 1.0);
        let d = scalar((y1 - y0).abs().sum());
        assert!(d > 1e-4, "the condition must reach the output");
    }
}
